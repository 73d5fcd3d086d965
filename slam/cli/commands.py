"""The ``lineslam`` command: the argument parsers and the thin commands behind them.

Each subcommand parses its arguments (shared options come from parent parsers, values are
checked by ``type=`` validators), calls the library, writes the files, and prints a summary
(the mapping commands' from :mod:`slam.io.report`; JSON with ``--json``). Deliberate errors
(:class:`features.LineslamError`) become one line on stderr and exit code 1; a malformed
argument is one line and exit code 2.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
import time
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

from features.errors import LineslamError
from features.noise import COMPARED_POLICIES as POLICIES
from features.noise import NoisePolicy
from slam.frontend.association import ASSOCIATION_METHODS
from slam.backends.ekf import EKF_ENGINES, UPDATE_MODES
from slam.backends.graph import ROBUST_KERNELS
from slam.line_slam import FRONT_ENDS, REAL_BACKENDS, REAL_KEYFRAMES, SlamConfig
from slam.backends.registry import ESTIMATOR_NAMES, ESTIMATORS, LIVE_ESTIMATORS
from slam.sources import ODOMETRY_MODES

#: the --noise choices: the noise policies of features.noise
NOISE_CHOICES = [p.value for p in NoisePolicy]


def package_version() -> str:
    try:
        return version("lineslam")
    except PackageNotFoundError:  # running from a source tree without an install
        return "0+unknown"


# --- argument types ----------------------------------------------------------------------------


def bounded_int(low: int, high: int | None = None):
    """An argparse type: an integer of at least ``low`` (and at most ``high``)."""

    def parse(text: str) -> int:
        value = int(text)
        if value < low or (high is not None and value > high):
            span = f"between {low} and {high}" if high is not None else f"at least {low}"
            raise argparse.ArgumentTypeError(f"must be {span}, got {value}")
        return value

    parse.__name__ = "integer"  # argparse names the type in its message
    return parse


non_negative_int = bounded_int(0)
positive_int = bounded_int(1)
step_count = bounded_int(2)  # a run of fewer than two steps has no motion to estimate
scan_count = bounded_int(10, 100_000)
port_number = bounded_int(1, 65535)


def non_negative_float(text: str) -> float:
    value = float(text)
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {value}")
    return value


def probability(text: str) -> float:
    value = float(text)
    if not 0.0 <= value < 1.0:
        raise argparse.ArgumentTypeError(f"must be a probability in [0, 1), got {value}")
    return value


def keyframe_rule(text: str) -> tuple[float, float] | None:
    """``every`` (every scan updates the map) or ``D,DEG``: a keyframe after D metres of travel
    or DEG degrees of turn -> (D, radians) or None."""
    if text.strip() == "every":
        return None
    try:
        distance, degrees = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"must be 'every' or D,DEG (e.g. 0.5,20), got {text!r}"
        ) from None
    if not (distance >= 0 and 0 <= degrees <= 360):
        raise argparse.ArgumentTypeError(f"needs D >= 0 m and 0 <= DEG <= 360, got {text!r}")
    return distance, math.radians(degrees)


def mount_pose(text: str) -> tuple[float, float, float]:
    """``X,Y,DEG``: the laser's position (m) and heading (degrees) on the robot -> (x, y, rad)."""
    try:
        x, y, degrees = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"must be X,Y,DEG (metres, metres, degrees), got {text!r}"
        ) from None
    if not all(math.isfinite(v) for v in (x, y, degrees)):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    return x, y, math.radians(degrees)


def choice_list(choices):
    """A comma-separated list of some of ``choices``."""

    def parse(text: str) -> tuple[str, ...]:
        items = tuple(s.strip() for s in text.split(",") if s.strip())
        bad = sorted(set(items) - set(choices))
        if bad or not items:
            raise argparse.ArgumentTypeError(
                f"unknown: {', '.join(bad) or 'nothing given'}; choose from {', '.join(choices)}"
            )
        return items

    return parse


class Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line (and exit code 2)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


# --- shared helpers ----------------------------------------------------------------------------


def writable_folder(out) -> Path:
    """Create ``out`` if needed and prove it is writable before any work is done."""
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".lineslam-write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise LineslamError(f"cannot write to output folder {out}: {exc.strerror}") from None
    return out


