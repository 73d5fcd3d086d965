"""The error of the reference relations themselves, estimated from the data.

The relations of Kümmerle et al. (:mod:`slam.evaluation.relations`) are the best relative poses
their authors could make, not the truth: a relation's error against them is the estimate's
error *and* the reference's. Where the reference's own error is as large as the estimate's,
no honest estimate can score well on them, and its relative-pose NEES against them is high
because the reference is uncertain, not because the estimate claims too much.

Three independent measurements ``a``, ``b``, ``c`` of the same quantities give each one's
error variance from the variances of their pairwise differences alone (Grubbs' method, the
"three-cornered hat" of clock metrology: Grubbs, "On estimating precision of measuring
instruments and product variability", J. Am. Stat. Assoc. 43, 1948)::

    var(a) = (V(a−b) + V(a−c) − V(b−c)) / 2,  and the same for b and c by symmetry.

For the relations spanning less than a second, the three are the reference, the wheel
odometry and a scan match of the two scans alone (none of them made by the mapping). The
method assumes their errors independent. An error that two of them share moves the figures:
``var(a)`` comes out as ``var(a) + cov(b, c) − cov(a, b) − cov(a, c)``, so an error the
odometry and the scan match share (a match seeded with the odometry keeps some of the seed's
error where the scans constrain it weakly) is counted to the reference, and one the reference
and the scan match share is counted to the odometry. The figures are estimates under that
assumption, not bounds. (A negative estimate says that it fails for that quantity.)

:func:`nees_with_reference` is the relative-pose NEES of :func:`relative_nees` with the
reference's own covariance added to the estimate's: the consistency of an estimate against a
reference that is itself uncertain.
"""

from __future__ import annotations

import numpy as np

from features import LineslamError
from slam.evaluation.relations import pose_difference, relative_nees


class ReferenceNoiseError(LineslamError):
    """Too few or mismatched measurements for the three-cornered hat."""


def three_cornered_hat(
    d_ab: np.ndarray, d_ac: np.ndarray, d_bc: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each measurement's error variance (per column) from the differences ``a − b``,
    ``a − c`` and ``b − c`` (N, k) of N triples of measurements (Grubbs' method, module
    docstring; sample variances with N − 1)."""
    d = [np.asarray(x, dtype=float) for x in (d_ab, d_ac, d_bc)]
    if not (d[0].shape == d[1].shape == d[2].shape) or d[0].ndim != 2 or len(d[0]) < 3:
        raise ReferenceNoiseError(
            "the three-cornered hat needs three (N, k) differences with N >= 3, got "
            + ", ".join(str(x.shape) for x in d)
        )
    v_ab, v_ac, v_bc = (np.var(x, axis=0, ddof=1) for x in d)
    return (v_ab + v_ac - v_bc) / 2.0, (v_ab + v_bc - v_ac) / 2.0, (v_ac + v_bc - v_ab) / 2.0


def reference_noise(reference: np.ndarray, odometry: np.ndarray, matched: np.ndarray) -> dict:
    """The error variances (x, y: m², θ: rad²) of the reference relative poses and of two
    independent measurements of them, the odometry's and the scan matcher's (each (N, 3) in
    the frame of the pose at t1), by :func:`three_cornered_hat`."""
    ref, odo, icp = (np.asarray(x, dtype=float) for x in (reference, odometry, matched))
    var_ref, var_odo, var_icp = three_cornered_hat(
        pose_difference(ref, odo), pose_difference(ref, icp), pose_difference(odo, icp)
    )
    return {
        "count": len(ref),
        "variance": {"reference": var_ref, "odometry": var_odo, "scan_matching": var_icp},
    }


def nees_with_reference(
    reference_delta: np.ndarray,
    est_delta: np.ndarray,
    covs: np.ndarray,
    reference_variance: np.ndarray,
) -> np.ndarray:
    """(N,) relative-pose NEES of the estimates against the reference with the reference's
    own error (variances (3,), x, y, θ; a negative one counts as 0) added to each estimate's
    covariance (N, 3, 3)."""
    R = np.diag(np.clip(np.asarray(reference_variance, dtype=float), 0.0, None))
    return relative_nees(reference_delta, est_delta, np.asarray(covs, dtype=float) + R)
