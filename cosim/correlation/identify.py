"""Hardware identification: the nominal parameters that shape the transfer, fitted before any effect.

Real hardware is off its datasheet (torque constant, flexspline stiffness, detent, damping).  Those
parameters move the rotor's magnetic-stiffness resonance and the output-body resonance, and with
them the gain and phase of the transfer from every effect to Tz.  An effect fitted through a wrong
transfer comes out with the wrong size or sign (docs/correlation.md, Benchmark).  So the loop first
identifies them, from evidence the nominal model already predicts:

- **evidence**: the strong record lines that are drive orders and that the nominal model produces
  too (both at least 10 times the floor).  Per line the complex ratio model / record gives two
  residuals, ``ln|m/d|`` and ``arg(m/d)`` (rad), weighted by the line's signal-to-noise; a residual
  delay ``tau`` of the facility chain (phase ``-2 pi f tau``) is a nuisance parameter of every fit.
- **fit**: one sensitivity run per parameter (a step in its logarithm) gives the Jacobian; every
  subset of the parameters is fitted by bounded robust least squares (``soft_l1``: a line that an
  undeclared effect moves is an outlier of the transfer, it must not drag the parameters), each
  within its physical bounds (datasheet spread, :data:`HARDWARE`), and the subset with the lowest
  Bayesian information criterion is kept (a parameter enters only when the record pays for it).
  Chord steps with the same Jacobian refine it, whenever its linearised prediction lowers the criterion
  at all (:data:`SCREEN_DBIC`: the prediction is rough over the parameters' range, the verification decides).
- **falsify**: like an effect (:mod:`cosim.correlation.falsify`): no value on a bound, the verified
  BIC drop (full-length run, aligned anew) beyond the threshold, the held-out part explains at least
  ``held_out_ratio`` of the share the fit window explains, and the whole-record errors do not get
  worse.  The result is reported as ``parameter_updates`` with 95 % intervals (multiplicative:
  the fit is in log-parameters; Student's t for the residual's degrees of freedom).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from scipy import optimize, stats

import cosim.correlation.criteria as criteria
import cosim.correlation.falsify as falsify
from cosim.correlation.runner import run_batch
from cosim.correlation.subset_fit import (
    ROBUST_SCALE,
    best_delay,
    best_subset,
    block_columns,
    delay_column,
    jackknife_var,
    line_groups,
    marginal_cov,
    subset_search,
)

if TYPE_CHECKING:
    from cosim.correlation.loop import Accepted, Correlator
    from cosim.correlation.residual import Evaluation

MODEL_FLOOR = 0.03   # relative error of a line below which the weight saturates (model form)
MIN_LINES = 3        # lines the evidence needs (6 residuals for up to 4 parameters + delay)
MAX_LINES = 12
# The stage screens on the linearised prediction, then verifies.  A line effect is linear in its coordinates,
# so its prediction is exact up to the chord steps and the loop screens it at the threshold; the hardware's
# parameters move the transfer nonlinearly over their range (a line on the output-body resonance moves by a
# factor 2 for 13 % of stiffness), so their prediction is rough either way (benchmark record 14: predicted -5.9,
# verified -14.7; record 39: predicted -19.3, verified -2.8).  Every subset predicted to lower the criterion at
# all is refined and verified; the verified criterion decides against the threshold.
SCREEN_DBIC = 0.0


@dataclass(frozen=True)
class HardwareParameter:
    """A nominal parameter identified from the record.

    Attributes
    ----------
    role, name : unit role and parameter name.
    bounds : factors on the nominal value (physical range: the datasheet spread, see :data:`HARDWARE`).
    step : step of the sensitivity run in ln(value).
    why : what the bounds rest on (report).
    """

    role: str
    name: str
    bounds: tuple[float, float]
    step: float
    why: str


# the datasheet (scenarios/params/septa24_nominal.toml) gives 1-sigma spreads: Km 5 %, stiffness 10 %, detent 20 %;
# bounds are wide enough for a unit that passed its acceptance test, no wider
HARDWARE = (
    HardwareParameter("motor", "torque_constant", (0.7, 1.3), math.log(1.05),
                      "torque constant: sets the rotor's magnetic stiffness Km I Nr (+-30 %: 6 sigma of 5 %)"),
    HardwareParameter("hd", "stiffness", (0.7, 1.3), math.log(1.05),
                      "flexspline stiffness: sets the output-body resonance (+-30 %: 3 sigma of 10 %)"),
    HardwareParameter("hd", "structural_damping", (0.5, 2.0), math.log(1.25),
                      "flexspline damping: not on the datasheet, a factor 2 either way"),
    HardwareParameter("motor", "detent_torque", (0.4, 1.6), math.log(1.05),
                      "detent amplitude: the full-step line's source (+-60 %: 3 sigma of 20 %)"),
)


def prior_sigma(param: HardwareParameter, interval: list[float] | None = None) -> float:
    """1-sigma of ln(value) of a hardware parameter: from its 95 % interval where the record identified it,
    else uniform over its physical range (``ln(hi / lo) / sqrt(12)``: all that is known is the range)."""
    if interval is not None and interval[0] > 0:
        return math.log(interval[1] / interval[0]) / (2 * 1.96)
    return math.log(param.bounds[1] / param.bounds[0]) / math.sqrt(12.0)


@dataclass
class Identification:
    """What the stage found (kept on the loop, reported as ``parameter_updates``)."""

    names: list[tuple[str, str]]
    before: dict[str, float]
    after: dict[str, float]
    intervals: dict[str, list[float]]
    delta_bic: float
    fit_fraction: float
    held_fraction: float
    lines: list[float] = field(default_factory=list)
    why: dict[str, str] = field(default_factory=dict)


class HardwareIdentification:
    """The stage (module docstring): ``run(ctx, cur)`` returns the updated evaluation, or ``cur``."""

    def __init__(self, parameters: tuple[HardwareParameter, ...] = HARDWARE):
        self.parameters = parameters

    # --- evidence --------------------------------------------------------------------------------
    def evidence_lines(self, ctx: Correlator, cur: Evaluation) -> list[float]:
        """Strong record lines that are drive orders and that the nominal model produces (both 10x floor)."""
        strong = ctx.strong_lines(count=2 * MAX_LINES)
        d = np.abs(ctx.record_lines(strong))
        m = np.abs(ctx.model_lines(cur, strong))
        fl = ctx.line_floor(strong)
        ok = [f for f, a, b, e in zip(strong, d, m, fl, strict=True)
              if a > 10 * e and b > 10 * e and ctx.drive.order_of(f, ctx.tol_hz) is not None]
        return sorted(ok[:MAX_LINES])

    def weights(self, ctx: Correlator, lines: list[float], part: str = "fit") -> np.ndarray:
        """1 / expected error of ``ln|.|`` and ``arg`` of a line: its relative noise, not below the
        model-form floor :data:`MODEL_FLOOR` (a line 100x above the floor does not know its transfer
        to 1 %)."""
        d = np.abs(ctx.record_lines(lines, part))
        return 1.0 / np.maximum(ctx.line_noise(lines, part) / np.maximum(d, 1e-300), MODEL_FLOOR)

    def ratio(self, ctx: Correlator, ev: Evaluation, lines: list[float], part: str = "fit") -> np.ndarray:
        """Complex ratio model / record of the lines."""
        return ctx.model_lines(ev, lines, part) / ctx.record_lines(lines, part)

    def residual(self, q: np.ndarray, lines: list[float], w: np.ndarray, tau: float = 0.0) -> np.ndarray:
        """Weighted ``[ln|q|, arg(q exp(-2 pi i f tau))]`` (phase wrapped to (-pi, pi]) of the ratios ``q``, with
        the model delayed by ``tau`` (s) more."""
        qq = q * np.exp(-2j * np.pi * np.asarray(lines) * tau)
        return np.concatenate([np.log(np.abs(qq)) * w, np.angle(qq) * w])

    def delay_free(self, q: np.ndarray, lines: list[float], w: np.ndarray) -> tuple[np.ndarray, float]:
        """Residual at the best delay (the delay is the facility's, not the hardware's), and that delay (s)."""
        tau = best_delay(q, lines, w)
        dcol = delay_column(np.asarray(lines), w)
        r = self.residual(q, lines, w, tau)
        step = -float(dcol @ r) / float(dcol @ dcol) if float(dcol @ dcol) > 0 else 0.0  # linear, per ms
        tau += 1e-3 * step
        return self.residual(q, lines, w, tau), tau

    # --- the stage -------------------------------------------------------------------------------
    def run(self, ctx: Correlator, cur: Evaluation) -> tuple[Evaluation, Identification | None]:
        """Before the effect search: the hardware's parameters alone, on the lines the nominal model predicts."""
        return self._stage(ctx, cur, None)

    def joint(self, ctx: Correlator, cur: Evaluation, acc: Accepted) -> tuple[Evaluation, Identification | None]:
        """After an effect is added: its coordinates and the hardware's parameters refitted together, its own
        lines added to the evidence.  An effect's line near a resonance carries the resonance's phase (an
        offset or a gain error has a fixed sign in the drive's angle), which the nominal lines may not."""
        if acc.proposal.effect.coordinates(ctx, {**cur.params, **acc.proposal.fixed}) is None:
            return cur, None
        return self._stage(ctx, cur, acc)

    def effect_cov(self, ctx: Correlator, cur: Evaluation, effect, prop, effect_evs: list[Evaluation]
                   ) -> np.ndarray | None:
        """Covariance of a line effect's coordinates on one record with the hardware left open.

        The effect is fitted at the current hardware; the hardware's parameters move the transfer to its
        lines (a line on the output-body resonance moves with the stiffness and the damping).  On the
        identification's evidence (the lines the model predicts, and the effect's own lines) the effect's
        coordinates are marginalised over the hardware's prior (:func:`marginal_cov`: identified interval,
        else uniform over the physical range).  ``effect_evs``: the effect's sensitivity runs
        (:meth:`Effect.variants`).  None when the record has fewer than :data:`MIN_LINES` lines.
        """
        params = self.identified_parameters(ctx)
        lines = self.evidence_lines(ctx, cur)
        sig = [f for f in prop.signature if ctx.s.f_min <= f <= ctx.f_hi]
        for f, a in zip(sig, np.abs(ctx.record_lines(sig)) if sig else [], strict=True):
            if a > 10 * float(ctx.line_floor([f])[0]) and all(abs(f - g) > ctx.tol_hz for g in lines):
                lines.append(f)
        lines.sort()
        if len(lines) < MIN_LINES or not params:
            return None
        w = self.weights(ctx, lines)
        q0 = self.ratio(ctx, cur, lines)
        r0 = self.residual(q0, lines, w, best_delay(q0, lines, w))
        _, csteps = effect.coordinates(ctx, {**cur.params, **prop.fixed})
        evs = ctx.evaluate_many(self.sensitivity_variants(ctx, cur.params, params))
        jac = np.column_stack([self.residual(self.ratio(ctx, e, lines) / q0, lines, w) / p.step
                               for e, p in zip(evs, params, strict=True)])
        extra = np.column_stack([self.residual(self.ratio(ctx, e, lines) / q0, lines, w) / st
                                 for e, st in zip(effect_evs, csteps, strict=True)])
        known = {n: iv for ident in ctx.identified for n, iv in ident.intervals.items()}
        prior = np.array([prior_sigma(p, known.get(p.name)) for p in params])
        return marginal_cov(jac, extra, delay_column(np.asarray(lines), w), r0, prior)

    def identified_parameters(self, ctx: Correlator) -> list[HardwareParameter]:
        """The parameters of :attr:`parameters` whose unit is in the scenario and whose nominal is positive."""
        return [p for p in self.parameters if p.role in ctx.roles and ctx.nominal(p.role, p.name) > 0]

    def sensitivity_variants(self, ctx: Correlator, params: dict,
                             which: list[HardwareParameter] | None = None) -> list[dict]:
        """Parameter sets of the stage's sensitivity runs around ``params``: one step in ln(value) each.

        Known before the baseline run (they depend on the parameters, not on the evidence), so the loop
        runs them beside it (:meth:`cosim.correlation.loop.Correlator.run`)."""
        out = []
        for p in self.identified_parameters(ctx) if which is None else which:
            key = f"{ctx.roles[p.role]}.{p.name}"
            out.append({**params, key: ctx.value(p.role, p.name, params) * math.exp(p.step)})
        return out

    def _stage(self, ctx: Correlator, cur: Evaluation, acc: Accepted | None
               ) -> tuple[Evaluation, Identification | None]:
        evs, idents = self.stage_many([ctx], [cur], None if acc is None else [acc])
        return evs[0], (idents[0] if idents else None)

    def stage_many(self, ctxs: list[Correlator], curs: list[Evaluation], accs: list[Accepted] | None,
                   say=None, exclude: frozenset[str] = frozenset()) -> tuple[list[Evaluation],
                                                                       list[Identification] | None]:
        """The stage on one record or on the records of a test campaign (:mod:`cosim.correlation.campaign`).

        The records share the parameters (``curs[i].params`` are one set) and the effect (``accs[i]``:
        the same effect and fit at each record's operating point); each has its own lines, weights and
        facility delay (a delay column per record).  Their weighted residuals are stacked into one fit;
        the verified criterion, the held-out share (pooled) and the whole-record errors of every record
        decide.  Returns each record's evaluation and identification, or ``curs`` and None.

        On several records, a parameter that the chord steps drive onto its bound is not identified:
        the stage is tried once more without it (``exclude``); one record keeps the single stage.
        """
        ctx0, cur0 = ctxs[0], curs[0]
        acc0 = accs[0] if accs else None
        say = say or ctx0.say
        many = len(ctxs) > 1
        what = "hardware identification" if acc0 is None else f"joint refit with {acc0.proposal.effect.label()}"
        params = [p for p in self.identified_parameters(ctx0) if p.name not in exclude]
        all_lines = []
        for i, (ctx, cur) in enumerate(zip(ctxs, curs, strict=True)):
            lines = self.evidence_lines(ctx, cur)
            if accs is not None:  # the effect's own lines, where the record shows them
                sig = [f for f in accs[i].proposal.signature if ctx.s.f_min <= f <= ctx.f_hi]
                d = np.abs(ctx.record_lines(sig)) if sig else np.array([])
                for f, a in zip(sig, d, strict=True):
                    if a > 10 * float(ctx.line_floor([f])[0]) and all(abs(f - g) > ctx.tol_hz for g in lines):
                        lines.append(f)
                lines.sort()
            all_lines.append(lines)
        total = sum(len(x) for x in all_lines)
        if total < MIN_LINES or not params:
            say(f"{what}: {total} lines the model predicts (< {MIN_LINES}): not identified")
            return curs, None
        use = [i for i, x in enumerate(all_lines) if len(x) >= 2]  # a record's delay needs two lines' phases
        W, DC, Q0, T0, R0 = {}, {}, {}, {}, {}
        for i in use:
            ctx, lines = ctxs[i], all_lines[i]
            W[i] = self.weights(ctx, lines)
            DC[i] = delay_column(np.asarray(lines), W[i])
            Q0[i] = self.ratio(ctx, curs[i], lines)
            T0[i] = best_delay(Q0[i], lines, W[i])  # phases wrap: the linear delay column only refines this
            R0[i] = self.residual(Q0[i], lines, W[i], T0[i])
        keys = [f"{ctx0.roles[p.role]}.{p.name}" for p in params]
        cur_v = np.array([ctx0.value(p.role, p.name, cur0.params) for p in params])
        nom = np.array([ctx0.nominal(p.role, p.name) for p in params])
        steps = np.array([p.step for p in params])
        variants = self.sensitivity_variants(ctx0, cur0.params, params)
        theta, csteps, eff = np.zeros(0), [], None
        if acc0 is not None:
            eff, prop = acc0.proposal.effect, acc0.proposal
            theta, csteps = eff.coordinates(ctx0, {**cur0.params, **prop.fixed})
            variants += eff.variants(ctx0, prop, cur0)
        evs_of = self._fit_runs(ctxs, use, variants)
        jacs, extras = [], []
        for i in use:
            lines = all_lines[i]
            cols = [self.residual(self.ratio(ctxs[i], e, lines) / Q0[i], lines, W[i]) for e in evs_of[i]]
            jacs.append(np.column_stack([c / st for c, st in zip(cols[:len(params)], steps, strict=True)]))
            if acc0 is not None:
                extras.append(np.column_stack([c / st for c, st in zip(cols[len(params):], csteps, strict=True)]))
        jac = jacs[0] if not many else np.vstack(jacs)
        extra = (extras[0] if not many else np.vstack(extras)) if acc0 is not None else None
        r0 = R0[use[0]] if not many else np.concatenate([R0[i] for i in use])
        dcol = DC[use[0]] if not many else block_columns([DC[i] for i in use])
        groups = None if not many else line_groups([len(all_lines[i]) for i in use])
        lo = np.log(nom * np.array([p.bounds[0] for p in params]) / cur_v)
        hi = np.log(nom * np.array([p.bounds[1] for p in params]) / cur_v)
        # before any effect, a line an undeclared effect moves is an outlier of the transfer (robust loss); in
        # the joint refit the effect's lines are modelled, and the criterion is on the squares it minimises
        loss = "soft_l1" if acc0 is None else "linear"
        hw_std: dict = {}
        if acc0 is not None:
            # the effect's size is read through the hardware's transfer: its interval includes what the
            # parameters the record leaves open allow (marginalised, whether or not any is updated below)
            known = {n: iv for ident in ctx0.identified for n, iv in ident.intervals.items()}
            prior = np.array([prior_sigma(p, known.get(p.name)) for p in params])
            _, _, hw_std = eff.from_coordinates(ctx0, theta, acc0.proposal.fixed,
                                                marginal_cov(jac, extra, dcol, r0, prior))
            widen(acc0.fit, hw_std)
        base, best = best_subset(jac, r0, dcol, lo, hi, extra, loss)
        # the linearised prediction ranks and screens (its first-order step over +-20 % is rough, SCREEN_DBIC);
        # the verified criterion, after the chord steps, decides and pays the look-elsewhere term of the subsets
        shown = [round(f, 2) for f in all_lines[0]] if not many else [len(all_lines[i]) for i in use]
        say(f"{what} on {total} lines {shown}{' Hz' if not many else ' per record'}: predicted dBIC "
            f"{best.bic - base.bic:+.1f} for {[params[i].name for i in best.subset]}")
        if not best.subset or best.bic - base.bic >= SCREEN_DBIC:
            say(f"{what}: no nominal parameter is predicted to lower the criterion; they stay")
            return curs, None
        if best.bic - base.bic > -ctx0.s.bic_threshold:
            say(f"{what}: the linearised prediction does not reach the threshold ({-ctx0.s.bic_threshold:+.1f}) but "
                f"is rough over the parameters' range; the chord steps and the verification decide")
        sub = list(best.subset)
        x, e, tau = best.x.copy(), best.extra.copy(), best.tau
        q = len(theta)
        nd = len(use) if many else 1

        def assemble(x, e):
            out = {**cur0.params, **{keys[i]: float(cur_v[i] * math.exp(x[j])) for j, i in enumerate(sub)}}
            if eff is not None:
                out.update(eff.from_coordinates(ctx0, theta + e, acc0.proposal.fixed)[0])
            return out

        # chord steps with the first Jacobian: the transfer is not linear over +-20 % of Km
        a = np.column_stack([jac[:, sub], extra, dcol]) if extra is not None else np.column_stack([jac[:, sub], dcol])
        for _ in range(2):
            evs_now = self._fit_runs(ctxs, use, [assemble(x, e)])
            if many:
                r = np.concatenate([self.residual(self.ratio(ctxs[i], evs_now[i][0], all_lines[i]), all_lines[i],
                                                  W[i], T0[i] + tau[k]) for k, i in enumerate(use)])
            else:
                i = use[0]
                r = self.residual(self.ratio(ctxs[i], evs_now[i][0], all_lines[i]), all_lines[i], W[i], T0[i] + tau)
            lb = np.concatenate([lo[sub] - x, np.full(q, -np.inf), [-5.0] * nd])
            ub = np.concatenate([hi[sub] - x, np.full(q, np.inf), [5.0] * nd])
            sol = optimize.least_squares(lambda z, r=r: r + a @ z, np.clip(np.zeros(a.shape[1]), lb + 1e-9,
                                         ub - 1e-9), jac=lambda z: a, bounds=(lb, ub), loss=loss,
                                         f_scale=ROBUST_SCALE)
            x, e = x + sol.x[:len(sub)], e + sol.x[len(sub):len(sub) + q]
            tau = tau + 1e-3 * sol.x[-nd:] if many else tau + 1e-3 * sol.x[-1]
            if np.all(np.abs(sol.x[:len(sub)]) < 0.005) and np.all(np.abs(sol.x[len(sub):len(sub) + q]) <= 0.02 *
                                                                   np.maximum(np.abs(theta + e),
                                                                              np.asarray(csteps) * 0.05)):
                break
        values = {params[i].name: float(cur_v[i] * math.exp(x[j])) for j, i in enumerate(sub)}
        new = assemble(x, e)
        bounds = {params[i].name: (float(nom[i] * params[i].bounds[0]), float(nom[i] * params[i].bounds[1]))
                  for i in sub}
        reason = falsify.out_of_bounds(bounds, values)
        if reason is not None and many and len(sub) > 1:
            off = {params[i].name for i in sub if falsify.out_of_bounds({params[i].name: bounds[params[i].name]},
                                                                         values) is not None}
            say(f"{what}: {reason}; tried again without {sorted(off)}")
            return self.stage_many(ctxs, curs, accs, say, exclude | off)
        eff_values, eff_std = {}, {}
        if eff is not None:
            cov_e = best.cov[len(sub):, len(sub):].copy()
            jk = jackknife_var(jac, r0, dcol, best.subset, lo, hi, extra, loss, groups)[len(sub):]
            # scale the coordinates' covariance so that no diagonal term is below the lines' disagreement
            scale = float(np.max(jk / np.maximum(np.diag(cov_e), 1e-300))) if len(jk) else 1.0
            cov_e *= max(scale, 1.0)
            _, eff_values, eff_std = eff.from_coordinates(ctx0, theta + e, acc0.proposal.fixed, cov_e)
            for ctx in ctxs:
                reason = reason or falsify.out_of_bounds(eff.bounds(ctx), eff_values)
        evs = list(curs)
        frac = held = 0.0
        if reason is None:
            evs, after_fit, before_fit = self._verified(ctxs, use, new, all_lines, W, Q0)
            dbic = criteria.bic(after_fit, len(sub) + q + nd) - criteria.bic(before_fit, q + nd) + \
                subset_search(len(params), len(sub))
            if dbic > -ctx0.s.bic_threshold:
                reason = (f"verified dBIC {dbic:+.1f} (look-elsewhere over the subsets included) does not pay for "
                          f"its {len(sub)} parameters")
        if reason is None:
            frac = _share(sum(self._mismatch(ctxs[i], curs[i], evs[i], all_lines[i], "fit") for i in use))
            held = _share(sum(self._mismatch(ctxs[i], curs[i], evs[i], all_lines[i], "held") for i in use))
            if frac <= 0 or held < ctx0.s.held_out_ratio * frac:
                reason = (f"it explains {100 * held:.0f} % of the lines' mismatch on the held-out part against "
                          f"{100 * frac:.0f} % in the fit window: it does not carry")
        for ctx, cur, ev in zip(ctxs, curs, evs, strict=True):
            if reason is None:
                r = falsify.whole_record_reason(ctx, cur, ev, nrmse_test=True, band_test=False) or \
                    falsify.band_error_reason(ctx, cur, ev)
                reason = None if r is None else (f"{ctx.name}: {r}" if many else r)
        label = ", ".join(f"{k} = {v:.4g}" for k, v in {**values, **eff_values}.items())
        if reason is not None:
            for ctx in ctxs:
                ctx.rejected.append({"label": what, "name": "hardware_identification", "values": values,
                                     "reason": reason, "signature_hz": []})
            say(f"{what} {{{label}}} rejected: {reason}")
            return curs, None
        t = float(stats.t.ppf(0.975, best.dof))
        # the larger of the statistical variance and the lines' disagreement (jackknife over the lines)
        var = np.maximum(np.diag(best.cov), jackknife_var(jac, r0, dcol, best.subset, lo, hi, extra, loss, groups))
        intervals = {}
        for j, i in enumerate(sub):
            half = t * math.sqrt(max(float(var[j]), 0.0))
            v = values[params[i].name]
            intervals[params[i].name] = [v * math.exp(-half), v * math.exp(half)]
        if acc0 is not None:  # the effect now carries the joint fit's values and uncertainty
            f = acc0.fit
            f.params, f.values, f.std, f.dof = new, {**f.values, **eff_values}, {**f.std, **eff_std}, best.dof
            widen(f, hw_std)
        idents = [Identification([(params[i].role, params[i].name) for i in sub],
                                 {params[i].name: float(nom[i]) for i in sub}, values, intervals, dbic, frac, held,
                                 all_lines[k], {params[i].name: params[i].why for i in sub}) for k in range(len(ctxs))]
        label = ", ".join(f"{k} = {v:.4g} [{intervals[k][0]:.4g}, {intervals[k][1]:.4g}]" for k, v in values.items())
        say(f"{what}: identified {{{label}}}{' with ' + _short(eff_values) if eff_values else ''} (verified "
            f"dBIC {dbic:+.1f}; explains {100 * frac:.0f} % of the lines' mismatch in the fit window, "
            f"{100 * held:.0f} % held out)")
        return evs, idents

    @staticmethod
    def _fit_runs(ctxs: list[Correlator], use: list[int], variants: list[dict]) -> dict[int, list[Evaluation]]:
        """Fit-window runs of ``variants`` on the records ``use`` (one batch for all of them)."""
        run_batch([(ctxs[i].runner, v, ctxs[i].fit_s) for i in use for v in variants])
        return {i: ctxs[i].evaluate_many(variants) for i in use}

    def _verified(self, ctxs, use, params, all_lines, W, Q0):
        """Full-length runs of ``params``, each record aligned by the phases of the lines it predicts, not by
        cross-correlation (a strong line the model still lacks would pull a cross-correlation off); the
        delay-free weighted residuals after and before, stacked over the records ``use``."""
        run_batch([(c.runner, params, c.full_s) for c in ctxs])
        evs, after, before = [], [], []
        for i, ctx in enumerate(ctxs):
            ev = ctx.evaluate(params)
            if i in W:
                after_fit, tau_ev = self.delay_free(self.ratio(ctx, ev, all_lines[i]), all_lines[i], W[i])
                old_delay, ctx.delay = ctx.delay, ctx.delay + tau_ev
                ev = ctx.evaluate(params)  # the same run (cached), sampled at the delay the lines give
                ctx.delay = old_delay
                after.append(after_fit)
                before.append(self.delay_free(Q0[i], all_lines[i], W[i])[0])
            evs.append(ev)
        if len(after) == 1:
            return evs, after[0], before[0]
        return evs, np.concatenate(after), np.concatenate(before)

    def _mismatch(self, ctx: Correlator, before: Evaluation, after: Evaluation, lines: list[float], part: str
                  ) -> np.ndarray:
        """``[e0, e1]``: the lines' weighted mismatch (delay removed) before and after on ``part``."""
        w = self.weights(ctx, lines, part)
        e0 = float(np.sum(self.delay_free(self.ratio(ctx, before, lines, part), lines, w)[0] ** 2))
        e1 = float(np.sum(self.delay_free(self.ratio(ctx, after, lines, part), lines, w)[0] ** 2))
        return np.array([e0, e1])

    def _explained(self, ctx: Correlator, before: Evaluation, after: Evaluation, lines: list[float], part: str
                   ) -> float:
        """Share of the lines' weighted mismatch (delay removed) that the update removes on ``part``."""
        return _share(self._mismatch(ctx, before, after, lines, part))


def _share(e: np.ndarray) -> float:
    """``1 - e1 / e0`` of a mismatch pair (0 when there was none)."""
    e0, e1 = float(e[0]), float(e[1])
    return 1.0 - e1 / e0 if e0 > 0 else 0.0


def widen(fit, std: dict) -> None:
    """Raise each standard deviation of ``fit`` (a :class:`cosim.correlation.effects.Fit`) to ``std``'s where larger."""
    for n, v in std.items():
        if math.isfinite(v) and v > fit.std.get(n, 0.0):
            fit.std[n] = float(v)


def _short(values: dict) -> str:
    return "{" + ", ".join(f"{k} = {v:.4g}" for k, v in values.items()) + "}"