def writable_file(path) -> Path:
    """Prove before any work that ``path`` can be written (its folder exists, it is no folder)."""
    path = Path(path)
    if path.is_dir():
        raise LineslamError(f"{path} is a folder; give a file name such as {path / 'run.rrd'}")
    writable_folder(path.parent if str(path.parent) else Path("."))
    return path


def _outputs(args):
    """Prove the output places writable before any work; returns the --out folder or None."""
    if getattr(args, "rrd", None) is not None:
        writable_file(args.rrd)
    return writable_folder(args.out) if args.out else None


def _config(args, backend=None, noise=None):
    return SlamConfig(
        backend=backend or args.backend,
        noise=noise or args.noise,
        association=getattr(args, "association", "jcbb"),
        update=getattr(args, "update", "stacked"),
        robust=getattr(args, "robust", "none"),
        ekf_engine=args.ekf_engine,
        front_end=args.front_end,
        loop_closure=_loop_closure(args, backend or args.backend),
        keyframes=args.keyframes,
    )


def _loop_closure(args, backend: str) -> bool:
    """--loop-closure as given; unset, on for the real-data commands (those whose front end
    defaults to icp) where the back end holds pose constraints, else off."""
    from slam.backends.registry import estimator_spec

    if args.loop_closure is not None:
        return args.loop_closure
    return args.real_defaults and estimator_spec(backend).pose_constraints


def _write(out, write) -> None:
    """Run ``write()``; an OS error is a one-line error naming ``out``."""
    try:
        write()
    except OSError as exc:
        raise LineslamError(f"cannot write to {out}: {exc.strerror}") from None


def _report_run(
    args, result, summary: dict, out, describe, keeper=None, mount=None, per_relation=None
) -> int:
    """Write summary.json, the TUM files and the maps under --out (the occupancy grid's free
    space from the scans ``keeper`` kept; the relations' table and NEES figure with
    ``per_relation``); print JSON or ``describe``."""
    from slam.io.outputs import write_run_outputs

    if out is not None:
        scans = keeper.scans if keeper is not None else ()
        _write(
            out,
            lambda: summary.__setitem__(
                "files", write_run_outputs(result, summary, out, scans, mount, per_relation)
            ),
        )
    print(json.dumps(summary, indent=2) if args.json else describe(summary, out))
    return 0


# --- commands ----------------------------------------------------------------------------------


def _cmd_demo(args) -> int:
    from slam.jobs.demo import run_demo

    out = writable_folder(args.out)
    result = {}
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
                ekf_engine=args.ekf_engine,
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
    from slam.line_slam import build_line_slam
    from slam.jobs.live_view import closed_if_failed, open_live_view
    from slam.io.map_export import ScanKeeper
    from slam.pipeline import Observers, ProgressObserver, run
    from slam.io.report import describe_run
    from slam.sources import SimulatedSource

    out = _outputs(args)
    config = _config(args)
    scenario = build_scenario(args.scenario)
    source = SimulatedSource(scenario, seed=args.seed, steps=args.steps)
    slam = build_line_slam(config, source.pose0, source.T_robot_laser)
    view = open_live_view(args, config.noise, config.noise == "bias-state", scenario.world.walls)
    progress = ProgressObserver(len(source), scenario.name, quiet=args.quiet or args.json)
    keeper = ScanKeeper() if out is not None else None
    with closed_if_failed(view):
        result = run(source, slam, Observers(progress, view and view.observer, keeper))
    meta = {
        "scenario": scenario.name,
        **config.summary(),
        "seed": args.seed,
        "version": package_version(),
    }
    summary = summarize(result, meta, source.true_lines)
    if view is not None:
        view.close(result)
        summary["viz_overhead_fraction"] = view.seconds / (result.runtime_s - view.observer.seconds)
    return _report_run(args, result, summary, out, describe_run, keeper, source.T_robot_laser)


