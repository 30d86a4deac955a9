"""One executor for model runs: the DoE's runs and the correlation's (docs/doe.md section 3).

:func:`make_executor` gives one of three with the same interface (:class:`Executor`):

- :class:`ProcessExecutor` -- long-lived local worker processes started with ``spawn`` (pythonfmu
  FMUs embed interpreter state: never fork a process that has loaded one).  The parent watches
  every worker's pipe *and its process sentinel*: a worker that dies during a task (segfault in a
  unit's native code, ``os._exit``, out of memory) yields a :class:`TaskFailure` naming the signal
  for exactly that task, the worker is replaced and the other tasks go on; a task longer than the
  timeout (counted from when its worker has received it and imported what it needs, so a fresh
  worker's start-up is not the task's) is killed and failed the same way.  A worker that returns a
  result gets its next task before the parent handles the result, so it never waits for the parent;
- :class:`DaskExecutor` -- a dask.distributed scheduler (``tcp://HOST:PORT``): one task per item,
  files shipped once to every worker; a task that kills its worker is retried by the scheduler and
  ends as a :class:`TaskFailure` when it keeps killing workers (``KilledWorker``);
- :class:`InlineExecutor` -- in the calling process (``workers = 0``: no isolation, for debugging).

A task function is called as ``fn(task, env)`` (:class:`cosim.doe.worker_env.WorkerEnv`) and must be
importable by name in a worker (a module-level function).  Results arrive through
``on_done(index, value)`` as they end, ``value`` being what ``fn`` returned or a
:class:`TaskFailure`.  Runs are deterministic, so every executor gives identical results.

Why our own pool rather than dask's ``LocalCluster`` for local runs: it is measured in
``benchmarks/doe_throughput.py`` (numbers in docs/doe.md section 3).
"""

from __future__ import annotations

import importlib
import itertools
import multiprocessing
import os
import shutil
import signal
import sys
import tempfile
import time
import uuid
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from cosim.doe.worker_env import ExtractionCache, WorkerEnv, ship
from cosim.errors import InputError

TaskFn = Callable[[Any, WorkerEnv], Any]
_STARTED, _DONE = "started", "done"  # tags of a worker's two messages per task
OnDone = Callable[[int, Any], None]

# Modules a run imports lazily: a worker imports them while the parent plans, so its first run
# does not pay for them (scipy.signal alone is about half a second).  Not pythonfmu: the FMUs
# import their own bundled copy from their resources folder.
RUN_MODULES = ("cosim.engine.master", "cosim.analysis.motorization", "cosim.analysis.spectra",
               "cosim.analysis.report", "cosim.analysis.records", "cosim.pipeline", "fmpy.fmi2", "fmpy.fmi3",
               "fmpy.validation", "lxml.etree", "scipy.integrate", "scipy.signal", "xml.dom.minidom")

# One BLAS/OpenMP thread per worker: the pool already fills the cores with processes, and
# OpenBLAS's own threads (one per core each, spinning after every call) made two workers on two
# cores 9 % slower per run than one alone; with one thread each, 3.6 % (benchmarks/doe_throughput.py:
# speed-up 1.57 -> 1.78 on 16 runs of 1.5 s).  A value the user has set is kept.
WORKER_THREAD_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


@dataclass(frozen=True)
class TaskFailure:
    """A task that gave no result: its worker died or was killed at the timeout, or it raised.

    Attributes
    ----------
    message : one line, e.g. ``worker process died (killed by signal SIGSEGV) during the run``.
    kind : ``"crash"`` (worker died), ``"timeout"`` or ``"error"`` (the task function raised).
    """

    message: str
    kind: str = "crash"


class Executor(Protocol):
    """Runs ``fn(task, env)`` for every task; see the module docstring."""

    description: str

    def run(self, fn: TaskFn, tasks: Sequence, on_done: OnDone, *, timeout: float | None = None,
            files: Sequence[Path] = ()) -> None:
        """Run every task, calling ``on_done(index, result or TaskFailure)`` as each ends.

        ``timeout``: seconds after which a task is killed and failed (local processes only);
        ``files``: files the tasks read (FMUs), shipped to workers that may not see them (dask).
        """

    def close(self) -> None:
        """Stop the workers (a busy one is killed) and remove what they left on disk."""


