"""The one configuration of a run: :class:`SlamConfig`, its sections, the defaults of each
command, and the TOML file that holds them.

A configuration is the back end and the noise policy, then one section per component, each a
frozen dataclass with its defaults in code::

    backend = "batch"            # a name of slam.backends.registry
    noise = "inflated"           # a noise policy of features.noise
    [extraction]                 # ExtractionSection: the scanner profile and overrides
    [association]                # slam.frontend.association.AssociationConfig
    [front_end]                  # FrontEndSection: none or icp, scan-matching overrides
    [keyframes]                  # KeyframeConfig: which scans update the map
    [loop_closure]               # slam.frontend.loop_closure.LoopClosureConfig
    [graph]                      # slam.backends.options.GraphConfig
    [ekf]                        # slam.backends.options.EKFConfig

Two sections depend on the scanner, which a log names only when it is read: the extraction
profile (a PLS, or an LMS whose range step is read off the log) and the scan matcher's
covariance floor (the range step). Their sections hold ``scanner = "auto"`` and only the
values a user overrides; the *resolved* configuration of a run
(:attr:`slam.line_slam.LineSlam.config`) holds every value used, and is what ``summary.json``
records under ``config``. Mapping again with that configuration (``--config``) reproduces the
run.

:func:`resolve` merges, in order, a command's defaults (:func:`command_defaults`), a file
(:func:`read_config`) and the command line's flags; keys the file or the flags do not give
keep the defaults, and loop closure, on by default for the real-data commands, stays on only
where the back end holds pose constraints.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path

from features import ExtractionConfig, LineslamError, NoisePolicy, SystematicParams
from features.extraction import pls_profile
from slam.backends.options import EKFConfig, GraphConfig
from slam.backends.registry import estimator_spec
from slam.frontend.association import AssociationConfig
from slam.frontend.loop_closure import LoopClosureConfig
from slam.frontend.scan_matching import ScanMatchConfig, ScanMatchError

#: the front ends: none (the odometry as it is) or point-to-line ICP fused with the odometry
FRONT_ENDS = ("none", "icp")
#: the extraction profiles: ``auto`` (a simulation's or live scanner's PLS; a log's scanner as
#: the log says, :func:`slam.jobs.replay.log_scanner`), ``pls``, ``lms``, ``generic`` (a
#: scanner nobody named, :func:`slam.jobs.replay.generic_extraction`)
SCANNERS = ("auto", "pls", "lms", "generic")
#: the reference scan of laser-only mapping (m, rad): kept while the scanner is within 5 cm
#: and 1° of it, about the least motion a scan-to-scan match resolves, so that a scanner
#: standing still keeps its place (matched scan to scan, it drifted 6 cm in two minutes
#: along a corridor) and a moving one is matched scan to scan as with odometry, where a
#: longer-kept reference made Intel's replay worse (0.167 m against 0.021 m)
LASER_ONLY_REFERENCE = (0.05, math.radians(1.0))
#: the seeds' turns of laser-only mapping (rad): the last increment turned by 10°, 20° and
#: 30° either way, for a scanner that starts or stops turning between two scans
LASER_ONLY_SEED_TURNS = tuple(math.radians(t) for t in (-30.0, -20.0, -10.0, 10.0, 20.0, 30.0))
#: the commands with a configuration
COMMANDS = ("run", "replay", "online", "compare", "demo")
#: the keyframe rule of the real-data commands (m, rad)
REAL_KEYFRAMES = (0.5, math.radians(20.0))
#: the back ends of ``replay`` and ``online``: iSAM2 as the scans come, then the whole graph
#: re-solved at the end (batch), so that a live session ends with the smoothed trajectory and
#: map, the same as its recording replayed; both with the icp front end and loop closure
REAL_BACKENDS = {"replay": "batch", "online": "batch"}
#: the value of ``sigma_r`` in a file that means "estimate it per segment" (None in code)
ESTIMATE = "estimate"
_EXTRACTION_KEYS = tuple(
    f.name for f in fields(ExtractionConfig) if f.name not in {"policy", "systematic"}
)
_SYSTEMATIC_KEYS = tuple(f.name for f in fields(SystematicParams))
_MATCHING_KEYS = tuple(f.name for f in fields(ScanMatchConfig))


class ConfigError(LineslamError):
    """A configuration that cannot be used: an unknown key, a value of the wrong kind, an
    impossible combination, a file that is not TOML."""


@dataclass(frozen=True)
class ExtractionSection:
    """``[extraction]``: the scanner profile (:data:`SCANNERS`) and the values of
    :class:`features.ExtractionConfig` that override it (``values``, by field name, and
    ``systematic``: fields of :class:`features.SystematicParams`). The noise policy is the
    configuration's ``noise``."""

    scanner: str = "auto"
    values: dict = field(default_factory=dict)
    systematic: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.scanner not in SCANNERS:
            raise ConfigError(
                f"unknown scanner {self.scanner!r}; choose one of {', '.join(SCANNERS)}"
            )
        _known(self.values, _EXTRACTION_KEYS, "extraction")
        _known(self.systematic, _SYSTEMATIC_KEYS, "extraction.systematic")
        try:  # values no scanner's profile can take are refused now, not when a run starts
            self.apply(ExtractionConfig())
        except LineslamError as exc:
            raise ConfigError(f"[extraction]: {exc}") from None

    def apply(self, profile: ExtractionConfig) -> ExtractionConfig:
        """``profile`` with this section's overrides."""
        values = dict(self.values)
        if values.get("sigma_r") == ESTIMATE:
            values["sigma_r"] = None
        systematic = dataclasses.replace(profile.systematic, **self.systematic)
        return dataclasses.replace(profile, **values, systematic=systematic)

    @classmethod
    def of(cls, extraction: ExtractionConfig, scanner: str) -> ExtractionSection:
        """The section that gives exactly ``extraction`` (every value explicit)."""
        values = {k: getattr(extraction, k) for k in _EXTRACTION_KEYS}
        if values["sigma_r"] is None:
            values["sigma_r"] = ESTIMATE
        systematic = dataclasses.asdict(extraction.systematic)
        return cls(scanner, values, systematic)


