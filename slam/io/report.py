"""The human-readable texts of the mapping commands: the summaries of run, replay, eval,
compare and live sessions, and the markdown reports of demo and compare.

Each function takes the finished numbers (a ``summary.json`` dict) and returns text; none
computes an estimate or prints.
"""

from __future__ import annotations

import re
from pathlib import Path


def _fmt(value, spec: str, scale: float = 1.0, unit: str = "") -> str:
    return "n/a" if value is None else format(value * scale, spec) + unit


def describe_run(summary: dict, out) -> str:
    """The human summary of ``lineslam run`` (n/a where a number is undefined)."""
    s = summary
    text = (
        f"lineslam run: {s['scenario']}, {s['backend']}, noise {s['noise']}, seed {s['seed']}: "
        f"{s['steps']} steps, {s['landmarks']} landmarks in {s['runtime_s']:.1f} s "
        f"({s['steps_per_s']:.0f} steps/s)\n"
        f"  final position error {_fmt(s.get('final_position_error_m'), '.3f', 1, ' m')}, heading "
        f"{_fmt(s.get('final_heading_error_deg'), '+.2f', 1, '°')}, ATE "
        f"{_fmt(s.get('ate_rmse_m'), '.3f', 1, ' m')} (odometry alone "
        f"{_fmt(s.get('odometry_ate_rmse_m'), '.2f', 1, ' m')})\n"
        f"  association precision {_fmt(s.get('association_precision'), '.1f', 100, ' %')}, "
        f"recall {_fmt(s.get('association_recall'), '.1f', 100, ' %')}\n"
        f"  pose NEES mean {_fmt(s.get('nees_pose_mean'), '.2f')} (3 if consistent), "
        f"{_fmt(s.get('nees_pose_in_band_fraction'), '.0f', 100, ' %')} of steps in the 95 % band; "
        f"NIS/dof {_fmt(s.get('nis_per_dof_mean'), '.2f')}"
    )
    if s.get("bias"):
        text += "\n" + describe_bias(s["bias"])
    if s.get("map"):
        text += "\n" + describe_map(s["map"])
    if (s.get("graph") or {}).get("fallback"):
        text += f"\n  note: the final solve failed: {s['graph']['fallback']}"
    if out is not None:
        text += f"\n  wrote {', '.join(s['files'])} to {out}/"
    return text


def describe_map(m: dict) -> str:
    """One line: the drawn walls' support by the returns, and against the truth in simulation."""
    parts = []
    if m.get("drawn_m") is not None:
        parts.append(f"{m['walls'] if 'walls' in m else '?'} walls, {m['drawn_m']:.1f} m drawn")
    if m.get("backed_fraction") is not None:
        parts.append(
            f"{100 * m['backed_fraction']:.1f} % within 10 cm of a return "
            f"({m['unsupported_m']:.1f} m unsupported)"
        )
    if m.get("truth_true_m") is not None:
        parts.append(
            f"against the true walls: {m['truth_missing_m']:.1f} of {m['truth_true_m']:.1f} m "
            f"missing, {m['truth_phantom_m']:.1f} m phantom"
        )
    return "  map: " + ", ".join(parts)


def describe_bias(bias: dict) -> str:
    """One line: each estimated scanner parameter ± its sd (and the truth in simulation)."""
    parts = []
    for name, b in bias.items():
        unit, scale = ("", 1.0) if name == "k" else (" cm", 100.0)
        part = f"{name} = {b['estimate'] * scale:.4g} ± {b['std'] * scale:.2g}{unit}"
        if b.get("truth") is not None:
            part += f" (true {b['truth'] * scale:.4g}{unit})"
        parts.append(part)
    return "  scanner parameters (bias states): " + ", ".join(parts)


def _scanner(summary: dict) -> str:
    """The scanner part of a replay's first line, e.g. ``, scanner lms (5 cm range steps)``;
    empty for a summary that names no scanner."""
    if "scanner" not in summary:
        return ""
    quantum = summary.get("range_quantum_m")
    if quantum is None:
        return f", scanner {summary['scanner']}"
    step = f"{quantum * 100:g} cm" if quantum >= 0.01 else f"{quantum * 1000:g} mm"
    return f", scanner {summary['scanner']} ({step} range steps)"