def _cmd_compare(args) -> int:
    import os

    from tqdm import tqdm

    from scenarios.library import build_scenario
    from slam.io.report import compare_markdown, describe_compare
    from slam.jobs.compare import RunTask, aggregate, make_executor, run_sweep
    from viz.compare_figures import write_compare_figures

    workers = args.workers if args.workers is not None else (os.cpu_count() or 1)
    build_scenario(args.scenario)  # a clear error for an unknown name, before any work
    pairs = tuple((b, n) for b in args.backends for n in args.noise)
    for backend, noise in pairs:  # a clear error for a pair no run can map, before any work
        SlamConfig(backend=backend, noise=noise)
    out = writable_folder(args.out)
    tasks = [
        RunTask(args.scenario, args.seed + i, pairs, args.steps, args.ekf_engine)
        for i in range(args.runs)
    ]
    bar = tqdm(  # off with --quiet or --json, and when stderr is not a terminal
        total=args.runs,
        desc="runs",
        unit="run",
        disable=True if args.quiet or args.json else None,
        file=sys.stderr,
    )
    executor, close = make_executor(workers, args.scheduler, args.dask_local)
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
        "engine": "dask" if (args.scheduler or args.dask_local) else f"{workers} workers",
        "ekf_engine": args.ekf_engine,
        "elapsed_s": elapsed,
        "version": package_version(),
    }
    summary.update(meta)

    def write():
        (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
        (out / "report.md").write_text(compare_markdown(summary, meta))
        write_compare_figures(summary, out)

    _write(out, write)
    if args.json:
        print(json.dumps(summary, indent=1))
    else:
        print(describe_compare(summary, args.runs, args.scenario, elapsed, meta["engine"], out))
    return 0


def _cmd_emulate(args) -> int:
    import numpy as np

    from scenarios.library import build_scenario
    from sensors.emulator import Emulator, serve_until_stopped
    from sensors.simulated_pls import SimulatedPLS

    scenario = build_scenario(args.scenario)
    stamps, poses = scenario.path.sample(0.04)  # the PLS's scan rate
    pls_sim = SimulatedPLS(scenario.scanner)
    rng = np.random.default_rng(args.seed)

    def simulated():
        for stamp, pose in zip(stamps, scenario.laser_poses(poses), strict=True):
            yield pls_sim.measure(scenario.world.walls, pose, rng, float(stamp)).scan.ranges

    # the first scan before the link opens: it loads the compiled ray caster, which would
    # otherwise stall the serial loop for most of a second in the middle of the handshake
    stream = simulated()
    first = next(stream)
    scans = itertools.chain([first], stream)

    odometry = odometry_out = None
    if args.odometry_out:  # the laser's noisy dead reckoning: online puts it at the robot's origin
        from sensors.odometry import simulate_odometry
        from slam.pipeline import dead_reckoning

        laser_poses = scenario.laser_poses(poses)
        odometry_rng = np.random.default_rng([args.seed, 2])  # the scans' draws stay the same
        increments = simulate_odometry(laser_poses, stamps, scenario.odometry, odometry_rng)
        odometry = iter(map(tuple, dead_reckoning(laser_poses[0].as_array(), increments)))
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


def _live_slam(config, mount=(0.0, 0.0, 0.0)):
    """The recipe of a live session: the start pose defines the world frame and the scanner
    sits at ``mount`` (x, y, theta) on the robot."""
    import numpy as np

    from features import Pose2
    from slam.line_slam import build_line_slam

    return build_line_slam(config, np.zeros(3), Pose2(*mount))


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
            stats["files"] = write_run_outputs(result, stats, out, scans, mount)

        _write(out, write)
    print(json.dumps(stats, indent=1) if args.json else describe_session(stats))
    return 0


def _cmd_online(args) -> int:
    from sensors.pls_driver import PLSDriver
    from sensors.recording import OdometryFollower, Recorder
    from slam.jobs.live_view import closed_if_failed, open_live_view
    from slam.io.map_export import ScanKeeper
    from slam.jobs.online import StatusObserver, map_live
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
    driver = PLSDriver(args.port, model=args.model, baud=args.baud)
    slam = _live_slam(config, args.mount)
    keeper = ScanKeeper() if args.out else None

    def write(text):
        print("\r" + text, end="", file=sys.stderr, flush=True)

    status = None
    if not args.quiet:
        status = StatusObserver(write, lambda: f", dropped {sum(driver.parser.dropped.values())}")
    try:
        view = open_live_view(args, "live", config.noise == "bias-state")
        with closed_if_failed(view):
            driver.start()
            scans = driver.scans(args.scans, on_telegram=recorder.telegram if recorder else None)
            # Ctrl-C (SIGINT) ends the session inside the pipeline, which keeps what was mapped
            result, stats = map_live(
                scans,
                slam,
                follower=follower,
                observer=Observers(view and view.observer, status, keeper),
                arrival=lambda: driver.last_arrival,
            )
            if not stats["interrupted"]:
                driver.stop()
    finally:
        driver.close()
        if recorder is not None:
            recorder.close()
    extra = {
        "telegrams_lost": driver.telegrams_lost,
        "garbage_bytes": driver.dropped.get("garbage_bytes", 0),
        "telegrams_dropped": dict(driver.dropped),
        "port": args.port,
        "mount": list(args.mount),
        **config.summary(),
    }
    return _finish_session(stats, extra, args, result, view, keeper, slam)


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
    if args.backend is None:  # a recording is mapped again as the live session mapped it
        args.backend = REAL_BACKENDS["online" if recording else "replay"]
    if recording:
        return _replay_recording(path, args)
    return _replay_log(path, args, bag)


def _replay_recording(path: Path, args) -> int:
    """A recording of ``lineslam online``: mapped by the same pipeline, so bit for bit the
    same map."""
    from sensors.recording import recording_mount
    from slam.io.map_export import ScanKeeper
    from slam.jobs.online import map_live
    from slam.pipeline import Observers
    from slam.sources import recording_scans

    for option in ("odometry", "relations", "odometry_noise", "tolerance"):
        if getattr(args, option) is not None:
            flag = option.replace("_", "-")
            raise LineslamError(f"--{flag} applies to CARMEN logs; {path} is a lineslam recording")
    if args.backend not in LIVE_ESTIMATORS:
        raise LineslamError(
            f"a recording maps with a live back end ({', '.join(LIVE_ESTIMATORS)}), "
            f"not {args.backend}"
        )
    from slam.jobs.live_view import closed_if_failed, open_live_view

    _outputs(args)
    scans, truncated = recording_scans(path)
    if args.steps is not None:
        scans = scans[: args.steps]
    config = _config(args)
    mount = recording_mount(path) or (0.0, 0.0, 0.0)
    slam = _live_slam(config, mount)
    keeper = ScanKeeper() if args.out else None
    view = open_live_view(args, "live", config.noise == "bias-state")
    with closed_if_failed(view):
        result, stats = map_live(
            iter(scans), slam, observer=Observers(view and view.observer, keeper)
        )
    extra = {
        "log": str(path),
        "truncated_last_record": truncated,
        "mount": list(mount),
        **config.summary(),
    }
    return _finish_session(stats, extra, args, result, view, keeper, slam)


def _replay_log(path: Path, args, bag: bool) -> int:
    """A CARMEN log, or a ROS bag read into one (:mod:`sensors.rosbag`)."""
    from sensors.carmen import read_carmen
    from sensors.rosbag import read_bag
    from slam.jobs.live_view import closed_if_failed, open_live_view
    from slam.io.map_export import ScanKeeper
    from slam.pipeline import Observers, ProgressObserver
    from slam.evaluation.relations import DEFAULT_TOLERANCE, read_relations
    from slam.jobs.replay import parse_odometry_noise, replay_log
    from slam.io.report import describe_replay

    out = _outputs(args)
    relations = read_relations(args.relations) if args.relations else None
    model = parse_odometry_noise(args.odometry_noise)
    log = read_bag(path, args.scan_topic, args.odom_topic) if bag else read_carmen(path)
    mode = args.odometry or "log"
    config = _config(args)
    view = open_live_view(args, mode, config.noise == "bias-state")
    steps = len(log.readings) if args.steps is None else min(args.steps, len(log.readings))
    progress = ProgressObserver(steps, path.name, quiet=args.quiet or args.json)
    keeper = ScanKeeper() if out is not None else None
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
        )
    per_relation = None
    if relations is not None:
        per_relation = summary["relations"].pop("per_relation", None)
    if view is not None:
        view.close(result)
    return _report_run(
        args, result, summary, out, describe_replay, keeper, source.T_robot_laser, per_relation
    )


