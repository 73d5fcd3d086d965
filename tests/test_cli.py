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
    """The demo scan has systematic range errors: the random covariance alone (naive) misses
    them, the random covariance plus the worst-case bound (inflated) covers them."""
    assert main(["demo", "--json", "--seed", "3"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["seed"] == 3 and result["policy"] == "inflated"
    lines = result["lines"]
    assert len(lines) >= 4
    naive_ok = inflated_ok = 0
    for line in lines:
        naive_ok += abs(line["error_d_m"]) <= 3 * line["sigma_d_m"]
        inflated_ok += (
            abs(line["error_d_m"]) <= 3 * line["sigma_d_m"] + line["bound_d_m"]
            and abs(line["error_alpha_deg"])
            <= 3 * line["sigma_alpha_deg"] + line["bound_alpha_deg"]
        )
        assert line["n_points"] >= 8 and line["length_m"] >= 0.3
    # signal-band steps inside a segment are not in the bound: allow one line in five outside
    assert inflated_ok >= 0.8 * len(lines)
    assert naive_ok < len(lines)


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