def describe_replay(summary: dict, out) -> str:
    s = summary
    read = s["read"]
    rt = s["real_time_factor"]
    lines = [
        f"lineslam replay: {Path(s['log']).name} ({read['scans']} scans, clock {read['clock']}, "
        f"{read['malformed_lines']} malformed lines), {s['backend']}, noise {s['noise']}, "
        f"odometry {s['odometry']}" + _scanner(s),
        f"  {s['steps']} steps, {s['landmarks']} landmarks in {s['runtime_s']:.1f} s "
        + (f"({rt:.0f}x real time)" if rt is not None else "(the log's duration is unknown)"),
    ]
    if s.get("ate_rmse_m") is not None:
        lines.append(
            f"  ATE against the logged reference {s['ate_rmse_m']:.3f} m (odometry alone "
            f"{s['odometry_ate_rmse_m']:.2f} m), final position error "
            f"{s['final_position_error_m']:.3f} m"
        )
    if s.get("bias"):
        lines.append(describe_bias(s["bias"]))
    if s.get("map"):
        lines.append(describe_map(s["map"]))
    if (s.get("graph") or {}).get("fallback"):
        lines.append(f"  note: the final solve failed: {s['graph']['fallback']}")
    if "relations" in s:
        r = s["relations"]
        lines.append(
            f"  relations: {r['matched']}/{r['total']} matched, translation "
            f"{r['trans_abs_mean_m']:.3f} ± {r['trans_abs_std_m']:.3f} m, rotation "
            f"{r['rot_abs_mean_deg']:.2f} ± {r['rot_abs_std_deg']:.2f}°"
            + (
                f" ({r['outside_span']} beyond the mapped time span, not scored)"
                if r.get("outside_span")
                else ""
            )
        )
        if r.get("nees") and r["nees"].get("mean") is not None:
            n = r["nees"]
            lines.append(
                f"  relative-pose NEES: mean {n['mean']:.2f} (3 if consistent), "
                f"{n['in_interval_fraction']:.0%} of relations inside its 95 % interval"
            )
            bins = [b for b in r.get("nees_by_span", []) if b.get("mean") is not None]
            if bins:
                lines.append(
                    "    by span (inside / above, relations): " + ", ".join(map(_span_bin, bins))
                )
    if out is not None:
        lines.append(f"  wrote {', '.join(s['files'])} to {out}/")
    return "\n".join(lines)


def _span_bin(b: dict) -> str:
    lo, hi = b["span_s"]
    span = f"≥ {lo:g} s" if hi is None else f"{lo:g}–{hi:g} s"
    inside, above = 100 * b["in_interval_fraction"], 100 * b["above_fraction"]
    return f"{span} {inside:.0f}/{above:.0f} % ({b['count']})"


def describe_eval(r: dict) -> str:
    """The human summary of ``lineslam eval`` (a ``relations`` dict)."""
    return (
        f"lineslam eval: {r['matched']} of {r['total']} relations matched "
        f"(tolerance {r['tolerance_s']:g} s)\n"
        f"  translation  {r['trans_abs_mean_m']:.4f} ± {r['trans_abs_std_m']:.4f} m   "
        f"squared {r['trans_sq_mean_m2']:.5f} ± {r['trans_sq_std_m2']:.5f} m²   "
        f"max {r['trans_abs_max_m']:.3f} m\n"
        f"  rotation     {r['rot_abs_mean_deg']:.3f} ± {r['rot_abs_std_deg']:.3f}°   "
        f"squared {r['rot_sq_mean_deg2']:.3f} ± {r['rot_sq_std_deg2']:.3f} deg²"
    )


def describe_compare(
    summary: dict, runs: int, scenario: str, elapsed: float, engine: str, out
) -> str:
    """The human summary of ``lineslam compare``."""
    kind = summary.get("scanner", "drawn")
    scanner = "" if kind == "drawn" else f", {kind} scanner"
    lines = [f"lineslam compare: {runs} runs of {scenario}{scanner} in {elapsed:.0f} s ({engine})"]
    for p in summary["pairs"]:
        if p["runs_ok"]:
            lines.append(
                f"  {p['backend']:>5} / {p['noise']:<16} ANEES {p['anees_pose_mean']:8.2f}"
                f" (band {p['band'][0]:.2f}-{p['band'][1]:.2f}), {p['in_band_fraction']:.0%}"
                f" of steps in band, ATE {p['ate_rmse_m_mean']:.3f} m, "
                f"{len(p['failures'])} failures: {p['verdict']}"
            )
        else:
            lines.append(
                f"  {p['backend']:>5} / {p['noise']:<16} all {len(p['failures'])} runs failed"
            )
    lines.append(f"  wrote summary.json, report.md, anees.png, ate.png to {out}/")
    return "\n".join(lines)


