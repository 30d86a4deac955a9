"""Step loop of the breadboard hardware emulator (:mod:`cosim.testbench.emulator`).

Plain Python floats, local variables and closures only: no numpy and no attribute look-up per
step.  The equations, the numerical scheme and the choices are documented in the docstring of
:mod:`cosim.testbench.emulator`; this module only implements them.

Scheme per integration step ``dt = 1 / rate_hz`` from ``t_k = k dt``:

1. SADE sample (every ``m = rate_hz / controller_rate_hz`` steps): reference table, DAC, PI.
2. Smooth mechanics (all torques but the dry friction) with the chosen integrator; the coil
   currents inside the step are the exact exponential solution with the voltage and the back-EMF
   held at their start-of-step values.  The first stage, corrected exactly (the smooth torques
   are linear in the velocities) to the state of ``t_k`` before the first friction half, gives the
   smooth part of ``Tz(t_k)``; the friction part is the mean of the two half steps around ``t_k``.
3. Dry friction of each body (rotor, output body) as implicit velocity corrections
   ``w_new = w* - (dt/2) F(w_new) / J`` (backward Euler: monotone, no chatter, exact stick), one
   half step before and one after the smooth step (Strang splitting: symmetric, second order for
   the smooth laws; a one-sided split biases the speed by ``dt F / (2 J)``, 0.7 % on the rotor).
4. Maxwell elements of the loss-factor damping law: exact exponential update with the
   deflection linear over the step.
"""

from __future__ import annotations

import math
from math import cos, exp, floor, sin, tanh

HALF_PI = 0.5 * math.pi
_TANH_SAT = 19.1  # tanh(x) == 1.0 in double precision for x > 19.06


# --- dry friction: implicit (backward Euler) velocity correction -------------------------------
def implicit_friction(law: str, dt: float, inertia: float, f_coulomb: float, f_static: float,
                      v_reg: float, v_stribeck: float, exponent: float):
    """``solve(w_star, w_old) -> w_new`` for one body's total dry friction.

    ``w_star``: velocity after the step without dry friction; ``w_old``: velocity at the step
    start (used by the Karnopp stick band only).  The friction torque of the step is
    ``inertia (w_star - w_new) / dt``.
    """
    bc = dt * f_coulomb / inertia                 # velocity change of a full Coulomb impulse
    bs = dt * max(f_static, f_coulomb) / inertia  # ... of a full static impulse
    bd = bs - bc                                  # Stribeck excess

    if bc <= 0.0 and bs <= 0.0:
        return lambda ws, wo: ws

    if law == "linear_saturated":
        lin = 1.0 / (1.0 + bc / v_reg)

        def solve(ws, wo):
            if -(v_reg + bc) <= ws <= v_reg + bc:  # solution inside the linear band |w| <= v_reg
                return ws * lin
            return ws - bc if ws > 0.0 else ws + bc
        return solve

    if law == "karnopp":
        def solve(ws, wo):
            if -v_reg < wo < v_reg:     # stick band: friction balances the rest up to the static level
                if -bs <= ws <= bs:
                    return 0.0
                return ws - bs if ws > 0.0 else ws + bs
            if -bc <= ws <= bc:         # sliding, and the Coulomb impulse stops the body in the step
                return 0.0
            return ws - bc if ws > 0.0 else ws + bc
        return solve

    stribeck = law == "stribeck_exp" and bd > 0.0 and v_stribeck > 0.0
    inv_v = 1.0 / v_reg
    inv_vs = 1.0 / v_stribeck if stribeck else 0.0
    bmax = bs if stribeck else bc

    def solve(ws, wo):
        a = ws if ws >= 0.0 else -ws
        if not stribeck and a > bc + _TANH_SAT * v_reg:  # saturated: exact Coulomb impulse
            return ws - bc if ws > 0.0 else ws + bc
        # u = |w_new| solves h(u) = u + beta(u) tanh(u / v_reg) - a = 0 on [max(0, a - bmax), a]
        lo = a - bmax if a > bmax else 0.0
        hi = a
        u = lo
        for _ in range(60):
            th = tanh(u * inv_v)
            if stribeck:
                r = u * inv_vs
                ex = exp(-(r ** exponent))
                beta = bc + bd * ex
                dbeta = -bd * ex * exponent * (r ** (exponent - 1.0)) * inv_vs if r > 0.0 else 0.0
            else:
                beta = bc
                dbeta = 0.0
            hval = u + beta * th - a
            if hval > 0.0:
                hi = u
            else:
                lo = u
            dh = 1.0 + beta * (1.0 - th * th) * inv_v + dbeta * th
            un = u - hval / dh if dh > 0.0 else 0.5 * (lo + hi)
            if not lo <= un <= hi:
                un = 0.5 * (lo + hi)
            if abs(un - u) <= 1e-15 * (a + v_reg):
                u = un
                break
            u = un
        return u if ws >= 0.0 else -u
    return solve