@dataclass(frozen=True)
class FrontEndSection:
    """``[front_end]``: the ``engine`` (:data:`FRONT_ENDS`) and the fields of
    :class:`~slam.frontend.scan_matching.ScanMatchConfig` that override the matcher's
    defaults for the scanner's range step (``matching``)."""

    engine: str = "none"
    matching: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.engine not in FRONT_ENDS:
            raise ConfigError(
                f"unknown front end {self.engine!r}; choose one of {', '.join(FRONT_ENDS)}"
            )
        _known(self.matching, _MATCHING_KEYS, "front_end.matching")
        try:  # values no scanner's matcher can take are refused now, not when a run starts
            self.matcher(0.01)
        except ScanMatchError as exc:
            raise ConfigError(f"[front_end.matching]: {exc}") from None

    def laser_only(self) -> FrontEndSection:
        """The section for mapping without odometry: the reference scan kept while the
        scanner stays within :data:`LASER_ONLY_REFERENCE` of it (a scanner standing still
        does not drift), the seeds turned by :data:`LASER_ONLY_SEED_TURNS`, and the last
        increment as the motion model (``constant_velocity``), where ``matching`` does not
        set these itself."""
        distance, turn = LASER_ONLY_REFERENCE
        defaults = {
            "reference_distance": distance,
            "reference_turn": turn,
            "seed_turns": LASER_ONLY_SEED_TURNS,
            "constant_velocity": True,
        }
        return FrontEndSection(self.engine, {**defaults, **self.matching})

    def matcher(self, quantum: float) -> ScanMatchConfig:
        """The scan matcher's configuration for ranges in steps of ``quantum`` (m)."""
        overrides = {k: _as_field_type(ScanMatchConfig, k, v) for k, v in self.matching.items()}
        return ScanMatchConfig.for_scanner(quantum, **overrides)


