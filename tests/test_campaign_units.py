"""The joint correlation's pieces that need no model run: the combination of records' estimates, the
joint information criterion, and the refusals of a campaign that is not one hardware."""

from __future__ import annotations

import math
import shutil

import numpy as np
import pytest
from conftest import ROOT

from cosim.analysis.records import read_record
from cosim.correlation.campaign import Campaign, Candidate, combine, contradiction
from cosim.correlation.criteria import delta_bic, joint_delta_bic
from cosim.errors import InputError

E1 = ROOT / "examples" / "measured" / "E1.csv"


def test_combine_is_the_inverse_variance_mean_with_its_variance():
    # two scalar estimates 1 +- 0.1 and 2 +- 0.2: mean (1/0.01 + 2/0.04) / (1/0.01 + 1/0.04) = 1.2, var 0.008
    mean, cov, ratio = combine([np.array([1.0]), np.array([2.0])], [np.array([[0.01]]), np.array([[0.04]])])
    assert mean[0] == pytest.approx(1.2, rel=1e-12)
    assert cov[0, 0] == pytest.approx(0.008, rel=1e-12)
    # chi^2 = (0.2^2 / 0.01 + 0.8^2 / 0.04) = 20 on 1 degree of freedom
    assert ratio == pytest.approx(20.0, rel=1e-12)


def test_combine_of_one_estimate_is_that_estimate():
    c = np.array([[2.0, 0.5], [0.5, 1.0]])
    mean, cov, ratio = combine([np.array([3.0, -1.0])], [c])
    assert np.allclose(mean, [3.0, -1.0]) and np.allclose(cov, c) and ratio == 1.0


def test_combine_of_agreeing_records_has_a_birge_ratio_near_one():
    # M records drawn from their own covariances: E[chi^2 / dof] = 1 (Monte Carlo over 400 campaigns)
    rng = np.random.default_rng(3)
    truth = np.array([0.01, -0.002])
    covs = [np.diag([1e-6, 4e-6]), np.array([[4e-6, 1e-6], [1e-6, 2e-6]]), np.diag([9e-6, 1e-6])]
    ratios, z = [], []
    for _ in range(400):
        est = [rng.multivariate_normal(truth, c) for c in covs]
        mean, cov, ratio = combine(est, covs)
        ratios.append(ratio)
        z.append((mean[0] - truth[0]) / math.sqrt(cov[0, 0]))
    assert np.mean(ratios) == pytest.approx(1.0, abs=0.1)  # sd of the mean of 400 chi2(4)/4: 0.035
    assert np.std(z) == pytest.approx(1.0, abs=0.1)        # the combined variance is the right one


def test_joint_delta_bic_of_one_record_is_delta_bic():
    rng = np.random.default_rng(1)
    old, new = rng.normal(size=40), 0.5 * rng.normal(size=40)
    assert joint_delta_bic([new], [old], 3, 1, 7) == pytest.approx(delta_bic(new, old, 3, 1, 7), abs=1e-9)


def test_joint_delta_bic_pays_shared_parameters_once():
    rng = np.random.default_rng(2)
    olds = [rng.normal(size=30), rng.normal(size=50)]
    news = [0.8 * o for o in olds]
    two = joint_delta_bic(news, olds, 2, 0)
    dev = sum(len(o) * math.log(0.64) for o in olds)
    assert two == pytest.approx(dev + 2 * math.log(80), abs=1e-9)
    # each record alone would pay k ln n_j on its own: the campaign's evidence is the sum, its price once
    alone = sum(delta_bic(n, o, 2, 0) for n, o in zip(news, olds, strict=True))
    assert two < alone


def _copy(tmp_path, stem: str, **sidecar):
    csv = tmp_path / f"{stem}.csv"
    shutil.copy(E1, csv)
    text = E1.with_suffix(".toml").read_text()
    for k, v in sidecar.items():
        text = "\n".join(f"{k} = {v!r}".replace("'", '"') if line.split("=")[0].strip() == k else line
                         for line in text.splitlines())
    (tmp_path / f"{stem}.toml").write_text(text + "\n")
    return read_record(csv, require_sidecar=True)


