"""The parser of the ``lineslam`` command: the argument types (``type=`` validators) and one
sub-parser per command, sharing option groups through parent parsers. The options that
configure a mapping default to None here, meaning "not given": the configuration
(:func:`slam.config.resolve`) fills them from ``--config FILE`` and the command's defaults."""

from __future__ import annotations

import argparse
import math
from importlib.metadata import PackageNotFoundError, version

from features.noise import COMPARED_POLICIES as POLICIES
from features.noise import NoisePolicy
from sensors.pls_model import SCANNER_KINDS
from slam.backends.options import EKF_ENGINES, ROBUST_KERNELS, UPDATE_MODES
from slam.backends.registry import ESTIMATOR_NAMES, ESTIMATORS, LIVE_ESTIMATORS
from slam.config import COMMANDS, FRONT_ENDS, REAL_BACKENDS, REAL_KEYFRAMES
from slam.frontend.association import ASSOCIATION_METHODS
from slam.sources import ODOMETRY_MODES

#: the --noise choices: the noise policies of features.noise
NOISE_CHOICES = [p.value for p in NoisePolicy]
#: what ``--keyframes every`` parses to: every scan updates the map
EVERY_SCAN = "every"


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


def keyframe_rule(text: str) -> tuple[float, float] | str:
    """``every`` (every scan updates the map) or ``D,DEG``: a keyframe after D metres of travel
    or DEG degrees of turn -> (D, radians), or :data:`EVERY_SCAN`."""
    if text.strip() == "every":
        return EVERY_SCAN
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
    """A comma-separated list of some of ``choices``, each at most once."""

    def parse(text: str) -> tuple[str, ...]:
        items = tuple(s.strip() for s in text.split(",") if s.strip())
        bad = sorted(set(items) - set(choices))
        if bad or not items:
            raise argparse.ArgumentTypeError(
                f"unknown: {', '.join(bad) or 'nothing given'}; choose from {', '.join(choices)}"
            )
        twice = sorted({item for item in items if items.count(item) > 1})
        if twice:
            raise argparse.ArgumentTypeError(f"given more than once: {', '.join(twice)}")
        return items

    return parse


class Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line (and exit code 2)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


#: the options that configure a mapping, and where each goes in the configuration
_FLAG_PATHS = {
    "backend": ("backend",),
    "noise": ("noise",),
    "association": ("association", "method"),
    "update": ("ekf", "update"),
    "ekf_engine": ("ekf", "engine"),
    "robust": ("graph", "robust"),
    "front_end": ("front_end", "engine"),
    "loop_closure": ("loop_closure", "enabled"),
}


def config_flags(args) -> dict:
    """The configuration the command line gives: the options given (not None), in the shape
    of :func:`slam.config.config_dict` (``--backends`` and ``--noise`` lists of compare and demo
    choose runs, not a configuration)."""
    out: dict = {}
    for dest, path in _FLAG_PATHS.items():
        value = vars(args).get(dest)
        if value is None or isinstance(value, tuple):
            continue
        table = out
        for key in path[:-1]:
            table = table.setdefault(key, {})
        table[path[-1]] = value
    rule = vars(args).get("keyframes")
    if rule == EVERY_SCAN:
        out["keyframes"] = {"enabled": False}
    elif rule is not None:
        out["keyframes"] = {"enabled": True, "distance": rule[0], "turn": rule[1]}
    return out


