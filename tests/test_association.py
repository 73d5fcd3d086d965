"""Data association: the chi-square gate, the overlap and offset rules, NN and JCBB."""

from __future__ import annotations

import numpy as np
import pytest

from features import Pose2
from features.extraction import LineFeature
from slam.backends.ekf import LineEKF
from slam.core.extents import Extents, endpoints_to_world
from slam.core.models import observe_line
from slam.frontend.association import NEW, SKIP, AssociationConfig, associate

MOUNT = Pose2(0.0, 0.0, 0.0)


SHARP = np.diag([1e-4, 4e-4])


def feature(pose, line_world, t0, t1, cov=SHARP):
    """A LineFeature for the world line seen from ``pose``, covering [t0, t1] along it."""
    z, _, _ = observe_line(pose, line_world, MOUNT)
    alpha_w, d_w = line_world
    n, u = (
        np.array([np.cos(alpha_w), np.sin(alpha_w)]),
        np.array([-np.sin(alpha_w), np.cos(alpha_w)]),
    )
    ends_world = np.array([d_w * n + t0 * u, d_w * n + t1 * u])
    ends_sensor = Pose2(*pose).inverse().transform_points(ends_world)
    return LineFeature(
        z[0], z[1], cov, None, cov, ends_sensor, np.arange(30), 30, 0.02, abs(t1 - t0), "naive"
    )


def map_with(lines_and_extents, pose):
    ekf = LineEKF(pose, np.diag([1e-4, 1e-4, 1e-6]), MOUNT)
    extents = Extents()
    for line, (t0, t1) in lines_and_extents:
        f = feature(pose, line, t0, t1)
        ekf.add_landmark([f.alpha, f.d], f.cov)
        extents.add((t0, t1))
    return ekf, extents


def run(ekf, extents, lines, method="nn"):
    ends = endpoints_to_world([ln.endpoints for ln in lines], ekf.x[:3], MOUNT)
    return associate(ekf, lines, ends, extents, AssociationConfig(method=method)).assignment


def test_overlap_rule_joins_across_a_doorway_and_separates_distant_walls():
    pose = np.array([0.0, 0.0, 0.0])
    wall = np.array([np.pi / 2, 1.0])  # y = 1, running along x (t = -x)
    ekf, extents = map_with([(wall, (-3.0, 0.0))], pose)
    across_door = feature(pose, wall, 1.0, 3.0)  # 1 m gap: the same wall beyond a door
    far_away = feature(pose, wall, 6.0, 8.0)  # 6 m further on: another wall on the same line
    for method in ("nn", "jcbb"):
        assignment = run(ekf, extents, [across_door, far_away], method)
        assert assignment[0] == 0
        assert assignment[1] == NEW


def test_a_parallel_wall_a_recess_behind_is_not_the_wall():
    pose = np.array([0.0, 0.0, 0.3])
    wall, recess = np.array([np.pi / 2, 1.0]), np.array([np.pi / 2, 1.3])
    ekf, extents = map_with([(wall, (-4.0, 4.0))], pose)
    # a short recess segment with a large (inflated) covariance passes the (alpha, d) gate ...
    line = feature(pose, recess, -0.5, 0.3, cov=np.diag([0.1, 0.15]) ** 2)
    ends = endpoints_to_world([line.endpoints], ekf.x[:3], MOUNT)
    loose = associate(ekf, [line], ends, extents, AssociationConfig(max_offset=1.0))
    assert loose.assignment[0] == 0
    # ... and the offset rule keeps it out
    assert run(ekf, extents, [line])[0] != 0


def test_ambiguous_lines_are_skipped_not_forced():
    pose = np.array([0.0, 0.0, 0.0])
    # two landmarks 4 cm apart (within each other's gate)
    ekf, extents = map_with(
        [(np.array([0.0, 3.0]), (-2, 2)), (np.array([0.0, 3.04]), (-2, 2))], pose
    )
    line = feature(pose, np.array([0.0, 3.02]), -1.0, 1.0, cov=np.diag([1e-3, 1e-3]))
    assert run(ekf, extents, [line], "nn")[0] == SKIP


