"""The one configuration: every command's defaults round-trip through TOML, a run's recorded
configuration reproduces it exactly, flags override a file and a file the defaults, and a bad
file is a one-line error."""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
from pathlib import Path

import pytest

from slam.cli import main
from slam.config import (
    COMMANDS,
    ConfigError,
    SlamConfig,
    command_defaults,
    config_dict,
    config_from_dict,
    dump_config,
    printed_defaults,
    read_config,
    resolve,
)
from tests.test_replay import write_simulated_log


@pytest.mark.parametrize("command", COMMANDS)
def test_each_commands_defaults_round_trip_through_toml(command, capsys):
    """``lineslam config COMMAND`` prints TOML that parses back to the same configuration."""
    assert main(["config", command]) == 0
    text = capsys.readouterr().out
    parsed = tomllib.loads(text)
    assert config_from_dict(parsed) == printed_defaults(command)
    assert text.endswith(dump_config(printed_defaults(command)))
    defaults = command_defaults(command)
    if command == "replay":  # the log's scanner decides: the defaults as they are
        assert printed_defaults(command) == defaults
        assert text.startswith("# [extraction]")
    else:  # the PLS profile written out: the same configuration in effect
        assert parsed["extraction"]["scanner"] == "pls"
        assert parsed["extraction"]["split_threshold"] == 0.08
        assert parsed["extraction"]["systematic"]["r_b"] == 0.05
        real = profile(defaults, command)
        assert config_from_dict(parsed).extraction.apply(real) == real


def profile(config, command: str = "run"):
    """The PLS profile a command's scanner maps with: a live one's (``online``) keeps lines at
    any incidence."""
    from features.extraction import pls_profile

    return pls_profile(config.noise, real=command == "online")


def test_the_defaults_are_the_commands_own():
    run, replay, online = (command_defaults(c) for c in ("run", "replay", "online"))
    assert (run.backend, run.front_end.engine, run.keyframes.rule, run.loop_closure.enabled) == (
        "ekf",
        "none",
        None,
        False,
    )
    assert (replay.backend, replay.front_end.engine, replay.loop_closure.enabled) == (
        "batch",
        "icp",
        True,
    )
    assert replay.keyframes.rule == pytest.approx((0.5, math.radians(20.0)))
    assert online.backend == "batch" and online.loop_closure.enabled


def test_flags_override_the_file_and_the_file_the_defaults():
    file_values = {"noise": "naive", "association": {"gate_probability": 0.99}}
    config = resolve("run", file_values, {"noise": "bias-state"})
    assert config.noise == "bias-state"  # the flag
    assert config.association.gate_probability == 0.99  # the file
    assert config.association.min_new_points == 12  # the default, beside the file's key
    assert config.association.method == "jcbb"


def test_loop_closure_follows_the_back_end_unless_it_is_set():
    """Replay closes loops by default where the back end holds pose constraints; set by the
    file or a flag, an impossible pairing is refused."""
    assert not resolve("replay", None, {"backend": "ekf"}).loop_closure.enabled
    assert resolve("replay", None, {"backend": "isam2"}).loop_closure.enabled
    with pytest.raises(ConfigError, match="loop closure"):
        resolve("replay", {"loop_closure": {"enabled": True}}, {"backend": "ekf"})


def test_a_partial_nested_table_keeps_the_other_values_of_its_default():
    """[loop_closure.match] with one key keeps the closer's own matcher defaults (a wider
    pairing distance than the front end's) for the rest."""
    config = resolve("replay", {"loop_closure": {"match": {"min_pairs": 100}}})
    default = command_defaults("replay").loop_closure.match
    assert config.loop_closure.match == dataclasses.replace(default, min_pairs=100)
    assert config.loop_closure.match.max_distance == 0.6


def test_the_short_forms_of_slamconfig_are_its_sections():
    short = SlamConfig(
        backend="isam2",
        association="nn",
        front_end="icp",
        keyframes=(0.4, 0.3),
        loop_closure=True,
        robust="huber",
        update="sequential",
        ekf_engine="filterpy",
    )
    assert short.association.method == "nn" and short.front_end.engine == "icp"
    assert short.keyframes.rule == (0.4, 0.3) and short.loop_closure.enabled
    assert short.graph.robust == "huber"
    assert (short.ekf.update, short.ekf.engine) == ("sequential", "filterpy")
    assert dataclasses.replace(short, backend="batch").graph.robust == "huber"
    flat = short.summary()
    assert (flat["robust"], flat["ekf_engine"], flat["keyframes"]) == ("huber", None, (0.4, 0.3))


def write_toml(path: Path, values: dict) -> Path:
    import tomli_w

    path.write_text(tomli_w.dumps(values))
    return path