# --- constant loss factor: generalized Maxwell elements ------------------------------------------
def maxwell_design(eta: float, stiffness: float, f_resonance: float, dt: float, f_lo: float = 3.0,
                   f_hi: float = 1000.0, per_decade: float = 2.0):
    """Spring-dashpot (Maxwell) elements in parallel with a spring whose loss factor is ``eta``,
    flat over ``[f_lo, f_hi]`` Hz, and whose dynamic stiffness at ``f_resonance`` is ``stiffness``.

    Element m: force ``f_m``, ``f_m' = k_m d' - w_m f_m``; loss ``sum k_m w w_m / (w^2 + w_m^2)``.
    Elements too fast for the step (``w_m dt > 0.5``) are replaced by their low-frequency limit, a
    dashpot ``k_m / w_m``.  Returns ``(k_parallel, ((k_m, w_m), ...), c_dashpot, ripple)``, ripple the
    largest relative deviation of the loss factor from ``eta`` on the band.
    """
    import numpy as np
    from scipy.optimize import nnls

    n = int(round(per_decade * (math.log10(f_hi / f_lo) + 1.0))) + 1
    wm = 2.0 * math.pi * np.logspace(math.log10(f_lo) - 0.5, math.log10(f_hi) + 0.5, n)
    w = 2.0 * math.pi * np.logspace(math.log10(f_lo), math.log10(f_hi), 200)
    a = (w[:, None] * wm[None, :]) / (w[:, None] ** 2 + wm[None, :] ** 2)
    km, _ = nnls(a, np.full(len(w), eta * stiffness))
    slow = (km > 0.0) & (wm * dt <= 0.5)
    fast = (km > 0.0) & ~slow
    c_fast = float(np.sum(km[fast] / wm[fast]))
    loss = a[:, slow] @ km[slow] + c_fast * w
    ripple = float(np.max(np.abs(loss / (eta * stiffness) - 1.0)))
    wr = 2.0 * math.pi * f_resonance
    dispersion = float(np.sum(km[slow] * wr * wr / (wr * wr + wm[slow] ** 2)))
    return (stiffness - dispersion, tuple(zip(km[slow].tolist(), wm[slow].tolist(), strict=True)), c_fast,
            ripple)