def test_jcbb_rejects_a_set_that_is_only_individually_compatible():
    """The pose is uncertain by 0.2 m in x and y, with a 0.99 correlation. One line says the
    robot is 0.3 m further in +y, the other 0.3 m further in -x: each alone is a 1.5-sigma
    innovation, together they contradict the correlation. NN takes both, JCBB only one."""
    pose = np.array([0.0, 0.0, 0.0])
    walls = [np.array([np.pi / 2, 2.0]), np.array([0.0, 3.0])]
    # a map known beforehand: landmarks independent of the (uncertain) pose
    ekf = LineEKF(pose, np.eye(3), MOUNT)
    ekf.x = np.concatenate((pose, *walls))
    ekf.refs = np.zeros((2, 2))  # in their world form: about the world origin
    ekf.P = np.zeros((7, 7))
    ekf.P[:3, :3] = 0.04 * np.array([[1.0, 0.99, 0], [0.99, 1.0, 0], [0, 0, 1e-6]])
    ekf.P[3:, 3:] = 1e-6 * np.eye(4)
    extents = Extents()
    for _ in walls:
        extents.add((-3.0, 3.0))
    moved = [np.array([0.0, 0.3, 0.0]), np.array([-0.3, 0.0, 0.0])]
    lines = [feature(moved[k], walls[k], -2, 2, cov=np.diag([1e-5, 1e-4])) for k in range(2)]
    cfg = AssociationConfig(max_offset=1.0)  # the offset rule is not what is tested here
    ends = endpoints_to_world([ln.endpoints for ln in lines], ekf.x[:3], MOUNT)
    nn = associate(ekf, lines, ends, extents, AssociationConfig(method="nn", max_offset=1.0))
    jc = associate(ekf, lines, ends, extents, AssociationConfig(method="jcbb", max_offset=1.0))
    assert list(nn.assignment) == [0, 1]
    assert sum(a >= 0 for a in jc.assignment) == 1
    assert cfg.gate > 2.25  # each innovation alone (1.5 sigma) passes the gate


def test_association_scoring_counts_correct_made_and_possible():
    from slam.evaluation.metrics import score_association
    from slam.line_slam import StepRecord

    wall_ids = np.array([0] * 30 + [1] * 30 + [2] * 30)
    wall_line_ids = np.array([0, 1, 0])  # walls 0 and 2 lie on one infinite line

    def line(first, length=1.0):
        return LineFeature(
            0,
            1,
            SHARP,
            None,
            SHARP,
            np.zeros((2, 2)),
            np.arange(first, first + 30),
            30,
            0.02,
            length,
            "naive",
        )

    def record(lines, assignment, landmarks, created):
        return StepRecord(
            lines,
            np.array(assignment),
            np.array(landmarks),
            np.array(created, dtype=bool),
            np.zeros(3),
            np.eye(3),
            0.0,
            0,
        )

    labels = {}
    # step 1: wall 0 creates landmark 0, wall 1 creates landmark 1
    step1 = record([line(0), line(30)], [NEW, NEW], [0, 1], [True, True])
    assert step1.n_new == 2 and step1.n_matched == 0
    assert score_association(step1, wall_ids, wall_line_ids, labels, 0.6) == (0, 0, 0)
    assert labels == {0: 0, 1: 1}
    # step 2: wall 2 (same infinite line as wall 0) -> landmark 0: correct; wall 1 -> landmark 0:
    # wrong; a short line of wall 1, skipped: not possible (too short to be used)
    step2 = record(
        [line(60), line(30), line(30, 0.3)], [0, 0, SKIP], [0, 0, -1], [False, False, False]
    )
    assert step2.n_new == 0 and step2.n_matched == 2
    got = score_association(step2, wall_ids, wall_line_ids, labels, 0.6)
    assert got == (1, 2, 2)
    assert labels == {0: 0, 1: 1}  # matching creates no label


