"""The Bowden-tube NiTi servo as a lumped LPV plant (the paper's eqs. 1-6).

Conventions, used everywhere in the stack:

* temperature in degC (as ``sensor_msgs/Temperature``), time in s, SI otherwise;
* ``xi`` is the martensite phase fraction, 1 = cold and long, 0 = hot and short;
* ``x`` is the contraction of the wire's free end in m, 0 with the wire fully martensite and
  unloaded; the rocker turns by ``x / rocker_arm_radius`` from ``angle_at_rest`` (rad), so
  heating turns it towards +45 deg and the antagonist pulls it back towards -45 deg.

The model:

* phase kinetics (eqs. 2-3): logistic in temperature, one curve per direction of the
  temperature change, with the scaling terms re-initialised at each reversal so that xi is
  continuous and minor loops form;
* thermal (eq. 6): ``c_eff dT/dt = P - h A_s (T - T_inf)`` with
  ``c_eff = m_tube c_tube + m_wire (c_wire + dH |dxi/dT|)``. The paper writes ``+dH dxi/dT``;
  both transformations cost the thermal mass latent heat (endothermic on heating, exothermic on
  cooling), so the magnitude is used;
* heating (``P = d V^2 / R(xi)``), with the resistance mixed between its martensite and
  austenite values by phase;
* mechanics (eq. 5) at the wire's end: ``M x'' + B x' = K_sma(xi) (eps_L l (1 - xi) - x)
  - F_antagonist(x) - tau_load / r``, where ``K_sma = A E(xi) / l`` mixes the two moduli.

`plant_derivatives` is the continuous-time model, used for the LPV analysis and the tests;
`SmaServoPlant.step` integrates the same equations with a fixed step:

* thermal: exponential midpoint. The linear equation is solved exactly over the step with
  ``P(xi)`` and ``c_eff(T)`` frozen, first at the start of the step (predictor), then again
  with both taken at the predicted midpoint (corrector). Second order, and the new temperature
  always lies between the old one and the equilibrium temperature ``T_inf + P / (h A_s)``, so
  no step size can overshoot the physical bounds;
* phase: algebraic, ``xi = xi(T)`` on the active branch at the end of the step;
* mechanics: TR-BDF2 (a trapezoidal stage to 0.586 dt, then BDF2 to dt) with xi linear in
  time over the step. L-stable, so the stiff mode (about 2000 rad/s, critically damped, far
  above the thermal one) is stable at a 1 ms step whatever the mass and stiffness, and modes
  the step cannot resolve are damped at once instead of ringing; second order, so a ramping
  equilibrium is followed with the right lag ``B v / K``.

Against a 10x finer step the 1 ms step is off by < 1e-4 deg and < 4e-6 K on ordinary runs and
by 0.02 deg and 0.011 K on the harshest (bare wire, full duty at 10 V, heating at ~460 K/s);
``test/benchmarks/bench_plant.py`` prints them.

Calibration (`PlantParameters` defaults; `characterisation` runs the experiments): the facts
leave two things open.

* The alloy: the "90 degC" Flexinol (As/Af/Ms/Mf ~ 88/98/72/62 degC). With the "70 degC" one
  the tube tracks a sine to 70 % only up to ~0.057 Hz (the paper: 0.1 Hz): a band nearer
  ambient is cooled by a smaller temperature difference.
* The bare wire's heat transfer coefficient, which the paper did not measure: 75 W/(m^2 K).
  It puts Fig. 10's crossover at 9.0 V with the tube ~20 % ahead at 15 V, and the bare wire's
  Fig. 9 frequency at 0.069 Hz (the paper: 0.08 Hz). Natural convection alone (Nu ~ 0.45)
  gives ~47; at 60-80 K above ambient convection and radiation give more, and the model's
  still-air cooling of the bare wire from 90 % to 10 % of the stroke, 5.1 s, is near
  Dynalloy's 4.5 s for this wire in the 90 degC alloy.
"""

from dataclasses import dataclass, field, fields, replace
import math
import random
import sys

from bowden_servo_ros.core.errors import CommandError, ParameterError

HEATING = 1
COOLING = -1

# TR-BDF2 with gamma = 2 - sqrt(2): both stages then share the implicit coefficient d / dt.
_TRBDF2_GAMMA = 2.0 - math.sqrt(2.0)
_TRBDF2_D = _TRBDF2_GAMMA / 2.0
_TRBDF2_C1 = 1.0 / (_TRBDF2_GAMMA * (2.0 - _TRBDF2_GAMMA))
_TRBDF2_C0 = (1.0 - _TRBDF2_GAMMA) ** 2 / (_TRBDF2_GAMMA * (2.0 - _TRBDF2_GAMMA))


