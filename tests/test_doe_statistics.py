"""DoE statistics that stay honest (cosim.doe.sensitivity, cosim.doe.figures): a complete full
factorial keeps its level-mean main effects to the last digit; a Latin hypercube's main effects come
from a regression (not single runs per level); an interrupted sweep says how many runs of how many
it had and does not rank from too few."""

from __future__ import annotations

import importlib
import json
import textwrap
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT

from cosim.doe import DoeOptions, build_design, execute_run, load_doe, rank, run_doe
from cosim.doe.plan import DoePlan

sens_mod = importlib.import_module("cosim.doe.sensitivity")  # the package exports a function of that name
SCEN = ROOT / "scenarios"
BANDS = [(0.0, 20.0), (20.0, 500.0)]


def _plan(tmp_path: Path, body: str) -> DoePlan:
    """A plan without a scenario: what the statistics read (design, factors, runs, metric)."""
    p = tmp_path / "doe.toml"
    p.write_text(textwrap.dedent(body))
    spec = load_doe(p)
    runs = build_design(spec, lambda _p: None)
    varying = list(dict.fromkeys(k for r in runs for k in r))
    return DoePlan(spec, None, runs, {}, {"metric": "peak"}, "", varying)


FF = """
    title = "ff"
    scenario = "x.toml"
    design = "full_factorial"
    [[factor]]
    parameter = "hd.stiffness"
    levels = [1.0e4, 1.5e4, 2.0e4]
    [[factor]]
    parameter = "sade.microsteps"
    levels = [1, 4, 16, 64]
"""


def _ff_rows(plan: DoePlan) -> list[dict]:
    rows = []
    for i, r in enumerate(plan.runs):
        k, mu = r["hd.stiffness"], r["sade.microsteps"]
        rows.append({"run": f"{i:04d}", "status": "ok", **r,
                     "Tz_0-20Hz_peak": 1e-2 * (k / 1e4) ** 1.5 * (1 + 0.1 * np.sin(i)),
                     "Tz_20-500Hz_peak": 4e-2 / mu ** 0.8 * (1 + 0.05 * np.cos(3 * i))})
    return rows


def test_complete_full_factorial_numbers_are_unchanged(tmp_path):
    """3 x 4 full factorial, synthetic levels: every number the ranking gave before (computed with the
    code of commit 4c8c7eb) to 1e-12 relative."""
    plan = _plan(tmp_path, FF)
    sens = sens_mod.sensitivity(plan, _ff_rows(plan), ["Tz"], BANDS)
    assert sens["status"] == "evaluated" and sens["runs"] == 12 and sens["runs_planned"] == 12
    assert sens["main_effects"] == sens_mod.LEVEL_MEANS
    before = {  # band: (r2, level range dB, [(parameter, src, main effect dB)])
        "0-20Hz": (0.9754319851857723, 9.850346497118894,
                   [("hd.stiffness", 0.9875475767395486, 8.578349832862472),
                    ("sade.microsteps", -0.013482168283280025, 0.13922730923575877)]),
        "20-500Hz": (0.9993230450129963, 29.727661191355587,
                     [("sade.microsteps", -0.9996607194784286, 29.437878288153833),
                      ("hd.stiffness", 0.001221042532431296, 0.0325788527175952)]),
    }
    for band, (r2, span, ranking) in before.items():
        e = sens["channels"]["Tz"][band]
        assert e["method"] == "regression" and e["main_effect_method"] == "level means"
        assert e["r2"] == pytest.approx(r2, rel=1e-12) and e["level_range_db"] == pytest.approx(span, rel=1e-12)
        assert [r["parameter"] for r in e["ranking"]] == [p for p, _, _ in ranking]
        for r, (_, src, me) in zip(e["ranking"], ranking, strict=True):
            assert r["src"] == pytest.approx(src, rel=1e-12) and r["main_effect_db"] == pytest.approx(me, rel=1e-12)
            assert r["main_effect_ci_db"] is None


