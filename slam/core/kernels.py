"""Compiled inner loops of the SLAM back end (numba, cached on disk).

A landmark is held in its own local form: the line ``(alpha, d)`` about its reference point
``p`` (``n . (x - p) = d``, ``n = (cos alpha, sin alpha)``), which is the world form of the line
in the world moved by ``-p``. So every kernel that reads landmarks takes their reference points
``refs`` (L, 2) and moves the robot (and the observed end points) by ``-p`` for each: the
arithmetic sees only positions relative to the wall, whatever the world origin.

The measurement model lives here once (:func:`observe`): :func:`slam.core.models.observe_line` and
``observe_lines`` call it, and so do the association's gating loop, which evaluates every
(line, landmark) pair of a scan — a few hundred small 2x2 problems that cost far more in numpy
call overhead than in arithmetic — and :func:`stacked_observation`, every estimator's stacked
linearisation. The EKF's update (:func:`joseph_update`) and its checks
(:func:`covariance_fault`, :func:`state_fault`) are here for the same reason: small matrices,
many calls.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from features._kernels import _wrap  # the one compiled angle wrap, to (-pi, pi]


@njit(cache=True)
def observe(x, y, th, lx, ly, lth, alpha_w, d_w, H_pose, H_line):
    """World line -> sensor line for the robot pose (x, y, th) and the mount (lx, ly, lth).

    ``alpha_s = alpha_w - theta_s``, ``d_s = d_w - (x_s cos alpha_w + y_s sin alpha_w)``; where
    ``d_s < 0`` the line is reported as ``(alpha_s + pi, -d_s)`` and the d-rows of the
    Jacobians flip sign. Fills ``H_pose`` (2, 3) and ``H_line`` (2, 2); returns (alpha_s, d_s).
    """
    c = math.cos(th)
    s = math.sin(th)
    xs = x + c * lx - s * ly
    ys = y + s * lx + c * ly
    dxs = -s * lx - c * ly  # d x_s / d theta
    dys = c * lx - s * ly  # d y_s / d theta
    ca = math.cos(alpha_w)
    sa = math.sin(alpha_w)
    alpha_s = alpha_w - th - lth
    d_s = d_w - (xs * ca + ys * sa)
    sign = 1.0
    if d_s < 0.0:
        alpha_s += math.pi
        d_s = -d_s
        sign = -1.0
    H_pose[0, 0] = 0.0
    H_pose[0, 1] = 0.0
    H_pose[0, 2] = -1.0
    H_pose[1, 0] = -ca * sign
    H_pose[1, 1] = -sa * sign
    H_pose[1, 2] = -(dxs * ca + dys * sa) * sign
    H_line[0, 0] = 1.0
    H_line[0, 1] = 0.0
    H_line[1, 0] = (xs * sa - ys * ca) * sign
    H_line[1, 1] = sign
    return _wrap(alpha_s), d_s


@njit(cache=True)
def observe_many(pose, lines, mount, refs):
    """:func:`observe` for (L, 2) landmarks about their reference points ``refs`` (L, 2): z
    (L, 2), H_pose (L, 2, 3), H_line (L, 2, 2)."""
    m = lines.shape[0]
    z = np.empty((m, 2))
    H_pose = np.empty((m, 2, 3))
    H_line = np.empty((m, 2, 2))
    for j in range(m):
        a, d = observe(
            pose[0] - refs[j, 0],
            pose[1] - refs[j, 1],
            pose[2],
            mount[0],
            mount[1],
            mount[2],
            lines[j, 0],
            lines[j, 1],
            H_pose[j],
            H_line[j],
        )
        z[j, 0] = a
        z[j, 1] = d
    return z, H_pose, H_line


@njit(cache=True)
def other_form_faces(alpha_meas, alpha_hat):
    """Whether a prediction ``(alpha_hat, d_hat)`` is to be compared with a measured line in
    its other normal form ``(alpha_hat + pi, -d_hat)``: the form whose angle is the nearer to
    the measured one. The two describe one line (eq. 1); :func:`observe` reports
    ``d >= 0``, which flips the angle by pi where the predicted sensor crosses the line, so
    near ``d = 0`` (the robot in a doorway, its sensor a few centimetres from the wall's
    plane) a prediction on the other side would miss the measurement by pi. The graph's error
    faces the measurement, so that it runs smoothly through ``d = 0`` while an optimiser's
    iterate crosses the plane; the gate and the EKF read the reported form, so a pairing
    whose prediction lies across the plane from its measurement is refused."""
    return abs(_wrap(alpha_meas - alpha_hat)) > 0.5 * math.pi


@njit(cache=True)
def observe_facing(pose, lines, mount, z, refs):
    """:func:`observe_many` for (k, 2) landmarks, each prediction in the normal form that faces
    its measured line ``z`` (k, 2) (:func:`other_form_faces`: a flipped form has its angle plus pi,
    wrapped, its d and the d-rows of its Jacobians negated)."""
    z_hat, H_pose, H_line = observe_many(pose, lines, mount, refs)
    for j in range(z_hat.shape[0]):
        if other_form_faces(z[j, 0], z_hat[j, 0]):
            z_hat[j, 0] = _wrap(z_hat[j, 0] + math.pi)
            z_hat[j, 1] = -z_hat[j, 1]
            for c in range(3):
                H_pose[j, 1, c] = -H_pose[j, 1, c]
            for c in range(2):
                H_line[j, 1, c] = -H_line[j, 1, c]
    return z_hat, H_pose, H_line


@njit(cache=True)
def stacked_observation(x, offset, ids, slot, n_cols, z, R_blocks, z_extra, mount, jac_lines, refs):
    """The stacked observation of k lines ``z`` (k, 2) of landmarks ``ids`` (k,) in the state
    ``x`` (pose first, landmark j at ``offset + 2 j``): the prediction ``z_hat`` (k, 2) plus
    ``z_extra`` (k, 2) (what the caller's other states add), the innovation ``nu`` (2k,) with
    the angles wrapped, ``H`` (2k, n_cols) with the pose in columns 0-2 and landmark ``ids[i]``
    in columns ``offset + 2 slot[i]`` (other columns zero, for the caller's states), and the
    block-diagonal ``R`` (2k, 2k). With ``jac_lines`` (k, 2) non-empty the Jacobians are taken
    at those lines (first estimates) instead of the current ones. ``refs`` (L, 2): every
    landmark's reference point."""
    k = ids.size
    z_hat = np.empty((k, 2))
    nu = np.empty(2 * k)
    H = np.zeros((2 * k, n_cols))
    R = np.zeros((2 * k, 2 * k))
    H_pose = np.empty((2, 3))
    H_line = np.empty((2, 2))
    fej = jac_lines.shape[0] > 0
    for i in range(k):
        j = offset + 2 * ids[i]
        xr = x[0] - refs[ids[i], 0]
        yr = x[1] - refs[ids[i], 1]
        a, d = observe(xr, yr, x[2], mount[0], mount[1], mount[2], x[j], x[j + 1], H_pose, H_line)
        if fej:
            observe(
                xr,
                yr,
                x[2],
                mount[0],
                mount[1],
                mount[2],
                jac_lines[i, 0],
                jac_lines[i, 1],
                H_pose,
                H_line,
            )
        z_hat[i, 0] = a + z_extra[i, 0]
        z_hat[i, 1] = d + z_extra[i, 1]
        nu[2 * i] = _wrap(z[i, 0] - z_hat[i, 0])
        nu[2 * i + 1] = z[i, 1] - z_hat[i, 1]
        c = offset + 2 * slot[i]
        for r in range(2):
            for q in range(3):
                H[2 * i + r, q] = H_pose[r, q]
            H[2 * i + r, c] = H_line[r, 0]
            H[2 * i + r, c + 1] = H_line[r, 1]
            R[2 * i + r, 2 * i] = R_blocks[i, r, 0]
            R[2 * i + r, 2 * i + 1] = R_blocks[i, r, 1]
    return z_hat, nu, H, R


@njit(cache=True)
def compatibility(
    pose, P, z, R, ends, lines, lo, hi, mount, max_gap, max_offset, sigmas, offset, refs
):
    """Individual compatibility of m observed lines with L landmarks (landmark j's state starts
    at ``offset + 2 j``; its line, its extent ``[lo, hi]`` and the end points ``ends`` (m, 2, 2,
    world) are taken about its reference point ``refs[j]``).

    Returns (gated (m, L), raw (m, L)): the Mahalanobis distance of the (alpha, d) innovation
    with ``S = J Sigma J^T + R`` (J = [H_pose | H_line], Sigma the pose-and-landmark block of P),
    and the same with inf where the overlap or offset rule fails (see slam.frontend.association).
    """
    m = z.shape[0]
    L = lines.shape[0]
    gated = np.full((m, L), np.inf)
    raw = np.full((m, L), np.inf)
    z_hat, H_pose, H_line = observe_many(pose, lines, mount, refs)
    J = np.zeros((2, 5))
    idx = np.empty(5, dtype=np.int64)
    idx[0] = 0
    idx[1] = 1
    idx[2] = 2
    for j in range(L):
        a_hat = z_hat[j, 0]
        d_hat = z_hat[j, 1]
        idx[3] = offset + 2 * j
        idx[4] = offset + 1 + 2 * j
        for r in range(2):
            for c in range(3):
                J[r, c] = H_pose[j, r, c]
            J[r, 3] = H_line[j, r, 0]
            J[r, 4] = H_line[j, r, 1]
        # HPH = J Sigma J^T, shared by every line
        h00 = 0.0
        h01 = 0.0
        h11 = 0.0
        for a in range(5):
            for b in range(5):
                p = P[idx[a], idx[b]]
                h00 += J[0, a] * p * J[0, b]
                h01 += J[0, a] * p * J[1, b]
                h11 += J[1, a] * p * J[1, b]
        ca = math.cos(lines[j, 0])
        sa = math.sin(lines[j, 0])
        var_line = (
            ca * ca * P[0, 0] + 2.0 * ca * sa * P[0, 1] + sa * sa * P[1, 1] + P[idx[4], idx[4]]
        )
        for i in range(m):
            s00 = h00 + R[i, 0, 0]
            s01 = h01 + R[i, 0, 1]
            s11 = h11 + R[i, 1, 1]
            det = s00 * s11 - s01 * s01
            if not det > 0.0:
                continue
            na = _wrap(z[i, 0] - a_hat)
            nd = z[i, 1] - d_hat
            d2 = (s11 * na * na - 2.0 * s01 * na * nd + s00 * nd * nd) / det
            raw[i, j] = d2
            # overlap rule: the segment's interval along the landmark's direction (-sin, cos)
            ex0 = ends[i, 0, 0] - refs[j, 0]
            ey0 = ends[i, 0, 1] - refs[j, 1]
            ex1 = ends[i, 1, 0] - refs[j, 0]
            ey1 = ends[i, 1, 1] - refs[j, 1]
            t0 = -sa * ex0 + ca * ey0
            t1 = -sa * ex1 + ca * ey1
            if t0 > t1:
                t0, t1 = t1, t0
            if max(lo[j] - t1, t0 - hi[j]) > max_gap:
                continue
            # offset rule: both end points near the line, within max_offset + sigmas * sd, sd
            # from the pose (position, and heading at the point's range) and the landmark (d, and
            # alpha at the point's distance t along the line)
            ok = True
            for k in range(2):
                ex = ex0 if k == 0 else ex1
                ey = ey0 if k == 0 else ey1
                off = abs(ex * ca + ey * sa - lines[j, 1])
                reach2 = (ends[i, k, 0] - pose[0]) ** 2 + (ends[i, k, 1] - pose[1]) ** 2
                t = t0 if k == 0 else t1
                var = var_line + reach2 * P[2, 2] + t * t * P[idx[3], idx[3]]
                if off > max_offset + sigmas * math.sqrt(var):
                    ok = False
            if ok:
                gated[i, j] = d2
    return gated, raw


@njit(cache=True)
def _extend_joint(S_all, nu_all, idx, L, w, first, row, total):
    """Append the pairing whose rows in ``S_all`` / ``nu_all`` start at ``row`` as rows
    ``first`` and ``first + 1`` of the Cholesky factor ``L`` of the set's block (rows before
    ``first`` hold the set so far, Cholesky–Banachiewicz: a row reads only the rows above it)
    and of ``w = L⁻¹ nu``; returns the set's joint distance, ``total`` (the set's so far) plus
    the two new ``w²`` — inf when the block is not positive definite."""
    for t in range(2):
        i = first + t
        idx[i] = row + t
        for j in range(i + 1):
            s = S_all[idx[i], idx[j]]
            for q in range(j):
                s -= L[i, q] * L[j, q]
            if i == j:
                if not s > 0.0:
                    return np.inf
                L[i, i] = math.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
    for t in range(2):
        i = first + t
        s = nu_all[idx[i]]
        for q in range(i):
            s -= L[i, q] * w[q]
        w[i] = s / L[i, i]
        total += w[i] * w[i]
    return total if math.isfinite(total) else np.inf


@njit(cache=True)
def jcbb_search(S_all, nu_all, cand_rows, n_cand, thresholds, whole=True, budget=-1):
    """Joint compatibility branch and bound over m lines: line i may pair with its candidates
    ``0 .. n_cand[i] - 1``, whose rows in the stacked ``nu_all`` / ``S_all`` start at
    ``cand_rows[i, c]``, or stay unpaired. ``thresholds`` (m + 1,), non-decreasing: the gate of
    a set of p pairings on its distance ``nuᵀ S⁻¹ nu`` over their block. ``whole``: a set is
    jointly compatible when its own distance passes its gate, whatever the distances of its
    subsets (which sets count does not depend on the order of the lines); otherwise, as the
    textbook search, when it and every prefix in line order pass theirs. Returns ``(chosen,
    complete)``: (m,) the chosen candidate of each line (-1: unpaired) of the largest compatible
    set, the smallest distance among equals, the first found in the order candidates first (as
    given), unpaired last; and False where the search stopped after ``budget`` joint tests
    (-1: no limit) with ``chosen`` the best set found so far.

    Depth first with an explicit stack; a branch ends where its distance exceeds the gate of
    the largest set it can still reach (with ``whole``; the distance only grows as pairings
    are added) or of its own size (without), or where it cannot beat the best set. The set's
    Cholesky factor grows by two rows per pairing, so each test costs the new rows only, with
    the arithmetic of a factorisation from scratch (the same bits)."""
    m = n_cand.size
    k = 2 * m
    L = np.zeros((k, k))
    w = np.zeros(k)
    idx = np.zeros(k, dtype=np.int64)
    chosen = np.full(m, -1, dtype=np.int64)
    best = np.full(m, -1, dtype=np.int64)
    best_n = 0
    best_d2 = np.inf
    option = np.zeros(m + 1, dtype=np.int64)  # the next option to try at each line
    n_at = np.zeros(m + 1, dtype=np.int64)  # pairings in the set when line i is reached
    d2_at = np.zeros(m + 1)  # and their joint distance
    i = 0
    entering = True
    tests = 0
    while i >= 0:
        p = n_at[i]
        d2 = d2_at[i]
        if entering:
            entering = False
            if i == m:
                if d2 > thresholds[p]:
                    i -= 1  # not compatible as a whole
                    continue
                if p > best_n or (p == best_n and d2 < best_d2):
                    best[:] = chosen
                    best_n = p
                    best_d2 = d2
                i -= 1
                continue
            bound = p + (m - i)
            if bound < best_n or (bound == best_n and d2 >= best_d2):
                i -= 1  # cannot beat the best set (the joint distance only grows)
                continue
            option[i] = 0
        c = option[i]
        option[i] = c + 1
        if c < n_cand[i]:
            tests += 1
            if budget >= 0 and tests > budget:
                return best, False
            value = _extend_joint(S_all, nu_all, idx, L, w, 2 * p, cand_rows[i, c], d2)
            # with whole: a set reached from here has at most p + 1 + (m - i - 1) pairings and
            # a joint distance of at least this one
            if value <= thresholds[p + (m - i) if whole else p + 1]:
                chosen[i] = c
                n_at[i + 1] = p + 1
                d2_at[i + 1] = value
                i += 1
                entering = True
        elif c == n_cand[i]:
            if p + (m - i - 1) >= best_n:  # line i unpaired
                chosen[i] = -1
                n_at[i + 1] = p
                d2_at[i + 1] = d2
                i += 1
                entering = True
        else:
            i -= 1
    return best, True


@njit(cache=True)
def covariance_fault(C):
    """What is wrong with the small covariance ``C`` (n, n): 0 nothing, 1 not finite, 2 not
    symmetric (``|C - Cᵀ| <= 1e-15 + 1e-9 |Cᵀ|`` elementwise fails), 3 not positive
    semi-definite (its least eigenvalue below ``-1e-12 max(1, max |C|)``)."""
    n = C.shape[0]
    scale = 1.0
    for i in range(n):
        for j in range(n):
            if not math.isfinite(C[i, j]):
                return 1
            scale = max(scale, abs(C[i, j]))
    for i in range(n):
        for j in range(n):
            if abs(C[i, j] - C[j, i]) > 1e-15 + 1e-9 * abs(C[j, i]):
                return 2
    sym = 0.5 * (C + C.T)
    if np.linalg.eigvalsh(sym)[0] < -1e-12 * scale:
        return 3
    return 0


@njit(cache=True)
def joseph_update(x, P, cols, H, R, nu, frozen_from, P_new):
    """The EKF update of ``(x, P)`` (n,) / (n, n) by the innovation ``nu`` (m,) with the
    Jacobian ``H`` (m, c) on the columns ``cols`` (c,) of the state and the noise ``R``:
    ``S = H P_cc Hᵀ + R`` (symmetrised), ``K = P Hᵀ S⁻¹`` with the rows from ``frozen_from``
    on zeroed (states that are considered, not estimated), ``x + K nu`` and the Joseph form
    ``P - K H P - (K H P)ᵀ + K S Kᵀ``, written ``P - (A + Aᵀ)`` with ``A = K (H P - S Kᵀ / 2)``
    (one matrix product; exactly symmetric when ``P`` is), into ``P_new`` (n, n), which must
    not be ``P``: no n × n array is made but ``A``. Returns ``(x_new, P_new, K, nis, ok)``;
    when S is not positive definite ``ok`` is False and the rest is meaningless (the inputs,
    an empty gain and an infinite NIS)."""
    n = x.size
    m = nu.size
    c = cols.size
    PHt = np.zeros((n, m))
    for i in range(n):
        for q in range(c):
            p = P[i, cols[q]]
            if p != 0.0:
                for a in range(m):
                    PHt[i, a] += p * H[a, q]
    S = np.empty((m, m))
    for a in range(m):
        for b in range(m):
            s = R[a, b]
            for q in range(c):
                s += H[a, q] * PHt[cols[q], b]
            S[a, b] = s
    S = 0.5 * (S + S.T)
    L = np.zeros((m, m))  # Cholesky factor of S
    for i in range(m):
        for j in range(i + 1):
            s = S[i, j]
            for q in range(j):
                s -= L[i, q] * L[j, q]
            if i == j:
                if not s > 0.0:
                    return x, P, np.zeros((0, m)), np.inf, False
                L[i, i] = math.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
    S_inv = np.zeros((m, m))  # S⁻¹ = L⁻ᵀ L⁻¹, column by column
    for col in range(m):
        w = np.zeros(m)
        for i in range(m):  # L w = e_col
            s = 1.0 if i == col else 0.0
            for q in range(i):
                s -= L[i, q] * w[q]
            w[i] = s / L[i, i]
        for i in range(m - 1, -1, -1):  # Lᵀ v = w
            s = w[i]
            for q in range(i + 1, m):
                s -= L[q, i] * S_inv[q, col]
            S_inv[i, col] = s / L[i, i]
    K = PHt @ S_inv
    K[frozen_from:] = 0.0
    x_new = x + K @ nu
    A = K @ (PHt.T - 0.5 * (S @ K.T))  # (n, n), one matrix product
    for i in range(n):  # P - (A + Aᵀ), row by row (the sum is the same both ways round)
        for j in range(n):
            P_new[i, j] = P[i, j] - (A[i, j] + A[j, i])
    nis = 0.0
    for a in range(m):
        for b in range(m):
            nis += nu[a] * S_inv[a, b] * nu[b]
    return x_new, P_new, K, nis, True


@njit(cache=True)
def state_fault(x, P):
    """What is wrong with an updated state: 0 nothing, 1 a non-finite value, 2 a variance
    below ``-1e-12 max(1, max |diag P|)``."""
    n = x.size
    for i in range(n):
        if not math.isfinite(x[i]):
            return 1
        for j in range(n):
            if not math.isfinite(P[i, j]):
                return 1
    scale = 1.0
    for i in range(n):
        scale = max(scale, abs(P[i, i]))
    for i in range(n):
        if P[i, i] < -1e-12 * scale:
            return 2
    return 0
