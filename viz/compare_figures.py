"""Figures of a Monte Carlo comparison: ANEES over time with the chi-square band, and ATE."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from viz.rerun_log import RUN_COLOURS


def plot_anees(ax, pairs: list[dict]) -> None:
    """ANEES of every pair over the steps, with the two-sided 95 % band for its run count; one
    colour per noise policy, one line style per back end (in order of appearance)."""
    backends = list(dict.fromkeys(p["backend"] for p in pairs))
    styles = ["-", "--", ":", "-."]
    for k, p in enumerate(pairs):
        if not p.get("runs_ok"):
            continue
        anees = np.array([np.nan if v is None else v for v in p["anees_pose"]], dtype=float)
        colour = np.array(RUN_COLOURS.get(p["noise"], [60, 120, 230])) / 255.0
        style = styles[backends.index(p["backend"]) % len(styles)]
        ax.semilogy(anees, style, color=colour, lw=0.9, label=f"{p['backend']}/{p['noise']}")
        if k == 0:
            ax.axhspan(*p["band"], color="0.85", zorder=0, label=f"95 % band ({p['runs_ok']} runs)")
    ax.axhline(3.0, color="0.4", lw=0.6, ls=":")
    ax.set_xlabel("step")
    ax.set_ylabel("ANEES (pose, 3 dof)")
    ax.set_title("average NEES over the runs")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3, which="both")


def plot_ate(ax, pairs: list[dict]) -> None:
    ok = [p for p in pairs if p.get("runs_ok")]
    ax.boxplot(
        [p["ate_rmse_m"] for p in ok], tick_labels=[f"{p['backend']}\n{p['noise']}" for p in ok]
    )
    ax.set_ylabel("ATE RMSE [m]")
    ax.set_title("trajectory error over the runs")
    ax.grid(alpha=0.3, axis="y")


def write_compare_figures(summary: dict, out_dir) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    fig, ax = plt.subplots(figsize=(8, 4.5))
    plot_anees(ax, summary["pairs"])
    fig.tight_layout()
    fig.savefig(out_dir / "anees.png", dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(6, 4))
    plot_ate(ax, summary["pairs"])
    fig.tight_layout()
    fig.savefig(out_dir / "ate.png", dpi=110)
    plt.close(fig)
    return [out_dir / "anees.png", out_dir / "ate.png"]