@dataclass(frozen=True)
class KeyframeConfig:
    """``[keyframes]``: with ``enabled``, only a scan ``distance`` (m) of travel or ``turn``
    (rad) after the last keyframe updates the map (:class:`slam.line_slam.LineSlam`);
    without, every scan does."""

    enabled: bool = False
    distance: float = REAL_KEYFRAMES[0]
    turn: float = REAL_KEYFRAMES[1]

    def __post_init__(self) -> None:
        if not (self.distance >= 0 and self.turn >= 0 and math.isfinite(self.distance + self.turn)):
            raise ConfigError(
                f"a keyframe rule needs a distance and a turn >= 0, got {self.distance}, "
                f"{self.turn}"
            )

    @property
    def rule(self) -> tuple[float, float] | None:
        """(distance, turn), or None when every scan updates the map."""
        return (self.distance, self.turn) if self.enabled else None

    @classmethod
    def of(cls, rule: tuple[float, float] | None) -> KeyframeConfig:
        """The section of a rule (None: every scan)."""
        if rule is None:
            return cls(enabled=False)
        distance, turn = rule
        return cls(True, float(distance), float(turn))


_SECTIONS = {
    "extraction": ExtractionSection,
    "association": AssociationConfig,
    "front_end": FrontEndSection,
    "keyframes": KeyframeConfig,
    "loop_closure": LoopClosureConfig,
    "graph": GraphConfig,
    "ekf": EKFConfig,
}


@dataclass(frozen=True, init=False)
class SlamConfig:
    """How a run maps: the estimator (``backend``, a name of :mod:`slam.backends.registry`),
    the noise policy (``noise``), and a section per component (see the module docstring).

    Each section may also be given in the short form of the command line: ``association``
    a method name, ``front_end`` an engine name, ``keyframes`` a rule ``(distance, turn)`` or
    None, ``loop_closure`` a bool, and ``update``, ``ekf_engine`` (the EKF's) and ``robust``
    (the graph's) by keyword."""

    backend: str = "ekf"
    noise: str = "inflated"
    extraction: ExtractionSection = field(default_factory=ExtractionSection)
    association: AssociationConfig = field(default_factory=AssociationConfig)
    front_end: FrontEndSection = field(default_factory=FrontEndSection)
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    loop_closure: LoopClosureConfig = field(default_factory=LoopClosureConfig)
    graph: GraphConfig = field(default_factory=GraphConfig)
    ekf: EKFConfig = field(default_factory=EKFConfig)

    def __init__(
        self,
        backend: str = "ekf",
        noise: str = "inflated",
        extraction: ExtractionSection | None = None,
        association: AssociationConfig | str | None = None,
        front_end: FrontEndSection | str | None = None,
        keyframes: KeyframeConfig | tuple | None = None,
        loop_closure: LoopClosureConfig | bool | None = None,
        graph: GraphConfig | None = None,
        ekf: EKFConfig | None = None,
        *,
        update: str | None = None,
        ekf_engine: str | None = None,
        robust: str | None = None,
    ):
        if isinstance(association, str):
            association = AssociationConfig(method=association)
        if isinstance(front_end, str):
            front_end = FrontEndSection(engine=front_end)
        if not isinstance(keyframes, KeyframeConfig):
            keyframes = KeyframeConfig.of(keyframes)
        if isinstance(loop_closure, bool):
            loop_closure = LoopClosureConfig(enabled=loop_closure)
        ekf = EKFConfig() if ekf is None else ekf
        if update is not None or ekf_engine is not None:
            ekf = dataclasses.replace(
                ekf, update=update or ekf.update, engine=ekf_engine or ekf.engine
            )
        graph = GraphConfig() if graph is None else graph
        if robust is not None:
            graph = dataclasses.replace(graph, robust=robust)
        values = {
            "backend": backend,
            "noise": noise,
            "extraction": extraction or ExtractionSection(),
            "association": association or AssociationConfig(),
            "front_end": front_end or FrontEndSection(),
            "keyframes": keyframes,
            "loop_closure": loop_closure or LoopClosureConfig(),
            "graph": graph,
            "ekf": ekf,
        }
        for name, value in values.items():
            object.__setattr__(self, name, value)
        self._check()

    def _check(self) -> None:
        spec = estimator_spec(self.backend)  # a clear error for an unknown name
        policy = NoisePolicy.parse(self.noise)
        for name, kind in _SECTIONS.items():
            if not isinstance(getattr(self, name), kind):
                raise ConfigError(f"the {name} section must be a {kind.__name__}")
        if policy is NoisePolicy.CORRELATED_CONSIDER and not spec.consider:
            raise ConfigError(
                f"the {self.backend} back end cannot consider the correlated bias (a filter's "
                "Schmidt-Kalman treatment): use ekf or ekf-fej, or --noise correlated"
            )
        if self.loop_closure.enabled and not spec.pose_constraints:
            raise ConfigError(
                f"loop closure adds pose constraints, which the {self.backend} back end cannot "
                "hold: use isam2 or batch"
            )

    def summary(self) -> dict:
        """The keys of ``summary.json``: the choices flat (``robust`` and ``ekf_engine`` None
        for an estimator that does not read them, ``keyframes`` the rule or None), and the
        whole configuration under ``config``."""
        reads = estimator_spec(self.backend).reads
        return {
            "backend": self.backend,
            "noise": self.noise,
            "association": self.association.method,
            "update": self.ekf.update,
            "robust": self.graph.robust if reads == "graph" else None,
            "ekf_engine": self.ekf.engine if reads == "ekf" else None,
            "front_end": self.front_end.engine,
            "loop_closure": self.loop_closure.enabled,
            "keyframes": self.keyframes.rule,
            "config": config_dict(self),
        }


