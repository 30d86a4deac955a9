"""Wall time of one master run, shared by the benchmark scripts."""

from __future__ import annotations

import time


def timed_master_run(sc, record: list[str] | None = None, info: dict | None = None) -> float:
    """Seconds spent in ``Master.run`` for scenario ``sc`` (instantiation excluded); ``info``
    receives which step loop ran ("native" or "python")."""
    from cosim.engine.master import Master
    from cosim.model.system import System

    m = Master(System(sc), record=record, progress=False)
    m.start()
    t0 = time.perf_counter()
    res = m.run()
    wall = time.perf_counter() - t0
    assert res.completed, res.error
    if info is not None:
        info["step_loop"] = m.step_loop
    return wall
