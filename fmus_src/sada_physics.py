"""Shared pure-Python physics for the SADA FMUs (standard library only).

This module is bundled into every FMU.  ``build_fmus.py`` renames it to
``sada_physics_<hash>`` inside each archive so that FMUs built from different versions of
it never share a ``sys.modules`` entry (docs/architecture.md section 8).

Contents
--------
- :class:`SadaSlave`: base class of every unit.  Declares variables from compact tables
  (name, start, unit, description), captures the *whole* internal state for
  get/set FMU state, and publishes the metadata ``build_fmus.py`` writes into the
  modelDescription (units, output dependencies).
- LuGre friction (Canudas de Wit et al. 1995) with an exact exponential update of the
  bristle state at imposed velocity: the stick-slip scheme that neither chatters nor
  blows up at a fixed step (docs/physics.md, section "Friction").
- :func:`substeps`: the internal sub-step rule shared by all units.
- :class:`SplitMix64`: a tiny reproducible random generator whose state is one integer.

State rule: every attribute that changes during a run is a float, int, str or tuple
(immutable), so a shallow copy of ``__dict__`` is a complete, independent snapshot.  What is
not state lives outside ``__dict__``, in ``__slots__``: the value-reference caches of
get/set_real here, and a unit's closures built once from its parameters in ``initialize()``.
"""

import math
from operator import attrgetter

from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Integer, Real, String
from pythonfmu.enums import Fmi2Initial

TWO_PI = 2.0 * math.pi

# Attributes of pythonfmu's base class or of the variable tables: never part of a snapshot.
_NOT_STATE = frozenset(
    {"vars", "log_queue", "instance_name", "resources", "visible", "guid", "author", "license",
     "version", "copyright", "modelName", "description", "default_experiment", "sada_meta",
     "_real_names"}
)

_CACHE_MAX = 256  # distinct value-reference tuples cached per instance and direction (get, set)


