"""Unit tests of the correlation's building blocks: criteria, intervals, phase lock, bearing orders.

Fast (no model runs): each asserts a statistical or analytic property with its tolerance.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from cosim.correlation import criteria, falsify
from cosim.correlation.effects import BearingGeometry, TorqueHarmonic, catalogue, harmonic_orders
from cosim.correlation.fit import complex_lstsq, interval, polar_std, serial_inflation, transfer_error
from cosim.correlation.spectral import complex_lines, detection_threshold, phase_coherence


def test_look_elsewhere_is_bonferroni_on_the_deviance():
    # the largest of M chi2(2) draws exceeds c + 2 ln M about as often as one draw exceeds c
    rng = np.random.default_rng(1)
    m, c, trials = 50, 6.0, 20000
    single = np.mean(rng.chisquare(2, trials) > c)
    best = np.mean(rng.chisquare(2, (trials, m)).max(axis=1) > c + criteria.look_elsewhere(m))
    assert single == pytest.approx(math.exp(-c / 2), rel=0.1)
    assert best == pytest.approx(single, rel=0.25)
    assert criteria.look_elsewhere(1) == 0.0


def test_bic_prefers_the_true_order():
    rng = np.random.default_rng(2)
    r_true = rng.normal(0, 1.0, 60)
    # one more parameter that removes only noise must not pay: dBIC ~ ln(60) - chi2(1)
    r_over = r_true * math.sqrt(1 - 1.0 / 60)
    assert criteria.delta_bic(r_over, r_true, 1, 0) > 0


def test_complex_lstsq_intervals_cover_the_truth():
    """95 % intervals from the residual: coverage 0.95 +- 3 binomial sigmas over 400 fits."""
    rng = np.random.default_rng(3)
    jac = np.array([[1.0 + 0.5j, 0.2], [0.3j, 1.0 - 0.2j], [0.5, 0.4 + 0.1j], [0.1 - 0.3j, 0.7]])
    theta = np.array([0.8, -0.3])
    hits, n = 0, 400
    for _ in range(n):
        noise = rng.normal(0, 0.05, 4) + 1j * rng.normal(0, 0.05, 4)
        lf = complex_lstsq(jac, jac @ theta + noise)
        iv = interval(lf.dtheta[0], math.sqrt(lf.cov[0, 0]), lf.dof)
        hits += iv[0] <= theta[0] <= iv[1]
    sigma = math.sqrt(0.95 * 0.05 / n)
    assert abs(hits / n - 0.95) < 3 * sigma + 0.01


@pytest.mark.parametrize("rho", [0.0, 0.7])
def test_serial_inflation_restores_coverage_of_a_fit_to_correlated_residuals(rho):
    """A straight line fitted over 46 points (a mount's lines) whose errors are AR(1) with ``rho``.
    The plain ``s^2 (A^T A)^-1`` interval of the slope covers ~60 % at rho = 0.7; inflated by
    ``serial_inflation`` with its effective degrees of freedom it covers ~88 % (the sample rho of 46
    points is biased low, Kendall 1954), and white errors stay at 95 %."""
    from scipy import signal

    rng = np.random.default_rng(11)
    n, trials = 46, 800
    x = np.linspace(0.0, 1.0, n)
    a = np.column_stack([np.ones(n), x])
    plain = inflated = 0
    for _ in range(trials):
        e = signal.lfilter([math.sqrt(1 - rho ** 2)], [1.0, -rho], rng.normal(size=n + 50))[50:]
        y = 0.3 + 0.5 * x + 0.1 * e
        theta, *_ = np.linalg.lstsq(a, y, rcond=None)
        r = y - a @ theta
        s = math.sqrt(float(np.sum(r ** 2)) / (n - 2) * np.linalg.inv(a.T @ a)[1, 1])
        lo, hi = interval(theta[1], s, n - 2)
        plain += lo <= 0.5 <= hi
        f = serial_inflation(r)
        lo, hi = interval(theta[1], s * math.sqrt(f), max(int(n / f) - 2, 1))
        inflated += lo <= 0.5 <= hi
    sigma = math.sqrt(0.95 * 0.05 / trials)
    if rho == 0.0:
        assert abs(inflated / trials - 0.95) < 3 * sigma + 0.01
    else:
        assert plain / trials < 0.7
        assert 0.95 - 0.07 - 3 * sigma < inflated / trials < 0.95 + 3 * sigma
    assert serial_inflation(np.array([1.0, -1.0] * 20)) == 1.0  # anticorrelated: never narrower
    assert serial_inflation(np.ones(2)) == 1.0


@pytest.mark.parametrize("eps", [0.05, 0.3, 0.6])
def test_transfer_path_interval_covers_a_wrong_gain(eps):
    """A size read through a model gain wrong by a log-normal factor of rms ``eps`` (no noise): the
    interval covers the true size 95 % of the time, for small and for large gain errors (an additive
    +-1.96 eps |v| would cover far less at eps = 0.6: it cannot reach a true size 3 times the fit)."""
    rng = np.random.default_rng(5)
    true, n = -6.2e-3, 4000
    fitted = true * np.exp(rng.normal(0.0, eps, n))  # G_true / G_model
    hits = sum(lo <= true <= hi for lo, hi in (interval(float(v), 0.0, 50, eps) for v in fitted))
    sigma = math.sqrt(0.95 * 0.05 / n)
    assert abs(hits / n - 0.95) < 3 * sigma
    lo, hi = interval(-2.5e-3, 0.0, 50, 0.5)
    assert lo == pytest.approx(-2.5e-3 * math.exp(0.98)) and hi == pytest.approx(-2.5e-3 * math.exp(-0.98))
    lo, hi = interval(2.0, 0.1, 1000, 0.0)  # no transfer part: the plain t interval
    assert (hi - lo) / 2 == pytest.approx(1.962 * 0.1, rel=1e-3)


def test_polar_std_matches_monte_carlo():
    rng = np.random.default_rng(4)
    c, s, sd = 0.03, 0.04, 1e-3
    draws = rng.normal([c, s], sd, (20000, 2))
    sa, sp = polar_std(c, s, np.eye(2) * sd ** 2)
    assert np.std(np.hypot(draws[:, 0], draws[:, 1])) == pytest.approx(sa, rel=0.05)
    assert np.std(np.arctan2(draws[:, 1], draws[:, 0])) == pytest.approx(sp, rel=0.05)


def test_transfer_error_ignores_lines_the_model_lacks():
    d = np.array([1.0, 0.5, 0.2, 0.1])
    m = np.array([1.1, 0.45, 1e-9, 0.11])  # the third line is missing from the model
    e = transfer_error(d, m, np.full(4, 1e-3))
    assert e == pytest.approx(math.sqrt(np.mean(np.log([1.1, 0.9, 1.1]) ** 2)), rel=1e-9)


def test_transfer_error_report_says_clipped_and_unmeasured():
    """The fits take the transfer-path error within [3 %, 100 %]; the report gives the measured rms and its
    line count beside it, and says when no line measured it (the 3 % is then assumed, not measured)."""
    from cosim.correlation.fit import transfer_error_measured
    from cosim.correlation.outputs import transfer_text

    fl = np.full(3, 1e-3)
    d, m = np.array([1.0, 0.5, 0.2]), np.array([4.0, 2.0, 0.8])  # a factor 4 on every line: ln 4 = 1.39 rms
    meas, n = transfer_error_measured(d, m, fl)
    assert meas == pytest.approx(math.log(4.0)) and n == 3 and transfer_error(d, m, fl) == 1.0
    text = transfer_text({"transfer_path_error": 1.0, "transfer_path_error_measured": meas, "transfer_path_lines": n})
    assert "138.6 %" in text and "over 3 line(s)" in text and "taken as 100.0 %" in text
    lacking = np.full(3, 1e-9)
    assert transfer_error_measured(d, lacking, fl) == (None, 0) and transfer_error(d, lacking, fl) == 0.03
    text = transfer_text({"transfer_path_error": 0.03, "transfer_path_error_measured": None, "transfer_path_lines": 0})
    assert "assumed" in text and "not measured" in text
    exact = transfer_text({"transfer_path_error": 0.2, "transfer_path_error_measured": 0.2, "transfer_path_lines": 5})
    assert exact == "20.0 % rms of ln(model / record) over 5 line(s)"


def test_phase_coherence_tells_a_locked_line_from_a_drifting_tone():
    fs, seg = 2000.0, 4000
    t = np.arange(4 * seg) / fs
    locked = 1e-3 * np.cos(2 * np.pi * 12.5 * t + 0.3)
    tone = 1e-3 * np.cos(2 * np.pi * (12.5 + 0.15) * t + 0.3)  # 0.15 Hz off: 0.3 bins of a 2 s segment
    for x, expect_locked in ((locked, True), (tone, False)):
        z = [complex_lines(x[k * seg:(k + 1) * seg], fs, [12.5], k * seg / fs) for k in range(4)]
        coh = phase_coherence(z)
        assert (coh > 0.99) if expect_locked else (coh < 0.8), coh


def test_phase_lock_segments_resolve_low_lines():
    """A kinematic error twice per wave-generator revolution at 100 full steps/s: a locked 1 Hz line
    (signature 1 and 2 Hz, the second empty) in a 10 s record.  In four 2.5 s segments the 2 Hz
    line is 2.5 bins from the 1 Hz one, inside the flat-top's main lobe: its phasor is the 1 Hz line's
    leakage, turning by pi from segment to segment, and the coherence falls to 0.71 (benchmark record
    41 was rejected so).  ``segment_length`` asks for 4.6 bins between lines: two 5 s segments, where the
    locked line is coherent and tones 0.05 and 0.1 Hz off (a quarter and a half turn per segment) are not."""
    from cosim.correlation.falsify import segment_length

    fs, duration, sig = 1000.0, 10.0, [1.0, 2.0]
    t = np.arange(int(duration * fs)) / fs

    def coherence(x, k):
        seg = len(x) // k
        return phase_coherence([complex_lines(x[j * seg:(j + 1) * seg], fs, sig, j * seg / fs) for j in range(k)])

    k = int(duration / segment_length(sig))
    assert segment_length(sig) == pytest.approx(4.6) and k == 2
    locked = 3e-3 * np.cos(2 * np.pi * 1.0 * t - 2.6)
    assert coherence(locked, 4) < 0.8  # the old four segments: a locked line looks like a tone
    assert coherence(locked, k) > 0.99
    for off in (0.05, 0.1, -0.05):
        assert coherence(3e-3 * np.cos(2 * np.pi * (1.0 + off) * t - 2.6), k) < 0.8
    assert segment_length([12.5, 25.0]) == 2.0  # lines far apart: the 2 s floor of MIN_SEGMENT_S


def test_detection_threshold_false_alarm_rate():
    # Rayleigh bins over their median: exceed x with probability exp(-ln2 x^2)
    rng = np.random.default_rng(5)
    n, alpha = 10000, 0.05
    thr = detection_threshold(n, alpha)
    false = 0
    for _ in range(200):
        a = np.abs(rng.normal(size=n) + 1j * rng.normal(size=n))
        false += bool(np.any(a > thr * np.median(a)))
    assert false / 200 <= alpha + 3 * math.sqrt(alpha * (1 - alpha) / 200)


def test_bearing_orders_follow_the_geometry():
    g = BearingGeometry(balls=11, ball_to_pitch=0.2, harmonics=1)
    orders = dict(g.orders())
    assert orders["BPFO"] == pytest.approx(4.4) and orders["BPFI"] == pytest.approx(6.6)
    assert orders["FTF"] == pytest.approx(0.4) and orders["BSF"] == pytest.approx(2.4)


def test_out_of_bounds_names_the_parameter():
    msg = falsify.out_of_bounds(TorqueHarmonic(4).bounds(None), {"torque_harmonic_4": 0.27})
    assert msg and "torque_harmonic_4 = 0.27" in msg
    assert falsify.out_of_bounds(TorqueHarmonic(4).bounds(None), {"torque_harmonic_4": 0.04}) is None


def test_catalogue_labels_are_unique_and_harmonic_orders_follow_the_coil_symmetry():
    labels = [e.label() for e in catalogue()]
    assert len(labels) == len(set(labels))
    assert harmonic_orders(3) == (4,) and harmonic_orders(5) == (4,) and harmonic_orders(4) == (3, 5)


def _linear_transfer(rng, n_lines=8, noise=1.0):
    """Weighted residuals of a linearised transfer: 3 parameters (ln scale), delay, unit-variance noise."""
    freqs = np.linspace(40.0, 400.0, n_lines)
    w = np.full(n_lines, 30.0)  # lines at 3 % model-form floor
    jac = np.column_stack([np.concatenate([w * rng.normal(0, 1.5, n_lines), w * rng.normal(0, 1.0, n_lines)])
                           for _ in range(3)])
    from cosim.correlation.subset_fit import delay_column

    return freqs, jac, delay_column(freqs, w), noise


def test_identification_recovers_the_parameters_that_pay_and_leaves_the_others():
    """Two parameters truly off (ln 0.15 and -0.12), one not: the subset chosen by BIC is the two,
    each within 3 of its standard errors of the truth, over 50 draws in at least 45."""
    from cosim.correlation.subset_fit import best_subset

    rng = np.random.default_rng(7)
    good = 0
    for _ in range(50):
        freqs, jac, dcol, noise = _linear_transfer(rng)
        truth = np.array([0.15, -0.12, 0.0])
        r0 = -(jac @ truth + dcol * 0.05) + rng.normal(0, noise, len(dcol))
        lo, hi = np.full(3, math.log(0.7)), np.full(3, math.log(1.3))
        base, best = best_subset(jac, r0, dcol, lo, hi)
        if best.subset == (0, 1):
            err = np.abs(best.x - truth[:2]) / np.sqrt(np.diag(best.cov))
            good += bool(np.all(err < 3.0))
    assert good >= 45


def test_identification_of_a_nominal_record_changes_nothing():
    """Nothing off nominal: no subset pays the BIC threshold (6, with the look-elsewhere term of the subset
    search) in at least 95 of 100 draws."""
    from cosim.correlation.subset_fit import best_subset, subset_search

    rng = np.random.default_rng(8)
    false = 0
    for _ in range(100):
        freqs, jac, dcol, noise = _linear_transfer(rng)
        r0 = -dcol * 0.03 + rng.normal(0, noise, len(dcol))
        lo, hi = np.full(3, math.log(0.7)), np.full(3, math.log(1.3))
        base, best = best_subset(jac, r0, dcol, lo, hi)
        false += bool(best.subset) and best.bic - base.bic + subset_search(3, len(best.subset)) <= -6.0
    assert false <= 5


def test_identification_is_robust_to_a_line_an_effect_moves():
    """One line's amplitude moved by an undeclared effect (+60 %, 20 expected errors): the robust fit's
    parameters stay within 3 standard errors of the truth."""
    from cosim.correlation.subset_fit import fit_subset

    rng = np.random.default_rng(9)
    freqs, jac, dcol, noise = _linear_transfer(rng, n_lines=10)
    truth = np.array([0.1, -0.1, 0.05])
    r0 = -(jac @ truth) + rng.normal(0, noise, len(dcol))
    r0[3] += 30.0 * math.log(1.6)
    lo, hi = np.full(3, math.log(0.7)), np.full(3, math.log(1.3))
    f = fit_subset(jac, r0, dcol, (0, 1, 2), lo, hi)
    assert np.all(np.abs(f.x - truth) < 3 * np.sqrt(np.diag(f.cov)))


def test_jackknife_leaves_an_effect_seen_on_one_line_to_its_statistical_variance():
    """An effect whose evidence is one line of the joint refit (a kinematic error's 1 Hz line beside
    the drive's lines): the replicate without that line cannot estimate it, and its arbitrary value
    made the coordinates' jackknife variance 1e9 times their statistical one here (benchmark record
    41: a phase interval of +-3400 rad).  That replicate is left out of the effect's coordinates: their
    jackknife variance stays within a few statistical variances, and the hardware's is unchanged."""
    from cosim.correlation.subset_fit import fit_subset, jackknife_var

    rng = np.random.default_rng(12)
    freqs, jac, dcol, noise = _linear_transfer(rng, n_lines=6)
    n = len(freqs)
    extra = np.zeros((2 * n, 2))
    extra[0, 0], extra[n, 1] = 5e4, 5e4  # the effect's Cartesian pair moves line 0 only
    truth, e_true = np.array([0.1, -0.05, 0.0]), np.array([2e-4, -1e-4])
    r0 = -(jac @ truth + extra @ e_true) + rng.normal(0, noise, 2 * n)
    lo, hi = np.full(3, math.log(0.7)), np.full(3, math.log(1.3))
    sub = (0, 1)
    f = fit_subset(jac, r0, dcol, sub, lo, hi, extra, "linear")
    jk = jackknife_var(jac, r0, dcol, sub, lo, hi, extra, "linear")
    stat = np.diag(f.cov)
    assert np.all(jk[2:] <= 10 * stat[2:4]), (jk[2:], stat[2:4])
    # the hardware's coordinates are seen on every line: every replicate counts, as before
    fits = [fit_subset(jac[np.tile(np.arange(n) != i, 2)], r0[np.tile(np.arange(n) != i, 2)],
                       dcol[np.tile(np.arange(n) != i, 2)], sub, lo, hi, extra[np.tile(np.arange(n) != i, 2)],
                       "linear").x for i in range(n)]
    t = np.asarray(fits)
    assert jk[:2] == pytest.approx((n - 1) / n * np.sum((t - t.mean(axis=0)) ** 2, axis=0), rel=1e-9)


def test_line_delay_is_found_past_a_phase_wrap():
    """A 1.86 ms delay wraps the 400 and 450 Hz lines past pi: the grid search finds it within one
    grid step (10 us), with 0.1 rad of phase noise on each line."""
    from cosim.correlation.subset_fit import best_delay

    rng = np.random.default_rng(10)
    lines = np.array([50.0, 100.0, 150.0, 200.0, 400.0, 450.0])
    tau = 1.86e-3
    q = np.exp(2j * np.pi * lines * tau + 1j * rng.normal(0, 0.1, len(lines))) * (1 + 0.05 * rng.normal(size=6))
    assert best_delay(q, lines, np.ones(len(lines))) == pytest.approx(tau, abs=1e-5 + 0.1 / (2 * np.pi * 450))


def test_identification_intervals_cover_with_model_form_error():
    """Each line's transfer is off by a model-form error of 10 % (three times the weights' 3 % floor, the
    same on both windows: not noise): the 95 % interval (larger of statistical and jackknife variance)
    covers the true parameters in at least 90 % of 200 draws (binomial 3 sigma below 95 %)."""
    from scipy import stats as st

    from cosim.correlation.subset_fit import fit_subset, jackknife_var

    rng = np.random.default_rng(11)
    hits = total = 0
    for _ in range(200):
        freqs, jac, dcol, _ = _linear_transfer(rng)
        truth = np.array([0.1, -0.08, 0.0])
        r0 = -(jac @ truth) + 30.0 * rng.normal(0, 0.10, len(dcol))
        lo, hi = np.full(3, math.log(0.5)), np.full(3, math.log(2.0))
        f = fit_subset(jac, r0, dcol, (0, 1), lo, hi)
        var = np.maximum(np.diag(f.cov), jackknife_var(jac, r0, dcol, (0, 1), lo, hi, None, "soft_l1"))
        half = st.t.ppf(0.975, f.dof) * np.sqrt(var)
        hits += int(np.sum(np.abs(f.x - truth[:2]) <= half))
        total += 2
    assert hits / total >= 0.90, hits / total


def test_marginal_cov_is_the_posterior_of_a_linear_gaussian_model():
    """Monte Carlo of the posterior mean of ``(x, e)`` with the prior x ~ N(0, prior^2): its error covariance
    in ``e`` is :func:`marginal_cov` (10 % on 3000 draws), and a hardware column collinear with the effect's
    (a line on the resonance) widens the effect's variance by the prior, one orthogonal to it does not."""
    from cosim.correlation.subset_fit import marginal_cov

    rng = np.random.default_rng(7)
    m = 24
    jac = rng.normal(size=(m, 2))
    extra = (0.6 * jac[:, :1] + rng.normal(size=(m, 1))) * 2.0  # correlated with the first parameter
    dcol = np.linspace(-1.0, 1.0, m)
    prior = np.array([0.1, 0.3])
    a = np.column_stack([jac, extra, dcol])
    pen = np.diag(np.concatenate([1.0 / prior, np.zeros(2)]))
    errs = []
    for _ in range(3000):
        x = rng.normal(0.0, prior)
        r0 = -(a @ np.concatenate([x, [0.4, 0.2]])) + rng.normal(size=m) * 1.0
        # posterior mean: least squares with the prior as extra rows (0 for e and the delay)
        sol, *_ = np.linalg.lstsq(np.vstack([a, pen]), np.concatenate([-r0, np.zeros(4)]), rcond=None)
        errs.append(sol[2] - 0.4)
    cov = marginal_cov(jac, extra, dcol, -(a @ np.array([0, 0, 0.4, 0.2])), prior)  # noise-free r0: s^2 = 1
    assert np.var(errs) == pytest.approx(float(cov[0, 0]), rel=0.1)
    e = np.ones((m, 1))
    delay = np.resize([1.0, -1.0], m)  # orthogonal to both columns below
    along = marginal_cov(np.column_stack([e[:, 0], np.zeros(m)]), e, delay, np.zeros(m), prior)
    across = marginal_cov(np.column_stack([np.r_[np.ones(m // 2), -np.ones(m // 2)], np.zeros(m)]), e, delay,
                          np.zeros(m), prior)
    assert float(along[0, 0]) == pytest.approx(1.0 / m + prior[0] ** 2, rel=1e-3)  # the prior adds in full
    assert float(across[0, 0]) == pytest.approx(1.0 / m, rel=1e-3)


def test_report_says_when_an_interval_leaves_the_sign_open():
    from cosim.correlation.outputs import _open_sign

    e = {"intervals": {"offset_coil1": [-0.018, 0.001], "offset_coil2": [0.002, 0.004],
                       "torque_harmonic_4_phase": [-1.0, 1.0]}}
    note = _open_sign(e)
    assert "offset_coil1" in note and "offset_coil2" not in note and "_phase" not in note
    assert _open_sign({"intervals": {"offset_coil1": [0.001, 0.02]}}) == ""


def test_intervals_are_cut_to_the_physical_range():
    from cosim.correlation.report import within_bounds

    iv = within_bounds({"gain_error_coil2": [-0.344, -0.004], "offset_coil1": [-0.01, 0.02]},
                       {"gain_error_coil2": (-0.2, 0.2)})
    assert iv == {"gain_error_coil2": [-0.2, -0.004], "offset_coil1": [-0.01, 0.02]}


def test_an_effect_whose_line_sits_on_the_output_body_resonance_is_marked_and_said():
    from cosim.correlation.report import RESONANCE_BAND, resonance_cautions

    f_res = 18.0
    on = {"label": "phase_current_offset", "signature_hz": [17.5, 52.5, 87.5]}
    off = {"label": "phase_gain_imbalance", "signature_hz": [35.0, 105.0]}
    edge = {"label": "torque_harmonic (K=4)", "signature_hz": [f_res * (1 + 1.01 * RESONANCE_BAND)]}
    notes = resonance_cautions([on, off, edge], f_res)
    assert on["near_resonance"] == {"line_hz": 17.5, "resonance_hz": f_res}
    assert "near_resonance" not in off and "near_resonance" not in edge
    assert len(notes) == 1 and notes[0].startswith("phase_current_offset: its line at 17.5 Hz") and "18 Hz" in notes[0]
    assert resonance_cautions([on], None) == []


def test_an_effect_must_explain_half_of_its_residual_on_the_held_out_part_too():
    """A mount fitted on a clean record of other friction and control laws explained 52 % of its residual
    in the fit window and 35 % held out (a ratio of 0.67, which carries): it is not the explanation of
    what it leaves there either."""
    from cosim.correlation.falsify import MIN_EXPLAINED, held_out_reason

    assert held_out_reason(0.52, 0.35, 0.5) is not None and "35 % of its own residual on the held-out" in \
        held_out_reason(0.52, 0.35, 0.5)
    assert held_out_reason(0.64, 0.64, 0.5) is None
    assert held_out_reason(1.0, 0.45, 0.5) is not None  # does not carry
    assert "does not carry" in held_out_reason(1.0, 0.45, 0.5)
    assert held_out_reason(0.6, MIN_EXPLAINED, 0.5) is None
    assert "fit window" in held_out_reason(0.4, 0.9, 0.5)


def test_an_unexplained_line_the_model_makes_too_is_not_called_a_facility_tone():
    """In full-step voltage mode at 45/s a 10 kHz controller times its steps in 222 or 223 ticks: lines at
    multiples of 5 Hz that are no order of f_e, which the model makes too (at 75 % of the record's)."""
    from types import SimpleNamespace

    from cosim.correlation.loop import Settings
    from cosim.correlation.report import unexplained

    lines = [{"freq_hz": 55.0, "amplitude": 4e-3, "model": 3e-3, "floor": 1e-5, "order": None},
             {"freq_hz": 137.3, "amplitude": 2e-3, "model": 2e-6, "floor": 1e-5, "order": None}]
    cor = SimpleNamespace(rejected=[], s=Settings(), win={"full": SimpleNamespace(bin_hz=0.2)}, tol_hz=0.3,
                          residual_lines=lambda ev, part: lines, floor_excess_band=lambda ev, part: None)
    drive_line, tone = unexplained(cor, None)
    assert "the model has this line too (75 % of the record's amplitude)" in drive_line["note"]
    assert "facility or structural tone" in tone["note"] and drive_line["kind"] == tone["kind"] == "fixed"


def test_slow_drive_high_electrical_orders_are_named():
    """At 20 full steps/s (f_e = 5 Hz) a 500 Hz band holds 100 electrical orders; the detent's 48 f_e line
    at 240 Hz is a drive order, not "fixed".  The default stays 40 orders (the identification's evidence);
    the wave-generator orders keep their own limit, and a frequency between orders stays fixed."""
    from cosim.analysis.drive_orders import DriveFrequencies

    slow = DriveFrequencies(step_rate=20.0, microsteps=64)
    assert slow.order_of(240.0, 0.25) is None
    assert slow.order_of(240.0, 0.25, max_electrical=100) == "48 f_e"
    assert slow.order_of(242.5, 0.25, max_electrical=100) is None
    assert slow.order_of(200.0, 0.25) == slow.order_of(200.0, 0.25, max_electrical=100) == "40 f_e"
    assert slow.order_of(505.0, 0.25, max_electrical=100) is None


def test_attribution_caution_names_alternatives_turned_down_by_a_whole_record_test():
    """An added effect gets ``alternatives`` and a note when a candidate on a shared line passed the verified
    criterion, the held-out and the phase-lock tests and only a whole-record test turned it down, in the same
    round or before; not for a candidate rejected earlier in its tests, on other lines, or in a later round."""
    from cosim.correlation.report import attribution_cautions

    added = [{"label": "phase_current_offset", "signature_hz": [5.0, 15.0, 25.0], "round": 1}]
    rejected = [
        {"label": "torque_harmonic (K=4)", "signature_hz": [15.0, 25.0], "round": 1, "stage": "whole_record",
         "verified_dbic": -250.0, "reason": "the [5:20] Hz band rms error gets worse (-1.8 -> -2.9 dB)"},
        {"label": "torque_harmonic (K=2)", "signature_hz": [5.0, 15.0], "round": 1, "stage": "held_out",
         "verified_dbic": -90.0, "reason": "it explains 20 % of its residual on the held-out part"},
        {"label": "phase_gain_imbalance", "signature_hz": [10.0, 30.0], "round": 1, "stage": "whole_record",
         "verified_dbic": -20.0, "reason": "the whole-record NRMSE gets worse"},
        {"label": "torque_harmonic (K=3)", "signature_hz": [10.0, 20.0, 25.0], "round": 2, "stage": "whole_record",
         "verified_dbic": -9.0, "reason": "the whole-record NRMSE gets worse"},
    ]
    notes = attribution_cautions(added, rejected, tol_hz=0.1)
    assert [a["label"] for a in added[0]["alternatives"]] == ["torque_harmonic (K=4)"]
    assert len(notes) == 1 and "torque_harmonic (K=4)" in notes[0] and "-250.0" in notes[0]
    alone = [{"label": "phase_current_offset", "signature_hz": [5.0, 15.0, 25.0], "round": 1}]
    assert attribution_cautions(alone, rejected[1:], tol_hz=0.1) == [] and "alternatives" not in alone[0]
