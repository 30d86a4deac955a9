"""The dask worker plugin of :class:`cosim.doe.executors.DaskExecutor` (imported only with a scheduler).

A module of its own so that the executors import without dask.distributed, and the plugin class
is importable by name on the workers (dask pickles it by reference).
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

from distributed.diagnostics.plugin import WorkerPlugin

from cosim.doe.worker_env import ExtractionCache, WorkerEnv


class EnvPlugin(WorkerPlugin):
    """One :class:`WorkerEnv` per dask worker (its FMU extraction cache), removed at teardown.

    ``name``: one per executor, so that two sweeps on one cluster do not replace each other's."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.env: WorkerEnv | None = None

    def setup(self, worker) -> None:
        root = Path(tempfile.mkdtemp(prefix="cosim_dask_"))
        self.env = WorkerEnv(root, ExtractionCache(root))

    def teardown(self, worker) -> None:
        if self.env is not None:
            shutil.rmtree(self.env.root, ignore_errors=True)
            self.env = None


def worker_env(name: str) -> WorkerEnv:
    """This dask worker's environment of plugin ``name`` (a bare one if the plugin is not there)."""
    from distributed import get_worker

    plugin = get_worker().plugins.get(name)
    if plugin is None or plugin.env is None:
        return WorkerEnv(Path(tempfile.gettempdir()))
    return plugin.env
