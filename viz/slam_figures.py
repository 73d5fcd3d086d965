"""Matplotlib figures of SLAM runs: maps with 2σ bands and trajectories, NEES over time.

Plot functions draw finished values into an ``Axes`` they are given.
"""

from __future__ import annotations

import numpy as np

from features.geometry import line_segments
from viz.rerun_log import RUN_COLOURS, band_polylines


def _rgb(name: str):
    return np.array(RUN_COLOURS.get(name, [60, 120, 230])) / 255.0


def plot_map(ax, name: str, walls, trace: dict) -> None:
    """Walls, the final landmark segments with their ±2σ bands, and the three trajectories."""
    for wall in np.asarray(walls):
        ax.plot(wall[:, 0], wall[:, 1], color="0.75", lw=1.0, zorder=1)
    lines = np.reshape(trace["map_lines"][-1], (-1, 2))
    covs = np.reshape(trace["map_covs"][-1], (-1, 2, 2))
    ext = np.reshape(trace["map_extents"][-1], (-1, 2))
    colour = _rgb(name)
    plot_walls(ax, lines, covs, ext, colour)
    styles = {
        "truth": ("k", "--", "truth"),
        "odometry": ("0.5", ":", "odometry"),
        "estimate": (colour, "-", f"{name} estimate"),
    }
    for key, (c, ls, label) in styles.items():
        path = trace.get(f"trajectory_{key}")
        if path is not None:
            path = np.asarray(path)
            ax.plot(path[:, 0], path[:, 1], color=c, ls=ls, lw=1.0, label=label, zorder=4)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{name}: map (±2σ bands) and trajectories")
    ax.legend(fontsize=7, loc="best")


def plot_walls(ax, lines, covs, extents, colour, lw: float = 1.8) -> None:
    """Landmark segments with their ±2σ bands."""
    for band in band_polylines(lines, covs, extents):
        ax.plot(band[:, 0], band[:, 1], color=colour, lw=lw / 3, alpha=0.6, zorder=2)
    for seg in line_segments(lines, extents):
        ax.plot(seg[:, 0], seg[:, 1], color=colour, lw=lw, zorder=3)


def write_map_figure(path, lines, covs, extents, trajectory) -> None:
    """``path`` (PNG): the map's walls with their ±2σ bands and the estimated trajectory."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 8))
    trajectory = np.asarray(trajectory).reshape(-1, 3)
    ax.plot(trajectory[:, 0], trajectory[:, 1], color="0.55", lw=0.7, label="trajectory")
    plot_walls(ax, lines, covs, extents, np.array([60, 120, 230]) / 255.0, lw=1.2)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"map: {len(np.reshape(lines, (-1, 2)))} walls (±2σ bands) and the trajectory")
    ax.legend(fontsize=7, loc="best")
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)


def plot_nees(ax, traces: dict) -> None:
    """Pose NEES over the steps for every run, with the 95 % chi2(3) band."""
    for name, trace in traces.items():
        ax.semilogy(trace["step"], trace["nees_pose"], color=_rgb(name), lw=0.8, label=name)
    low, high = next(iter(traces.values()))["nees_band"]
    ax.axhspan(low, high, color="0.85", zorder=0, label="95 % χ²(3) band")
    ax.set_xlabel("step")
    ax.set_ylabel("pose NEES")
    ax.set_title("pose NEES (3 when consistent)")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3, which="both")


def write_demo_figures(walls, traces: dict, out_dir) -> list:
    """maps.png (the runs side by side) and nees.png; returns the paths."""
    from pathlib import Path

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    fig, axes = plt.subplots(1, len(traces), figsize=(7 * len(traces), 4.5), squeeze=False)
    for ax, (name, trace) in zip(axes[0], traces.items(), strict=True):
        plot_map(ax, name, walls, trace)
    fig.tight_layout()
    fig.savefig(out_dir / "maps.png", dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(8, 4))
    plot_nees(ax, traces)
    fig.tight_layout()
    fig.savefig(out_dir / "nees.png", dpi=110)
    plt.close(fig)
    return [out_dir / "maps.png", out_dir / "nees.png"]


def nees_histogram(values, edges, dof: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """``(observed, expected)``: the fraction of the finite ``values`` in each bin of
    ``edges`` (ascending, ``len(edges) - 1`` bins) and the probability of that bin under
    χ²(dof). The first and last bins also hold everything below and above the edges, so both
    sum to 1 and compare bin by bin, whatever the bins' widths (on a log axis a density per
    unit of NEES would make a bin of one relation near 0 look like the bulk)."""
    from scipy.stats import chi2

    edges = np.asarray(edges, dtype=float)
    values = np.asarray(values, dtype=float)
    finite = values[np.isfinite(values)]
    inner = np.clip(finite, edges[0], edges[-1])
    counts, _ = np.histogram(inner, bins=edges)
    observed = counts / max(finite.size, 1)
    cdf = chi2.cdf(edges, dof)
    cdf[0], cdf[-1] = 0.0, 1.0
    return observed, np.diff(cdf)


def write_relations_nees_figure(path, t1, t2, nees, interval) -> None:
    """``path`` (PNG): the relative-pose NEES of every relation — the fraction of relations in
    each logarithmic bin against χ²(3)'s probability of that bin (:func:`nees_histogram`), and
    the NEES against the time the relation spans, with the 95 % interval ``interval``
    (low, high)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    nees = np.asarray(nees, dtype=float)
    finite = nees[np.isfinite(nees)]
    low, high = interval
    inside = float(np.mean((finite >= low) & (finite <= high))) if finite.size else float("nan")
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    top = max(3.0, np.log10(finite.max()) + 0.1) if finite.size else 3.0
    edges = np.logspace(-3, top, 41)
    observed, expected = nees_histogram(finite, edges)
    widths = np.diff(edges)
    ax1.bar(edges[:-1], observed, width=widths, align="edge", color="0.6", label="relations")
    ax1.stairs(expected, edges, color="C3", lw=1.2, label="χ²(3)")
    for v in (low, high):
        ax1.axvline(v, color="C0", ls="--", lw=0.8)
    ax1.set_xscale("log")
    ax1.set_xlabel("relative-pose NEES (the end bins hold what lies beyond them)")
    ax1.set_ylabel("fraction of relations per bin")
    mean = float(np.mean(finite)) if finite.size else float("nan")
    ax1.set_title(f"mean {mean:.2f} (3 if consistent), {inside:.0%} inside 95 % interval")
    ax1.legend(fontsize=7)
    span = np.asarray(t2, dtype=float) - np.asarray(t1, dtype=float)
    shown = np.isfinite(nees)
    ax2.scatter(span[shown], np.clip(nees[shown], 1e-3, None), s=3, color="0.3")
    ax2.axhspan(low, high, color="C0", alpha=0.15, label="95 % χ²(3) interval")
    ax2.set_xscale("symlog", linthresh=1.0)
    ax2.set_yscale("log")
    ax2.set_xlabel("time the relation spans [s]")
    ax2.set_ylabel("relative-pose NEES")
    ax2.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
