"""Motorization analysis per ECSS-E-ST-33-01C (cosim.analysis.motorization) against hand calculations."""

from __future__ import annotations

import math

import pytest
from conftest import load_with_fmus

from cosim.analysis.motorization import (
    FACTORS,
    Component,
    MotorizationSettings,
    analyze_scenario,
    evaluate,
    required_torque,
)
from cosim.doe import datasheet_spreads
from cosim.errors import InputError


def test_ecss_table_4_2_factors():
    assert FACTORS["theoretical"] == {"I": 1.1, "S": 1.2, "HM": 1.5, "FR": 3.0, "HY": 3.0, "HA": 3.0, "HD": 3.0}
    assert FACTORS["measured"] == {"I": 1.1, "S": 1.2, "HM": 1.2, "FR": 1.5, "HY": 1.5, "HA": 1.5, "HD": 3.0}


def test_formula_by_hand():
    comps = [Component("FR", "bearing", 0.010), Component("HM", "hysteresis", 0.002),
             Component("HA", "harness", 0.001), Component("S", "spring", 0.004)]
    # T_min = 2 (3 FR + 1.5 HM + 3 HA + 1.2 S) + 1.25 T_D + T_L
    factored = 3 * 0.010 + 1.5 * 0.002 + 3 * 0.001 + 1.2 * 0.004
    t_min, f, per_kind = required_torque(comps, t_d=0.001, t_l=0.005)
    assert f == pytest.approx(factored)
    assert t_min == pytest.approx(2 * factored + 1.25 * 0.001 + 0.005)
    assert per_kind["FR"] == pytest.approx(0.03)
    r = evaluate(0.1, comps, t_d=0.001, t_l=0.005)
    assert r.motorization_factor == pytest.approx((0.1 - 1.25 * 0.001 - 0.005) / factored)
    assert r.torque_margin == pytest.approx(0.1 / t_min - 1)
    assert r.passed
    # the measured column halves the friction factor
    t_meas, f_meas, _ = required_torque(comps, 0.001, 0.005, "measured")
    assert f_meas == pytest.approx(1.5 * 0.010 + 1.2 * 0.002 + 1.5 * 0.001 + 1.2 * 0.004)
    # not enough torque: fails, MoF below 2
    r = evaluate(0.05, comps, 0.001, 0.005)
    assert not r.passed and r.motorization_factor < 2.0 and r.torque_margin < 0


def _hand_flight(k=3.0, temp=20.0, i_pk=0.19, step_rate=0.37037):
    """Independent hand calculation for the SEPTA24 flight chain (params/septa24_nominal.toml)."""
    nr, ratio = 50, 160.0
    w_m = step_rate * math.pi / (2 * nr)
    w_o = w_m / ratio
    km = 0.6 * (1 - 0.0004 * (temp - 20.0)) * (1 - k * 0.05)
    i_eff = 2.0 * math.tanh(i_pk / 2.0)
    available = km * i_eff - 0.01 * (1 + k * 0.20)
    hm = 2e-3 * (1 + k * 0.3) + 2e-4 * (1 + k * 0.3) * w_m
    fr = (5e-4 + 1e-5 * w_m) + (2e-3 + 2e-5 * w_m) + (0.03 + 0.2 * w_o) / ratio + (0.05 + 0.05 * w_o) / ratio
    factored = 1.5 * hm + 3.0 * fr
    j_m = 1e-5 + (2e-3 + 2.0 + 150.0) / ratio ** 2  # rotor + output body + hub + array
    t_d = j_m * w_m * step_rate
    t_min = 2 * factored + 1.25 * t_d
    return available, t_min, (available - 1.25 * t_d) / factored