# Physical range of each parameter (inclusive): a value outside it is not a device this model
# describes, so it is refused (and a live change cannot ruin a run). Where the facts give the
# value, the range is the fact's spread widened to other builds of the same kind; the rest are
# stated reasons. Tuples: (low, high, reason).
PLANT_BOUNDS = {
    'wire_diameter': (25e-6, 1e-3, 'SMA actuator wire, 0.025 to 1 mm (0.25 mm [paper])'),
    'wire_length': (0.01, 2.0, 'a Bowden tube of 1 cm to 2 m (200 mm [paper])'),
    'wire_density': (3000.0, 10000.0, 'NiTi, 6450 kg/m^3 [datasheet], within 50 %'),
    'wire_specific_heat': (400.0, 1700.0, 'NiTi, 837 J/(kg K) [datasheet], within 2x'),
    'latent_heat': (0.0, 50e3, 'NiTi, 12 to 24.2 J/g [datasheet] [lit], within 2x; 0: none'),
    'resistivity_martensite': (40e-8, 160e-8, 'NiTi, 80 uohm cm [datasheet], within 2x'),
    'resistivity_austenite': (50e-8, 200e-8, 'NiTi, 100 uohm cm [datasheet], within 2x'),
    'youngs_modulus_martensite': (10e9, 100e9, 'NiTi martensite, 28-40 GPa [lit]'),
    'youngs_modulus_austenite': (20e9, 150e9, 'NiTi austenite, 75-83 GPa [lit]'),
    'recoverable_strain': (1e-3, 0.08, 'NiTi recovers up to about 8 %; 4 % reliable [paper]'),
    'austenite_centre_temperature': (-50.0, 150.0, 'alloys from below ambient to 150 degC '
                                     '(the 70 and 90 degC Flexinol [lit])'),
    'martensite_centre_temperature': (-50.0, 150.0, 'as austenite_centre_temperature'),
    'transformation_steepness': (0.05, 5.0, 'a 5-95 % span of 120 K to 1.2 K (10 K [lit])'),
    'tube_outer_diameter': (0.2e-3, 10e-3, 'a Bowden tube of 0.2 to 10 mm (1/16 in [paper])'),
    'tube_inner_diameter': (0.1e-3, 8e-3, 'a Bowden tube bore of 0.1 to 8 mm (1/32 in '
                            '[paper])'),
    'tube_density': (500.0, 3000.0, 'polymers; PTFE 2130-2230 kg/m^3 [datasheet]'),
    'tube_specific_heat': (500.0, 2500.0, 'polymers; PTFE about 1000 J/(kg K) [datasheet]'),
    'heat_transfer_coefficient': (1.0, 1000.0, 'still air to forced liquid (121 W/(m^2 K) '
                                  'measured [paper])'),
    'bare_wire_heat_transfer_coefficient': (1.0, 1000.0, 'still air to forced liquid'),
    'ambient_temperature': (-40.0, 85.0, 'the operating range of the electronics (the '
                            "firmware's ATmega328P, -40 to 85 degC)"),
    'supply_voltage': (0.0, 28.488, "what the MCU can measure: the 47k/10k divider's full "
                       'scale, 28488 mV (firmware/PROTOCOL.md)'),
    'effective_mass': (1e-7, 1.0, 'at the wire end, up to 1 kg (9.2 g servo [paper]); down to '
                       '0.1 mg, where the mechanics is stiff and must stay stable'),
    'damping': (0.01, 1e4, 'N s/m at the wire end, a factor 500 around the 20 N s/m calibrated'),
    'antagonist_preload': (0.0, 20.0, 'a band pulls (>= 0); 20 N is 2.4x the force of this '
                           'wire at its safe stress'),
    'antagonist_stiffness': (-1000.0, 1000.0, 'a band of +-1 N/mm (slightly negative [paper])'),
    'load_torque': (-1.0, 1.0, 'and at most the torque of the wire at its safe stress '
                    '(`safe_load_torque`)'),
    'angle_at_rest': (-math.pi, math.pi, 'an angle of the rocker, rad'),
    'stroke_angle': (0.01, 2.0 * math.pi, 'a rocker swing of 0.6 deg to a full turn (90 deg '
                     '[paper])'),
}
# Stress the wire may carry in service: the safe cyclic stress [datasheet] (Dynalloy Flexinol).
SAFE_STRESS = 172e6   # Pa


