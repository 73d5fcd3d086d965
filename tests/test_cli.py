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


def test_demo_json_reports_lines_consistent_with_their_uncertainty(capsys):
    assert main(["demo", "--json", "--seed", "3"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["seed"] == 3 and result["policy"] == "inflated"
    lines = result["lines"]
    assert len(lines) >= 4
    for line in lines:
        # the demo simulates noise and quantization only: errors are within 5 sigma (random)
        # plus the bound, which the inflated policy adds
        assert abs(line["error_alpha_deg"]) <= 5 * line["sigma_alpha_deg"] + line["bound_alpha_deg"]
        assert abs(line["error_d_m"]) <= 5 * line["sigma_d_m"] + line["bound_d_m"]
        assert line["n_points"] >= 8 and line["length_m"] >= 0.3


def test_demo_human_summary_is_deterministic(capsys):
    main(["demo"])
    first = capsys.readouterr().out
    main(["demo"])
    assert capsys.readouterr().out == first
    assert "lines" in first and "seed 7" in first


def test_installed_console_script_and_bad_arguments():
    exe = [sys.executable, "-m", "slam.cli"]
    ok = subprocess.run([*exe, "demo", "--json"], capture_output=True, text=True, check=False)
    assert ok.returncode == 0 and np.isfinite(json.loads(ok.stdout)["lines"][0]["d_m"])
    bad = subprocess.run([*exe, "demo", "--noise", "optimistic"], capture_output=True, text=True)
    assert bad.returncode == 2
    assert "invalid choice" in bad.stderr and "Traceback" not in bad.stderr
