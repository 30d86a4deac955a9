"""The composite FMU runs the algorithm's own schedule (cosim/engine/algorithms/schedule.py) with
the multi-rate and extrapolation rules of the execution: the same numbers, to the last bit, as
``cosim run`` for both schedules, with linear extrapolation and a unit at a slower rate."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest
from conftest import load_with_fmus

from cosim.engine.execution import Execution
from cosim.engine.master import run_scenario
from cosim.interop.composite import LOAD_OUTPUTS, export_fmu
from cosim.model.system import System

STOP = 0.05


@pytest.mark.parametrize("algorithm", ["gauss-seidel", "jacobi"])
def test_composite_with_rates_and_extrapolation_is_bit_identical(all_fmus, tmp_path, algorithm):
    from fmpy import simulate_fmu

    sc = load_with_fmus("septa24_flight_microstep.toml", all_fmus,
                        {"experiment.stop": STOP, "experiment.algorithm": algorithm,
                         "experiment.extrapolation": "linear", "experiment.rates": {"solar_array": 2}})
    fmu = export_fmu(sc, tmp_path / "SADA.fmu")
    with zipfile.ZipFile(fmu) as zf:
        cfg = next(json.loads(zf.read(n)) for n in zf.namelist()
                   if n.startswith("resources/sada_composite_") and n.endswith(".json"))
    expected = Execution(System(sc), progress=False).algorithm.schedule.to_config()
    assert cfg["schedule"] == expected and len(expected["step"]) == 3 * len(sc.units)
    ref = run_scenario(sc, record=[f"loads.{c}" for c in LOAD_OUTPUTS], progress=False)
    res = simulate_fmu(str(fmu), stop_time=STOP, step_size=sc.experiment.step, output=list(LOAD_OUTPUTS))
    for c in LOAD_OUTPUTS:
        assert np.array_equal(ref.column(f"loads.{c}"), res[c]), c
    assert np.abs(ref.column("loads.Tz")).max() > 1e-3
