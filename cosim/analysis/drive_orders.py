"""Drive frequencies of an operating point and the names of the orders a spectral line sits on.

Full-step rate ``f_s`` (full steps per second): electrical ``f_e = f_s / 4``, microstep
``f_mu = mu f_s``, wave generator (rotor) ``f_wg = f_s / (4 Nr)``, output ``f_wg / N``.  The
correlation (:mod:`cosim.correlation`) names its residual lines with :meth:`DriveFrequencies.order_of`;
the figures of ``cosim run`` label their lines with the same names (:func:`scenario_drive`,
:func:`order_namer`), written as mathtext (:func:`order_mathtext`).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass

# mathtext of each drive frequency's name
_TEX = {"f_e": "f_e", "f_s": "f_s", "f_mu": r"f_\mu", "f_wg": "f_{wg}", "f_out": "f_{out}"}


@dataclass(frozen=True)
class DriveFrequencies:
    """Drive frequencies (Hz) of an operating point.

    Attributes
    ----------
    step_rate : full steps per second (sign: direction).
    microsteps : microsteps per full step (1 in the full-step modes).
    rotor_teeth : rotor teeth Nr of the stepper motor.
    ratio : Harmonic Drive reduction ratio N.
    """

    step_rate: float
    microsteps: int
    rotor_teeth: int = 50
    ratio: int = 160

    @property
    def f_s(self) -> float:
        return abs(self.step_rate)

    @property
    def f_e(self) -> float:
        return self.f_s / 4.0

    @property
    def f_mu(self) -> float:
        return self.f_s * self.microsteps

    @property
    def f_wg(self) -> float:
        return self.f_s / (4.0 * self.rotor_teeth)

    @property
    def f_out(self) -> float:
        return self.f_wg / self.ratio

    def named(self) -> dict[str, float]:
        return {"f_e": self.f_e, "f_s": self.f_s, "f_mu": self.f_mu, "f_wg": self.f_wg, "f_out": self.f_out}

    def order_of(self, f: float, tol_hz: float, max_harmonic: int = 40, resolvable: bool = False,
                 max_electrical: int | None = None) -> str | None:
        """``f`` as an order of a drive frequency (``"3 f_e"``, ``"4 f_e + 1 f_wg"``, ``"2 f_wg"``),
        or None (a fixed frequency).  Electrical orders are tried first (most lines are there).

        ``max_harmonic``: highest order named (``4 max_harmonic`` of ``f_wg``, sidebands of electrical
        orders up to it); ``max_electrical``: highest plain electrical order, when it must reach further
        (a slow drive: at 20 full steps/s, 5 Hz, a 500 Hz band holds 100 electrical orders).

        ``resolvable``: only drive frequencies at least ``2 tol_hz`` apart from their neighbours
        count (with a coarser resolution every frequency is within ``tol_hz`` of some harmonic of a
        slow drive frequency, and the name would say nothing)."""
        best = None
        for name in ("f_e", "f_mu", "f_wg"):
            base = getattr(self, name)
            if base <= 0 or (resolvable and base < 2.0 * tol_hz):
                continue
            n = round(f / base)
            top = max_harmonic * 4 if name == "f_wg" else (max_electrical or max_harmonic) if name == "f_e" \
                else max_harmonic
            if 1 <= n <= top and abs(f - n * base) <= tol_hz:
                err = abs(f - n * base)
                if best is None or err < best[0]:
                    best = (err, f"{n} {name}")
                if name != "f_wg":
                    break
        if best is not None:
            return best[1]
        if self.f_wg > 0 and not (resolvable and self.f_wg < 2.0 * tol_hz):
            # sidebands of electrical harmonics with the wave-generator rotation
            for n in range(1, max_harmonic + 1):
                for m in (1, 2):
                    for sgn in (1, -1):
                        if abs(f - (n * self.f_e + sgn * m * self.f_wg)) <= tol_hz:
                            return f"{n} f_e {'+' if sgn > 0 else '-'} {m} f_wg"
        return None


def order_mathtext(order: str) -> str:
    """An order name of :meth:`DriveFrequencies.order_of` as matplotlib mathtext.

    ``"1 f_e"`` -> ``$f_e$``, ``"2 f_e"`` -> ``$2f_e$``, multiples of four electrical periods as
    full steps (``"4 f_e"`` -> ``$f_s$``, ``"8 f_e"`` -> ``$2f_s$``), ``"1 f_mu"`` -> ``$f_\\mu$``,
    ``"3 f_e + 1 f_wg"`` -> ``$3f_e + f_{wg}$``.  Text that is not an order comes back unchanged."""
    terms = re.findall(r"([+-]?)\s*(\d+) (f_[a-z]+)", order)
    if not terms or any(name not in _TEX for _, _, name in terms):
        return order
    parts = []
    for sign, n, name in terms:
        k = int(n)
        if name == "f_e" and k % 4 == 0:
            k, name = k // 4, "f_s"
        term = f"{k if k != 1 else ''}{_TEX[name]}"
        parts.append(f" {sign} {term}" if sign else term)
    return "$" + "".join(parts) + "$"


def scenario_drive(scenario) -> DriveFrequencies | None:
    """The drive frequencies of a scenario's SADE (step rate, mode, microsteps), motor (rotor teeth)
    and Harmonic Drive (ratio), found by role (:mod:`cosim.model.roles`); None without a SADE or when
    its step rate is not a number or zero."""
    from cosim.fmi.description import scenario_nominal
    from cosim.model.roles import unit_roles

    roles = unit_roles(scenario)
    if "sade" not in roles:
        return None

    def value(role: str, name: str, default):
        if role not in roles:
            return default
        v = scenario_nominal(scenario, roles[role], name, default)
        return default if v is None else v

    try:
        rate = float(value("sade", "step_rate", 0.0))
        mode = str(value("sade", "mode", "microstep"))
        mu = int(value("sade", "microsteps", 1)) if mode == "microstep" else 1
        teeth = int(value("motor", "rotor_teeth", 50))
        ratio = int(value("hd", "ratio", 160))
    except (TypeError, ValueError):
        return None
    if rate == 0.0 or mu < 1 or teeth < 1 or ratio < 1:
        return None
    return DriveFrequencies(rate, mu, teeth, ratio)


def order_namer(drive: DriveFrequencies | None, resolution_hz: float) -> Callable[[float], str | None]:
    """``f -> mathtext order name or None`` for the lines of a spectrum of bin width ``resolution_hz``
    (a line's frequency is its bin's: known to one bin)."""

    def name(f: float) -> str | None:
        if drive is None:
            return None
        order = drive.order_of(f, resolution_hz, resolvable=True)
        return order_mathtext(order) if order else None

    return name