@dataclass(frozen=True)
class PlantParameters:
    """Every physical parameter of the device; defaults from the paper, the datasheets and the
    literature (README, "Calibration")."""

    # NiTi wire [paper], [datasheet]
    wire_diameter: float = 0.25e-3           # m
    wire_length: float = 0.200               # m, active length inside the tube
    wire_density: float = 6450.0             # kg/m^3
    wire_specific_heat: float = 837.0        # J/(kg K)
    latent_heat: float = 24.2e3              # J/kg (24.2 J/g, Dynalloy)
    resistivity_martensite: float = 80e-8    # ohm m
    resistivity_austenite: float = 100e-8    # ohm m
    youngs_modulus_martensite: float = 28e9  # Pa, low end of 28-40 GPa
    youngs_modulus_austenite: float = 75e9   # Pa, low end of 75-83 GPa
    recoverable_strain: float = 0.04         # eps_L, the paper's reliable strain
    # Phase kinetics (eqs. 2-3): "90 degC" alloy, As/Af/Ms/Mf = 88/98/72/62 degC [lit];
    # calibrated choice over the "70 degC" one (module docstring)
    austenite_centre_temperature: float = 93.0    # C_A, degC, (As + Af) / 2
    martensite_centre_temperature: float = 67.0   # C_M, degC, (Ms + Mf) / 2
    transformation_steepness: float = 0.589       # k, 1/K: 5%-95% over the 10 K As-Af span
    # PTFE tube [paper], [datasheet]
    has_tube: bool = True                    # False: the bare wire in still air
    tube_outer_diameter: float = 1.5875e-3   # m, 1/16 in
    tube_inner_diameter: float = 0.794e-3    # m, 1/32 in
    tube_density: float = 2180.0             # kg/m^3
    tube_specific_heat: float = 1000.0       # J/(kg K)
    heat_transfer_coefficient: float = 121.0  # W/(m^2 K) on the tube's outer surface [paper]
    bare_wire_heat_transfer_coefficient: float = 75.0  # W/(m^2 K), calibrated (docstring)
    ambient_temperature: float = 22.0        # degC
    # Electrical
    supply_voltage: float = 10.0             # V across wire + MOSFET
    # Mechanics at the wire's free end
    effective_mass: float = 5e-3             # kg, rocker + horn inertia over r^2
    damping: float = 20.0                    # N s/m, potentiometer wiper + band hysteresis
    antagonist_preload: float = 2.0          # N, elastic band at x = 0
    antagonist_stiffness: float = -20.0      # N/m, slightly negative rate [paper]
    load_torque: float = 0.0                 # N m, external, positive resists heating
    angle_at_rest: float = -math.pi / 4      # rad, rocker angle at x = 0
    stroke_angle: float = math.pi / 2        # rad, rocker swing for the full eps_L l stroke

    def __post_init__(self):
        positive = ('wire_diameter', 'wire_length', 'wire_density', 'wire_specific_heat',
                    'resistivity_martensite', 'resistivity_austenite',
                    'youngs_modulus_martensite', 'youngs_modulus_austenite',
                    'recoverable_strain', 'transformation_steepness', 'tube_density',
                    'tube_specific_heat', 'heat_transfer_coefficient',
                    'bare_wire_heat_transfer_coefficient', 'effective_mass', 'damping',
                    'stroke_angle')
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ParameterError(name, value, 'must be finite and > 0')
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, float) and not math.isfinite(value):
                raise ParameterError(f.name, value, 'must be finite')
            if f.name in PLANT_BOUNDS:
                low, high, reason = PLANT_BOUNDS[f.name]
                if not (isinstance(value, (int, float)) and low <= value <= high):
                    raise ParameterError(f.name, value, f'must be in [{low:g}, {high:g}]: '
                                                        f'{reason}')
        if self.latent_heat < 0.0:
            raise ParameterError('latent_heat', self.latent_heat, 'must be >= 0')
        if self.supply_voltage < 0.0:
            raise ParameterError('supply_voltage', self.supply_voltage, 'must be >= 0')
        if self.has_tube and not self.tube_outer_diameter > self.tube_inner_diameter > \
                self.wire_diameter:
            raise ParameterError('tube_inner_diameter', self.tube_inner_diameter,
                                 'need tube_outer_diameter > tube_inner_diameter > '
                                 'wire_diameter')
        if self.austenite_centre_temperature <= self.martensite_centre_temperature:
            raise ParameterError('austenite_centre_temperature',
                                 self.austenite_centre_temperature,
                                 'must be above martensite_centre_temperature (hysteresis)')
        stiffness_austenite = (self.youngs_modulus_austenite * math.pi / 4
                               * self.wire_diameter ** 2 / self.wire_length)
        if self.antagonist_stiffness <= -min(stiffness_austenite, self.youngs_modulus_martensite
                                             * math.pi / 4 * self.wire_diameter ** 2
                                             / self.wire_length):
            raise ParameterError('antagonist_stiffness', self.antagonist_stiffness,
                                 'so negative that the rocker has no stable position')
        safe = safe_load_torque(self)
        if abs(self.load_torque) > safe:
            raise ParameterError('load_torque', self.load_torque,
                                 f'must be within +-{safe:.4g} N m: the torque the wire gives '
                                 f'at its safe stress, {SAFE_STRESS / 1e6:g} MPa [datasheet]')

    def with_values(self, **changes):
        """Return a copy with some values changed (validated again)."""
        return replace(self, **changes)


