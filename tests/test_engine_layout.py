"""The engine's seams (issue 17): the algorithm registry, schedules that the Python loop, the C
loop and the composite FMU share, and the observer callbacks of the execution."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT, load_with_fmus

from cosim.engine import steploop
from cosim.engine.algorithms import algorithm_class, available
from cosim.engine.algorithms.gauss_seidel import GaussSeidel, _is_backward
from cosim.engine.algorithms.jacobi import Jacobi
from cosim.engine.algorithms.schedule import Schedule
from cosim.engine.execution import Execution
from cosim.engine.observers.bond_monitor import _position_variable
from cosim.model.ports import Bond, Direction
from cosim.model.scenario import ALGORITHMS
from cosim.model.system import System

ENGINE = ROOT / "cosim" / "engine"
S, T, G = steploop.OP_SET, steploop.OP_STEP, steploop.OP_GET


def test_every_scenario_algorithm_has_one_module_and_nothing_else_tests_its_name():
    assert set(available()) == set(ALGORITHMS)
    for name in ALGORITHMS:
        assert algorithm_class(name).name == name
    with pytest.raises(ValueError, match="unknown algorithm"):
        algorithm_class("newton")
    # no branch on an algorithm's name anywhere in the engine: the registry picks the class
    for path in ENGINE.rglob("*.py"):
        text = path.read_text()
        assert not re.search(r"algorithm\s*(==|!=|in)\s*[\"'(]", text), path
        assert len(text.splitlines()) <= 600, path


def test_jacobi_and_gauss_seidel_are_schedules_of_set_step_get():
    assert Jacobi.step_ops(3) == [(S, 0), (T, 0), (S, 1), (T, 1), (S, 2), (T, 2), (G, 0), (G, 1), (G, 2)]
    assert GaussSeidel.step_ops(2) == [(S, 0), (T, 0), (G, 0), (S, 1), (T, 1), (G, 1)]
    sched = Schedule(("a", "b"), tuple(GaussSeidel.step_ops(2)), (1,))
    assert sched.ops() == [(S, 0), (T, 0), (G, 0), (S, 1), (T, 1), (G, 1), (S, 1), (G, 1)]
    assert sched.to_config() == {"units": ["a", "b"], "step": [[S, 0], [T, 0], [G, 0], [S, 1], [T, 1], [G, 1]],
                                 "refresh": [1]}


def test_the_composite_slave_runs_the_same_operation_codes_and_imports_no_cosim():
    src = (ROOT / "cosim" / "interop" / "composite_slave.py").read_text()
    tree = ast.parse(src)
    codes = next(n for n in tree.body if isinstance(n, ast.Assign) and isinstance(n.targets[0], ast.Tuple)
                 and [e.id for e in n.targets[0].elts] == ["OP_SET", "OP_STEP", "OP_GET"])
    assert [c.value for c in codes.value.elts] == [S, T, G]
    imported = [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names] + \
               [n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    assert not [m for m in imported if m and m.startswith("cosim")]


def test_the_engine_reads_declared_ports_not_names():
    # the bond's declared position port and the connection's declared direction (cosim.model.ports)
    shaft = Bond("b", "mechanical", "hd", "ring", "shaft_out_w", "shaft_in_w", "shaft_in_tau", "shaft_out_tau",
                 position="shaft_out_phi")
    foreign = Bond("f", "mechanical", "hd", "ring", "shaft_out_w", "speed_in", "reaction_torque", "shaft_out_tau",
                   position="angle_deg_out")  # any name: the port map says which variable is the angle
    no_angle = Bond("n", "mechanical", "hd", "ring", "shaft_out_w", "shaft_in_w", "shaft_in_tau", "shaft_out_tau")
    coils = Bond("c", "electrical", "sade", "motor", "coil1_v", "coil1_v", "coil1_i", "coil1_i")
    assert _position_variable(shaft) == "hd.shaft_out_phi"
    assert _position_variable(foreign) == "hd.angle_deg_out"
    assert _position_variable(no_angle) is None and _position_variable(coils) is None

    class C:
        def __init__(self, direction):
            self.direction = direction

    assert _is_backward(C(Direction.BACKWARD)) and not _is_backward(C(Direction.FORWARD))
    # no name-suffix rule is left in the engine
    for path in ENGINE.rglob("*.py"):
        text = path.read_text()
        assert not re.findall(r"endswith\(\"_(tau|phi|w|v|i)\"\)|_phi\"", text), path


class _Watch:
    """An observer that keeps what it is told."""

    def __init__(self, execution):
        self.ex = execution
        self.events: list = []

    def simulation_initialized(self, t0):
        self.events.append(("init", t0))

    def step_complete(self, k, t, h):
        self.events.append((k, t, h, float(self.ex.Y.sum())))

    def simulation_finished(self):
        self.events.append(("end",))


@pytest.mark.parametrize("algorithm", ["gauss-seidel", "ecco"])
def test_an_added_observer_sees_every_step_and_changes_no_result(all_fmus, algorithm):
    sc = load_with_fmus("breadboard.toml", all_fmus, {"experiment.stop": 0.01, "experiment.algorithm": algorithm})
    plain = Execution(System(sc), progress=False)
    ref = plain.run()
    ex = Execution(System(sc), progress=False)
    watch = _Watch(ex)
    ex.add_observer(watch)
    res = ex.run()
    assert res.completed and ex.step_loop == "python"
    assert np.array_equal(res.data, ref.data) and np.array_equal(res.time, ref.time)
    steps = watch.events[1:-1]
    assert watch.events[0] == ("init", sc.experiment.start) and watch.events[-1] == ("end",)
    assert [e[0] for e in steps] == list(range(1, res.steps + 1))
    assert steps[-1][1] == pytest.approx(sc.experiment.stop, abs=1e-12)
    if algorithm == "ecco":  # a variable step records every step
        assert [e[1] for e in steps] == list(res.time[1:])


def test_the_execution_module_loop_is_a_few_lines():
    tree = ast.parse((ENGINE / "execution.py").read_text())
    cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "Execution")
    loop = next(n for n in cls.body if isinstance(n, ast.FunctionDef) and n.name == "_run_python")
    assert loop.end_lineno - loop.lineno < 30
    assert Path(ENGINE / "master.py").read_text().count("\n") < 20  # the public names only