# --- the parser ----------------------------------------------------------------------------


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
        default=None,
        choices=EKF_ENGINES,
        help="the EKF's implementation: our block-sparse one (default), or filterpy's "
        "ExtendedKalmanFilter end to end (dense, slower)",
    )

    noise = parent()
    noise.add_argument(
        "--noise", default=None, choices=NOISE_CHOICES, help="line noise policy (inflated)"
    )

    mapping = parent()
    mapping.add_argument(
        "--association",
        default=None,
        choices=ASSOCIATION_METHODS,
        help="data association (default jcbb)",
    )
    mapping.add_argument(
        "--update",
        default=None,
        choices=UPDATE_MODES,
        help="EKF: one stacked update per scan (default), or one update per line",
    )
    mapping.add_argument(
        "--robust",
        default=None,
        choices=ROBUST_KERNELS,
        help="robust kernel on the line factors (isam2 and batch back ends; default none)",
    )

    config = parent()
    config.add_argument(
        "--config",
        default=None,
        metavar="FILE",
        help="a TOML configuration (lineslam config prints the defaults; a run's summary.json "
        "holds its own under 'config'); the options given here override it",
    )
    return {
        "config": config,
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
        default=None,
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
    shown = "every" if keyframes is None else (f"{keyframes[0]:g},{math.degrees(keyframes[1]):g}")
    front.add_argument(
        "--keyframes",
        type=keyframe_rule,
        default=None,
        metavar="D,DEG|every",
        help="only a scan D m of travel or DEG degrees of turn after the last keyframe updates "
        f"the map (the others are matched and predicted); every: each scan (default {shown})",
    )
    return front


def _backend_option(p, choices=ESTIMATOR_NAMES, default="ekf", shown=None) -> None:
    p.add_argument(
        "--backend",
        default=None,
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
        keys = ("config", "noise", "mapping", front, "engine", "seeded", "viewer", "output")
        return [P[k] for k in keys]

    demo = sub.add_parser(
        "demo",
        parents=[P["config"], P["seeded"], P["output"], P["engine"]],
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
    demo.add_argument(
        "--workers",
        type=positive_int,
        default=None,
        help="rows run at once in local processes (default: the machine's cores; 1 = one "
        "after another in this process)",
    )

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

    cmp_ = sub.add_parser(
        "compare",
        parents=[P["config"], P["engine"], P["output"]],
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
        "--scanner",
        choices=SCANNER_KINDS,
        default="drawn",
        help="drawn (default): each run its own systematic errors within the bounds; ideal: "
        "none (noise and quanta stay); white: white range noise alone, what the naive policy "
        "assumes when its sigma_r is the noise's 1.7 cm",
    )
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

    onl = sub.add_parser(
        "online",
        parents=[P["config"], P["noise"], P["front-live"], P["engine"], P["viewer"], P["output"]],
        help="map live from a PLS/LMS on a serial port (or an emulator's pty)",
        description="Map live (by default the batch back end: iSAM2 as the scans come and the "
        "whole graph re-solved when the session ends; the ICP front end, keyframes and loop "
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
    onl.add_argument(
        "--reconnect",
        type=float,
        default=0.0,
        metavar="S",
        help="when the link fails, open the port again for up to S seconds and go on (a USB "
        "adapter that re-enumerates); default 0: the session ends, its results written",
    )
    onl.add_argument("--record", default=None, help="append every telegram to this file")
    onl.add_argument("--scans", type=positive_int, default=100, help="stop after N scans (100)")
    onl.add_argument("--out", default=None, help="write summary.json here")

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
        "lineslam online is mapped again bit for bit (with batch, as online maps, unless "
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
        "reference and odometry is simulated from them; none: laser-only mapping, the scan "
        "matcher alone carries the motion",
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

    ev = sub.add_parser(
        "eval",
        help="score a trajectory on ground-truth relations (Kuemmerle et al. 2009), or a run's "
        "map against its log's returns",
        description="With --relations and --trajectory: match each relation's two stamps to "
        "the trajectory's poses, compose the SE(2) relative pose and report mean ± std of the "
        "absolute and squared translational and rotational errors (refused when fewer than 90 "
        "%% of the relations match). With --map DIR and --log LOG: the fraction of the run's "
        "drawn wall length within 10 cm of a return of the log, each scan seen from the run's "
        "trajectory, and the unsupported metres.",
    )
    ev.add_argument("--relations", default=None, help="relations file (t1 t2 dx dy dz r p yaw)")
    ev.add_argument(
        "--trajectory",
        default=None,
        help="TUM trajectory (t x y z qx qy qz qw; with --map, default DIR/trajectory.tum)",
    )
    ev.add_argument("--map", default=None, metavar="DIR", help="a run's folder (map.json)")
    ev.add_argument("--log", default=None, help="with --map: the log the run mapped")
    ev.add_argument(
        "--tolerance", type=float, default=0.01, help="stamp tolerance in seconds (0.01)"
    )
    ev.add_argument("--out", default=None, help="write summary.json here")
    ev.add_argument("--json", action="store_true", help="print the result as JSON")

    scen = sub.add_parser("scenarios", help="list the named scenarios")
    scen.add_argument("--json", action="store_true", help="print the list as JSON")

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

    cfg = sub.add_parser(
        "config",
        parents=[P["config"]],
        help="print a command's full default configuration as TOML",
        description="Print the configuration a mapping command uses by default (with --config "
        "FILE: that file merged into the defaults, checked) as TOML: the back end, the noise "
        "policy and every section. Save it, edit it, and pass it to the command with --config.",
    )
    cfg.add_argument(
        "for_command",
        nargs="?",
        default="run",
        choices=COMMANDS,
        metavar="COMMAND",
        help=f"whose defaults: {', '.join(COMMANDS)} (default run)",
    )
    return parser
