"""The relations metric (Kümmerle et al. 2009): known answers on synthetic trajectories, the
shipped relations files, stamp matching, refusals, and ``lineslam eval``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from features import wrap_angle
from slam.cli import main
from slam.evaluation.relations import (
    Relations,
    RelationsError,
    evaluate_relations,
    read_relations,
    relations_from_trajectory,
    relative_poses,
    write_relations,
)
from slam.io.outputs import read_tum, write_tum

RELATIONS = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "relations"
needs_relations = pytest.mark.skipif(
    not RELATIONS.is_dir(), reason="../shared/datasets/relations is not beside the project"
)


def random_trajectory(n: int, seed: int, t0: float = 100.0):
    rng = np.random.default_rng(seed)
    stamps = t0 + np.cumsum(rng.uniform(0.1, 0.3, n))
    poses = np.cumsum(rng.normal(0.0, [0.3, 0.3, 0.2], (n, 3)), axis=0)
    poses[:, 2] = wrap_angle(poses[:, 2])
    return stamps, poses


def compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    return np.column_stack(
        (
            a[:, 0] + c * b[:, 0] - s * b[:, 1],
            a[:, 1] + s * b[:, 0] + c * b[:, 1],
            a[:, 2] + b[:, 2],
        )
    )


def test_relative_poses_invert_composition():
    _, a = random_trajectory(50, 1)
    _, b = random_trajectory(50, 2)
    back = compose(a, relative_poses(a, b))
    assert np.allclose(back[:, :2], b[:, :2], atol=1e-12)
    assert np.allclose(wrap_angle(back[:, 2] - b[:, 2]), 0.0, atol=1e-12)


def test_a_perfect_trajectory_scores_zero_and_a_known_error_scores_exactly():
    stamps, poses = random_trajectory(200, 3)
    pairs = [(k, k + 1) for k in range(199)] + [(k, k + 20) for k in range(0, 180, 7)]
    exact = relations_from_trajectory(stamps, poses, pairs)
    r = evaluate_relations(stamps, poses, exact)
    assert r["matched"] == r["total"] == len(pairs)
    assert r["trans_abs_mean_m"] < 1e-12 and r["rot_abs_mean_deg"] < 1e-9
    # every second reference relation is off by e = (0.06, 0.08, 0.02 rad): ε = e⁻¹, so its
    # translational error is exactly 0.1 m and its rotational error 0.02 rad
    e = np.array([[0.06, 0.08, 0.02]])
    wrong = exact.delta.copy()
    wrong[::2] = compose(exact.delta[::2], np.repeat(e, len(wrong[::2]), axis=0))
    r = evaluate_relations(stamps, poses, Relations(exact.t1, exact.t2, wrong))
    n_wrong = len(wrong[::2])
    frac = n_wrong / len(wrong)
    assert r["trans_abs_mean_m"] == pytest.approx(0.1 * frac, rel=1e-9)
    assert r["trans_abs_std_m"] == pytest.approx(0.1 * np.sqrt(frac * (1 - frac)), rel=1e-9)
    assert r["trans_sq_mean_m2"] == pytest.approx(0.01 * frac, rel=1e-9)
    assert r["rot_abs_mean_deg"] == pytest.approx(np.degrees(0.02) * frac, rel=1e-9)
    assert r["rot_sq_mean_deg2"] == pytest.approx(np.degrees(0.02) ** 2 * frac, rel=1e-9)
    assert r["trans_abs_max_m"] == pytest.approx(0.1, rel=1e-9)


def test_stamps_match_within_the_tolerance_and_too_few_matches_are_refused():
    stamps, poses = random_trajectory(100, 4)
    rel = relations_from_trajectory(stamps, poses, [(k, k + 1) for k in range(99)])
    jittered = stamps + np.random.default_rng(5).uniform(-0.004, 0.004, stamps.size)
    assert evaluate_relations(jittered, poses, rel, tolerance=0.005)["matched"] == 99
    with pytest.raises(RelationsError, match=r"only \d+ of the \d+ relations within"):
        evaluate_relations(jittered, poses, rel, tolerance=0.0001)
    # a trajectory that covers only the first 80 % of the relations' time (a log cut short)
    # is scored on the 79 relations within it, the 20 beyond counted, not scored
    r = evaluate_relations(stamps[:80], poses[:80], rel)
    assert (r["matched"], r["outside_span"], r["total"]) == (79, 20, 99)
    # within the span every relation must still match: a trajectory with a gap is refused
    gap = np.r_[0:30, 60:100]
    with pytest.raises(RelationsError, match="at least 90%"):
        evaluate_relations(stamps[gap], poses[gap], rel)
    # an endless tolerance would match the relations beyond a cut log to its last pose
    for tolerance in (np.inf, -0.01, np.nan):
        with pytest.raises(RelationsError, match="must be finite and >= 0 s"):
            evaluate_relations(stamps[:80], poses[:80], rel, tolerance=tolerance)


def test_malformed_relations_files_name_the_line(tmp_path):
    bad = tmp_path / "bad.relations"
    bad.write_text("1 2 0 0 0 0 0 0\n1 2 0 0\n")
    with pytest.raises(RelationsError, match="line 2: expected 8 fields"):
        read_relations(bad)
    bad.write_text("1 2 0 0 0 0 0 zero\n")
    with pytest.raises(RelationsError, match="line 1"):
        read_relations(bad)
    bad.write_text("# nothing\n")
    with pytest.raises(RelationsError, match="no relation"):
        read_relations(bad)
    with pytest.raises(RelationsError, match="cannot read"):
        read_relations(tmp_path / "missing.relations")


@needs_relations
@pytest.mark.parametrize(("name", "count"), [("fr079", 1685), ("intel", 2984)])
def test_the_shipped_relations_through_a_tum_round_trip(tmp_path, name, count):
    """A trajectory at every stamp of the shipped file, written as TUM and read back (the
    absolute stamps, e.g. 976052905.167303, survive to the microsecond), scores zero on the
    relations it implies and the shipped relations' true motions are plausible robot motions."""
    rel = read_relations(RELATIONS / f"{name}.relations")
    assert len(rel) == count
    assert np.all(np.abs(rel.delta[:, :2]) < 20.0)
    stamps = np.unique(np.concatenate((rel.t1, rel.t2)))
    rng = np.random.default_rng(6)
    poses = np.column_stack(
        (
            rng.normal(0, 10, stamps.size),
            rng.normal(0, 10, stamps.size),
            rng.uniform(-3, 3, stamps.size),
        )
    )
    write_tum(tmp_path / "t.tum", stamps, poses)
    back_stamps, back_poses = read_tum(tmp_path / "t.tum")
    assert np.max(np.abs(back_stamps - stamps)) < 2e-6
    idx = {t: i for i, t in enumerate(stamps)}
    pairs = [(idx[a], idx[b]) for a, b in zip(rel.t1, rel.t2, strict=True)]
    own = relations_from_trajectory(stamps, poses, pairs)
    r = evaluate_relations(back_stamps, back_poses, own, tolerance=1e-4)
    assert r["matched"] == count and r["trans_abs_mean_m"] < 1e-5
    # the shipped relations themselves, scored on that random trajectory, are far off
    r = evaluate_relations(back_stamps, back_poses, rel, tolerance=1e-4)
    assert r["matched"] == count and r["trans_abs_mean_m"] > 1.0


