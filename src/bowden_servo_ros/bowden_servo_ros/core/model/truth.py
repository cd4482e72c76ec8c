"""The truth plant: the device's own physics, richer than the paper's lumped design model.

`TruthPlant` has `SmaServoPlant`'s duck interface (``params``, ``constants``, ``state``,
``angle``, ``angular_velocity``, ``step``, ``run``, ``set_parameters``,
``equilibrium_contraction``) and adds what the lumped model leaves out:

* **Two thermal nodes** (tube variant). The wire, ``C_w = m_w (c_w + dH |dxi/dT|)`` (0.053 J/K
  sensible, 1.5 J latent over the transformation), heated by ``P = d V^2 / R(xi)``; the tube,
  ``C_t = m_t c_t`` (0.65 J/K); wire to tube through ``G_wt`` (CALIBRATED, see
  `TRUTH_BOUNDS`), tube to ambient through ``G_ta = h A_tube`` (121 W/(m^2 K) x 9.98 cm^2 =
  0.121 W/K [paper]). The bare-wire variant (``has_tube=False``) is the wire node alone in air,
  ``G_wa = h_bare pi d l``; it has no tube node (``state.extra`` has no 'tube_temperature').
  The wire runs hotter than the tube by ``P / G_wt`` in the steady state, which is what lets the
  tube servo move at the paper's 5 V although the tube itself stays below As.
* **Hysteresis with return-point memory** (`ReturnPointHysteresis`): a stack of reversal
  points. On each branch xi follows the logistic of eqs. 2-3 (centre C_A heating, C_M cooling,
  steepness k) mapped affinely so that it leaves the last reversal point and arrives at the
  previous opposite one (or at the major loop's end). When the temperature passes that point
  the minor loop has closed: both points are popped (wiped out) and xi continues on the
  enclosing curve. Minor loops therefore close and a small temperature cycle does not ratchet.
* **Stress** (Clausius-Clapeyron). The hysteresis sees the effective temperature
  ``u = T_w - (sigma - sigma_ref) / C_sigma``, which is the same as shifting C_A and C_M by
  ``(sigma - sigma_ref) / C_sigma``; ``sigma`` is the load the wire carries (band force and
  load torque at the present contraction) over its section, never below 0 (a wire cannot
  push), from the start of each step.
* **Mechanics.** Eq. 5 at the wire's end as in the lumped plant, plus Coulomb friction
  ``F_c`` of the rocker's pivot and the potentiometer's wiper.

The integration, per fixed step ``dt``:

* thermal: the linear two-node network solved exactly over the step with ``P(xi)`` and
  ``C_w(dxi/dT)`` frozen at the step's midpoint (corrector). The midpoint is placed by a
  predictor that only has to be close: one backward-Euler step of the wire node towards its
  equilibrium with the tube (bare: the air) held, within ``(dt G_wt / C_w)^2`` (3e-5 at 1 ms)
  of the exact node, and never past that equilibrium at any ``dt``. The exact solution of a
  passive RC network with frozen inputs keeps every node between its old temperature range
  and the equilibrium ones, so no step size overshoots the physical bounds;
* phase: algebraic, the hysteresis operator evaluated at the end of the step (xi stays in
  [0, 1] and between the bounding reversal points by construction);
* mechanics: TR-BDF2 as in the lumped plant, the friction implicit in each stage (a set-valued
  force solved exactly): a rocker at rest stays at rest exactly while the net force is at most
  ``F_c`` and slips as soon as it is more, without chattering at any step.

Against a 10x finer step (``characterisation.integrator_error`` on
``representative_runs``; ``test/benchmarks/bench_plant.py`` prints them) the 1 ms step is off
by < 0.004 deg and < 2e-4 K on the tube's step and sine runs, 0.036 deg and 9e-4 K on its full
pulse; on the bare wire by 0.011 deg / 4e-3 K (sine) and 0.10 deg / 0.01 K on the full pulse
at 10 V (heating at ~500 K/s). Larger than the lumped plant's (the stress is taken from the
start of the step, the friction is first order); the predictor's backward-Euler step left them
unchanged at the printed digits. Speed (``bench_plant.py``, best of 5, idle machine at load
0.1-1.4): 325-345x real time at the 1 ms step with the tube (2.9-3.1 us a step), 400-420x on
the bare wire, the lumped plant 455-470x: issue 11's 300x is met. The exact two-node solve of
the predictor (an sqrt and two exp) cost 0.45 us of the 3.4 us step it had.

`design_parameters` is THE rule that derives the lumped (design) model from the truth:
same wire, mechanics and loads; heat capacity ``C_w + C_t``; conductance the series of
``G_wt`` and ``G_ta`` (so both models have the same steady wire temperature at any power);
transformation centres shifted to the nominal stress (mid-stroke band force); friction dropped
(its dead band, ``F_c / (K_sma + k_band)``, is < 0.1 deg).
"""

