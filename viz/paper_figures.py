"""Matplotlib figures of the reproduced paper experiments.

Every ``plot_*`` function draws finished numbers (from :func:`scenarios.paper.run_paper`) into an
``Axes`` it is given; :func:`write_paper_figures` lays them out and saves PNG files.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_quantizer(ax, fig2: dict) -> None:
    """Fig. 2: quantizer error mean and std vs true range, simulated and eqs. 33-35."""
    r = np.asarray(fig2["true_range_m"])
    ax.plot(r, np.asarray(fig2["mean_error_m"]) * 100, ".", ms=3, label="mean, simulated")
    ax.plot(r, np.asarray(fig2["analytic_mean_m"]) * 100, "-", lw=1, label="mean, eq. 34")
    ax.plot(r, np.asarray(fig2["std_m"]) * 100, ".", ms=3, label="std, simulated")
    ax.plot(r, np.asarray(fig2["analytic_std_m"]) * 100, "-", lw=1, label="std, eq. 35")
    ax.set_xlabel("true range [m]")
    ax.set_ylabel("quantizer error [cm]")
    ax.set_title(f"Fig. 2: truncating quantizer, σn = {fig2['sigma_n_m'] * 100:.1f} cm")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)


def plot_bias_vs_distance(ax, fig5: dict) -> None:
    """Fig. 5: change of the mean range and its std while the target moves away."""
    d = np.asarray(fig5["distance_m"])
    ax.plot(d, np.asarray(fig5["bias_change_m"]) * 100, ".-", ms=3, label="bias change")
    ax.plot(d, np.asarray(fig5["std_m"]) * 100, ".-", ms=3, label="std")
    ax.set_xlabel("target distance [m]")
    ax.set_ylabel("[cm]")
    ax.set_title(f"Fig. 5: bias vs distance (fitted slope {fig5['fitted_slope']:.3f})")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)


def plot_bias_vs_incidence(ax, fig6_7: dict) -> None:
    """Figs. 6-7: range change vs target angle, without and with signal bands."""
    a = np.asarray(fig6_7["angle_deg"])
    ax.plot(a, np.asarray(fig6_7["without_jump_m"]) * 100, ".-", ms=3, label="one band (Fig. 6)")
    ax.plot(a, np.asarray(fig6_7["with_jump_m"]) * 100, ".-", ms=3, label="with bands (Fig. 7)")
    ax.plot(a, np.asarray(fig6_7["predicted_m"]) * 100, "k--", lw=1, label="2|tan β| cm")
    ax.set_xlabel("target plane angle [deg]")
    ax.set_ylabel("range change [cm]")
    ax.set_title(f"Figs. 6-7: bias vs incidence at {fig6_7['distance_m']:.2f} m")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)


def _ellipse(mean, cov, n_sigma=1.0, n=60):
    vals, vecs = np.linalg.eigh(np.asarray(cov))
    t = np.linspace(0, 2 * np.pi, n)
    circle = np.vstack((np.cos(t), np.sin(t)))
    pts = vecs @ (n_sigma * np.sqrt(np.maximum(vals, 0))[:, None] * circle)
    return mean[0] + pts[0], mean[1] + pts[1]


def plot_line_space(ax, experiment: dict) -> None:
    """Fig. 10: measured (solid) and eq. 11 (dotted) 1-sigma ellipses in (alpha, d) space.
    Arm 1 of position i is labelled i, arm 2 is labelled n + i, as in the paper."""
    n = len(experiment["positions"])
    scale = np.diag([np.degrees(1.0), 1.0])
    for p in experiment["positions"]:
        for k, arm in enumerate(p["arms"]):
            if arm is None:
                continue
            mean = np.array([np.degrees(arm["mean_alpha"]), arm["mean_d"]])
            for key, style, color in (("measured_cov", "-", "C0"), ("predicted_cov", ":", "C3")):
                cov = scale @ np.asarray(arm[key]) @ scale
                x, y = _ellipse(mean, cov)
                ax.plot(x, y, style, lw=0.8, color=color)
            ax.annotate(str(p["index"] + k * n), mean, fontsize=6)
    ax.set_xlabel("alpha [deg]")
    ax.set_ylabel("d [m]")
    ax.set_title(f"Fig. 10: {experiment['name']} — measured (solid) vs eq. 11 (dotted)")
    ax.grid(alpha=0.3)


def plot_opening_angle(ax, experiment: dict, true_deg: float = 89.85) -> None:
    """Figs. 11-13: measured opening angle per position with the predicted error bounds."""
    valid = [p for p in experiment["positions"] if p["opening_error_deg"] is not None]
    idx = np.array([p["index"] for p in valid])
    measured = true_deg + np.array([p["opening_error_deg"] for p in valid])
    bound = np.array([p["bound_deg"] for p in valid])
    ax.errorbar(idx, measured, yerr=bound, fmt="o", ms=3, capsize=3, label="measured ± bound")
    ax.axhline(true_deg, color="k", lw=1, ls="--", label=f"true {true_deg}°")
    ax.set_xlabel("position")
    ax.set_ylabel("opening angle [deg]")
    ax.set_title(
        f"{experiment['name']}: R = {experiment['R_m']} m, Θ = {experiment['step_deg']}°, "
        f"inside {experiment['fraction_inside']:.0%}"
    )
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)


def write_paper_figures(result: dict, out_dir: Path) -> list[Path]:
    """Save every figure as PNG under ``out_dir``; returns the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []

    def save(fig, name):
        path = out_dir / name
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)

    fig, ax = plt.subplots(figsize=(6, 4))
    plot_quantizer(ax, result["fig2"])
    save(fig, "fig2_quantizer.png")
    fig, ax = plt.subplots(figsize=(6, 4))
    plot_bias_vs_distance(ax, result["fig5"])
    save(fig, "fig5_bias_vs_distance.png")
    fig, ax = plt.subplots(figsize=(6, 4))
    plot_bias_vs_incidence(ax, result["fig6_7"])
    save(fig, "fig6_7_bias_vs_incidence.png")
    exp2 = next(e for e in result["experiments"] if e["name"] == "exp2")
    fig, ax = plt.subplots(figsize=(7, 5))
    plot_line_space(ax, exp2)
    save(fig, "fig10_line_space.png")
    for number, experiment in zip((11, 12, 13), result["experiments"], strict=True):
        fig, ax = plt.subplots(figsize=(6, 4))
        plot_opening_angle(ax, experiment)
        save(fig, f"fig{number}_opening_angle_{experiment['name']}.png")
    return written