def _cmd_eval(args) -> int:
    from slam.io.outputs import read_tum
    from slam.evaluation.relations import evaluate_relations, read_relations
    from slam.io.report import describe_eval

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


# --- the parser --------------------------------------------------------------------------------


def _parents() -> dict[str, argparse.ArgumentParser]:
    """The option groups several commands share."""

    def parent():
        return argparse.ArgumentParser(add_help=False)

    output = parent()
    output.add_argument("--json", action="store_true", help="print the summary as JSON")
    output.add_argument("--quiet", action="store_true", help="no progress bar or live status")

    seeded = parent()
    seeded.add_argument("--seed", type=non_negative_int, default=0, help="random seed (0)")
    seeded.add_argument("--steps", type=step_count, default=None, help="only the first K steps")

    viewer = parent()
    viewer.add_argument(
        "--rrd",
        default=None,
        metavar="FILE",
        help="write the rerun recording to this .rrd file as the run goes",
    )
    viewer.add_argument(
        "--spawn", action="store_true", help="open the rerun viewer and watch the map grow"
    )
    viewer.add_argument(
        "--connect",
        default=None,
        metavar="URL",
        help="send the recording to a running viewer (rerun+http://HOST:PORT/proxy)",
    )
    viewer.add_argument(
        "--serve",
        type=port_number,
        nargs="?",
        const=9877,
        default=None,
        metavar="PORT",
        help="serve the recording over gRPC on PORT (9877) for viewers to connect to",
    )
    viewer.add_argument(
        "--view-rate",
        type=non_negative_float,
        default=30.0,
        metavar="HZ",
        help="the most sends a second to the recording (30; 0 sends every scan)",
    )

    engine = parent()
    engine.add_argument(
        "--ekf-engine",
        default="sparse",
        choices=EKF_ENGINES,
        help="the EKF's implementation: our block-sparse one (default), or filterpy's "
        "ExtendedKalmanFilter end to end (dense, slower)",
    )

    noise = parent()
    noise.add_argument(
        "--noise", default="inflated", choices=NOISE_CHOICES, help="line noise policy (inflated)"
    )

    mapping = parent()
    mapping.add_argument(
        "--association",
        default="jcbb",
        choices=ASSOCIATION_METHODS,
        help="data association (default jcbb)",
    )
    mapping.add_argument(
        "--update",
        default="stacked",
        choices=UPDATE_MODES,
        help="EKF: one stacked update per scan, or one update per line",
    )
    mapping.add_argument(
        "--robust",
        default="none",
        choices=ROBUST_KERNELS,
        help="robust kernel on the line factors (isam2 and batch back ends)",
    )
    return {
        "output": output,
        "seeded": seeded,
        "viewer": viewer,
        "engine": engine,
        "noise": noise,
        "mapping": mapping,
        "front": _front_parent("none", None),
        "front-live": _front_parent("icp", REAL_KEYFRAMES),
    }


