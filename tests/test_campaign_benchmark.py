"""The campaign benchmark's plan and arithmetic (benchmarks/campaign_benchmark.py), without model runs:
two records of one hardware per campaign, the carry of a fit to a held-out record, the tone's class."""

from __future__ import annotations

import math
import sys

import pytest
from conftest import ROOT

sys.path.insert(0, str(ROOT / "benchmarks"))
import campaign_benchmark as cb  # noqa: E402


def test_each_campaign_is_one_hardware_at_two_step_rates():
    camps = cb.plan()
    assert len(camps) >= 6
    assert cb.plan() == camps  # deterministic: the table of a later run compares with this one
    kinds = {c["kind"] for c in camps}
    assert {"clean", "phase_current_offset", "phase_gain_imbalance", "torque_harmonic"} <= kinds
    for c in camps:
        a, b = c["records"]
        for key in ("hidden", "off_nominal", "choices", "seed", "duration"):
            assert a[key] == b[key], (c["name"], key)
        assert a["step_rate"] != b["step_rate"]
        assert a["facility_seed"] != b["facility_seed"]  # each record its own sensor noise
        assert a["duration"] == 6.0
        if c["tone_hz"] is not None:  # one fixed tone: the same Hz and amplitude in both records
            assert [t[:2] for t in a["tones"]] == [t[:2] for t in b["tones"]] == [(c["tone_hz"], a["tones"][0][1])]
            for r in (a, b):
                assert min(abs(c["tone_hz"] - o) for o in cb.bench.drive_orders(r["step_rate"], r["microsteps"])) > 1
        else:
            assert a["tones"] == b["tones"] == []
    assert sum(c["tone_hz"] is not None for c in camps) >= 1


def test_one_campaign_puts_a_line_on_the_output_body_resonance():
    camp = next(c for c in cb.plan() if c["name"] == "gain_on_resonance")
    f_res = camp["output_body_resonance_hz"]
    k = camp["records"][0]["off_nominal"]["hd.stiffness"]
    assert f_res == pytest.approx(math.sqrt(1.4e4 * k / 0.502) / (2 * math.pi), rel=1e-12)
    assert 23 < f_res < 30
    on, off = (r["step_rate"] / 2 for r in camp["records"])  # 2 f_e of a gain imbalance
    assert abs(on - f_res) <= 0.125 + 1e-9  # the 0.5 /s grid of the rate
    assert abs(off - f_res) > 10
    assert cb.resonant_rate(1, 25.0) == 100.0 and cb.resonant_rate(2, 25.9) == 52.0


def test_carry_is_held_out_gain_over_fit_gain_and_undefined_without_a_fit_gain():
    assert cb.carry([20.0, 10.0], [18.0, 13.0], 0.25) == pytest.approx(0.5)
    assert cb.carry([20.0, 10.0], [18.0, 21.0], 0.25) == pytest.approx(-0.3)  # worse held out: negative
    assert cb.carry([1.0, 0.5], [1.2, 0.5], 0.01) == pytest.approx(1.4)  # more than carried: above 1
    assert cb.carry([10.0, 9.9], [12.0, 5.0], 0.25) is None  # the fit gained nothing to carry
    assert cb.carry([10.0, 11.0], [12.0, 5.0], 0.25) is None
    assert cb.carry([float("nan"), 1.0], [2.0, 1.0], 0.25) is None


def _row(name: str, fit_lsd, held_lsd, fit_n, held_n, tone=None) -> dict:
    r = {"campaign": name, "fit": "16 us 0.4 A 50/s", "held_out": "16 us 0.4 A 80/s", "effects": {}, "false": [],
         "update_checks": [], "fit_eval": {"lsd_db": fit_lsd, "nrmse": fit_n},
         "held_eval": {"lsd_db": held_lsd, "nrmse": held_n},
         "carry_lsd": cb.carry(fit_lsd, held_lsd, cb.MIN_GAIN["lsd"]),
         "carry_nrmse": cb.carry(fit_n, held_n, cb.MIN_GAIN["nrmse"])}
    if tone:
        r["tone"] = tone
    return r


def test_summary_medians_pooled_carry_and_counts():
    tone = {"freq_hz": 73.3, "fitted_on_fit_record": False, "unexplained_on_fit_record": True,
            "validate_class": "fixed"}
    rows = [_row("a", [20.0, 10.0], [18.0, 13.0], [1.0, 0.5], [1.0, 0.8]),   # carries 0.5 / 0.4
            _row("b", [10.0, 8.0], [10.0, 10.5], [0.8, 0.4], [0.9, 0.5], tone),  # -0.25 / 1.0; LSD worse
            _row("c", [9.0, 9.1], [9.0, 9.0], [0.5, 0.5], [0.5, 0.5])]   # nothing gained: no carry
    s = cb.summary(rows)
    assert s["carry_lsd_defined_on"] == 2 and s["carry_nrmse_defined_on"] == 2
    assert s["median_carry_lsd"] == pytest.approx((0.5 - 0.25) / 2)
    assert s["pooled_carry_lsd"] == pytest.approx((5.0 - 0.5) / (10.0 + 2.0))
    assert s["pooled_carry_nrmse"] == pytest.approx((0.2 + 0.4) / (0.5 + 0.4))
    assert s["median_held_eval_lsd"] == [pytest.approx(10.0), pytest.approx(10.5)]
    assert s["held_lsd_worse_on"] == 1 and s["held_nrmse_worse_on"] == 0
    assert (s["tone_directions"], s["tone_fitted"], s["tone_called_fixed"]) == (1, 0, 1)
    md = cb.table(rows)
    assert "| b | 16 us 0.4 A 50/s -> 16 us 0.4 A 80/s | nothing | 10.00 -> 8.00 | 10.00 -> 10.50 | -0.25 |" in md
    assert "| c |" in md and "| n/a |" in md and "no / fixed" in md
    assert "**median** (3 directions)" in md


def test_tone_verdict_reads_validates_missed_lines():
    missed = [{"kind": "order", "freq_hz": [37.5, 60.0]}, {"kind": "fixed", "freq_hz": [73.3, 73.45]},
              {"kind": "single record", "freq_hz": [141.0]}]
    assert cb.tone_verdict(missed, 73.4) == "fixed"
    assert cb.tone_verdict(missed, 141.2) == "single record"
    assert cb.tone_verdict(missed, 100.0) == "not missed"
    assert cb.tone_verdict(missed, None) is None


def test_added_label_gives_fitted_over_true_and_flags_false_effects():
    row = {"effects": {"phase_gain_imbalance": {"found": True, "true": -0.05, "fitted": 0.093},
                       "phase_current_offset": {"found": False, "true": 0.01, "fitted": None}},
           "false": ["mount_resonance"],
           "update_checks": [{"parameter": "torque_constant", "true": 0.66, "before": 0.6, "after": 0.66}]}
    assert cb.added_label(row) == "gain -1.86x; offset missed; mount (false); Km 1.00x (0.91x)"