from dataclasses import dataclass, fields
import math

from bowden_servo_ros.core.errors import CommandError, ParameterError
from bowden_servo_ros.core.model.plant import (
    COOLING, HEATING, DerivedConstants, PlantParameters, PlantState, _TRBDF2_C0, _TRBDF2_C1,
    _TRBDF2_D, _TRBDF2_GAMMA, _EXP_LIMIT, _FLOAT_MAX, _LOGISTIC_ARGUMENT_LIMIT, _logistic,
    SmaServoPlant)

# Range of each new parameter (inclusive): (low, high, reason).
TRUTH_BOUNDS = {
    'wire_tube_conductance': (
        0.01, 1.0, 'W/K: a concentric air gap conducts 2 pi k_air l / ln(r_in / r_w) = '
        '0.028 W/K (k_air 0.026-0.03 W/(m K) [lit]); a wire lying against the PTFE wall up to '
        'the wall\'s own radial conductance 2 pi k_PTFE l / ln(r_out / r_in) = 0.43 W/K '
        '(0.24 W/(m K) [datasheet]), widened 2x'),
    'stress_coefficient': (1e6, 30e6, 'Pa/K, Clausius-Clapeyron slope, 6-13 MPa/K [lit], '
                           'widened for studies'),
    'reference_stress': (0.0, 200e6, 'Pa, the stress at which As/Af/Ms/Mf are quoted; up to '
                         'the 180 MPa actuation stress [paper]'),
    'coulomb_friction': (0.0, 2.0, 'N at the wire end: 0 to a quarter of the 8.8 N the wire '
                         'gives at 180 MPa [paper]'),
}

# Reversal points kept beyond the two ends of the major loop. Points are only kept while
# nested (each loop inside the one before), so a deep stack holds loops ever smaller; when the
# bound is hit the innermost closed pair below the present branch is dropped, which changes xi's
# path by at most that innermost loop's span. 64 nested loops is far more than any drive makes.
MAX_REVERSAL_POINTS = 64


@dataclass(frozen=True)
class TruthParameters(PlantParameters):
    """`PlantParameters` (same names, same meaning) and the truth plant's own parameters.

    ``austenite_centre_temperature`` and ``martensite_centre_temperature`` hold at
    ``reference_stress``; ``heat_transfer_coefficient`` is on the tube's outer surface only.
    """

    # The "70 degC" alloy, As/Af/Ms/Mf = 68/78/52/42 degC [lit], at reference_stress: CALIBRATED
    # choice (the "90 degC" one cannot move the tube at 5 V unless G_wt < 0.22 W/K, and then
    # the tube tracks a sine 2.7x faster than the paper's)
    austenite_centre_temperature: float = 73.0    # C_A, degC, (As + Af) / 2
    martensite_centre_temperature: float = 47.0   # C_M, degC, (Ms + Mf) / 2
    # W/(m^2 K) on the bare wire: CALIBRATED on Fig. 9's bare wire (0.08 Hz [paper])
    bare_wire_heat_transfer_coefficient: float = 110.0
    # W/K, wire to tube: CALIBRATED on Fig. 9's tube (0.1 Hz [paper]) with motion at 5 V,
    # inside the physical range of TRUTH_BOUNDS
    wire_tube_conductance: float = 0.3
    # Pa/K, dsigma/dT of the transformation: the low end of 6-13 MPa/K [lit] (CALIBRATED choice:
    # the largest shift, +6.8 K at the band's 41 MPa, brings the tube's Fig. 9 frequency up)
    stress_coefficient: float = 6e6
    # Pa: the [lit] transformation temperatures taken as the load-free (DSC) values
    reference_stress: float = 0.0
    # N at the wire end, pivot + potentiometer wiper: a stated range (TRUTH_BOUNDS); the
    # experiment: the smallest band-force change that moves the rocker from rest
    coulomb_friction: float = 0.05

    def __post_init__(self):
        super().__post_init__()
        for name, (low, high, reason) in TRUTH_BOUNDS.items():
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value)
                    and low <= value <= high):
                raise ParameterError(name, value, f'must be in [{low:g}, {high:g}]: {reason}')

    def with_values(self, **changes):
        """Return a copy with some values changed (validated again)."""
        return super().with_values(**changes)


