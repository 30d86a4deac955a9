"""Effects that shape the floor and every line: mount resonance, floor corrections, brush noise.

Broadband, honestly (docs/correlation.md): a floor that the model misses is first offered to
corrections of nominal parameters within their datasheet spreads (:class:`FloorCorrection`: the
flexspline stiffness and damping set the output-body resonance that shapes the floor).  Brush
noise (:class:`SlipRingNoise`) comes after, and only with a signature those corrections cannot
produce: a brush-noise torque passes to Tz above the output-body resonance and up to its own
bandwidth, so its excess reaches well above the resonance (``3 f_res``), where the resonance's
stiffness and damping no longer act.  A floor excess that fails that test is reported under
``unexplained`` with ``kind = "broadband"``, never absorbed by a noise term.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import optimize

from cosim.correlation.effects import Effect, Fit, Proposal
from cosim.correlation.fit import serial_inflation

# relative finite-difference steps (log scale) of the floor-correction sensitivity runs
LOG_STEPS = {"stiffness": math.log(1.05), "structural_damping": math.log(1.25)}
# datasheet spreads as bounds, factors on the nominal value: stiffness 2 sigma of its 10 % spread;
# flexspline damping is not on the datasheet: a factor of 2 either way
SPREAD_BOUNDS = {"stiffness": (0.8, 1.2), "structural_damping": (0.5, 2.0)}
MOUNT_PHASE_RMS = 0.8  # rad: rms phase residual of the lines a mount may leave


def mount_response(f, fn: float, zeta: float) -> np.ndarray:
    """Second-order mount ``H = 1 / (1 - r^2 + 2 i zeta r)``, ``r = f / fn``."""
    r = np.asarray(f) / fn
    return 1.0 / (1.0 - r ** 2 + 2j * zeta * r)


class MountResonance(Effect):
    name, role = "mount_resonance", "loads"
    description = ("second-order mount / dynamometer resonance between SADM and sensor: shapes every line by "
                   "|H(f)|")
    locked = False
    nrmse_test = False

    def bounds(self, ctx):
        # bolted metallic mounts and dynamometer tables: 1-20 % of critical damping
        return {"mount_frequency": (2.0, 0.45 * ctx.fs), "mount_damping": (0.01, 0.2)}

    def propose(self, ctx, cur, residual):
        if ctx.value(self.role, "mount_frequency", cur.params) != 0.0:
            return None
        return Proposal(self, [])

    def fit(self, ctx, prop, cur, evs, lines):
        d = np.abs(ctx.record_lines(lines))
        mc = ctx.model_lines(cur, lines)
        m = np.abs(mc)
        eps = ctx.line_floor(lines)
        ok = (d > 10 * eps) & (m > 10 * eps)
        if ok.sum() < 5:
            return None
        fr = np.asarray(lines)[ok]
        g = np.log(d[ok] / m[ok])
        if g.max() < math.log(1.5):
            return None

        def resid(x):
            return np.log(np.abs(mount_response(fr, math.exp(x[0]), math.exp(x[1])))) - g

        f0 = fr[int(np.argmax(g))]
        lo, hi = self.bounds(ctx)["mount_frequency"]
        best = None
        for z0 in (0.02, 0.05, 0.15):
            sol = optimize.least_squares(resid, [math.log(min(max(f0, lo * 1.01), hi * 0.99)), math.log(z0)],
                                         bounds=([math.log(lo), math.log(0.005)], [math.log(hi), math.log(0.5)]))
            if best is None or sol.cost < best.cost:
                best = sol
        # the phase of the lines carries the damping too: refine on the complex ratio record / model,
        # H(f) exp(-2 pi i f tau), with a residual delay tau of the facility chain
        zr = ctx.record_lines(lines)[ok] / mc[ok]

        def cresid(x):
            h = mount_response(fr, math.exp(x[0]), math.exp(x[1])) * np.exp(-2j * np.pi * fr * x[2])
            q = zr / h
            return np.concatenate([np.log(np.abs(q)), np.angle(q)])

        sol = optimize.least_squares(cresid, [best.x[0], best.x[1], 0.0], bounds=(
            [math.log(lo), math.log(0.005), -2e-3], [math.log(hi), math.log(0.5), 2e-3]))
        # how well the resonance's phase curve explains the lines' phases: rms over the lines, weighted by
        # the record's line amplitude (a weak line's phase is mostly noise and model error), rad
        wgt = d[ok] / d[ok].sum()
        phase_rms = float(np.sqrt(np.sum(wgt * cresid(sol.x)[len(fr):] ** 2)))
        ctx.say(f"mount fit: phase residual {phase_rms:.2f} rad rms over {len(fr)} lines")
        fn, zeta = math.exp(sol.x[0]), math.exp(sol.x[1])
        dof = max(2 * len(fr) - 3, 1)
        try:
            cov = (2 * sol.cost / dof) * np.linalg.inv(sol.jac.T @ sol.jac)
        except np.linalg.LinAlgError:
            cov = np.full((3, 3), np.inf)
        # the lines' misfit is the model's own form error, smooth over frequency: widen the covariance
        # and cut the degrees of freedom by the residuals' serial correlation (fit.serial_inflation)
        infl = serial_inflation(sol.fun[:len(fr)], sol.fun[len(fr):])
        cov, dof = cov * infl, max(int(2 * len(fr) / infl) - 3, 1)
        fp, pm = ctx.model_floor_psd(cur)
        pred = ctx.objective(cur, lines, model_lines=np.abs(mc * mount_response(lines, fn, zeta)),
                             model_floor=pm * np.abs(mount_response(fp, fn, zeta)) ** 2)
        unit = ctx.roles[self.role]
        values = {"mount_frequency": fn, "mount_damping": zeta}
        std = {"mount_frequency": fn * math.sqrt(max(cov[0, 0], 0)),
               "mount_damping": zeta * math.sqrt(max(cov[1, 1], 0))}
        prop.signature = [fn]
        logs = {"mount_frequency": math.sqrt(max(cov[0, 0], 0)), "mount_damping": math.sqrt(max(cov[1, 1], 0))}
        return Fit({**cur.params, f"{unit}.mount_frequency": fn, f"{unit}.mount_damping": zeta}, values, 2, pred, std,
                   dof, 0.0, {"log": logs, "phase_rms": phase_rms})

    def check(self, ctx, prop, fit, before, after):
        """A resonance turns the phase of the lines it shapes (-90 deg at fn, -180 deg above): a record
        whose lines grow without that phase is a model-form mismatch, not a mount."""
        if fit.data["phase_rms"] > MOUNT_PHASE_RMS:
            return (f"the lines' phases do not follow a resonance (rms phase residual {fit.data['phase_rms']:.2f} rad "
                    f"> {MOUNT_PHASE_RMS}): their amplitudes differ for another reason")
        return None


class FloorCorrection(Effect):
    """Flexspline stiffness and damping within their spreads, fitted on the line-free floor."""

    name, role = "floor_correction", "hd"
    description = ("Harmonic Drive stiffness and structural damping within their datasheet spreads: the "
                   "output-body resonance and its damping shape the floor")
    locked = False
    nrmse_test = False

    def _nominal(self, ctx) -> dict[str, float]:
        return {p: ctx.nominal(self.role, p) for p in LOG_STEPS}

    def bounds(self, ctx):
        nom = self._nominal(ctx)
        return {p: (nom[p] * lo, nom[p] * hi) for p, (lo, hi) in SPREAD_BOUNDS.items()}

    def propose(self, ctx, cur, residual):
        if ctx.nominal(self.role, "stiffness_model") not in (0, 0.0):
            return None  # the piecewise law has three stiffnesses: not this correction
        f_res = ctx.model_resonance(cur)
        if f_res is None:
            return None
        pts = ctx.broadband_points()
        r = ctx.broadband_residuals(cur)
        near = (pts >= f_res / 3) & (pts <= 3 * f_res)
        if near.sum() < 3 or float(np.sqrt(np.mean(r[near] ** 2))) < 3.0:
            return None
        return Proposal(self, [f_res], update=True)

    def variants(self, ctx, prop, cur):
        unit = ctx.roles[self.role]
        out = []
        for p, step in LOG_STEPS.items():
            v = ctx.value(self.role, p, cur.params)
            out.append({**cur.params, f"{unit}.{p}": v * math.exp(step)})
        return out

    def fit(self, ctx, prop, cur, evs, lines):
        unit = ctx.roles[self.role]
        r0 = ctx.objective(cur, lines)
        jac = np.column_stack([(ctx.objective(e, lines) - r0) / LOG_STEPS[p] for p, e in zip(LOG_STEPS, evs,
                                                                                             strict=True)])
        cur_v = {p: ctx.value(self.role, p, cur.params) for p in LOG_STEPS}
        b = self.bounds(ctx)
        lo = [math.log(b[p][0] / cur_v[p]) for p in LOG_STEPS]
        hi = [math.log(b[p][1] / cur_v[p]) for p in LOG_STEPS]
        if any(lo_ >= hi_ for lo_, hi_ in zip(lo, hi, strict=True)):
            return None
        sol = optimize.lsq_linear(jac, -r0, bounds=(lo, hi))
        pred = r0 + jac @ sol.x
        dof = max(len(r0) - 2, 1)
        s2 = float(np.sum(pred ** 2)) / dof
        try:
            cov = s2 * np.linalg.inv(jac.T @ jac)
        except np.linalg.LinAlgError:
            cov = np.full((2, 2), np.inf)
        # a floor's misfit is smooth over frequency, as the mount's is (fit.serial_inflation)
        infl = serial_inflation(pred[:len(lines)], pred[len(lines):])  # lines, then floor points
        cov, dof = cov * infl, max(int(len(r0) / infl) - 2, 1)
        values = {p: cur_v[p] * math.exp(x) for p, x in zip(LOG_STEPS, sol.x, strict=True)}
        logs = {p: math.sqrt(max(cov[i, i], 0.0)) for i, p in enumerate(LOG_STEPS)}
        std = {p: values[p] * logs[p] for p in LOG_STEPS}
        return Fit({**cur.params, **{f"{unit}.{p}": v for p, v in values.items()}}, values, 2, pred, std, dof, 0.0,
                   {"log": logs})


class SlipRingNoise(Effect):
    """Band-limited brush friction noise, fitted on the floor excess (it scales with ``noise_rms^2``)."""

    name, role = "slip_ring_noise", "slip_ring"
    description = "band-limited brush friction noise: broadband floor elevation up to its bandwidth"
    locked = False
    nrmse_test = False
    after = ("floor_correction",)

    def bounds(self, ctx):
        return {"noise_rms": (0.0, ctx.nominal(self.role, "coulomb") or 0.05), "noise_bandwidth": (1.0, ctx.f_hi)}

    def propose(self, ctx, cur, residual):
        if ctx.value(self.role, "noise_rms", cur.params) != 0.0:
            return None
        band = ctx.floor_excess_band(cur)
        if band is None:
            return None
        f_res = ctx.output_body_resonance(cur)
        if f_res is not None and band[1] < 3 * f_res:
            ctx.note(f"floor excess {band[0]:.3g}-{band[1]:.3g} Hz stays within 3 x the output-body resonance "
                     f"({f_res:.3g} Hz): a model-form mismatch a brush noise cannot be told from; not fitted")
            return None
        return Proposal(self, [])

    def variants(self, ctx, prop, cur):
        unit = ctx.roles[self.role]
        ex = ctx.floor_excess(cur)
        prop.data.update(corner=max(ex["corner"], 1.0), trial=max(ex["rms"], 1e-6))
        return [{**cur.params, f"{unit}.noise_rms": prop.data["trial"], f"{unit}.noise_bandwidth": prop.data["corner"]}]

    def fit(self, ctx, prop, cur, evs, lines):
        unit = ctx.roles[self.role]
        fp, pdm = ctx.record_floor_psd()
        _, pmm = ctx.model_floor_psd(cur)
        _, pt = ctx.model_floor_psd(evs[0])
        dp = pt - pmm
        band = ctx.in_band(fp) & (dp > 0)
        if band.sum() < 5:
            return None
        ratio = np.maximum(pdm - pmm - ctx.white_psd, 0)[band] / dp[band]
        scale = max(float(np.median(ratio)), 1e-6)
        rms = prop.data["trial"] * math.sqrt(scale)
        # spread of the per-bin power ratio -> std of the rms (half the relative std of the power)
        lr = np.log(np.maximum(ratio, 1e-12))
        rel = 0.5 * float(np.std(lr)) / math.sqrt(max(len(lr), 1))
        corner = prop.data["corner"]
        pred = ctx.objective(cur, lines, model_floor=pmm + scale * np.maximum(dp, 0))
        values = {"noise_rms": rms, "noise_bandwidth": corner}
        std = {"noise_rms": rms * rel, "noise_bandwidth": corner * math.log(1.5)}
        logs = {"noise_rms": rel, "noise_bandwidth": math.log(1.5) / 1.96}
        return Fit({**cur.params, f"{unit}.noise_rms": rms, f"{unit}.noise_bandwidth": corner}, values, 2, pred, std,
                   max(len(lr) - 2, 1), ctx.transfer_eps, {"log": logs, "frequencies": ("noise_bandwidth",)})

