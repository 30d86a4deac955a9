"""Rival candidates (cosim.correlation.rivals): two effects that explain the same lines of one record
about equally well are both verified, and one is kept only with strong evidence (a verified dBIC
better by the acceptance threshold); otherwise neither is.  No model runs: the loop's context is a
stand-in with the attributes the decision reads."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from cosim.correlation import rivals
from cosim.correlation.effects import BearingGeometry, Fit, Proposal, catalogue
from cosim.correlation.loop import Accepted, Settings

F_E = 20.0  # Hz, electrical frequency of the stand-in record


def _ctx():
    ctx = SimpleNamespace(s=Settings(), tol_hz=0.4, rejected=[], tied=[], notes=[], log=[])
    ctx.say = ctx.log.append
    ctx.note = ctx.notes.append
    ctx.was_rejected = lambda label: any(r["label"] == label for r in ctx.rejected)
    return ctx


def _effect(label):
    return next(e for e in catalogue(BearingGeometry()) if e.label() == label)


def _option(label, orders, dbic):
    prop = Proposal(_effect(label), [k * F_E for k in orders])
    return dbic, prop, Fit({}, {"x": 1.0}, 2, np.zeros(1))


def _accepted(option, verified):
    _, prop, fit = option
    return Accepted(prop, fit, verified, 0.9, 0.9), object()


OFFSET = ("phase_current_offset", (1, 3, 5))
K2 = ("torque_harmonic (K=2)", (1, 3))
GAIN = ("phase_gain_imbalance", (2, 4))


@pytest.mark.parametrize(("second", "gap", "is_rival"), [
    (K2, 4.0, True),     # shares f_e and 3 f_e, within the threshold
    (K2, 6.0, False),    # the ranking is itself strong evidence
    (GAIN, 1.0, False),  # no shared line: another effect, for a later round
])
def test_a_rival_shares_a_line_and_is_ranked_within_the_threshold(second, gap, is_rival):
    ctx = _ctx()
    options = [_option(*OFFSET, -120.0), _option(*second, -120.0 + gap)]
    found = rivals.rival(ctx, options, 0)
    assert (found is options[1]) if is_rival else found is None


def test_a_rival_already_rejected_or_not_passing_is_none():
    ctx = _ctx()
    options = [_option(*OFFSET, -8.0), _option(*K2, -5.0)]  # the second does not pay for its parameters
    assert rivals.rival(ctx, options, 0) is None
    options = [_option(*OFFSET, -120.0), _option(*K2, -119.0)]
    ctx.rejected.append({"label": K2[0]})
    assert rivals.rival(ctx, options, 0) is None


def test_within_the_threshold_neither_is_kept_and_both_are_rejected_with_the_reason():
    ctx = _ctx()
    first, second = _option(*K2, -123.8), _option(*OFFSET, -119.7)
    kept = rivals.settle_tie(ctx, 1, _accepted(first, -150.0), _accepted(second, -146.0))
    assert kept is None
    assert sorted(r["label"] for r in ctx.rejected) == sorted([K2[0], OFFSET[0]])
    assert all("cannot be told from" in r["reason"] and "[20.0, 60.0] Hz" in r["reason"] for r in ctx.rejected)
    assert ctx.notes and "neither is added" in ctx.notes[0]


def test_a_rival_verified_better_by_the_threshold_is_kept_over_the_first():
    ctx = _ctx()
    first, second = _option(*K2, -123.8), _option(*OFFSET, -119.7)
    better = _accepted(second, -160.0)
    assert rivals.settle_tie(ctx, 1, _accepted(first, -150.0), better) is better
    assert [r["label"] for r in ctx.rejected] == [K2[0]] and "verified better" in ctx.rejected[0]["reason"]
    first_kept = _accepted(first, -170.0)
    ctx = _ctx()
    assert rivals.settle_tie(ctx, 1, first_kept, _accepted(second, -160.0)) is first_kept


def test_a_rival_that_fails_its_tests_leaves_the_first_standing():
    ctx = _ctx()
    first = _accepted(_option(*OFFSET, -120.0), -150.0)
    assert rivals.settle_tie(ctx, 1, first, None) is first
    assert ctx.rejected == [] and ctx.notes == []


K4 = ("torque_harmonic (K=4)", (3, 5))


def test_a_third_candidate_on_the_lines_of_a_refused_pair_must_beat_the_pair_by_the_threshold():
    ctx = _ctx()
    first, second = _option(*K2, -123.8), _option(*OFFSET, -119.7)
    assert rivals.settle_tie(ctx, 1, _accepted(first, -150.0), _accepted(second, -146.0)) is None
    third = _option(*K4, -118.0)  # 3 f_e and 5 f_e: lines of the offset
    assert rivals.against_tied(ctx, 1, _accepted(third, -152.0)) is None
    assert ctx.rejected[-1]["label"] == K4[0] and "cannot be told from" in ctx.rejected[-1]["reason"]
    clearly = _accepted(third, -160.0)  # better than both by more than 6
    assert rivals.against_tied(ctx, 1, clearly) is clearly
    other_lines = _accepted(_option(*GAIN, -118.0), -140.0)
    assert rivals.against_tied(ctx, 1, other_lines) is other_lines
    next_round = _accepted(third, -152.0)  # another round: another residual, criteria not comparable
    assert rivals.against_tied(ctx, 2, next_round) is next_round