@dataclass(frozen=True)
class TruthConstants(DerivedConstants):
    """`DerivedConstants` (``conductance``: the series wire-ambient path) and the two nodes."""

    wire_heat_capacity: float = 0.0          # J/K, m_w c_w (sensible)
    tube_heat_capacity: float = 0.0          # J/K, m_t c_t (0 for the bare wire)
    wire_tube_conductance: float = 0.0       # W/K, G_wt (0 for the bare wire)
    ambient_conductance: float = 0.0         # W/K, G_ta (tube) or G_wa (bare wire)

    @classmethod
    def of(cls, p):
        base = DerivedConstants.of(p)
        values = {f.name: getattr(base, f.name) for f in fields(DerivedConstants)}
        wire_mass = base.wire_area * p.wire_length * p.wire_density
        wire_c = wire_mass * p.wire_specific_heat
        if p.has_tube:
            tube_c = base.heat_capacity_sensible - wire_c
            g_amb = base.conductance
            g_wt = p.wire_tube_conductance
            values['conductance'] = g_wt * g_amb / (g_wt + g_amb)
        else:
            tube_c = 0.0
            g_amb = base.conductance
            g_wt = 0.0
        return cls(wire_heat_capacity=wire_c, tube_heat_capacity=tube_c,
                   wire_tube_conductance=g_wt, ambient_conductance=g_amb, **values)


def nominal_stress(params):
    """Wire stress (Pa) at mid-stroke under the band and ``load_torque``: the design point."""
    c = DerivedConstants.of(params)
    force = (params.antagonist_preload + params.antagonist_stiffness * 0.5 * c.stroke
             + params.load_torque / c.rocker_arm_radius)
    return max(0.0, force) / c.wire_area


def temperature_shift(params, stress):
    """Shift (K) of C_A and C_M at wire ``stress`` (Pa): ``(sigma - sigma_ref) / C_sigma``."""
    return (stress - params.reference_stress) / params.stress_coefficient


def design_parameters(truth):
    """The lumped design model's `PlantParameters` derived from ``truth`` by one rule.

    * heat capacity: ``C_w + C_t`` (the lumped one sums the same wire and tube);
    * conductance: the series of ``G_wt`` and ``G_ta`` (bare wire: ``G_wa`` as it is), carried
      by ``heat_transfer_coefficient`` on the tube's surface, so the steady wire temperature at
      any power is the truth's;
    * C_A and C_M: shifted to the nominal stress (`nominal_stress`);
    * friction: dropped (a dead band below 0.1 deg); everything else unchanged.
    """
    if not isinstance(truth, TruthParameters):
        raise ParameterError('truth', type(truth).__name__, 'must be TruthParameters')
    values = {f.name: getattr(truth, f.name) for f in fields(PlantParameters)}
    shift = temperature_shift(truth, nominal_stress(truth))
    values['austenite_centre_temperature'] += shift
    values['martensite_centre_temperature'] += shift
    g_wt = truth.wire_tube_conductance
    values['heat_transfer_coefficient'] = truth.heat_transfer_coefficient * g_wt / (
        g_wt + truth.heat_transfer_coefficient * math.pi * truth.tube_outer_diameter
        * truth.wire_length)
    return PlantParameters(**values)


def truth_parameters(design, **truth_values):
    """`TruthParameters` with the lumped fields of ``design`` (as given, not inverted)."""
    values = {f.name: getattr(design, f.name) for f in fields(PlantParameters)}
    values.update(truth_values)
    return TruthParameters(**values)


def _dropping_caches(slot, doc):
    """A property over ``slot`` whose setter drops the operator's caches (`_forget`)."""
    def get(self):
        return getattr(self, slot)

    def put(self, value):
        setattr(self, slot, value)
        self._forget()
    return property(get, put, doc=doc)


