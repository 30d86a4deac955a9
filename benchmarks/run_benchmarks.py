#!/usr/bin/env python3
"""Side-by-side performance measurements (run on demand, not in the test suite).

    python benchmarks/run_benchmarks.py [--quick]

Prints a table and writes benchmarks/results.json:

- cost of one macro step of the flight and breadboard scenarios (full master run: recording and
  bond monitor on) next to the *floor*: the run's exact FMI calls (captured, then replayed on the
  same instances from the same start state, with nothing else; the replay must end with
  bit-identical outputs), made from C (the floor of the native loop) and through ctypes (the
  floor of the Python loop); master overhead = (step - floor) / step;
- the per-call cost of each unit's set / doStep / get in the replay (which unit dominates);
- real-time factor of the SEPTA24 64-microstep flight scenario at a 1e-4 s macro step;
- our master against the Ecos engine on the same SSP (when ecospy and cosim.interop.ssp are available);
- DoE throughput on 1 and 2 worker processes (benchmarks/doe_throughput.py), for runs of
  seconds and for short runs.

Runs alternate and the median of several repetitions is reported: these machines are noisy.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from cosim.engine.master import Master  # noqa: E402
from cosim.model.scenario import load_scenario  # noqa: E402
from cosim.model.system import System  # noqa: E402

SCENARIOS = {"flight": ROOT / "scenarios" / "septa24_flight_microstep.toml",
             "breadboard": ROOT / "scenarios" / "breadboard.toml"}


def ensure_fmus() -> None:
    if not all((ROOT / "build" / "fmus" / f"{n}.fmu").is_file() for n in
               ("Sade", "StepperMotor", "HarmonicDrive", "SlipRing", "SolarArray", "InterfaceLoads")):
        subprocess.run([sys.executable, str(ROOT / "build_fmus.py")], check=True)


def master_run(path: Path, stop: float, info: dict | None = None) -> float:
    """Wall time of a full master run (recording and bond monitor on, no progress bar)."""
    from timing import timed_master_run

    return timed_master_run(load_scenario(path, {"experiment.stop": stop}), info=info)


class _Replay:
    """The floor: the exact FMI calls of one master run, replayed with nothing else.

    A master run with logging wrappers on every unit's raw set/doStep/get records each call and
    its input values; the FMU states are then restored to the start and the same calls, with the
    same arguments, are made from a prebuilt list.  The replay must end with outputs bit-identical
    to the run's (checked): then it did exactly the master's FMU work, and step cost - floor is the
    master's own cost (gathering inputs, the NaN/Inf guard, the bond monitor, recording, the loop).
    """

    def __init__(self, path: Path, stop: float):
        from cosim.fmi.unit import raw_function

        sc = load_scenario(path, {"experiment.stop": stop})
        self.master = m = Master(System(sc), progress=False)
        m.start()
        self.steps = int(round(stop / sc.experiment.step))
        self.units = m.order
        self.states = [u.get_state() for u in self.units]
        log: list = []
        saved = {}
        for u in self.units:
            push, step, pull = saved[u.name] = (u._push, u._step, u._pull)

            def rec_push(u=u, push=push):
                log.append((u, "set", u.in_vals[: u.n_in].copy()))
                return push()

            def rec_step(t, h, u=u, step=step):
                log.append((u, "doStep", t, h))
                return step(t, h)

            def rec_pull(u=u, pull=pull):
                log.append((u, "get"))
                return pull()

            u._push, u._step, u._pull = rec_push, rec_step, rec_pull
        free, m.free = m.free, lambda: None  # keep the instances for the replay
        # the wrappers see the calls of the Python loop; the native loop makes the same calls
        # (tests/test_steploop.py: bit-identical results)
        import os

        before = os.environ.get("COSIM_STEP_LOOP")
        os.environ["COSIM_STEP_LOOP"] = "python"
        try:
            res = m.run()
        finally:
            m.free = free
            if before is None:
                del os.environ["COSIM_STEP_LOOP"]
            else:
                os.environ["COSIM_STEP_LOOP"] = before
        if not log:
            raise RuntimeError("the capture run made no FMI call")
        assert res.completed, res.error
        for u in self.units:
            u._push, u._step, u._pull = saved[u.name]
        self.y_run = m.Y.copy()
        vp, sz, dbl = ctypes.c_void_p, ctypes.c_size_t, ctypes.c_double
        fn = {}
        for u in self.units:
            if u.fmi_version.startswith("3"):
                raise RuntimeError(f"replay floor: unit {u.name} is FMI 3 (only FMI 2 is replayed)")
            dll, c = u._fmu.dll, vp(u._fmu.component)
            keep = u.python_slave
            fn[u.name] = (c, raw_function(dll.fmi2SetReal, keep), raw_function(dll.fmi2DoStep, keep),
                          raw_function(dll.fmi2GetReal, keep),
                          ctypes.c_int(0))  # the states are restored: earlier states may be set
        self.keep = []  # the recorded input arrays the set calls point at
        self.calls = []
        for entry in log:
            u, kind = entry[0], entry[1]
            c, set_f, step_f, get_f, fin = fn[u.name]
            if kind == "set":
                vals = entry[2]
                self.keep.append(vals)
                self.calls.append((u.name, kind, set_f, (c, vp(ctypes.addressof(u._in_vr)), sz(u.n_in),
                                                         vp(vals.ctypes.data))))
            elif kind == "doStep":
                self.calls.append((u.name, kind, step_f, (c, dbl(entry[2]), dbl(entry[3]), fin)))
            else:
                self.calls.append((u.name, kind, get_f, (c, vp(ctypes.addressof(u._out_vr)), sz(u.n_out),
                                                         vp(u.out_vals.ctypes.data))))

        # the same calls as C structures, for the C replay (no ctypes call per FMI call)
        from cosim.engine import steploop

        self.c_replay = steploop.replay_function()
        self.c_calls = (steploop.CallT * len(log))()
        raw = {u.name: u.raw_fmi2() for u in self.units}
        kinds = {"set": steploop.OP_SET, "doStep": steploop.OP_STEP, "get": steploop.OP_GET}
        vals_of_set = iter(self.keep)
        for c, entry in zip(self.c_calls, log, strict=True):
            u, kind = entry[0], entry[1]
            r = raw[u.name]
            c.kind, c.component = kinds[kind], r["component"]
            c.fn = r[kind]
            if kind == "set":
                c.vr, c.n, c.values = r["in_vr"], u.n_in, next(vals_of_set).ctypes.data
            elif kind == "get":
                c.vr, c.n, c.values = r["out_vr"], u.n_out, u.out_vals.ctypes.data
            else:
                c.t, c.h, c.final_step = entry[2], entry[3], 0

    def c_floor_us(self) -> float | None:
        """Wall time per macro step of the replay made from C (None: no compiler)."""
        if self.c_replay is None:
            return None
        self._restore()
        t0 = time.perf_counter()
        failed = self.c_replay(ctypes.addressof(self.c_calls), len(self.c_calls))
        wall = time.perf_counter() - t0
        if failed >= 0 or not np.array_equal(self.master.Y, self.y_run):
            raise RuntimeError("the C replay did not reproduce the run's outputs: the floor is not the same work")
        return wall / self.steps * 1e6

    def _restore(self) -> None:
        for u, st in zip(self.units, self.states, strict=True):
            u.set_state(st)

    def floor_us(self) -> float:
        """Wall time per macro step of the bare replay."""
        self._restore()
        calls = [(f, a) for _, _, f, a in self.calls]
        t0 = time.perf_counter()
        for f, a in calls:
            f(*a)
        wall = time.perf_counter() - t0
        if not np.array_equal(self.master.Y, self.y_run):
            raise RuntimeError("the replay did not reproduce the run's outputs: the floor is not the same work")
        return wall / self.steps * 1e6

    def per_unit_us(self) -> dict:
        """Replay with a timer around each call: {unit: {set, doStep, get}} in us per macro step."""
        self._restore()
        acc = {u.name: {"set": 0.0, "doStep": 0.0, "get": 0.0} for u in self.units}
        pc = time.perf_counter
        for name, kind, f, a in self.calls:
            t0 = pc()
            f(*a)
            acc[name][kind] += pc() - t0
        return {n: {k: v / self.steps * 1e6 for k, v in d.items()} for n, d in acc.items()}

    def free(self) -> None:
        for u, st in zip(self.units, self.states, strict=True):
            u.free_state(st)
        self.master.free()


def ecos_ratio(stop: float, reps: int) -> dict | None:
    try:
        import ecospy  # noqa: F401

        from cosim.interop import ssp  # noqa: F401
    except Exception as exc:  # optional: the interoperability layer provides both
        return {"available": False, "reason": f"{type(exc).__name__}: {exc}"}
    from ecos_side_by_side import compare

    return compare(stop, reps)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions and shorter runs")
    args = ap.parse_args()
    ensure_fmus()
    reps = 3 if args.quick else 5
    stop = 1.0 if args.quick else 3.0
    out: dict = {"machine": {"python": sys.version.split()[0], "platform": platform.platform(),
                             "processor": platform.processor() or platform.machine(),
                             "load_average_1min": _load()}}
    replays = {k: _Replay(p, stop) for k, p in SCENARIOS.items()}
    walls: dict[str, list[float]] = {k: [] for k in SCENARIOS}
    floors: dict[str, list[float]] = {k: [] for k in SCENARIOS}
    c_floors: dict[str, list[float]] = {k: [] for k in SCENARIOS}
    loops: dict[str, str] = {}
    for _ in range(reps):  # alternate master runs and floor replays, median of the repetitions
        for k, p in SCENARIOS.items():
            info: dict = {}
            walls[k].append(master_run(p, stop, info))
            loops[k] = info["step_loop"]
            floors[k].append(replays[k].floor_us())
            cf = replays[k].c_floor_us()
            if cf is not None:
                c_floors[k].append(cf)
    rows = []
    for k in SCENARIOS:
        wall = statistics.median(walls[k])
        steps = replays[k].steps
        step_us = wall / steps * 1e6
        floor_ct = statistics.median(floors[k])
        floor_c = statistics.median(c_floors[k]) if c_floors[k] else None
        # the floor the master is held to: the calls made from C when the master's loop is C
        floor = floor_c if floor_c is not None and loops[k] == "native" else floor_ct
        overhead = step_us - floor
        per_unit = replays[k].per_unit_us()
        replays[k].free()
        out[k] = {"wall_s": wall, "simulated_s": stop, "real_time_factor": stop / wall, "step_us": step_us,
                  "step_loop": loops[k], "floor_us": floor, "floor_c_replay_us": floor_c,
                  "floor_ctypes_replay_us": floor_ct, "master_overhead_us": overhead,
                  "master_overhead_fraction": overhead / step_us, "walls_s": walls[k], "floors_ctypes_us": floors[k],
                  "floors_c_us": c_floors[k], "per_unit_us": per_unit}
        rows.append((k, step_us, floor_c, floor_ct, overhead / step_us, stop / wall, loops[k]))
    out["ecos"] = ecos_ratio(stop, reps)
    from doe_throughput import doe_throughput

    # a sweep of many runs of seconds (engineers sweep hundreds), and the short runs where the
    # sweep's start-up (pool, imports: ~0.9 s) weighs most
    out["doe"] = doe_throughput(1.5, 48, reps=1 if args.quick else 3)
    out["doe_short_runs"] = doe_throughput(0.5, 8, reps=1 if args.quick else 3)
    out["machine"]["load_average_1min_end"] = _load()
    print(f"{'scenario':<12}{'loop':>8}{'step [us]':>11}{'floor C':>10}{'floor ctypes':>14}{'overhead':>10}"
          f"{'x real time':>13}")
    for k, s_, fc, fl, ov, rtf, loop in rows:
        fcs = f"{fc:>10.1f}" if fc is not None else f"{'-':>10}"
        print(f"{k:<12}{loop:>8}{s_:>11.1f}{fcs}{fl:>14.1f}{100 * ov:>9.1f}%{rtf:>13.2f}")
    print("floor C / floor ctypes: the run's exact FMI calls replayed from C / through ctypes, nothing else; "
          "overhead = (step - floor) / step against the floor of the loop that ran")
    print("\nper-unit cost in the flight scenario [us per macro step, replayed calls]: set / doStep / get")
    for n, d in out["flight"]["per_unit_us"].items():
        print(f"  {n:<14}{d['set']:>7.1f}{d['doStep']:>8.1f}{d['get']:>7.1f}")
    for key in ("ecos", "doe", "doe_short_runs"):
        print(f"\n{key}: {json.dumps(out[key])}")
    (ROOT / "benchmarks" / "results.json").write_text(json.dumps(out, indent=2))
    print(f"\nwritten {ROOT / 'benchmarks' / 'results.json'}")
    return 0


def _load() -> float | None:
    try:
        import os

        return os.getloadavg()[0]
    except (AttributeError, OSError):
        return None


if __name__ == "__main__":
    sys.exit(main())
