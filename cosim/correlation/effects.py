"""Candidate effects of the correlation loop, as classes (the catalogue).

Every effect lives in a unit as parameters that are zero (off) in the nominal model, so the
correlation adds it without changing any interface.  An effect class declares

- its unit role (``sade``, ``motor``, ``hd``, ``slip_ring``, ``loads``) and parameters, each with
  **physical bounds** at the operating point (:meth:`Effect.bounds`);
- :meth:`Effect.propose`: whether the residual shows its signature, as a :class:`Proposal` with the
  signature lines and the number of alternatives searched to find it (look-elsewhere);
- :meth:`Effect.variants` + :meth:`Effect.fit`: the model runs it needs and the fit they give
  (parameters, predicted objective, intervals);
- :meth:`Effect.check`: its own falsification test, on top of the loop's generic ones (bounds,
  verified information criterion, held-out part of the record, phase lock to the drive for
  ``locked`` effects, whole-record errors).

The loop (:mod:`cosim.correlation.loop`) holds no branch on an effect's name: adding an effect is
one class here (or in :mod:`cosim.correlation.broadband`) registered in :func:`catalogue`.

Drive frequencies of an operating point (full-step rate ``f_s``): electrical ``f_e = f_s / 4``,
microstep ``f_mu = mu f_s``, wave generator (rotor) ``f_wg = f_s / (4 Nr)``, output ``f_wg / N``
(:class:`cosim.analysis.drive_orders.DriveFrequencies`, shared with the figures of ``cosim run``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from cosim.correlation.fit import complex_lstsq, interval, polar_std

if TYPE_CHECKING:  # the loop is the context every effect is given
    from cosim.correlation.loop import Correlator, Evaluation


@dataclass(frozen=True)
class BearingGeometry:
    """Wave-generator bearing geometry: where a bearing can put torque ripple.

    Orders per wave-generator revolution (inner race on the WG plug, outer race on the
    flexspline, which is nearly still): cage ``FTF = (1 - c)/2``, ball spin
    ``BSF = (D / 2d)(1 - c^2)``, outer race ``BPFO = z (1 - c)/2``, inner race ``BPFI = z (1 + c)/2``,
    ``c = (d/D) cos(alpha)``; harmonics 1..``harmonics``; each order is known to ``tolerance``
    (relative: geometry and contact angle under load).  Default: an 11-ball thin-section bearing,
    d/D = 0.2 (BPFO = 4.4, the HarmonicDrive FMU's default ``bearing_ripple_order`` 4.37).
    """

    balls: int = 11
    ball_to_pitch: float = 0.2
    contact_angle: float = 0.0
    harmonics: int = 8
    tolerance: float = 0.02

    def orders(self) -> list[tuple[str, float]]:
        c = self.ball_to_pitch * math.cos(self.contact_angle)
        base = {"FTF": 0.5 * (1 - c), "BSF": (1 - c * c) / (2 * self.ball_to_pitch),
                "BPFO": 0.5 * self.balls * (1 - c), "BPFI": 0.5 * self.balls * (1 + c)}
        return [(f"{h} {k}" if h > 1 else k, h * v) for k, v in base.items() for h in range(1, self.harmonics + 1)]


@dataclass(frozen=True)
class Param:
    """A fitted parameter: name in its unit, SI unit, finite-difference step of the sensitivity runs."""

    name: str
    unit: str
    step: float = 0.0


@dataclass
class Proposal:
    """A candidate as the residual suggests it.

    Attributes
    ----------
    effect : the effect.
    signature : Hz, the lines it is fitted on.
    fixed : ``{"unit.param": value}`` set, not fitted (a bearing order).
    searched : alternatives searched to find it (look-elsewhere, :func:`criteria.look_elsewhere`).
    update : a correction of a parameter that is already on in the nominal model.
    predicts : Hz, lines it predicts but was not fitted on (checked by :meth:`Effect.check`).
    data : what the effect keeps between :meth:`Effect.variants` and :meth:`Effect.fit`.
    """

    effect: Effect
    signature: list[float]
    fixed: dict = field(default_factory=dict)
    searched: int = 1
    update: bool = False
    predicts: list[float] = field(default_factory=list)
    data: dict = field(default_factory=dict)


@dataclass
class Fit:
    """A candidate's fit: full parameter set, its own values, predicted objective and intervals."""

    params: dict
    values: dict
    k: int
    predicted: np.ndarray
    std: dict = field(default_factory=dict)
    dof: int = 1
    rel_model: float = 0.0
    data: dict = field(default_factory=dict)

    def intervals(self) -> dict[str, list[float]]:
        """95 % interval of every fitted value (:func:`cosim.correlation.fit.interval`); a value fitted on
        a log scale (``data["log"]``: name -> std of its logarithm) gets the matching multiplicative one."""
        out = {}
        for n, s in self.std.items():
            if n not in self.values or not math.isfinite(s):
                continue
            v = float(self.values[n])
            # the transfer path's gain error scales what is read through it (a size), not a frequency
            rel = 0.0 if n in self.data.get("frequencies", ()) else self.rel_model
            if n in self.data.get("log", {}):
                out[n] = interval(v, self.data["log"][n], self.dof, rel, log=True)
            elif n.endswith("_phase"):
                # a phase is on a circle: an interval wider than the whole circle says only "undetermined"
                lo, hi = interval(v, float(s), self.dof, 0.0)
                out[n] = [max(lo, v - math.pi), min(hi, v + math.pi)]
            else:
                out[n] = interval(v, float(s), self.dof, rel)
        return out


class Effect:
    """Base class of a candidate effect (see the module docstring)."""

    name = ""
    role = ""
    description = ""
    locked = True          # its lines are phase-locked to the drive angle
    # whole-record NRMSE may not get worse: asked of effects whose lines' phase is fitted (line effects);
    # not of a random process (a noise realisation cannot match the record's) nor of an effect that
    # shapes lines by amplitude (a mount moves the phase of the lines near its resonance, where a model's
    # own phase error then grows the time-domain error even as the amplitudes come right)
    nrmse_test = True
    after: tuple[str, ...] = ()  # labels of effects to try (accept or reject) before this one

    def label(self) -> str:
        return self.name

    def bounds(self, ctx: Correlator) -> dict[str, tuple[float, float]]:
        """Physical range of every fitted value at the operating point (SI units)."""
        return {}

    def propose(self, ctx: Correlator, cur: Evaluation, residual: list[dict]) -> Proposal | None:
        raise NotImplementedError

    def at(self, ctx: Correlator, cur: Evaluation, fixed: dict) -> Proposal | None:
        """The effect at this record's operating point, with the values another record of a test campaign
        chose (``fixed``, e.g. a bearing order), to be fitted here too (:mod:`cosim.correlation.campaign`);
        None: it is fitted only where the residual proposes it (a floor effect)."""
        return None

    def variants(self, ctx: Correlator, prop: Proposal, cur: Evaluation) -> list[dict]:
        """Parameter sets of the model runs (fit window) the fit needs."""
        return []

    def fit(self, ctx: Correlator, prop: Proposal, cur: Evaluation, evs: list[Evaluation], lines: list[float]
            ) -> Fit | None:
        raise NotImplementedError

    def refine(self, ctx: Correlator, prop: Proposal, fit: Fit, cur: Evaluation, lines: list[float]) -> Fit:
        """Further model runs that improve the fit before verification (default: none)."""
        return fit

    def check(self, ctx: Correlator, prop: Proposal, fit: Fit, before: Evaluation, after: Evaluation) -> str | None:
        """The effect's own falsification test: None if it passes, else the reason it fails."""
        return None

    def coordinates(self, ctx: Correlator, params: dict) -> tuple[np.ndarray, list[float]] | None:
        """Coordinates in which the effect is linear and their finite-difference steps, for a joint fit
        with the hardware's parameters (:mod:`cosim.correlation.identify`); None: not refitted jointly."""
        return None

    def from_coordinates(self, ctx: Correlator, theta: np.ndarray, fixed: dict, cov: np.ndarray | None = None
                         ) -> tuple[dict, dict, dict]:
        """``({"unit.param": v}, values, std)`` of coordinates ``theta`` (std from their covariance ``cov``)."""
        raise NotImplementedError


class LineEffect(Effect):
    """An effect whose lines are linear in its coordinates: ``("real", Param)`` or
    ``("polar", amplitude Param, phase Param)`` (linear in ``(A cos p, A sin p)``)."""

    coords: tuple = ()

    def orders(self, ctx: Correlator) -> list[float]:
        """Hz: the effect's signature at the operating point (first line = primary)."""
        raise NotImplementedError

    def amplitude_name(self) -> str:
        return self.coords[0][1].name

    def propose(self, ctx, cur, residual):
        sig = [f for f in self.orders(ctx) if ctx.s.f_min <= f <= ctx.f_hi]
        if not sig:
            return None
        update = ctx.nominal(self.role, self.amplitude_name()) != 0.0
        if any(abs(r["freq_hz"] - sig[0]) <= ctx.tol_hz for r in residual) or (update and ctx.line_off(cur, sig[0])):
            return Proposal(self, sig, update=update)
        return None

    def at(self, ctx, cur, fixed):
        # its lines are drive orders: they exist at every operating point whose band holds them
        sig = [f for f in self.orders(ctx) if ctx.s.f_min <= f <= ctx.f_hi]
        if not sig:
            return None
        return Proposal(self, sig, dict(fixed), update=ctx.nominal(self.role, self.amplitude_name()) != 0.0)

    # coordinates <-> parameters
    def _theta(self, ctx, params: dict) -> tuple[np.ndarray, list[float]]:
        vals, steps = [], []
        for c in self.coords:
            if c[0] == "real":
                vals.append(ctx.value(self.role, c[1].name, params))
                steps.append(c[1].step)
            else:
                a, p = ctx.value(self.role, c[1].name, params), ctx.value(self.role, c[2].name, params)
                vals += [a * math.cos(p), a * math.sin(p)]
                steps += [c[1].step, c[1].step]
        return np.asarray(vals), steps

    def _params(self, ctx, theta: np.ndarray, fixed: dict) -> dict:
        unit = ctx.roles[self.role]
        out, i = dict(fixed), 0
        for c in self.coords:
            if c[0] == "real":
                out[f"{unit}.{c[1].name}"] = float(theta[i])
                i += 1
            else:
                out[f"{unit}.{c[1].name}"] = float(math.hypot(theta[i], theta[i + 1]))
                out[f"{unit}.{c[2].name}"] = float(math.atan2(theta[i + 1], theta[i]))
                i += 2
        return out

    def coordinates(self, ctx, params):
        return self._theta(ctx, params)

    def from_coordinates(self, ctx, theta, fixed, cov=None):
        values, std = self._values_std(theta, np.zeros((len(theta), len(theta))) if cov is None else cov)
        return self._params(ctx, theta, fixed), values, std

    def _values_std(self, theta: np.ndarray, cov: np.ndarray) -> tuple[dict, dict]:
        values, std, i = {}, {}, 0
        for c in self.coords:
            if c[0] == "real":
                values[c[1].name] = float(theta[i])
                std[c[1].name] = math.sqrt(max(cov[i, i], 0.0))
                i += 1
            else:
                sa, sp = polar_std(theta[i], theta[i + 1], cov[i:i + 2, i:i + 2])
                values[c[1].name] = float(math.hypot(theta[i], theta[i + 1]))
                values[c[2].name] = float(math.atan2(theta[i + 1], theta[i]))
                std[c[1].name], std[c[2].name] = sa, sp
                i += 2
        return values, std

    def variants(self, ctx, prop, cur):
        theta, steps = self._theta(ctx, {**cur.params, **prop.fixed})
        out = []
        for j in range(len(theta)):
            th = theta.copy()
            th[j] += steps[j]
            out.append({**cur.params, **self._params(ctx, th, prop.fixed)})
        return out

    def fit(self, ctx, prop, cur, evs, lines):
        theta, steps = self._theta(ctx, {**cur.params, **prop.fixed})
        sig = prop.signature
        m0 = ctx.model_lines(cur, sig)
        jac = np.column_stack([(ctx.model_lines(e, sig) - m0) / steps[j] for j, e in enumerate(evs)])
        lf = complex_lstsq(jac, ctx.record_lines(sig) - m0, ctx.line_noise(sig))
        m0l = ctx.model_lines(cur, lines)
        jl = np.column_stack([(ctx.model_lines(e, lines) - m0l) / steps[j] for j, e in enumerate(evs)])
        theta1 = theta + lf.dtheta
        values, std = self._values_std(theta1, lf.cov)
        pred = ctx.objective(cur, lines, model_lines=np.abs(m0l + jl @ lf.dtheta))
        # cov, jl (Jacobian on the round's line set) and theta0: a test campaign combines the records' fits
        return Fit({**cur.params, **self._params(ctx, theta1, prop.fixed)}, values, len(theta1), pred, std, lf.dof,
                   ctx.transfer_eps, {"jac": jac, "theta": theta1, "cov": lf.cov, "jl": jl, "theta0": theta})

    def refine(self, ctx, prop, fit, cur, lines):
        """Chord (simplified Newton) steps with the first Jacobian until the coordinates settle."""
        jac, theta = fit.data["jac"], fit.data["theta"]
        sig = prop.signature
        for _ in range(2):
            ev = ctx.evaluate_many([fit.params])[0]
            lf = complex_lstsq(jac, ctx.record_lines(sig) - ctx.model_lines(ev, sig), ctx.line_noise(sig))
            _, steps = self._theta(ctx, fit.params)
            if np.all(np.abs(lf.dtheta) <= 0.02 * np.maximum(np.abs(theta), 0.05 * np.asarray(steps))):
                break
            theta = theta + lf.dtheta
            values, _ = self._values_std(theta, np.zeros((len(theta), len(theta))))  # values only
            fit = Fit({**fit.params, **self._params(ctx, theta, prop.fixed)}, {**fit.values, **values}, fit.k,
                      fit.predicted, fit.std, fit.dof, fit.rel_model, {"jac": jac, "theta": theta})
        return fit


def _real(name: str, unit: str, step: float) -> tuple:
    return ("real", Param(name, unit, step))


def _polar(name: str, unit: str, step: float) -> tuple:
    return ("polar", Param(name, unit, step), Param(f"{name}_phase", "rad"))


class PhaseCurrentOffset(LineEffect):
    name, role = "phase_current_offset", "sade"
    description = ("DC offset of a coil current reference: torque ripple at the electrical frequency "
                   "(T = -Km delta sin(Nr phi)) and its mixing with the detent at 4 f_e +- f_e")
    coords = (_real("offset_coil1", "A", 2e-3), _real("offset_coil2", "A", 2e-3))

    def orders(self, ctx):
        return [ctx.drive.f_e, 3 * ctx.drive.f_e, 5 * ctx.drive.f_e]

    def bounds(self, ctx):
        # a DC offset beyond 10 % of the peak current would be a failed SADE, not a subtle effect
        lim = 0.1 * abs(ctx.op.peak_current)
        return {"offset_coil1": (-lim, lim), "offset_coil2": (-lim, lim)}


class PhaseGainImbalance(LineEffect):
    name, role = "phase_gain_imbalance", "sade"
    description = "coil-2 current gain error: Km g I sin(theta) cos(theta) ripple at 2 f_e"
    coords = (_real("gain_error_coil2", "1", 0.02),)

    def orders(self, ctx):
        return [2 * ctx.drive.f_e, 6 * ctx.drive.f_e]

    def bounds(self, ctx):
        return {"gain_error_coil2": (-0.2, 0.2)}  # current-sense resistor / DAC gain tolerances


class DetentTorque(LineEffect):
    name, role = "detent_torque", "motor"
    description = "detent (cogging) torque -Td sin(4 Nr phi + phase): line at the full-step rate 4 f_e"
    coords = (("polar", Param("detent_torque", "N.m", 2e-3), Param("detent_phase", "rad")),)

    def orders(self, ctx):
        return [4 * ctx.drive.f_e, 8 * ctx.drive.f_e]

    def bounds(self, ctx):
        # detent of a hybrid stepper: a few to 20 % of the holding torque Km Ipeak
        hold = ctx.nominal("motor", "torque_constant") * max(abs(ctx.op.peak_current), 0.1)
        return {"detent_torque": (0.0, max(0.2 * hold, 3 * ctx.nominal("motor", "detent_torque")))}


def harmonic_orders(k: int) -> tuple[int, ...]:
    """Electrical orders of torque-angle harmonic K in the motor torque.

    With coil 2 a quarter electrical period behind coil 1, the two coils' harmonic terms add
    to -h I [cos(theta) sin(K x + p) + sin(theta) sin(K x + p - K pi/2)]: for K = 1 mod 4 only
    (K-1) f_e survives, for K = 3 mod 4 only (K+1) f_e (K = 3: the full-step line 4 f_e, the
    detent's), for even K both.
    """
    if k % 4 == 1:
        return (k - 1,)
    if k % 4 == 3:
        return (k + 1,)
    return (k - 1, k + 1)


class TorqueHarmonic(LineEffect):
    role = "motor"
    name = "torque_harmonic"

    def __init__(self, k: int):
        self.k = k
        self.coords = (_polar(f"torque_harmonic_{k}", "1", 0.01),)
        self.description = (f"torque-angle harmonic {k} of the coil torque: ripple at "
                            + " and ".join(f"{n} f_e" for n in harmonic_orders(k)))

    def label(self):
        return f"torque_harmonic (K={self.k})"

    def orders(self, ctx):
        return [n * ctx.drive.f_e for n in harmonic_orders(self.k)]

    def bounds(self, ctx):
        # relative to the fundamental: a few percent of the holding torque (hybrid steppers)
        return {f"torque_harmonic_{self.k}": (0.0, 0.1)}


class KinematicError(LineEffect):
    role = "hd"
    name = "kinematic_error"

    def __init__(self, n: int):
        self.n = n
        self.coords = (_polar(f"kinematic_error_{n}x", "rad", 2e-5),)
        self.description = (f"Harmonic Drive transmission error A sin({n} phi_wg + phase) at the output: torque "
                            f"at {n} f_wg through the flexspline stiffness")

    def label(self):
        return f"kinematic_error ({self.n}x)"

    def orders(self, ctx):
        return [self.n * ctx.drive.f_wg, 2 * self.n * ctx.drive.f_wg]

    def bounds(self, ctx):
        return {f"kinematic_error_{self.n}x": (0.0, 1.0e-3)}  # ~3.4 arcmin: beyond any CSF class


class BearingRipple(LineEffect):
    """Wave-generator bearing torque ripple at a bearing order (:class:`BearingGeometry`).

    The order is not free: only the geometry's orders (within its tolerance) are searched, and
    the search pays ``2 ln M``.  Fitted on its main line only, it must predict its speed-modulation
    sidebands ``4 f_e +- r f_wg``, ``8 f_e +- r f_wg``: a line at one operating point that shows no
    predicted sideband cannot be told from a facility tone and is left unexplained.
    """

    name, role = "bearing_ripple", "hd"
    description = "wave-generator bearing torque ripple at a ball-pass order of the WG rotation"
    coords = (_polar("bearing_ripple", "N.m", 2e-4),)

    def __init__(self, geometry: BearingGeometry | None = None):
        self.geometry = geometry or BearingGeometry()

    def bounds(self, ctx):
        return {"bearing_ripple": (0.0, 0.01)}

    def propose(self, ctx, cur, residual):
        f_wg, f_e = ctx.drive.f_wg, ctx.drive.f_e
        if f_wg <= 0 or ctx.value(self.role, "bearing_ripple", cur.params) != 0.0:
            return None
        bin_hz = ctx.fs / ctx.fit_n
        best, searched = None, 0
        for _, order in self.geometry.orders():
            f0 = order * f_wg
            half = max(self.geometry.tolerance * f0, 0.5 * bin_hz)
            if not ctx.s.f_min <= f0 <= ctx.f_hi:
                continue
            searched += max(1, int(round(2 * half / bin_hz)))
            for r in residual:
                if abs(r["freq_hz"] - f0) <= half + ctx.tol_hz and abs(r["freq_hz"] / f_e - round(r["freq_hz"] / f_e)) \
                        * f_e > 0.3 * bin_hz:  # an electrical order is not a bearing
                    w = r["amplitude"] - r["model"]
                    if best is None or w > best[0]:
                        best = (w, r["freq_hz"] / f_wg)
        if best is None:
            return None
        order = best[1]
        fr = order * f_wg
        return Proposal(self, [fr], {f"{ctx.roles['hd']}.bearing_ripple_order": float(order)}, searched,
                        predicts=self._sidebands(ctx, fr))

    @staticmethod
    def _sidebands(ctx, fr: float) -> list[float]:
        """Hz: the speed-modulation sidebands ``4 f_e +- fr``, ``8 f_e +- fr`` inside the band."""
        f_e = ctx.drive.f_e
        return [x for n in (4, 8) for x in (n * f_e - fr, n * f_e + fr) if ctx.s.f_min <= x <= ctx.f_hi]

    def at(self, ctx, cur, fixed):
        # the order another record chose, at this record's wave-generator speed (a fixed tone is not there)
        key = f"{ctx.roles['hd']}.bearing_ripple_order"
        if key not in fixed or ctx.drive.f_wg <= 0:
            return None
        fr = float(fixed[key]) * ctx.drive.f_wg
        if not ctx.s.f_min <= fr <= ctx.f_hi:
            return None
        return Proposal(self, [fr], dict(fixed), predicts=self._sidebands(ctx, fr))

    def check(self, ctx, prop, fit, before, after):
        """Its sidebands (not fitted) must be seen and must come closer to the record."""
        if not prop.predicts:
            return "no sideband inside the band: unfalsifiable at this operating point"
        d = np.abs(ctx.record_lines(prop.predicts))
        b = np.abs(ctx.model_lines(before, prop.predicts))
        a = np.abs(ctx.model_lines(after, prop.predicts))
        seen = d > ctx.s_threshold * ctx.line_floor(prop.predicts)
        if not seen.any():
            return ("its predicted sidebands are below the detection threshold: a line at one operating point "
                    "that cannot be told from a facility tone")
        if np.sum(np.abs(d[seen] - a[seen])) >= np.sum(np.abs(d[seen] - b[seen])):
            return "its predicted sidebands do not come closer to the record"
        return None


def catalogue(geometry: BearingGeometry | None = None) -> list[Effect]:
    """Every candidate effect (line effects here, floor effects in :mod:`cosim.correlation.broadband`)."""
    from cosim.correlation.broadband import FloorCorrection, MountResonance, SlipRingNoise

    return [PhaseCurrentOffset(), PhaseGainImbalance(), DetentTorque(), *(TorqueHarmonic(k) for k in (2, 3, 4)),
            *(KinematicError(n) for n in (1, 2)), BearingRipple(geometry), MountResonance(), FloorCorrection(),
            SlipRingNoise()]