def _candidate(shown, alone_gain):
    """A phase-current offset as the campaign fits it on three records: record j's own fit removes
    ``alone_gain[j]`` of its line residual (dB), on 20 objective points of 3 dB rms."""
    from cosim.correlation.effects import Fit, PhaseCurrentOffset, Proposal

    eff = PhaseCurrentOffset()
    rng = np.random.default_rng(4)
    props, fits, r_cur = [], [], []
    for j, g in enumerate(alone_gain):
        r0 = rng.normal(0, 3.0, 20)
        r0[0] = 20.0  # the effect's line, 20 dB short in the model
        pred = r0.copy()
        pred[0] -= g
        props.append(Proposal(eff, [5.0 * (j + 1), 15.0 * (j + 1)]))
        fits.append(Fit({}, {"offset_coil1": 0.01 * g / 20.0, "offset_coil2": 0.0}, 2, pred))
        r_cur.append(r0)
    joint = Fit({}, {"offset_coil1": 0.005, "offset_coil2": 0.0}, 2, np.zeros(20))
    return Candidate(eff, props, shown, fits, [[5.0]] * 3, r_cur, joint)


def test_records_that_disagree_about_an_effect_are_said():
    """Record A shows the offset and would take it alone; B and C have its lines in their bands and do
    not show them: the campaign rejects it and says that the records disagree, naming them; when
    every record shows it, or the record that shows it would not take it alone, they do not disagree."""
    names = ["A", "B", "C"]
    clash = contradiction(_candidate([True, False, False], [20.0, 0.0, 0.0]), names, "C: worse", 6.0)
    assert clash is not None and clash["shown_on"] == ["A"] and clash["absent_from"] == ["B", "C"]
    assert clash["alone_delta_bic"]["A"] < -6.0 and clash["absent_lines_hz"]["C"] == [15.0, 45.0]
    assert "not of one hardware" in clash["note"] and "B at 10, 30 Hz" in clash["note"]
    with_units = contradiction(_candidate([True, False, False], [20.0, 0.0, 0.0]), names, "C: worse", 6.0,
                               {"offset_coil1": "A", "offset_coil2": "A"}.get)
    assert "offset_coil1 = 0.01 A" in with_units["note"]
    assert contradiction(_candidate([True, True, True], [20.0, 20.0, 20.0]), names, "worse", 6.0) is None
    assert contradiction(_candidate([True, False, False], [0.5, 0.0, 0.0]), names, "worse", 6.0) is None
    # a mount has no lines of its own: a record cannot lack them (a leave-one-record-out campaign said so)
    from cosim.correlation.broadband import MountResonance

    mount = _candidate([True, False, False], [20.0, 0.0, 0.0])
    mount.effect = MountResonance()
    assert contradiction(mount, names, "worse", 6.0) is None


def test_a_campaign_needs_two_records(tmp_path):
    with pytest.raises(InputError, match="at least two records"):
        Campaign([_copy(tmp_path, "a")])


def test_a_record_given_twice_is_refused(tmp_path):
    a = _copy(tmp_path, "a")
    with pytest.raises(InputError, match="given twice") as e:
        Campaign([a, a])
    assert str(a.path) in str(e.value)


def test_records_of_one_name_in_two_folders_are_named_by_their_folders():
    from pathlib import Path

    from cosim.correlation.campaign import record_names

    assert record_names([Path("/lab/day1/run.csv"), Path("/lab/day2/run.csv"), Path("/lab/day2/e1.csv")]) == \
        ["day1/run.csv", "day2/run.csv", "day2/e1.csv"]
    assert record_names([Path("/a/x/run.csv"), Path("/b/x/run.csv")]) == ["a/x/run.csv", "b/x/run.csv"]
    assert record_names([Path("/lab/e1.csv"), Path("/lab/e2.csv")]) == ["e1.csv", "e2.csv"]


def test_records_of_two_configurations_are_refused_before_any_run(tmp_path, monkeypatch, all_fmus):
    import cosim.correlation.loop as loop

    a = _copy(tmp_path, "a")
    b = _copy(tmp_path, "b", configuration="flight")
    # a second built-in configuration with a model of its own (the project ships one: the breadboard)
    monkeypatch.setitem(loop.CONFIGURATIONS, "flight", "septa24_flight_microstep.toml")
    with pytest.raises(InputError, match="one hardware and one model scenario") as e:
        Campaign([a, b], fmu_dir=all_fmus)
    assert "b.csv" in str(e.value)
