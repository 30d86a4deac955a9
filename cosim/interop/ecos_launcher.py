"""Launcher of the Ecos engine's command-line simulator for our SSPs and FMUs.

    python -m cosim.interop.ecos_launcher simulate --path SYSTEM.ssp --stepSize 1e-4 --stopTime 1 \\
        --parameterSet scenario
    cosim-ecos simulate ...            (the same, as a console script)

Everything after the program name goes to ``ecos`` unchanged.  The launcher

- finds the ``ecos`` binary inside the installed ``ecospy`` wheel; the wheel installs it without
  the execute bit, so a copy with it is kept in ``$XDG_CACHE_HOME/cosim/ecos-VERSION/``;
- checks that the Debian package ``libtbb12`` (``libtbb.so.12``, Intel oneTBB) is there;
- preloads this interpreter's ``libpython`` (``LD_PRELOAD``) so that pythonfmu FMUs *without* the
  libpython shim run too (SSPs and FMUs written by ``cosim export-ssp`` / ``export-fmu`` carry the
  shim and need no preload: plain ``ecos`` runs them);
- refuses runs of fewer than 10 steps, which make Ecos 0.7.2 die of SIGFPE (its progress report
  divides by ``steps / 10``).
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

from cosim.errors import CosimError


class EcosError(CosimError):
    """Ecos is not installed or cannot run here."""


def ecospy_dir() -> Path:
    try:
        import importlib.util

        spec = importlib.util.find_spec("ecospy")
    except (ImportError, ValueError):
        spec = None
    if spec is None or not spec.submodule_search_locations:
        raise EcosError("the Ecos engine is not installed: pip install ecospy")
    return Path(list(spec.submodule_search_locations)[0])


def ecos_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("ecospy")
    except PackageNotFoundError:
        return "unknown"


def _cache_dir() -> Path:
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "cosim" / f"ecos-{ecos_version()}"


def ecos_binary() -> Path:
    """Path of an executable ``ecos`` (the wheel's, or a cached copy with the execute bit)."""
    src = ecospy_dir() / "binaries" / "ecos"
    if not src.is_file():
        raise EcosError(f"ecospy has no Linux ecos binary ({src})")
    if os.access(src, os.X_OK):
        return src
    cache = _cache_dir()
    dst = cache / "ecos"
    if not (dst.is_file() and os.access(dst, os.X_OK) and dst.stat().st_size == src.stat().st_size):
        cache.mkdir(parents=True, exist_ok=True)
        for name in ("ecos", "proxyfmu"):
            s = src.parent / name
            if s.is_file():
                tmp = cache / f".{name}.{os.getpid()}"
                shutil.copyfile(s, tmp)
                tmp.chmod(0o755)
                tmp.replace(cache / name)
    return dst


def preload_env(env: dict[str, str] | None = None) -> dict[str, str]:
    """``env`` (default: this process's) with this interpreter's libpython in ``LD_PRELOAD``."""
    from cosim.interop.pyshim import libpython

    env = dict(os.environ if env is None else env)
    lib, _ = libpython()
    if lib is not None:
        old = env.get("LD_PRELOAD", "")
        if str(lib) not in old.split():
            env["LD_PRELOAD"] = f"{lib} {old}".strip()
    return env


def check_runs(binary: Path, env: dict[str, str]) -> None:
    proc = subprocess.run([str(binary), "--version"], capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        msg = (proc.stderr or proc.stdout).strip()
        if "libtbb" in msg:
            raise EcosError("ecos needs Intel oneTBB (libtbb.so.12): apt-get install libtbb12")
        raise EcosError(f"ecos does not start: {msg}")


def _steps(args: list[str]) -> float | None:
    def value(flag: str, default: float | None) -> float | None:
        for i, a in enumerate(args):
            if a == flag and i + 1 < len(args):
                return float(args[i + 1])
            if a.startswith(flag + "="):
                return float(a.split("=", 1)[1])
        return default

    try:
        step = value("--stepSize", None)
        if step is None or step <= 0:
            return None
        return (value("--stopTime", 1.0) - value("--startTime", 0.0)) / step
    except ValueError:
        return None


def run(args: list[str], preload: bool = True, **kwargs) -> subprocess.CompletedProcess:
    """Run ``ecos ARGS`` (``subprocess.run`` keyword arguments pass through)."""
    binary = ecos_binary()
    env = preload_env(kwargs.pop("env", None)) if preload else dict(kwargs.pop("env", None) or os.environ)
    check_runs(binary, env)
    if args and args[0] == "simulate":
        n = _steps(args)
        if n is not None and n < 10 - 1e-9:
            raise EcosError(f"ecos {ecos_version()} crashes (SIGFPE) on runs of fewer than 10 steps; this one has "
                            f"{n:g}: lower --stepSize or raise --stopTime")
    return subprocess.run([str(binary), *args], env=env, **kwargs)


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    try:
        proc = run(args)
    except EcosError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if proc.returncode < 0:
        sig = signal.Signals(-proc.returncode).name
        print(f"error: ecos died of {sig}", file=sys.stderr)
        return 128 - proc.returncode
    return proc.returncode


if __name__ == "__main__":
    sys.exit(main())
