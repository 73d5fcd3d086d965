"""The paper's experiments, reproduced in simulation (Diosi & Kleeman 2003, secs. 3-4).

- Fig. 2: the truncating quantizer's error mean and std versus true range, simulated and from
  eqs. 33-35 (sigma_n = 1.7 cm, q_r = 5 cm, *without* the q_r/2 compensation, as plotted).
- Fig. 5: the change of the range bias over 18 cm of target motion in 2.5 mm steps.
- Figs. 6-7: range change versus incidence angle from -70° to +70° in 1.8° steps, averaged over
  two distances half a quantum apart to cancel quantization bias, 0° subtracted; without
  signal bands (no jump) and with them; against the approximation 2|tan β| cm.
- Figs. 10-13: the corner tool seen from arcs of R = 1.5 / 2 / 3 m. At every stop the arms'
  beams are fitted in every scan (batched polar fits); per arm the measured std of alpha over
  the scans is compared with eq. 11 (sigma_r = 2.4 cm) at the first scan, and the measured
  opening angle (from the arms' mean angles) with the worst-case bound (sum of both arms'
  sec. 2.2 bounds at the first scan, r_b = 5 cm, w = 2 cm, k = 0.03, b = 0.17 cm).

Everything here returns plain dicts of numbers; figures and reports are drawn elsewhere.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from features import SystematicParams, fit_lines, systematic_bound, wrap_angle
from scenarios.library import (
    CORNER_ANGLE_DEG,
    CORNER_EXPERIMENTS,
    DEFAULT_MOUNT,
    corner_stops,
    corner_world,
)
from sensors.pls_model import ScannerErrorModel
from sensors.quantizer import quantize_ranges, quantizer_error_moments
from sensors.simulated_pls import SimulatedPLS

#: The bound parameters the paper used for Figs. 11-13.
PAPER_BOUND_PARAMS = SystematicParams(r_b=0.05, k=0.03, w=0.02, b=0.0017, q_r=0.05)
#: sigma_r the paper used for eq. 11 in Fig. 10.
PAPER_SIGMA_R = 0.024


def fig2_quantizer(rng, n_samples: int = 3000, sigma_n: float = 0.017, q_r: float = 0.05) -> dict:
    """Fig. 2: simulated and analytic (eqs. 33-35) quantizer error over two quanta."""
    true_range = np.round(np.arange(1.0, 1.1 + 1e-9, 0.002), 6)
    draws = quantize_ranges(
        np.repeat(true_range[:, None], n_samples, axis=1), rng, sigma_n, q_r, compensate=False
    )
    err = draws - true_range[:, None]
    mean, std = quantizer_error_moments(true_range, sigma_n, q_r)
    return {
        "true_range_m": true_range.tolist(),
        "mean_error_m": err.mean(axis=1).tolist(),
        "std_m": err.std(axis=1).tolist(),
        "analytic_mean_m": mean.tolist(),
        "analytic_std_m": std.tolist(),
        "sigma_n_m": sigma_n,
        "q_r_m": q_r,
        "samples_per_range": n_samples,
    }


def fig5_bias_vs_distance(rng, model: ScannerErrorModel, n_samples: int = 3000) -> dict:
    """Fig. 5: bias change and std while the target moves 18 cm away in 2.5 mm steps."""
    start = 1.0
    distance = start + np.arange(0.0, 0.18 + 1e-9, 0.0025)
    draws = model.measure(
        np.repeat(distance[:, None], n_samples, axis=1), np.zeros((distance.size, 1)), rng
    )
    bias = draws.mean(axis=1) - distance
    slope = float(np.polyfit(distance - start, bias - bias[0], 1)[0])
    return {
        "distance_m": distance.tolist(),
        "bias_change_m": (bias - bias[0]).tolist(),
        "std_m": draws.std(axis=1).tolist(),
        "fitted_slope": slope,
        "model_k": model.k,
    }


def fig6_7_bias_vs_incidence(
    rng, model: ScannerErrorModel, n_samples: int = 3000, distance: float = 1.6
) -> dict:
    """Figs. 6-7: range change vs target angle, without and with the signal-band jump."""
    angle = np.round(np.arange(-70.0, 70.0 + 1e-9, 1.8), 6)
    beta = np.radians(angle)

    def curve(m: ScannerErrorModel) -> np.ndarray:
        means = []
        for r0 in (distance, distance + 0.5 * m.q_r):  # two distances half a quantum apart
            r_true = np.repeat(np.full((angle.size, 1), r0), n_samples, axis=1)
            means.append(m.measure(r_true, beta[:, None], rng).mean(axis=1) - r0)
        avg = 0.5 * (means[0] + means[1])
        return avg - avg[np.argmin(np.abs(angle))]

    without = curve(replace(model, band_width=math.inf))
    with_bands = curve(model)
    # the jump: the bands' extra error just before 45° minus just after 52° (both distances have
    # crossed into the next band by then; their edges lie 1.5° apart)
    extra = with_bands - without
    side = np.sign(angle)
    before = extra[(np.abs(angle) >= 38) & (np.abs(angle) <= 45)]
    after = extra[(np.abs(angle) >= 52) & (np.abs(angle) <= 58)]
    return {
        "angle_deg": angle.tolist(),
        "distance_m": distance,
        "without_jump_m": without.tolist(),
        "with_jump_m": with_bands.tolist(),
        "predicted_m": (0.02 * np.abs(np.tan(beta))).tolist(),
        "band_jump_m": float(np.mean(after) - np.mean(before)) if side.size else 0.0,
    }


#: Fewer beams on an arm and the position has no value for it (the paper's lines 10 and 20).
MIN_ARM_BEAMS = 5


def _arm_beams(wall_ids: np.ndarray, arm: int, skip: int = 2) -> np.ndarray:
    """Beams on one arm, without the ``skip`` beams nearest the vertex (they straddle it)."""
    beams = np.flatnonzero(wall_ids == arm)
    other = np.flatnonzero(wall_ids == 1 - arm)
    if beams.size == 0 or other.size == 0:
        return beams
    near_vertex_first = abs(beams[0] - other[-1]) < abs(beams[-1] - other[0])
    return beams[skip:] if near_vertex_first else beams[:-skip]


def corner_experiment(
    name: str,
    radius: float,
    step_deg: float,
    rng,
    model: ScannerErrorModel,
    n_scans: int = 3000,
    bound_params: SystematicParams = PAPER_BOUND_PARAMS,
) -> dict:
    """One corner experiment (Figs. 10-13): every stop, both arms, ``n_scans`` scans each."""
    world = corner_world()
    pls = SimulatedPLS(model)
    truth_opening = CORNER_ANGLE_DEG
    positions = []
    for index, T_world_robot in enumerate(corner_stops(radius, step_deg), start=1):
        T_world_laser = T_world_robot.compose(DEFAULT_MOUNT)
        true_ranges, ids, beta = pls.true_scan(world.walls, T_world_laser)
        arms = []
        for arm in (0, 1):
            beams = _arm_beams(ids, arm)
            beams = beams[beta[beams] <= model.max_incidence]  # grazing beams never return
            if beams.size < MIN_ARM_BEAMS:
                arms.append(None)  # seen edge-on from this stop: too few points to fit
                continue
            phi = pls.bearings[beams]
            r_true = np.repeat(true_ranges[beams][None, :], n_scans, axis=0)
            r = model.measure(r_true, beta[beams][None, :], rng)  # (n_scans, n_beams)
            keep = np.all(np.isfinite(r), axis=1)  # scans where a beam gave no return
            r = r[keep]
            n = beams.size
            starts = np.arange(r.shape[0]) * n
            alpha, d, cov, ok = fit_lines(
                np.tile(phi, r.shape[0]), r.ravel(), starts, starts + n, PAPER_SIGMA_R
            )
            alpha, d, cov = alpha[ok], d[ok], cov[ok]
            mean_alpha = float(np.arctan2(np.mean(np.sin(alpha)), np.mean(np.cos(alpha))))
            err = np.column_stack((wrap_angle(alpha - mean_alpha), d - d.mean()))
            bound = systematic_bound(phi, r[0], float(alpha[0]), float(d[0]), bound_params)
            arms.append(
                {
                    "n_beams": int(n),
                    "scans_fitted": int(alpha.size),
                    "mean_alpha": mean_alpha,
                    "mean_d": float(d.mean()),
                    "measured_cov": np.cov(err.T).tolist(),
                    "predicted_cov": cov[0].tolist(),
                    "bound_alpha": bound.alpha,
                }
            )
        std = [
            None if a is None else math.degrees(math.sqrt(a["measured_cov"][0][0])) for a in arms
        ]
        pred = [
            None if a is None else math.degrees(math.sqrt(a["predicted_cov"][0][0])) for a in arms
        ]
        if None in arms:
            opening_error = bound_deg = None
        else:
            # interior angle of an inside corner: pi minus the angle between the outward normals
            between = abs(wrap_angle(arms[0]["mean_alpha"] - arms[1]["mean_alpha"]))
            opening_error = math.degrees(math.pi - between) - truth_opening
            bound_deg = math.degrees(arms[0]["bound_alpha"] + arms[1]["bound_alpha"])
        positions.append(
            {
                "index": index,
                "std_alpha_deg": std,
                "predicted_std_alpha_deg": pred,
                "opening_error_deg": opening_error,
                "bound_deg": bound_deg,
                "arms": arms,
            }
        )
    inside = [
        abs(p["opening_error_deg"]) <= p["bound_deg"]
        for p in positions
        if p["opening_error_deg"] is not None
    ]
    return {
        "name": name,
        "R_m": radius,
        "step_deg": step_deg,
        "scans_per_position": n_scans,
        "positions": positions,
        "fraction_inside": float(np.mean(inside)),
    }


def run_paper(n_scans: int = 3000, seed: int = 2003) -> dict:
    """All reproduced figures' numbers. ``n_scans`` samples per position / range / angle."""
    rng = np.random.default_rng(seed)
    model = ScannerErrorModel(warmup_drift=0.0)  # the paper warmed the PLS up for 3 hours
    one_band = replace(model, band_width=math.inf)
    experiments = []
    for name, radius, step in CORNER_EXPERIMENTS:
        experiment = corner_experiment(name, radius, step, rng, model, n_scans)
        # the same experiment without signal bands: how much of the excess do the bands cause?
        counterfactual = corner_experiment(name, radius, step, rng, one_band, n_scans)
        experiment["fraction_inside_one_band"] = counterfactual["fraction_inside"]
        experiments.append(experiment)
    return {
        "seed": seed,
        "scans": n_scans,
        "scanner": {
            "r_b_m": model.r_b,
            "k": model.k,
            "w_m": model.w,
            "band_width_m": model.band_width,
            "sigma_n_m": model.sigma_n,
            "q_r_m": model.q_r,
        },
        "bound_params": {
            "r_b_m": PAPER_BOUND_PARAMS.r_b,
            "k": PAPER_BOUND_PARAMS.k,
            "w_m": PAPER_BOUND_PARAMS.w,
            "b_m": PAPER_BOUND_PARAMS.b,
        },
        "fig2": fig2_quantizer(rng, n_scans),
        "fig5": fig5_bias_vs_distance(rng, model, n_scans),
        "fig6_7": fig6_7_bias_vs_incidence(rng, model, n_scans),
        "experiments": experiments,
    }