# --- the defaults of each command ------------------------------------------------------------


def command_defaults(command: str) -> SlamConfig:
    """The default configuration of ``command`` (:data:`COMMANDS`): the simulation commands
    map every scan with the EKF on the odometry alone; ``replay`` (batch) and ``online``
    (iSAM2) with the ICP front end, keyframes every 0.5 m or 20° and loop closure."""
    if command not in COMMANDS:
        raise ConfigError(f"unknown command {command!r}; choose one of {', '.join(COMMANDS)}")
    if command in REAL_BACKENDS:
        return SlamConfig(
            backend=REAL_BACKENDS[command],
            front_end="icp",
            keyframes=REAL_KEYFRAMES,
            loop_closure=True,
        )
    return SlamConfig()


def printed_defaults(command: str) -> SlamConfig:
    """What ``lineslam config COMMAND`` prints: the command's defaults, with the extraction
    profile and the scan matcher written out where the scanner is known before any data (the
    simulated and the live scanner map with the PLS profile); ``replay`` keeps ``scanner =
    "auto"``, the log's own."""
    config = command_defaults(command)
    if command == "replay":
        return config
    extraction = config.extraction.apply(pls_profile(config.noise, real=command == "online"))
    matcher = config.front_end.matcher(extraction.systematic.q_r)
    matching = {f.name: getattr(matcher, f.name) for f in fields(matcher)}
    return dataclasses.replace(
        config,
        extraction=ExtractionSection.of(extraction, "pls"),
        front_end=FrontEndSection(config.front_end.engine, matching),
    )


#: what ``lineslam config replay`` says of the sections that follow the log's scanner
REPLAY_NOTE = """\
# [extraction] and the scan matcher ([front_end.matching]) follow the log's scanner
# (scanner = "auto"): a PLS, an LMS whose range step is read off the log, or the generic
# profile for a scanner the log does not name (a ROS bag). Set scanner = "pls", "lms" or
# "generic", or any key that `lineslam config run` prints under [extraction],
# [extraction.systematic] or [front_end.matching], to override them. A replay's summary.json
# records them as used.

"""


def resolve(
    command: str,
    file_values: dict | None = None,
    flags: dict | None = None,
    backend: str | None = None,
) -> SlamConfig:
    """The configuration of a run of ``command``: its defaults (with ``backend`` as the
    default back end when given), then ``file_values`` (a :func:`read_config` dict), then
    ``flags`` (the command line's, as a dict of the same shape). Loop closure that neither
    the file nor the flags set is on only where the back end holds pose constraints."""
    values = config_dict(command_defaults(command))
    if backend is not None:
        values["backend"] = backend
    given: set[str] = set()
    for layer in (file_values or {}, flags or {}):
        _merge(values, layer, given)
    if "loop_closure.enabled" not in given:
        holds = estimator_spec(values["backend"]).pose_constraints
        values["loop_closure"]["enabled"] = values["loop_closure"]["enabled"] and holds
    return config_from_dict(values)