def describe_session(stats: dict) -> str:
    """The one-line summary of a live session (``lineslam online``, a recording's replay)."""
    ms = stats["mean_processing_ms"]
    return (
        f"{stats['scans_received']} scans, {stats['landmarks']} landmarks, "
        + ("no scan mapped" if ms is None else f"{ms:.1f} ms per scan")
        + (
            f", {stats['telegrams_lost']} telegrams lost, {stats['garbage_bytes']} garbage bytes"
            if "telegrams_lost" in stats
            else ""
        )
    )


def demo_table(summaries: list[dict]) -> str:
    def f(v, spec, scale=1.0):
        return "n/a" if v is None else format(v * scale, spec)

    head = (
        "| back end | noise | final pos. err [m] | ATE [m] | NEES mean (band) | in band |"
        " landmarks | assoc. precision | runtime [s] |\n|---|---|---|---|---|---|---|---|---|\n"
    )
    rows = "".join(
        f"| {s['backend']} | {s['noise']} | {f(s.get('final_position_error_m'), '.3f')} | "
        f"{f(s.get('ate_rmse_m'), '.3f')} | {f(s.get('nees_pose_mean'), '.1f')} "
        f"({s['nees_band'][0]:.2f}–{s['nees_band'][1]:.2f}) | "
        f"{f(s.get('nees_pose_in_band_fraction'), '.0f', 100)} % | {s['landmarks']} | "
        f"{f(s.get('association_precision'), '.1f', 100)} % | {s['runtime_s']:.1f} |\n"
        for s in summaries
    )
    return head + rows


def demo_report(summaries: list[dict], overhead: float) -> str:
    """``report.md`` of ``lineslam demo``."""
    shown = summaries[0]["backend"]  # the back end whose runs the recording shows
    by = {s["noise"]: s for s in summaries if s["backend"] == shown}
    naive, inflated, bias = by.get("naive"), by.get("inflated"), by.get("bias-state")
    correlated = by.get("correlated")
    lines = [
        "# lineslam demo",
        "",
        f"Scenario `{summaries[0]['scenario']}`, seed {summaries[0]['seed']}, "
        f"{summaries[0]['steps']} steps; the same simulated data (a PLS with systematic range "
        "errors) run through each back end with each noise policy.",
        "",
        demo_table(summaries),
        "![maps](maps.png)",
        "",
        "![NEES](nees.png)",
        "",
        "## Reading",
        "",
    ]
    if naive and inflated and naive.get("nees_pose_mean") is not None:
        lines.append(
            f"The naive filter (line covariance from eq. 11 only) is over-confident: its pose "
            f"NEES averages {naive['nees_pose_mean']:.0f} against 3 for a consistent filter, and "
            f"only {naive['nees_pose_in_band_fraction']:.0%} of its steps lie in the 95 % band. "
            f"Inflating every line's covariance by its systematic bound brings the mean NEES to "
            f"{inflated['nees_pose_mean']:.1f} with {inflated['nees_pose_in_band_fraction']:.0%} "
            f"of the steps in the band. The tight naive gate also fails to recognise walls seen "
            f"again: it builds {naive['landmarks']} landmarks where the inflated filter needs "
            f"{inflated['landmarks']}. Final position errors: naive "
            f"{naive['final_position_error_m']:.3f} m, inflated "
            f"{inflated['final_position_error_m']:.3f} m (ATE {naive['ate_rmse_m']:.3f} vs "
            f"{inflated['ate_rmse_m']:.3f} m)."
        )
    if bias and bias.get("nees_pose_mean") is not None and bias.get("bias"):
        k, w = bias["bias"]["k"], bias["bias"]["w"]
        lines += [
            "",
            f"The bias-state filter estimates the scanner's range slope and incidence "
            f"coefficient as states instead of inflating for them (k = {k['estimate']:.4f} ± "
            f"{k['std']:.4f}, w = {100 * w['estimate']:.2f} ± {100 * w['std']:.2f} cm): mean NEES "
            f"{bias['nees_pose_mean']:.1f} with {bias['nees_pose_in_band_fraction']:.0%} of the "
            f"steps in the band, ATE {bias['ate_rmse_m']:.3f} m, {bias['landmarks']} landmarks.",
        ]
    if correlated and correlated.get("nees_pose_mean") is not None:
        lines += [
            "",
            f"The correlated filter carries each landmark's systematic error as a state that "
            f"stays the same while the robot's view of the wall stays the same and decorrelates "
            f"as it changes (one band width of equivalent range): mean NEES "
            f"{correlated['nees_pose_mean']:.1f} with "
            f"{correlated['nees_pose_in_band_fraction']:.0%} of the steps in the band, ATE "
            f"{correlated['ate_rmse_m']:.3f} m, {correlated['landmarks']} landmarks.",
        ]
    lines += [
        "",
        f"Logging the recording took {overhead:.0%} of the runs' time. Open it with "
        "`rerun demo.rrd`.",
        "",
    ]
    return "\n".join(lines)