def run_all(executor: Executor, fn: TaskFn, tasks: Sequence, **kw) -> list:
    """``[fn(task) or TaskFailure]`` in the order of ``tasks`` (see :meth:`Executor.run`)."""
    out: list = [None] * len(tasks)

    def done(i: int, value) -> None:
        out[i] = value

    executor.run(fn, tasks, done, **kw)
    return out


def make_executor(workers: int | None = None, scheduler: str | None = None, *, max_tasks: int | None = None,
                  warm: Sequence[str] = RUN_MODULES) -> Executor:
    """The executor for ``workers`` local processes or the dask scheduler at ``scheduler``.

    Parameters
    ----------
    workers : local worker processes (None: the CPU count; 0: run in this process).  Ignored with
        a scheduler.
    scheduler : ``tcp://HOST:PORT`` of a dask.distributed scheduler.
    max_tasks : at most this many workers are started (fewer tasks than workers).
    warm : modules each local worker imports at start-up, while the parent prepares the tasks.
    """
    if scheduler:
        return DaskExecutor(scheduler)
    if workers is None:
        workers = os.cpu_count() or 2
    if workers <= 0:
        return InlineExecutor()
    n = workers if max_tasks is None else max(1, min(workers, max_tasks))
    return ProcessExecutor(n, warm=warm)


def _call(fn: TaskFn, task, env: WorkerEnv):
    """``fn(task, env)``, an exception turned into a :class:`TaskFailure` (kind ``error``)."""
    try:
        return fn(task, env)
    except Exception as exc:
        return TaskFailure(f"{type(exc).__name__}: {' '.join(str(exc).split())}", "error")


class InlineExecutor:
    """Tasks in the calling process, one after the other (no isolation: a crash ends the caller)."""

    description = "in process"

    def __init__(self) -> None:
        self._env = WorkerEnv(Path(tempfile.gettempdir()))

    def run(self, fn: TaskFn, tasks: Sequence, on_done: OnDone, *, timeout: float | None = None,
            files: Sequence[Path] = ()) -> None:
        for i, t in enumerate(tasks):
            on_done(i, _call(fn, t, self._env))

    def close(self) -> None:
        pass


# --------------------------------------------------------------------------------------------
# Local processes
# --------------------------------------------------------------------------------------------
def _worker_main(conn, root: str, warm: Sequence[str]) -> None:
    """Worker process: warm up, then receive ``(fn, task)``, run it, send the result; None ends."""
    try:
        os.setsid()  # own session: a Ctrl-C at the terminal stops the caller, not the run in flight
    except OSError:
        pass
    for name in warm:
        try:
            importlib.import_module(name)
        except Exception:  # an optional module missing here fails the task that needs it, as before
            pass
    env = WorkerEnv(Path(root), ExtractionCache(Path(root)))
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            msg = None
        if msg is None:
            break
        fn, task = msg  # unpickled: the modules of fn are imported by now
        conn.send((_STARTED, None))
        conn.send((_DONE, _call(fn, task, env)))
    # Leave without interpreter finalization: a process that has loaded and freed pythonfmu FMUs
    # sometimes aborts in the C-level teardown after Py_Finalize ("corrupted double-linked list",
    # SIGABRT); every result has been sent, so nothing is lost by skipping it.
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


def _death(exitcode: int | None) -> str:
    if exitcode is not None and exitcode < 0:
        try:
            what = f"killed by signal {signal.Signals(-exitcode).name}"
        except ValueError:
            what = f"killed by signal {-exitcode}"
    else:
        what = f"exited with status {exitcode}"
    return f"worker process died ({what}) during the run"


