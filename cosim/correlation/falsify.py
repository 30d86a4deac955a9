"""Falsification tests: before it is kept, a candidate must predict what it was not fitted on.

Each test returns None when the candidate passes, else the reason it fails (it goes into the
report's ``log`` and ``rejected`` list):

- :func:`out_of_bounds` -- every fitted value inside its physical range (a torque harmonic is a few
  percent of the holding torque, an offset a fraction of the peak current);
- :func:`held_out` / :func:`held_out_reason` -- fitted on the first part of the record, the effect
  must explain at least ``ratio`` of the same share of the residual on the held-out rest;
- :func:`phase_lock_reason` -- a drive-locked effect's residual lines keep their phase, referred to
  drive start, from segment to segment of the record; a facility tone near a drive order drifts
  by ``2 pi delta T`` per segment of length T, a segment long enough to resolve the signature
  lines (:func:`segment_length`);
- :func:`whole_record_reason` -- the whole-record errors (log-spectral distance, NRMSE, every band's
  rms error) do not get worse.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from cosim.correlation.spectral import complex_lines, phase_coherence

if TYPE_CHECKING:
    from cosim.correlation.effects import Proposal
    from cosim.correlation.loop import Correlator
    from cosim.correlation.residual import Evaluation

ON_BOUND = 0.005         # a value within this share of its range from a bound is on the bound
MIN_EXPLAINED = 0.5      # share of its own residual an effect must explain (fit window and held out)
MIN_SEGMENT_S = 2.0     # s: shorter segments cannot separate the lines of a round
# bins: half-width of the flat-top window's main lobe down to -60 dB (scipy.signal.windows.flattop):
# a segment must hold this many bins between a signature line and its neighbour, or 0 Hz, for the
# line's phase in the segment to be its own and not its neighbour's leakage
FLATTOP_LOBE_BINS = 4.6
LSD_TOLERANCE_DB = 0.25  # dB: whole-record log-spectral distance may not rise by more
NRMSE_TOLERANCE = 0.02  # relative rise of the whole-record NRMSE allowed
BAND_TOLERANCE_DB = 1.0  # dB: a band's |rms error| may not rise by more
BAND_FLIP_DB = 3.0       # dB: a band that flips from under- to over-prediction must stay within this
BAND_MATERIAL = 0.01     # a band's error counts when its error power grows by 1 % of the record's power


def out_of_bounds(bounds: dict[str, tuple[float, float]], values: dict) -> str | None:
    """Every value strictly inside its physical range; one on a bound (a bounded fit that hit it) is
    not identified by the record.  An amplitude may be 0 (its lower bound): the criterion rejects it."""
    for name, (lo, hi) in bounds.items():
        v = values.get(name)
        if v is None:
            continue
        if not lo <= v <= hi:
            return f"{name} = {v:.4g} is outside its physical range [{lo:.4g}, {hi:.4g}]"
        edge = ON_BOUND * (hi - lo)
        if (v - lo < edge and lo != 0.0) or hi - v < edge:
            return f"{name} = {v:.4g} sits on a bound of its physical range [{lo:.4g}, {hi:.4g}]: not identified"
    return None


def held_out(ctx: Correlator, prop: Proposal, before: Evaluation, after: Evaluation,
             lines: list[float]) -> tuple[float, float]:
    """Share of the residual the candidate explains on the fit window and on the held-out part.

    Drive-locked line effects: complex (phase-aligned) error on their signature lines.  Others:
    sum of squares of the objective (lines and floor points, dB).
    """
    out = []
    for part in ("fit", "held"):
        if prop.effect.locked and prop.signature:
            d = ctx.record_lines(prop.signature, part)
            e0 = float(np.sum(np.abs(d - ctx.model_lines(before, prop.signature, part)) ** 2))
            e1 = float(np.sum(np.abs(d - ctx.model_lines(after, prop.signature, part)) ** 2))
        else:
            e0 = float(np.sum(ctx.objective(before, lines, part=part) ** 2))
            e1 = float(np.sum(ctx.objective(after, lines, part=part) ** 2))
        out.append(1.0 - e1 / e0 if e0 > 0 else 0.0)
    return out[0], out[1]


def held_out_reason(fit_frac: float, held_frac: float, ratio: float) -> str | None:
    if fit_frac < MIN_EXPLAINED:
        return (f"it explains {100 * fit_frac:.0f} % of its own residual in the fit window (< "
                f"{100 * MIN_EXPLAINED:.0f} %): not the explanation of those lines")
    if held_frac < ratio * fit_frac:
        return (f"it explains {100 * held_frac:.0f} % of its residual on the held-out part against "
                f"{100 * fit_frac:.0f} % in the fit window: it does not carry")
    if held_frac < MIN_EXPLAINED:  # nor is one that leaves most of it on the part it was not fitted on
        return (f"it explains {100 * held_frac:.0f} % of its own residual on the held-out part (< "
                f"{100 * MIN_EXPLAINED:.0f} %): not the explanation of those lines")
    return None


def phase_lock_reason(ctx: Correlator, prop: Proposal, before: Evaluation, min_coherence: float) -> str | None:
    """Coherence of the residual (record - model before) at the signature lines across segments."""
    n = len(ctx.t_full)
    sig = prop.signature
    seg_s = segment_length(sig)
    k = min(4, int(n / ctx.fs / seg_s))
    if k < 2 or not sig:
        ctx.note(f"phase lock of {prop.effect.label()} not evaluated: its lines {[round(f, 3) for f in sig]} Hz "
                 f"need segments of {seg_s:.1f} s to be told from each other and from 0 Hz, and the record holds "
                 f"fewer than two (it relies on the held-out test)")
        return None
    x, m = ctx.meas_full[ctx.primary], before.model[ctx.primary]
    seg = n // k
    z = []
    for j in range(k):
        a, b = j * seg, (j + 1) * seg
        z.append(complex_lines(x[a:b], ctx.fs, sig, a / ctx.fs) - complex_lines(m[a:b], ctx.fs, sig, a / ctx.fs))
    coh = phase_coherence(z)
    if coh < min_coherence:
        return (f"its residual lines are not phase-locked to the drive (coherence {coh:.2f} over {k} segments, "
                f"< {min_coherence}): a tone that is not a drive order")
    return None


def segment_length(signature: list[float]) -> float:
    """s: the shortest segment in which every signature line's phase can be measured.

    The flat-top window's main lobe spans ``FLATTOP_LOBE_BINS`` bins either side of a line, a bin
    being ``1 / T`` for a segment of length T: two lines ``df`` apart, or a line at ``f`` and the
    mean removed at 0 Hz, are apart when ``T >= FLATTOP_LOBE_BINS / df``.  Below that, a segment's
    phase at one line is mostly its neighbour's leakage, and a drive-locked line's phase wanders
    from segment to segment as a facility tone's would.  Never shorter than ``MIN_SEGMENT_S``.
    """
    f = sorted(x for x in signature if x > 0)
    if not f:
        return MIN_SEGMENT_S
    gaps = [f[0]] + [b - a for a, b in zip(f, f[1:], strict=False) if b > a]
    return max(MIN_SEGMENT_S, FLATTOP_LOBE_BINS / min(gaps))


def whole_record_reason(ctx: Correlator, before: Evaluation, after: Evaluation, nrmse_test: bool = True,
                        band_test: bool = True) -> str | None:
    """None if no whole-record error gets worse (the NRMSE only where ``nrmse_test``:
    :attr:`cosim.correlation.effects.Effect.nrmse_test`; the bands' rms only where ``band_test``,
    see :func:`band_error_reason` for the test of a parameter correction)."""
    from cosim.correlation.report import errors

    eb = errors(ctx, before)[ctx.primary]
    ea = errors(ctx, after)[ctx.primary]
    if ea["log_spectral_distance_db"] > eb["log_spectral_distance_db"] + LSD_TOLERANCE_DB:
        return (f"the whole-record log-spectral distance gets worse ({eb['log_spectral_distance_db']:.2f} -> "
                f"{ea['log_spectral_distance_db']:.2f} dB)")
    if nrmse_test and ea["nrmse"] > eb["nrmse"] * (1 + NRMSE_TOLERANCE):
        return f"the whole-record NRMSE gets worse ({eb['nrmse']:.3f} -> {ea['nrmse']:.3f})"
    if not band_test:
        return None
    total = sum(eb["band_record_power"])
    for (lo, hi), b, a, pd, pb, pa in zip(ea["bands_hz"], eb["band_rms_error_db"], ea["band_rms_error_db"],
                                          eb["band_record_power"], eb["band_model_power"], ea["band_model_power"],
                                          strict=True):
        flip = b * a < 0 and abs(a) > BAND_FLIP_DB
        # material: the band's error power grows by more than 1 % of the record's power in all bands
        material = abs(pa - pd) - abs(pb - pd) > BAND_MATERIAL * total
        if (abs(a) > abs(b) + BAND_TOLERANCE_DB or flip) and material:
            return f"the [{lo:g}:{hi:g}] Hz band rms error gets worse ({b:+.1f} -> {a:+.1f} dB)"
    return None


def band_error_reason(ctx: Correlator, before: Evaluation, after: Evaluation) -> str | None:
    """None if the error power ``|model - record|^2`` (aligned time series) grows in no band by more than
    ``BAND_TOLERANCE_DB`` and ``BAND_MATERIAL`` of the record's power.

    The test of a correction of nominal parameters: the band-rms test of :func:`whole_record_reason`
    compares powers, and a model that still lacks a record's line (an effect not yet fitted) looks
    worse there whenever a correct update lowers a neighbouring line it does predict.  The error
    power is what a correction must not increase.
    """
    from cosim.analysis.spectra import DEFAULT_BANDS, power_spectral_density

    d = ctx.meas_full[ctx.primary]
    fp, pd = power_spectral_density(d, ctx.fs, resolution=0.5)
    _, eb = power_spectral_density(before.model[ctx.primary] - d, ctx.fs, resolution=0.5)
    _, ea = power_spectral_density(after.model[ctx.primary] - d, ctx.fs, resolution=0.5)
    total = float(pd[ctx.in_band(fp)].sum())
    for lo, hi in DEFAULT_BANDS:
        sel = (fp >= lo) & (fp < min(hi, 0.4 * ctx.fs))
        b, a = float(eb[sel].sum()), float(ea[sel].sum())
        if a > b * 10 ** (BAND_TOLERANCE_DB / 10) and a - b > BAND_MATERIAL * total:
            return (f"the [{lo:g}:{hi:g}] Hz band's error power grows ({10 * np.log10(b / total + 1e-30):+.1f} -> "
                    f"{10 * np.log10(a / total + 1e-30):+.1f} dB of the record's power)")
    return None