def paper_markdown(result: dict) -> str:
    """``paper.md``: a table per experiment and a short reading of the numbers."""
    lines = [
        "# The paper's experiments, reproduced in simulation",
        "",
        f"Seed {result['seed']}, {result['scans']} scans per position. Simulated scanner: "
        f"r_b = {result['scanner']['r_b_m'] * 100:.1f} cm, k = {result['scanner']['k']}, "
        f"w = {result['scanner']['w_m'] * 100:.1f} cm, signal bands "
        f"{result['scanner']['band_width_m']:.2f} m wide, σn = "
        f"{result['scanner']['sigma_n_m'] * 100:.1f} cm, q_r = "
        f"{result['scanner']['q_r_m'] * 100:.0f} cm. Bounds use the paper's r_b = 5 cm, "
        "w = 2 cm, k = 0.03, b = 0.17 cm; eq. 11 uses σ_r = 2.4 cm.",
        "",
    ]
    fig2 = result["fig2"]
    dev_mean = np.max(np.abs(np.subtract(fig2["mean_error_m"], fig2["analytic_mean_m"])))
    dev_std = np.max(np.abs(np.subtract(fig2["std_m"], fig2["analytic_std_m"])))
    lines += [
        "## Fig. 2 — quantizer",
        "",
        f"Simulated mean error {np.mean(fig2['mean_error_m']) * 100:.2f} cm on average (the "
        f"truncating quantizer's -q_r/2), periodic with amplitude "
        f"{(np.max(fig2['analytic_mean_m']) - np.min(fig2['analytic_mean_m'])) * 50:.2f} cm; std "
        f"between {np.min(fig2['analytic_std_m']) * 100:.2f} and "
        f"{np.max(fig2['analytic_std_m']) * 100:.2f} cm. Largest deviation of the simulation from "
        f"eqs. 33-35: {dev_mean * 1000:.2f} mm (mean), {dev_std * 1000:.2f} mm (std).",
        "",
        "## Figs. 5-7 — bias",
        "",
        f"Fig. 5: the mean range grows with slope {result['fig5']['fitted_slope']:.3f} over 18 cm "
        f"(model k = {result['fig5']['model_k']}).",
    ]
    f67 = result["fig6_7"]
    follow = np.max(np.abs(np.subtract(f67["without_jump_m"], f67["predicted_m"])))
    lines += [
        f"Figs. 6-7 (at {f67['distance_m']} m): with one signal band the range change follows "
        f"2|tan β| cm within {follow * 100:.2f} cm; with bands it drops by "
        f"{-f67['band_jump_m'] * 100:.1f} cm between 45° and 52°, where the weaker return "
        "enters the next band (Fig. 7: about 2.5 cm near ±50°).",
        "",
    ]
    for e in result["experiments"]:
        lines += [
            f"## {e['name']}: R = {e['R_m']} m, Θ = {e['step_deg']}°",
            "",
            "| pos | σα arm 1 [°] meas / eq. 11 | σα arm 2 [°] meas / eq. 11 | opening error [°] "
            "| bound [°] | inside |",
            "|---|---|---|---|---|---|",
        ]
        for p in e["positions"]:
            std, pred = p["std_alpha_deg"], p["predicted_std_alpha_deg"]
            cells = [
                "—" if m is None else f"{m:.2f} / {q:.2f}" for m, q in zip(std, pred, strict=True)
            ]
            if p["opening_error_deg"] is None:
                tail = "— | — | arm edge-on |"
            else:
                inside = abs(p["opening_error_deg"]) <= p["bound_deg"]
                tail = (
                    f"{p['opening_error_deg']:+.2f} | {p['bound_deg']:.2f} | "
                    f"{'yes' if inside else 'no'} |"
                )
            lines.append(f"| {p['index']} | {cells[0]} | {cells[1]} | {tail}")
        ratios = [
            m / q
            for p in e["positions"]
            for m, q in zip(p["std_alpha_deg"], p["predicted_std_alpha_deg"], strict=True)
            if m is not None
        ]
        valid = [p for p in e["positions"] if p["opening_error_deg"] is not None]
        worst = max(valid, key=lambda p: abs(p["opening_error_deg"]))
        random_std = np.mean([m for p in valid for m in p["std_alpha_deg"]])
        lines += [
            "",
            f"Reading: the measured angle std is {np.median(ratios):.2f}× the eq. 11 prediction "
            f"(median over arms and positions; range {min(ratios):.2f}-{max(ratios):.2f}). The "
            f"opening angle lies within the worst-case bound at {e['fraction_inside']:.0%} of the "
            f"positions; the largest systematic error is {worst['opening_error_deg']:+.2f}° at "
            f"position {worst['index']} (bound {worst['bound_deg']:.2f}°), against a random "
            f"std of about {random_std:.2f}° per arm — "
            + (
                "systematic errors exceed the random ones, as the paper found."
                if abs(worst["opening_error_deg"]) > random_std
                else "here the random errors dominate."
            )
            + " The bound does not model the signal bands: the same scanner with a single band "
            f"(no resets of the range bias inside a segment) stays within it at "
            f"{e['fraction_inside_one_band']:.0%} of the positions.",
            "",
        ]
    return "\n".join(lines) + "\n"
