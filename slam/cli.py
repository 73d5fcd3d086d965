"""The ``lineslam`` command.

Each subcommand parses its arguments, calls library functions, prints a human summary (or JSON
with ``--json``) and maps deliberate errors (:class:`features.LineslamError`) to one line on
stderr and exit code 1. Subcommands grow with the issues.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

from features.errors import LineslamError
from features.noise import NoisePolicy

#: the --noise choices: the noise policies of features.noise
NOISE_CHOICES = [p.value for p in NoisePolicy]
#: the --backend choices (slam.run.BACKENDS, spelled out so that --help needs no numpy)
BACKENDS = ("ekf", "ekf-fej", "isam2", "batch")


def package_version() -> str:
    try:
        return version("lineslam")
    except PackageNotFoundError:  # running from a source tree without an install
        return "0+unknown"


def _cmd_demo(args: argparse.Namespace) -> int:
    from pathlib import Path

    from slam.demo import run_demo

    if args.seed < 0:
        raise LineslamError(f"--seed must be non-negative, got {args.seed}")
    if args.steps is not None and args.steps < 2:
        raise LineslamError(f"--steps must be at least 2, got {args.steps}")
    backends = tuple(b.strip() for b in args.backends.split(",") if b.strip())
    policies = tuple(n.strip() for n in args.noise.split(",") if n.strip())
    bad = (set(backends) - set(BACKENDS)) | (set(policies) - set(NOISE_CHOICES))
    if bad or not backends or not policies:
        raise LineslamError(f"unknown back ends or noise policies: {', '.join(sorted(bad))}")
    out = writable_folder(Path(args.out))
    try:
        result = run_demo(
            out,
            seed=args.seed,
            steps=args.steps,
            quiet=args.quiet or args.json,
            version=package_version(),
            backends=backends,
            policies=policies,
        )
    except OSError as exc:
        raise LineslamError(f"cannot write to {out}: {exc.strerror}") from None
    if args.json:
        print(json.dumps({k: v for k, v in result.items() if k != "table"}, indent=2))
    else:
        scenario = result["runs"][0]["scenario"]
        print(f"lineslam demo: {' vs '.join(policies)}, on {scenario} (seed {args.seed})\n")
        print(result["table"])
        print(
            f"wrote {', '.join(result['files'])} to {out}/ "
            f"(logging took {result['viz_overhead_fraction']:.0%} of the runs' time)"
        )
        print(f"open the recording with:  rerun {out}/demo.rrd")
    return 0


def writable_folder(out):
    """Create ``out`` if needed and prove it is writable before any work is done."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".lineslam-write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise LineslamError(f"cannot write to output folder {out}: {exc.strerror}") from None
    return out


def writable_file(path):
    """Prove before any work that ``path`` can be written (its folder exists, it is no folder)."""
    if path.is_dir():
        raise LineslamError(f"{path} is a folder; give a file name such as {path / 'run.rrd'}")
    writable_folder(path.parent if str(path.parent) else Path("."))
    return path


def _cmd_scenarios(args: argparse.Namespace) -> int:
    from scenarios.library import list_scenarios

    rows = list_scenarios()
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    width = max(len(r["name"]) for r in rows)
    for r in rows:
        mark = " (default)" if r["default"] else ""
        print(
            f"{r['name']:<{width}}  {r['description']}{mark}\n{'':<{width}}  "
            f"path {r['length_m']:.1f} m, {r['duration_s']:.0f} s, {r['walls']} walls"
        )
    return 0