def test_a_runs_recorded_configuration_reproduces_it(tmp_path, capsys):
    """run with its defaults and a few flags; its summary's config, saved as TOML and given
    to --config, maps the same trajectory byte for byte and records the same config."""
    first = tmp_path / "first"
    argv = ["run", "--steps", "60", "--noise", "naive", "--association", "nn", "--quiet"]
    assert main([*argv, "--out", str(first), "--json"]) == 0
    capsys.readouterr()
    recorded = json.loads((first / "summary.json").read_text())["config"]
    assert recorded["noise"] == "naive" and recorded["association"]["method"] == "nn"
    assert recorded["extraction"]["scanner"] == "pls"  # the profile, resolved
    assert recorded["extraction"]["split_threshold"] == 0.08
    config = write_toml(tmp_path / "run.toml", recorded)
    second = tmp_path / "second"
    argv = ["run", "--steps", "60", "--config", str(config), "--quiet", "--json"]
    assert main([*argv, "--out", str(second)]) == 0
    capsys.readouterr()
    again = json.loads((second / "summary.json").read_text())["config"]
    assert again == recorded
    tum = "trajectory.tum"
    assert (first / tum).read_bytes() == (second / tum).read_bytes()


def test_a_replays_recorded_configuration_reproduces_it(tmp_path, capsys):
    """The same for replay, whose extraction and scan matcher depend on the log's scanner: the
    recorded configuration holds them resolved (every value explicit)."""
    log = tmp_path / "raw.log"
    write_simulated_log(log, "odometry", steps=120)
    first, second = tmp_path / "first", tmp_path / "second"
    assert main(["replay", str(log), "--out", str(first), "--json", "--quiet"]) == 0
    capsys.readouterr()
    recorded = json.loads((first / "summary.json").read_text())["config"]
    assert recorded["front_end"]["engine"] == "icp"
    assert recorded["front_end"]["matching"]["floor_sd"][0] == 0.05  # the PLS's 5 cm quantum
    config = write_toml(tmp_path / "replay.toml", recorded)
    argv = ["replay", str(log), "--config", str(config), "--out", str(second), "--json"]
    assert main([*argv, "--quiet"]) == 0
    capsys.readouterr()
    assert json.loads((second / "summary.json").read_text())["config"] == recorded
    assert (first / "trajectory.tum").read_bytes() == (second / "trajectory.tum").read_bytes()
    assert (first / "map.json").read_bytes() == (second / "map.json").read_bytes()


def test_a_changed_value_in_the_file_changes_the_run(tmp_path, capsys):
    """The file is read: a coarser keyframe rule gives the graph fewer pose variables."""
    log = tmp_path / "raw.log"
    write_simulated_log(log, "odometry", steps=120)
    poses = []
    for distance in (0.5, 2.0):
        config = write_toml(tmp_path / f"k{distance}.toml", {"keyframes": {"distance": distance}})
        assert main(["replay", str(log), "--config", str(config), "--json", "--quiet"]) == 0
        s = json.loads(capsys.readouterr().out)
        assert s["config"]["keyframes"]["distance"] == distance
        assert s["keyframes"][0] == distance  # the flat key of before, from the same rule
        poses.append(s["graph"]["pose_variables"])
    assert poses[1] < poses[0]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("backend = 'ekf'\n[association]\ngate = 0.9\n", "unknown key 'gate' in association"),
        ("[nonsense]\nx = 1\n", "unknown key 'nonsense'"),
        ("noise = 'loud'\n", "loud"),
        ("[association\n", "is not TOML"),
        ("[keyframes]\nenabled = 'yes'\n", "true or false"),
        ("[graph]\nmarginal_every = 2.5\n", "whole number"),
        ("[front_end.matching]\nmax_sd = 'x'\n", "max_sd must be a list of 2 values"),
        ("[front_end.matching]\nfloor_sd = [0.1]\n", "floor_sd must be a list of 3 values"),
        ("[front_end.matching]\nfloor_sd = [0.1, 0.1, nan]\n", "floor_sd must be a number"),
        ("[front_end.matching]\ngate_probability = 'high'\n", "must be a number"),
        ("[loop_closure]\ndrift = 'x'\n", "drift must be a list of 2 values"),
        ("[graph]\nrelinearize_beyond = [nan, 0, 0]\n", "must be a number, got nan"),
        # a negative number where no sign means anything; values no run could take
        ("[loop_closure]\nsubmap_neighbours = -1\n", "submap_neighbours must be >= 0, got -1"),
        ("[association]\nmax_gap = -1\n", "max_gap must be >= 0"),
        ("[graph]\nmerge_sd = [-1, 0.1]\n", "merge_sd must be >= 0"),
        ("[loop_closure.match]\nmax_iterations = 0\n", "max_iterations >= 1"),
        ("[front_end.matching]\nodometry_floor_sd = [0, 0, 0]\n", "positive max_sd and odometry"),
        ("[association]\noffset_sigmas = 0\n", "offset_sigmas > 0"),
        ("[extraction]\nmin_points = 1\n", "[extraction]: min_points must be an integer >= 3"),
        ("[extraction]\nsigma_r = 'guess'\n", "sigma_r must be a number, got 'guess'"),
    ],
)
def test_a_bad_configuration_is_one_line_and_exit_1(tmp_path, capsys, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    assert main(["run", "--steps", "5", "--config", str(path)]) == 1
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and "Traceback" not in err


def test_a_missing_configuration_file_is_one_line(tmp_path, capsys):
    assert main(["config", "--config", str(tmp_path / "none.toml")]) == 1
    assert "cannot read configuration" in capsys.readouterr().err


def test_config_prints_a_file_merged_into_the_defaults(tmp_path, capsys):
    path = write_toml(tmp_path / "mine.toml", {"graph": {"robust": "cauchy"}})
    assert read_config(path) == {"graph": {"robust": "cauchy"}}
    assert main(["config", "replay", "--config", str(path)]) == 0
    printed = tomllib.loads(capsys.readouterr().out)
    expected = config_dict(command_defaults("replay"))
    expected["graph"]["robust"] = "cauchy"
    assert printed == expected
    assert main(["config", "run"]) == 0  # and "run" written out runs as run's defaults
    run_file = tmp_path / "run.toml"
    run_file.write_text(capsys.readouterr().out)
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["run", "--steps", "40", "--out", str(a), "--quiet", "--json"]) == 0
    argv = ["run", "--steps", "40", "--config", str(run_file), "--out", str(b), "--quiet"]
    assert main([*argv, "--json"]) == 0
    capsys.readouterr()
    assert (a / "trajectory.tum").read_bytes() == (b / "trajectory.tum").read_bytes()


