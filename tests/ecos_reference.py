"""The Ecos engine's fixed-step (Jacobi) sequence, re-enacted with cosim.fmi.unit (test helper).

Ecos 0.7 (ecos/simulation.cpp, algorithm/fixed_step_algorithm.cpp) initialises with N passes of
"set inputs, get outputs, transfer all connections" in initialisation mode, then per step:
every instance sets its inputs, steps and gets its outputs (in parallel); then all connections
transfer once from those outputs; then every instance sets the new inputs and gets its outputs
again.  A feed-through unit's refreshed output therefore reaches its consumers one macro step
later, whereas cosim.engine.master propagates feed-through in topological order at the same point.
docs/interoperability.md explains and bounds the difference; this helper proves the explanation
by reproducing Ecos' numbers exactly.
"""

from __future__ import annotations

import numpy as np

from cosim.model.system import System


def ecos_jacobi(sc, n_steps: int, record: list[str]) -> np.ndarray:
    system = System(sc)
    units = system.units
    exp = sc.experiment
    inputs: dict[str, list] = {n: [] for n in units}
    for c in system.connections:
        inputs[c.dst_unit].append(c)
    try:
        for u in units.values():
            u.instantiate()
        for n, u in units.items():
            u.enter_initialization(exp.start, None)
            for p, v in sc.units[n].parameters.items():
                u.set_value(p, v)
        Y: dict[str, float] = {}
        for n, u in units.items():
            outs = [v.name for v in u.variables.values() if v.causality == "output" and v.type == "Real"]
            u.bind([c.dst_var for c in inputs[n]], outs)

        def gets(u):
            u.pull()
            for i, o in enumerate(u.output_names):
                Y[f"{u.name}.{o}"] = float(u.out_vals[i])

        def transfer():
            for n, u in units.items():
                for i, c in enumerate(inputs[n]):
                    x = Y[f"{c.src_unit}.{c.src_var}"]
                    u.in_vals[i] = x * c.factor + c.offset if (c.factor != 1.0 or c.offset != 0.0) else x

        for _ in range(len(units)):
            for u in units.values():
                u.push()
                gets(u)
            transfer()
        for u in units.values():
            u.exit_initialization()
            gets(u)
        transfer()
        for u in units.values():
            u.push()
            gets(u)
        rows = [[Y[r] for r in record]]
        t = exp.start
        for _k in range(n_steps):
            for u in units.values():
                u.push()
                u.step(t, exp.step)
                gets(u)
            transfer()
            for u in units.values():
                u.push()
                gets(u)
            t += exp.step
            rows.append([Y[r] for r in record])
        return np.asarray(rows)
    finally:
        for u in units.values():
            u.free()
