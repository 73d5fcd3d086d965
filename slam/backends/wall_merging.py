"""Which landmarks of a map are one wall: after a loop closes, a revisited wall that became a
new landmark while the drift was large lies where the old one is."""

from __future__ import annotations

import numpy as np

from features import wrap_angle
from slam.backends.options import GraphConfig
from slam.core.extents import Extents
from slam.core.models import line_as_seen_by
from slam.core.statistics import chi2_quantile


def same_walls(
    lines, line_covs, refs, extents: Extents, merged: dict, options: GraphConfig, joint
) -> list[tuple[int, int]]:
    """The pairs (kept i, joined j), i < j, of landmarks (``lines`` in their local forms about
    ``refs``) that are one wall: both known to ``options.merge_sd`` (d in m, alpha in rad; a
    young landmark's wide marginal passes the gate with any wall near it), neither already in
    ``merged`` (joined -> kept) nor in an earlier pair, j as i sees it
    (:func:`slam.core.models.line_as_seen_by`) within 0.1 rad and 0.5 m of i, their mapped
    segments overlapping or within ``options.merge_gap`` along the line (:func:`overlap`), and
    their difference within the ``options.merge_probability`` chi-square gate (2 dof) of their
    joint marginal ``joint(i, j)`` (4, 4)."""
    n = len(extents)
    if n < 2:
        return []
    lines = np.array(lines[:n])
    refs = np.asarray(refs, dtype=float)[:n]
    sd = np.sqrt(np.array([np.diag(c) for c in line_covs[:n]]))  # (n, 2): alpha, d
    sure = (sd[:, 0] <= options.merge_sd[1]) & (sd[:, 1] <= options.merge_sd[0])
    joined = dict(merged)
    live = np.array([j not in joined for j in range(n)]) & sure
    candidates = np.triu(live[:, None] & live[None, :], 1)
    gate = chi2_quantile(options.merge_probability, 2)
    pairs = []
    for i, j in zip(*np.nonzero(candidates), strict=True):
        i, j = int(i), int(j)
        seen, J_b = line_as_seen_by(lines[i], refs[i], lines[j], refs[j])
        e = np.array([wrap_angle(lines[i, 0] - seen[0]), lines[i, 1] - seen[1]])
        if not (abs(e[0]) < 0.1 and abs(e[1]) < 0.5):
            continue
        if j in joined or i in joined or not overlap(extents, lines, refs, i, j, options.merge_gap):
            continue
        P = joint(i, j)
        J = np.hstack((np.eye(2), -J_b))
        S = J @ P @ J.T
        try:
            d2 = float(e @ np.linalg.solve(S, e))
        except np.linalg.LinAlgError:
            continue
        if d2 <= gate:
            joined[j] = i
            pairs.append((i, j))
    return pairs


def overlap(extents: Extents, lines, refs, i: int, j: int, gap: float) -> bool:
    """Whether landmark j's mapped segment, projected on landmark i's line, overlaps i's or
    lies within ``gap`` (m) of it (both extents about their own reference points)."""
    segment = extents.segment(j, lines[j], refs[j]) - refs[i]
    alpha = lines[i][0]
    u = np.array([-np.sin(alpha), np.cos(alpha)])
    t = segment @ u
    lo, hi = extents.lo[i], extents.hi[i]
    return bool(max(lo, t.min()) - min(hi, t.max()) <= gap)