def _front_parent(default: str, keyframes) -> argparse.ArgumentParser:
    """The front-end options with the command's own defaults (a fresh parser each time: the
    actions of a parent are shared by every child, and so would be its defaults)."""
    front = argparse.ArgumentParser(add_help=False)
    front.add_argument(
        "--front-end",
        default=default,
        choices=FRONT_ENDS,
        help="icp: the motion between scans from point-to-line ICP, fused with the odometry; "
        f"none: the odometry as it is (default {default})",
    )
    front.add_argument(
        "--loop-closure",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="recognise revisited places by scan matching and add them to the graph as robust "
        "pose constraints (isam2 and batch back ends; default: "
        + ("on where the back end holds them)" if default == "icp" else "off)"),
    )
    front.set_defaults(real_defaults=default == "icp")
    shown = "every" if keyframes is None else (f"{keyframes[0]:g},{math.degrees(keyframes[1]):g}")
    front.add_argument(
        "--keyframes",
        type=keyframe_rule,
        default=keyframes,
        metavar="D,DEG|every",
        help="only a scan D m of travel or DEG degrees of turn after the last keyframe updates "
        f"the map (the others are matched and predicted); every: each scan (default {shown})",
    )
    return front


def _backend_option(p, choices=ESTIMATOR_NAMES, default="ekf", shown=None) -> None:
    p.add_argument(
        "--backend",
        default=default,
        choices=choices,
        help=f"SLAM back end (default {shown or default}): "
        + "; ".join(f"{name}: {ESTIMATORS[name].description}" for name in choices),
    )


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="lineslam",
        description="Line-feature SLAM for SICK PLS/LMS scanners with random and systematic "
        "line uncertainty (Diosi & Kleeman, ACRA 2003).",
    )
    parser.add_argument("--version", action="version", version=f"lineslam {package_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    P = _parents()

    # the options of the commands that map: run (a scenario) and replay (a log)
    def mapping_command(front: str):
        return [P[k] for k in ("noise", "mapping", front, "engine", "seeded", "viewer", "output")]

    demo = sub.add_parser(
        "demo",
        parents=[P["seeded"], P["output"], P["engine"]],
        help="the main job: naive vs inflated vs bias-state vs correlated SLAM on the default "
        "scenario",
        description="Run the EKF (and the other --backends) with each noise policy on the same "
        "simulated corridor-loop data; print a table and write demo.rrd, summary.json, "
        "report.md and PNG figures (the recording and figures show the EKF runs).",
    )
    demo.add_argument("--out", default="demo-output", help="output folder (default demo-output)")
    demo.add_argument(
        "--backends",
        type=choice_list(ESTIMATOR_NAMES),
        default=("ekf", "isam2"),
        help="back ends to compare (default ekf,isam2; ekf-fej and batch also available)",
    )
    demo.add_argument(
        "--noise",
        type=choice_list(NOISE_CHOICES),
        default=POLICIES,
        help="noise policies (default " + ",".join(POLICIES) + "; also inflated-sources, "
        "correlated-consider)",
    )
    demo.set_defaults(func=_cmd_demo)

    run = sub.add_parser(
        "run",
        parents=mapping_command("front"),
        help="run SLAM on a simulated scenario",
        description="Simulate a scenario (seeded), run the SLAM back end on it, and report "
        "accuracy and consistency; with --out, write summary.json, TUM trajectories and the map.",
    )
    run.add_argument(
        "--scenario", default="corridor-loop", help="scenario name (lineslam scenarios)"
    )
    _backend_option(run)
    run.add_argument("--out", default=None, help="output folder for summary.json and files")
    run.set_defaults(func=_cmd_run)

    cmp_ = sub.add_parser(
        "compare",
        parents=[P["engine"], P["output"]],
        help="Monte Carlo comparison of back ends and noise policies",
        description="Run N simulated runs (each with its own scanner and noise, seed S+i) "
        "through every back end x noise policy and report consistency (ANEES against the chi2 "
        "band) and accuracy.",
    )
    cmp_.add_argument("--scenario", default="corridor-loop")
    cmp_.add_argument("--runs", type=positive_int, default=20)
    cmp_.add_argument(
        "--backends",
        type=choice_list(ESTIMATOR_NAMES),
        default=("ekf",),
        help="comma-separated: " + ", ".join(ESTIMATOR_NAMES),
    )
    cmp_.add_argument(
        "--noise",
        type=choice_list(NOISE_CHOICES),
        default=POLICIES,
        help="comma-separated (default " + ",".join(POLICIES) + "): " + ", ".join(NOISE_CHOICES),
    )
    cmp_.add_argument("--seed", type=non_negative_int, default=0)
    cmp_.add_argument(
        "--steps", type=step_count, default=None, help="only the first K steps of each run"
    )
    cmp_.add_argument("--out", default="out/compare")
    cmp_.add_argument(
        "--workers",
        type=positive_int,
        default=None,
        help="local processes (default: the machine's cores; 1 = in this process)",
    )
    cmp_.add_argument("--scheduler", default=None, help="tcp://HOST:PORT of a Dask scheduler")
    cmp_.add_argument(
        "--dask-local",
        type=positive_int,
        default=None,
        metavar="K",
        help="start a local Dask cluster of K workers on 127.0.0.1",
    )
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
        "--faults", type=probability, default=0.0, help="probability of a fault per telegram"
    )
    emu.add_argument("--link", default=None, help="create this symlink to the pty")
    emu.add_argument(
        "--odometry-out",
        default=None,
        help="write the robot's odometry as CARMEN ODOM lines to this file/FIFO/pty",
    )
    emu.add_argument("--seed", type=non_negative_int, default=0)
    emu.set_defaults(func=_cmd_emulate)

    onl = sub.add_parser(
        "online",
        parents=[P["noise"], P["front-live"], P["engine"], P["viewer"], P["output"]],
        help="map live from a PLS/LMS on a serial port (or an emulator's pty)",
        description="Map live (by default iSAM2 with the ICP front end, keyframes and loop "
        "closure); without odometry the scan matching stands in for it, and where a match "
        "fails the motion model is a random walk. --record keeps every telegram for lineslam "
        "replay.",
    )
    onl.add_argument("--port", required=True, help="serial device or pty")
    onl.add_argument(
        "--mount",
        type=mount_pose,
        default=(0.0, 0.0, 0.0),
        metavar="X,Y,DEG",
        help="the laser's position (m) and heading (degrees) on the robot (default 0,0,0)",
    )
    onl.add_argument("--model", default="pls", choices=["pls", "lms"])
    onl.add_argument("--baud", type=int, default=9600, choices=[9600, 19200, 38400, 500000])
    onl.add_argument(
        "--odometry",
        default="none",
        help="none (random walk) or carmen:PATH (ODOM lines from a file/FIFO/pty)",
    )
    _backend_option(onl, LIVE_ESTIMATORS, REAL_BACKENDS["online"])
    onl.add_argument("--record", default=None, help="append every telegram to this file")
    onl.add_argument("--scans", type=positive_int, default=100, help="stop after N scans (100)")
    onl.add_argument("--out", default=None, help="write summary.json here")
    onl.set_defaults(func=_cmd_online)

    rep = sub.add_parser(
        "replay",
        parents=mapping_command("front-live"),
        help="map a recorded log: a CARMEN log, a ROS bag, or a recording of lineslam online",
        description="Map a CARMEN log (FLASER/ROBOTLASER1/ODOM/PARAM; plain, .gz, .bz2 or .xz) "
        "or a ROS bag (sensor_msgs/LaserScan with nav_msgs/Odometry or /tf) with any back end; "
        "by default the whole graph (batch), with the ICP front end, keyframes every 0.5 m or "
        "20 degrees and loop closure. --odometry log uses the poses logged on the laser lines "
        "as odometry (raw logs); --odometry synthetic treats them as the reference trajectory "
        "(the 'corrected' logs) and simulates noisy odometry from them. A recording of "
        "lineslam online is mapped again bit for bit (with isam2, as online maps, unless "
        "--backend says otherwise).",
    )
    rep.add_argument(
        "log",
        help="a CARMEN log, a ROS bag (ROS 1 .bag, or a ROS 2 bag folder or its .db3 / .mcap), "
        "or a recording (lineslam online --record)",
    )
    rep.add_argument(
        "--scan-topic", default=None, help="a bag's sensor_msgs/LaserScan topic (if several)"
    )
    rep.add_argument(
        "--odom-topic", default=None, help="a bag's nav_msgs/Odometry topic (if several)"
    )
    _backend_option(
        rep,
        default=None,
        shown=f"{REAL_BACKENDS['replay']} for a log, {REAL_BACKENDS['online']} for a recording",
    )
    rep.add_argument(
        "--odometry",
        default=None,
        choices=ODOMETRY_MODES,
        help="log (default): the logged robot poses are odometry; synthetic: they are the "
        "reference and odometry is simulated from them",
    )
    rep.add_argument(
        "--odometry-noise",
        default=None,
        metavar="NAME=VALUE,...",
        help="odometry noise model (alpha1..alpha4, wheel_radius_error_left/right, "
        "wheel_base_error, wheel_base); default the replay model (see README)",
    )
    rep.add_argument("--relations", default=None, help="score the trajectory on this file")
    rep.add_argument(
        "--tolerance", type=float, default=None, help="stamp tolerance for --relations (s)"
    )
    rep.add_argument("--out", default=None, help="write summary.json, TUM files and map.json")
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
    paper.add_argument("--scans", type=scan_count, default=3000, help="scans per position (3000)")
    paper.add_argument("--seed", type=non_negative_int, default=2003, help="random seed (2003)")
    paper.add_argument("--json", action="store_true", help="print the summary as JSON")
    paper.set_defaults(func=_cmd_paper)
    return parser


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
        return int(args.func(args))
    except LineslamError as exc:
        print(f"lineslam {args.command}: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
