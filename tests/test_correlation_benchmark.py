"""A quick subset of the correlation benchmark (benchmarks/correlation_benchmark.py) on emulated hardware.

Records from the hardware emulator, not from our FMUs (other friction law, DAC convention, PI form,
damping law, integrator, anti-alias filter; hardware 5-20 % off its datasheet): a clean record must
get nothing added, a facility tone within a line-width of a drive order must stay unexplained, and
an injected effect must be found, sized within 25 % and covered by its 95 % interval.
"""

from __future__ import annotations

import sys

import pytest
from conftest import ROOT

sys.path.insert(0, str(ROOT / "benchmarks"))
import correlation_benchmark as bench  # noqa: E402

pytestmark = pytest.mark.slow

CASES = {c["index"]: c for c in bench.plan()}


def _pick(kind: str, mode: str = "microstep") -> dict:
    return next(c for c in CASES.values() if c["kind"] == kind and c["mode"] == mode)


@pytest.mark.parametrize("kind,mode", [("clean", "fullstep_current"), ("tone_near_order", "microstep"),
                                       ("phase_current_offset", "fullstep_current")])
def test_benchmark_record(tmp_path, all_fmus, kind, mode):
    case = _pick(kind, mode)
    rep = bench.run_case(case, tmp_path, workers=2, fmu_dir=all_fmus)["report"]
    s = bench.score(case, rep)
    assert not s["false"], (s, "\n".join(rep["log"]))
    for t in s["tones"]:
        assert t["unexplained"] and not t["fitted"], (t, rep["unexplained"])
    for eff, r in s["effects"].items():
        assert r["found"] and r["sized"] and r["covered"], (eff, r, "\n".join(rep["log"]))


def test_offset_on_the_output_body_resonance_is_sized_with_the_stiffness(tmp_path, all_fmus):
    """Record 14: a phase-current offset at 64 micro-steps, 0.2 A, 20 full steps/s on hardware 1.13x stiff.

    Its 5 f_e line (25 Hz) sits just below the output-body resonance (26.6 Hz nominal, 28.2 Hz on this
    hardware), where the transfer moves by a factor 2 for the 13 % of stiffness.  The joint refit's
    linearised prediction for the stiffness is -5.9, short of the threshold (-6); verified it is -14.7.
    Screened at the threshold, the stiffness stayed nominal and the offset came out 0.41x its size.
    Now the refit is verified whenever it predicts any gain: the stiffness moves toward the hardware's,
    its interval holds it, and the offset is sized within 25 % with its interval covering it."""
    case = CASES[14]
    rep = bench.run_case(case, tmp_path, workers=2, fmu_dir=all_fmus)["report"]
    s = bench.score(case, rep)
    log = "\n".join(rep["log"])
    assert not s["false"], (s, log)
    r = s["effects"]["phase_current_offset"]
    assert r["found"] and r["sized"] and r["covered"], (r, log)
    checks = {c["parameter"]: c for c in s["update_checks"]}
    assert "stiffness" in checks, log
    assert checks["stiffness"]["closer"] and checks["stiffness"]["covered"], (checks, log)
