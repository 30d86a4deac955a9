"""The correlation loop: residual, detection, candidates, fit, falsification (docs/correlation.md).

1. **Residual.**  The model runs from drive start to the end of the record at its operating
   point; it is aligned in time with the record by cross-correlation.
   **Hardware identification** (:mod:`cosim.correlation.identify`): the nominal parameters that shape
   the transfer to Tz (torque constant, flexspline stiffness and damping, detent) are fitted to the
   lines the nominal model already predicts, within their datasheet spreads, and kept only if they
   pass the same kind of falsification as an effect; each added line effect is then refitted jointly
   with them.
2. **Detect.**  A residual line stands above the record's running-median floor by the Rayleigh
   threshold of a family-wise false-alarm probability (:func:`spectral.detection_threshold`) and
   above the model by three noise amplitudes and 25 %.
3. **Candidates.**  Every effect of the catalogue (:mod:`cosim.correlation.effects`) says whether
   the residual shows its signature; its sensitivity runs give a fit and a predicted change of the
   information criterion (:mod:`cosim.correlation.criteria`, look-elsewhere term included).
4. **Falsify.**  The best candidate is verified by a full-length run and kept only if it passes
   every test of :mod:`cosim.correlation.falsify`: physical bounds, verified criterion on the fit
   window, the held-out rest of the record, phase lock to the drive, whole-record errors not
   worse, and its own check.  A candidate that fails is rejected with its reason.
5. Repeat while a residual remains that a candidate explains; report (:mod:`.report`).

The record is split: the fit uses its first part (``Settings.fit_window``, at most two thirds),
the rest is held out; the errors before and after are measured on the whole record.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import signal

import cosim.correlation.criteria as criteria
import cosim.correlation.falsify as falsify
import cosim.correlation.rivals as rivals
from cosim.analysis.drive_orders import DriveFrequencies
from cosim.analysis.records import LOAD_CHANNELS, Record, sidecar_warnings
from cosim.correlation.effects import Effect, Fit, Proposal, catalogue
from cosim.correlation.fit import clip_transfer, transfer_error_measured
from cosim.correlation.identify import HardwareIdentification, Identification
from cosim.correlation.operating import CONFIGURATIONS, SCENARIO_DIR, OperatingPoint, operating_overrides, unit_roles
from cosim.correlation.residual import Evaluation, Window
from cosim.correlation.runner import ModelRunner
from cosim.correlation.settings import Progress, Settings
from cosim.correlation.spectral import align_delay, detection_threshold, floor_psd, merge_lines, resonance_frequency
from cosim.errors import InputError
from cosim.model.scenario import load_scenario, use_fmu_dir

N_BROADBAND = 24  # log-spaced points of the line-free floor in the objective


@dataclass
class Accepted:
    """An effect or parameter update the loop kept."""

    proposal: Proposal
    fit: Fit
    delta_bic: float
    explained_fraction: float
    held_out_fraction: float
    round: int = 0  # the loop's round that kept it (0: not a round of the single-record loop)


MIN_RECORD_S = 2.0  # s: a fit window and a held-out part of at least 1 s each (a 1 s window resolves 5 Hz lines)
MIN_RECORD_SAMPLES = 256


def check_record_for_correlation(record: Record, t: np.ndarray, fs: float, model_rate: float) -> None:
    """Refuse, before any model run, a record a correlation cannot use, with the number that is wrong."""
    where = str(record.path)
    duration = len(t) / fs  # s: n samples cover n sampling intervals
    if len(t) < MIN_RECORD_SAMPLES or duration < MIN_RECORD_S:
        raise InputError(f"the record holds {len(t)} samples over {duration:.4g} s; a correlation needs at least "
                         f"{MIN_RECORD_S:g} s and {MIN_RECORD_SAMPLES} samples (a fit window and a held-out part)",
                         file=where)
    if fs > model_rate:
        raise InputError(f"the record is sampled at {fs:g} Hz, faster than the model's {model_rate:g} Hz (1 / step): "
                         f"resample it to at most {model_rate:g} Hz, or run the model with a smaller step "
                         "(--scenario with a smaller experiment.step)", file=where)


class Correlator:
    """One record against one model scenario; the context every effect is given."""

    def __init__(self, record: Record, scenario_path: Path | None = None, fmu_dir: Path | None = None,
                 settings: Settings | None = None, channel: str | None = None):
        self.rec = record
        self.s = settings or Settings()
        self.op = OperatingPoint.from_record(record)
        if scenario_path is None:
            if self.op.configuration not in CONFIGURATIONS:
                raise InputError(f"no built-in model for configuration {self.op.configuration!r}; pass --scenario",
                                 file=str(record.path.with_suffix(".toml")))
            scenario_path = SCENARIO_DIR / CONFIGURATIONS[self.op.configuration]
        self.scenario_path = Path(scenario_path)
        sc = load_scenario(self.scenario_path)
        if fmu_dir:
            use_fmu_dir(sc, Path(fmu_dir))
        self.scenario = sc
        self.roles = unit_roles(sc)
        self.name = record.path.name  # in a campaign's report (unique among its records: Campaign)
        chans = record.load_channels()
        if not chans:
            raise InputError(f"the record has no interface-load channel to compare with the model (a column "
                             f"named {', '.join(LOAD_CHANNELS)}); its columns: {', '.join(record.channels)}",
                             file=str(record.path))
        if channel:
            if channel not in chans:
                raise InputError(f"record has no channel {channel!r}", file=str(record.path))
            chans = {channel: chans[channel]}
        if "loads" not in self.roles:
            raise InputError("the scenario has no InterfaceLoads unit to compare with the record")
        self.channels = {ch: f"{self.roles['loads']}.{ch}" for ch in chans}
        self.primary = "Tz" if "Tz" in chans else next(iter(chans))
        self.fs = self.op.fs
        self.meas_full = dict(chans)
        self.t_full = self.rec.time - self.rec.time[0]
        n = len(self.t_full)
        check_record_for_correlation(record, self.t_full, self.fs, 1.0 / sc.experiment.step)
        want = int(round(self.s.fit_window * self.fs)) if self.s.fit_window else n
        self.fit_n = max(16, min(want, int(round(2 * n / 3))))
        x = self.meas_full[self.primary]
        self.win = {"fit": Window(x, self.fs, 0, self.fit_n), "held": Window(x, self.fs, self.fit_n, n),
                    "full": Window(x, self.fs, 0, n)}
        self.runner = ModelRunner(self.scenario_path, operating_overrides(self.op, self.roles), self.channels,
                                  self.op, fmu_dir=fmu_dir, workers=self.s.workers,
                                  scheduler=self.s.scheduler)
        self.drive = DriveFrequencies(self.op.step_rate, self.op.microsteps, int(self.nominal("motor", "rotor_teeth")),
                                      int(self.nominal("hd", "ratio")))
        w = self.win["fit"]
        self.s_threshold = detection_threshold(int(self.in_band(w.f).sum()), self.s.alpha)
        self.white_psd = (self.op.noise_floor_rms or 0.0) ** 2 / (self.fs / 2)
        self.transfer_eps = 0.03  # until measured (measure_transfer): the model-form floor of a line's transfer
        self.transfer_measured: float | None = None
        self.transfer_lines = 0
        self.delay = 0.0
        self.accepted: list[Accepted] = []
        self.identified: list[Identification] = []
        self.rejected: list[dict] = []
        self.tied: list[dict] = []  # candidates refused for a rival of the same round (cosim.correlation.rivals)
        self.notes: list[str] = []
        self.log: list[str] = []
        self.echo = None  # callable(str): progress lines as the loop goes (the command line prints them)
        for warning in sidecar_warnings(record):  # a misspelt key: the run uses the scenario's value
            self.note(warning)
        if 0.4 * self.fs < self.s.f_max:
            self.notes.append(f"the record is sampled at {self.fs:g} Hz: lines are compared up to 0.4 fs = "
                              f"{0.4 * self.fs:g} Hz only, not to the {self.s.f_max:g} Hz asked for (above 0.4 fs "
                              "the facility's anti-alias filter shapes the record); effects whose signature lies "
                              "above it cannot be seen")
        self.progress = None  # callable(Progress): one call per phase and round (the command line prints them)
        self._t0 = time.perf_counter()

    # --- parameters -----------------------------------------------------------------------
    def nominal(self, role: str, name: str) -> float:
        """The scenario's value of a parameter, else the FMU's start value (0 if it has none)."""
        unit = self.roles.get(role)
        if unit is None:
            return 0.0
        from cosim.fmi.description import scenario_nominal

        v = scenario_nominal(self.scenario, unit, name)
        try:
            return float(v) if v is not None else 0.0
        except (TypeError, ValueError):
            return 0.0

    def value(self, role: str, name: str, params: dict) -> float:
        key = f"{self.roles[role]}.{name}"
        return float(params[key]) if key in params else self.nominal(role, name)

    # --- windows, lines, floors -------------------------------------------------------------
    @property
    def f_hi(self) -> float:
        return min(self.s.f_max, 0.4 * self.fs)

    @property
    def tol_hz(self) -> float:
        return self.s.line_tol_bins * self.fs / self.fit_n

    def in_band(self, f: np.ndarray) -> np.ndarray:
        return (f >= self.s.f_min) & (f <= self.f_hi)

    def record_lines(self, freqs, part: str = "fit") -> np.ndarray:
        return self.win[part].lines(None, freqs)

    def model_lines(self, ev: Evaluation, freqs, part: str = "fit") -> np.ndarray:
        w = self.win[part]
        return w.lines(ev.on(w, self.primary), freqs)

    def line_floor(self, freqs, part: str = "fit") -> np.ndarray:
        return self.win[part].floor_at(freqs)

    def line_noise(self, freqs, part: str = "fit") -> np.ndarray:
        return 1.2 * self.line_floor(freqs, part)  # ~ Rayleigh scale of the floor

    def record_floor_psd(self, part: str = "fit") -> tuple[np.ndarray, np.ndarray]:
        w = self.win[part]
        return w.fp, w.pd

    def model_floor_psd(self, ev: Evaluation, part: str = "fit") -> tuple[np.ndarray, np.ndarray]:
        return floor_psd(ev.on(self.win[part], self.primary), self.fs)

    def broadband_points(self) -> np.ndarray:
        return np.geomspace(max(self.s.f_min, 2.0), self.f_hi, N_BROADBAND)

    def model_resonance(self, ev: Evaluation) -> float | None:
        fp, pm = self.model_floor_psd(ev)
        return resonance_frequency(fp, pm, hi=min(200.0, self.f_hi))

    def say(self, text: str) -> None:
        """Log a step of the loop (report ``log``), and echo it with the elapsed time and run count."""
        self.log.append(text)
        if self.echo is not None:
            self.echo(f"[{time.perf_counter() - self._t0:6.0f} s, {self.runner.runs:3d} runs] {text}")

    def best_change(self) -> tuple[float | None, str | None]:
        """The most negative verified dBIC of what was kept so far and what it was."""
        return best_kept(self.identified, self.accepted)

    def phase_done(self, phase: str, detail: str = "") -> None:
        """Tell :attr:`progress` that ``phase`` is done (run count, elapsed time, best dBIC so far)."""
        if self.progress is not None:
            best, label = self.best_change()
            self.progress(Progress(phase, self.runner.runs, time.perf_counter() - self._t0, best, label, detail))

    def output_body_resonance(self, ev: Evaluation) -> float | None:
        """Hz: ``sqrt(K / J_o) / 2 pi`` from the Harmonic Drive's stiffness, output inertia and load (a hump
        picked from a floor PSD can be a line's skirt); the model floor's hump when there is no such unit."""
        if "hd" in self.roles:
            k = self.value("hd", "stiffness", ev.params)
            j = self.value("hd", "output_inertia", ev.params) + self.value("hd", "load_inertia", ev.params)
            if k > 0 and j > 0:
                return math.sqrt(k / j) / (2 * math.pi)
        return self.model_resonance(ev)

    def note(self, text: str) -> None:
        if text not in self.notes:
            self.notes.append(text)
            self.say(text)

    # --- model runs -----------------------------------------------------------------------------
    @property
    def parallel(self) -> bool:
        """Prefetch runs beside a run the loop waits for (``Settings.prefetch`` with workers to fill)."""
        return self.s.prefetch and (self.s.workers > 1 or self.s.scheduler is not None)

    @property
    def full_s(self) -> float:
        """s: the whole record (a full-length run's length of record)."""
        return len(self.t_full) / self.fs

    @property
    def fit_s(self) -> float:
        """s: the fit window (a fit-window run's length of record)."""
        return self.fit_n / self.fs

    def evaluate(self, params: dict, align: bool = False, beside: list[dict] = ()) -> Evaluation:
        """A full-length run of ``params`` (the whole record) at the loop's alignment delay, or
        aligned anew (``align``: the evaluation keeps its own delay; the loop's is not changed).

        ``beside``: fit-window runs of these parameter sets made in the same batch (cached for a later
        :meth:`evaluate_many`)."""
        res = self.runner.run_many([params], self.full_s, [(v, self.fit_s) for v in beside])[0]
        delay = self.delay
        if align:
            m0 = self.runner.sample(res, self.t_full, 0.0)[self.primary]
            delay = align_delay(m0, self.meas_full[self.primary], self.fs)
        return Evaluation(params, self.runner.sample(res, self.t_full, delay), delay)

    def evaluate_many(self, variants: list[dict]) -> list[Evaluation]:
        """Fit-window runs of every variant (one batch of parallel runs)."""
        t = self.t_full[: self.fit_n]
        results = self.runner.run_many(variants, self.fit_s)
        return [Evaluation(v, self.runner.sample(r, t, self.delay), self.delay) for v, r in
                zip(variants, results, strict=True)]

    # --- detection and objective ---------------------------------------------------------------
    def residual_lines(self, ev: Evaluation, part: str = "fit") -> list[dict]:
        """Record lines above the detection threshold that the model misses (strongest first)."""
        w = self.win[part]
        thr = detection_threshold(int(self.in_band(w.f).sum()), self.s.alpha)
        peaks, _ = signal.find_peaks(w.a, distance=3)
        tol = self.s.line_tol_bins * w.bin_hz
        out = []
        for i in peaks:
            if not self.in_band(w.f[i : i + 1])[0] or w.a[i] < thr * w.fl[i]:
                continue
            fi = w.refine(i)
            model_amp = float(abs(self.model_lines(ev, [fi], part)[0]))
            if w.a[i] - model_amp > 3 * 1.2 * w.fl[i] and w.a[i] > 1.25 * model_amp:
                out.append({"freq_hz": fi, "amplitude": float(w.a[i]), "model": model_amp, "floor": float(w.fl[i]),
                            "order": self.line_order(fi, tol)})
        out.sort(key=lambda d: -(d["amplitude"] - d["model"]))
        return out[: self.s.max_lines]

    def line_order(self, f: float, tol: float) -> str | None:
        """The name of a record line as a drive order (:meth:`DriveFrequencies.order_of`), every electrical
        order of the band counted: the report's name of a line, not a decision (the identification's
        evidence keeps the default 40 orders).  A slow drive's high orders are the detent's and the
        micro-steps' harmonics, not facility tones."""
        f_e = self.drive.f_e
        top = max(40, math.ceil(self.f_hi / f_e)) if f_e > 0 else None
        return self.drive.order_of(f, tol, max_electrical=top)

    def strong_lines(self, part: str = "fit", count: int | None = None) -> list[float]:
        w = self.win[part]
        peaks, _ = signal.find_peaks(w.a, distance=3)
        band = self.in_band(w.f)
        cand = sorted(((w.a[i], w.refine(i)) for i in peaks if band[i] and w.a[i] >= self.s_threshold * w.fl[i]),
                      reverse=True)
        return [fr for _, fr in cand[: count or self.s.max_lines]]

    def comparison_lines(self, extra: list[float] = ()) -> list[float]:
        """The fixed line set of a round: strongest record lines, electrical orders above the
        threshold, and the given extra frequencies."""
        w = self.win["fit"]
        freqs = self.strong_lines()
        for n in range(1, int(self.f_hi / self.drive.f_e) + 1):
            i = int(round(n * self.drive.f_e / w.bin_hz))
            if i < len(w.a) and w.a[i] >= self.s_threshold * w.fl[i]:
                freqs.append(n * self.drive.f_e)
        freqs += [fr for fr in extra if self.s.f_min <= fr <= self.f_hi]
        return merge_lines(freqs, self.tol_hz)

    def line_residuals(self, ev: Evaluation, lines, model_lines=None, part: str = "fit") -> np.ndarray:
        """dB residuals of model vs record at the line set, regularised by the floor."""
        d = np.abs(self.record_lines(lines, part))
        m = np.abs(self.model_lines(ev, lines, part) if model_lines is None else model_lines)
        eps = self.line_floor(lines, part)
        return 20 * np.log10((m + eps) / (d + eps))

    def broadband_residuals(self, ev: Evaluation, model_floor=None, part: str = "fit") -> np.ndarray:
        fp, pd = self.record_floor_psd(part)
        pm = self.model_floor_psd(ev, part)[1] if model_floor is None else model_floor
        pts = self.broadband_points()
        return 10 * np.log10((np.interp(pts, fp, pm) + self.white_psd + 1e-30) / (np.interp(pts, fp, pd) + 1e-30))

    def objective(self, ev: Evaluation, lines, model_lines=None, model_floor=None, part: str = "fit") -> np.ndarray:
        """Residual vector (dB) of the information criterion: lines, then floor points."""
        return np.concatenate([self.line_residuals(ev, lines, model_lines, part),
                               self.broadband_residuals(ev, model_floor, part)])

    def line_off(self, ev: Evaluation, f0: float, rel: float = 0.03) -> bool:
        """The model's line at ``f0`` differs from the record's by more than ``rel`` and three noise
        amplitudes (either direction)."""
        d = abs(self.record_lines([f0])[0])
        m = abs(self.model_lines(ev, [f0])[0])
        return abs(d - m) > max(rel * d, 3 * float(self.line_noise([f0])[0]))

    def floor_excess(self, ev: Evaluation, part: str = "fit") -> dict:
        """Record floor above model floor + facility noise: rms (N.m) and half-power corner (Hz)."""
        fp, pdm = self.record_floor_psd(part)
        _, pmm = self.model_floor_psd(ev, part)
        band = self.in_band(fp)
        e = np.where(band, np.maximum(pdm - pmm - self.white_psd, 0.0), 0.0)
        total = float(e.sum() * (fp[1] - fp[0]))
        above = fp[band][e[band] >= e[band].max() / 2] if e[band].max() > 0 else np.array([])
        return {"rms": math.sqrt(max(total, 0.0)), "corner": float(above.max()) if len(above) else 50.0}

    def floor_excess_band(self, ev: Evaluation, part: str = "fit", db: float = 3.0) -> tuple[float, float] | None:
        """Widest run of broadband points where the record's floor exceeds the model's (with the
        facility's noise) by more than ``db``; None when no run of three points does."""
        r = -self.broadband_residuals(ev, part=part)
        pts = self.broadband_points()
        best, start = None, None
        for i, above in enumerate(list(r > db) + [False]):
            if above and start is None:
                start = i
            elif not above and start is not None:
                if i - start >= 3 and (best is None or i - start > best[1] - best[0]):
                    best = (start, i)
                start = None
        return None if best is None else (float(pts[best[0]]), float(pts[best[1] - 1]))

    def measure_transfer(self, cur: Evaluation) -> int:
        """Set :attr:`transfer_eps`, the model's gain error on the strong lines it does predict (not the
        residual lines it misses, :func:`cosim.correlation.fit.transfer_error`); returns the line count."""
        missing = [r["freq_hz"] for r in self.residual_lines(cur)]
        strong = [f for f in self.strong_lines(count=16) if all(abs(f - g) > self.tol_hz for g in missing)]
        d, m, fl = np.abs(self.record_lines(strong)), np.abs(self.model_lines(cur, strong)), self.line_floor(strong)
        self.transfer_measured, self.transfer_lines = transfer_error_measured(d, m, fl)
        self.transfer_eps = clip_transfer(self.transfer_measured)
        meas = "none of them stands 10x above the floor in both" if self.transfer_measured is None else \
            f"measured {100 * self.transfer_measured:.1f} % over {self.transfer_lines}"
        self.say(f"transfer-path error from the {len(strong)} strong lines the model predicts: "
                 f"{100 * self.transfer_eps:.1f} % ({meas})")
        return len(strong)

    # --- the loop -----------------------------------------------------------------------------
    def candidates(self) -> list[Effect]:
        """Effects of the catalogue not yet accepted or rejected whose unit is in the scenario."""
        tried = {a.proposal.effect.label() for a in self.accepted} | {r["label"] for r in self.rejected}
        return [e for e in catalogue(self.s.bearing) if e.role in self.roles and e.label() not in tried]

    def run(self) -> Evaluation:
        """Run the loop; returns the final model's full-length evaluation."""
        s = self.s
        # the identification's sensitivity runs do not depend on the baseline: they fill the workers beside it
        cur = self.evaluate({}, align=True, beside=HardwareIdentification().sensitivity_variants(self, {})
                            if s.identify and self.parallel else [])
        self.delay = cur.delay
        self.baseline = cur
        self.say(f"baseline model aligned with delay {self.delay * 1e3:.3f} ms; fit window "
                        f"{self.fit_n / self.fs:.2f} s, held out {(len(self.t_full) - self.fit_n) / self.fs:.2f} s")
        self.phase_done("baseline", f"delay {self.delay * 1e3:.3f} ms")
        if s.identify:
            # the transfer from every effect to Tz depends on these: identify them before any effect is fitted
            cur, ident = HardwareIdentification().run(self, cur)
            if ident is not None:
                self.identified.append(ident)
                self.delay = cur.delay
            self.phase_done("identification", f"{len(ident.after)} parameter(s) corrected" if ident is not None
                            else "no parameter corrected")
        count = self.measure_transfer(cur)
        self.phase_done("transfer error", f"{100 * self.transfer_eps:.1f} % from {count} lines")
        k_total = 0
        self.initial_residual = None
        for rnd in range(1, s.max_rounds + 1):
            residual = self.residual_lines(cur)
            if self.initial_residual is None:
                self.initial_residual = residual
            lines = self.comparison_lines([r["freq_hz"] for r in residual])
            r_cur = self.objective(cur, lines)
            options = self._options(cur, residual, lines, r_cur, k_total)
            for dbic, prop, _ in options:
                self.say(f"round {rnd}: candidate {prop.effect.label()} predicted dBIC {dbic:+.1f}"
                                f"{f' (searched {prop.searched})' if prop.searched > 1 else ''}, signature "
                                f"{[round(x, 3) for x in prop.signature]} Hz")
            accepted = None
            for i, (dbic_pred, prop, fit) in enumerate(options[: s.max_verified]):
                if dbic_pred > -s.bic_threshold:
                    break
                if self.was_rejected(prop.effect.label()):  # refused with a rival it could not be told from
                    continue
                accepted = rivals.against_tied(self, rnd, self._verify(rnd, prop, fit, cur, lines, r_cur, k_total))
                rival = rivals.rival(self, options, i) if accepted is not None else None
                if rival is not None:  # a candidate as good on the same lines: verified too, then decided
                    _, rprop, rfit = rival
                    accepted = rivals.settle_tie(self, rnd, accepted, self._verify(rnd, rprop, rfit, cur, lines,
                                                                                    r_cur, k_total))
                if accepted is not None:
                    break
            best_pred = f"best predicted dBIC {options[0][0]:+.1f} ({options[0][1].effect.label()})" if options \
                else "no candidate matches the residual"
            summary = f"{len(options)} candidate(s), {best_pred}"
            if accepted is None:
                self.phase_done(f"round {rnd}", f"{summary}; nothing kept")
                if options and options[0][0] > -s.bic_threshold:
                    self.say(f"round {rnd}: no candidate pays for its parameters (best predicted dBIC "
                                    f"{options[0][0]:+.1f} > -{s.bic_threshold})")
                elif not options:
                    self.say(f"round {rnd}: no candidate matches the residual")
                if not any(o[0] <= -s.bic_threshold for o in options):
                    break
                continue
            acc, ev = accepted
            self.say(f"round {rnd}: {'corrected' if acc.proposal.update else 'added'} {acc.proposal.effect.label()}")
            self.accepted.append(acc)
            self.delay = ev.delay
            k_total += acc.fit.k
            cur = ev
            if s.identify:
                # the effect's own lines carry the transfer near a resonance: refit it with the hardware
                cur, ident = HardwareIdentification().joint(self, cur, acc)
                if ident is not None:
                    self.identified.append(ident)
                    self.delay = cur.delay
            self.phase_done(f"round {rnd}", f"{summary}; kept {acc.proposal.effect.label()}")
        self.final = cur
        return cur

    def was_rejected(self, label: str) -> bool:
        return any(r["label"] == label for r in self.rejected)

    def _options(self, cur, residual, lines, r_cur, k_total) -> list[tuple[float, Proposal, Fit]]:
        props = []
        for eff in self.candidates():
            prop = eff.propose(self, cur, residual)
            if prop is not None:
                props.append((prop, eff.variants(self, prop, cur)))
        flat = [v for _, vs in props for v in vs]
        evs = self.evaluate_many(flat) if flat else []
        options, i = [], 0
        for prop, vs in props:
            fit = prop.effect.fit(self, prop, cur, evs[i:i + len(vs)], lines)
            i += len(vs)
            if fit is None:
                continue
            dbic = criteria.delta_bic(fit.predicted, r_cur, k_total + fit.k, k_total, prop.searched)
            options.append((dbic, prop, fit))
        # an effect waits while one it must come after is a live candidate of this round
        live = {p.effect.label() for d, p, _ in options if d <= -self.s.bic_threshold}
        options = [o for o in options if not live.intersection(o[1].effect.after)]
        options.sort(key=lambda o: o[0])
        return options

    def _joint_variants(self, prop: Proposal, fit: Fit) -> list[dict]:
        """The sensitivity runs of the joint refit that follows an accepted effect (:meth:`HardwareIdentification.
        joint`): they depend on the candidate's parameters only, so they run beside its verification run (the
        other workers would idle).  A cache warm-up: the refit asks for its own runs and finds them here."""
        if not (self.s.identify and self.parallel) or \
                prop.effect.coordinates(self, {**fit.params, **prop.fixed}) is None:
            return []
        after = Evaluation(fit.params, {}, self.delay)  # what the variants read of it: its parameters
        return HardwareIdentification().sensitivity_variants(self, fit.params) + \
            prop.effect.variants(self, prop, after)

    def _verify(self, rnd, prop, fit, cur, lines, r_cur, k_total):
        """Refine, verify by a full-length run and falsify; the accepted effect or None."""
        eff = prop.effect
        fit = eff.refine(self, prop, fit, cur, lines)
        reason = falsify.out_of_bounds(eff.bounds(self), fit.values)
        ev, dbic, stage = None, None, "bounds"  # stage: the test that rejects it (report: attribution cautions)
        if reason is None:
            stage = "verification"
            # an effect that is not locked to the drive (a mount) also shifts the phase of every line:
            # the alignment delay, a nuisance parameter of the facility's chain, is estimated anew
            ev = self.evaluate(fit.params, align=not eff.locked, beside=self._joint_variants(prop, fit))
            dbic = criteria.delta_bic(self.objective(ev, lines), r_cur, k_total + fit.k, k_total, prop.searched)
            reason = None if dbic <= -self.s.bic_threshold else \
                f"verified dBIC {dbic:+.1f} does not pay for its {fit.k} parameters"
        if reason is None:
            stage = "held_out"
            frac, held = falsify.held_out(self, prop, cur, ev, lines)
            reason = falsify.held_out_reason(frac, held, self.s.held_out_ratio)
        if reason is None and eff.locked:
            stage = "phase_lock"
            reason = falsify.phase_lock_reason(self, prop, cur, self.s.min_phase_coherence)
        if reason is None:
            stage = "whole_record"
            reason = falsify.whole_record_reason(self, cur, ev, eff.nrmse_test)
        if reason is None:
            stage = "effect_check"
            reason = eff.check(self, prop, fit, cur, ev)
        if reason is not None:
            self.rejected.append({"label": eff.label(), "name": eff.name, "values": fit.values, "reason": reason,
                                  "signature_hz": [float(x) for x in prop.signature], "round": rnd,
                                  "stage": stage, "verified_dbic": dbic})
            self.say(f"round {rnd}: {eff.label()} {_short(fit.values)} rejected: {reason}")
            return None
        self.say(f"round {rnd}: {eff.label()} {_short(fit.values)} passes its tests (verified dBIC {dbic:+.1f}; "
                 f"explains {100 * frac:.0f} % of its residual in the fit window, {100 * held:.0f} % held out)")
        return Accepted(prop, fit, dbic, frac, held, rnd), ev


def best_kept(identified: list[Identification], accepted: list[Accepted]) -> tuple[float | None, str | None]:
    """The most negative verified dBIC among kept hardware identifications and effects, and what it was."""
    kept = [(i.delta_bic, "hardware identification") for i in identified]
    kept += [(a.delta_bic, a.proposal.effect.label()) for a in accepted]
    return min(kept, key=lambda k: k[0]) if kept else (None, None)


def _short(values: dict) -> str:
    return "{" + ", ".join(f"{k} = {v:.4g}" for k, v in values.items()) + "}"
