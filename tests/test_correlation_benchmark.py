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
