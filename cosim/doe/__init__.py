"""Designs of experiments: ``cosim doe DOE.toml -o DIR`` (docs/doe.md).

One module per concern:

- :mod:`.spec` -- the DoE file (:class:`Factor`, :class:`DoeSpec`, :func:`load_doe`) and the
  datasheet spreads of the parameters (:func:`datasheet_spreads`);
- :mod:`.design` -- full factorial, Latin hypercube, Monte Carlo;
- :mod:`.plan` -- base scenario + design (:func:`plan_doe`), the tasks, one run (:func:`execute_run`);
- :mod:`.executors`, :mod:`.worker_env` -- the one executor of model runs (local processes with
  crash and timeout handling, or a dask scheduler), also used by the correlation;
- :mod:`.outputs` -- run folders, ``summary.csv``;
- :mod:`.sensitivity`, :mod:`.figures` -- ranking of the parameters, overlays;
- :mod:`.sweep` -- :func:`run_doe` with :class:`DoeOptions`.
"""

from __future__ import annotations

from cosim.doe.design import build_design, full_factorial, lhs_unit, monte_carlo_draws
from cosim.doe.executors import Executor, TaskFailure, make_executor, run_all
from cosim.doe.outputs import read_run, summary_rows, write_run, write_summary
from cosim.doe.plan import DoePlan, execute_run, make_tasks, plan_doe
from cosim.doe.sensitivity import rank, sensitivity
from cosim.doe.spec import DoeSpec, Factor, datasheet_spreads, load_doe
from cosim.doe.sweep import DoeOptions, DoeOutcome, run_doe

__all__ = ["DoeOptions", "DoeOutcome", "DoePlan", "DoeSpec", "Executor", "Factor", "TaskFailure", "build_design",
           "datasheet_spreads", "execute_run", "full_factorial", "lhs_unit", "load_doe", "make_executor",
           "make_tasks", "monte_carlo_draws", "plan_doe", "rank", "read_run", "run_all", "run_doe", "sensitivity",
           "summary_rows", "write_run", "write_summary"]