#: how a comparison's report names its simulated scanner (``lineslam compare --scanner``)
SIMULATED_SCANNERS = {
    "drawn": "its own scanner drawn within the inflated policy's bounds",
    "ideal": "a scanner without systematic errors (range noise and quanta only)",
    "white": "a scanner of white range noise alone (no systematic error, no quanta)",
}


def compare_markdown(summary: dict, meta: dict) -> str:
    lines = [
        "# lineslam compare",
        "",
        f"Scenario `{meta['scenario']}`, {summary['runs']} runs (seeds {meta['seed']}–"
        f"{meta['seed'] + summary['runs'] - 1}), each with "
        + SIMULATED_SCANNERS[meta.get("scanner", "drawn")]
        + ", its own odometry and measurement noise; the same data for every pair.",
        "",
        "| back end | noise | ANEES (95 % band) | steps in band | first step above | NIS/dof |"
        " ATE mean / p90 [m] | final err. [m] | map d median [cm] | failures | verdict |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for p in summary["pairs"]:
        if not p["runs_ok"]:
            lines.append(
                f"| {p['backend']} | {p['noise']} | — | — | — | — | — | — | — | "
                f"{len(p['failures'])} | all runs failed |"
            )
            continue
        nis = "n/a" if p["nis_per_dof_mean"] is None else f"{p['nis_per_dof_mean']:.2f}"
        lines.append(
            f"| {p['backend']} | {p['noise']} | {p['anees_pose_mean']:.2f} ({p['band'][0]:.2f}–"
            f"{p['band'][1]:.2f}) | {p['in_band_fraction']:.0%} | {p['first_exceed_step']} | "
            f"{nis} | {p['ate_rmse_m_mean']:.3f} / {p['ate_rmse_m_p90']:.3f} | "
            f"{p['final_position_error_m_mean']:.3f} | {100 * p['map_d_median_m_mean']:.1f} | "
            f"{len(p['failures'])} | {p['verdict']} |"
        )
    biased = [p for p in summary["pairs"] if p.get("bias")]
    if biased:
        lines += [
            "",
            "Scanner parameters estimated as states (bias-state), over the runs: the mean "
            "estimate ± the mean sd, the true mean, the mean squared error in sigmas (1 when "
            "the sd is honest), and the runs within 3σ. The truth of k is the global slope of "
            "the range error: 0 for the banded scanners drawn here.",
            "",
            "| back end | parameter | estimate ± sd | truth | error² [σ²] | within 3σ |",
            "|---|---|---|---|---|---|",
        ]
        for p in biased:
            for name, b in p["bias"].items():
                scale, unit = (1.0, "") if name == "k" else (100.0, " cm")
                sq = (
                    "n/a"
                    if b["error_sigmas_sq_mean"] is None
                    else f"{b['error_sigmas_sq_mean']:.1f}"
                )
                within = "n/a" if b["within_3_sigma"] is None else f"{b['within_3_sigma']:.0%}"
                lines.append(
                    f"| {p['backend']} | {name} | {scale * b['estimate_mean']:.4f} ± "
                    f"{scale * b['std_mean']:.4f}{unit} | {scale * b['truth_mean']:.4f}{unit} | "
                    f"{sq} | {within} |"
                )
    lines += ["", "![ANEES](anees.png)", "", "![ATE](ate.png)", "", "## Verdicts", ""]
    for p in summary["pairs"]:
        if not p["runs_ok"]:
            continue
        words = {
            "consistent": "its mean ANEES lies inside the band: its covariance matches its errors",
            "optimistic": "its mean ANEES lies above the band: it believes itself more accurate "
            "than it is",
            "conservative": "its mean ANEES lies below the band: it is more accurate than it "
            "believes",
        }[p["verdict"]]
        lines.append(
            f"- **{p['backend']} / {p['noise']}: {p['verdict']}** — {words} (ANEES "
            f"{p['anees_pose_mean']:.2f} against {p['band'][0]:.2f}–{p['band'][1]:.2f}; "
            f"{p['in_band_fraction']:.0%} of the steps inside)."
        )
    return "\n".join(lines) + "\n"


def describe_map_check(result: dict) -> str:
    """``lineslam eval --map``: the support of a run's walls by its log's returns."""
    frac = result["backed_fraction"]
    shown = "n/a" if frac is None else f"{100 * frac:.1f} %"
    return (
        f"map of {result['run']} against {result['log']} ({result['scans_used']} scans)\n"
        f"  {result['walls']} walls, {result['drawn_m']:.1f} m drawn: {shown} within "
        f"{100 * result['backing_distance_m']:.0f} cm of a return, "
        f"{result['unsupported_m']:.1f} m unsupported"
    )


def describe_scenarios(rows: list[dict]) -> str:
    """``lineslam scenarios``: each scenario's name, description, path and walls."""
    width = max(len(r["name"]) for r in rows)
    return "\n".join(
        f"{r['name']:<{width}}  {r['description']}{' (default)' if r['default'] else ''}\n"
        f"{'':<{width}}  path {r['length_m']:.1f} m, {r['duration_s']:.0f} s, {r['walls']} walls"
        for r in rows
    )


def read_notes(log) -> list[str]:
    """One line each for what a reader could not read of a log: that it ended early (where
    and why), that more than 1 % of its laser lines were refused (the commonest reason),
    scans a reader dropped (a bag's scans outside its odometry), odometry taken from a log's
    ODOM lines (its laser lines' poses never move), and lines of no kind a CARMEN
    log names (a kind that is not upper-case letters, digits and underscores: text glued to
    garbage, say). The CARMEN messages lineslam does not read (``TRUEPOS``, ``RAWLASER1``, ...)
    are counted in ``ignored_lines`` without a note."""
    report = log.report()
    notes = []
    ignored = report.get("ignored_lines", {})
    for reason, n in ignored.items():
        if " " in reason:  # a reason, not a line kind
            notes.append(f"{n} {'scans' if n > 1 else 'scan'} dropped: {reason}")
    unknown = {
        k: n for k, n in ignored.items() if " " not in k and not re.fullmatch(r"[A-Z][A-Z0-9_]*", k)
    }
    if unknown:
        first, n = next(iter(unknown)), sum(unknown.values())
        notes.append(
            f"{n} {'lines' if n > 1 else 'line'} of no known kind skipped "
            f"(the first: {first[:20]!r})"
        )
    if report.get("odometry_source") == "ODOM lines":
        notes.append(
            f"the laser lines' robot poses never move: the robot's odometry is interpolated "
            f"from the log's {report['odom_lines']} ODOM lines"
        )
    if report.get("ended_early"):
        notes.append(
            f"{report['path']} ended early, {report['ended_early']}; mapping the "
            f"{report['scans']} scans read before"
        )
    refused = report.get("malformed_lines", 0)
    if refused > 0.01 * (refused + report["scans"]):
        reasons = report.get("refused_by_reason") or {}
        first = next(iter(reasons), "")
        notes.append(
            f"{refused} of {refused + report['scans']} lines refused"
            + (f" (most: {first})" if first else "")
        )
    return notes
