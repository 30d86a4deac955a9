"""What a test-bench record is: the test point, the facility, and the files in the measured format.

Both generators (:mod:`.model_records`, :mod:`.emulator`) write through :func:`write_record`, so
their records are indistinguishable by format: ``stem.csv`` (``time,Tz``, s and N.m) and the
sidecar ``stem.toml`` that a test team would write (operating point, load, facility noise), which
says nothing of the effects or of the modelling choices.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class Facility:
    """The test facility: sensor noise, mount/dynamometer resonance, anti-alias filter."""

    sampling_rate: float = 2000.0
    noise_rms: float = 1.0e-4         # N.m, white sensor noise (the datasheet's torque floor)
    mount_frequency: float = 0.0      # Hz, 0: no mount resonance
    mount_damping: float = 0.05
    anti_alias_hz: float = 0.0        # Hz, 4th-order Butterworth; 0: 0.4 x sampling rate
    seed: int = 7


@dataclass
class TestPoint:
    """Operating point and timing of a synthetic record."""

    __test__ = False  # not a pytest test class
    mode: str = "microstep"
    microsteps: int = 16
    peak_current: float = 0.4
    step_rate: float = 50.0
    direction: int = 1
    temperature: float = 20.0
    dummy_inertia: float = 0.5
    drive_time: float = 1.0
    duration: float = 3.0
    configuration: str = "breadboard"
    description: str = "synthetic record from the platform's test bench"
    extra: dict = field(default_factory=dict)


def write_record(stem: Path, point: TestPoint, facility: Facility, tr: np.ndarray, y: np.ndarray) -> Path:
    """Write ``stem.csv`` (record time from 0 s, Tz in N.m) and its sidecar ``stem.toml``; returns the CSV."""
    stem = Path(stem)
    microsteps = point.microsteps if point.mode == "microstep" else 1
    csv = stem.with_suffix(".csv")
    with open(csv, "w") as fh:
        fh.write("time,Tz\n")
        for ti, yi in zip(tr, y, strict=True):
            fh.write(f"{ti:.9f},{yi:.6e}\n")
    side = f"""# Synthetic micro-vibration record (cosim.testbench).
[test]
description = "{point.description}"
configuration = "{point.configuration}"
channels = {{ Tz = "N.m" }}
sampling_rate = {facility.sampling_rate!r}
drive_time_at_first_sample = {point.drive_time!r}
axis = "z"

[operating_point]
mode = "{point.mode}"
microsteps = {microsteps}
peak_current = {point.peak_current!r}
step_rate = {point.step_rate!r}
direction = {point.direction}
temperature = {point.temperature!r}

[load]
dummy_inertia = {point.dummy_inertia!r}

[facility]
torque_noise_floor = {facility.noise_rms!r}
"""
    stem.with_suffix(".toml").write_text(side)
    return csv
