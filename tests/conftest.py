"""Shared fixtures: FMUs are built once per test session into a temporary folder."""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import pythonfmu  # noqa: E402,F401  (the installed copy first: FMUs loaded later share it)

import build_fmus  # noqa: E402


@pytest.fixture(scope="session")
def fmu_dir(tmp_path_factory) -> Path:
    """Folder holding the built FMUs (built lazily by ``build_fmu``)."""
    return tmp_path_factory.mktemp("fmus")


@pytest.fixture(scope="session")
def build_fmu(fmu_dir):
    """``build_fmu("HarmonicDrive") -> Path``: the session's build of one unit.

    All six are built at the first request, before any FMU has run in this process: once a
    pythonfmu FMU has run, ``import pythonfmu`` resolves to its bundled copy, which cannot
    build FMUs (build_fmus.build_unit refuses then)."""
    cache: dict[str, Path] = {}

    def _build(class_name: str) -> Path:
        if not cache:
            for f, c in build_fmus.UNITS.items():
                cache[c] = build_fmus.build_unit(f, fmu_dir)
        assert class_name in cache, f"unknown unit {class_name}"
        return cache[class_name]

    return _build


@pytest.fixture(scope="session")
def all_fmus(build_fmu, fmu_dir) -> Path:
    """Build all six units; return the folder."""
    for cls in build_fmus.UNITS.values():
        build_fmu(cls)
    return fmu_dir


@pytest.fixture
def sandbox(tmp_path, monkeypatch) -> Path:
    """A folder that receives every temporary folder (extraction included) of the test."""
    box = tmp_path / "tmp"
    box.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(box))
    return box


def load_with_fmus(scenario: str | Path, fmu_dir: Path, overrides: dict | None = None):
    """Load a scenario of ``scenarios/`` with its FMUs taken from ``fmu_dir``."""
    from cosim.model.scenario import load_scenario, use_fmu_dir

    path = Path(scenario)
    if not path.is_absolute():
        path = ROOT / "scenarios" / path
    sc = load_scenario(path, overrides)
    use_fmu_dir(sc, fmu_dir)
    return sc


_EXIT = {"status": 0}


@pytest.hookimpl(trylast=True)
def pytest_sessionfinish(session, exitstatus):
    _EXIT["status"] = int(exitstatus)


def pytest_unconfigure(config):
    """Leave without interpreter teardown: pythonfmu binaries that were loaded and freed can
    corrupt the C heap at shutdown and abort a process whose tests all passed (see
    cosim.cli.entry)."""
    import os

    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(_EXIT["status"])