class ReturnPointHysteresis:
    """xi(u) with return-point memory; u is the effective (stress-corrected) temperature, degC.

    ``points`` is the stack of reversal points ``(u, xi)``; the two ends of the major loop,
    ``(-inf, 1)`` and ``(+inf, 0)``, are its bottom and are never popped. The present branch
    starts at ``points[-1]`` and aims at ``points[-2]``; it heats when ``points[-1]`` is a
    low-temperature reversal (``heating``).

    For speed (`TruthPlant.step` reads them directly) the operator caches the present branch's
    constants (the logistic at its two ends, which only change on a reversal or a wipe-out),
    keyed by the identity of ``points[-1]``, ``points[-2]`` and ``heating``, and the logistic
    at ``u`` from the last `update`; changing ``k``, ``c_a`` or ``c_m`` drops both.
    """

    __slots__ = ('_k', '_c_a', '_c_m', 'points', 'heating', 'u', 'xi',
                 # the present branch (`_refresh_branch`)
                 '_origin', '_aim', '_branch_heating', '_centre', '_u_aim', '_x_o', '_x_a',
                 '_dxi', '_s_a', '_span', '_inv_span', '_slope_span',
                 # the logistic _g at u = _g_at on the branch heating when _g_heating
                 '_g_at', '_g_heating', '_g')

    def __init__(self, k, c_a, c_m, u, xi=None, heating=False):
        self._k, self._c_a, self._c_m = k, c_a, c_m
        self._forget()
        if xi is None:   # on the major loop: its heating (from cold) or cooling curve
            self.points = ([(math.inf, 0.0), (-math.inf, 1.0)] if heating
                           else [(-math.inf, 1.0), (math.inf, 0.0)])
            self.heating = heating
            self.u = u
            self.xi = self._branch(u)
        else:
            self.reanchor(u, xi, heating)

    def _forget(self):
        """Drop the caches (they hold for the present k, c_a and c_m only)."""
        self._origin = self._aim = self._branch_heating = None
        self._g_at = math.nan   # equal to no u
        self._g_heating = None

    k = _dropping_caches('_k', 'Steepness of the logistic, 1/K.')
    c_a = _dropping_caches('_c_a', 'Centre of the heating (austenite) curve, degC.')
    c_m = _dropping_caches('_c_m', 'Centre of the cooling (martensite) curve, degC.')

    def _shape(self, u, heating):
        return _logistic(self._k * (u - (self._c_a if heating else self._c_m)))

    def _refresh_branch(self):
        """Cache the present branch's constants (from points[-1] to points[-2]), from which
        xi(u) = x_a + dxi clamp((g(u) - s_a) / span) and dxi/du = slope_span g (1 - g), with
        g(u) = 1 / (1 + exp(k (u - centre))): `_on` and `slope` with the ends' logistic kept."""
        origin, aim, heating = self.points[-1], self.points[-2], self.heating
        s_o = self._shape(origin[0], heating)
        s_a = self._shape(aim[0], heating)
        span = s_o - s_a
        self._origin, self._aim, self._branch_heating = origin, aim, heating
        self._centre = self._c_a if heating else self._c_m
        self._u_aim = aim[0]
        self._x_o = origin[1]
        self._x_a = aim[1]
        self._dxi = origin[1] - aim[1]
        self._s_a = s_a
        self._span = span
        self._inv_span = 1.0 / span if span != 0.0 else 0.0
        self._slope_span = -(origin[1] - aim[1]) * self._k / span if span != 0.0 else 0.0

    def _on(self, origin, aim, heating, u):
        """xi at ``u`` on the branch from ``origin`` to ``aim`` (in the given direction)."""
        s_o = self._shape(origin[0], heating)
        s_a = self._shape(aim[0], heating)
        span = s_o - s_a
        if span == 0.0:
            return origin[1]
        ratio = (self._shape(u, heating) - s_a) / span
        ratio = 0.0 if ratio < 0.0 else (1.0 if ratio > 1.0 else ratio)
        return aim[1] + (origin[1] - aim[1]) * ratio

    def _branch(self, u):
        return self._on(self.points[-1], self.points[-2], self.heating, u)

    def _prospective(self, heating):
        """(origin, aim) of the branch taken next if u moves in direction ``heating``."""
        if heating == self.heating:
            return self.points[-1], self.points[-2]
        return (self.u, self.xi), self.points[-1]

    def fraction(self, u):
        """xi at ``u`` if the input moved there now (reversal included), without committing."""
        if u == self.u:
            return self.xi
        origin, aim = self._prospective(u > self.u)
        return self._on(origin, aim, u > self.u, u)

    def slope(self, heating, u=None):
        """dxi/du (1/K, <= 0) on the branch the input takes in direction ``heating``."""
        u = self.u if u is None else u
        origin, aim = self._prospective(heating)
        s_o = self._shape(origin[0], heating)
        s_a = self._shape(aim[0], heating)
        span = s_o - s_a
        if span == 0.0:
            return 0.0
        g = self._shape(u, heating)
        return -(origin[1] - aim[1]) * self._k * g * (1.0 - g) / span

    def update(self, u):
        """Move the input to ``u``: reversal, wiping out, then xi on the branch; return xi."""
        if u == self.u:
            return self.xi
        points = self.points
        heating = u > self.u
        if heating != self.heating:
            points.append((self.u, self.xi))
            self.heating = heating
            if len(points) > MAX_REVERSAL_POINTS + 2:
                del points[-3:-1]   # the innermost closed pair below the present branch
        if heating:
            while u >= points[-2][0]:
                del points[-2:]
        else:
            while u <= points[-2][0]:
                del points[-2:]
        self.u = u
        # xi on the branch (`_on`, through the branch cache), keeping the logistic at u
        if (points[-1] is not self._origin or points[-2] is not self._aim
                or heating != self._branch_heating):
            self._refresh_branch()
        g = self._shape(u, heating)
        self._g_at, self._g_heating, self._g = u, heating, g
        span = self._span
        if span == 0.0:
            self.xi = self._x_o
        else:
            ratio = (g - self._s_a) / span
            ratio = 0.0 if ratio < 0.0 else (1.0 if ratio > 1.0 else ratio)
            self.xi = self._x_a + self._dxi * ratio
        return self.xi

    def major(self, u, heating):
        """xi on the major loop's heating or cooling curve at ``u``."""
        return self._shape(u, heating)

    def reanchor(self, u, xi, heating=None):
        """Forget the history: a memory in which (u, xi) lies on a first-order reversal curve.

        The reversal point on the major loop is found by bisection, so xi is continuous and the
        curve returns to the major loop (and closes) as real first-order curves do.
        """
        g, h = self._shape(u, True), self._shape(u, False)   # major heating above cooling
        xi = min(g, max(h, xi))
        if heating is None:
            heating = False
        if heating:
            # heating from a reversal at u_r <= u on the major cooling curve, aimed at (+inf, 0)
            def through(u_r):
                return self._on((u_r, self._shape(u_r, False)), (math.inf, 0.0), True, u)
            low, high = u - 400.0, u   # through(low) ~ g(u) >= xi >= through(high) = h(u)
        else:
            # cooling from a reversal at u_r >= u on the major heating curve, aimed at (-inf, 1)
            def through(u_r):
                return self._on((u_r, self._shape(u_r, True)), (-math.inf, 1.0), False, u)
            low, high = u, u + 400.0   # through(low) = g(u) >= xi >= through(high) ~ h(u)
        for _ in range(80):
            middle = 0.5 * (low + high)
            if (through(middle) >= xi) != heating:
                low = middle
            else:
                high = middle
        u_r = 0.5 * (low + high)
        if heating:
            self.points = [(-math.inf, 1.0), (math.inf, 0.0), (u_r, self._shape(u_r, False))]
        else:
            self.points = [(math.inf, 0.0), (-math.inf, 1.0), (u_r, self._shape(u_r, True))]
        self.heating = heating
        self.u = u
        self.xi = xi
        self._g_at = math.nan   # the logistic at u is not known