def _cmd_paper(args: argparse.Namespace) -> int:
    from pathlib import Path

    from scenarios.paper import paper_markdown, run_paper
    from viz.paper_figures import write_paper_figures

    if not 10 <= args.scans <= 100_000:
        raise LineslamError(f"--scans must be between 10 and 100000, got {args.scans}")
    if args.seed < 0:
        raise LineslamError(f"--seed must be non-negative, got {args.seed}")
    out = writable_folder(Path(args.out))
    result = run_paper(n_scans=args.scans, seed=args.seed)
    result["version"] = package_version()
    try:
        (out / "paper.json").write_text(json.dumps(result, indent=1) + "\n")
        (out / "paper.md").write_text(paper_markdown(result))
        figures = write_paper_figures(result, out)
    except OSError as exc:
        raise LineslamError(f"cannot write to {out}: {exc.strerror}") from None
    summary = {
        "out": str(out),
        "files": ["paper.json", "paper.md"] + [f.name for f in figures],
        "fraction_inside": {e["name"]: e["fraction_inside"] for e in result["experiments"]},
    }
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"lineslam paper: {args.scans} scans per position, seed {args.seed}")
        for name, frac in summary["fraction_inside"].items():
            print(f"  {name}: opening angle within the worst-case bound at {frac:.0%} of positions")
        print(f"  wrote {len(summary['files'])} files to {out}/ (paper.md has the tables)")
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from scenarios.library import build_scenario
    from slam.run import (
        SimulatedSource,
        TraceObserver,
        default_extraction,
        finish_backend,
        run_slam,
        summarize,
    )

    out = _run_outputs(args)
    scenario = build_scenario(args.scenario)
    source = SimulatedSource(scenario, seed=args.seed, steps=args.steps)
    extraction = default_extraction(args.noise)
    backend = make_backend(args, source.poses[0].as_array(), scenario.T_robot_laser, extraction)
    watch = args.rrd is not None or args.spawn
    trace = TraceObserver() if watch else None
    result = run_slam(source, backend, extraction, trace)
    result = finish_backend(result, backend, args.backend)
    meta = {
        "scenario": scenario.name,
        "backend": args.backend,
        "noise": args.noise,
        "association": args.association,
        "update": args.update,
        "robust": args.robust if args.backend in ("isam2", "batch") else None,
        "seed": args.seed,
        "version": package_version(),
    }
    summary = summarize(result, meta, source.true_lines)
    if watch:
        logging = _record_run(args, args.noise, trace, result, scenario.world.walls)
        summary["viz_overhead_fraction"] = (logging + trace.seconds) / (
            result.runtime_s - trace.seconds
        )
    return _report_run(args, result, summary, out, describe_run)


def _run_outputs(args):
    """Check a SLAM command's common arguments before any work; returns the --out folder."""
    if args.seed < 0:
        raise LineslamError(f"--seed must be non-negative, got {args.seed}")
    if args.steps is not None and args.steps < 2:
        raise LineslamError(f"--steps must be at least 2, got {args.steps}")
    out = writable_folder(Path(args.out)) if args.out else None
    if args.rrd is not None:
        writable_file(Path(args.rrd))
    return out


def _record_run(args, prefix: str, trace, result, walls=None) -> float:
    """The rerun recording of one run (--rrd / --spawn); returns the seconds it took."""
    from viz.rerun_log import Recording, blueprint

    start = time.perf_counter()
    recording = Recording(
        rrd_path=args.rrd,
        spawn=args.spawn,
        blueprint=blueprint([prefix], bias=args.noise == "bias-state"),
    )
    if walls is not None:
        recording.log_walls(prefix, walls)
    recording.log_run(prefix, trace.trace(result))
    recording.close()
    return time.perf_counter() - start


def _report_run(args, result, summary: dict, out, describe) -> int:
    """Write summary.json, the TUM files and the map under --out; print JSON or ``describe``."""
    from slam.run import write_run_outputs

    if out is not None:
        try:
            summary["files"] = write_run_outputs(result, summary, out)
        except OSError as exc:
            raise LineslamError(f"cannot write to {out}: {exc.strerror}") from None
    print(json.dumps(summary, indent=2) if args.json else describe(summary, out))
    return 0


def make_backend(args, pose0, T_robot_laser, extraction):
    """The back end the command's arguments name (see :func:`slam.run.make_backend`)."""
    from slam.association import AssociationConfig
    from slam.run import make_backend as build

    return build(
        args.backend,
        pose0,
        T_robot_laser,
        extraction,
        AssociationConfig(method=getattr(args, "association", "jcbb")),
        update_mode=getattr(args, "update", "stacked"),
        robust=getattr(args, "robust", "none"),
    )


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
    if out is not None:
        text += f"\n  wrote {', '.join(s['files'])} to {out}/"
    return text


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