def _merge(into: dict, layer: dict, given: set[str], prefix: str = "") -> None:
    for key, value in layer.items():
        path = prefix + key
        if isinstance(value, dict) and isinstance(into.get(key), dict) and key in _NESTED:
            _merge(into[key], value, given, path + ".")
        else:
            into[key] = value
            given.add(path)


#: the tables whose keys merge one by one (the others are replaced whole)
_NESTED = {*_SECTIONS, "systematic", "matching", "match"}


# --- dict and TOML ------------------------------------------------------------------------------


def config_dict(config: SlamConfig) -> dict:
    """The configuration as plain nested dicts (tuples as lists), the shape of the TOML file
    and of ``summary.json``'s ``config``."""
    out = {"backend": config.backend, "noise": config.noise}
    for name in _SECTIONS:
        section = getattr(config, name)
        if isinstance(section, ExtractionSection):
            table = {"scanner": section.scanner, **section.values}
            if section.systematic:
                table["systematic"] = dict(section.systematic)
        elif isinstance(section, FrontEndSection):
            table = {"engine": section.engine}
            if section.matching:
                table["matching"] = _plain(section.matching)
        else:
            table = _plain(dataclasses.asdict(section))
        out[name] = _plain(table)
    return out


def config_from_dict(values: dict) -> SlamConfig:
    """The configuration of a dict of :func:`config_dict`'s shape (missing keys default);
    a :class:`ConfigError` names an unknown key or a value of the wrong kind."""
    values = dict(values)
    _known(values, ("backend", "noise", *_SECTIONS), "the configuration")
    sections = {}
    try:
        for name, kind in _SECTIONS.items():
            table = values.get(name, {})
            if not isinstance(table, dict):
                raise ConfigError(f"[{name}] must be a table")
            if kind is ExtractionSection:
                table = dict(table)
                _known(table, ("scanner", "systematic", *_EXTRACTION_KEYS), "extraction")
                scanner = table.pop("scanner", "auto")
                systematic = table.pop("systematic", {})
                values_ = {  # sigma_r takes "estimate" (per segment) as well as a number
                    k: v
                    if (k, v) == ("sigma_r", ESTIMATE)
                    else _as_field_type(ExtractionConfig, k, v)
                    for k, v in table.items()
                }
                systematic = {
                    k: _as_field_type(SystematicParams, k, v) for k, v in systematic.items()
                }
                sections[name] = ExtractionSection(scanner, values_, systematic)
            elif kind is FrontEndSection:
                table = dict(table)
                _known(table, ("engine", "matching"), "front_end")
                matching = table.get("matching", {})
                _known(matching, _MATCHING_KEYS, "front_end.matching")
                matching = {k: _as_field_type(ScanMatchConfig, k, v) for k, v in matching.items()}
                sections[name] = FrontEndSection(table.get("engine", "none"), matching)
            else:
                sections[name] = _dataclass_from(kind, table, name)
        return SlamConfig(
            backend=values.get("backend", "ekf"), noise=values.get("noise", "inflated"), **sections
        )
    except ConfigError:
        raise
    except (LineslamError, TypeError, ValueError) as exc:
        raise ConfigError(f"invalid configuration: {exc}") from None


def dump_config(config: SlamConfig) -> str:
    """The configuration as TOML text."""
    import tomli_w

    return tomli_w.dumps(config_dict(config))


