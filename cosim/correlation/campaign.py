"""Joint correlation of a test campaign: several records of one hardware (``cosim correlate A.csv B.csv -o DIR``).

A campaign records one SADM at several operating points.  One record cannot tell an order-locked
effect from a fixed tone, nor a line on the output-body resonance from a larger effect; several
records of the same hardware can, if one model must explain them all.  The campaign keeps one
:class:`cosim.correlation.loop.Correlator` per record (its operating point, drive time, alignment
delay, windows and model runner: what is per record) and makes every decision once, for all:

- **shared**: the hardware's parameter updates, the effects and their sizes (one parameter set,
  ``cur.params``, the same in every record's evaluation);
- **hardware identification** (:mod:`.identify`, ``stage_many``): the records' weighted line
  residuals are stacked into one fit of the shared parameters, with one facility-delay nuisance per
  record; after an effect is accepted its coordinates are refitted jointly with the hardware on the
  same stacked evidence (each record's effect lines included), as a single-record correlation does;
- **candidates** are proposed from any record; a line effect is then fitted on every record whose
  band holds its signature, at that record's orders (:meth:`cosim.correlation.effects.Effect.at`),
  and its values chosen in another record (a bearing order) are taken as they are;
- **joint fit**: each record's fit gives the effect's linear coordinates ``theta_j`` with a
  covariance ``C_j``: the hardware's parameters left open (marginalised over their prior on the
  identification's evidence, :meth:`HardwareIdentification.effect_cov`: a line on the output-body
  resonance is only as certain as the stiffness and damping that place it), plus the record's
  transfer-path error ``eps_j^2 theta theta^T``;
  the shared coordinates are ``(sum C_j^-1)^-1 sum C_j^-1 theta_j``, and their statistical
  covariance is scaled by the Birge ratio ``chi^2 / dof`` where that exceeds 1 (records that disagree
  widen the interval instead of being averaged away).  Floor effects combine their values the same
  way (in ``ln`` for positive sizes);
- **criterion**: :func:`cosim.correlation.criteria.joint_delta_bic` over the records' objectives,
  each record's objective holding the effect's own lines at its operating point (a line it predicts
  where the record has none counts against it);
- **falsification**: physical bounds at every operating point; on the records whose residual shows
  the signature, the shares explained in the fit window and held out (their mean over those records:
  a record whose transfer the shared hardware does not yet describe is explained less by the shared
  size, and the joint refit after an acceptance corrects the hardware), each such record's residual
  reduced in both parts, the phase lock and the effect's own check; on every record the whole-record
  errors may not get worse.  An effect must explain each record at its own operating point.

Left out of the campaign: the chord-step refinement of a line effect (:meth:`Effect.refine`) before
its verification; the joint refit with the hardware that follows an acceptance refines it.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import cosim.correlation.criteria as criteria
import cosim.correlation.falsify as falsify
from cosim.analysis.records import Record
from cosim.correlation.effects import Effect, Fit, LineEffect, Proposal
from cosim.correlation.identify import HardwareIdentification, Identification
from cosim.correlation.loop import Accepted, Correlator, _short, best_kept
from cosim.correlation.residual import Evaluation
from cosim.correlation.runner import run_batch
from cosim.correlation.settings import Progress, Settings
from cosim.correlation.spectral import merge_lines
from cosim.errors import InputError

PPP_ITERATIONS = 5  # fixed-point steps of a mean whose covariance is relative to it (converges in 2-3)


@dataclass
class Candidate:
    """An effect as the campaign fits it: one proposal and own fit per record, and the joint fit."""

    effect: Effect
    props: list[Proposal | None]   # per record (None: not fitted on that record)
    shown: list[bool]              # the record's own residual shows the signature (falsified there)
    fits: list[Fit | None]         # each record's own fit
    lines: list[list[float]]       # each record's line set (the round's, with the effect's lines)
    r_cur: list[np.ndarray]        # each record's objective before, on its line set
    fit: Fit                       # the joint fit
    searched: int = 1
    predicted: list[np.ndarray] = field(default_factory=list)


def combine(estimates: list[np.ndarray], covs: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, float]:
    """Inverse-covariance mean of several estimates of one vector, its covariance and the Birge ratio.

    Parameters
    ----------
    estimates : (q,) each.
    covs : (q, q) each, the full uncertainty of each estimate.

    Returns
    -------
    tuple
        ``(mean, cov, ratio)``: ``cov = (sum C_j^-1)^-1`` and ``ratio = chi^2 / dof`` of the estimates
        about the mean (``dof = q (M - 1)``; 1 with one estimate).  A ratio above 1 says the estimates
        disagree beyond their covariances (PDG's scale factor: the caller widens by it).
    """
    q = len(estimates[0])
    infos = [np.linalg.pinv(np.asarray(c, dtype=float) + 1e-30 * np.eye(q)) for c in covs]
    w = sum(infos)
    mean = np.linalg.pinv(w) @ sum(i @ np.asarray(e, dtype=float) for i, e in zip(infos, estimates, strict=True))
    chi2 = sum(float((e - mean) @ i @ (e - mean)) for i, e in zip(infos, estimates, strict=True))
    dof = q * (len(estimates) - 1)
    return mean, np.linalg.pinv(w), (chi2 / dof if dof > 0 else 1.0)


def record_names(paths: list[Path]) -> list[str]:
    """How the records of a campaign are named in its report: each file's name, or, where two share it
    (``day1/run.csv``, ``day2/run.csv``), as many of its parent folders as tell them apart."""
    depth = 1
    while True:
        names = ["/".join(p.parts[-depth:]) for p in paths]
        if len(set(names)) == len(names) or depth >= max(len(p.parts) for p in paths):
            return names
        depth += 1


class Campaign:
    """Several records of one hardware against one model scenario, correlated jointly (module docstring)."""

    def __init__(self, records: list[Record], scenario_path: Path | None = None, fmu_dir: Path | None = None,
                 settings: Settings | None = None):
        if len(records) < 2:
            raise InputError("a test campaign needs at least two records (one record: a correlation of its own)")
        paths = [r.path.resolve() for r in records]
        dup = next((r.path for r, p in zip(records, paths, strict=True) if paths.count(p) > 1), None)
        if dup is not None:
            raise InputError("the record is given twice", file=str(dup))
        self.s = settings or Settings()
        self.members = [Correlator(r, scenario_path, fmu_dir, self.s) for r in records]
        for m, name in zip(self.members, record_names([r.path for r in records]), strict=True):
            m.name = name
        first = self.members[0]
        for m in self.members[1:]:
            if m.scenario_path.resolve() != first.scenario_path.resolve():
                raise InputError(f"its model is {m.scenario_path.name} (configuration {m.op.configuration!r}), that of "
                                 f"{first.name} is {first.scenario_path.name} ({first.op.configuration!r}): a "
                                 "campaign is one hardware and one model scenario (pass --scenario)",
                                 file=str(m.rec.path))
            if m.primary != first.primary:
                raise InputError(f"its primary channel is {m.primary!r}, that of {first.name} "
                                 f"{first.primary!r}",
                                 file=str(m.rec.path))
            m.runner.share_executor(first.runner)
        self.accepted: list[Accepted] = []
        self.identified: list[Identification] = []
        self.rejected: list[dict] = []
        self.contradictions: list[dict] = []
        self.log: list[str] = []
        self.echo = None      # callable(str): progress lines (the command line prints them)
        self.progress = None  # callable(Progress): one call per phase and round
        self._t0 = time.perf_counter()
        for m in self.members:
            m.initial_residual = None
            m.echo = self._forward(m)

    # --- bookkeeping --------------------------------------------------------------------------
    def _forward(self, m: Correlator):
        def echo(line: str) -> None:
            if self.echo is not None:
                self.echo(f"{m.name}: {line}")
        return echo

    @property
    def runs(self) -> int:
        return sum(m.runner.runs for m in self.members)

    def say(self, text: str) -> None:
        self.log.append(text)
        if self.echo is not None:
            self.echo(f"[{time.perf_counter() - self._t0:6.0f} s, {self.runs:3d} runs] campaign: {text}")

    def phase_done(self, phase: str, detail: str = "") -> None:
        if self.progress is not None:
            best, label = best_kept(self.identified, self.accepted)
            self.progress(Progress(phase, self.runs, time.perf_counter() - self._t0, best, label, detail))

    def close(self) -> None:
        for m in self.members:
            m.runner.close()

    def evaluate_all(self, params: dict, align: bool = False) -> list[Evaluation]:
        """Full-length runs of ``params`` on every record, in one batch."""
        run_batch([(m.runner, params, m.full_s) for m in self.members])
        return [m.evaluate(params, align=align) for m in self.members]

    # --- the loop -------------------------------------------------------------------------------
    def run(self) -> list[Evaluation]:
        """Run the joint loop; returns each record's final full-length evaluation."""
        s, hw = self.s, HardwareIdentification()
        beside = [(m.runner, v, m.fit_s) for m in self.members for v in hw.sensitivity_variants(m, {})] \
            if s.identify and self.members[0].parallel else []
        run_batch([(m.runner, {}, m.full_s) for m in self.members] + beside)
        cur = []
        for m in self.members:
            ev = m.evaluate({}, align=True)
            m.delay, m.baseline = ev.delay, ev
            m.say(f"baseline model aligned with delay {m.delay * 1e3:.3f} ms; fit window {m.fit_n / m.fs:.2f} s, "
                  f"held out {(len(m.t_full) - m.fit_n) / m.fs:.2f} s")
            cur.append(ev)
        self.phase_done("baseline", f"{len(self.members)} records")
        if s.identify:
            cur = self._identify(cur)
            self.phase_done("identification", f"{len(self.identified[0].after)} shared parameter(s) corrected"
                            if self.identified else "no parameter corrected")
        for m, c in zip(self.members, cur, strict=True):
            m.measure_transfer(c)
        self.phase_done("transfer error", ", ".join(f"{100 * m.transfer_eps:.1f} %" for m in self.members))
        k_total = 0
        for rnd in range(1, s.max_rounds + 1):
            residual = [m.residual_lines(c) for m, c in zip(self.members, cur, strict=True)]
            for m, r in zip(self.members, residual, strict=True):
                if m.initial_residual is None:
                    m.initial_residual = r
            lines = [m.comparison_lines([r["freq_hz"] for r in res]) for m, res in zip(self.members, residual,
                                                                                        strict=True)]
            options = self._options(cur, residual, lines, k_total)
            for dbic, c in options:
                self.say(f"round {rnd}: candidate {c.effect.label()} predicted joint dBIC {dbic:+.1f}, shown by "
                         f"{sum(c.shown)} of {len(self.members)} records")
            accepted = None
            for dbic_pred, cand in options[: s.max_verified]:
                if dbic_pred > -s.bic_threshold:
                    break
                accepted = self._verify(rnd, cand, cur, k_total)
                if accepted is not None:
                    break
            for dbic_pred, cand in options:
                if dbic_pred > -s.bic_threshold:  # not verified: it does not pay on the joint evidence
                    self._disagreement(rnd, cand, f"predicted joint dBIC {dbic_pred:+.1f} does not pay for its "
                                                  f"{cand.fit.k} parameters")
            summary = (f"{len(options)} candidate(s), best predicted dBIC {options[0][0]:+.1f} "
                       f"({options[0][1].effect.label()})") if options else "no candidate matches the residual"
            if accepted is None:
                self.phase_done(f"round {rnd}", f"{summary}; nothing kept")
                if not any(o[0] <= -s.bic_threshold for o in options):
                    self.say(f"round {rnd}: no candidate pays for its parameters on the joint evidence")
                    break
                continue
            accs, evs = accepted
            self.accepted.append(accs[0])
            for m, a, ev in zip(self.members, accs, evs, strict=True):
                m.accepted.append(a)
                m.delay = ev.delay
            k_total += accs[0].fit.k
            cur = evs
            if s.identify:  # the effect's own lines carry the transfer near a resonance: refit with the hardware
                cur = self._identify(cur, accs)
            self.phase_done(f"round {rnd}", f"{summary}; kept {accs[0].proposal.effect.label()}")
        for m, c in zip(self.members, cur, strict=True):
            m.final = c
        self.final = cur
        return cur

    # --- hardware identification ------------------------------------------------------------------
    def _identify(self, cur: list[Evaluation], accs: list[Accepted] | None = None) -> list[Evaluation]:
        """The hardware identification stage on all the records at once (before any effect), or the joint
        refit of an accepted effect with the hardware (``accs``): one parameter set, each record's lines and
        delay (:meth:`cosim.correlation.identify.HardwareIdentification.stage_many`)."""
        if accs is not None and accs[0].proposal.effect.coordinates(
                self.members[0], {**cur[0].params, **accs[0].proposal.fixed}) is None:
            return cur
        evs, idents = HardwareIdentification().stage_many(self.members, cur, accs, say=self.say)
        if idents is None:
            return cur
        for m, ev, ident in zip(self.members, evs, idents, strict=True):
            m.identified.append(ident)
            m.delay = ev.delay
        self.identified.append(idents[0])
        return evs

    # --- candidates -------------------------------------------------------------------------------
    def _options(self, cur, residual, lines, k_total) -> list[tuple[float, Candidate]]:
        pending = []
        for eff in self.members[0].candidates():
            own = [eff.propose(m, c, r) for m, c, r in zip(self.members, cur, residual, strict=True)]
            ref = next((p for p in own if p is not None), None)
            if ref is None:
                continue
            props, shown = [], []
            for m, c, p in zip(self.members, cur, own, strict=True):
                same = p is not None and _same_fixed(p.fixed, ref.fixed)
                # the effect's lines at this record's operating point, with the values another record chose
                props.append(p if same else eff.at(m, c, ref.fixed))
                shown.append(same)
            pending.append((eff, props, shown, max(p.searched for p in own if p is not None)))
        requests = []
        for eff, props, _, _ in pending:
            for m, c, p in zip(self.members, cur, props, strict=True):
                if p is not None:
                    p.data["_variants"] = eff.variants(m, p, c)
                    requests += [(m.runner, v, m.fit_s) for v in p.data["_variants"]]
        run_batch(requests)  # every record's sensitivity runs of every candidate in one batch
        options = []
        for eff, props, shown, searched in pending:
            cand = self._fit(eff, props, shown, cur, lines, k_total, searched)
            if cand is not None:
                dbic = criteria.joint_delta_bic(cand.predicted, cand.r_cur, k_total + cand.fit.k, k_total, searched)
                options.append((dbic, cand))
        live = {c.effect.label() for d, c in options if d <= -self.s.bic_threshold}
        options = [o for o in options if not live.intersection(o[1].effect.after)]
        options.sort(key=lambda o: o[0])
        return options

    def _disagreement(self, rnd: int, cand: Candidate, reason: str) -> None:
        """Record and say it when the records disagree about a candidate that is not added
        (:func:`contradiction`); once per effect."""
        if any(c["label"] == cand.effect.label() for c in self.contradictions):
            return
        from cosim.correlation.report import parameter_unit

        m0 = self.members[0]
        clash = contradiction(cand, [m.name for m in self.members], reason, self.s.bic_threshold,
                              lambda k: parameter_unit(m0, m0.roles[cand.effect.role], k))
        if clash is not None:
            self.contradictions.append(clash)
            self.say(f"round {rnd}: the records disagree about {cand.effect.label()}: {clash['note']}")

    def _fit(self, eff, props, shown, cur, lines, k_total, searched) -> Candidate | None:
        fits, line_sets, r_cur, used = [], [], [], []
        for i, (m, c, p) in enumerate(zip(self.members, cur, props, strict=True)):
            ls = merge_lines(lines[i] + ([f for f in p.signature if m.s.f_min <= f <= m.f_hi] if p else []),
                             m.tol_hz)
            line_sets.append(ls)
            r_cur.append(m.objective(c, ls))
            f = None
            if p is not None:
                evs = m.evaluate_many(p.data.pop("_variants"))
                f = eff.fit(m, p, c, evs, ls)
                if f is not None and isinstance(eff, LineEffect) and "cov" in f.data and self.s.identify:
                    # a line on the resonance is only as certain as the hardware that shapes it
                    f.data["cov_hw"] = HardwareIdentification().effect_cov(m, c, eff, p, evs)
            fits.append(f)
            if f is not None:
                used.append(i)
        if not any(shown[i] for i in used):
            return None  # no record that shows the signature gave a fit
        if isinstance(eff, LineEffect) and all("cov" in fits[i].data for i in used):
            fit, pred = self._joint_line_fit(eff, props, fits, used, cur, line_sets)
        else:
            fit, pred = self._joint_values_fit(eff, props, fits, used, cur, line_sets, r_cur)
        return Candidate(eff, props, [s and i in used for i, s in enumerate(shown)], fits, line_sets, r_cur, fit,
                         searched, pred)

    def _joint_line_fit(self, eff, props, fits, used, cur, line_sets):
        """Coordinates combined by inverse covariance (module docstring); the objective predicted per record
        from its own Jacobian on its line set."""
        thetas = [fits[i].data["theta"] for i in used]
        stat = [fits[i].data["cov"] for i in used]
        # each record's uncertainty of the effect: the hardware left open (marginalised) where its evidence
        # allows, else the fit's statistical covariance
        own = [fits[i].data["cov_hw"] if fits[i].data.get("cov_hw") is not None else fits[i].data["cov"]
               for i in used]
        theta, cov_stat, _ = combine(thetas, own)
        for _ in range(PPP_ITERATIONS):
            # the transfer-path part is relative: evaluated at the joint value, not at each record's (a relative
            # error scaled by the data biases the mean below every estimate: Peelle's pertinent puzzle)
            theta, _, ratio = combine(thetas, [c + self.members[i].transfer_eps ** 2 * np.outer(theta, theta)
                                               for i, c in zip(used, own, strict=True)])
        _, cov_stat, _ = combine(thetas, stat)
        cov_stat = cov_stat * max(ratio, 1.0)
        m0 = self.members[used[0]]
        fixed = props[used[0]].fixed
        p_eff, values, std = eff.from_coordinates(m0, theta, fixed, cov_stat)
        pred = []
        for i, (m, c) in enumerate(zip(self.members, cur, strict=True)):
            f = fits[i]
            if f is None:
                pred.append(m.objective(c, line_sets[i]))  # not fitted here: verified only
                continue
            dth = theta - f.data["theta0"]
            m0l = m.model_lines(c, line_sets[i])
            pred.append(m.objective(c, line_sets[i], model_lines=np.abs(m0l + f.data["jl"] @ dth)))
        per_record = {self.members[i].name: fits[i].values for i in used}
        fit = Fit({**cur[0].params, **p_eff}, values, len(theta), np.concatenate(pred), std,
                  sum(fits[i].dof for i in used), min(self.members[i].transfer_eps for i in used),
                  {"per_record": per_record, "birge_ratio": ratio})
        return fit, pred

    def _joint_values_fit(self, eff, props, fits, used, cur, line_sets, r_cur):
        """A floor effect's values combined one by one (in ln for those fitted on a log scale); the objective
        predicted from each record's own fit (its verification decides)."""
        f0 = fits[used[0]]
        unit = self.members[0].roles[eff.role]
        values, std, logs, ratios = {}, {}, {}, []
        for n in f0.values:
            log = n in f0.data.get("log", {})
            est, stat, rels = [], [], []
            for i in used:
                f = fits[i]
                v = float(f.values[n])
                rels.append(0.0 if n in f.data.get("frequencies", ()) else f.rel_model)
                est.append(np.array([math.log(max(v, 1e-300)) if log else v]))
                stat.append(f.data["log"][n] ** 2 if log else f.std.get(n, 0.0) ** 2)
            mean, _, _ = combine(est, [np.array([[c + 1e-30]]) for c in stat])
            for _ in range(PPP_ITERATIONS):  # a relative part at the joint value (see _joint_line_fit)
                scale = 1.0 if log else float(mean[0]) ** 2
                mean, cov, ratio = combine(est, [np.array([[c + r ** 2 * scale + 1e-30]]) for c, r in
                                                 zip(stat, rels, strict=True)])
            ratios.append(ratio)
            sd = math.sqrt(float(cov[0, 0]) * max(ratio, 1.0))
            if log:
                values[n] = float(math.exp(mean[0]))
                logs[n] = sd
                std[n] = values[n] * sd
            else:
                values[n] = float(mean[0])
                std[n] = sd
        params = {**cur[0].params, **props[used[0]].fixed, **{f"{unit}.{n}": v for n, v in values.items()}}
        pred = [fits[i].predicted if fits[i] is not None else r_cur[i] for i in range(len(self.members))]
        data = {"per_record": {self.members[i].name: fits[i].values for i in used},
                "birge_ratio": max(ratios) if ratios else 1.0,
                **{k: v for k, v in f0.data.items() if k == "frequencies"}}
        if logs:
            data["log"] = logs
        # the total uncertainty is in std (or data["log"]): no transfer part on top
        return Fit(params, values, f0.k, np.concatenate(pred), std, sum(fits[i].dof for i in used), 0.0, data), pred

    # --- verification -----------------------------------------------------------------------------
    def _verify(self, rnd: int, cand: Candidate, cur: list[Evaluation], k_total: int):
        """Full-length runs of the joint fit on every record, and the falsification tests (module docstring)."""
        eff, fit = cand.effect, cand.fit
        reason, evs = None, []
        for m in self.members:
            r = falsify.out_of_bounds(eff.bounds(m), fit.values)
            if r is not None:
                reason = f"{m.name}: {r}"
                break
        dbic = math.nan
        in_bounds = reason is None  # a value outside its physical range is no disagreement of the records
        if reason is None:
            evs = self.evaluate_all(fit.params, align=not eff.locked)
            new = [m.objective(ev, ls) for m, ev, ls in zip(self.members, evs, cand.lines, strict=True)]
            dbic = criteria.joint_delta_bic(new, cand.r_cur, k_total + fit.k, k_total, cand.searched)
            if dbic > -self.s.bic_threshold:
                reason = f"verified joint dBIC {dbic:+.1f} does not pay for its {fit.k} parameters"
        fracs = [0.0] * len(self.members)
        helds = [0.0] * len(self.members)
        shown = [i for i, s in enumerate(cand.shown) if s]
        if reason is None:
            for i in shown:
                fracs[i], helds[i] = falsify.held_out(self.members[i], cand.props[i], cur[i], evs[i], cand.lines[i])
            # the shares on the records that show it, on the mean: a record whose transfer the shared hardware
            # does not yet describe is explained less by the shared size (the joint refit that follows an
            # acceptance corrects the hardware); but the effect must reduce every such record's residual
            reason = falsify.held_out_reason(float(np.mean([fracs[i] for i in shown])),
                                             float(np.mean([helds[i] for i in shown])), self.s.held_out_ratio)
            worse = next((i for i in shown if fracs[i] <= 0 or helds[i] <= 0), None)
            if reason is None and worse is not None:
                reason = (f"{self.members[worse].name}: it does not reduce this record's residual at its "
                          f"lines ({100 * fracs[worse]:.0f} % in the fit window, {100 * helds[worse]:.0f} % held out)")
        for i, m in enumerate(self.members):
            if reason is not None:
                break
            c, p, ev = cur[i], cand.props[i], evs[i]
            r = None
            if cand.shown[i]:
                if eff.locked:
                    r = falsify.phase_lock_reason(m, p, c, self.s.min_phase_coherence)
                if r is None:
                    r = eff.check(m, p, cand.fits[i], c, ev)
            r = r or falsify.whole_record_reason(m, c, ev, eff.nrmse_test)
            if r is not None:
                reason = f"{m.name}: {r}"
        per = "; ".join(f"{k}: {_short(v)}" for k, v in fit.data.get("per_record", {}).items())
        if reason is not None:
            if in_bounds:
                self._disagreement(rnd, cand, reason)
            entry = {"label": eff.label(), "name": eff.name, "values": fit.values, "reason": reason,
                     "per_record": fit.data.get("per_record", {})}
            self.rejected.append({**entry, "signature_hz": {m.name: [float(x) for x in p.signature]
                                                           for m, p in zip(self.members, cand.props, strict=True)
                                                           if p is not None}})
            for m, p in zip(self.members, cand.props, strict=True):
                m.rejected.append({**entry, "signature_hz": [float(x) for x in p.signature] if p else []})
            self.say(f"round {rnd}: {eff.label()} {_short(fit.values)} (records alone: {per}) rejected: {reason}")
            return None
        frac = float(np.mean([fracs[i] for i in shown]))
        held = float(np.mean([helds[i] for i in shown]))
        self.say(f"round {rnd}: {'corrected' if cand.props[shown[0]].update else 'added'} {eff.label()} "
                 f"{_short(fit.values)} (records alone: {per}; verified joint dBIC {dbic:+.1f}, Birge ratio "
                 f"{fit.data.get('birge_ratio', 1.0):.2f})")
        accs = []
        for i, p in enumerate(cand.props):
            prop = p if p is not None else Proposal(eff, [], dict(cand.props[shown[0]].fixed),
                                                    update=cand.props[shown[0]].update)
            accs.append(Accepted(prop, fit, dbic, fracs[i] if cand.shown[i] else frac,
                                 helds[i] if cand.shown[i] else held))
        return accs, evs


def contradiction(cand: Candidate, names: list[str], reason: str, threshold: float,
                  unit_of: Callable[[str], str | None] | None = None) -> dict | None:
    """The records disagree about a rejected line effect: each record whose residual shows its signature
    would take it alone (its own fit's predicted dBIC pays), while a record whose band holds the
    effect's lines at its own operating point does not show them.  One hardware cannot have the effect
    and not have it: the records are not of one hardware, or what the first records show at those
    lines is not this effect.  None when the records do not disagree so.  ``unit_of``: a value's unit
    by its name, asked only when the records disagree (the note gives each value with its unit).
    """
    if not isinstance(cand.effect, LineEffect):
        return None  # a mount or a floor has no lines of its own that a record could lack
    shown = [i for i, s in enumerate(cand.shown) if s]
    absent = [i for i, (s, p) in enumerate(zip(cand.shown, cand.props, strict=True))
              if not s and p is not None and p.signature]
    if not shown or not absent:
        return None
    alone = {}
    for i in shown:
        f = cand.fits[i]
        if f is None:
            return None
        d = criteria.delta_bic(f.predicted, cand.r_cur[i], f.k, 0, cand.searched)
        if d > -threshold:
            return None
        alone[names[i]] = d
    label = cand.effect.label()

    def own(values: dict) -> str:
        units = {k: unit_of(k) if unit_of else None for k in values}
        return ", ".join(f"{k} = {v:.4g}" + (f" {units[k]}" if units[k] not in (None, "", "1") else "")
                         for k, v in values.items())

    seen = ", ".join(f"{names[i]} (alone: {own(cand.fits[i].values)}, predicted dBIC {alone[names[i]]:+.1f})"
                     for i in shown)
    lines = "; ".join(f"{names[i]} at {', '.join(f'{f:.4g}' for f in cand.props[i].signature)} Hz" for i in absent)
    return {"label": label, "shown_on": [names[i] for i in shown], "absent_from": [names[i] for i in absent],
            "alone_delta_bic": alone, "alone_values": {names[i]: dict(cand.fits[i].values) for i in shown},
            "absent_lines_hz": {names[i]: [float(f) for f in cand.props[i].signature] for i in absent},
            "reason": reason,
            "note": (f"{label} is seen on {seen}, but not where its lines fall in the band of the other records "
                     f"({lines}); rejected on the joint evidence ({reason}). The records are not of one "
                     f"hardware, or what they show at those lines is not this effect.")}


def _same_fixed(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(abs(float(a[k]) - float(b[k])) <= 1e-9 * max(1.0, abs(float(b[k])))
                                        for k in a)


