"""Operating point of a test record and the unit roles of a model scenario.

A record's sidecar (``[test]``, ``[operating_point]``, ``[load]``, ``[facility]``) says at which
point the hardware ran; :func:`operating_overrides` turns that into scenario overrides of the
SADE, the motor and the Harmonic Drive.  Units are found by their FMU model names, so a user
scenario may name its units as it likes.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from cosim.analysis.records import Record
from cosim.errors import InputError
from cosim.model.scenario import Scenario

CONFIGURATIONS = {"breadboard": "breadboard.toml"}
SCENARIO_DIR = Path(__file__).resolve().parents[2] / "scenarios"
MODES = ("microstep", "fullstep_current", "fullstep_voltage")


@dataclass
class OperatingPoint:
    """What the hardware did during a record.

    Attributes
    ----------
    mode : SADE control mode (``microstep``, ``fullstep_current``, ``fullstep_voltage``).
    microsteps : microsteps per full step (1 in the full-step modes).
    peak_current : A, peak phase current reference.
    step_rate : full steps per second.
    direction : +1 or -1.
    temperature : degC, winding and magnet temperature.
    dummy_inertia : kg m^2 rigidly on the output flange, or None (the scenario's value).
    drive_time : s since the drive started stepping from rest, at the first sample.
    fs : Hz, sampling rate of the record.
    duration : s, length of the record.
    configuration : test configuration (``breadboard``).
    noise_floor_rms : N.m rms of the facility's white sensor noise, if the sidecar gives it.
    """

    mode: str
    microsteps: int
    peak_current: float
    step_rate: float
    direction: int
    temperature: float
    dummy_inertia: float | None
    drive_time: float
    fs: float
    duration: float
    configuration: str
    noise_floor_rms: float | None = None

    @classmethod
    def from_record(cls, rec: Record) -> OperatingPoint:
        s = rec.sidecar
        test, op = s["test"], s["operating_point"]
        side = str(rec.path.with_suffix(".toml"))
        mode = op["mode"]
        if mode not in MODES:
            raise InputError(f"operating_point.mode {mode!r} unknown; choose one of: {', '.join(MODES)}", file=side)
        dummy = s.get("load", {}).get("dummy_inertia")
        return cls(mode=mode, microsteps=int(op["microsteps"]) if mode == "microstep" else 1,
                   peak_current=float(op["peak_current"]), step_rate=float(op["step_rate"]),
                   direction=int(op["direction"]), temperature=float(op["temperature"]),
                   dummy_inertia=None if dummy is None else float(dummy),
                   drive_time=float(test["drive_time_at_first_sample"]), fs=float(test["sampling_rate"]),
                   duration=float(rec.time[-1] - rec.time[0]) + 1.0 / float(test["sampling_rate"]),
                   configuration=str(test["configuration"]),
                   noise_floor_rms=s.get("facility", {}).get("torque_noise_floor"))

    def as_dict(self) -> dict:
        return {"mode": self.mode, "microsteps": self.microsteps, "peak_current": self.peak_current,
                "step_rate": self.step_rate, "direction": self.direction, "temperature": self.temperature,
                "dummy_inertia": self.dummy_inertia, "drive_time_at_first_sample": self.drive_time}


def unit_roles(sc: Scenario) -> dict[str, str]:
    """Role (``sade``, ``motor``, ...) -> scenario unit name, from the roles registry (cosim.model.roles)."""
    from cosim.model.roles import unit_roles as registry_roles

    return registry_roles(sc)


def operating_overrides(op: OperatingPoint, roles: dict[str, str]) -> dict[str, object]:
    """Scenario overrides that put the model at the record's operating point."""
    if "sade" not in roles or "motor" not in roles:
        raise InputError("the scenario needs a Sade and a StepperMotor unit to be set to the record's "
                         "operating point")
    o: dict[str, object] = {
        f"{roles['sade']}.mode": op.mode, f"{roles['sade']}.microsteps": op.microsteps,
        f"{roles['sade']}.peak_current": op.peak_current, f"{roles['sade']}.step_rate": op.step_rate,
        f"{roles['sade']}.direction": op.direction, f"{roles['motor']}.temperature": op.temperature,
    }
    if op.dummy_inertia is not None and "hd" in roles:
        o[f"{roles['hd']}.load_inertia"] = op.dummy_inertia
    return o
