"""An output folder that is complete or marked incomplete, never mixed: staging, lock, rename.

A run writes into a staging folder ``NAME.running-PID`` beside its output folder ``NAME``, which
holds a file ``INCOMPLETE`` for as long as the run writes.  When the run is complete, the staging
folder replaces ``NAME`` (two renames: the old folder aside, the new one in place, the old one
removed), so a reader never sees a folder that mixes two runs or a results file cut short.  A run
that stopped early (Ctrl-C, SIGTERM, a unit failure) keeps its partial results, marked by
``results.meta.json`` ``completed: false``; it replaces a previous *complete* run only when asked
(``replace_complete``), else it goes to ``NAME.incomplete`` and says so.  A process killed with
SIGKILL leaves only its staging folder with its ``INCOMPLETE`` marker, never a folder that looks
complete.

A lock per output folder (``fcntl.flock`` on ``.NAME.lock`` beside it) refuses a second writer
with an :class:`InputError` (exit 2) instead of letting two runs interleave their files.  The
output path is checked before the run starts: not empty, not a symbolic link, not a file, in a
folder this process can write, and, when it exists, empty or an output of ours (``.cosim-output``):
a folder with the user's own files is never replaced.

POSIX only (``fcntl``), as the rest of the platform.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import time
from pathlib import Path

from cosim.errors import InputError

MARKER = "INCOMPLETE"
OWNER = ".cosim-output"  # in every output folder we write: a folder without it is not ours to replace
# what outputs written before the OWNER mark existed hold
LEGACY_OUTPUTS = ("results.meta.json", "report.json", "correlation_report.json", "analysis.json")


def replaceable(folder: Path) -> bool:
    """Whether the existing ``folder`` may be replaced as a whole: empty, or an output of ours."""
    try:
        names = {p.name for p in folder.iterdir()}
    except OSError:
        return False
    return not names or OWNER in names or MARKER in names or any(n in names for n in LEGACY_OUTPUTS)


def _complete_run(folder: Path) -> bool:
    """Whether ``folder`` holds the results of a run that completed."""
    meta = folder / "results.meta.json"
    if not meta.is_file() or (folder / MARKER).exists():
        return False
    try:
        return bool(json.loads(meta.read_text()).get("completed", False))
    except (OSError, ValueError):
        return False


class OutputFolder:
    """Staged, locked output folder of one run (a context manager).

    Parameters
    ----------
    path : the output folder the user asked for (``-o``).
    replace_complete : let an incomplete run replace a complete one (else it goes to
        ``NAME.incomplete``).

    Use::

        with OutputFolder(out) as staged:
            write everything into staged.path
            staged.commit(completed=True)          # or completed=False, reason="interrupted"
        staged.final                               # where the results are now
    """

    def __init__(self, path: str | Path, replace_complete: bool = False):
        if path is None or str(path).strip() == "":
            raise InputError("the output folder is empty (-o \"\"): name a folder")
        self.target = Path(os.path.abspath(path))  # "a/./b/.." -> "a": the folder that will be replaced
        if Path.cwd().is_relative_to(self.target) or self.target.parent == self.target:
            raise InputError("the output folder is the current folder or one of its parents: name a folder "
                             "of its own (it is replaced as a whole)", file=str(path))
        if self.target.is_symlink():
            raise InputError("the output folder is a symbolic link: refused (its target would be overwritten)",
                             file=str(self.target))
        if self.target.exists() and not self.target.is_dir():
            raise InputError("the output path exists and is not a folder", file=str(self.target))
        if self.target.is_dir() and not replaceable(self.target):
            raise InputError("the output folder holds files that no cosim run wrote; it would be replaced as a "
                             "whole: name a new or empty folder", file=str(self.target))
        self.parent = self.target.parent
        try:
            self.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"cannot create the folder of the output: {exc.strerror}", file=str(self.parent)) from None
        if not os.access(self.parent, os.W_OK | os.X_OK):
            raise InputError("the folder of the output is not writable", file=str(self.parent))
        self.replace_complete = replace_complete
        self.name = self.target.name
        self.path = self.parent / f"{self.name}.running-{os.getpid()}"
        self.final: Path | None = None
        self._lock_fd: int | None = None
        self._lock_path = self.parent / f".{self.name}.lock"

    # -- lock ----------------------------------------------------------------------------------
    def _acquire(self) -> None:
        while True:
            fd = os.open(self._lock_path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise InputError("another run is writing this output folder: refused (wait for it or choose "
                                 "another -o)", file=str(self.target)) from None
            # the holder before us may have unlinked the lock file after we opened it: then our lock is on
            # a file nobody else sees; take the lock again on the file that is there now
            try:
                same = os.stat(self._lock_path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                self._lock_fd = fd
                return
            os.close(fd)

    def _release(self) -> None:
        if self._lock_fd is not None:
            try:
                os.unlink(self._lock_path)
            except FileNotFoundError:
                pass
            os.close(self._lock_fd)
            self._lock_fd = None

    # -- staging ---------------------------------------------------------------------------------
    def __enter__(self) -> OutputFolder:
        self._acquire()
        try:
            if self.path.exists():
                shutil.rmtree(self.path)
            self.path.mkdir()
            (self.path / MARKER).write_text(f"run in progress: pid {os.getpid()}, started {time.ctime()}\n")
            (self.path / OWNER).write_text("written by cosim: this folder is replaced as a whole by the next run\n")
        except OSError as exc:
            self._release()
            raise InputError(f"cannot write into the folder of the output: {exc.strerror}",
                             file=str(self.parent)) from None
        return self

    def commit(self, completed: bool, reason: str | None = None) -> Path:
        """Put the staged results in place; return where they are (``final``)."""
        if completed:
            (self.path / MARKER).unlink(missing_ok=True)
            dest = self.target
        else:
            (self.path / MARKER).write_text(f"{reason or 'the run stopped early (reason unknown)'}\n")
            keep = _complete_run(self.target) and not self.replace_complete
            dest = self.parent / f"{self.name}.incomplete" if keep else self.target
        self._replace(dest)
        self.final = dest
        return dest

    def _replace(self, dest: Path) -> None:
        if dest.is_symlink() or (dest.exists() and not dest.is_dir()):
            dest.unlink()
        old = None
        if dest.exists():
            old = self.parent / f"{dest.name}.old-{os.getpid()}"
            os.rename(dest, old)
        os.rename(self.path, dest)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if self.final is None and self.path.exists() and {p.name for p in self.path.iterdir()} <= {MARKER, OWNER}:
                shutil.rmtree(self.path, ignore_errors=True)  # nothing was written: nothing to keep
            elif self.final is None and self.path.exists():
                # an error while writing: keep what was written, marked, where it cannot pass for a result
                (self.path / MARKER).write_text(f"writing the results failed: {exc_type.__name__ if exc_type else '?'}"
                                                f": {exc}\n")
                self._replace(self.parent / f"{self.name}.incomplete")
                self.final = self.parent / f"{self.name}.incomplete"
        finally:
            self._release()
