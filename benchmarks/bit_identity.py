#!/usr/bin/env python3
"""Before/after check that a refactor keeps every result bit-identical (run on demand).

    python benchmarks/bit_identity.py --before REV [--stop 0.5]

Checks out ``REV`` (a commit, default ``HEAD~1``) into a temporary git worktree and, in the same run,
runs each scenario below under every algorithm with the CLI of both trees (``cosim run S --algorithm
A --stop T --no-figures``), each on the FMUs built from its own ``fmus_src/`` (the third-party FMUs
of ``build/third_party`` are shared). Every number
of ``results.csv`` and of ``report.json`` (bands, lines, verdicts) must be identical: the script
compares the SHA-256 of ``results.csv`` (its column names without their units, ``loads.Tz [N.m]`` ->
``loads.Tz``, so a tree that writes units and one that does not compare alike, and every value) and
the canonical JSON of the report with the run's wall times, paths and archive hashes removed. Exit
status 1 if anything differs.

Only the CLI is used, so the check holds across a change of the package layout.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ("scenarios/septa24_flight_microstep.toml", "scenarios/septa24_flight_fullstep_current.toml",
             "scenarios/septa24_flight_fullstep_voltage.toml", "scenarios/breadboard.toml",
             "scenarios/motor_fixed_load_microstep.toml", "third_party/scenarios/breadboard_c_slip_ring.toml")
ALGORITHMS = ("jacobi", "gauss-seidel", "iterative", "ecco")
VOLATILE = {"wall_time_s", "elapsed_s", "real_time_factor", "created", "path", "scenario_path", "out_dir",
            "written", "host", "python", "platform", "versions",
            "fmu", "sha256"}  # each tree's own build of the FMUs: another folder, other zip time stamps


def _strip(obj, tree: str):
    """The report without what legitimately differs between two runs (times, versions) and with
    the checkout's own path written as ``<tree>`` (the two trees live in different folders)."""
    if isinstance(obj, dict):
        return {k: _strip(v, tree) for k, v in obj.items() if k not in VOLATILE}
    if isinstance(obj, list):
        return [_strip(v, tree) for v in obj]
    if isinstance(obj, str):
        return obj.replace(tree, "<tree>")
    return obj


def results_digest(path: Path) -> str:
    """SHA-256 of a ``results.csv``: the column names without units (old and new headers alike), then
    the value rows byte for byte."""
    header, _, rows = path.read_bytes().partition(b"\n")
    names = [h.strip().rsplit(" [", 1)[0] if h.strip().endswith("]") else h.strip()
             for h in header.decode().split(",")]
    return hashlib.sha256(",".join(names).encode() + b"\n" + rows).hexdigest()


def collect(tree: Path, stop: float, out: Path, scenarios=SCENARIOS, sets: tuple[str, ...] = ()
            ) -> dict[str, dict[str, str]]:
    """Build ``tree``'s FMUs from its own ``fmus_src/``, then run every scenario x algorithm with its
    CLI on them; digest of each run's outputs.  ``sets``: ``--set`` options of these runs."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    fmus = out / "fmus"
    subprocess.run([sys.executable, "build_fmus.py", "--out", str(fmus)], cwd=tree, env=env, check=True,
                   capture_output=True)
    extra = ["--fmu-dir", str(fmus)] + [a for kv in sets for a in ("--set", kv)]
    digests: dict[str, dict[str, str]] = {}
    for sc in scenarios:
        for alg in ALGORITHMS:
            key = f"{sc} [{alg}]"
            d = out / f"{Path(sc).stem}_{alg}"
            cmd = [sys.executable, "-c", "import sys; from cosim.cli import main; sys.exit(main(sys.argv[1:]))",
                   "run", str(tree / sc), "-o", str(d), "--algorithm", alg, "--stop", str(stop), "--no-figures",
                   "--no-progress", *extra]
            p = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True)
            if p.returncode != 0:
                digests[key] = {"error": (p.stderr.strip().splitlines() or [f"exit {p.returncode}"])[-1]}
                continue
            rep = json.loads((d / "report.json").read_text())
            digests[key] = {
                "results.csv": results_digest(d / "results.csv"),
                "report.json": hashlib.sha256(json.dumps(_strip(rep, str(tree)), sort_keys=True).encode()).hexdigest(),
            }
            print(f"  {tree.name}: {key}", flush=True)
    return digests


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--before", default="HEAD~1", help="commit to compare with (default HEAD~1)")
    ap.add_argument("--stop", type=float, default=0.5, help="simulated seconds of each run (default 0.5)")
    ap.add_argument("--results-only", action="store_true",
                    help="compare results.csv only (for a change that alters the report on purpose)")
    ap.add_argument("--scenario", action="append", help="only this scenario (repeatable; default: all six)")
    ap.add_argument("--after-set", action="append", default=[], metavar="KEY=VALUE",
                    help="a --set for the runs of this checkout only (an option the older one does not know, "
                         "e.g. experiment.initial_state=rest to compare a new default with the old behaviour)")
    args = ap.parse_args(argv)
    if not (ROOT / "build" / "fmus").is_dir() or not (ROOT / "build" / "third_party").is_dir():
        sys.exit("build the FMUs first: python3 build_fmus.py && python3 third_party/build_third_party.py")
    tmp = Path(tempfile.mkdtemp(prefix="bit_identity_"))
    old = tmp / "before"
    try:
        subprocess.run(["git", "worktree", "add", "--detach", str(old), args.before], cwd=ROOT, check=True,
                       capture_output=True)
        (old / "build").symlink_to(ROOT / "build")  # the same FMUs (ours and the third-party ones)
        chosen = tuple(args.scenario) if args.scenario else SCENARIOS
        before = collect(old, args.stop, tmp / "out_before", chosen)
        after = collect(ROOT, args.stop, tmp / "out_after", chosen, tuple(args.after_set))
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", str(old)], cwd=ROOT, capture_output=True)
        shutil.rmtree(tmp, ignore_errors=True)
    bad = 0
    for key in before:
        b, a = before[key], after.get(key, {})
        if args.results_only:
            b, a = b.get("results.csv", b), a.get("results.csv", a)
        same = b == a
        bad += not same
        change = "" if same else f"  {b} -> {a}"
        print(f"{'identical' if same else 'DIFFERENT'}  {key}{change}")
    print(f"{len(before) - bad}/{len(before)} runs identical to {args.before}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