class SadaSlave(Fmi2Slave):
    """Base class: variables from tables, full-state capture, build metadata.

    Subclasses define class attributes (tuples of tuples):

    - ``PARAMETERS``: ``(name, start, unit, description)``; start type selects Real,
      Integer (int) or String (str).  Unit ``""`` for Integer/String.
    - ``INPUTS``: ``(name, start, unit, description)`` (Real).
    - ``OUTPUTS``: ``(name, unit, description, depends_on)`` with ``depends_on`` a tuple
      of input names with direct feed-through (empty: output depends on states only).

    and implement ``initialize()`` (called on exit of initialisation mode, computes the
    initial outputs) and ``advance(t, h)`` (one macro step).
    """

    LIMITS: dict = {}  # parameter -> (min, max), None: no bound (FMI min/max, declared by build_fmus.py)

    # Per-instance caches of get/set_real, outside __dict__ so that no state snapshot holds them.
    __slots__ = ("_getters", "_setters")

    author = "SADA co-simulation platform"
    license = "Apache-2.0"
    PARAMETERS: tuple = ()
    INPUTS: tuple = ()
    OUTPUTS: tuple = ()
    DEFAULT_STEP = 1.0e-4
    DEFAULT_STOP = 1.0

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        from pythonfmu import DefaultExperiment

        self.default_experiment = DefaultExperiment(
            start_time=0.0, stop_time=self.DEFAULT_STOP, step_size=self.DEFAULT_STEP
        )
        units = {}
        deps = {}
        for name, start, unit, desc in self.PARAMETERS:
            setattr(self, name, start)
            if isinstance(start, str):
                var = String(name, causality=Fmi2Causality.parameter,
                             variability=Fmi2Variability.fixed, description=desc)
            elif isinstance(start, int) and not isinstance(start, bool):
                var = Integer(name, causality=Fmi2Causality.parameter,
                              variability=Fmi2Variability.fixed, description=desc)
            else:
                setattr(self, name, float(start))
                var = Real(name, causality=Fmi2Causality.parameter,
                           variability=Fmi2Variability.fixed, description=desc)
                units[name] = unit
            self.register_variable(var)
        for name, start, unit, desc in self.INPUTS:
            setattr(self, name, float(start))
            self.register_variable(Real(name, causality=Fmi2Causality.input,
                                        variability=Fmi2Variability.continuous,
                                        description=desc))
            units[name] = unit
        for name, unit, desc, depends_on in self.OUTPUTS:
            # A direct feed-through output may be a read-only property computed from inputs.
            if not isinstance(getattr(type(self), name, None), property):
                setattr(self, name, 0.0)
            self.register_variable(Real(name, causality=Fmi2Causality.output,
                                        variability=Fmi2Variability.continuous,
                                        initial=Fmi2Initial.exact, description=desc))
            units[name] = unit
            deps[name] = tuple(depends_on)
        declared = {p[0] for p in self.PARAMETERS}
        for name in self.LIMITS:
            if name not in declared:
                raise ValueError(f"{type(self).__name__}.LIMITS names unknown parameter {name!r}")
        self.sada_meta = {"units": units, "dependencies": deps, "limits": dict(self.LIMITS)}
        # Fast value access for get/set: pythonfmu's generic versions build a getter lambda
        # call per variable; the step loop calls these once per unit and step.
        self._real_names = tuple(v.name if isinstance(v, Real) else None for v in self.vars.values())
        self._getters = {}  # tuple of value references -> callable(self) returning their values
        self._setters = {}  # tuple of value references -> ((index in values, name), ...)

    # --- FMI life cycle -------------------------------------------------------------
    def exit_initialization_mode(self):
        self.initialize()

    def do_step(self, current_time: float, step_size: float) -> bool:
        self.advance(current_time, step_size)
        return True

    def initialize(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def advance(self, t: float, h: float) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def fail(self, message: str) -> None:
        """Log a message at error level and raise, so the FMU returns fmi2Error."""
        from pythonfmu.enums import Fmi2Status

        self.log(f"{self.modelName}: {message}", Fmi2Status.error)
        raise ValueError(f"{self.modelName}: {message}")

    # --- fast getReal / setReal -------------------------------------------------------
    # The master asks every step for the same value references of a unit.  The first call with
    # a given tuple of references resolves and checks them and caches the result; later calls
    # are one dict look-up plus C-level attribute access (get) or dict stores (set).
    def _names(self):
        names = self._real_names = tuple(v.name if isinstance(v, Real) else None for v in self.vars.values())
        return names

    def _resolve(self, vrs):
        """Names of the Real variables ``vrs``; None if one is negative, out of range or not a Real."""
        for names in (self._real_names, None):
            if names is None:
                names = self._names()  # a variable registered after __init__?
            try:
                out = tuple(names[vr] if vr >= 0 else None for vr in vrs)  # no wrap-around below 0
            except (TypeError, IndexError):
                continue
            if None not in out:
                return out
        return None

    def _make_getter(self, names: tuple):
        """callable(self) -> tuple of the values of ``names``.  A unit may override it to serve a
        request for its whole output vector in one call (outputs computed in properties)."""
        if len(names) == 1:
            name = names[0]
            return lambda obj: (getattr(obj, name),)
        return attrgetter(*names) if names else (lambda obj: ())

    def get_real(self, vrs):
        try:
            getter = self._getters[tuple(vrs)]
        except KeyError:  # first call with these references
            names = self._resolve(vrs)
            if names is None:
                raise TypeError(f"{self.modelName}: a value reference of {list(vrs)} is not a Real") from None
            if len(self._getters) >= _CACHE_MAX:
                self._getters.clear()
            getter = self._getters[tuple(vrs)] = self._make_getter(names)
        return [*getter(self)]

    def set_real(self, vrs, values):
        try:
            pairs = self._setters[tuple(vrs)]
        except KeyError:  # first call with these references
            pairs = None
        if pairs is None or len(values) != len(pairs):
            self._set_real_checked(vrs, values)
            return
        d = self.__dict__  # = setattr: only plain attributes are cached (_set_real_checked)
        for i, name in pairs:
            d[name] = values[i]

    def _set_real_checked(self, vrs, values):
        """set_real with every reference checked (TypeError naming the model for one that is
        negative, out of range or not a Real; ValueError if the lengths differ); then caches
        ``vrs`` if all its variables are plain instance attributes (no property or descriptor)."""
        names = self._real_names
        for vr, value in zip(vrs, values, strict=True):
            name = names[vr] if 0 <= vr < len(names) else None
            if name is None:
                name = self._names()[vr] if 0 <= vr < len(self.vars) else None
                if name is None:
                    raise TypeError(f"{self.modelName}: value reference {vr} is not a Real")
                names = self._real_names
            setattr(self, name, value)
        cls = type(self)
        resolved = tuple(names[vr] for vr in vrs)
        if not any(hasattr(type(getattr(cls, n, None)), "__set__") for n in resolved):
            if len(self._setters) >= _CACHE_MAX:
                self._setters.clear()
            self._setters[tuple(vrs)] = tuple(enumerate(resolved))

    # --- state capture: the whole __dict__ minus the static tables ------------------
    def _get_fmu_state(self):
        d = self.__dict__
        return {k: d[k] for k in d if k not in _NOT_STATE}

    def _set_fmu_state(self, state):
        self.__dict__.update(state)


def substeps(h: float, rate: float, max_n: int = 256) -> int:
    """Number of internal RK4 sub-steps over a macro step ``h``.

    ``rate`` is the fastest eigenvalue magnitude of the unit's dynamics (1/s).  At
    ``rate * dt <= 0.5`` classical RK4 is stable with a wide margin (limit 2.78) and its
    phase error is below 3e-3 rad per oscillation period, amplitude error below 1e-4 per
    period (docs/physics.md, "Integrators"), so ``n = ceil(h * rate / 0.5)``, at least 1.
    """
    n = int(math.ceil(h * rate * 2.0))
    if n < 1:
        return 1
    return n if n < max_n else max_n


# --- LuGre friction -------------------------------------------------------------------
def stribeck_level(v: float, f_coulomb: float, f_static: float, v_stribeck: float) -> float:
    """Steady sliding friction magnitude g(v) = Fc + (Fs - Fc) exp(-(v/vs)^2) (N.m)."""
    if v_stribeck > 0.0 and f_static != f_coulomb:
        r = v / v_stribeck
        return f_coulomb + (f_static - f_coulomb) * math.exp(-r * r)
    return f_coulomb


def lugre_step(z: float, v: float, dt: float, f_coulomb: float, f_static: float,
               v_stribeck: float, sigma0: float):
    """Advance the LuGre bristle deflection ``z`` (rad) over ``dt`` at constant velocity ``v``.

    dz/dt = v - sigma0 |v| z / g(v).  For constant ``v`` this is linear in ``z`` and is
    solved exactly: z(dt) = z_ss + (z - z_ss) exp(-a dt), a = sigma0 |v| / g, z_ss = v/a.
    Exact at any ``dt``: no chatter at velocity reversal, no blow-up at stick.

    Returns ``(z_new, z_mean)`` where ``z_mean`` is the mean deflection over the interval,
    so that the friction impulse over the interval is exact for the bristle-spring term.
    """
    if sigma0 <= 0.0:
        return 0.0, 0.0
    g = stribeck_level(v, f_coulomb, f_static, v_stribeck)
    if g <= 0.0:
        return 0.0, 0.0
    a = sigma0 * abs(v) / g
    x = a * dt
    if x < 1.0e-9:
        z_new = z + v * dt
        return z_new, z + 0.5 * v * dt
    z_ss = v / a
    e = math.exp(-x)
    z_new = z_ss + (z - z_ss) * e
    z_mean = z_ss + (z - z_ss) * (1.0 - e) / x
    return z_new, z_mean


def lugre_advance(z: float, v: float, dt: float, g: float, sigma0: float) -> float:
    """``lugre_step(...)[0]`` for a level ``g = g(v)`` the caller has already computed.

    The same operations as ``lugre_step`` (bit-identical ``z_new``) without the mean deflection
    and the Stribeck evaluation, for the per-step bristle updates of the units.
    """
    if sigma0 <= 0.0 or g <= 0.0:
        return 0.0
    a = sigma0 * abs(v) / g
    x = a * dt
    if x < 1.0e-9:
        return z + v * dt
    z_ss = v / a
    return z_ss + (z - z_ss) * math.exp(-x)


def lugre_rate(z: float, v: float, f_coulomb: float, f_static: float, v_stribeck: float,
               sigma0: float) -> float:
    """dz/dt of the LuGre bristle for use inside an ODE right-hand side (rad/s)."""
    if sigma0 <= 0.0:
        return 0.0
    g = stribeck_level(v, f_coulomb, f_static, v_stribeck)
    if g <= 0.0:
        return 0.0
    return v - sigma0 * abs(v) * z / g


def smooth_friction(v: float, f_coulomb: float, f_static: float, v_stribeck: float,
                    v_smooth: float) -> float:
    """Velocity-regularised Stribeck friction g(v) tanh(v / v_smooth) (N.m).

    Only for comparison with monolithic references (``friction_model = 1``): it is a
    smooth function of velocity that an ODE solver integrates at tight tolerance.
    """
    if v_smooth <= 0.0:
        return 0.0
    return stribeck_level(v, f_coulomb, f_static, v_stribeck) * math.tanh(v / v_smooth)


# --- reproducible noise ---------------------------------------------------------------
_MASK64 = (1 << 64) - 1


class SplitMix64:
    """SplitMix64 generator (Steele, Lea & Flood 2014): 64-bit state, one integer.

    The state lives in the owner's attribute (an int) so FMU state capture stays a
    shallow copy; these are plain functions on that integer.
    """

    @staticmethod
    def next(state: int):
        """Return ``(new_state, u)`` with ``u`` uniform in (0, 1)."""
        state = (state + 0x9E3779B97F4A7C15) & _MASK64
        z = state
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK64
        z ^= z >> 31
        return state, ((z >> 11) + 0.5) * (1.0 / 9007199254740992.0)

    @staticmethod
    def gauss(state: int):
        """Return ``(new_state, n)`` with ``n`` standard normal (Box-Muller)."""
        state, u1 = SplitMix64.next(state)
        state, u2 = SplitMix64.next(state)
        return state, math.sqrt(-2.0 * math.log(u1)) * math.cos(TWO_PI * u2)