class _Worker:
    """One spawned worker process and its pipe; ``index`` is the task it runs (None: idle)."""

    def __init__(self, ctx, root: str, warm: Sequence[str]):
        self.conn, child = ctx.Pipe(duplex=True)
        self.proc = ctx.Process(target=_worker_main, args=(child, root, tuple(warm)), daemon=True,
                                name="cosim-worker")
        # a spawned child takes os.environ as it is at start(): set the limits for it only
        added = [k for k in WORKER_THREAD_ENV if k not in os.environ]
        for k in added:
            os.environ[k] = "1"
        try:
            self.proc.start()
        finally:
            for k in added:
                os.environ.pop(k, None)
        child.close()
        self.index: int | None = None
        self.started = 0.0
        self.running = False
        self.used = False  # has received a task (an unused worker may still be importing: killed at once)

    def send(self, fn: TaskFn, index: int, task) -> None:
        self.conn.send((fn, task))
        self.index, self.started, self.used = index, time.monotonic(), True
        self.running = False  # until the worker says it has started the task

    def receive(self) -> tuple[bool, object]:
        """Read what the worker sent: ``(True, result)`` when the task is done, else ``(False, None)``."""
        while self.conn.poll():
            try:
                tag, value = self.conn.recv()
            except (EOFError, OSError):
                return False, None
            if tag == _DONE:
                return True, value
            # the task's clock starts here: a fresh worker's start-up and imports are not the task's
            self.started, self.running = time.monotonic(), True
        return False, None

    def overdue(self, timeout: float | None) -> bool:
        return bool(timeout) and self.running and time.monotonic() - self.started > timeout

    def request_stop(self, kill: bool = False) -> None:
        if kill or not self.used:
            if self.proc.is_alive():
                self.proc.kill()
        else:
            try:
                self.conn.send(None)
            except (OSError, BrokenPipeError):
                pass

    def join(self) -> None:
        self.proc.join(timeout=5)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(timeout=5)
        self.conn.close()

    def stop(self, kill: bool = False) -> None:
        self.request_stop(kill)
        self.join()


class ProcessExecutor:
    """``n`` spawned worker processes, started at once (the caller prepares its tasks meanwhile).

    Parameters
    ----------
    n : worker processes (at least 1).
    warm : modules each worker imports at start-up.
    """

    def __init__(self, n: int, warm: Sequence[str] = RUN_MODULES):
        self.ctx = multiprocessing.get_context("spawn")
        self.warm = tuple(warm)
        self.root: str | None = tempfile.mkdtemp(prefix="cosim_workers_")  # extraction caches
        self.description = f"process pool ({max(1, n)} workers)"
        self.workers: list[_Worker] = []
        try:
            for _ in range(max(1, n)):
                self.workers.append(_Worker(self.ctx, self.root, self.warm))
        except BaseException:
            self.close()
            raise

    def _replace(self, i: int) -> _Worker:
        self.workers[i].stop(kill=True)
        self.workers[i] = _Worker(self.ctx, self.root, self.warm)
        return self.workers[i]

    def _dispatch(self, i: int, fn: TaskFn, pending: deque) -> None:
        if not pending:
            return
        index, task = pending.popleft()
        try:
            self.workers[i].send(fn, index, task)
        except (OSError, BrokenPipeError):  # died while idle: replace, retry the task
            self._replace(i).send(fn, index, task)

    def run(self, fn: TaskFn, tasks: Sequence, on_done: OnDone, *, timeout: float | None = None,
            files: Sequence[Path] = ()) -> None:
        """See :meth:`Executor.run`; ``files`` are seen by local workers as they are."""
        from multiprocessing.connection import wait

        if self.root is None:
            raise RuntimeError("the executor is closed")
        pending = deque(enumerate(tasks))
        if not pending:
            return
        for i in range(len(self.workers)):
            self._dispatch(i, fn, pending)
        while any(w.index is not None for w in self.workers):
            busy = [w for w in self.workers if w.index is not None]
            wait_s = 1.0
            running = [w for w in busy if w.running]
            if timeout and running:
                now = time.monotonic()
                wait_s = min(wait_s, max(0.0, min(w.started + timeout - now for w in running)) + 0.01)
            wait([w.conn for w in busy] + [w.proc.sentinel for w in busy], timeout=wait_s)
            done = []
            for i, w in enumerate(self.workers):
                if w.index is None:
                    continue
                got, result = w.receive()
                if got:
                    index, w.index = w.index, None
                    self._dispatch(i, fn, pending)
                    done.append((index, result))
                    continue
                if not w.proc.is_alive():
                    w.proc.join()
                    index, code = w.index, w.proc.exitcode
                    w.index = None
                    self._replace(i)
                    self._dispatch(i, fn, pending)
                    done.append((index, TaskFailure(_death(code), "crash")))
                elif w.overdue(timeout):
                    index, w.index = w.index, None
                    self._replace(i)
                    self._dispatch(i, fn, pending)
                    done.append((index, TaskFailure(f"timed out after {timeout:g} s (worker killed)", "timeout")))
            for index, result in done:
                on_done(index, result)

    def close(self) -> None:
        workers, self.workers = self.workers, []
        for w in workers:
            w.request_stop(kill=w.index is not None)
        for w in workers:
            w.join()
        if self.root:
            shutil.rmtree(self.root, ignore_errors=True)
            self.root = None


