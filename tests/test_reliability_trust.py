"""An FMU runs code: a scenario can pin each FMU by its SHA-256, and a run refuses any other file."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest
from conftest import ROOT

from cosim.errors import InputError
from cosim.model.scenario import load_scenario
from cosim.model.system import System

SCENARIO = """
[experiment]
stop = 0.01
step = 1.0e-4

[units.ring]
fmu = "{fmu}"
{pin}
"""


def _scenario(tmp_path: Path, fmu: Path, pin: str) -> Path:
    p = tmp_path / "pinned.toml"
    p.write_text(SCENARIO.format(fmu=fmu, pin=pin))
    return p


def test_pinned_fmu_runs_and_any_other_file_is_refused(build_fmu, tmp_path):
    fmu = build_fmu("SlipRing")
    digest = hashlib.sha256(fmu.read_bytes()).hexdigest()
    System(load_scenario(_scenario(tmp_path, fmu, f'sha256 = "{digest.upper()}"')))  # case does not matter
    edited = tmp_path / "SlipRing.fmu"
    edited.write_bytes(fmu.read_bytes() + b"\0")  # any change of the file
    with pytest.raises(InputError) as info:
        System(load_scenario(_scenario(tmp_path, edited, f'sha256 = "{digest}"')))
    msg = str(info.value)
    assert "pinned.toml:8" in msg and "units.ring" in msg and digest in msg
    assert hashlib.sha256(edited.read_bytes()).hexdigest() in msg


def test_malformed_pin_is_refused_at_load(build_fmu, tmp_path):
    with pytest.raises(InputError, match=r"pinned.toml:8: units.ring.sha256 must be the 64 hex digits"):
        load_scenario(_scenario(tmp_path, build_fmu("SlipRing"), 'sha256 = "abc"'))


def test_shipped_scenarios_load_without_pins():
    load_scenario(ROOT / "scenarios" / "breadboard.toml")