def test_a_live_scanner_keeps_lines_at_any_incidence_and_a_simulated_one_does_not(capsys):
    """The simulated PLS drops a line seen only beyond the 70° its incidence error was
    calibrated to; a real one (a live session, its recording, a recorded log) keeps it: what
    ``lineslam config`` prints is what each recipe uses."""
    import numpy as np

    from features import Pose2
    from features.systematic import CALIBRATED_INCIDENCE
    from slam.cli import _live_slam
    from slam.line_slam import build_line_slam

    assert main(["config", "online"]) == 0
    assert tomllib.loads(capsys.readouterr().out)["extraction"]["max_incidence"] == math.pi / 2
    assert main(["config", "run"]) == 0
    printed = tomllib.loads(capsys.readouterr().out)["extraction"]["max_incidence"]
    assert printed == CALIBRATED_INCIDENCE
    live = _live_slam(resolve("online"))
    simulated = build_line_slam(resolve("run"), np.zeros(3), Pose2(0.0, 0.0, 0.0))
    assert live.extraction.max_incidence == math.pi / 2
    assert simulated.extraction.max_incidence == CALIBRATED_INCIDENCE


def test_a_configuration_that_is_not_text_is_one_line(tmp_path, capsys):
    path = tmp_path / "binary.toml"
    path.write_bytes(b"\xff\xfe\x00[graph]")
    assert main(["config", "--config", str(path)]) == 1
    err = capsys.readouterr().err
    assert "is not TOML" in err and err.count("\n") == 1 and "Traceback" not in err


def test_lists_of_any_length_and_of_the_defaults_length_are_taken(tmp_path, capsys):
    path = tmp_path / "lists.toml"
    path.write_text(
        "[front_end.matching]\nseed_turns = [0.1, 0.2, 0.3]\nfloor_sd = [0.02, 0.02, 0.01]\n"
    )
    assert main(["config", "replay", "--config", str(path)]) == 0
    matching = tomllib.loads(capsys.readouterr().out)["front_end"]["matching"]
    assert matching["seed_turns"] == [0.1, 0.2, 0.3] and matching["floor_sd"] == [0.02, 0.02, 0.01]


def test_config_checks_a_file_as_the_run_would_and_takes_its_signed_and_named_values(
    tmp_path, capsys
):
    """``lineslam config`` refuses what the run would (an extraction value no profile takes);
    a tilted laser plane takes a sign, and sigma_r takes "estimate" (per segment)."""
    bad = tmp_path / "bad.toml"
    bad.write_text("[extraction]\nsigma_r = -0.01\n")
    assert main(["config", "run", "--config", str(bad)]) == 1
    assert "sigma_r must be >= 0, got -0.01" in capsys.readouterr().err
    good = tmp_path / "good.toml"
    good.write_text("[extraction]\nsigma_r = 'estimate'\n[extraction.systematic]\ntilt = -0.01\n")
    assert main(["config", "replay", "--config", str(good)]) == 0
    printed = capsys.readouterr().out
    assert 'sigma_r = "estimate"' in printed and "tilt = -0.01" in printed