# --------------------------------------------------------------------------------------------
# dask.distributed
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Shipped:
    """The files of a batch, scattered as one object (a bare dict would be scattered item by item)."""

    files: dict


def _dask_call(fn: TaskFn, task, shipped: _Shipped | None, plugin: str):
    """On a dask worker: ``fn(task, env)`` with this worker's environment and the batch's files."""
    from cosim.doe.dask_plugin import worker_env

    return _call(fn, task, worker_env(plugin).with_files(shipped.files if shipped is not None else None))


class DaskExecutor:
    """Tasks on the dask.distributed cluster at ``address`` (``tcp://HOST:PORT``).

    Every task is submitted with ``pure=False`` under a key ``cosim-<id>-<batch>-<index>``; the
    ``files`` of a batch are scattered once to every worker (``broadcast=True``) and a worker uses a
    file's own path when it holds the same bytes there, else a private copy (workers on other
    machines need only the ``cosim`` package).
    """

    def __init__(self, address: str):
        try:
            from distributed import Client
        except ImportError:
            raise InputError("--scheduler needs dask.distributed: pip install 'dask[distributed]'") from None
        try:
            self.client = Client(address, timeout=30)
        except Exception as exc:
            raise InputError(f"--scheduler {address}: cannot connect: {exc}") from None
        self.address = address
        self.description = f"dask {address}"
        self._id = uuid.uuid4().hex[:12]
        self._batches = itertools.count()
        from cosim.doe.dask_plugin import EnvPlugin

        self._plugin = f"cosim-worker-env-{self._id}"
        try:
            self.client.register_plugin(EnvPlugin(self._plugin), name=self._plugin)
        except BaseException:
            self.close()
            raise

    def run(self, fn: TaskFn, tasks: Sequence, on_done: OnDone, *, timeout: float | None = None,
            files: Sequence[Path] = ()) -> None:
        """See :meth:`Executor.run` (``timeout`` is not applied: the scheduler owns the workers)."""
        from distributed import as_completed

        if not tasks:
            return
        batch = next(self._batches)
        shipped = self.client.scatter(_Shipped(ship(list(files))), broadcast=True, hash=False) if files else None
        futures = {}
        for i, t in enumerate(tasks):
            fut = self.client.submit(_dask_call, fn, t, shipped, self._plugin,
                                     key=f"cosim-{self._id}-{batch}-{i:05d}", pure=False)
            futures[fut.key] = (fut, i)
        for fut in as_completed([f for f, _ in futures.values()]):
            index = futures[fut.key][1]
            try:
                res = fut.result()
            except Exception as exc:
                res = TaskFailure(f"dask task failed: {type(exc).__name__}: {exc}", "crash")
            fut.release()
            on_done(index, res)

    def close(self) -> None:
        if self.client is not None:
            try:  # the workers' folders go now, not when the cluster ends
                self.client.unregister_worker_plugin(self._plugin)
            except Exception:  # noqa: S110 (a scheduler already gone: nothing left to clean)
                pass
            self.client.close()
            self.client = None