def test_flight_chain_against_hand_calculation(all_fmus):
    sc = load_with_fmus("septa24_flight_microstep.toml", all_fmus)
    spreads = datasheet_spreads(sc)
    r = analyze_scenario(sc, spreads, {"k_sigma": 3.0})
    available, t_min, mof = _hand_flight()
    assert r.available_torque == pytest.approx(available, rel=1e-9)
    assert r.required_torque == pytest.approx(t_min, rel=1e-9)
    assert r.motorization_factor == pytest.approx(mof, rel=1e-9)
    assert r.passed and r.motorization_factor > 2.0
    d = r.to_dict()
    assert d["standard"].startswith("ECSS-E-ST-33-01C")
    assert {c["kind"] for c in d["components"]} == {"HM", "FR"}
    # nominal values (k = 0) give a larger margin than the 3-sigma worst case
    r0 = analyze_scenario(sc, spreads, {"k_sigma": 0.0})
    a0, t0, _ = _hand_flight(k=0.0)
    assert r0.available_torque == pytest.approx(a0, rel=1e-9)
    assert r0.required_torque == pytest.approx(t0, rel=1e-9)
    assert r0.torque_margin > r.torque_margin


def test_temperature_range_takes_the_hot_torque_constant(all_fmus):
    sc = load_with_fmus("septa24_flight_microstep.toml", all_fmus)
    r = analyze_scenario(sc, datasheet_spreads(sc), {"temperatures": [-20.0, 70.0]})
    available, t_min, _ = _hand_flight(temp=70.0)
    assert r.details["torque_constant_min"] == pytest.approx(0.6 * (1 - 0.0004 * 50) * 0.85)
    assert r.available_torque == pytest.approx(available, rel=1e-9)
    assert r.required_torque == pytest.approx(t_min, rel=1e-9)


def test_supply_headroom_limits_the_current(all_fmus):
    # 3 V supply: (Vs - Km w) / |R + j Nr w L| is below the 0.4 A reference
    sc = load_with_fmus("breadboard.toml", all_fmus, {"sade.supply_voltage": 3.0})
    r = analyze_scenario(sc, {}, {"k_sigma": 0.0})
    w_m = 50.0 * math.pi / 100
    i_max = (3.0 - 0.6 * w_m) / math.hypot(30.0, 50 * w_m * 0.02)
    assert r.details["current_limited_by"] == "supply headroom at speed"
    assert r.details["current_min_A"] == pytest.approx(i_max)
    assert r.available_torque == pytest.approx(0.6 * 2 * math.tanh(i_max / 2) - 0.01)


def test_motor_alone_fixed_load_is_a_deliverable_torque(all_fmus):
    sc = load_with_fmus("motor_fixed_load_microstep.toml", all_fmus)
    r = analyze_scenario(sc, {}, {"k_sigma": 0.0, "acceleration": 0.0})
    assert r.details["deliverable_output_torque_Nm"] == pytest.approx(0.02)
    w_m = 10.0 * math.pi / 100
    factored = 1.5 * (2e-3 + 2e-4 * w_m)
    assert r.required_torque == pytest.approx(2 * factored + 0.02)
    assert r.available_torque == pytest.approx(0.6 * 2 * math.tanh(0.2) - 0.01)


def test_settings_are_validated():
    with pytest.raises(InputError, match="unknown key 'kfactor'"):
        MotorizationSettings.from_dict({"kfactor": 3})
    with pytest.raises(InputError, match="factors must be one of"):
        MotorizationSettings.from_dict({"factors": "optimistic"})
    with pytest.raises(InputError, match="temperatures"):
        MotorizationSettings.from_dict({"temperatures": 20})
    s = MotorizationSettings.from_dict({"enabled": True, "factors": "measured", "k_sigma": 2, "harness_torque": 0.1})
    assert s.factors == "measured" and s.k_sigma == 2.0 and s.harness_torque == 0.1


def test_extra_components_from_settings(all_fmus):
    sc = load_with_fmus("septa24_flight_microstep.toml", all_fmus)
    base = analyze_scenario(sc, {}, {"k_sigma": 0.0})
    more = analyze_scenario(sc, {}, {"k_sigma": 0.0, "harness_torque": 0.16, "spring_torque": 0.32})
    # at the output: / 160; harness factor 3, spring 1.2, all doubled
    assert more.required_torque - base.required_torque == pytest.approx(2 * (3 * 0.001 + 1.2 * 0.002))
