"""Test-bench generator: records in the measured format from the platform's own model.

A synthetic record is what the correlation loop must be able to untangle: the model of a
configuration at an operating point with **undeclared** effects switched on, hardware
parameters off-nominal by a few percent, a facility that adds white sensor noise, a mount
resonance and a causal anti-alias filter, and a record that starts while the drive is
already running.  The sidecar describes the test exactly as a test team would (operating
point, load, facility noise), and says nothing of the effects.

    from cosim.testbench import make_record
    make_record("out/T1", hidden={"sade.offset_coil1": 0.01}, off_nominal={"hd.stiffness": 0.97})
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy import signal

from cosim.correlation import CONFIGURATIONS, SCENARIO_DIR, OperatingPoint, operating_overrides, unit_roles
from cosim.engine.master import run_scenario
from cosim.errors import InputError
from cosim.model.scenario import load_scenario
from cosim.testbench.record_io import Facility, TestPoint, write_record


def nominal_value(sc, unit: str, name: str) -> float:
    """The scenario's value of ``unit.name``, else its FMU start value (cosim.fmi.description)."""
    from cosim.fmi.description import scenario_nominal

    value = scenario_nominal(sc, unit, name)
    if value is None:
        raise InputError(f"unit {unit!r} has no parameter {name!r}")
    return float(value)


def make_record(stem: str | Path, point: TestPoint | None = None, hidden: dict | None = None,
                off_nominal: dict | None = None, facility: Facility | None = None,
                fmu_dir: str | Path | None = None, scenario: str | Path | None = None) -> Path:
    """Simulate and write ``stem.csv`` + ``stem.toml``; returns the CSV path.

    ``hidden``: ``{"role.param": value}`` effects switched on (roles: sade, motor, hd,
    slip_ring, loads); ``off_nominal``: ``{"role.param": factor}`` multiplies nominal values.
    """
    point = point or TestPoint()
    facility = facility or Facility()
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    path = Path(scenario) if scenario else SCENARIO_DIR / CONFIGURATIONS[point.configuration]
    sc = load_scenario(path)
    if fmu_dir:
        from cosim.model.scenario import use_fmu_dir

        use_fmu_dir(sc, Path(fmu_dir))
    roles = unit_roles(sc)
    op = OperatingPoint(point.mode, point.microsteps if point.mode == "microstep" else 1, point.peak_current,
                        point.step_rate, point.direction, point.temperature, point.dummy_inertia,
                        point.drive_time, facility.sampling_rate, point.duration, point.configuration)
    over = operating_overrides(op, roles)

    def key(k: str) -> str:
        role, name = k.split(".", 1)
        if role not in roles:
            raise InputError(f"test bench: the scenario has no {role} unit for {k!r}")
        return f"{roles[role]}.{name}"

    for k, factor in (off_nominal or {}).items():
        unit, name = key(k).split(".", 1)
        over[f"{unit}.{name}"] = nominal_value(sc, unit, name) * factor
    for k, v in (hidden or {}).items():
        over[key(k)] = v
    if facility.mount_frequency > 0:
        over[f"{roles['loads']}.mount_frequency"] = facility.mount_frequency
        over[f"{roles['loads']}.mount_damping"] = facility.mount_damping
    from cosim.model.scenario import apply_overrides, on_step_grid

    apply_overrides(sc, over)
    exp = sc.experiment
    stop = on_step_grid(exp.start, point.drive_time + point.duration + 0.05, exp.step)
    apply_overrides(sc, {"experiment.stop": stop})
    col = f"{roles['loads']}.Tz"
    res = run_scenario(sc, record=[col], progress=False)
    if not res.completed:
        raise InputError(f"test bench run failed: {res.error}")
    t, x = res.time, res.column(col)
    fs_model = 1.0 / float(np.median(np.diff(t)))
    fc = facility.anti_alias_hz or 0.4 * facility.sampling_rate
    sos = signal.butter(4, fc, fs=fs_model, output="sos")
    xf = signal.sosfilt(sos, x)  # causal, as a real acquisition chain
    n = int(round(point.duration * facility.sampling_rate))
    tr = np.arange(n) / facility.sampling_rate
    y = np.interp(point.drive_time + tr, t, xf)
    rng = np.random.default_rng(facility.seed)
    y = y + rng.normal(0.0, facility.noise_rms, n)
    return write_record(stem, point, facility, tr, y)