def read_config(path: str | Path) -> dict:
    """The configuration dict of a TOML file (:func:`resolve` merges it; only its keys
    override); a :class:`ConfigError` for a missing or malformed file or an unknown key."""
    path = Path(path)
    try:
        with path.open("rb") as handle:
            values = tomllib.load(handle)
    except OSError as exc:
        raise ConfigError(f"cannot read configuration {path}: {exc.strerror}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"configuration {path} is not TOML: {exc}") from None
    checked = config_dict(command_defaults("run"))  # a partial table checks against these
    _merge(checked, values, set())
    config_from_dict(checked)
    return values


def _plain(value):
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    if isinstance(value, NoisePolicy):
        return value.value
    return value


def _known(table: dict, keys, where: str) -> None:
    unknown = sorted(set(table) - set(keys))
    if unknown:
        raise ConfigError(
            f"unknown key{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))} in "
            f"{where}; known: {', '.join(keys)}"
        )


def _as_field_type(kind, name: str, value):
    """``value`` as ``kind``'s field ``name`` holds it, or a :class:`ConfigError` saying what
    the field takes: a list as a tuple (of as many values as a fixed-length default holds, each
    as its default's kind), a number as the default's kind (an int where the default is an
    int, a float where it is a float; never NaN; not negative where the default is not), true
    or false where the default is one, a string where it is one."""
    default = {f.name: f for f in fields(kind)}[name]
    sample = default.default if default.default is not dataclasses.MISSING else None
    if default.default_factory is not dataclasses.MISSING:
        sample = default.default_factory()
    if isinstance(sample, tuple | list):
        fixed = "..." not in str(default.type)
        if not isinstance(value, list | tuple) or (fixed and len(value) != len(sample)):
            size = f"{len(sample)} values" if fixed else "values"
            raise ConfigError(f"{name} must be a list of {size}, like {list(sample)}")
        samples = sample if fixed else [sample[0] if sample else 0.0] * len(value)
        return tuple(_as_kind(name, d, v) for d, v in zip(samples, value, strict=True))
    if isinstance(value, list | tuple):
        if sample is not None:
            raise ConfigError(f"{name} must be a single value, like {sample!r}, not a list")
        return tuple(value)
    return _as_kind(name, sample, value)


#: the numbers of a configuration that take a sign: the laser plane's tilt (pitched up or
#: down) and the scan matcher's turned seeds (either way). Every other is a distance, a count,
#: a probability, a standard deviation or a bound, and where its default is not negative,
#: neither may it be.
SIGNED_FIELDS = frozenset({"tilt", "seed_turns", "rescue_turns"})


def _as_kind(name: str, sample, value):
    """``value`` as the kind of ``sample`` (see :func:`_as_field_type`; None: any); a number
    whose default is not negative is not negative either (but :data:`SIGNED_FIELDS`)."""
    if isinstance(sample, bool) or isinstance(value, bool):
        if sample is not None and (not isinstance(value, bool) or not isinstance(sample, bool)):
            wanted = {bool: "true or false", str: f"a string, like {sample!r}"}
            raise ConfigError(f"{name} must be {wanted.get(type(sample), 'a number')}")
        return value
    if isinstance(sample, int | float):
        if not isinstance(value, int | float) or (isinstance(value, float) and math.isnan(value)):
            raise ConfigError(f"{name} must be a number, got {value!r}")
        if sample >= 0 and value < 0 and name not in SIGNED_FIELDS:
            raise ConfigError(f"{name} must be >= 0, got {value}")
        if isinstance(sample, float) and isinstance(value, int):
            return float(value)
        if isinstance(sample, int) and isinstance(value, float):
            if not value.is_integer():
                raise ConfigError(f"{name} must be a whole number, got {value}")
            return int(value)
        return value
    if isinstance(sample, str) and not isinstance(value, str):
        raise ConfigError(f"{name} must be a string, like {sample!r}, got {value!r}")
    return value


def _dataclass_from(kind, table: dict, where: str):
    """``kind``'s defaults with the values of ``table`` (a nested table into its field's own
    default, so that a partial table keeps that default's other values)."""
    return _replaced(kind(), table, where)


def _replaced(base, table: dict, where: str):
    kind = type(base)
    names = {f.name for f in fields(kind)}
    _known(table, tuple(sorted(names)), where)
    values = {}
    for key, value in table.items():
        current = getattr(base, key)
        if is_dataclass(current) and isinstance(value, dict):
            values[key] = _replaced(current, value, f"{where}.{key}")
        else:
            values[key] = _as_field_type(kind, key, value)
    return dataclasses.replace(base, **values)
