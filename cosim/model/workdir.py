"""Temporary folders a loaded scenario owns (an SSP archive's extraction), removed on every exit path.

An SSP scenario's FMUs and parameter files live in the archive's extraction folder, so that folder
must live as long as the scenario (and every copy of it) is used, and go when it is done:

- :meth:`Scenario.close` (``with load_ssp(...) as sc:``) removes it; ``cosim`` calls it in a
  ``finally``, which also runs after Ctrl-C and SIGTERM (``cosim.cli`` turns SIGTERM into an
  exception) and before ``os._exit`` (which skips ``atexit``);
- else a :func:`weakref.finalize` removes it when the last scenario holding it is collected, or at
  a normal interpreter exit;
- only the process that made it removes it (a copy unpickled in a worker process never does).
"""

from __future__ import annotations

import os
import shutil
import weakref
from pathlib import Path


def _remove(paths: list[Path], pid: int) -> None:
    if os.getpid() != pid:
        return
    for p in paths:
        shutil.rmtree(p, ignore_errors=True)
    paths.clear()


class TemporaryFolders:
    """Folders removed together, once; shared (not copied) by ``copy.deepcopy`` of a scenario."""

    def __init__(self) -> None:
        self.paths: list[Path] = []
        self._pid = os.getpid()
        self._finalizer = weakref.finalize(self, _remove, self.paths, self._pid)

    def add(self, path: Path) -> None:
        self.paths.append(Path(path))

    def cleanup(self) -> None:
        """Remove every folder now (idempotent)."""
        self._finalizer()

    def __deepcopy__(self, memo: dict) -> TemporaryFolders:
        return self  # a copied scenario uses the same extraction: it must keep it alive, not remove it

    def __reduce__(self):
        return (_Foreign, (list(self.paths),))


class _Foreign(TemporaryFolders):
    """A :class:`TemporaryFolders` unpickled in another process: it knows the paths, removes nothing."""

    def __init__(self, paths: list[Path] | None = None) -> None:
        self.paths = list(paths or [])
        self._pid = -1
        self._finalizer = weakref.finalize(self, _remove, self.paths, -1)
