"""Our master against the Ecos engine (ecospy) on the same SSP, same FMUs, same step.

Both run the exported SSP of a scenario with the Jacobi algorithm (Ecos's) at H = 1e-4 s,
without recording beyond what each keeps by default; runs alternate (ours, Ecos, ours, ...)
and the median wall time of each is compared.  Used by benchmarks/run_benchmarks.py.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _ours(ssp: Path, stop: float) -> float:
    from timing import timed_master_run

    from cosim.interop.ssp import load_ssp

    return timed_master_run(load_ssp(ssp, {"experiment.stop": stop, "experiment.algorithm": "jacobi"}),
                            record=["loads.Tz"])


def _ecos(ssp: Path, stop: float, h: float) -> float:
    from ecospy import EcosSimulation

    from cosim.interop.ssp import PARAMETER_SET

    sim = EcosSimulation(ssp_path=str(ssp), step_size=h)
    try:
        sim.init(parameter_set=PARAMETER_SET)
        t0 = time.perf_counter()
        reached = sim.step(int(round(stop / h)))
        wall = time.perf_counter() - t0
        if not reached >= stop * (1.0 - 1e-9):  # a run that stopped early is not a time to compare
            raise RuntimeError(f"Ecos stopped at t = {reached} s of {stop} s ({ssp.name})")
        sim.terminate()
    finally:
        sim.free()
    return wall


def compare(stop: float, reps: int, scenarios=("breadboard.toml", "septa24_flight_microstep.toml")) -> dict:
    from cosim.interop.ssp_export import export_ssp
    from cosim.model.scenario import load_scenario

    out: dict = {"available": True, "step_s": 1e-4, "simulated_s": stop}
    with tempfile.TemporaryDirectory() as tmp:
        for name in scenarios:
            sc = load_scenario(ROOT / "scenarios" / name, {"experiment.stop": stop, "experiment.algorithm": "jacobi"})
            ssp = export_ssp(sc, Path(tmp) / f"{Path(name).stem}.ssp")
            ours, theirs = [], []
            for _ in range(reps):
                ours.append(_ours(ssp, stop))
                theirs.append(_ecos(ssp, stop, sc.experiment.step))
            o, e = statistics.median(ours), statistics.median(theirs)
            out[Path(name).stem] = {"ours_s": o, "ecos_s": e, "ratio_ours_over_ecos": o / e}
    return out