def test_lineslam_eval(tmp_path, capsys):
    stamps, poses = random_trajectory(60, 7, t0=1216.0)
    rel = relations_from_trajectory(stamps, poses, [(k, k + 2) for k in range(58)])
    rel_file = tmp_path / "r.relations"
    write_relations(rel_file, rel)
    traj = tmp_path / "trajectory.tum"
    noisy = poses + np.random.default_rng(8).normal(0.0, [0.01, 0.01, 0.001], poses.shape)
    write_tum(traj, stamps, noisy)
    out = tmp_path / "eval"
    assert (
        main(
            [
                "eval",
                "--relations",
                str(rel_file),
                "--trajectory",
                str(traj),
                "--json",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    r = json.loads(capsys.readouterr().out)["relations"]
    assert json.loads((out / "summary.json").read_text())["relations"]["matched"] == 58
    assert r["total"] == r["matched"] == 58
    for key in (
        "trans_abs_mean_m",
        "trans_abs_std_m",
        "trans_sq_mean_m2",
        "rot_abs_mean_deg",
        "rot_abs_std_deg",
        "rot_sq_mean_deg2",
        "trans_abs_max_m",
    ):
        assert key in r
    # position noise of 1 cm per axis on both ends: |error| of the difference is ~2.5 cm
    assert 0.005 < r["trans_abs_mean_m"] < 0.05
    # a trajectory cut short is scored on the relations within its time span, and says how
    # many lie beyond it: relations (k, k + 2) for k < 38 of 40 poses, 20 beyond
    write_tum(traj, stamps[:40], noisy[:40])
    assert main(["eval", "--relations", str(rel_file), "--trajectory", str(traj), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)["relations"]
    assert (r["matched"], r["outside_span"], r["total"]) == (38, 20, 58)
    # one whose stamps match no pose is refused in one line
    write_tum(traj, stamps + 0.5 * np.diff(stamps).min(), noisy)
    assert main(["eval", "--relations", str(rel_file), "--trajectory", str(traj)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("lineslam eval: error: only") and "\n" not in err
    traj.write_text("not a trajectory\n")
    assert main(["eval", "--relations", str(rel_file), "--trajectory", str(traj)]) == 1
    err = capsys.readouterr().err.strip()
    assert "TUM" in err and "\n" not in err


def test_the_nees_by_the_time_a_relation_spans():
    """Known answer: relations binned by decades of their span (a backwards relation by its
    absolute span), each bin summarised as the whole is, empty bins left out, the open last
    bin written without an infinity (summary.json is strict JSON); a count mismatch refused."""
    from slam.evaluation.relations import RelationsError, nees_by_span

    spans = [0.5, -0.7, 3.0, 5.0, 7.0, 250.0]
    values = [1.0, 20.0, 2.0, 0.1, np.nan, 4.0]
    bins = nees_by_span(spans, values)
    assert [b["span_s"] for b in bins] == [[0.0, 1.0], [1.0, 10.0], [100.0, None]]
    assert [b["count"] for b in bins] == [2, 2, 1] and bins[1]["undefined"] == 1
    assert bins[0]["in_interval_fraction"] == 0.5 and bins[0]["above_fraction"] == 0.5
    assert bins[1]["in_interval_fraction"] == 0.5 and bins[1]["above_fraction"] == 0.0
    assert bins[1]["below_fraction"] == 0.5  # 0.1 lies below the interval
    assert bins[2]["mean"] == 4.0
    json.dumps(bins, allow_nan=False)
    with pytest.raises(RelationsError):
        nees_by_span([1.0, 2.0], [1.0])


def test_a_tum_file_of_a_tilted_3d_trajectory_reads_its_heading(tmp_path):
    """A 3-D tool's TUM file (orientations with roll and pitch, quaternions not of unit
    length) reads as the heading of each rotation (scipy's z-y-x yaw); a zero quaternion is
    a one-line error naming its pose."""
    from scipy.spatial.transform import Rotation

    from slam.io.outputs import TrajectoryError

    rng = np.random.default_rng(4)
    euler_zyx = np.column_stack(
        (rng.uniform(-np.pi, np.pi, 20), rng.uniform(-0.3, 0.3, 20), rng.uniform(-0.3, 0.3, 20))
    )
    q = Rotation.from_euler("ZYX", euler_zyx).as_quat() * rng.uniform(0.5, 2.0, (20, 1))
    rows = np.column_stack((np.arange(20.0), rng.normal(size=(20, 3)), q))
    path = tmp_path / "tilted.tum"
    np.savetxt(path, rows)
    stamps, poses = read_tum(path)
    np.testing.assert_allclose(stamps, np.arange(20.0))
    np.testing.assert_allclose(poses[:, :2], rows[:, 1:3])
    # the same angle: compared through its sine and cosine (wrapping at ±pi)
    np.testing.assert_allclose(np.cos(poses[:, 2]), np.cos(euler_zyx[:, 0]), atol=1e-12)
    np.testing.assert_allclose(np.sin(poses[:, 2]), np.sin(euler_zyx[:, 0]), atol=1e-12)
    rows[3, 4:8] = 0.0
    np.savetxt(path, rows)
    with pytest.raises(TrajectoryError, match=r"pose 4 \(t = 3\) has a zero quaternion"):
        read_tum(path)
