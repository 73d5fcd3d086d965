"""Black-box tests of the ``lineslam`` command."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from scenarios.library import list_scenarios
from slam.cli import main, package_version


def test_version_and_help(capsys):
    import tomllib
    from pathlib import Path

    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0
    # the version is the installed package's, which is the project's
    pyproject = Path(__file__).resolve().parents[1] / "pyproject.toml"
    project_version = tomllib.loads(pyproject.read_text())["project"]["version"]
    assert package_version() == project_version
    assert capsys.readouterr().out == f"lineslam {project_version}\n"
    assert main([]) == 0
    help_text = capsys.readouterr().out
    assert help_text.startswith("usage: lineslam")
    # every command is listed with its help line
    commands = ("demo", "run", "compare", "emulate", "online", "replay", "eval", "scenarios")
    for command in (*commands, "paper"):
        assert f"\n    {command} " in help_text or f"\n    {command}\n" in help_text, command


def test_installed_console_script_and_bad_arguments():
    exe = [sys.executable, "-m", "slam.cli"]
    ok = subprocess.run([*exe, "scenarios", "--json"], capture_output=True, text=True, check=False)
    assert ok.returncode == 0 and np.isfinite(json.loads(ok.stdout)[0]["length_m"])
    rows = json.loads(ok.stdout)
    assert rows == json.loads(json.dumps(list_scenarios()))  # the library's list, every row
    assert all(np.isfinite(r["length_m"]) and r["length_m"] > 0 for r in rows)
    bad = subprocess.run([*exe, "run", "--noise", "optimistic"], capture_output=True, text=True)
    assert bad.returncode == 2
    assert "invalid choice" in bad.stderr and "Traceback" not in bad.stderr


def test_each_command_has_its_own_front_end_default():
    """run keeps the odometry as it is (the figures of the simulation); replay and online match
    scans. (Parent parsers share their actions, so one command's default must not leak.)"""
    from slam.cli import _config, build_parser

    parser = build_parser()

    def front_end(*argv):
        return _config(parser.parse_args(list(argv))).front_end.engine

    assert front_end("run") == "none"
    assert front_end("replay", "x.log") == "icp"
    assert front_end("online", "--port", "/dev/null") == "icp"
    assert front_end("run") == "none"  # still, after the others
    assert front_end("run", "--front-end", "icp") == "icp"
