"""Native block loop for the single-rate, zero-order-hold schedules (Jacobi, Gauss-Seidel).

``steploop.c`` runs an algorithm's :class:`~cosim.engine.algorithms.schedule.Schedule`: the same
FMI 2.0 calls as :meth:`ScheduledAlgorithm.do_step` in Python, in the same order with the same
values, plus the NaN/Inf guard,
recording and bond capture, for a block of steps per ctypes call: the Python loop's own cost
(~10 us per flight step: a numpy gather, a ctypes call and a status check per call) drops to
about 1 us (benchmarks/).  Results are bit-identical to the Python loops (tests/test_steploop.py).

The library is compiled with gcc on first use into a per-user cache keyed by the source's
hash; without a compiler the execution keeps its Python loop (``Execution.step_loop`` says which
ran).  ``COSIM_STEP_LOOP=python`` forces the Python loops.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

SOURCE = Path(__file__).with_name("steploop.c")
FAIL_NONE, FAIL_CALL, FAIL_NONFINITE = 0, 1, 2
OP_SET, OP_STEP, OP_GET = 0, 1, 2  # the operations of a schedule (steploop.c, composite_slave.py)
_OP_NAMES = {OP_SET: "set", OP_STEP: "doStep", OP_GET: "get"}

_i64 = ctypes.c_int64
_vp = ctypes.c_void_p


class _UnitT(ctypes.Structure):
    _fields_ = [("component", _vp), ("set_real", _vp), ("do_step", _vp), ("get_real", _vp),
                ("in_vr", _vp), ("n_in", _i64), ("in_vals", _vp), ("out_vr", _vp), ("n_out", _i64),
                ("out_vals", _vp), ("src", _vp), ("factor", _vp), ("offset", _vp), ("final_step", _i64)]


class _PlanT(ctypes.Structure):
    _fields_ = [("n_ops", _i64), ("op_code", _vp), ("op_unit", _vp), ("units", _vp), ("Y", _vp), ("n_y", _i64),
                ("U", _vp), ("rec_idx", _vp), ("n_rec", _i64), ("dec", _i64), ("row_stride", _i64),
                ("bu_idx", _vp), ("n_bu", _i64), ("by_idx", _vp), ("n_by", _i64)]


def cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "sada-cosim"


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _digest_path(lib: Path) -> Path:
    return lib.with_name(lib.name + ".sha256")


def untrusted(lib: Path) -> str:
    """Why the cached library must not be loaded ('' if it may): loading it runs its code.

    It must be a regular file (no symlink) owned by this user in a folder owned by this user,
    neither writable by group or others, and its SHA-256 must be the one written beside it when it
    was built here (a truncated or replaced file fails).  This guards against another user of a
    shared or world-writable cache and against corruption; code running as this user could as well
    edit the package itself (docs/reliability.md)."""
    import stat

    try:
        for p, what in ((lib.parent, "cache folder"), (lib, "library")):
            st = os.lstat(p)
            if stat.S_ISLNK(st.st_mode):
                return f"the {what} {p} is a symbolic link"
            if st.st_uid != os.getuid():
                return f"the {what} {p} belongs to another user (uid {st.st_uid})"
            if st.st_mode & 0o022:
                return f"the {what} {p} is writable by group or others (mode {stat.S_IMODE(st.st_mode):o})"
        expected = _digest_path(lib).read_text().strip()
    except OSError as exc:
        return f"cannot check {lib}: {exc.strerror or exc}"
    if _sha256(lib) != expected:
        return f"{lib} does not match the SHA-256 recorded when it was built"
    return ""


def compile_library() -> tuple[Path | None, str]:
    """Path of the compiled library (built if needed) and '' , or None and the reason."""
    try:
        src = SOURCE.read_bytes()
    except OSError as exc:
        return None, f"cannot read {SOURCE}: {exc}"
    tag = hashlib.sha256(src).hexdigest()[:16]
    lib = cache_dir() / f"steploop-{tag}.so"
    if lib.is_file() or lib.is_symlink():
        why = untrusted(lib)
        if not why:
            return lib, ""
        try:  # not loaded: built again in its place (a file of another user cannot be replaced: Python loop)
            lib.unlink()
        except OSError:
            return None, f"not loaded: {why}"
    gcc = shutil.which("gcc") or shutil.which("cc")
    if gcc is None:
        return None, "no C compiler (gcc or cc) on PATH"
    try:
        lib.parent.mkdir(parents=True, exist_ok=True)
        # compile to a private name, then rename: concurrent DoE workers may build at once
        fd, tmp = tempfile.mkstemp(suffix=".so", dir=lib.parent)
        os.close(fd)
        cmd = [gcc, "-shared", "-fPIC", "-O2", "-ffp-contract=off", "-fno-fast-math", "-o", tmp, str(SOURCE), "-lm"]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            os.unlink(tmp)
            return None, f"{' '.join(cmd)} failed: {' '.join(proc.stderr.split())[:300]}"
        os.chmod(tmp, 0o644)
        digest = tempfile.NamedTemporaryFile("w", dir=lib.parent, delete=False, suffix=".sha256")
        with digest:
            digest.write(_sha256(Path(tmp)) + "\n")
        os.replace(digest.name, _digest_path(lib))
        os.replace(tmp, lib)
    except OSError as exc:
        return None, f"cannot build the native step loop in {lib.parent}: {exc}"
    return lib, ""


def load_library() -> tuple[object | None, str]:
    """``run_block`` as a ctypes function called with the GIL held, or None and the reason."""
    if os.environ.get("COSIM_STEP_LOOP", "").strip().lower() == "python":
        return None, "COSIM_STEP_LOOP=python"
    path, why = compile_library()
    if path is None:
        return None, why
    try:
        dll = ctypes.PyDLL(str(path))  # keeps the GIL: pythonfmu slaves run Python code
    except OSError as exc:
        return None, f"cannot load {path}: {exc}"
    fn = dll.run_block
    fn.restype = _i64
    fn.argtypes = [_vp, _i64, _i64, ctypes.c_double, ctypes.c_double, _vp, _vp, _vp, _vp, _vp]
    return fn, ""


class CallT(ctypes.Structure):
    """One recorded FMI call for :func:`replay` (``call_t`` of steploop.c)."""

    _fields_ = [("kind", _i64), ("fn", _vp), ("component", _vp), ("vr", _vp), ("n", _i64), ("values", _vp),
                ("t", ctypes.c_double), ("h", ctypes.c_double), ("final_step", _i64)]


def replay_function():
    """``replay_calls(calls, n) -> index of the first failed call or -1`` (GIL held), or None."""
    if os.environ.get("COSIM_STEP_LOOP", "").strip().lower() == "python":
        return None
    path, _ = compile_library()
    if path is None:
        return None
    fn = ctypes.PyDLL(str(path)).replay_calls
    fn.restype = _i64
    fn.argtypes = [_vp, _i64]
    return fn


def _ptr(a: np.ndarray | None) -> int | None:
    return None if a is None else a.ctypes.data


class NativeLoop:
    """One master's plan in C structures: ``ops`` is a list of (op code, unit index) for one step
    over ``units`` (each bound with :meth:`Unit.bind`, FMI 2.0)."""

    def __init__(self, fn, units: list, ports: list, ops: list[tuple[int, int]], Y: np.ndarray, U: np.ndarray,
                 rec_idx: np.ndarray, dec: int, row_stride: int, bond_u: np.ndarray | None,
                 bond_y: np.ndarray | None):
        self.fn = fn
        self.units = units
        self.ops = ops
        keep: list = []

        def arr(a, dtype):
            a = np.ascontiguousarray(a, dtype=dtype)
            keep.append(a)
            return a

        self._units = (_UnitT * len(units))()
        for i, (u, port) in enumerate(zip(units, ports, strict=True)):
            raw = u.raw_fmi2()
            s = self._units[i]
            s.component, s.set_real, s.do_step, s.get_real = raw["component"], raw["set"], raw["doStep"], raw["get"]
            s.in_vr, s.n_in, s.in_vals = raw["in_vr"], u.n_in, _ptr(u.in_vals)
            s.out_vr, s.n_out, s.out_vals = raw["out_vr"], u.n_out, _ptr(u.out_vals)
            src, factor, offset = port
            s.src = _ptr(arr(src, np.int64)) if src is not None else None
            s.factor = _ptr(arr(factor, np.float64)) if factor is not None else None
            s.offset = _ptr(arr(offset, np.float64)) if factor is not None else None
            s.final_step = raw["final"]
        p = self._plan = _PlanT()
        codes = arr([c for c, _ in ops], np.int64)
        which = arr([j for _, j in ops], np.int64)
        p.n_ops, p.op_code, p.op_unit = len(ops), _ptr(codes), _ptr(which)
        p.units = ctypes.addressof(self._units)
        p.Y, p.n_y, p.U = _ptr(Y), len(Y), _ptr(U)
        p.rec_idx, p.n_rec, p.dec, p.row_stride = _ptr(arr(rec_idx, np.int64)), len(rec_idx), int(dec), int(row_stride)
        if bond_u is not None:
            p.bu_idx, p.n_bu = _ptr(arr(bond_u, np.int64)), len(bond_u)
            p.by_idx, p.n_by = _ptr(arr(bond_y, np.int64)), len(bond_y)
        self._keep = keep
        self._out = np.zeros(4, dtype=np.int64)
        self._plan_ptr = ctypes.addressof(p)

    def run(self, k0: int, n: int, start: float, h: float, rec_t: np.ndarray, rec_data: np.ndarray,
            bu_rows: np.ndarray | None, by_rows: np.ndarray | None) -> tuple[int, int, int, int, int]:
        """Run up to ``n`` steps from step ``k0``: (steps done, failure kind, op index, FMI status, rows).

        ``rec_t`` / ``rec_data`` are the next free recording slots (C-contiguous views),
        ``bu_rows`` / ``by_rows`` the next free bond-capture rows."""
        done = self.fn(self._plan_ptr, k0, n, start, h, _ptr(rec_t), _ptr(rec_data), _ptr(bu_rows), _ptr(by_rows),
                       self._out.ctypes.data)
        o = self._out
        return int(done), int(o[0]), int(o[1]), int(o[2]), int(o[3])

    def failed_op(self, op: int) -> tuple[object, str]:
        """(unit, call name) of op index ``op``."""
        code, j = self.ops[op]
        return self.units[j], _OP_NAMES[code]