def safe_load_torque(params):
    """The largest external load torque (N m) the wire carries at its safe stress.

    ``SAFE_STRESS`` times the wire's cross-section times the rocker arm; more strains the wire
    past what it survives in cycles, and the model's stress-free transformation temperatures
    no longer hold (they shift by 6-13 MPa/K [lit]).
    """
    area = math.pi / 4 * params.wire_diameter ** 2
    arm = params.recoverable_strain * params.wire_length / params.stroke_angle
    return SAFE_STRESS * area * arm


def reachable_stroke(params):
    """The angles (rad) the rocker can reach at rest: ``(low, high)``.

    ``low``: the static angle fully martensite (heater off, cold); ``high``: fully austenite
    (the most heat can do), both under the model's loads (antagonist and ``load_torque``). A
    reference outside them is never reached: the law would hold full duty (or none) for good.
    """
    plant = SmaServoPlant(params)
    c = plant.constants
    low, high = (params.angle_at_rest + plant.equilibrium_contraction(xi) / c.rocker_arm_radius
                 for xi in (1.0, 0.0))
    return min(low, high), max(low, high)


@dataclass(frozen=True)
class DerivedConstants:
    """Quantities that follow from `PlantParameters`, computed once."""

    wire_area: float              # m^2, cross-section A
    stroke: float                 # m, eps_L l
    rocker_arm_radius: float      # m, stroke / stroke_angle
    heat_capacity_sensible: float  # J/K, tube + wire without latent heat
    latent_heat_capacity: float   # J, m_wire dH: multiplies |dxi/dT| (1/K)
    conductance: float            # W/K, h A_s
    resistance_martensite: float  # ohm
    resistance_austenite: float   # ohm
    stiffness_martensite: float   # N/m, K_sma with xi = 1
    stiffness_austenite: float    # N/m, K_sma with xi = 0

    @classmethod
    def of(cls, p):
        wire_area = math.pi / 4 * p.wire_diameter ** 2
        wire_mass = wire_area * p.wire_length * p.wire_density
        heat_capacity = wire_mass * p.wire_specific_heat
        if p.has_tube:
            tube_mass = (math.pi / 4 * (p.tube_outer_diameter ** 2 - p.tube_inner_diameter ** 2)
                         * p.wire_length * p.tube_density)
            heat_capacity += tube_mass * p.tube_specific_heat
            conductance = (p.heat_transfer_coefficient * math.pi * p.tube_outer_diameter
                           * p.wire_length)
        else:
            conductance = (p.bare_wire_heat_transfer_coefficient * math.pi * p.wire_diameter
                           * p.wire_length)
        stroke = p.recoverable_strain * p.wire_length
        return cls(
            wire_area=wire_area,
            stroke=stroke,
            rocker_arm_radius=stroke / p.stroke_angle,
            heat_capacity_sensible=heat_capacity,
            latent_heat_capacity=wire_mass * p.latent_heat,
            conductance=conductance,
            resistance_martensite=p.resistivity_martensite * p.wire_length / wire_area,
            resistance_austenite=p.resistivity_austenite * p.wire_length / wire_area,
            stiffness_martensite=p.youngs_modulus_martensite * wire_area / p.wire_length,
            stiffness_austenite=p.youngs_modulus_austenite * wire_area / p.wire_length,
        )