def test_a_lines_wall_is_the_one_most_of_its_beams_hit():
    """Known answers: the majority wall, the lowest id of a tie, no-return beams ignored,
    -1 for a line of no-return beams only."""
    from types import SimpleNamespace

    from slam.evaluation.metrics import most_hit_walls

    wall_ids = np.array([3, 3, 1, -1, -1, -1, 2, 5, 5, 2, -1, -1])
    lines = [
        SimpleNamespace(indices=np.array([0, 1, 2, 3])),  # 3, 3, 1 and no return: wall 3
        SimpleNamespace(indices=np.array([6, 7, 8, 9])),  # 2, 5, 5, 2: a tie, the lower id
        SimpleNamespace(indices=np.array([4, 5, 10, 11])),  # no return at all
        SimpleNamespace(indices=np.array([2])),
    ]
    assert most_hit_walls(lines, wall_ids).tolist() == [3, 2, -1, 1]
    assert most_hit_walls([], wall_ids).size == 0


@pytest.mark.parametrize("whole", [True, False])
def test_the_compiled_jcbb_search_is_the_exhaustive_one_on_random_innovations(whole):
    """The kernel itself against brute force on random SPD innovation covariances with low
    gates (so that sets fail as a whole and prefixes fail while sets pass): the largest set
    compatible by the rule, the least distance among equals; a budget of 0 tests stops it."""
    import itertools

    from slam.core.kernels import jcbb_search

    rng = np.random.default_rng(11)
    differs = 0
    for trial in range(150):
        m = int(rng.integers(1, 5))
        counts = rng.integers(0, 3, m)
        rows = 2 * int(counts.sum())
        A = rng.normal(size=(rows, rows))
        S = A @ A.T / rows + np.eye(rows) * 0.5
        nu = rng.normal(0, 1.0, rows)
        cand_rows = np.full((m, max(1, int(counts.max()))), -1, dtype=np.int64)
        starts = np.concatenate(([0], np.cumsum(counts)[:-1]))
        for i in range(m):
            cand_rows[i, : counts[i]] = 2 * (starts[i] + np.arange(counts[i]))
        thresholds = np.concatenate(([0.0], np.sort(rng.uniform(0.5, 6.0, m)) + np.arange(m)))
        got, complete = jcbb_search(S, nu, cand_rows, counts.astype(np.int64), thresholds, whole)
        assert complete
        best = (0, np.inf, [-1] * m)
        for combo in itertools.product(*[[*range(c), -1] for c in counts]):
            rows_of = [
                r
                for i, c in enumerate(combo)
                if c >= 0
                for r in (cand_rows[i, c], cand_rows[i, c] + 1)
            ]
            values = []
            for n in range(1, len(rows_of) // 2 + 1):
                sub = rows_of[: 2 * n]
                values.append(float(nu[sub] @ np.linalg.solve(S[np.ix_(sub, sub)], nu[sub])))
            p = len(values)
            value = values[-1] if values else 0.0
            ok = (
                value <= thresholds[p]
                if whole
                else all(v <= thresholds[n + 1] for n, v in enumerate(values))
            )
            if ok and (p > best[0] or (p == best[0] and value < best[1] - 1e-12)):
                best = (p, value, list(combo))
        assert list(got) == best[2], trial
        differs += best[0] > 1
    assert differs >= 10  # sets of two and more were chosen, not only single pairings
    _, complete = jcbb_search(S, nu, cand_rows, counts.astype(np.int64), thresholds, whole, 0)
    assert complete == (counts.sum() == 0)


def test_jcbb_finds_the_exhaustive_searchs_best_set(monkeypatch):
    """On random scans of a random map, JCBB (one linearisation per scan, sets as slices)
    returns the largest jointly compatible set with the smallest joint distance, as an
    exhaustive search does that linearises every set from scratch (compatible: the set's
    joint distance passes its own gate, whatever the order of its pairings). Some of the
    trials' best sets have a prefix in line order that fails its smaller gate: a search that
    held every prefix to its gate, as the textbook JCBB does, would not reach them."""
    import itertools

    from slam.core.statistics import chi2_quantile
    from slam.frontend import association
    from slam.frontend.association import _jcbb

    rng = np.random.default_rng(7)
    sizes, beyond_prefixes = [], 0
    for trial in range(24):
        pose = rng.normal(0, 0.3, 3)
        # three walls, each with a near twin (2° and 15 cm away): individually ambiguous
        base = np.column_stack((rng.uniform(-np.pi, np.pi, 3), rng.uniform(1.0, 6.0, 3)))
        lines_w = np.vstack((base, base + [0.035, 0.15]))
        L = len(lines_w)
        ekf = LineEKF(pose, np.diag([0.05, 0.05, 0.004]), MOUNT)
        for line in lines_w:
            z, _, _ = observe_line(pose, line, MOUNT)
            ekf.add_landmark(z + rng.normal(0, 0.01, 2), np.diag([1e-3, 4e-3]))
        m = 4
        z = np.array([observe_line(pose, lines_w[j], MOUNT)[0] for j in rng.permutation(L)[:m]])
        z += rng.normal(0, 0.05, z.shape) * rng.uniform(0.5, 4.0, (m, 1))  # some lines far off
        R = np.array([np.diag([2e-3, 8e-3])] * m)
        view = ekf
        gate = chi2_quantile(0.999, 2)
        d2 = np.array(
            [
                [
                    view.innovation([(j, z[i], R[i])])[0]
                    @ np.linalg.solve(
                        view.innovation([(j, z[i], R[i])])[1], view.innovation([(j, z[i], R[i])])[0]
                    )
                    for j in range(L)
                ]
                for i in range(m)
            ]
        )
        d2[d2 > gate] = np.inf
        got = _jcbb(view, z, R, d2, gate, AssociationConfig())
        # exhaustive: every assignment of lines to individually compatible landmarks or none
        options = [[None] + [j for j in range(L) if d2[i, j] <= gate] for i in range(m)]
        best = (0, np.inf, None)
        best_by_prefixes = (0, np.inf, None)
        for combo in itertools.product(*options):
            pairs = [(i, j) for i, j in enumerate(combo) if j is not None]
            if not pairs:  # (two lines may pair with one landmark: a wall seen in two pieces)
                continue
            values = []
            for n in range(1, len(pairs) + 1):
                nu, S = view.innovation([(j, z[i], R[i]) for i, j in pairs[:n]])
                values.append(float(nu @ np.linalg.solve(S, nu)))
            value, p = values[-1], len(pairs)
            if value > chi2_quantile(0.999, 2 * p):
                continue
            if p > best[0] or (p == best[0] and value < best[1]):
                best = (p, value, combo)
            gates = [chi2_quantile(0.999, 2 * (n + 1)) for n in range(p)]
            prefixes_pass = all(v <= g for v, g in zip(values, gates, strict=True))
            bp, bv = best_by_prefixes[:2]
            if prefixes_pass and (p > bp or (p == bp and value < bv)):
                best_by_prefixes = (p, value, combo)
        expected = [SKIP if j is None else j for j in best[2]] if best[2] else [SKIP] * m
        assert list(got) == expected, trial
        # past its budget of joint tests the scan is searched as the textbook JCBB does
        monkeypatch.setattr(association, "JCBB_BUDGET", 0)
        by_prefixes = _jcbb(view, z, R, d2, gate, AssociationConfig())
        monkeypatch.undo()
        p_best = best_by_prefixes[2]
        assert list(by_prefixes) == (
            [SKIP if j is None else j for j in p_best] if p_best else [SKIP] * m
        )
        beyond_prefixes += best[2] != best_by_prefixes[2]
        sizes.append(sum(a >= 0 for a in got))
    assert max(sizes) >= 3 and min(sizes) < max(sizes)  # the trials are not all alike
    assert beyond_prefixes >= 1, beyond_prefixes
