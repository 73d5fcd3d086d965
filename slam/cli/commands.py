"""The thin commands of ``lineslam``: one function per command, each parsing nothing (the
parser is :mod:`slam.cli.parser`) — it resolves the configuration, calls the library, writes
the files, and prints a summary (the mapping commands' from :mod:`slam.io.report`; JSON with
``--json``). Deliberate errors (:class:`features.LineslamError`) become one line on stderr and
exit code 1; a malformed argument is one line and exit code 2.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import replace
from pathlib import Path

from features.errors import LineslamError
from slam.backends.registry import LIVE_ESTIMATORS
from slam.cli.parser import build_parser, config_flags, package_version
from slam.config import (
    REAL_BACKENDS,
    REPLAY_NOTE,
    SlamConfig,
    config_dict,
    dump_config,
    printed_defaults,
    read_config,
    resolve,
)
from slam.io.outputs import writable_file, writable_folder, write_json
from slam.jobs.live_view import ViewerOptions

__all__ = ["build_parser", "main", "package_version"]


# --- shared helpers ----------------------------------------------------------------------------


def _outputs(args):
    """Prove the output places writable before any work; returns the --out folder or None."""
    if vars(args).get("rrd") is not None:
        writable_file(args.rrd)
    return writable_folder(args.out) if args.out else None


def _config(args, backend: str | None = None) -> SlamConfig:
    """The configuration of this command: its defaults (``backend`` the default back end
    when given), then ``--config FILE``, then the options given."""
    file_values = read_config(args.config) if vars(args).get("config") else None
    return resolve(args.command, file_values, config_flags(args), backend)


def _viewer(args) -> ViewerOptions:
    """Where the command's live view goes (``--rrd``, ``--spawn``, ``--connect``, ``--serve``,
    ``--view-rate``)."""
    return ViewerOptions(args.rrd, args.spawn, args.connect, args.serve, args.view_rate)


def _write(out, write) -> None:
    """Run ``write()``; an OS error is a one-line error naming ``out``."""
    try:
        write()
    except OSError as exc:
        raise LineslamError(f"cannot write to {out}: {exc.strerror}") from None


def _report_run(
    args, result, summary: dict, out, describe, keeper=None, mount=None, per_relation=None
) -> int:
    """Write summary.json, the TUM files and the maps under --out (the grid's free space from
    the scans ``keeper`` kept; the relations' table and figure with ``per_relation``); print
    JSON or ``describe`` and a note for a grid not written; exit 130 after a Ctrl-C."""
    from slam.io.outputs import write_run_outputs

    if out is not None:
        scans = keeper.scans if keeper is not None else ()
        keep = keeper is not None and mount is not None
        returns = keeper.returns(result.estimate, mount) if keep else None
        _write(
            out,
            lambda: summary.__setitem__(
                "files",
                write_run_outputs(result, summary, out, scans, mount, per_relation, returns),
            ),
        )
    print(json.dumps(summary, indent=2) if args.json else describe(summary, out))
    if (why := summary.get("occupancy_grid_error")) is not None:  # the others are written
        print(f"lineslam: note: no map.pgm: {why}", file=sys.stderr)
    if result.interrupted:
        print(f"lineslam: interrupted after {len(result.stamps)} steps; written", file=sys.stderr)
    return 130 if result.interrupted else 0


# --- commands ----------------------------------------------------------------------------------


def _cmd_demo(args) -> int:
    from slam.jobs.demo import run_demo

    config, out, result = _config(args), writable_folder(args.out), {}
    _write(
        out,
        lambda: result.update(
            run_demo(
                out,
                seed=args.seed,
                steps=args.steps,
                quiet=args.quiet or args.json,
                version=package_version(),
                backends=args.backends,
                policies=args.noise,
                ekf_engine=config.ekf.engine,
                base=config,
                workers=args.workers,
            )
        ),
    )
    if args.json:
        print(json.dumps({k: v for k, v in result.items() if k != "table"}, indent=2))
    else:
        scenario = result["runs"][0]["scenario"]
        print(f"lineslam demo: {' vs '.join(args.noise)}, on {scenario} (seed {args.seed})\n")
        print(result["table"])
        print(
            f"wrote {', '.join(result['files'])} to {out}/ "
            f"(logging took {result['viz_overhead_fraction']:.0%} of the runs' time)"
        )
        print(f"open the recording with:  rerun {out}/demo.rrd")
    return 0


def _cmd_scenarios(args) -> int:
    from scenarios.library import list_scenarios
    from slam.io.report import describe_scenarios

    rows = list_scenarios()
    print(json.dumps(rows, indent=2) if args.json else describe_scenarios(rows))
    return 0


def _cmd_paper(args) -> int:
    from scenarios.paper import paper_markdown, run_paper
    from viz.paper_figures import write_paper_figures

    out = writable_folder(args.out)
    result = run_paper(n_scans=args.scans, seed=args.seed)
    result["version"] = package_version()
    figures = []

    def write():
        (out / "paper.json").write_text(json.dumps(result, indent=1) + "\n")
        (out / "paper.md").write_text(paper_markdown(result))
        figures.extend(write_paper_figures(result, out))

    _write(out, write)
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


def _cmd_run(args) -> int:
    from scenarios.library import build_scenario
    from slam.evaluation.metrics import summarize
    from slam.io.map_export import ScanKeeper
    from slam.io.report import describe_run
    from slam.jobs.live_view import closed_if_failed, open_live_view
    from slam.line_slam import build_line_slam
    from slam.pipeline import Observers, ProgressObserver, run
    from slam.sources import SimulatedSource

    out, config, scenario = _outputs(args), _config(args), build_scenario(args.scenario)
    source = SimulatedSource(scenario, seed=args.seed, steps=args.steps)
    slam = build_line_slam(config, source.pose0, source.T_robot_laser)
    bias = config.noise == "bias-state"
    view = open_live_view(_viewer(args), config.noise, bias, scenario.world.walls)
    progress = ProgressObserver(len(source), scenario.name, quiet=args.quiet or args.json)
    keeper = ScanKeeper()  # the returns that back the map's walls
    with closed_if_failed(view):
        result = run(source, slam, Observers(progress, view and view.observer, keeper), True)
    meta = {
        "scenario": scenario.name,
        **slam.config.summary(),
        "seed": args.seed,
        "version": package_version(),
    }
    returns = keeper.returns(result.estimate, source.T_robot_laser)
    summary = summarize(result, meta, source.true_lines, source.true_walls, returns)
    if view is not None:
        view.close(result)
        summary["viz_overhead_fraction"] = view.seconds / (result.runtime_s - view.observer.seconds)
    return _report_run(args, result, summary, out, describe_run, keeper, source.T_robot_laser)


def _cmd_compare(args) -> int:
    from tqdm import tqdm

    from scenarios.library import build_scenario
    from slam.io.report import compare_markdown, describe_compare
    from slam.jobs.compare import RunTask, aggregate, local_cores, make_executor, run_sweep
    from viz.compare_figures import write_compare_figures

    workers = args.workers if args.workers is not None else local_cores()
    config = _config(args)
    build_scenario(args.scenario)  # a clear error for an unknown name, before any work
    pairs = tuple((b, n) for b in args.backends for n in args.noise)
    for backend, noise in pairs:  # a clear error for a pair no run can map, before any work
        replace(config, backend=backend, noise=noise)
    out = writable_folder(args.out)
    engine = config.ekf.engine
    tasks = [
        RunTask(args.scenario, args.seed + i, pairs, args.steps, engine, config, args.scanner)
        for i in range(args.runs)
    ]
    quiet = True if args.quiet or args.json else None  # also off when stderr is no terminal
    bar = tqdm(total=args.runs, desc="runs", unit="run", disable=quiet, file=sys.stderr)
    executor, close = make_executor(workers, args.scheduler, args.dask_local)
    start = time.perf_counter()
    try:  # a Ctrl-C ends the sweep with the runs finished by then
        results = run_sweep(tasks, executor, progress=lambda: bar.update(1), interruptible=True)
    finally:
        close()
        bar.close()
    elapsed = time.perf_counter() - start
    if not results:
        raise KeyboardInterrupt  # interrupted before any run finished: nothing to write
    summary = aggregate(results, pairs)
    summary["interrupted"] = len(results) < len(tasks)
    meta = {
        "scenario": args.scenario,
        "seed": args.seed,
        "scanner": args.scanner,
        "steps": args.steps,
        "engine": "dask" if (args.scheduler or args.dask_local) else f"{workers} workers",
        "ekf_engine": engine,
        "elapsed_s": elapsed,
        "version": package_version(),
    }
    summary.update(meta)
    summary["config"] = config_dict(config)

    def write():
        (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
        (out / "report.md").write_text(compare_markdown(summary, meta))
        write_compare_figures(summary, out)

    _write(out, write)
    if args.json:
        print(json.dumps(summary, indent=1))
    else:
        print(describe_compare(summary, len(results), args.scenario, elapsed, meta["engine"], out))
    if summary["interrupted"]:
        print(f"lineslam compare: interrupted after {len(results)} runs; written", file=sys.stderr)
        return 130
    return 0


def _cmd_emulate(args) -> int:
    from scenarios.library import build_scenario
    from sensors.emulator import Emulator, serve_until_stopped
    from slam.jobs.emulate import emulated_odometry, emulated_scans

    scenario = build_scenario(args.scenario)
    scans = emulated_scans(scenario, args.seed)
    odometry = odometry_out = None
    if args.odometry_out:  # the laser's noisy dead reckoning: online puts it at the robot's origin
        odometry = emulated_odometry(scenario, args.seed)
        try:
            odometry_out = open(args.odometry_out, "w", encoding="utf-8")  # noqa: SIM115
        except OSError as exc:
            raise LineslamError(f"cannot write to {args.odometry_out}: {exc.strerror}") from None
    emulator = Emulator(
        scans,
        baud=args.baud,
        model=args.model,
        faults=args.faults,
        seed=args.seed,
        odometry=odometry,
        odometry_out=odometry_out,
    )

    def ready():
        print(
            f"lineslam emulate: a {args.model.upper()} on {args.link or emulator.path} "
            f"({emulator.path}), {args.baud} baud, scenario {scenario.name}, faults "
            f"{args.faults} — Ctrl-C to stop",
            flush=True,
        )

    try:
        serve_until_stopped(emulator, args.link, ready)
    except OSError as exc:
        where = args.link or emulator.path
        raise LineslamError(f"cannot serve on {where}: {exc.strerror}") from None
    finally:
        if odometry_out is not None:
            odometry_out.close()
    print(f"sent {len(emulator.sent)} scans; injected {emulator.injected}")
    return 0


def _live_slam(config: SlamConfig, mount=(0.0, 0.0, 0.0)):
    """The recipe of a live session: the start pose defines the world frame and the scanner
    sits at ``mount`` (x, y, theta) on the robot."""
    import numpy as np

    from features import Pose2
    from slam.line_slam import build_line_slam

    return build_line_slam(config, np.zeros(3), Pose2(*mount), real_scanner=True)


def _finish_session(
    stats: dict, extra: dict, args, result=None, view=None, keeper=None, slam=None
) -> int:
    """A live session's (or its recording's) summary, and with --out its files: summary.json
    alone when no scan arrived, else those of a run (trajectory, map, occupancy grid, ...) with
    the scans ``keeper`` kept, taken with ``slam``'s laser mount; the live ``view`` is sent the
    finished session and closed."""
    from slam.io.outputs import write_json, write_run_outputs
    from slam.io.report import describe_session

    mapped = result is not None and len(result.stamps) > 0
    mount = slam.T_robot_laser if slam is not None else None
    if view is not None:
        view.close(result if mapped else None)
    stats.update(extra)
    stats["version"] = package_version()
    if args.out:
        out = writable_folder(args.out)

        def write():
            if not mapped:
                write_json(out / "summary.json", stats, indent=1)
                return
            scans = keeper.scans if keeper is not None else ()
            returns = None if keeper is None else keeper.returns(result.estimate, mount)
            stats["files"] = write_run_outputs(result, stats, out, scans, mount, None, returns)

        _write(out, write)
    print(json.dumps(stats, indent=1) if args.json else describe_session(stats))
    return 0


def _cmd_online(args) -> int:
    from sensors.pls_driver import PLSDriver
    from sensors.recording import OdometryFollower, Recorder
    from slam.io.map_export import ScanKeeper
    from slam.jobs import online
    from slam.jobs.live_view import closed_if_failed, open_live_view
    from slam.pipeline import Observers

    follower = None
    if args.odometry != "none":
        if not args.odometry.startswith("carmen:"):
            raise LineslamError("--odometry takes none or carmen:PATH")
        follower = OdometryFollower(args.odometry.split(":", 1)[1])
    _outputs(args)  # before the session: an unwritable --out or --rrd would lose it
    config = _config(args)
    recorder = Recorder(args.record) if args.record else None
    if recorder is not None:
        recorder.mount(args.mount, time.time())
        if follower is not None:  # the poses the scans are given, for the replay
            follower = online.RecordingFollower(follower, recorder)
    link = online.ScannerLink(
        lambda: PLSDriver(args.port, model=args.model, baud=args.baud), args.reconnect
    )
    slam = _live_slam(config, args.mount)
    keeper = ScanKeeper() if args.out else None

    def write(text):
        print("\r" + text, end="", file=sys.stderr, flush=True)

    status = None
    if not args.quiet:
        status = online.StatusObserver(write, lambda: f", dropped {sum(link.dropped.values())}")
    view = open_live_view(_viewer(args), "live", config.noise == "bias-state")
    with closed_if_failed(view):
        # Ctrl-C (SIGINT) ends the session inside the pipeline, which keeps what was mapped; a
        # failing link ends it too, a failing stop or recording is said (map_session)
        observer = Observers(view and view.observer, status, keeper)
        result, stats = online.map_session(link, slam, args.scans, recorder, follower, observer)
    extra = {
        **link.report(),
        "port": args.port,
        "mount": list(args.mount),
        **slam.config.summary(),
    }
    code = _finish_session(stats, extra, args, result, view, keeper, slam)
    for key in online.SESSION_WARNINGS:  # after the results are written: a line each
        if key in stats:
            print(f"lineslam online: warning: {stats[key]}", file=sys.stderr)
    if stats["link_error"] is not None:  # after the results are written: one line, exit 1
        print(f"lineslam online: error: {stats['link_error']}", file=sys.stderr)
        return 1
    return code


def _cmd_replay(args) -> int:
    from sensors.recording import is_recording
    from sensors.rosbag import is_bag

    path = Path(args.log)
    if not path.exists():
        raise LineslamError(f"no such file: {path}")
    bag = is_bag(path)
    recording = not bag and path.is_file() and is_recording(path)
    if not bag and (args.scan_topic or args.odom_topic):
        raise LineslamError(f"--scan-topic and --odom-topic apply to ROS bags; {path} is not one")
    if recording:
        return _replay_recording(path, args)
    return _replay_log(path, args, bag)


def _replay_recording(path: Path, args) -> int:
    """A recording of ``lineslam online``: mapped by the same pipeline, so bit for bit the
    same map."""
    from slam.io.map_export import ScanKeeper
    from slam.jobs.online import map_live
    from slam.pipeline import Observers
    from slam.sources import recorded_session

    for option in ("odometry", "relations", "odometry_noise", "tolerance"):
        if vars(args)[option] is not None:
            flag = option.replace("_", "-")
            raise LineslamError(f"--{flag} applies to CARMEN logs; {path} is a lineslam recording")
    config = _config(args, backend=REAL_BACKENDS["online"])  # as the live session mapped it
    if config.backend not in LIVE_ESTIMATORS:
        raise LineslamError(
            f"a recording maps with a live back end ({', '.join(LIVE_ESTIMATORS)}), "
            f"not {config.backend}"
        )
    from slam.jobs.live_view import closed_if_failed, open_live_view

    _outputs(args)
    session = recorded_session(path)
    scans, notes = session.scans, session.notes
    for note in notes:
        print(f"lineslam replay: note: {note}", file=sys.stderr)
    if args.steps is not None:
        scans = scans[: args.steps]
    mount = session.mount or (0.0, 0.0, 0.0)
    slam = _live_slam(config, mount)
    keeper = ScanKeeper() if args.out else None
    view = open_live_view(_viewer(args), "live", config.noise == "bias-state")
    with closed_if_failed(view):
        follower = session if session.poses else None  # the session's odometry, as it was
        observer = Observers(view and view.observer, keeper)
        result, stats = map_live(iter(scans), slam, follower, observer=observer)
    extra = {
        "log": str(path),
        "read_notes": notes,
        "mount": list(mount),
        **slam.config.summary(),
    }
    return _finish_session(stats, extra, args, result, view, keeper, slam)


def _replay_log(path: Path, args, bag: bool) -> int:
    """A CARMEN log, or a ROS bag read into one (:mod:`sensors.rosbag`)."""
    from sensors.carmen import read_carmen
    from sensors.rosbag import read_bag
    from slam.evaluation.relations import DEFAULT_TOLERANCE, read_relations
    from slam.io.map_export import ScanKeeper
    from slam.io.report import describe_replay, read_notes
    from slam.jobs.live_view import closed_if_failed, open_live_view
    from slam.jobs.replay import odometry_mode, parse_odometry_noise, replay_log
    from slam.pipeline import Observers, ProgressObserver

    out = _outputs(args)
    if args.tolerance is not None and not args.relations:
        raise LineslamError("--tolerance applies to --relations, which is not given")
    relations = read_relations(args.relations) if args.relations else None
    model = parse_odometry_noise(args.odometry_noise)
    log = read_bag(path, args.scan_topic, args.odom_topic) if bag else read_carmen(path)
    mode, mode_note = odometry_mode(log, args.odometry)
    for note in read_notes(log) + ([mode_note] if mode_note else []):
        print(f"lineslam replay: note: {note}", file=sys.stderr)
    config = _config(args)
    view = open_live_view(_viewer(args), mode, config.noise == "bias-state")
    steps = len(log.readings) if args.steps is None else min(args.steps, len(log.readings))
    progress = ProgressObserver(steps, path.name, quiet=args.quiet or args.json)
    keeper = ScanKeeper()  # the returns that back the map's walls (and the grid's free space)
    with closed_if_failed(view):
        result, summary, source, slam = replay_log(
            log,
            config,
            mode,
            model,
            seed=args.seed,
            steps=args.steps,
            observer=Observers(progress, view and view.observer, keeper),
            provenance={"version": package_version()},
            relations=relations,
            tolerance=DEFAULT_TOLERANCE if args.tolerance is None else args.tolerance,
            keeper=keeper,
            interruptible=True,
        )
    per_relation = summary.get("relations", {}).pop("per_relation", None)
    if view is not None:
        view.close(result)
    return _report_run(
        args, result, summary, out, describe_replay, keeper, source.T_robot_laser, per_relation
    )


def _cmd_eval(args) -> int:
    from slam.evaluation.relations import evaluate_relations, read_relations
    from slam.io.outputs import read_tum
    from slam.io.report import describe_eval, describe_map_check

    if args.map is not None or args.log is not None:
        if args.map is None or args.log is None or args.relations is not None:
            raise LineslamError("--map DIR goes with --log LOG (and without --relations)")
        from slam.jobs.map_check import check_map

        result = check_map(args.map, args.log, args.trajectory, args.tolerance)
        if args.out:
            out = writable_folder(args.out)
            _write(out, lambda: write_json(out / "summary.json", {"map": result}, indent=2))
        print(json.dumps({"map": result}, indent=2) if args.json else describe_map_check(result))
        return 0
    if args.relations is None or args.trajectory is None:
        raise LineslamError("eval needs --relations and --trajectory, or --map and --log")
    relations = read_relations(args.relations)
    stamps, poses = read_tum(args.trajectory)
    result = evaluate_relations(stamps, poses, relations, args.tolerance)
    result["trajectory"] = str(args.trajectory)
    result["relations_file"] = str(args.relations)
    if args.out:
        out = writable_folder(args.out)
        _write(
            out,
            lambda: (out / "summary.json").write_text(
                json.dumps({"relations": result}, indent=2) + "\n"
            ),
        )
    print(json.dumps({"relations": result}, indent=2) if args.json else describe_eval(result))
    return 0


def _cmd_config(args) -> int:
    command = args.for_command
    if args.config:
        config = resolve(command, read_config(args.config))
    else:
        config = printed_defaults(command)
    note = REPLAY_NOTE if command == "replay" else ""
    print(note + dump_config(config), end="")
    return 0


_COMMANDS = {
    "demo": _cmd_demo,
    "run": _cmd_run,
    "compare": _cmd_compare,
    "emulate": _cmd_emulate,
    "online": _cmd_online,
    "replay": _cmd_replay,
    "eval": _cmd_eval,
    "scenarios": _cmd_scenarios,
    "paper": _cmd_paper,
    "config": _cmd_config,
}


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # a malformed argument was reported in one line
        if exc.code == 2:
            return 2
        raise  # --help and --version end the program as argparse means them to
    if args.command is None:
        parser.print_help()
        return 0
    try:
        return int(_COMMANDS[args.command](args))
    except LineslamError as exc:
        print(f"lineslam {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:  # a Ctrl-C before anything was mapped, or while it is written
        print(f"lineslam {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
