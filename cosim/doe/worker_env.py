"""What a worker process keeps between its tasks: the FMU extraction cache and the files tasks ship.

A task function of :mod:`cosim.doe.executors` is called as ``fn(task, env)`` with a
:class:`WorkerEnv`.  The environment is made once per worker process (local pool) or once per
dask worker (a worker plugin), never stored in a module global: a task that wants it gets it as an
argument, and hands ``env.extract`` to the units it builds (:class:`cosim.fmi.unit.Unit` takes the
extraction as an argument) instead of replacing :func:`cosim.fmi.archive.safe_extract`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

from cosim.errors import InputError
from cosim.fmi.archive import safe_extract


class ExtractionCache:
    """Every FMU archive checked and extracted once per worker (keyed by the SHA-256 of its bytes);
    each call gives a fresh private copy of that extraction.

    A run still gets its own folder (new path: the FMU's shared library is loaded afresh, and what an
    FMU writes into its folder is gone after the run, as with :func:`safe_extract`); only the zip
    checks and the decompression are done once.  The pristine extraction is made from the very
    bytes that were hashed.  Everything lives under ``root``, which the owner of the pool removes
    (also what a crashed worker leaves behind).

    Parameters
    ----------
    root : folder of the cache; a sub-folder ``w<pid>`` is this process's.
    extract : the checked extraction, ``Path -> folder`` (:func:`cosim.fmi.archive.safe_extract`).
    """

    def __init__(self, root: Path, extract: Callable[[Path], Path] = safe_extract):
        self.root = Path(root) / f"w{os.getpid()}"
        self.root.mkdir(parents=True, exist_ok=True)
        self._extract = extract
        self._pristine: dict[str, Path] = {}

    def __call__(self, fmu: Path) -> Path:
        fmu = Path(fmu)
        try:
            data = fmu.read_bytes()
        except OSError:
            return self._extract(fmu)  # names the problem as safe_extract does
        sha = hashlib.sha256(data).hexdigest()
        src = self._pristine.get(sha)
        if src is None or not src.is_dir():
            copy_path = self.root / f"{sha[:32]}.fmu"
            copy_path.write_bytes(data)
            try:
                tmp = self._extract(copy_path)
            except InputError:  # report it against the scenario's file, not the private copy
                return self._extract(fmu)
            finally:
                copy_path.unlink(missing_ok=True)
            src = self.root / sha[:32]
            shutil.rmtree(src, ignore_errors=True)
            shutil.move(tmp, src)
            self._pristine[sha] = src
        target = Path(tempfile.mkdtemp(prefix="cosim_fmu_", dir=self.root))
        try:
            shutil.copytree(src, target, symlinks=False, dirs_exist_ok=True)
        except BaseException:
            shutil.rmtree(target, ignore_errors=True)
            raise
        return target


@dataclasses.dataclass
class WorkerEnv:
    """One worker's environment, handed to every task function as its second argument.

    Attributes
    ----------
    root : private folder of this worker (shipped files are written there).
    extract : FMU extraction for the units a task builds (an :class:`ExtractionCache` in a pool worker,
        :func:`safe_extract` in the calling process).
    files : ``{path: (sha256, bytes)}`` shipped with the tasks of the current batch (dask), else empty.
    """

    root: Path
    extract: Callable[[Path], Path] = safe_extract
    files: dict[str, tuple[str, bytes]] = dataclasses.field(default_factory=dict)
    copies: dict[str, Path] = dataclasses.field(default_factory=dict)  # sha -> file written under root

    def with_files(self, files: dict[str, tuple[str, bytes]] | None) -> WorkerEnv:
        """The same environment (same cache and copies) for a batch that ships ``files``."""
        return dataclasses.replace(self, files=files or {})

    def local(self, path: str | Path) -> Path:
        """``path`` if the file there has the shipped bytes (or nothing was shipped for it), else a
        private copy of the shipped bytes with the same file name (a worker on another machine)."""
        path = Path(path)
        shipped = self.files.get(str(path))
        if shipped is None:
            return path
        sha, data = shipped
        try:
            if hashlib.sha256(path.read_bytes()).hexdigest() == sha:
                return path
        except OSError:
            pass
        copy = self.copies.get(sha)
        if copy is None or not copy.is_file():
            d = Path(tempfile.mkdtemp(prefix="shipped_", dir=self.root))
            copy = d / path.name
            copy.write_bytes(data)
            self.copies[sha] = copy
        return copy


def ship(paths: list[Path]) -> dict[str, tuple[str, bytes]]:
    """``{path: (sha256, bytes)}`` of files a batch of tasks needs on workers that may not see them."""
    out = {}
    for p in paths:
        data = Path(p).read_bytes()
        out[str(p)] = (hashlib.sha256(data).hexdigest(), data)
    return out