def test_incomplete_full_factorial_uses_the_regression(tmp_path):
    """One run of the 12 failed: the level means are no longer balanced; the regression's main effect of
    the stiffness (true: 20 x 1.5 log10(2) = 9.03 dB over the range, plus the sin ripple) covers the
    complete design's 8.58 dB within its 95 % interval."""
    plan = _plan(tmp_path, FF)
    rows = _ff_rows(plan)
    rows[5] = {"run": "0005", "status": "failed"}
    sens = sens_mod.sensitivity(plan, rows, ["Tz"], BANDS)
    assert sens["status"] == "evaluated" and sens["runs"] == 11 and sens["main_effects"] == sens_mod.REGRESSION
    top = sens["channels"]["Tz"]["0-20Hz"]["ranking"][0]
    assert top["parameter"] == "hd.stiffness"
    assert abs(top["main_effect_db"] - 8.578349832862472) <= top["main_effect_ci_db"]


def test_latin_hypercube_main_effects_are_not_the_level_range():
    """10 scattered points, level = 2 dB per unit of a (range 1), b without effect, 0.2 dB noise: the main
    effect of a is 2 dB within its interval, that of b within its interval of 0; the level means per
    distinct value (one run each) gave the whole level range for both."""
    rng = np.random.default_rng(3)
    n = 10
    a = (rng.permutation(n) + rng.random(n)) / n
    b = (rng.permutation(n) + rng.random(n)) / n
    y = (2.0 * a + 0.2 * rng.standard_normal(n)) / 20.0  # log10(level): 20 y in dB
    res = rank({"x.a": a, "x.b": b}, y, "regression")
    by = {r["parameter"]: r for r in res["ranking"]}
    span_a = float(np.ptp(a))
    assert abs(by["x.a"]["main_effect_db"] - 2.0 * span_a) <= by["x.a"]["main_effect_ci_db"]
    assert by["x.b"]["main_effect_db"] <= by["x.b"]["main_effect_ci_db"]
    assert by["x.b"]["main_effect_db"] < 0.5 * res["level_range_db"]
    assert res["r2"] > 0.9 and res["main_effect_method"] == "regression"
    levels = rank({"x.a": a, "x.b": b}, y)  # the estimator of a full factorial, wrong here
    assert all(r["main_effect_db"] == pytest.approx(levels["level_range_db"]) for r in levels["ranking"])


def test_too_few_runs_are_not_ranked(tmp_path):
    plan = _plan(tmp_path, """
        title = "lhs"
        scenario = "x.toml"
        design = "latin_hypercube"
        seed = 1
        n = 8
        [[factor]]
        parameter = "hd.stiffness"
        range = [1.0e4, 2.0e4]
        [[factor]]
        parameter = "hd.mesh_coulomb"
        range = [0.001, 0.002]
        [[factor]]
        parameter = "slip_ring.coulomb"
        range = [0.01, 0.1]
    """)
    rows = [{"run": f"{i:04d}", "status": "ok", **plan.runs[i], "Tz_0-20Hz_peak": 1e-3 * (i + 1),
             "Tz_20-500Hz_peak": 1e-2 / (i + 1)} for i in range(4)]
    sens = sens_mod.sensitivity(plan, rows, ["Tz"], BANDS)
    assert sens["status"] == "not evaluated"
    assert "4 of 8 runs succeeded" in sens["reason"] and "needs at least 5" in sens["reason"]
    for entry in sens["channels"]["Tz"].values():
        assert entry["status"] == "not evaluated" and entry["ranking"] == [] and entry["level_range_db"] > 0
    one = sens_mod.sensitivity(plan, rows[:1], ["Tz"], BANDS)  # one run: nothing varies yet, still not ranked
    assert one["status"] == "not evaluated" and "1 of 8 runs succeeded" in one["reason"]
    sens = sens_mod.sensitivity(plan, rows + [{"run": "0004", "status": "ok", **plan.runs[4], "Tz_0-20Hz_peak": 7e-3,
                                               "Tz_20-500Hz_peak": 3e-3}], ["Tz"], BANDS)
    assert sens["status"] == "evaluated" and sens["runs"] == 5 and sens["main_effects"] == sens_mod.REGRESSION


def interrupt_after_two(task: dict, env) -> dict:
    """Task function of the interrupted sweep: Ctrl-C arrives while the third run starts."""
    if task["run_id"] >= 2:
        raise KeyboardInterrupt
    return execute_run(task, env)