# --- the step loop ---------------------------------------------------------------------------
def simulate(c: dict, n_steps: int, brush: list | None, keep: bool):
    """Run ``n_steps`` integration steps from rest.  ``c``: resolved constants (emulator._constants).

    Returns ``(tz, states)``: ``tz[k]`` the housing torque at ``t_k = k dt`` (k = 0..n_steps),
    ``states`` a dict of lists (rotor/output angle and speed, currents, momentum, the dry-friction
    torques around ``t_k``) or None.
    """
    dt = c["dt"]
    m_ctrl = c["m_ctrl"]
    fc = c["controller_rate"]
    s0 = c["s0"]
    srd = c["srd"]
    mu = c["mu"]
    n4 = 4 * mu
    commands = c["commands"]
    vmode = c["voltage_mode"]
    velocity_pi = c["pi_form"] == "velocity"
    kp = c["kp"]
    kit = c["ki"] / fc
    vs = c["supply_voltage"]
    nvs = -vs
    nr = float(c["rotor_teeth"])
    nr4 = 4.0 * nr
    km = c["km"]
    inv_r = 1.0 / c["r"]
    tau_e = c["inductance"] / c["r"]
    eh = exp(-0.5 * dt / tau_e)
    ef = exp(-dt / tau_e)
    isat = c["saturation_current"]
    sat = isat > 0.0
    inv_isat = 1.0 / isat if sat else 0.0
    td = c["detent_torque"]
    dph = c["detent_phase"]
    harm = c["harmonics"]
    jr = c["jr"]
    jo = c["jo"]
    inv_jr = 1.0 / jr
    inv_jo = 1.0 / jo
    bm = c["bm"]
    b_in = c["b_in"]
    bo = c["b_out"]
    inv_n = 1.0 / c["ratio"]
    ke = c["ke"]
    ka1, kp1, ka2, kp2 = c["ke_coeffs"]
    rip = c["ripple"] != 0.0
    rip_a = c["ripple"]
    rip_o = c["ripple_order"]
    rip_p = c["ripple_phase"]
    lossf = c["damping_law"] == "loss_factor"
    if lossf:
        k_par, elements, cd = c["maxwell"]
        kk = k_par + sum(k for k, _ in elements)
        em = [exp(-w * dt) for _, w in elements]
        gm = [k * (1.0 - e) / (w * dt) for (k, w), e in zip(elements, em, strict=True)]
        wms = [w for _, w in elements]
        fm = [0.0] * len(elements)
    else:
        kk = c["stiffness"]
        cd = c["damping"]
    integrator = c["integrator"]
    fric_r = c["fric_rotor"]    # half-step (dt/2) implicit corrections
    fric_o = c["fric_output"]
    inv_hd = 2.0 / dt

    tb = 0.0   # Maxwell: sum f_m - k_sum delta_0 (start of step)
    r0 = 0.0   # Maxwell: sum w_m f_m (relaxation rate of the element forces)
    nz = 0.0   # brush noise torque held over the step

    def rhs(pr, wr, po, wo, i1e, i2e, s):
        """Smooth accelerations (no dry friction) and the coil shape functions at a state."""
        x = nr * pr
        f1 = -sin(x)
        f2 = cos(x)
        if harm:
            for kh, hk, pk in harm:
                f1 -= hk * sin(kh * x + pk)
                f2 -= hk * sin(kh * (x - HALF_PI) + pk)
        tem = km * (i1e * f1 + i2e * f2) - td * sin(nr4 * pr + dph)
        if ke:
            tk = pr * inv_n + ka1 * sin(pr + kp1) + ka2 * sin(2.0 * pr + kp2)
            g = inv_n + ka1 * cos(pr + kp1) + 2.0 * ka2 * cos(2.0 * pr + kp2)
        else:
            tk = pr * inv_n
            g = inv_n
        tfs = kk * (tk - po) + cd * (wr * g - wo) + tb - r0 * s
        tin = b_in * wr
        if rip:
            tin += rip_a * sin(rip_o * pr + rip_p)
        return (tem - bm * wr - tin - tfs * g) * inv_jr, (tfs - bo * wo - nz) * inv_jo, f1, f2, g

    def theta_k(pr):
        if ke:
            return pr * inv_n + ka1 * sin(pr + kp1) + ka2 * sin(2.0 * pr + kp2)
        return pr * inv_n

    pr = 0.0
    wr = 0.0
    po = theta_k(0.0)   # zero deflection at rest
    wo = 0.0
    i1 = i2 = 0.0
    i1e = i2e = 0.0
    v1 = v2 = 0.0
    pe1 = pe2 = 0.0     # previous PI errors (velocity form)
    x1 = x2 = 0.0       # PI integrators (positional form)
    ffr = ffo = 0.0     # friction torques of the last half step (rotor, output body)
    d0 = 0.0            # deflection at the step start (Maxwell)
    hd = 0.5 * dt
    d6 = dt / 6.0
    tz = []
    tz_append = tz.append
    names = ("phi_rotor", "w_rotor", "phi_output", "w_output", "i1", "i2", "momentum", "friction_rotor",
             "friction_output")
    states = {k: [] for k in names}
    if keep:
        s_pr, s_wr, s_po, s_wo, s_i1, s_i2, s_h, s_fr, s_fo = (states[k].append for k in names)
    sample = 0          # controller sample index
    countdown = 0

    for k in range(n_steps + 1):
        # --- 1. SADE sample at t = sample / controller_rate -------------------------------
        if countdown == 0:
            xs = (s0 + srd * (sample / fc)) * mu
            n = floor(xs + 1e-9)
            r1, r2 = commands[n % n4]
            if vmode:
                v1 = r1
                v2 = r2
            else:
                e1 = r1 - i1
                e2 = r2 - i2
                if velocity_pi:   # incremental PI, backward-Euler integral, output clamp
                    v1 += kp * (e1 - pe1) + kit * e1
                    v2 += kp * (e2 - pe2) + kit * e2
                    v1 = vs if v1 > vs else (nvs if v1 < nvs else v1)
                    v2 = vs if v2 > vs else (nvs if v2 < nvs else v2)
                    pe1 = e1
                    pe2 = e2
                else:             # positional PI, forward-Euler integral, conditional integration
                    u1 = kp * e1 + x1
                    u2 = kp * e2 + x2
                    v1 = vs if u1 > vs else (nvs if u1 < nvs else u1)
                    v2 = vs if u2 > vs else (nvs if u2 < nvs else u2)
                    if u1 == v1 or u1 * e1 < 0.0:
                        x1 = min(vs, max(nvs, x1 + kit * e1))
                    if u2 == v2 or u2 * e2 < 0.0:
                        x2 = min(vs, max(nvs, x2 + kit * e2))
            sample += 1
            countdown = m_ctrl
        countdown -= 1
        if brush is not None:
            nz = brush[k]

        if keep:
            s_pr(pr)
            s_wr(wr)
            s_po(po)
            s_wo(wo)
            s_i1(i1)
            s_i2(i2)
            s_h(jr * wr + jo * wo)
        # --- 2. first half of the dry friction ----------------------------------------------
        w_new = fric_r(wr, wr)
        f_r = jr * (wr - w_new) * inv_hd
        wr = w_new
        w_new = fric_o(wo, wo)
        f_o = jo * (wo - w_new) * inv_hd
        wo = w_new
        # --- 3. smooth mechanics; Tz(t_k) = friction around t_k + the smooth reactions at the
        # state of t_k (before the first friction half): stage 1 corrected exactly (linear in w)
        ar1, ao1, f1, f2, g = rhs(pr, wr, po, wo, i1e, i2e, 0.0)
        dwr = f_r * hd * inv_jr     # w_k - w' (rotor), output likewise
        dwo = f_o * hd * inv_jo
        tz_append(0.5 * (ffr + f_r + ffo + f_o) - jr * ar1 - jo * ao1 + (bm + b_in - cd * g * (1.0 - g)) * dwr
                  + (bo + cd * (1.0 - g)) * dwo)
        if keep:
            s_fr(0.5 * (ffr + f_r))
            s_fo(0.5 * (ffo + f_o))
        if k == n_steps:
            break
        kw = km * wr
        q1 = (v1 - kw * f1) * inv_r   # steady current with v and back-EMF held
        q2 = (v2 - kw * f2) * inv_r
        i1m = q1 + (i1 - q1) * eh
        i2m = q2 + (i2 - q2) * eh
        i1 = q1 + (i1 - q1) * ef
        i2 = q2 + (i2 - q2) * ef
        if sat:
            i1me = isat * tanh(i1m * inv_isat)
            i2me = isat * tanh(i2m * inv_isat)
            i1ne = isat * tanh(i1 * inv_isat)
            i2ne = isat * tanh(i2 * inv_isat)
        else:
            i1me, i2me, i1ne, i2ne = i1m, i2m, i1, i2
        if integrator == "rk4":
            wr2 = wr + hd * ar1
            wo2 = wo + hd * ao1
            ar2, ao2, _, _, _ = rhs(pr + hd * wr, wr2, po + hd * wo, wo2, i1me, i2me, hd)
            wr3 = wr + hd * ar2
            wo3 = wo + hd * ao2
            ar3, ao3, _, _, _ = rhs(pr + hd * wr2, wr3, po + hd * wo2, wo3, i1me, i2me, hd)
            wr4 = wr + dt * ar3
            wo4 = wo + dt * ao3
            ar4, ao4, _, _, _ = rhs(pr + dt * wr3, wr4, po + dt * wo3, wo4, i1ne, i2ne, dt)
            pr += d6 * (wr + 2.0 * (wr2 + wr3) + wr4)
            po += d6 * (wo + 2.0 * (wo2 + wo3) + wo4)
            wrs = wr + d6 * (ar1 + 2.0 * (ar2 + ar3) + ar4)
            wos = wo + d6 * (ao1 + 2.0 * (ao2 + ao3) + ao4)
        elif integrator == "rk2":     # explicit midpoint
            wr2 = wr + hd * ar1
            wo2 = wo + hd * ao1
            ar2, ao2, _, _, _ = rhs(pr + hd * wr, wr2, po + hd * wo, wo2, i1me, i2me, hd)
            pr += dt * wr2
            po += dt * wo2
            wrs = wr + dt * ar2
            wos = wo + dt * ao2
        else:                         # semi-implicit (symplectic) Euler
            wrs = wr + dt * ar1
            wos = wo + dt * ao1
            pr += dt * wrs
            po += dt * wos
        i1e, i2e = i1ne, i2ne

        # --- 4. second half of the dry friction ---------------------------------------------
        w_new = fric_r(wrs, wrs)
        ffr = jr * (wrs - w_new) * inv_hd
        wr = w_new
        w_new = fric_o(wos, wos)
        ffo = jo * (wos - w_new) * inv_hd
        wo = w_new

        # --- 5. Maxwell elements: exact update, deflection linear over the step --------------
        if lossf:
            d1 = theta_k(pr) - po
            dd = d1 - d0
            fm = [f * e + dd * gg for f, e, gg in zip(fm, em, gm, strict=True)]
            tb = sum(fm) - (kk - k_par) * d1
            r0 = sum([w * f for w, f in zip(wms, fm, strict=True)])
            d0 = d1

    return tz, (states if keep else None)
