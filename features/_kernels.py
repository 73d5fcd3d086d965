"""Compiled inner loops of the line extractor (numba, cached on disk).

Every maths routine of the extractor that runs per point lives here exactly once and serves
every caller: :func:`features.fit_line` fits one segment with :func:`fit_segments`,
:func:`features.extract_lines` fits all segments of a scan with the same kernel. Segments are
given as half-open index ranges ``[starts[j], ends[j])`` into flat per-point arrays.

Why numba: a numpy pipeline that batches the Gauss-Newton fits and the split recursion across
segments spends its time in the per-call overhead of a hundred or more small array operations
per scan (such a plain numpy polar-fit pipeline was measured at ~800 scans/s on this kind of
scan), far below the 3,000 scans/s target that ``benchmarks/bench_features.py`` checks. These
loops are short, read like the equations, and compile once (``cache=True`` keeps the machine
code between processes).

Status codes returned by the fit: ``features.fit_status.FIT_*``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from features.fit_status import (
    FIT_DEGENERATE,
    FIT_INVISIBLE,
    FIT_NOT_CONVERGED,
    FIT_OK,
    MIN_COS_INCIDENCE,
)

_TWO_PI = 2.0 * math.pi


@njit(cache=True)
def _wrap(a):
    w = math.pi - ((math.pi - a) % _TWO_PI)
    return w + _TWO_PI if w <= -math.pi else w  # rounding may land on -pi: that is +pi


@njit(cache=True)
def _pca_line(phi, r, s, e):
    """Total-least-squares line through the Cartesian points: the PCA initial guess of sec. 2.1.

    Minimises sum (x_i cos a + y_i sin a - d)^2; the normal is the minor principal axis.
    Returns (alpha, d, spread) with d >= 0; ``spread`` is the principal extent (m^2) that lets the
    caller recognise points that all lie on one ray through the sensor.
    """
    n = e - s
    # one pass of raw moments; centring them afterwards loses at most ~5 of 16 digits for a
    # short segment far away, ample for a starting point that Gauss-Newton then refines
    sx = 0.0
    sy = 0.0
    sxx = 0.0
    syy = 0.0
    sxy = 0.0
    for i in range(s, e):
        xi = r[i] * math.cos(phi[i])
        yi = r[i] * math.sin(phi[i])
        sx += xi
        sy += yi
        sxx += xi * xi
        syy += yi * yi
        sxy += xi * yi
    mx = sx / n
    my = sy / n
    sxx -= n * mx * mx
    syy -= n * my * my
    sxy -= n * mx * my
    sxx = max(sxx, 0.0)
    syy = max(syy, 0.0)
    alpha = 0.5 * math.atan2(-2.0 * sxy, syy - sxx)
    d = mx * math.cos(alpha) + my * math.sin(alpha)
    if d < 0.0:
        alpha += math.pi
        d = -d
    return _wrap(alpha), d, sxx + syy


@njit(cache=True)
def _normal_equations(phi, r, s, e, alpha, d):
    """Accumulate H^T H and H^T (r_m - r_j) of eqs. 7-9 at (alpha, d).

    H rows (eq. 8): [d sin(alpha - phi_i) / cos^2(alpha - phi_i), 1 / cos(alpha - phi_i)].
    Returns (A11, A12, A22, g1, g2, sum of squared residuals, min cos(alpha - phi_i)).
    """
    a11 = 0.0
    a12 = 0.0
    a22 = 0.0
    g1 = 0.0
    g2 = 0.0
    sse = 0.0
    cmin = 1.0
    for i in range(s, e):
        c = math.cos(alpha - phi[i])
        if c < cmin:
            cmin = c
        if c <= 0.0:
            continue
        h2 = 1.0 / c
        h1 = d * math.sin(alpha - phi[i]) * h2 * h2
        res = r[i] - d * h2  # r_m - r_j, eq. 7
        a11 += h1 * h1
        a12 += h1 * h2
        a22 += h2 * h2
        g1 += h1 * res
        g2 += h2 * res
        sse += res * res
    return a11, a12, a22, g1, g2, sse, cmin


@njit(cache=True)
def _fit_one(phi, r, s, e, sigma_r, tol, max_iter):
    """Polar line fit of one segment: PCA start, Gauss-Newton (eqs. 7-10), covariance (eq. 11).

    ``max_iter = 0`` is the *quick fit* used for segmentation decisions: the PCA line with the
    eq. 11 covariance evaluated there (status OK if the geometry allows it).
    """
    n = e - s
    alpha, d, spread = _pca_line(phi, r, s, e)
    # Points on a single ray through the sensor: d ~ 0 relative to the extent of the points.
    if d * d <= 1e-18 * max(spread, 1e-300) or spread <= 0.0:
        return alpha, d, 0.0, 0.0, 0.0, 0.0, FIT_DEGENERATE, 0
    converged = max_iter == 0
    iters = 0
    while True:
        # eqs. 7-8 at the current estimate; once converged these give eq. 11 at the solution
        a11, a12, a22, g1, g2, sse, cmin = _normal_equations(phi, r, s, e, alpha, d)
        if cmin <= MIN_COS_INCIDENCE:
            return alpha, d, 0.0, 0.0, 0.0, 0.0, FIT_INVISIBLE, iters
        det = a11 * a22 - a12 * a12
        if not det > 1e-14 * a11 * a22:
            return alpha, d, 0.0, 0.0, 0.0, 0.0, FIT_DEGENERATE, iters
        if converged or iters >= max_iter:
            break
        iters += 1
        # eq. 9: delta b = (H^T H)^-1 H^T (r_m - r_j), the 2x2 inverse written out
        dalpha = (a22 * g1 - a12 * g2) / det
        dd = (a11 * g2 - a12 * g1) / det
        # eq. 10, with step halving if the step would put a beam behind the line
        step = 1.0
        for _ in range(30):
            alpha_new = alpha + step * dalpha
            d_new = d + step * dd
            ok = True
            for i in range(s, e):
                if d_new * math.cos(alpha_new - phi[i]) <= 0.0:
                    ok = False
                    break
            if ok:
                break
            step *= 0.5
        if not ok:
            return alpha, d, 0.0, 0.0, 0.0, 0.0, FIT_INVISIBLE, iters
        alpha = alpha_new
        d = d_new
        if d < 0.0:  # the same line as (alpha + pi, -d): keep d >= 0
            alpha += math.pi
            d = -d
        alpha = _wrap(alpha)
        converged = abs(step * dalpha) < tol and abs(step * dd) < tol * (1.0 + d)
    status = FIT_OK if converged else FIT_NOT_CONVERGED
    # eq. 11 at the solution: cov = sigma_r^2 (H^T H)^-1
    if sigma_r < 0.0:  # estimate sigma_r from the residuals (n > 2 is checked by the caller)
        sigma_r = math.sqrt(sse / (n - 2)) if n > 2 else 0.0
    var = sigma_r * sigma_r
    return alpha, d, var * a22 / det, -var * a12 / det, var * a11 / det, sigma_r, status, iters


@njit(cache=True)
def fit_segments(phi, r, starts, ends, sigma_r, tol, max_iter):
    """Fit every segment; returns alpha, d, cov (m, 2, 2), sigma_r used, status, iterations.

    ``sigma_r < 0`` asks for sigma_r to be estimated from each segment's residuals.
    """
    m = starts.size
    alpha = np.empty(m)
    d = np.empty(m)
    cov = np.zeros((m, 2, 2))
    sig = np.empty(m)
    status = np.empty(m, dtype=np.int64)
    iters = np.empty(m, dtype=np.int64)
    for j in range(m):
        fit = _fit_one(phi, r, starts[j], ends[j], sigma_r, tol, max_iter)
        _store_fit(j, fit, alpha, d, cov, sig, status)
        iters[j] = fit[7]
    return alpha, d, cov, sig, status, iters


@njit(cache=True)
def split_runs(x, y, run_starts, run_ends, threshold, min_points):
    """Iterative end-point split of every run (depth-first with an explicit stack).

    A piece ``[s, e)`` with at least ``min_points`` points is split at the point farthest from
    the chord through its end points when that distance exceeds ``threshold``; the farthest
    point starts the right-hand piece, so every point stays in exactly one piece. Pieces come out
    in scan order. Returns (starts, ends).
    """
    n_max = x.size + run_starts.size
    out_s = np.empty(n_max, dtype=np.int64)
    out_e = np.empty(n_max, dtype=np.int64)
    stack_s = np.empty(n_max, dtype=np.int64)
    stack_e = np.empty(n_max, dtype=np.int64)
    n_out = 0
    for k in range(run_starts.size):
        top = 0
        stack_s[0] = run_starts[k]
        stack_e[0] = run_ends[k]
        top = 1
        while top > 0:
            top -= 1
            s = stack_s[top]
            e = stack_e[top]
            best = -1
            if e - s >= max(min_points, 3):
                x0 = x[s]
                y0 = y[s]
                dx = x[e - 1] - x0
                dy = y[e - 1] - y0
                norm = math.sqrt(dx * dx + dy * dy)
                best_dist = threshold
                for i in range(s + 1, e - 1):
                    if norm > 0.0:
                        dist = abs(dx * (y[i] - y0) - dy * (x[i] - x0)) / norm
                    else:
                        dist = math.hypot(x[i] - x0, y[i] - y0)
                    if dist > best_dist:
                        best_dist = dist
                        best = i
            if best < 0:
                out_s[n_out] = s
                out_e[n_out] = e
                n_out += 1
            else:
                # push the right piece first so the left one is emitted first (scan order)
                stack_s[top] = best
                stack_e[top] = e
                stack_s[top + 1] = s
                stack_e[top + 1] = best
                top += 2
    return out_s[:n_out].copy(), out_e[:n_out].copy()


@njit(cache=True)
def _merge_statistic(alpha1, d1, c1, alpha2, d2, c2):
    """Mahalanobis distance^2 of the (alpha, d) difference of two fits (independent errors).

    Near d = 0 the same line may come out as (alpha, d) and (alpha + pi, ~0); the second line is
    flipped to the representation closest in angle, with the Jacobian diag(1, -1).
    """
    da = _wrap(alpha1 - alpha2)
    sign = 1.0
    if abs(da) > 0.5 * math.pi:
        da = _wrap(alpha1 - alpha2 - math.pi)
        sign = -1.0
    dd = d1 - sign * d2
    s11 = c1[0, 0] + c2[0, 0]
    s12 = c1[0, 1] + sign * c2[0, 1]
    s22 = c1[1, 1] + c2[1, 1]
    det = s11 * s22 - s12 * s12
    if not det > 0.0:
        return np.inf
    return (s22 * da * da - 2.0 * s12 * da * dd + s11 * dd * dd) / det


@njit(cache=True)
def _store_fit(j, fit, alpha, d, cov, sig, status):
    a, dd, caa, cad, cdd, sg, st, it = fit
    alpha[j] = a
    d[j] = dd
    cov[j, 0, 0] = caa
    cov[j, 0, 1] = cad
    cov[j, 1, 0] = cad
    cov[j, 1, 1] = cdd
    sig[j] = sg
    status[j] = st


@njit(cache=True)
def _residual_statistic(phi, r, s, e, alpha, d, cov, sigma):
    """Sum of squared normalised range residuals of the points [s, e) against a fitted line.

    Used to decide whether a piece too small for a fit of its own (fewer than 3 points) belongs
    to its neighbour's line: each residual r_i - d / cos(alpha - phi_i) (eq. 2) has variance
    sigma^2 + h_i C h_i^T, with h_i the eq. 8 row and C the line's covariance.
    """
    total = 0.0
    for i in range(s, e):
        c = math.cos(alpha - phi[i])
        if c <= 0.0:
            return np.inf
        h2 = 1.0 / c
        h1 = d * math.sin(alpha - phi[i]) * h2 * h2
        var = sigma * sigma + h1 * h1 * cov[0, 0] + 2.0 * h1 * h2 * cov[0, 1] + h2 * h2 * cov[1, 1]
        if not var > 0.0:
            return np.inf
        res = r[i] - d * h2
        total += res * res / var
    return total


@njit(cache=True)
def _pair_statistic(phi, r, s_arr, e_arr, rid, alpha, d, cov, sig, status, j):
    """Merge statistic of the neighbours j and j + 1 (inf when they may not merge).

    Two fitted pieces (3+ points each): the chi^2 of the difference of their (alpha, d).
    A piece of 1-2 points (or one whose fit failed) next to a fitted piece: the residual
    statistic of its points against the fitted line. Two such small pieces: inf.
    """
    k = j + 1
    if rid[j] != rid[k] or e_arr[j] != s_arr[k]:
        return np.inf
    fit_j = status[j] == FIT_OK and e_arr[j] - s_arr[j] >= 3
    fit_k = status[k] == FIT_OK and e_arr[k] - s_arr[k] >= 3
    if fit_j and fit_k:
        return _merge_statistic(alpha[j], d[j], cov[j], alpha[k], d[k], cov[k])
    if fit_j:
        return _residual_statistic(phi, r, s_arr[k], e_arr[k], alpha[j], d[j], cov[j], sig[j])
    if fit_k:
        return _residual_statistic(phi, r, s_arr[j], e_arr[j], alpha[k], d[k], cov[k], sig[k])
    return np.inf


@njit(cache=True)
def merge_adjacent(phi, r, starts, ends, run_id, sigma_r, chi2_threshold):
    """Greedily merge neighbouring collinear pieces of the same run.

    Repeatedly merges the touching pair of one run with the smallest merge statistic below
    ``chi2_threshold`` (see :func:`_pair_statistic`), refitting the merged piece, until no pair
    qualifies. Decisions use quick fits (PCA line, eq. 11 covariance there). Returns
    (starts, ends, alpha, d, cov, sigma, status) with the quick fits.
    """
    tol = 0.0
    max_iter = 0
    m = starts.size
    s_arr = starts.copy()
    e_arr = ends.copy()
    rid = run_id.copy()
    alpha = np.zeros(m)
    d = np.zeros(m)
    cov = np.zeros((m, 2, 2))
    sig = np.zeros(m)
    status = np.full(m, FIT_DEGENERATE, dtype=np.int64)
    for j in range(m):
        if e_arr[j] - s_arr[j] >= 2:
            _store_fit(
                j,
                _fit_one(phi, r, s_arr[j], e_arr[j], sigma_r, tol, max_iter),
                alpha,
                d,
                cov,
                sig,
                status,
            )
    stat = np.full(max(m - 1, 0), np.inf)
    for j in range(m - 1):
        stat[j] = _pair_statistic(phi, r, s_arr, e_arr, rid, alpha, d, cov, sig, status, j)
    alive = m
    while alive > 1:
        best = -1
        best_val = chi2_threshold
        for j in range(alive - 1):
            if stat[j] < best_val:
                best_val = stat[j]
                best = j
        if best < 0:
            break
        fit = _fit_one(phi, r, s_arr[best], e_arr[best + 1], sigma_r, tol, max_iter)
        if fit[6] != FIT_OK:
            stat[best] = np.inf
            continue
        e_arr[best] = e_arr[best + 1]
        _store_fit(best, fit, alpha, d, cov, sig, status)
        # remove entry best + 1
        for j in range(best + 1, alive - 1):
            s_arr[j] = s_arr[j + 1]
            e_arr[j] = e_arr[j + 1]
            rid[j] = rid[j + 1]
            alpha[j] = alpha[j + 1]
            d[j] = d[j + 1]
            cov[j] = cov[j + 1]
            sig[j] = sig[j + 1]
            status[j] = status[j + 1]
        for j in range(best + 1, alive - 2):
            stat[j] = stat[j + 1]
        alive -= 1
        # the merged piece's two neighbour pairs changed
        for j in (best - 1, best):
            if 0 <= j < alive - 1:
                stat[j] = _pair_statistic(phi, r, s_arr, e_arr, rid, alpha, d, cov, sig, status, j)
    return (
        s_arr[:alive].copy(),
        e_arr[:alive].copy(),
        alpha[:alive].copy(),
        d[:alive].copy(),
        cov[:alive].copy(),
        sig[:alive].copy(),
        status[:alive].copy(),
    )


@njit(cache=True)
def _one_step(dr_a, dr_b, saa, sab, sbb, det):
    """Eqs. 15-16: (d alpha, d d) from sum(dr_i a_i), sum(dr_i b_i) and the normal sums."""
    dalpha = (dr_a * sab - dr_b * saa) / det
    dd = (dr_b * sab - dr_a * sbb) / det
    return dalpha, dd


@njit(cache=True)
def systematic_sources(phi, alpha, d, starts, ends, r_b, k, w, b, q_r, tilt):
    """Signed per-source line errors of sec. 2.2 for every segment.

    Returns ``sources`` (m, 5, 2) with rows constant, range, incidence, quantization, tilt and
    columns (d alpha, d d), and ``quant`` (m, 2, 2), the matrix Q with
    (d alpha, d d)(eps) = Q @ (cos eps, sin eps) for the quantization source (eq. 30).
    """
    m = starts.size
    out = np.zeros((m, 5, 2))
    quant = np.zeros((m, 2, 2))
    for j in range(m):
        s = starts[j]
        e = ends[j]
        al = alpha[j]
        dj = d[j]
        # normalised bearings phi' = phi - alpha + pi/2 (the fitted line becomes horizontal),
        # with phi - alpha wrapped so bearings given on either side of +-pi work alike
        saa = 0.0
        sab = 0.0
        sbb = 0.0
        r_min = np.inf
        for i in range(s, e):
            p = _wrap(phi[i] - al) + 0.5 * math.pi
            sp = math.sin(p)
            ai = 1.0 / sp
            bi = dj * math.cos(p) * ai * ai
            saa += ai * ai
            sab += ai * bi
            sbb += bi * bi
            rr = dj * ai
            if rr < r_min:
                r_min = rr
        det = sab * sab - sbb * saa  # the common denominator of eqs. 15-16
        if not abs(det) > 1e-12 * saa * sbb:  # duplicate bearings: no line error is defined
            out[j, :, :] = np.nan
            quant[j, :, :] = np.nan
            continue
        # sums of dr_i a_i and dr_i b_i for each source (unit-free accumulators)
        c_a = 0.0
        c_b = 0.0
        rg_a = 0.0
        rg_b = 0.0
        in_a = 0.0
        in_b = 0.0
        qs_a = 0.0  # sum a_i sin(delta_i)
        qs_b = 0.0
        qc_a = 0.0  # sum a_i cos(delta_i)
        qc_b = 0.0
        tl_a = 0.0
        tl_b = 0.0
        ct = math.cos(tilt)
        for i in range(s, e):
            p = _wrap(phi[i] - al) + 0.5 * math.pi
            sp = math.sin(p)
            cp = math.cos(p)
            ai = 1.0 / sp
            bi = dj * cp * ai * ai
            r_fit = dj * ai  # the fitted line's range at this bearing (eq. 12 without bias)
            c_a += r_b * ai
            c_b += r_b * bi
            dr = k * (r_fit - r_min)  # eq. 20
            rg_a += dr * ai
            rg_b += dr * bi
            dr = w * abs(cp * ai)  # eqs. 23-24: w |tan beta| = w |cot phi'|
            in_a += dr * ai
            in_b += dr * bi
            delta = (r_fit - q_r * math.floor(r_fit / q_r)) * _TWO_PI / q_r  # eq. 30
            sd = math.sin(delta)
            cd = math.cos(delta)
            qs_a += ai * sd
            qs_b += bi * sd
            qc_a += ai * cd
            qc_b += bi * cd
            if tilt != 0.0:
                # laser plane pitched by `tilt` about the sensor's y axis, walls vertical: the
                # beam's horizontal direction is (cos(phi) cos(tilt), sin(phi)).
                den = ct * math.cos(phi[i]) * math.cos(al) + math.sin(phi[i]) * math.sin(al)
                dr = dj / den - r_fit
                tl_a += dr * ai
                tl_b += dr * bi
        out[j, 0, 0], out[j, 0, 1] = _one_step(c_a, c_b, saa, sab, sbb, det)
        out[j, 1, 0], out[j, 1, 1] = _one_step(rg_a, rg_b, saa, sab, sbb, det)
        out[j, 2, 0], out[j, 2, 1] = _one_step(in_a, in_b, saa, sab, sbb, det)
        out[j, 4, 0], out[j, 4, 1] = _one_step(tl_a, tl_b, saa, sab, sbb, det)
        # Quantization, eqs. 30-31. With dr_i = b sin(delta_i + eps), eq. 15 is
        # d alpha(eps) = b [P_a cos(eps) + R_a sin(eps)], P from sin(delta), R from cos(delta).
        pa, pd = _one_step(qs_a, qs_b, saa, sab, sbb, det)
        ra, rd = _one_step(qc_a, qc_b, saa, sab, sbb, det)
        quant[j, 0, 0] = b * pa
        quant[j, 0, 1] = b * ra
        quant[j, 1, 0] = b * pd
        quant[j, 1, 1] = b * rd
        # eq. 31: the phase that makes d alpha extreme; the analogous phase for d d
        eps_a = math.atan2(sab * qc_a - saa * qc_b, sab * qs_a - saa * qs_b)
        eps_d = math.atan2(sab * qc_b - sbb * qc_a, sab * qs_b - sbb * qs_a)
        out[j, 3, 0] = b * (pa * math.cos(eps_a) + ra * math.sin(eps_a))
        out[j, 3, 1] = b * (pd * math.cos(eps_d) + rd * math.sin(eps_d))
    return out, quant


@njit(cache=True)
def _line_distance(x, y, i, alpha, d):
    return abs(x[i] * math.cos(alpha) + y[i] * math.sin(alpha) - d)


@njit(cache=True)
def refine_boundaries(
    phi, r, x, y, starts, ends, run_id, alpha, d, cov, sig, status, sigma_r, window
):
    """Re-place the boundary between touching segments of a run, then refit them.

    The end-point split cuts at the point farthest from a chord, which near an obtuse corner can
    leave a few points of one wall at the end of its neighbour's piece, where they tilt that
    piece's fit. For each touching pair of fitted segments of one run, both lines are refitted on
    their *cores* (all points but the ``window`` nearest the boundary), and the boundary is moved
    within the ``2 window`` points around it to the position that minimises the sum of squared
    perpendicular distances to the two core lines (their PCA lines: total least squares is the
    right criterion here). Changed segments get new quick fits. Arrays are modified in place;
    returns the number of boundaries moved.
    """
    tol = 0.0
    max_iter = 0
    m = starts.size
    changed = np.zeros(m, dtype=np.bool_)
    moved = 0
    for j in range(m - 1):
        k = j + 1
        if run_id[j] != run_id[k] or ends[j] != starts[k]:
            continue
        if status[j] != FIT_OK or status[k] != FIT_OK:
            continue
        w = min(window, (ends[j] - starts[j]) // 3, (ends[k] - starts[k]) // 3)
        if w < 1:
            continue
        left = _fit_one(phi, r, starts[j], ends[j] - w, sigma_r, tol, max_iter)
        right = _fit_one(phi, r, starts[k] + w, ends[k], sigma_r, tol, max_iter)
        if left[6] != FIT_OK or right[6] != FIT_OK:
            continue
        lo = ends[j] - w
        hi = starts[k] + w
        best = ends[j]
        best_cost = np.inf
        for b in range(lo, hi + 1):  # points [lo, b) go left, [b, hi) go right
            cost = 0.0
            for i in range(lo, hi):
                if i < b:
                    dist = _line_distance(x, y, i, left[0], left[1])
                else:
                    dist = _line_distance(x, y, i, right[0], right[1])
                cost += dist * dist
            if cost < best_cost - 1e-15:
                best_cost = cost
                best = b
        if best != ends[j]:
            ends[j] = best
            starts[k] = best
            changed[j] = True
            changed[k] = True
            moved += 1
    for j in range(m):
        if changed[j]:
            _store_fit(
                j,
                _fit_one(phi, r, starts[j], ends[j], sigma_r, tol, max_iter),
                alpha,
                d,
                cov,
                sig,
                status,
            )
    return moved


@njit(cache=True)
def _source_sums(phi, s, e, alpha, d, r_b, k):
    """For :func:`_unabsorbed`: the closest fitted range ``r_min`` of the segment ``[s, e)``
    and ``H^T dr`` (2 numbers each) of its constant (``dr = r_b``) and range-proportional
    (``dr = k (r - r_min)``, on the fitted line's ranges, as sec. 2.2 evaluates them)
    systematic range errors, in one pass (``sum h2 r = n d`` / ``sum h2^2`` and so on)."""
    cmax = 0.0
    s1 = 0.0  # sum h1
    s2 = 0.0  # sum h2
    s11 = 0.0  # sum h1 h2  (h1 * r = h1 * d * h2)
    s22 = 0.0  # sum h2^2
    for j in range(s, e):
        c = math.cos(alpha - phi[j])
        if c > cmax:
            cmax = c
        h2 = 1.0 / c
        h1 = d * math.sin(alpha - phi[j]) * h2 * h2
        s1 += h1
        s2 += h2
        s11 += h1 * h2
        s22 += h2 * h2
    r_min = d / cmax
    # dr_k = k (d h2 - r_min): H^T dr_k = k (d sum(h h2) - r_min sum(h))
    return r_min, r_b * s1, r_b * s2, k * (d * s11 - r_min * s1), k * (d * s22 - r_min * s2)


@njit(cache=True)
def _unabsorbed(phi, i, alpha, d, caa, cad, cdd, var, r_b, k, sums):
    """The part of beam ``i``'s constant and range-proportional systematic range errors that
    the fitted line does not carry to it: for each source, its error at the beam less the
    change ``H_i (H^T H)^-1 H^T dr`` the fit makes of the source's errors at every beam
    (``sums`` from :func:`_source_sums`; a constant range offset is not a line in polar form,
    most of all at grazing incidence); the sum of the two absolute values."""
    r_min, t1c, t2c, t1k, t2k = sums
    c = math.cos(alpha - phi[i])
    h2 = 1.0 / c
    h1 = d * math.sin(alpha - phi[i]) * h2 * h2
    g1 = (h1 * caa + h2 * cad) / var  # H_i (H^T H)^-1, with (H^T H)^-1 = cov / var
    g2 = (h1 * cad + h2 * cdd) / var
    u_c = r_b - (g1 * t1c + g2 * t2c)
    u_k = k * (d * h2 - r_min) - (g1 * t1k + g2 * t2k)
    return abs(u_c) + abs(u_k)


@njit(cache=True)
def _end_excess(phi, r, i, alpha, d, caa, cad, cdd, sigma, chi2, r_b, k, sums, w, b, tan_max):
    """How far (m) the range of beam ``i`` (an end of a segment, whose :func:`_source_sums`
    are ``sums``) misses the line ``(alpha, d)`` fitted with it beyond what the beam is
    allowed: its deleted residual
    ``res / (1 - h)`` (``h`` the beam's leverage in the fit's eq. 11 covariance: the miss
    from the line of the other beams, which an end beam of high leverage drags onto itself)
    against ``sqrt(chi2)`` times that residual's random sd ``sigma / sqrt(1 - h)``, plus the
    beam's own systematic range error that the line of the others does not carry: the
    constant and range sources' unabsorbed parts (:func:`_unabsorbed`, over ``1 - h`` as the
    residual is), ``w |tan beta|`` (eqs. 23-24, ``|tan beta|`` at most ``tan_max``, the
    incidence the model was calibrated to) and the quantization amplitude ``b`` (eq. 29).
    Positive: the beam is not the line's. A beam that does not meet the line misses it by
    infinity."""
    c = math.cos(alpha - phi[i])
    if c <= MIN_COS_INCIDENCE:
        return math.inf
    h1 = d * math.sin(alpha - phi[i]) / (c * c)
    h2 = 1.0 / c
    var = sigma * sigma
    if not var > 0.0:
        return -math.inf
    lev = (h1 * h1 * caa + 2.0 * h1 * h2 * cad + h2 * h2 * cdd) / var
    if not lev < 1.0 - 1e-9:
        return -math.inf  # the line is this beam's alone: nothing to test it against
    res = (r[i] - d * h2) / (1.0 - lev)
    tan_beta = min(abs(math.tan(alpha - phi[i])), tan_max)
    carried = _unabsorbed(phi, i, alpha, d, caa, cad, cdd, var, r_b, k, sums) / (1.0 - lev)
    allowed = math.sqrt(chi2 * var / (1.0 - lev)) + carried + w * tan_beta + b
    return abs(res) - allowed


@njit(cache=True)
def trim_ends(
    phi,
    r,
    starts,
    ends,
    alpha,
    d,
    cov,
    sig,
    status,
    sigma_r,
    chi2,
    r_b,
    k,
    w,
    b,
    tan_max,
    limit,
    tol,
    max_iter,
):
    """Cut a fitted segment's end beams while they are not its own (:func:`_end_excess`
    positive), the worse end first, at most ``limit`` beams an end, refitting after each cut;
    a cut whose refit fails is undone and ends the cutting. Returns the beams cut (a segment
    left with too few beams is dropped by the caller).

    The end-point split cannot do this, since its chord passes through the end points: at
    grazing incidence a run often ends on a beam of the next wall (a corner seen end-on, too
    few beams to be a segment of its own) or on a mixed pixel at a depth jump, a beam of high
    leverage that the polar fit of the grazing beams passes through. A segment whose end beams
    are its own is left exactly as fitted."""
    cut = 0
    for j in range(starts.size):
        cut_s = 0
        cut_e = 0
        while ends[j] - starts[j] > 3 and status[j] == FIT_OK:
            s, e = starts[j], ends[j]
            a, dd, sg = alpha[j], d[j], sig[j]
            caa, cad, cdd = cov[j, 0, 0], cov[j, 0, 1], cov[j, 1, 1]
            ex_s = -math.inf
            ex_e = -math.inf
            sums = _source_sums(phi, s, e, a, dd, r_b, k)
            if cut_s < limit:
                ex_s = _end_excess(
                    phi, r, s, a, dd, caa, cad, cdd, sg, chi2, r_b, k, sums, w, b, tan_max
                )
            if cut_e < limit:
                ex_e = _end_excess(
                    phi, r, e - 1, a, dd, caa, cad, cdd, sg, chi2, r_b, k, sums, w, b, tan_max
                )
            if ex_s <= 0.0 and ex_e <= 0.0:
                break
            if ex_s >= ex_e:
                starts[j] += 1
            else:
                ends[j] -= 1
            fit = _fit_one(phi, r, starts[j], ends[j], sigma_r, tol, max_iter)
            if fit[6] != FIT_OK:  # keep the fit that was good: undo the cut, stop cutting
                starts[j], ends[j] = s, e
                break
            _store_fit(j, fit, alpha, d, cov, sig, status)
            if starts[j] != s:
                cut_s += 1
            else:
                cut_e += 1
            cut += 1
    return cut


@njit(cache=True)
def find_runs(phi, r, lambda_rad, sigma):
    """Adaptive breakpoint detection (Borges & Aldon 2004) over the valid points, in order.

    Points i - 1 and i are in one run unless their distance exceeds
    ``r_{i-1} sin(dphi) / sin(lambda - dphi) + 3 sigma`` or the bearing gap dphi (wrapped, it may
    span missing returns) reaches lambda. Returns (starts, ends) of the runs.
    """
    n = phi.size
    starts = np.empty(n, dtype=np.int64)
    ends = np.empty(n, dtype=np.int64)
    if n == 0:
        return starts[:0], ends[:0]
    m = 0
    starts[0] = 0
    for i in range(1, n):
        dphi = abs(_wrap(phi[i] - phi[i - 1]))
        broken = dphi >= lambda_rad
        if not broken:
            dx = r[i] * math.cos(phi[i]) - r[i - 1] * math.cos(phi[i - 1])
            dy = r[i] * math.sin(phi[i]) - r[i - 1] * math.sin(phi[i - 1])
            d_max = r[i - 1] * math.sin(dphi) / math.sin(lambda_rad - dphi) + 3.0 * sigma
            broken = dx * dx + dy * dy > d_max * d_max
        if broken:
            ends[m] = i
            m += 1
            starts[m] = i
    ends[m] = n
    return starts[: m + 1].copy(), ends[: m + 1].copy()


@njit(cache=True)
def run_ids(run_starts, piece_starts):
    """The run each piece belongs to (both sorted)."""
    return np.searchsorted(run_starts, piece_starts, side="right") - 1


@njit(cache=True)
def segment_scan(
    phi,
    r,
    lambda_rad,
    sigma_break,
    split_threshold,
    min_points,
    min_length,
    sigma_r,
    chi2_threshold,
    window,
    tol,
    max_iter,
    own_chi2,
    own_r_b,
    own_k,
    own_w,
    own_b,
    own_tan_max,
    min_cos_incidence,
):
    """The whole segmentation and fit of one scan's valid points, in one compiled call.

    runs -> split -> merge -> boundary refinement (-> merge again) -> final Gauss-Newton fits of
    the segments with at least ``min_points`` points -> end beams that are not the segment's
    cut (:func:`trim_ends`, at most ``window`` an end; ``own_chi2 <= 0``: none) -> end points
    and length -> filters: a good fit, ``min_length``, ``min_points``, and some beam meeting
    the line at an incidence whose cosine is at least ``min_cos_incidence`` (0: any). Returns
    (starts, ends, alpha, d, cov, sigma, endpoints (m, 2, 2), length).
    """
    x = np.empty(phi.size)
    y = np.empty(phi.size)
    for i in range(phi.size):
        x[i] = r[i] * math.cos(phi[i])
        y[i] = r[i] * math.sin(phi[i])
    run_s, run_e = find_runs(phi, r, lambda_rad, sigma_break)
    piece_s, piece_e = split_runs(x, y, run_s, run_e, split_threshold, min_points)
    seg_s, seg_e, alpha, d, cov, sig, status = merge_adjacent(
        phi, r, piece_s, piece_e, run_ids(run_s, piece_s), sigma_r, chi2_threshold
    )
    if (
        refine_boundaries(
            phi,
            r,
            x,
            y,
            seg_s,
            seg_e,
            run_ids(run_s, seg_s),
            alpha,
            d,
            cov,
            sig,
            status,
            sigma_r,
            window,
        )
        > 0
    ):
        seg_s, seg_e, alpha, d, cov, sig, status = merge_adjacent(
            phi, r, seg_s, seg_e, run_ids(run_s, seg_s), sigma_r, chi2_threshold
        )
    big = np.flatnonzero(seg_e - seg_s >= min_points)
    seg_s = seg_s[big]
    seg_e = seg_e[big]
    alpha, d, cov, sig, status, iters = fit_segments(phi, r, seg_s, seg_e, sigma_r, tol, max_iter)
    m = seg_s.size
    if own_chi2 > 0.0:
        trim_ends(
            phi,
            r,
            seg_s,
            seg_e,
            alpha,
            d,
            cov,
            sig,
            status,
            sigma_r,
            own_chi2,
            own_r_b,
            own_k,
            own_w,
            own_b,
            own_tan_max,
            window,
            tol,
            max_iter,
        )
    endpoints = np.empty((m, 2, 2))
    length = np.empty(m)
    for j in range(m):
        ca = math.cos(alpha[j])
        sa = math.sin(alpha[j])
        for k in range(2):
            i = seg_s[j] if k == 0 else seg_e[j] - 1
            off = x[i] * ca + y[i] * sa - d[j]  # project the end beam's point on the line
            endpoints[j, k, 0] = x[i] - off * ca
            endpoints[j, k, 1] = y[i] - off * sa
        length[j] = math.hypot(
            endpoints[j, 1, 0] - endpoints[j, 0, 0], endpoints[j, 1, 1] - endpoints[j, 0, 1]
        )
    seen = np.zeros(m, dtype=np.bool_)
    for j in range(m):  # some beam within the incidence the model covers
        for i in range(seg_s[j], seg_e[j]):
            if abs(math.cos(alpha[j] - phi[i])) >= min_cos_incidence:
                seen[j] = True
                break
    keep = np.flatnonzero(
        (status == FIT_OK) & (length >= min_length) & (seg_e - seg_s >= min_points) & seen
    )
    return (
        seg_s[keep],
        seg_e[keep],
        alpha[keep],
        d[keep],
        cov[keep],
        sig[keep],
        endpoints[keep],
        length[keep],
    )