def test_interrupted_sweep_does_not_rank_two_runs(tmp_path, all_fmus):
    doe = tmp_path / "lhs.toml"
    doe.write_text(textwrap.dedent(f"""
        title = "lhs"
        scenario = "{SCEN}/motor_fixed_load_microstep.toml"
        design = "latin_hypercube"
        seed = 5
        n = 8
        [base]
        experiment.stop = 0.06
        [[factor]]
        parameter = "motor.detent_torque"
        range = [0.0, 0.03]
        [[factor]]
        parameter = "motor.viscous_damping"
        range = [1.0e-4, 4.0e-4]
        [analysis]
        channels = ["Tz"]
        bands = [[0, 500]]
        settle_time = 0.02
        [motorization]
        enabled = false
    """))
    out = tmp_path / "out"
    res = run_doe(doe, out, DoeOptions(workers=0, progress=False, figures=False, fmu_dir=all_fmus,
                                       run=interrupt_after_two))
    assert res.interrupted and res.ok == 2
    sens = json.loads((out / "sensitivity.json").read_text())
    assert sens["status"] == "not evaluated" and sens["runs"] == 2 and sens["runs_planned"] == 8
    assert "2 of 8 runs succeeded" in sens["reason"]
    assert sens["channels"]["Tz"]["0-500Hz"]["ranking"] == []
    summary = json.loads((out / "summary.json").read_text())
    assert summary["sensitivity"]["status"] == "not evaluated" and summary["sensitivity"]["runs"] == 2


def test_effects_figure_scatters_scattered_designs_with_units(tmp_path):
    """Latin hypercube: one marker per run, no line; full factorial: level means joined by lines.  Both
    axes carry units."""
    from cosim.analysis.plots import pyplot
    from cosim.doe.figures import effects_figure

    plt = pyplot()
    units = {"hd.stiffness": "N.m/rad", "sade.microsteps": "1"}
    plan = _plan(tmp_path, FF)
    rows = _ff_rows(plan)
    fig = effects_figure(plt, plan, rows, "Tz", BANDS, "peak", units, grid=True)
    ax = fig.axes[0]
    assert ax.get_xlabel() == "hd.stiffness [N.m/rad]" and ax.get_ylabel() == "Tz band peak [N.m]"
    assert any(ln.get_linestyle() == "-" for ln in ax.get_lines())
    plt.close(fig)
    fig = effects_figure(plt, plan, rows, "Tz", BANDS, "peak", units, grid=False)
    assert all(ln.get_linestyle() == "None" for a in fig.axes for ln in a.get_lines())
    assert fig.axes[1].get_xlabel() == "sade.microsteps [1]"
    plt.close(fig)


def test_parameter_units_come_from_the_fmus(all_fmus):
    from cosim.doe import plan_doe
    from cosim.doe.figures import parameter_unit, short_names

    plan = plan_doe(SCEN / "doe" / "lhs_example.toml", all_fmus)
    assert [parameter_unit(plan, p) for p in plan.varying] == ["N.m/rad", "N.m", "N.m", "N.m"]
    assert short_names(["hd.coulomb", "slip_ring.coulomb", "hd.stiffness"]) == {
        "hd.coulomb": "hd.coulomb", "slip_ring.coulomb": "slip_ring.coulomb", "hd.stiffness": "stiffness"}


def test_waterfall_labels_are_not_clipped(tmp_path):
    """Run labels wider than the 8-inch figure: the PNG grows to hold them; its border is blank."""
    import matplotlib.image as mpimg

    from cosim.analysis.plots import pyplot, save_figure
    from cosim.doe.figures import waterfall_figure

    plt = pyplot()
    f = np.linspace(0.0, 500.0, 501)
    items = [(i, f, 1e-3 * (1 + i) / (1 + f)) for i in range(8)]
    labels = [f"{i:04d} stiffness=1.234e+04, output_bearing_coulomb=0.05139, slip_ring.coulomb=0.03648"
              for i in range(8)]
    path = save_figure(plt, waterfall_figure(plt, "LHS", "Tz", "N.m", items, labels), tmp_path / "w.png")
    img = mpimg.imread(path)[..., :3]
    assert img.shape[1] > 8 * 110  # wider than the figure it was drawn on: the labels are in
    border = np.concatenate([img[:3].reshape(-1, 3), img[-3:].reshape(-1, 3), img[:, :3].reshape(-1, 3),
                             img[:, -3:].reshape(-1, 3)])
    assert np.all(border > 0.99), "something is drawn up to the image's edge (clipped)"