# Largest |z| the logistic is evaluated at: exp(-700) ~ 1e-304 is still a normal double, so
# the scales xi / logistic() stay finite however hot the (bare) wire gets.
_LOGISTIC_ARGUMENT_LIMIT = 700.0
_EXP_LIMIT = math.exp(-_LOGISTIC_ARGUMENT_LIMIT)
# The largest finite double: `0 <= dt <= _FLOAT_MAX` is a finite dt >= 0 (NaN fails too).
_FLOAT_MAX = sys.float_info.max


def _logistic(z):
    """1 / (1 + exp(z)), never exactly 0 or 1 for finite z (z clamped to +-700)."""
    if z > 0.0:
        e = math.exp(-z) if z < _LOGISTIC_ARGUMENT_LIMIT else math.exp(-_LOGISTIC_ARGUMENT_LIMIT)
        return e / (1.0 + e)
    return 1.0 / (1.0 + math.exp(z if z > -_LOGISTIC_ARGUMENT_LIMIT
                                 else -_LOGISTIC_ARGUMENT_LIMIT))


class PhaseKinetics:
    """The hysteretic logistic phase model of eqs. 2-3 with its memory.

    On heating ``xi = xi_M / (1 + exp(k (T - C_A)))``; on cooling
    ``xi = 1 - xi_A / (1 + exp(-k (T - C_M)))``. At each reversal of the sign of dT/dt the active
    scale (xi_M or xi_A) is re-initialised from the present xi and T.
    """

    __slots__ = ('k', 'c_a', 'c_m', 'branch', 'scale')

    def __init__(self, params, temperature, xi=None, branch=COOLING):
        self.k = params.transformation_steepness
        self.c_a = params.austenite_centre_temperature
        self.c_m = params.martensite_centre_temperature
        self.branch = branch
        if xi is None:
            self.scale = 1.0
            xi = self.fraction(temperature)
        self.reinitialise(temperature, xi, branch)

    def reinitialise(self, temperature, xi, branch):
        """Make ``branch`` active, with its scale chosen so that xi(T) is unchanged."""
        self.branch = branch
        if branch == HEATING:
            # xi_M = xi (1 + exp(k (T - C_A)))
            self.scale = xi / _logistic(self.k * (temperature - self.c_a))
        else:
            # xi_A = (1 - xi) (1 + exp(-k (T - C_M)))
            self.scale = (1.0 - xi) / _logistic(-self.k * (temperature - self.c_m))

    def fraction(self, temperature):
        """Martensite fraction xi at ``temperature`` (degC) on the active branch."""
        if self.branch == HEATING:
            return min(1.0, self.scale * _logistic(self.k * (temperature - self.c_a)))
        return max(0.0, 1.0 - self.scale * _logistic(-self.k * (temperature - self.c_m)))

    def slope(self, temperature):
        """dxi/dT (1/K, <= 0) at ``temperature`` on the active branch."""
        if self.branch == HEATING:
            z = self.k * (temperature - self.c_a)
        else:
            z = -self.k * (temperature - self.c_m)
        if z > _LOGISTIC_ARGUMENT_LIMIT:
            return 0.0  # the logistic is clamped there: xi is constant
        g = _logistic(z)
        if self.scale * g >= 1.0:
            return 0.0  # xi clamped at 1 (heating) or 0 (cooling)
        return -self.scale * self.k * g * (1.0 - g)


@dataclass
class PlantState:
    """The plant's state; `SmaServoPlant` owns one and updates it in place."""

    temperature: float          # degC, lumped wire + tube
    martensite_fraction: float  # xi, 1
    contraction: float          # x, m
    contraction_rate: float     # dx/dt, m/s
    branch: int = COOLING       # HEATING or COOLING: the active kinetic branch
    time: float = 0.0           # s since the plant was created
    heating_power: float = 0.0  # W, during the last step
    duty: float = 0.0           # heater duty applied during the last step
    extra: dict = field(default_factory=dict)


def wire_resistance(constants, xi):
    """Wire resistance (ohm) at martensite fraction ``xi``."""
    return xi * constants.resistance_martensite + (1.0 - xi) * constants.resistance_austenite


def wire_stiffness(constants, xi):
    """K_sma = A E(xi) / l in N/m."""
    return xi * constants.stiffness_martensite + (1.0 - xi) * constants.stiffness_austenite


