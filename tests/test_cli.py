"""Black-box tests of the ``lineslam`` command."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from slam.cli import main


def test_version_and_help(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0
    assert capsys.readouterr().out.startswith("lineslam ")
    assert main([]) == 0
    assert "demo" in capsys.readouterr().out


def test_installed_console_script_and_bad_arguments():
    exe = [sys.executable, "-m", "slam.cli"]
    ok = subprocess.run([*exe, "scenarios", "--json"], capture_output=True, text=True, check=False)
    assert ok.returncode == 0 and np.isfinite(json.loads(ok.stdout)[0]["length_m"])
    bad = subprocess.run([*exe, "run", "--noise", "optimistic"], capture_output=True, text=True)
    assert bad.returncode == 2
    assert "invalid choice" in bad.stderr and "Traceback" not in bad.stderr