def make_executor(args):
    """The executor of a sweep, and a function that shuts it down."""
    if args.scheduler or args.dask_local:
        try:
            from dask.distributed import Client, LocalCluster
        except ImportError:
            raise LineslamError(
                "Dask is not installed: pip install 'lineslam[dask]' (or use --workers)"
            ) from None
        try:
            if args.scheduler:
                client = Client(args.scheduler, timeout="10s")
                cluster = None
            else:
                cluster = LocalCluster(
                    n_workers=args.dask_local,
                    threads_per_worker=1,
                    host="127.0.0.1",
                    dashboard_address=None,
                )
                client = Client(cluster)
        except (OSError, TimeoutError) as exc:
            raise LineslamError(f"cannot reach the Dask scheduler: {exc}") from None

        def close():
            client.close()
            if cluster is not None:
                cluster.close()

        return client.get_executor(pure=False), close
    if args.workers == 1:
        return None, lambda: None
    from concurrent.futures import ProcessPoolExecutor

    pool = ProcessPoolExecutor(max_workers=args.workers)
    return pool, pool.shutdown


def _cmd_compare(args: argparse.Namespace) -> int:
    import os

    from scenarios.library import build_scenario
    from slam.sweep import RunTask, aggregate, compare_markdown, run_sweep
    from viz.compare_figures import write_compare_figures

    backends = [b.strip() for b in args.backends.split(",") if b.strip()]
    noises = [n.strip() for n in args.noise.split(",") if n.strip()]
    bad = set(backends) - set(BACKENDS)
    bad |= set(noises) - set(NOISE_CHOICES)
    if bad or not backends or not noises:
        raise LineslamError(f"unknown back ends or noise policies: {', '.join(sorted(bad))}")
    if args.runs < 1 or args.seed < 0:
        raise LineslamError("--runs must be >= 1 and --seed >= 0")
    if args.workers is None:
        args.workers = os.cpu_count() or 1
    build_scenario(args.scenario)  # a clear error for an unknown name, before any work
    out = writable_folder(Path(args.out))
    pairs = tuple((b, n) for b in backends for n in noises)
    tasks = [RunTask(args.scenario, args.seed + i, pairs, args.steps) for i in range(args.runs)]
    from tqdm import tqdm

    bar = tqdm(
        total=args.runs, desc="runs", unit="run", disable=args.quiet or args.json, file=sys.stderr
    )
    executor, close = make_executor(args)
    start = time.perf_counter()
    try:
        results = run_sweep(tasks, executor, progress=lambda: bar.update(1))
    finally:
        close()
        bar.close()
    elapsed = time.perf_counter() - start
    summary = aggregate(results, pairs)
    meta = {
        "scenario": args.scenario,
        "seed": args.seed,
        "steps": args.steps,
        "engine": "dask" if (args.scheduler or args.dask_local) else f"{args.workers} workers",
        "elapsed_s": elapsed,
        "version": package_version(),
    }
    summary.update(meta)
    try:
        (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
        (out / "report.md").write_text(compare_markdown(summary, meta))
        write_compare_figures(summary, out)
    except OSError as exc:
        raise LineslamError(f"cannot write to {out}: {exc.strerror}") from None
    if args.json:
        print(json.dumps(summary, indent=1))
    else:
        print(
            f"lineslam compare: {args.runs} runs of {args.scenario} in {elapsed:.0f} s "
            f"({meta['engine']})"
        )
        for p in summary["pairs"]:
            if p["runs_ok"]:
                print(
                    f"  {p['backend']:>5} / {p['noise']:<16} ANEES {p['anees_pose_mean']:8.2f}"
                    f" (band {p['band'][0]:.2f}-{p['band'][1]:.2f}), {p['in_band_fraction']:.0%}"
                    f" of steps in band, ATE {p['ate_rmse_m_mean']:.3f} m, "
                    f"{len(p['failures'])} failures: {p['verdict']}"
                )
            else:
                print(
                    f"  {p['backend']:>5} / {p['noise']:<16} all {len(p['failures'])} runs failed"
                )
        print(f"  wrote summary.json, report.md, anees.png, ate.png to {out}/")
    return 0


def _cmd_emulate(args: argparse.Namespace) -> int:
    import os

    import numpy as np

    from scenarios.library import build_scenario
    from sensors.emulator import Emulator
    from sensors.simulated_pls import SimulatedPLS

    if not 0.0 <= args.faults < 1.0:
        raise LineslamError(f"--faults must be a probability in [0, 1), got {args.faults}")
    scenario = build_scenario(args.scenario)
    stamps, poses = scenario.path.sample(0.04)  # the PLS's scan rate
    pls_sim = SimulatedPLS(scenario.scanner)
    rng = np.random.default_rng(args.seed)

    def scans():
        for stamp, pose in zip(stamps, scenario.laser_poses(poses), strict=True):
            yield pls_sim.measure(scenario.world.walls, pose, rng, float(stamp)).scan.ranges

    emulator = Emulator(
        scans(), baud=args.baud, model=args.model, faults=args.faults, seed=args.seed
    )
    if args.link:
        try:
            if os.path.lexists(args.link):
                os.remove(args.link)
            os.symlink(emulator.path, args.link)
        except OSError as exc:
            raise LineslamError(f"cannot create the link {args.link}: {exc.strerror}") from None
    print(
        f"lineslam emulate: a {args.model.upper()} on {args.link or emulator.path} "
        f"({emulator.path}), {args.baud} baud, scenario {scenario.name}, faults {args.faults}"
        " — Ctrl-C to stop",
        flush=True,
    )
    import signal

    def interrupted(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, interrupted)  # stop cleanly on Ctrl-C and on kill
    try:
        emulator.serve()
    except KeyboardInterrupt:
        pass
    finally:
        emulator.close()
        if args.link and os.path.islink(args.link):
            os.remove(args.link)
    print(f"sent {len(emulator.sent)} scans; injected {emulator.injected}")
    return 0


def _online_backend(name: str, extraction):
    import numpy as np

    from features import Pose2
    from slam.run import make_backend as build

    # the start pose defines the world frame; the PLS sits at the robot's origin here
    return build(name, np.zeros(3), Pose2(0.0, 0.0, 0.0), extraction)


def _finish_session(stats: dict, extra: dict, args, trace=None) -> int:
    result = stats.pop("result", None)
    if trace is not None and result is not None:
        from viz.rerun_log import Recording, blueprint

        recording = Recording(rrd_path=args.rrd, spawn=args.spawn, blueprint=blueprint(["live"]))
        recording.log_run("live", trace.trace(result))
        recording.close()
    stats.update(extra)
    stats["version"] = package_version()
    if args.out:
        out = writable_folder(Path(args.out))
        (out / "summary.json").write_text(json.dumps(stats, indent=1) + "\n")
    if args.json:
        print(json.dumps(stats, indent=1))
    else:
        print(
            f"{stats['scans_received']} scans, {stats['landmarks']} landmarks, "
            f"{stats['mean_processing_ms']:.1f} ms per scan"
            + (f", dropped {stats['telegrams_dropped']}" if "telegrams_dropped" in stats else "")
        )
    return 0


def _cmd_online(args: argparse.Namespace) -> int:
    from sensors.pls_driver import PLSDriver
    from sensors.recording import Recorder
    from slam.online import map_scans
    from slam.run import default_extraction

    if args.scans < 1:
        raise LineslamError(f"--scans must be at least 1, got {args.scans}")
    follower = None
    if args.odometry != "none":
        from sensors.recording import OdometryFollower

        if not args.odometry.startswith("carmen:"):
            raise LineslamError("--odometry takes none or carmen:PATH")
        follower = OdometryFollower(args.odometry.split(":", 1)[1])
    if args.rrd is not None:
        writable_file(Path(args.rrd))
    recorder = Recorder(args.record) if args.record else None
    driver = PLSDriver(args.port, model=args.model, baud=args.baud)
    extraction = default_extraction(args.noise)
    backend = _online_backend(args.backend, extraction)
    from slam.run import TraceObserver

    trace = TraceObserver() if (args.rrd or args.spawn) else None
    last = [time.monotonic()]

    def status(n, backend):
        if not args.quiet and time.monotonic() - last[0] > 1.0:
            last[0] = time.monotonic()
            print(
                f"\r{n} scans, {backend.ekf.n_landmarks} landmarks, dropped "
                f"{sum(driver.parser.dropped.values())}",
                end="",
                file=sys.stderr,
                flush=True,
            )

    try:
        driver.start()
        scans = driver.scans(args.scans, on_telegram=recorder.telegram if recorder else None)
        # Ctrl-C (SIGINT) ends the session inside map_scans, which keeps what was mapped
        stats = map_scans(
            scans,
            backend,
            extraction,
            status,
            arrival=lambda: driver.last_arrival,
            odometry_source=follower,
            observer=trace,
        )
        if not stats["interrupted"]:
            driver.stop()
    finally:
        driver.close()
        if recorder is not None:
            recorder.close()
    return _finish_session(
        stats,
        {
            "telegrams_dropped": dict(driver.dropped),
            "port": args.port,
            "noise": args.noise,
            "backend": args.backend,
        },
        args,
        trace,
    )


def _cmd_replay(args: argparse.Namespace) -> int:
    from sensors.recording import is_recording

    path = Path(args.log)
    if not path.is_file():
        raise LineslamError(f"no such file: {path}")
    if is_recording(path):
        return _replay_recording(path, args)
    return _replay_carmen(path, args)


def _replay_recording(path: Path, args) -> int:
    """A recording of ``lineslam online``: mapped by the same loop, so bit for bit the same."""
    import numpy as np

    from features import Scan
    from sensors import pls
    from sensors.recording import read_recording
    from slam.online import map_scans
    from slam.run import default_extraction

    for option, default in (("odometry", None), ("relations", None), ("backend", "ekf")):
        if getattr(args, option) != default:
            raise LineslamError(
                f"--{option} applies to CARMEN logs; {path} is a lineslam recording"
            )
    records, truncated = read_recording(path)
    bearings = np.linspace(-np.pi / 2, np.pi / 2, 361)
    scans = []
    for r in records:
        if r.kind == "T":
            values = pls.decode_measured_values(r.payload)
            scans.append(Scan(bearings, values.ranges, r.stamp))
    extraction = default_extraction(args.noise)
    stats = map_scans(iter(scans), _online_backend("ekf", extraction), extraction)
    return _finish_session(
        stats, {"log": str(path), "truncated_last_record": truncated, "noise": args.noise}, args
    )


def _replay_carmen(path: Path, args) -> int:
    from sensors.carmen import read_carmen
    from slam.relations import DEFAULT_TOLERANCE, evaluate_relations, read_relations
    from slam.replay import LogSource, log_extraction, parse_odometry_noise
    from slam.run import (
        Observers,
        ProgressObserver,
        TraceObserver,
        finish_backend,
        run_slam,
        summarize,
    )

    out = _run_outputs(args)
    relations = read_relations(args.relations) if args.relations else None
    model = parse_odometry_noise(args.odometry_noise)
    log = read_carmen(path)
    mode = args.odometry or "log"
    source = LogSource(log, mode, model, seed=args.seed, steps=args.steps)
    extraction, scanner = log_extraction(log, args.noise)
    backend = make_backend(args, source.pose0, source.T_robot_laser, extraction)
    watch = args.rrd is not None or args.spawn
    trace = TraceObserver() if watch else None
    progress = ProgressObserver(len(source), path.name, quiet=args.quiet or args.json)
    observer = Observers(progress, trace) if trace is not None else progress
    result = run_slam(source, backend, extraction, observer)
    result = finish_backend(result, backend, args.backend)
    duration = log.duration_s
    if duration is not None and args.steps is not None:
        duration = float(source.stamps[-1] - source.stamps[0])
    meta = {
        "log": str(path),
        "backend": args.backend,
        "noise": args.noise,
        "scanner": scanner,
        "odometry": mode,
        "odometry_noise": model.describe(),
        "reference": "the poses logged on the laser lines" if mode == "synthetic" else None,
        "seed": args.seed,
        "version": package_version(),
        "read": log.report(),
    }
    summary = summarize(result, meta)
    summary["log_duration_s"] = duration
    summary["real_time_factor"] = (
        duration / result.runtime_s if duration is not None and result.runtime_s > 0 else None
    )
    if relations is not None:
        tolerance = DEFAULT_TOLERANCE if args.tolerance is None else args.tolerance
        summary["relations"] = evaluate_relations(
            result.stamps, result.estimate, relations, tolerance
        )
    if watch:
        _record_run(args, mode, trace, result)
    return _report_run(args, result, summary, out, describe_replay)


def describe_replay(summary: dict, out) -> str:
    s = summary
    read = s["read"]
    rt = s["real_time_factor"]
    lines = [
        f"lineslam replay: {Path(s['log']).name} ({read['scans']} scans, clock {read['clock']}, "
        f"{read['malformed_lines']} malformed lines), {s['backend']}, noise {s['noise']}, "
        f"odometry {s['odometry']}",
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
    if "relations" in s:
        r = s["relations"]
        lines.append(
            f"  relations: {r['matched']}/{r['total']} matched, translation "
            f"{r['trans_abs_mean_m']:.3f} ± {r['trans_abs_std_m']:.3f} m, rotation "
            f"{r['rot_abs_mean_deg']:.2f} ± {r['rot_abs_std_deg']:.2f}°"
        )
    if out is not None:
        lines.append(f"  wrote {', '.join(s['files'])} to {out}/")
    return "\n".join(lines)


def _cmd_eval(args: argparse.Namespace) -> int:
    from slam.metrics import read_tum
    from slam.relations import evaluate_relations, read_relations

    relations = read_relations(args.relations)
    stamps, poses = read_tum(args.trajectory)
    result = evaluate_relations(stamps, poses, relations, args.tolerance)
    result["trajectory"] = str(args.trajectory)
    result["relations_file"] = str(args.relations)
    if args.out:
        out = writable_folder(Path(args.out))
        (out / "summary.json").write_text(json.dumps({"relations": result}, indent=2) + "\n")
    if args.json:
        print(json.dumps({"relations": result}, indent=2))
    else:
        r = result
        print(
            f"lineslam eval: {r['matched']} of {r['total']} relations matched "
            f"(tolerance {r['tolerance_s']:g} s)\n"
            f"  translation  {r['trans_abs_mean_m']:.4f} ± {r['trans_abs_std_m']:.4f} m   "
            f"squared {r['trans_sq_mean_m2']:.5f} ± {r['trans_sq_std_m2']:.5f} m²   "
            f"max {r['trans_abs_max_m']:.3f} m\n"
            f"  rotation     {r['rot_abs_mean_deg']:.3f} ± {r['rot_abs_std_deg']:.3f}°   "
            f"squared {r['rot_sq_mean_deg2']:.3f} ± {r['rot_sq_std_deg2']:.3f} deg²"
        )
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lineslam",
        description="Line-feature SLAM for SICK PLS/LMS scanners with random and systematic "
        "line uncertainty (Diosi & Kleeman, ACRA 2003).",
    )
    parser.add_argument("--version", action="version", version=f"lineslam {package_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    demo = sub.add_parser(
        "demo",
        help="the main job: naive vs inflated vs bias-state SLAM on the default scenario",
        description="Run the EKF (and the other --backends) with each noise policy on the same "
        "simulated corridor-loop data; print a table and write demo.rrd, summary.json, "
        "report.md and PNG figures (the recording and figures show the EKF runs).",
    )
    demo.add_argument("--out", default="demo-output", help="output folder (default demo-output)")
    demo.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    demo.add_argument("--steps", type=int, default=None, help="only the first K steps")
    demo.add_argument(
        "--backends",
        default="ekf,isam2",
        help="back ends to compare (default ekf,isam2; ekf-fej and batch also available)",
    )
    demo.add_argument(
        "--noise",
        default="naive,inflated,bias-state",
        help="noise policies (default naive,inflated,bias-state; also inflated-sources)",
    )
    demo.add_argument("--quiet", action="store_true", help="no progress bar")
    demo.add_argument("--json", action="store_true", help="print the result as JSON")
    demo.set_defaults(func=_cmd_demo)

    run = sub.add_parser(
        "run",
        help="run SLAM on a simulated scenario",
        description="Simulate a scenario (seeded), run the SLAM back end on it, and report "
        "accuracy and consistency; with --out, write summary.json, TUM trajectories and the map.",
    )
    run.add_argument(
        "--scenario", default="corridor-loop", help="scenario name (lineslam scenarios)"
    )
    run.add_argument(
        "--backend",
        default="ekf",
        choices=list(BACKENDS),
        help="SLAM back end: the EKF, the EKF with first-estimates Jacobians (ekf-fej), gtsam "
        "iSAM2 (online), or batch LM",
    )
    run.add_argument(
        "--noise",
        default="inflated",
        choices=NOISE_CHOICES,
        help="line noise policy (default inflated)",
    )
    run.add_argument(
        "--association",
        default="jcbb",
        choices=["nn", "jcbb"],
        help="data association (default jcbb)",
    )
    run.add_argument(
        "--update",
        default="stacked",
        choices=["stacked", "sequential"],
        help="one stacked update per scan, or one update per line",
    )
    run.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    run.add_argument("--steps", type=int, default=None, help="only the first K steps")
    run.add_argument("--out", default=None, help="output folder for summary.json and files")
    run.add_argument(
        "--robust",
        default="none",
        choices=["none", "huber", "cauchy"],
        help="robust kernel on the line factors (isam2 and batch back ends)",
    )
    run.add_argument("--rrd", default=None, help="write a rerun recording to this .rrd file")
    run.add_argument("--spawn", action="store_true", help="open the rerun viewer live")
    run.add_argument("--json", action="store_true", help="print the summary as JSON")
    run.set_defaults(func=_cmd_run)

    cmp_ = sub.add_parser(
        "compare",
        help="Monte Carlo comparison of back ends and noise policies",
        description="Run N simulated runs (each with its own scanner and noise, seed S+i) "
        "through every back end x noise policy and report consistency (ANEES against the chi2 "
        "band) and accuracy.",
    )
    cmp_.add_argument("--scenario", default="corridor-loop")
    cmp_.add_argument("--runs", type=int, default=20)
    cmp_.add_argument(
        "--backends", default="ekf", help="comma-separated: ekf, ekf-fej, isam2, batch"
    )
    cmp_.add_argument(
        "--noise",
        default="naive,inflated",
        help="comma-separated: " + ", ".join(NOISE_CHOICES),
    )
    cmp_.add_argument("--seed", type=int, default=0)
    cmp_.add_argument("--steps", type=int, default=None, help="only the first K steps of each run")
    cmp_.add_argument("--out", default="out/compare")
    cmp_.add_argument(
        "--workers",
        type=int,
        default=None,
        help="local processes (default: the machine's cores; 1 = in this process)",
    )
    cmp_.add_argument("--scheduler", default=None, help="tcp://HOST:PORT of a Dask scheduler")
    cmp_.add_argument(
        "--dask-local",
        type=int,
        default=None,
        metavar="K",
        help="start a local Dask cluster of K workers on 127.0.0.1",
    )
    cmp_.add_argument("--quiet", action="store_true", help="no progress bar")
    cmp_.add_argument("--json", action="store_true", help="print summary.json")
    cmp_.set_defaults(func=_cmd_compare)

    emu = sub.add_parser(
        "emulate",
        help="an emulated PLS/LMS on a pseudo-terminal",
        description="Open a pty that behaves like the scanner: it answers the commands, streams "
        "B0 telegrams of the simulator driving a scenario at the link's rate, and can inject "
        "faults.",
    )
    emu.add_argument("--scenario", default="corridor-loop")
    emu.add_argument("--baud", type=int, default=9600, choices=[9600, 19200, 38400, 500000])
    emu.add_argument("--model", default="pls", choices=["pls", "lms"])
    emu.add_argument(
        "--faults", type=float, default=0.0, help="probability of a fault per telegram"
    )
    emu.add_argument("--link", default=None, help="create this symlink to the pty")
    emu.add_argument(
        "--odometry-out",
        default=None,
        help="write the robot's odometry as CARMEN ODOM lines to this file/FIFO/pty",
    )
    emu.add_argument("--seed", type=int, default=0)
    emu.set_defaults(func=_cmd_emulate)

    onl = sub.add_parser(
        "online",
        help="map live from a PLS/LMS on a serial port (or an emulator's pty)",
        description="Map live with the EKF; without odometry the motion model is a random walk "
        "(line-only SLAM). --record keeps every telegram for lineslam replay.",
    )
    onl.add_argument("--port", required=True, help="serial device or pty")
    onl.add_argument("--model", default="pls", choices=["pls", "lms"])
    onl.add_argument("--baud", type=int, default=9600, choices=[9600, 19200, 38400, 500000])
    onl.add_argument("--noise", default="inflated", choices=NOISE_CHOICES)
    onl.add_argument(
        "--odometry",
        default="none",
        help="none (random walk) or carmen:PATH (ODOM lines from a file/FIFO/pty)",
    )
    onl.add_argument("--backend", default="ekf", choices=["ekf", "ekf-fej", "isam2"])
    onl.add_argument("--rrd", default=None, help="write a rerun recording to this .rrd file")
    onl.add_argument("--spawn", action="store_true", help="open the rerun viewer")
    onl.add_argument("--record", default=None, help="append every telegram to this file")
    onl.add_argument("--scans", type=int, default=100, help="stop after N scans (default 100)")
    onl.add_argument("--out", default=None, help="write summary.json here")
    onl.add_argument("--quiet", action="store_true", help="no live status")
    onl.add_argument("--json", action="store_true", help="print the summary as JSON")
    onl.set_defaults(func=_cmd_online)

    rep = sub.add_parser(
        "replay",
        help="map a recorded log: a CARMEN log, or a recording of lineslam online",
        description="Map a CARMEN log (FLASER/ROBOTLASER1/ODOM/PARAM, plain or .gz) with any back "
        "end. --odometry log uses the poses logged on the laser lines as odometry (raw logs); "
        "--odometry synthetic treats them as the reference trajectory (the 'corrected' logs) "
        "and simulates noisy odometry from them. A recording of lineslam online is mapped "
        "again bit for bit.",
    )
    rep.add_argument("log", help="a CARMEN log, or a recording (lineslam online --record)")
    rep.add_argument("--backend", default="ekf", choices=list(BACKENDS))
    rep.add_argument("--noise", default="inflated", choices=NOISE_CHOICES)
    rep.add_argument(
        "--odometry",
        default=None,
        choices=["log", "synthetic"],
        help="log (default): the logged robot poses are odometry; synthetic: they are the "
        "reference and odometry is simulated from them",
    )
    rep.add_argument(
        "--odometry-noise",
        default=None,
        metavar="NAME=VALUE,...",
        help="odometry noise model (alpha1..alpha4, wheel_radius_error_left/right, "
        "wheel_base_error, wheel_base); default " + "the replay model (see README)",
    )
    rep.add_argument("--seed", type=int, default=0, help="seed of the synthetic odometry")
    rep.add_argument("--steps", type=int, default=None, help="only the first K scans")
    rep.add_argument("--relations", default=None, help="score the trajectory on this file")
    rep.add_argument(
        "--tolerance", type=float, default=None, help="stamp tolerance for --relations (s)"
    )
    rep.add_argument("--out", default=None, help="write summary.json, TUM files and map.json")
    rep.add_argument("--rrd", default=None, help="write a rerun recording to this .rrd file")
    rep.add_argument("--spawn", action="store_true", help="open the rerun viewer")
    rep.add_argument("--quiet", action="store_true", help="no progress bar")
    rep.add_argument("--json", action="store_true", help="print the summary as JSON")
    rep.set_defaults(func=_cmd_replay)

    ev = sub.add_parser(
        "eval",
        help="score a trajectory on ground-truth relations (Kuemmerle et al. 2009)",
        description="Match each relation's two stamps to the trajectory's poses, compose the "
        "SE(2) relative pose and report mean ± std of the absolute and squared translational "
        "and rotational errors. Refuses when fewer than 90 %% of the relations match.",
    )
    ev.add_argument("--relations", required=True, help="relations file (t1 t2 dx dy dz r p yaw)")
    ev.add_argument("--trajectory", required=True, help="TUM trajectory (t x y z qx qy qz qw)")
    ev.add_argument(
        "--tolerance", type=float, default=0.01, help="stamp tolerance in seconds (0.01)"
    )
    ev.add_argument("--out", default=None, help="write summary.json here")
    ev.add_argument("--json", action="store_true", help="print the result as JSON")
    ev.set_defaults(func=_cmd_eval)

    scen = sub.add_parser("scenarios", help="list the named scenarios")
    scen.add_argument("--json", action="store_true", help="print the list as JSON")
    scen.set_defaults(func=_cmd_scenarios)

    paper = sub.add_parser(
        "paper",
        help="reproduce the paper's experiments (Figs. 2, 5-7, 10-13)",
        description="Simulate the paper's quantizer, bias and corner experiments and write "
        "paper.json, paper.md and PNG figures.",
    )
    paper.add_argument("--out", default="out/paper", help="output folder (default out/paper)")
    paper.add_argument("--scans", type=int, default=3000, help="scans per position (3000)")
    paper.add_argument("--seed", type=int, default=2003, help="random seed (2003)")
    paper.add_argument("--json", action="store_true", help="print the summary as JSON")
    paper.set_defaults(func=_cmd_paper)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    try:
        return int(args.func(args))
    except LineslamError as exc:
        print(f"lineslam {args.command}: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