def plant_derivatives(params, temperature, xi_slope, xi, contraction, contraction_rate, duty,
                      constants=None):
    """Continuous-time model: (dT/dt, dxi/dt, dx/dt, dv/dt) for the given state and duty.

    ``xi_slope`` is dxi/dT on the active branch (the LPV scheduling variable with xi).
    """
    c = constants or DerivedConstants.of(params)
    power = duty * params.supply_voltage ** 2 / wire_resistance(c, xi)
    heat_capacity = c.heat_capacity_sensible + c.latent_heat_capacity * abs(xi_slope)
    d_temperature = (power - c.conductance * (temperature - params.ambient_temperature)) \
        / heat_capacity
    d_xi = xi_slope * d_temperature
    force = (wire_stiffness(c, xi) * (c.stroke * (1.0 - xi) - contraction)
             - params.antagonist_preload - params.antagonist_stiffness * contraction
             - params.load_torque / c.rocker_arm_radius - params.damping * contraction_rate)
    return d_temperature, d_xi, contraction_rate, force / params.effective_mass


class SmaServoPlant:
    """Fixed-step simulation of one servo: the single plant used by every part of the stack."""

    def __init__(self, params=None, temperature=None):
        self.params = params or PlantParameters()
        self.constants = DerivedConstants.of(self.params)
        t0 = self.params.ambient_temperature if temperature is None else temperature
        self.kinetics = PhaseKinetics(self.params, t0, xi=1.0 if temperature is None else None)
        xi = self.kinetics.fraction(t0)
        x0 = self.equilibrium_contraction(xi)
        self.state = PlantState(temperature=t0, martensite_fraction=xi, contraction=x0,
                                contraction_rate=0.0, branch=self.kinetics.branch)
        self._fast_params = self._fast_dt = None   # `_prepare` on the first step

    def set_parameters(self, params):
        """Change the parameters while running, keeping the state (xi stays continuous)."""
        self.params = params
        self.constants = DerivedConstants.of(params)
        kin, s = self.kinetics, self.state
        kin.k = params.transformation_steepness
        kin.c_a = params.austenite_centre_temperature
        kin.c_m = params.martensite_centre_temperature
        kin.reinitialise(s.temperature, s.martensite_fraction, kin.branch)

    def equilibrium_contraction(self, xi):
        """Return the static contraction (m) at phase fraction ``xi``, present loads."""
        p, c = self.params, self.constants
        k_wire = wire_stiffness(c, xi)
        return ((k_wire * c.stroke * (1.0 - xi) - p.antagonist_preload
                 - p.load_torque / c.rocker_arm_radius) / (k_wire + p.antagonist_stiffness))

    @property
    def angle(self):
        """True rocker angle in rad."""
        return (self.params.angle_at_rest
                + self.state.contraction / self.constants.rocker_arm_radius)

    @property
    def angular_velocity(self):
        """True rocker angular velocity in rad/s."""
        return self.state.contraction_rate / self.constants.rocker_arm_radius

    def _prepare(self, dt):
        """Constants of `step` for the present parameters and step size ``dt`` (s).

        Computed again only when ``params`` (by identity) or ``dt`` changes, not per step; each
        is the same expression `step` used to evaluate, so the results are unchanged.
        """
        p, c = self.params, self.constants
        inv_m = 1.0 / p.effective_mass
        b = p.damping * inv_m
        d = _TRBDF2_D * dt
        self._fast = (
            p.supply_voltage, c.resistance_martensite, c.resistance_austenite, c.conductance,
            p.ambient_temperature, c.heat_capacity_sensible, c.latent_heat_capacity,
            -c.conductance * dt, inv_m, b, c.stiffness_martensite, c.stiffness_austenite,
            p.antagonist_stiffness, c.stroke, p.antagonist_preload + p.load_torque
            / c.rocker_arm_radius, d, 1.0 + d * b, d * d)
        self._fast_params = p
        self._fast_dt = dt

    def step(self, duty, dt):
        """Advance by ``dt`` seconds (>= 0) with the heater at ``duty``, clamped to [0, 1].

        Any duty is accepted: NaN and values below 0 heat nothing, values above 1 (and +inf)
        heat fully, as the firmware does.
        """
        # Written for speed (issue 11: >= 300x real time at 1 ms): constants from `_prepare`,
        # the kinetics' slope and fraction inlined (the same formulas as `PhaseKinetics`, one
        # logistic per temperature), locals instead of attribute look-ups.
        if not 0.0 <= dt <= _FLOAT_MAX:
            raise CommandError('time step', f'dt={dt!r} s must be finite and >= 0')
        if dt != self._fast_dt or self.params is not self._fast_params:
            self._prepare(dt)
        (volt, r_m, r_a, conductance, t_inf, c_sensible, latent, decay, inv_m, b, k_m, k_a,
         k_ant, stroke, offset, d, den_b, dd) = self._fast
        s, kin = self.state, self.kinetics
        exp = math.exp
        duty = 0.0 if not duty > 0.0 else (1.0 if duty > 1.0 else duty)
        drive = duty * volt * volt  # V^2: P = drive / R(xi)
        xi0 = s.martensite_fraction
        t0 = s.temperature
        # Predictor: P and c_eff at the start. The branch follows the sign of dT/dt.
        target = t_inf + drive / (xi0 * r_m + (1.0 - xi0) * r_a) / conductance
        if target > t0 and kin.branch != HEATING:
            kin.reinitialise(t0, xi0, HEATING)
        elif target < t0 and kin.branch != COOLING:
            kin.reinitialise(t0, xi0, COOLING)
        # The active branch: z = k_z (T - centre), xi = scale / (1 + exp(z)) heating,
        # 1 - that cooling; dxi/dT = -scale k g (1 - g) (`PhaseKinetics`).
        heating = kin.branch == HEATING
        scale = kin.scale
        if heating:
            k_z = kin.k
            centre = kin.c_a
        else:
            k_z = -kin.k
            centre = kin.c_m
        slope_factor = -scale * kin.k
        z = k_z * (t0 - centre)
        if z > _LOGISTIC_ARGUMENT_LIMIT:
            slope = 0.0
        else:
            if z > 0.0:
                e = exp(-z)
                g = e / (1.0 + e)
            else:
                g = 1.0 / (1.0 + exp(z if z > -_LOGISTIC_ARGUMENT_LIMIT
                                     else -_LOGISTIC_ARGUMENT_LIMIT))
            slope = 0.0 if scale * g >= 1.0 else slope_factor * g * (1.0 - g)
        heat_capacity = c_sensible - latent * slope
        t1 = target + (t0 - target) * exp(decay / heat_capacity)
        # Corrector: the same exact solution with P and c_eff at the predicted midpoint.
        t_mid = 0.5 * (t0 + t1)
        z = k_z * (t_mid - centre)
        if z > 0.0:
            e = exp(-z) if z < _LOGISTIC_ARGUMENT_LIMIT else _EXP_LIMIT
            g = e / (1.0 + e)
        else:
            g = 1.0 / (1.0 + exp(z if z > -_LOGISTIC_ARGUMENT_LIMIT
                                 else -_LOGISTIC_ARGUMENT_LIMIT))
        sg = scale * g
        if heating:
            xi_mid = sg if sg < 1.0 else 1.0
        else:
            xi_mid = 1.0 - sg
            if not xi_mid > 0.0:
                xi_mid = 0.0
        slope = 0.0 if z > _LOGISTIC_ARGUMENT_LIMIT or sg >= 1.0 else \
            slope_factor * g * (1.0 - g)
        power = drive / (xi_mid * r_m + (1.0 - xi_mid) * r_a)
        target = t_inf + power / conductance
        heat_capacity = c_sensible - latent * slope
        temperature = target + (t0 - target) * exp(decay / heat_capacity)
        z = k_z * (temperature - centre)
        if z > 0.0:
            e = exp(-z) if z < _LOGISTIC_ARGUMENT_LIMIT else _EXP_LIMIT
            g = e / (1.0 + e)
        else:
            g = 1.0 / (1.0 + exp(z if z > -_LOGISTIC_ARGUMENT_LIMIT
                                 else -_LOGISTIC_ARGUMENT_LIMIT))
        sg = scale * g
        if heating:
            xi = sg if sg < 1.0 else 1.0
        else:
            xi = 1.0 - sg
            if not xi > 0.0:
                xi = 0.0
        # Mechanics, x'' = f(xi) - k(xi) x - b x' (per unit mass), by TR-BDF2: a trapezoidal
        # stage to gamma dt, then BDF2 to dt. L-stable and second order; xi is linear in time.
        x0 = s.contraction
        v0 = s.contraction_rate
        k_wire = xi0 * k_m + (1.0 - xi0) * k_a
        a0 = (k_wire * stroke * (1.0 - xi0) - offset - (k_wire + k_ant) * x0) * inv_m - b * v0
        xi_g = xi0 + _TRBDF2_GAMMA * (xi - xi0)
        k_wire = xi_g * k_m + (1.0 - xi_g) * k_a
        k = (k_wire + k_ant) * inv_m
        f = (k_wire * stroke * (1.0 - xi_g) - offset) * inv_m
        v_g = (v0 + d * (a0 + f - k * (x0 + d * v0))) / (den_b + dd * k)
        x_g = x0 + d * (v0 + v_g)
        k_wire = xi * k_m + (1.0 - xi) * k_a
        k = (k_wire + k_ant) * inv_m
        f = (k_wire * stroke * (1.0 - xi) - offset) * inv_m
        rx = _TRBDF2_C1 * x_g - _TRBDF2_C0 * x0
        v = (_TRBDF2_C1 * v_g - _TRBDF2_C0 * v0 + d * (f - k * rx)) / (den_b + dd * k)
        s.contraction = rx + d * v
        s.contraction_rate = v
        s.temperature = temperature
        s.martensite_fraction = xi
        s.branch = kin.branch
        s.heating_power = power
        s.duty = duty
        s.time += dt

    def run(self, duties, dt):
        """Step through a sequence of duties; return the angle (rad) after each step."""
        angles = []
        for duty in duties:
            self.step(duty, dt)
            angles.append(self.angle)
        return angles


