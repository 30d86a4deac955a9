"""One exit-status contract (README "Exit status"): 0 done, 1 a run that failed or stopped early,
2 bad input (with or without --debug), 130 Ctrl-C (tests/test_reliability_runtime.py); --help lists
the choices."""

from __future__ import annotations

import subprocess
import sys
import tomllib

import pytest
from conftest import ROOT

BREADBOARD = ROOT / "scenarios" / "breadboard.toml"


def cosim(*args: str, cwd=ROOT) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cosim", *args], capture_output=True, text=True, cwd=cwd)


@pytest.mark.parametrize("debug", [False, True])
def test_bad_input_exits_2_with_and_without_debug(tmp_path, debug):
    existing = tmp_path / "a_file"
    existing.write_text("not a folder")
    flag = ["--debug"] if debug else []
    cases = [
        (["run", str(BREADBOARD), "-o", str(existing)], "exists and is not a folder"),
        (["analyze", str(ROOT / "examples" / "measured" / "E1.csv"), "-o", str(existing)], "is not a folder"),
        (["doe", str(ROOT / "scenarios" / "doe" / "paper_fig14_microsteps.toml"), "-o", str(existing)], "not a folder"),
        (["export-ssp", str(BREADBOARD), "-o", str(tmp_path)], "is a folder"),
        (["run", str(BREADBOARD), "-o", str(tmp_path / "o"), "--set", "analysis.settel_time=1"],
         "analysis.settel_time"),
    ]
    for args, message in cases:
        r = cosim(*flag, *args)
        assert r.returncode == 2, (args, r.stderr)
        last = r.stderr.strip().splitlines()[-1]
        assert last.startswith("error: ") and message in last, r.stderr
        assert ("Traceback" in r.stderr) == debug, r.stderr
    assert existing.read_text() == "not a folder" and not (tmp_path / "o").exists()


def test_help_lists_the_choices():
    r = cosim("run", "--help")
    assert r.returncode == 0 and "{jacobi,gauss-seidel,iterative,ecco}" in r.stdout
    assert "analysis.KEY" in " ".join(r.stdout.split())
    top = cosim("--help")
    assert "inspect" in top.stdout and "2 bad input" in " ".join(top.stdout.split())


def test_sada_cosim_is_the_same_command():
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts["sada-cosim"] == scripts["cosim"] == "cosim.cli:entry"