def _two_nodes(t_w, t_t, power, c_w, c_t, g_wt, g_ta, t_inf, dt):
    """Exact solution over ``dt`` of the wire-tube-ambient RC network with frozen inputs."""
    tt_eq = t_inf + power / g_ta
    tw_eq = tt_eq + power / g_wt
    e_w = t_w - tw_eq
    e_t = t_t - tt_eq
    a11 = -g_wt / c_w
    a12 = g_wt / c_w
    a21 = g_wt / c_t
    a22 = -(g_wt + g_ta) / c_t
    half = 0.5 * (a11 + a22)
    disc = math.sqrt(0.25 * (a11 - a22) ** 2 + a12 * a21)   # > 0: distinct real poles
    l1 = half + disc
    l2 = half - disc
    x1 = math.exp(l1 * dt)
    x2 = math.exp(l2 * dt)
    inv = 1.0 / (l1 - l2)
    p = (x1 - x2) * inv
    q = (l1 * x2 - l2 * x1) * inv
    return (tw_eq + (p * a11 + q) * e_w + p * a12 * e_t,
            tt_eq + p * a21 * e_w + (p * a22 + q) * e_t)


class TruthPlant:
    """Fixed-step simulation of the device's physics (module docstring); `SmaServoPlant`'s
    interface. ``state.temperature`` is the WIRE's temperature (degC);
    ``state.extra['tube_temperature']`` the tube's (tube variant only),
    ``state.extra['wire_stress']`` (Pa) and ``state.extra['temperature_shift']`` (K)."""

    def __init__(self, params=None, temperature=None):
        self.params = params if params is not None else TruthParameters()
        if not isinstance(self.params, TruthParameters):
            raise ParameterError('params', type(self.params).__name__,
                                 'must be TruthParameters (truth_parameters() converts)')
        self.constants = TruthConstants.of(self.params)
        p = self.params
        t0 = p.ambient_temperature if temperature is None else temperature
        cold = temperature is None   # cold: martensite on the major heating curve
        xi = 1.0 if cold else 0.5
        for _ in range(4):   # the shift depends on the static stress, which depends on xi
            shift = temperature_shift(p, self._static_stress(xi))
            kin = ReturnPointHysteresis(p.transformation_steepness,
                                        p.austenite_centre_temperature,
                                        p.martensite_centre_temperature, t0 - shift,
                                        heating=cold)
            xi = kin.xi
        self.kinetics = kin
        x0 = self.equilibrium_contraction(xi)
        self.state = PlantState(temperature=t0, martensite_fraction=xi, contraction=x0,
                                contraction_rate=0.0, branch=HEATING if cold else COOLING)
        if p.has_tube:
            self.state.extra['tube_temperature'] = t0
        self.state.extra['wire_stress'] = self._wire_stress()
        self.state.extra['temperature_shift'] = shift
        self._fast_params = self._fast_dt = None   # `_prepare` on the first step

    def _static_stress(self, xi):
        p = self.params
        c = self.constants
        x = self.equilibrium_contraction(xi)
        return max(0.0, p.antagonist_preload + p.antagonist_stiffness * x
                   + p.load_torque / c.rocker_arm_radius) / c.wire_area

    def _wire_stress(self):
        """Pa: the load on the wire, band and load torque at the present contraction."""
        p, c = self.params, self.constants
        force = (p.antagonist_preload + p.antagonist_stiffness * self.state.contraction
                 + p.load_torque / c.rocker_arm_radius)
        return force / c.wire_area if force > 0.0 else 0.0

    def set_parameters(self, params):
        """Change the parameters while running, keeping the state (xi stays continuous)."""
        if not isinstance(params, TruthParameters):
            raise ParameterError('params', type(params).__name__, 'must be TruthParameters')
        old = self.params
        self.params = params
        self.constants = TruthConstants.of(params)
        s, kin = self.state, self.kinetics
        if params.has_tube and 'tube_temperature' not in s.extra:
            s.extra['tube_temperature'] = s.temperature
        elif not params.has_tube:
            s.extra.pop('tube_temperature', None)
        shift = temperature_shift(params, self._wire_stress())
        kinetic = ('transformation_steepness', 'austenite_centre_temperature',
                   'martensite_centre_temperature', 'stress_coefficient', 'reference_stress')
        if any(getattr(old, n) != getattr(params, n) for n in kinetic):
            kin.k = params.transformation_steepness
            kin.c_a = params.austenite_centre_temperature
            kin.c_m = params.martensite_centre_temperature
            kin.reanchor(s.temperature - shift, s.martensite_fraction, kin.heating)
            s.martensite_fraction = kin.xi

    def equilibrium_contraction(self, xi):
        """Return the static contraction (m) at phase fraction ``xi``, present loads."""
        p, c = self.params, self.constants
        k_wire = xi * c.stiffness_martensite + (1.0 - xi) * c.stiffness_austenite
        return ((k_wire * c.stroke * (1.0 - xi) - p.antagonist_preload
                 - p.load_torque / c.rocker_arm_radius) / (k_wire + p.antagonist_stiffness))

    @property
    def angle(self):
        """True rocker angle in rad."""
        return self.params.angle_at_rest + self.state.contraction / self.constants.rocker_arm_radius

    @property
    def angular_velocity(self):
        """True rocker angular velocity in rad/s."""
        return self.state.contraction_rate / self.constants.rocker_arm_radius

    def _prepare(self, dt):
        """Constants of `step` for the present parameters and step size ``dt`` (s), computed
        again only when ``params`` (by identity) or ``dt`` changes, not per step."""
        p, c = self.params, self.constants
        inv_m = 1.0 / p.effective_mass
        d = _TRBDF2_D * dt
        k_m, k_a, stroke = c.stiffness_martensite, c.stiffness_austenite, c.stroke
        g_wt, g_ta, c_t = c.wire_tube_conductance, c.ambient_conductance, c.tube_heat_capacity
        inv_g_wt = 1.0 / g_wt if p.has_tube else 0.0
        a21 = g_wt / c_t if p.has_tube else 0.0
        a22 = -(g_wt + g_ta) / c_t if p.has_tube else 0.0
        load = p.antagonist_preload + p.load_torque / c.rocker_arm_radius   # N at x = 0
        # Mechanics per unit mass, times d: the wire's force f(xi) = k_wire(xi) (stroke
        # (1 - xi)) - load = f_0 + xi (f_1 + f_2 xi) and the stiffness k(xi) = k_wire(xi) + k_band
        # = k_0 + k_1 xi, with k_wire(xi) = xi k_m + (1 - xi) k_a (as SmaServoPlant).
        f_0 = (k_a * stroke - load) * inv_m
        f_1 = (k_m - 2.0 * k_a) * stroke * inv_m
        f_2 = -(k_m - k_a) * stroke * inv_m
        self._fast = (
            p.supply_voltage ** 2, c.resistance_martensite - c.resistance_austenite,
            c.resistance_austenite, p.ambient_temperature, load, p.antagonist_stiffness,
            1.0 / c.wire_area, p.reference_stress, 1.0 / p.stress_coefficient,
            c.wire_heat_capacity, c.latent_heat_capacity, p.has_tube,
            # thermal: G_wt, 1 / G_wt, 1 / G_ta (G_wa bare); the two nodes'
            # matrix [[2 w, -2 w], [a21, a22]] with w = -G_wt / (2 C_w) by its pieces: -G_wt / 2,
            # a21, a22, a22 / 2, 2 a21 (`_two_nodes`). Not pre-multiplied by dt: those rounded
            # products bias the poles by the same ulp every step, and the slow pole (half +
            # disc, a cancellation) carries it into a drift (1e-11 relative over the 0.1 ms
            # full pulse's 3e5 steps, against 1e-12 without).
            g_wt, inv_g_wt, 1.0 / g_ta, -0.5 * g_wt, a21,
            a22, 0.5 * a22, 2.0 * a21,
            # bare wire: exp(decay / C_w) over the step
            -g_ta * dt,
            d * f_0, d * f_1, d * f_2, d * (k_a + p.antagonist_stiffness) * inv_m,
            d * (k_m - k_a) * inv_m, d * p.damping * inv_m, d, _TRBDF2_C1 * d,
            1.0 + d * p.damping * inv_m, 2.0 * d * p.coulomb_friction * inv_m,
            d * p.coulomb_friction * inv_m)
        self._fast_params = p
        self._fast_dt = dt

    def step(self, duty, dt):
        """Advance by ``dt`` seconds (>= 0) with the heater at ``duty``, clamped to [0, 1].

        NaN and values below 0 heat nothing, values above 1 (and +inf) heat fully.
        """
        # Written for speed (issue 11: >= 300x real time at 1 ms): constants from `_prepare`;
        # `_two_nodes` and, on the present branch, the hysteresis' fraction, slope and update
        # inlined over the operator's caches (a reversal or a wipe-out takes its own methods);
        # locals instead of attribute look-ups. The same equations as before, reordered.
        if not 0.0 <= dt <= _FLOAT_MAX:
            raise CommandError('time step', f'dt={dt!r} s must be finite and >= 0')
        if dt == 0.0:
            return
        if dt != self._fast_dt or self.params is not self._fast_params:
            self._prepare(dt)
        (volt2, r_mx, r_a, t_inf, load, k_ant, inv_area, ref_stress, inv_stress_coefficient,
         c_ws, latent, has_tube, g_wt, inv_g_wt, inv_g_ta, w_factor, a21, a22, h22,
         a21x, decay, df_0, df_1, df_2, dk_0, dk_1, db, d, c1d, den_b, slip_g,
         slip_2) = self._fast
        s, kin = self.state, self.kinetics
        exp = math.exp
        duty = 0.0 if not duty > 0.0 else (1.0 if duty > 1.0 else duty)
        drive = duty * volt2
        xi0 = s.martensite_fraction
        t_w0 = s.temperature
        x0 = s.contraction
        v0 = s.contraction_rate
        extra = s.extra
        # Stress: the load the wire carries (band and load torque at the start of the step), not
        # its constitutive force, which the stiff wire makes spike with each change of xi (a
        # stiff loop through the shift); inertia, damping and friction (< 0.5 N) left out.
        force = load + k_ant * x0
        stress = force * inv_area if force > 0.0 else 0.0
        shift = (stress - ref_stress) * inv_stress_coefficient
        power = drive / (r_a + xi0 * r_mx)
        # The hysteresis' present branch (its cache refreshed on a reversal or wipe-out).
        points = kin.points
        current = kin.heating
        if (points[-1] is not kin._origin or points[-2] is not kin._aim
                or current != kin._branch_heating):
            kin._refresh_branch()
        k_u = kin._k
        centre = kin._centre
        span = kin._span
        latent_slope = latent * kin._slope_span   # C_w = c_ws - latent_slope g (1 - g)
        u0 = kin.u
        if has_tube:
            t_t0 = extra['tube_temperature']
            heating = power > g_wt * (t_w0 - t_t0)
        else:
            target = t_inf + power * inv_g_ta
            heating = target > t_w0
        # Predictor: C_w at the start, on the branch u takes in direction `heating`.
        if heating != current:
            c_w = c_ws - latent * kin.slope(heating)   # a reversal: the prospective branch
        elif span == 0.0:
            c_w = c_ws
        else:
            if kin._g_at == u0 and kin._g_heating == current:
                g = kin._g
            else:
                z = k_u * (u0 - centre)
                if z > 0.0:
                    e = exp(-z) if z < _LOGISTIC_ARGUMENT_LIMIT else _EXP_LIMIT
                    g = e / (1.0 + e)
                else:
                    g = 1.0 / (1.0 + exp(z if z > -_LOGISTIC_ARGUMENT_LIMIT
                                         else -_LOGISTIC_ARGUMENT_LIMIT))
            c_w = c_ws - latent_slope * g * (1.0 - g)
        # The prediction only places the midpoint: one backward-Euler step of the wire node
        # towards its equilibrium with the tube (bare: the air) held, which never passes that
        # equilibrium at any dt, and is within (dt G / C_w)^2 of the exact node (3e-5 at 1 ms).
        if has_tube:
            a = dt * g_wt / c_w
            t_w1 = t_w0 + (t_t0 + power * inv_g_wt - t_w0) * a / (1.0 + a)
        else:
            a = -decay / c_w
            t_w1 = t_w0 + (target - t_w0) * a / (1.0 + a)
        # Corrector: xi, P and C_w at the predicted midpoint.
        u_mid = 0.5 * (t_w0 + t_w1) - shift
        if (u_mid > u0) != current:
            xi_mid = kin.fraction(u_mid)
            c_w = c_ws - latent * kin.slope(u_mid > u0, u_mid)
        elif span == 0.0:
            xi_mid = kin.xi if u_mid == u0 else kin._x_o
            c_w = c_ws
        else:
            z = k_u * (u_mid - centre)
            if z > 0.0:
                e = exp(-z) if z < _LOGISTIC_ARGUMENT_LIMIT else _EXP_LIMIT
                g = e / (1.0 + e)
            else:
                g = 1.0 / (1.0 + exp(z if z > -_LOGISTIC_ARGUMENT_LIMIT
                                     else -_LOGISTIC_ARGUMENT_LIMIT))
            if u_mid == u0:
                xi_mid = kin.xi
            else:
                ratio = (g - kin._s_a) * kin._inv_span
                xi_mid = kin._x_a + kin._dxi * (0.0 if ratio < 0.0 else
                                                (1.0 if ratio > 1.0 else ratio))
            c_w = c_ws - latent_slope * g * (1.0 - g)
        power = drive / (r_a + xi_mid * r_mx)
        if has_tube:
            w = w_factor / c_w
            disc = w - h22
            disc = math.sqrt(disc * disc - w * a21x)
            half = w + h22
            l1 = half + disc
            l2 = half - disc
            x1 = exp(l1 * dt)
            x2 = exp(l2 * dt)
            inv = 0.5 / disc
            tt_eq = t_inf + power * inv_g_ta
            tw_eq = tt_eq + power * inv_g_wt
            e_w = t_w0 - tw_eq
            e_t = t_t0 - tt_eq
            p = (x1 - x2) * inv
            q = (l1 * x2 - l2 * x1) * inv
            t_w = tw_eq + q * e_w + 2.0 * p * w * (e_w - e_t)
            extra['tube_temperature'] = tt_eq + p * a21 * e_w + (p * a22 + q) * e_t
        else:
            target = t_inf + power * inv_g_ta
            t_w = target + (t_w0 - target) * exp(decay / c_w)
        # Phase: the hysteresis moved to u at the end (`ReturnPointHysteresis.update`).
        u = t_w - shift
        if u == u0:
            xi = kin.xi
        elif (u > u0) == current and (u < kin._u_aim if current else u > kin._u_aim):
            # on along the present branch: no reversal, nothing wiped out
            z = k_u * (u - centre)
            if z > 0.0:
                e = exp(-z) if z < _LOGISTIC_ARGUMENT_LIMIT else _EXP_LIMIT
                g = e / (1.0 + e)
            else:
                g = 1.0 / (1.0 + exp(z if z > -_LOGISTIC_ARGUMENT_LIMIT
                                     else -_LOGISTIC_ARGUMENT_LIMIT))
            if span == 0.0:
                xi = kin._x_o
            else:
                ratio = (g - kin._s_a) * kin._inv_span
                xi = kin._x_a + kin._dxi * (0.0 if ratio < 0.0 else
                                            (1.0 if ratio > 1.0 else ratio))
            kin.u = u
            kin.xi = xi
            kin._g_at = u
            kin._g_heating = current
            kin._g = g
        else:
            xi = kin.update(u)
        # Mechanics: TR-BDF2 as SmaServoPlant, x'' = f(xi) - k(xi) x - b x' per unit mass (here
        # times d), Coulomb friction implicit in each stage: the stage's velocity numerator n,
        # moved towards 0 by the friction impulse and held at 0 within it, over the denominator.
        xi_g = xi0 + _TRBDF2_GAMMA * (xi - xi0)
        k = dk_0 + dk_1 * xi_g
        n = (v0 + df_0 + xi0 * (df_1 + df_2 * xi0) - (dk_0 + dk_1 * xi0) * x0 - db * v0
             + df_0 + xi_g * (df_1 + df_2 * xi_g) - k * (x0 + d * v0))
        v_g = ((n - slip_g if n > slip_g else (n + slip_g if n < -slip_g else 0.0))
               / (den_b + d * k))
        # C1 (x0 + d (v0 + v_g)) - C0 x0, as C1 - C0 = 1; so a stuck rocker (v = 0) keeps x0
        # exactly, where C1 x0 - C0 x0 crept by about an ulp a step
        rx = x0 + c1d * (v0 + v_g)
        k = dk_0 + dk_1 * xi
        n = _TRBDF2_C1 * v_g - _TRBDF2_C0 * v0 + df_0 + xi * (df_1 + df_2 * xi) - k * rx
        v = (n - slip_2 if n > slip_2 else (n + slip_2 if n < -slip_2 else 0.0)) / (den_b + d * k)
        s.contraction = rx + d * v
        s.contraction_rate = v
        s.temperature = t_w
        s.martensite_fraction = xi
        s.branch = HEATING if kin.heating else COOLING
        s.heating_power = power
        s.duty = duty
        s.time += dt
        extra['wire_stress'] = stress
        extra['temperature_shift'] = shift

    # Step through a sequence of duties, the angle (rad) after each: the lumped plant's loop.
    run = SmaServoPlant.run


def reachable_stroke(params):
    """`plant.reachable_stroke` for the truth plant: (low, high) static angles (rad)."""
    plant = TruthPlant(params)
    r = plant.constants.rocker_arm_radius
    low, high = (params.angle_at_rest + plant.equilibrium_contraction(xi) / r
                 for xi in (1.0, 0.0))
    return min(low, high), max(low, high)