@dataclass(frozen=True)
class PotentiometerParameters:
    """The feedback potentiometer and the ADC that reads it (counts are unsigned)."""

    resolution_bits: int = 12        # 10-bit ADC oversampled 16x on the MCU
    electrical_travel: float = math.radians(340.0)  # rad over the full ADC range
    counts_at_zero: float = 2048.0   # counts at joint angle 0 (mounting offset)
    gain_error: float = 0.0          # relative error of counts per rad, e.g. 0.02
    noise_counts: float = 0.5        # standard deviation, counts
    direction: int = 1               # +1 or -1: wiring of the track ends

    def __post_init__(self):
        if not 4 <= self.resolution_bits <= 24:
            raise ParameterError('resolution_bits', self.resolution_bits, 'must be in [4, 24]')
        if not 0.0 < self.electrical_travel <= 2 * math.pi:
            raise ParameterError('electrical_travel', self.electrical_travel,
                                 'must be in (0, 2 pi] rad')
        if self.direction not in (1, -1):
            raise ParameterError('direction', self.direction, 'must be +1 or -1')
        if not (math.isfinite(self.noise_counts) and 0.0 <= self.noise_counts <= 100.0):
            raise ParameterError('noise_counts', self.noise_counts,
                                 'must be in [0, 100] counts: more is not a reading')
        if not (math.isfinite(self.counts_at_zero)
                and 0.0 <= self.counts_at_zero <= self.full_scale):
            raise ParameterError('counts_at_zero', self.counts_at_zero,
                                 f'must be in [0, {self.full_scale}]: a reading of the ADC')
        if not (math.isfinite(self.gain_error) and abs(self.gain_error) <= 0.5):
            raise ParameterError('gain_error', self.gain_error, 'must be within +-0.5')

    @property
    def full_scale(self):
        """The largest count the ADC returns."""
        return (1 << self.resolution_bits) - 1

    @property
    def nominal_counts_per_radian(self):
        return self.full_scale / self.electrical_travel

    @property
    def angle_range(self):
        """``(low, high)`` rad: the angles the ADC's range spans (nominal calibration)."""
        ends = self.angle_of(0), self.angle_of(self.full_scale)
        return min(ends), max(ends)

    def angle_of(self, counts):
        """Joint angle (rad) from ADC counts with the nominal calibration (no gain error)."""
        return (counts - self.counts_at_zero) / (self.direction * self.nominal_counts_per_radian)


class Potentiometer:
    """Turns the true angle into ADC counts: offset, gain, noise, quantisation, clipping."""

    def __init__(self, params=None, seed=0):
        self.params = params or PotentiometerParameters()
        self._random = random.Random(seed)

    def read(self, angle):
        """ADC counts for a true joint angle in rad."""
        p = self.params
        counts = (p.counts_at_zero + p.direction * angle * p.nominal_counts_per_radian
                  * (1.0 + p.gain_error))
        if p.noise_counts > 0.0:
            counts += self._random.gauss(0.0, p.noise_counts)
        return min(p.full_scale, max(0, int(round(counts))))
