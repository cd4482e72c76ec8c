"""LPV snapshots of the servo (the paper's Table 1) and the controller design drawn from them.

The plant of `plant.py` is linearised with the phase fraction ``xi`` and its slope ``dxi/dT``
frozen (the LPV scheduling variables), at the temperature where the major hysteresis loop has
that ``xi`` on the heating or the cooling branch, with the heater at the duty that holds the
temperature there. The state is ``(T, x, v)``; ``xi`` follows ``T`` through the frozen slope, so
``T`` drives the mechanics and ``c_eff`` (eq. 6) holds the latent heat. Every number comes from
`plant_derivatives`, the one plant function of the stack, so a recalibrated model changes the
table and the design with it.

What the table shows, and what the design takes from it:

* the thermal pole ``-h A_s / c_eff`` is the dominant (slowest) eigenvalue; latent heat moves it
  towards zero by ``c_eff / c_sensible`` (a few tens of per cent with the tube, several times for
  the bare wire);
* two mechanical poles lie two to four decades above it; duty enters ``dT/dt`` only, so the
  relative degree from duty to angle is 3 (``C B = C A B = 0``) wherever ``dxi/dT != 0``: the
  dynamics that matter are 3rd order and the sliding surface is 2nd order in the error;
* the angle rate per unit duty, ``b = (dangle/dT) V^2 / (R c_eff)``, peaks at mid-transformation
  and is zero where ``dxi/dT = 0`` (outside the transformation and just after each reversal: the
  hysteresis gap). Its peak sets the gains: the loop must stay stable on the stiffest snapshot.
"""

import bisect
from dataclasses import dataclass
import functools
import math

import numpy as np

from bowden_servo_ros.core.errors import ParameterError
from bowden_servo_ros.core.model.plant import (
    COOLING, DerivedConstants, HEATING, PhaseKinetics, PlantParameters, PotentiometerParameters,
    SmaServoPlant, plant_derivatives, wire_resistance)

#: Phase fractions of the default table (both branches of the major loop).
DEFAULT_FRACTIONS = (0.02, 0.1, 0.25, 0.5, 0.75, 0.9, 0.98)
#: Fractions of the peak slope ``k/4`` for the rows at xi = 0.5 on minor loops.
DEFAULT_SLOPE_FRACTIONS = (0.0, 0.25, 0.5, 1.0)

_BRANCH_NAMES = {HEATING: 'heating', COOLING: 'cooling'}
KNEE_DEAD_ZONES = 3.0   # the sliding surface's knee, in reversal dead zones


@dataclass(frozen=True)
class LpvSnapshot:
    """One frozen-parameter linearisation; rates in 1/s, angles in rad."""

    branch: str                  # 'heating', 'cooling' or 'minor' (slope set by hand)
    martensite_fraction: float   # xi
    xi_slope: float              # dxi/dT, 1/K (<= 0)
    temperature: float           # degC
    hold_duty: float             # duty that keeps T here at the model's supply voltage
    thermal_pole: float          # 1/s, heat-transfer eigenvalue -h A_s / c_eff (at fixed power)
    sensible_pole: float         # 1/s, the same without latent heat
    duty_pole: float             # 1/s, thermal eigenvalue at fixed duty (adds R(xi) feedback)
    mechanical_poles: tuple      # 1/s, the two mechanical eigenvalues (may be complex)
    relative_degree: int         # duty -> angle; 0 when the angle does not see the duty
    dc_gain: float               # rad per unit duty, static
    rate_gain: float             # rad/s per unit duty, quasi-static (mechanics settled)
    heating_rate: float          # rad/s at full duty from this hold point
    cooling_rate: float          # rad/s (negative) at zero duty from this hold point
    angle: float                 # rad, static angle at this xi

    @property
    def latent_shift(self):
        """Factor by which latent heat slows the thermal pole (c_eff / c_sensible)."""
        return self.sensible_pole / self.thermal_pole


def _temperature_on_branch(params, xi, branch):
    """Temperature (degC) where the major loop's ``branch`` has martensite fraction ``xi``."""
    lo = params.martensite_centre_temperature - 60.0 / params.transformation_steepness
    hi = params.austenite_centre_temperature + 60.0 / params.transformation_steepness
    # the major loop: start fully martensite (heating) or fully austenite (cooling)
    kinetics = PhaseKinetics(params, lo, branch=branch)
    if branch == HEATING:
        kinetics.reinitialise(lo, 1.0, branch)
    else:
        kinetics.reinitialise(hi, 0.0, branch)
    for _ in range(100):  # xi falls with T on both branches
        mid = 0.5 * (lo + hi)
        if kinetics.fraction(mid) > xi:
            lo = mid
        else:
            hi = mid
    temperature = 0.5 * (lo + hi)
    return temperature, kinetics.slope(temperature)


def linearise(params, xi, xi_slope, temperature, duty, constants=None):
    """Jacobians ``(A, B, C)`` of the model at a frozen ``(xi, dxi/dT)``.

    State ``(T degC, x m, v m/s)``, input duty, output angle rad. ``xi`` moves with ``T``
    through ``xi_slope`` (so the mechanics feel the temperature), the heat capacity stays
    frozen. Central differences on `plant_derivatives`.
    """
    c = constants or DerivedConstants.of(params)
    plant = SmaServoPlant(params)
    x0 = plant.equilibrium_contraction(xi)

    def f(state, u):
        t, x, v = state
        xi_t = min(1.0, max(0.0, xi + xi_slope * (t - temperature)))
        d_t, _, d_x, d_v = plant_derivatives(params, t, xi_slope, xi_t, x, v, u, c)
        return np.array([d_t, d_x, d_v])

    z0 = np.array([temperature, x0, 0.0])
    steps = np.array([1e-3, 1e-7, 1e-5])
    a = np.zeros((3, 3))
    for j in range(3):
        dz = np.zeros(3)
        dz[j] = steps[j]
        a[:, j] = (f(z0 + dz, duty) - f(z0 - dz, duty)) / (2.0 * steps[j])
    b = ((f(z0, duty + 1e-4) - f(z0, duty - 1e-4)) / 2e-4).reshape(3, 1)
    cm = np.array([[0.0, 1.0 / c.rocker_arm_radius, 0.0]])
    return a, b, cm


def relative_degree(a, b, c, tol=1e-13):
    """Smallest r with ``C A^(r-1) B != 0``; 0 when the output never sees the input.

    A Markov parameter counts as zero below ``tol`` times ``|C| |A^(r-1)| |B|``: the entries
    that are structurally zero come out exactly zero from the central differences.
    """
    n = a.shape[0]
    power = np.eye(n)
    for r in range(1, n + 1):
        markov = float((c @ power @ b)[0, 0])
        scale = np.linalg.norm(c) * np.linalg.norm(power) * np.linalg.norm(b)
        if abs(markov) > tol * scale:
            return r
        power = power @ a
    return 0


def snapshot(params, xi, branch, xi_slope=None, constants=None):
    """The `LpvSnapshot` at phase fraction ``xi`` on ``branch`` (HEATING or COOLING).

    ``xi_slope`` overrides the major loop's slope (minor loops, reversals); the temperature
    stays the branch's one.
    """
    c = constants or DerivedConstants.of(params)
    temperature, slope = _temperature_on_branch(params, xi, branch)
    name = _BRANCH_NAMES[branch]
    if xi_slope is not None:
        slope, name = -abs(xi_slope), 'minor'
    r = wire_resistance(c, xi)
    v2 = params.supply_voltage ** 2
    loss = c.conductance * (temperature - params.ambient_temperature)
    hold = loss * r / v2 if v2 > 0.0 else math.inf
    duty = min(1.0, max(0.0, hold))
    a, b, cm = linearise(params, xi, slope, temperature, duty, c)
    # At zero duty the power does not depend on R(xi): the pure heat-transfer pole.
    a0, _, _ = linearise(params, xi, slope, temperature, 0.0, c)
    heat_capacity = c.heat_capacity_sensible + c.latent_heat_capacity * abs(slope)
    eig = np.linalg.eigvals(a[1:, 1:])
    thermal = float(a0[0, 0])
    # Quasi-static gains: mechanics settled, x follows T through xi.
    a_m, a_mt = a[1:, 1:], a[1:, :1]
    dx_dt = float((-np.linalg.solve(a_m, a_mt))[0, 0])
    dangle_dt = dx_dt / c.rocker_arm_radius   # rad/K
    rate_gain = dangle_dt * float(b[0, 0])
    dc_gain = -rate_gain / thermal if thermal < 0.0 else math.inf
    p_max = v2 / r
    plant = SmaServoPlant(params)
    return LpvSnapshot(
        branch=name, martensite_fraction=xi, xi_slope=slope, temperature=temperature,
        hold_duty=hold, thermal_pole=thermal,
        sensible_pole=-c.conductance / c.heat_capacity_sensible, duty_pole=float(a[0, 0]),
        mechanical_poles=tuple(sorted(eig, key=lambda z: -z.real)),
        relative_degree=relative_degree(a, b, cm), dc_gain=dc_gain, rate_gain=rate_gain,
        heating_rate=dangle_dt * (p_max - loss) / heat_capacity,
        cooling_rate=-dangle_dt * loss / heat_capacity,
        angle=params.angle_at_rest + plant.equilibrium_contraction(xi) / c.rocker_arm_radius)


def lpv_table(params=None, fractions=DEFAULT_FRACTIONS, slope_fractions=DEFAULT_SLOPE_FRACTIONS):
    """Snapshots on both branches of the major loop, then minor-loop slopes at xi = 0.5."""
    params = params or PlantParameters()
    c = DerivedConstants.of(params)
    rows = [snapshot(params, xi, branch, constants=c)
            for branch in (HEATING, COOLING) for xi in fractions]
    peak = params.transformation_steepness / 4.0
    rows += [snapshot(params, 0.5, HEATING, xi_slope=f * peak, constants=c)
             for f in slope_fractions]
    return rows


@dataclass(frozen=True)
class HoldCurve:
    """Static angle, hold power and reversal times on the major loop, for the equivalent control.

    ``angles`` rad increasing; ``power_heating`` / ``power_cooling`` W that hold the
    temperature of the heating / cooling branch at that angle; their mean is the model's best
    guess of the hold power when the branch is not known (mid-gap), half their difference the
    margin the hysteresis gives a hold on either side. ``cooling_time`` / ``heating_time`` s:
    how long the wire, stopped on the heating (cooling) branch at that angle, needs with the
    heater off (full on, at the model's supply voltage) before the angle has turned back by
    ``detect`` rad: the time to cross the hysteresis gap at a reversal.
    """

    angles: tuple
    power_heating: tuple
    power_cooling: tuple
    resistance: tuple   # ohm at that angle's xi
    cooling_time: tuple = ()   # s, heater off, from the heating branch
    heating_time: tuple = ()   # s, full heat, from the cooling branch

    @classmethod
    def of(cls, params, points=81, detect=None):
        """The curve of ``params`` (cached: the plant parameters are frozen)."""
        return _hold_curve(cls, params, points, detect)

    @classmethod
    def _build(cls, params, points, detect):
        c = DerivedConstants.of(params)
        plant = SmaServoPlant(params)
        xs = np.linspace(0.999, 0.001, points)
        k = params.transformation_steepness
        logit = np.log((1.0 - xs) / xs) / k
        t_h = params.austenite_centre_temperature + logit
        t_c = params.martensite_centre_temperature + logit
        angles = [params.angle_at_rest + plant.equilibrium_contraction(x) / c.rocker_arm_radius
                  for x in xs]
        gain = c.conductance
        if detect is None:
            detect = 3.0 * potentiometer_count(PotentiometerParameters())
        # d angle / d xi of the static angle (negative: xi falls as the wire contracts)
        slope = np.gradient(np.asarray(angles), xs)
        # The reversal times vary slowly with xi: every fourth point, interpolated.
        coarse = range(0, points, 4) if (points - 1) % 4 == 0 else range(points)
        picks = [xs[i] for i in coarse]
        cooling = np.interp(xs[::-1], picks[::-1], [
            _reversal_time(params, c, xs[i], t_h[i], COOLING, detect / abs(slope[i]))
            for i in coarse][::-1])[::-1]
        heating = np.interp(xs[::-1], picks[::-1], [
            _reversal_time(params, c, xs[i], t_c[i], HEATING, detect / abs(slope[i]))
            for i in coarse][::-1])[::-1]
        return cls(angles=tuple(angles),
                   power_heating=tuple(np.maximum(0.0, gain * (t_h - params.ambient_temperature))),
                   power_cooling=tuple(np.maximum(0.0, gain * (t_c - params.ambient_temperature))),
                   resistance=tuple(wire_resistance(c, x) for x in xs),
                   cooling_time=tuple(float(v) for v in cooling),
                   heating_time=tuple(float(v) for v in heating))

    @functools.cached_property
    def _tables(self):
        """The tables as Python floats with each segment's slope, built once: np.interp on one
        angle cost 1.4 us a call, three to five calls a control step, per joint. The look-ups
        below do np.interp's arithmetic (the segment's slope, then ``slope (x - x_j) + y_j``;
        a table's end value beyond it and at a knot its value; NaN for NaN), bit for bit."""
        xs = [float(a) for a in self.angles]
        if any(b <= a for a, b in zip(xs, xs[1:])):
            raise ParameterError('hold curve', 'angles', 'must rise strictly')

        def table(values):
            values = [float(v) for v in values]
            return (values, [(values[j + 1] - values[j]) / (xs[j + 1] - xs[j])
                             for j in range(len(xs) - 1)]) if values else None
        return xs, {name: table(getattr(self, name)) for name in (
            'power_heating', 'power_cooling', 'resistance', 'cooling_time', 'heating_time')}

    def _segment(self, angle):
        """Where ``angle`` (rad) falls: ``j >= 0`` inside segment j, ``~k`` exactly knot (or
        end) k, None for NaN."""
        xs = self._tables[0]
        if angle > xs[0]:
            if angle >= xs[-1]:
                return -len(xs)               # ~(n - 1): the last value
            j = bisect.bisect_right(xs, angle) - 1
            return ~j if xs[j] == angle else j
        return ~0 if angle <= xs[0] else None

    def _value(self, name, j, angle):
        values, slopes = self._tables[1][name]
        if j < 0:
            return values[~j]
        return slopes[j] * (angle - self._tables[0][j]) + values[j]

    def hold_power(self, angle):
        """Mid-gap hold power (W) at ``angle`` rad."""
        j = self._segment(angle)
        if j is None:
            return math.nan
        return 0.5 * (self._value('power_heating', j, angle)
                      + self._value('power_cooling', j, angle))

    def gap_margin(self, angle):
        """Half the hysteresis gap in hold power (W) at ``angle`` rad."""
        j = self._segment(angle)
        if j is None:
            return math.nan
        return 0.5 * (self._value('power_heating', j, angle)
                      - self._value('power_cooling', j, angle))

    def reversal_time(self, angle, branch):
        """Seconds to turn the angle back at ``angle`` rad, stopped on ``branch``.

        HEATING: the wire was heating, the heater goes off; COOLING: it was cooling, full heat.
        """
        name = 'cooling_time' if branch == HEATING else 'heating_time'
        if not getattr(self, name):
            return 0.0
        j = self._segment(angle)
        return math.nan if j is None else self._value(name, j, angle)

    def resistance_at(self, angle):
        """Wire resistance (ohm) at the static ``xi`` of ``angle`` rad."""
        j = self._segment(angle)
        return math.nan if j is None else self._value('resistance', j, angle)


@functools.lru_cache(maxsize=64)
def _hold_curve(cls, params, points, detect):
    return cls._build(params, points, detect)


def _reversal_time(params, constants, xi, temperature, branch, d_xi, dt=1e-3, horizon=20.0):
    """Time (s) for the phase fraction to move ``d_xi`` after a reversal at (T, xi).

    The wire stopped on the other branch at ``temperature``; the heater goes off (``branch``
    COOLING) or full on (HEATING). The thermal equation of `plant.py` with the latent heat of
    the new branch, integrated exactly over each step with P and c_eff frozen.
    """
    c = constants
    kinetics = PhaseKinetics(params, temperature, xi=xi, branch=branch)
    kinetics.reinitialise(temperature, xi, branch)
    v2 = params.supply_voltage ** 2 if branch == HEATING else 0.0
    t, x0 = temperature, xi
    for n in range(int(horizon / dt)):
        x = kinetics.fraction(t)
        if abs(x - x0) >= d_xi:
            return n * dt
        power = v2 / wire_resistance(c, x)
        target = params.ambient_temperature + power / c.conductance
        capacity = c.heat_capacity_sensible - c.latent_heat_capacity * kinetics.slope(t)
        t = target + (t - target) * math.exp(-c.conductance * dt / capacity)
    return horizon


@dataclass(frozen=True)
class SlidingDesign:
    """Controller constants derived from the LPV table; see `design_controller`."""

    control_period: float        # s
    peak_rate_gain: float        # rad/s per W, the stiffest snapshot (heating branch)
    peak_rate_gain_duty: float   # rad/s per unit duty at the model's supply voltage
    slowest_thermal_pole: float  # 1/s
    fastest_thermal_pole: float  # 1/s
    slowest_mechanical_pole: float  # 1/s (magnitude)
    peak_cooling_rate: float     # rad/s, passive, at the best snapshot
    rate_loop_gain: float        # Gamma, loop gain of the rate feedback on the peak snapshot
    gain: float                  # k, W per rad/s of sliding variable
    fast_root: float             # gamma, 1/s
    sliding_bandwidth: float     # alpha, 1/s, the surface's slope near the target
    reaching_bandwidth: float    # 1/s, the surface's slope beyond the knee
    knee: float                  # rad, error where the slope changes
    observer_bandwidth: float    # rad/s
    fast_observer_bandwidth: float  # rad/s, the estimate used at speed
    loop_delay: float            # s, ZOH + mechanics + observer
    stop_delay: float            # s, ZOH + mechanics + fast observer: where a stop lands
    dead_zone: float             # rad
    reversal_dead_zone: float    # rad
    pid_kp: float                # W/rad
    pid_ti: float                # s
    pid_td: float                # s
    reasons: tuple               # text, one line each

    def surface_slopes(self, latency=0.0):
        """``(alpha, reaching slope)`` in 1/s when the loop adds ``latency`` s of transport to
        the stop delay (the ROS graph, the serial link): step 6 of `design_controller`."""
        return surface_slopes(self.stop_delay + latency,
                              self.fast_root * self.rate_loop_gain / (1.0 + self.rate_loop_gain))

    @property
    def boundary_layer(self):
        """Boundary-layer width in rad/s for a switching amplitude of 1 W (Phi = K / k)."""
        return 1.0 / self.gain


def surface_slopes(stop_delay, fast_pole):
    """``(alpha, reaching slope)`` in 1/s for a stop delay in s (see `design_controller`)."""
    return min(0.25 / stop_delay, fast_pole), 1.0 / stop_delay


def potentiometer_count(pot):
    """One ADC count in rad."""
    return 1.0 / pot.nominal_counts_per_radian


def observer_noise(pot, bandwidth, period):
    """Standard deviations (rad, rad/s) of the alpha-beta observer's estimates.

    The measurement noise is the potentiometer's noise plus uniform quantisation (1/12 count^2).
    """
    p = math.exp(-bandwidth * period)
    l1, l2 = 1.0 - p * p, (1.0 - p) ** 2 / period
    f = np.array([[1.0, period], [0.0, 1.0]])
    a = (np.eye(2) - np.array([[l1], [l2]]) @ np.array([[1.0, 0.0]])) @ f
    lv = np.array([[l1], [l2]])
    eps2 = (pot.noise_counts ** 2 + 1.0 / 12.0) * potentiometer_count(pot) ** 2
    cov = np.zeros((2, 2))
    for _ in range(400):
        cov = a @ cov @ a.T + lv @ lv.T * eps2
    return math.sqrt(cov[0, 0]), math.sqrt(cov[1, 1])


def design_controller(params=None, control_rate_hz=200.0, pot=None, rate_loop_gain=1.0,
                      table=None):
    """Derive the sliding-mode and PID constants from the LPV table.

    Steps (the reasons are returned with the numbers):

    1. peak angle rate per watt ``b_max`` over the heating snapshots: the stiffest plant;
    2. rate-feedback gain ``k = Gamma / b_max`` (W per rad/s): on the peak snapshot the loop
       through the angle-rate estimate has gain Gamma (1 by default), which with the observer
       below keeps the sampled loop's pole well inside the unit circle;
    3. observer bandwidth: a quarter of the slowest mechanical pole (the estimate should see
       the quasi-static angle, not the rocker's transient) and at most half the sample rate;
    4. fast root ``gamma`` of the surface: the closed loop's fast pole on the peak snapshot,
       ``gamma Gamma / (1 + Gamma)``, is a quarter of the sample rate;
    5. stop delay: half a sample, the slowest mechanical pole and a fast observer at that pole
       (at most the Nyquist rate), which gives the rate at speed, where its noise is small
       beside the rate. Inside the transformation the wire stops as soon as the heating drops
       to the hold power, so this delay is all that carries a move on past the instant the
       law decides to stop;
    6. surface slopes: beyond the knee (three reversal dead zones) the reaching slope is
       ``1 / stop delay``, so a move at full heat is stopped where the delay lands it on the
       knee; inside it, ``alpha = 1/4 / stop delay`` (at most the fast pole), so a stop lands
       within a quarter of the remaining error, and from the knee's rate inside the reversal
       dead zone. A loop that adds transport (measured online, `SlidingModeController.
       observe_latency`) adds it to the stop delay: both slopes fall with it;
    7. dead zones: one ADC count (or three noise deviations of the estimate); reversal dead
       zone three counts plus three noise deviations: an overshoot below it is not worth a trip
       through the hysteresis gap;
    8. PID (baseline): SIMC rules for an integrating plant ``b_max / s`` with the loop delay,
       tight setting (closed-loop time constant = delay; a slower one, e.g. ``1 / alpha``, only
       lets the integral creep through the hysteresis gap and overshoot more), derivative
       ``Td`` (half a sample) on the measurement from the same observer.
    """
    params = params or PlantParameters()
    pot = pot or PotentiometerParameters()
    table = table if table is not None else lpv_table(params)
    period = 1.0 / control_rate_hz
    c = DerivedConstants.of(params)
    v2 = params.supply_voltage ** 2
    heating = [s for s in table if s.branch in ('heating', 'cooling')]
    peak = max(heating, key=lambda s: s.rate_gain)
    # rad/s per W: duty = P R / V^2
    b_max_power = peak.rate_gain * wire_resistance(c, peak.martensite_fraction) / v2
    mech = min(abs(p.real) for s in table for p in s.mechanical_poles)
    thermal = [s.thermal_pole for s in table]
    cooling = max(abs(s.cooling_rate) for s in heating)
    gain = rate_loop_gain / b_max_power
    closed = rate_loop_gain / (1.0 + rate_loop_gain)
    observer = min(mech / 4.0, 0.5 / period)
    fast_observer = max(observer, min(mech, math.pi / period))
    fast_root = 0.25 / (period * closed)
    delay = 0.5 * period + 1.0 / mech + 1.0 / observer
    stop_delay = 0.5 * period + 1.0 / mech + 1.0 / fast_observer
    alpha, reaching = surface_slopes(stop_delay, closed * fast_root)
    count = potentiometer_count(pot)
    noise_angle, noise_rate = observer_noise(pot, observer, period)
    dead_zone = max(count, 3.0 * noise_angle)
    reversal = 3.0 * count + 3.0 * noise_angle   # what the estimate's noise can fake
    knee = KNEE_DEAD_ZONES * reversal
    pid_kp = 1.0 / (b_max_power * 2.0 * delay)
    pid_ti = 4.0 * 2.0 * delay
    pid_td = 0.5 * period
    deg = math.degrees
    reasons = (
        f'peak angle rate per watt b_max = {b_max_power:.4g} rad/s/W '
        f'({deg(peak.rate_gain):.0f} deg/s per unit duty at {params.supply_voltage:g} V, '
        f'{peak.branch} branch, xi = {peak.martensite_fraction:g})',
        f'rate-feedback gain k = Gamma/b_max = {gain:.4g} W per rad/s (Gamma = '
        f'{rate_loop_gain:g}); boundary layer Phi = P_max/k = '
        f'{deg(v2 / c.resistance_martensite / gain):.0f} deg/s at full power',
        f'observer bandwidth {observer:.1f} rad/s = min(slowest mechanical pole '
        f'{mech:.0f} rad/s / 4, sample rate / 2); rate noise {deg(noise_rate):.2f} deg/s, '
        f'angle noise {deg(noise_angle):.3f} deg',
        f'fast root gamma = {fast_root:.1f} 1/s: fast closed-loop pole gamma*Gamma/(1+Gamma) '
        f'= {closed * fast_root:.1f} 1/s, a quarter of the sample rate',
        f'stop delay {stop_delay * 1e3:.1f} ms = half a sample + 1/mechanical pole + '
        f'1/fast observer ({fast_observer:.0f} rad/s, used above 10 noise sd of its rate)',
        f'reaching slope {reaching:.0f} 1/s = 1/stop delay beyond the knee '
        f'{deg(knee):.2f} deg ({KNEE_DEAD_ZONES:g} reversal dead zones): full heat until the '
        f'delay would carry the move onto the knee',
        f'sliding bandwidth alpha = {alpha:.2f} 1/s = min(1/4 / stop delay, fast pole): a stop '
        f'lands within a quarter of the remaining error; from the knee\'s rate '
        f'{deg(alpha * knee):.0f} deg/s the delay carries '
        f'{deg(alpha * knee * stop_delay):.2f} deg, inside the reversal dead zone; both '
        f'slopes for a loop without transport: the controller adds the latency the servo '
        f'reports (ServoState.command_latency) to the stop delay',
        f'alpha is {alpha / abs(max(thermal)):.0f}x the slowest thermal pole '
        f'{max(thermal):.3f} 1/s: inside the transformation the angle rate is set by the '
        f'heating power (fast) and hysteresis stops the motion when heating stops; the thermal '
        f'pole only limits passive cooling: at most {deg(cooling):.0f} deg/s, so errors above '
        f'{deg(cooling / alpha):.1f} deg close at full cooling (duty 0) before sliding',
        f'dead zone {deg(dead_zone):.3f} deg (one ADC count or 3 noise sd); reversal dead zone '
        f'(3 counts + 3 noise sd) '
        f'{deg(reversal):.3f} deg: smaller overshoots are not chased through the hysteresis gap',
        f'PID (SIMC, integrating plant b_max/s, delay {delay * 1e3:.1f} ms, tau_c = delay): '
        f'Kp = {pid_kp:.4g} W/rad, Ti = {pid_ti:.3f} s, Td = {pid_td:.4f} s',
    )
    return SlidingDesign(
        control_period=period, peak_rate_gain=b_max_power, peak_rate_gain_duty=peak.rate_gain,
        slowest_thermal_pole=max(thermal), fastest_thermal_pole=min(thermal),
        slowest_mechanical_pole=mech, peak_cooling_rate=cooling,
        rate_loop_gain=rate_loop_gain, gain=gain, fast_root=fast_root, sliding_bandwidth=alpha,
        reaching_bandwidth=reaching, knee=knee, observer_bandwidth=observer,
        fast_observer_bandwidth=fast_observer, loop_delay=delay, stop_delay=stop_delay,
        dead_zone=dead_zone,
        reversal_dead_zone=reversal, pid_kp=pid_kp, pid_ti=pid_ti, pid_td=pid_td,
        reasons=reasons)


@dataclass(frozen=True)
class SurfaceStability:
    """One sliding surface linearised on one snapshot, inside the boundary layer.

    ``poles``: closed-loop eigenvalues (1/s); ``slowest_pole``: the largest real part (< 0:
    asymptotically stable); ``lag_margin``: the largest first-order heating lag (s, a lag
    between the law's power and the wire's heat) that keeps every pole in the left half-plane
    (``LAG_MARGIN_MAX`` if it is larger than that; 0 if unstable without a lag).
    """

    order: int
    poles: tuple
    slowest_pole: float
    lag_margin: float


@dataclass(frozen=True)
class SurfaceComparison:
    """First- against second-order surface on one snapshot."""

    label: str
    first: SurfaceStability
    second: SurfaceStability


LAG_MARGIN_MAX = 2.0   # s: the search's ceiling, beyond every thermal time constant here


def surface_loop(a, b_power, cm, order, alpha, gain, fast_root, lag=0.0):
    """Closed-loop matrix of a snapshot ``(A, B per W, C)`` with the sliding law.

    Deviations about the hold, reference fixed: ``e = -y``, ``e' = -C A z`` (``C B = 0``,
    relative degree >= 2), ``sigma_1 = e' + alpha e``. Order 1, the surface ``sigma_1`` with
    the model's hold power as the equivalent control: ``P = k sigma_1``. Order 2 (the
    paper's, in integral form): ``P = v + k sigma_1``, ``v' = gamma k sigma_1``, so
    ``dP/dt = k (e'' + (alpha + gamma) e' + alpha gamma e)``. ``lag`` s > 0 puts a first-order
    lag between P and the plant (an extra state).
    """
    n = a.shape[0]
    sigma = -(cm @ a + alpha * cm)            # row: sigma_1 = sigma @ z
    states = n + (1 if order == 2 else 0) + (1 if lag > 0.0 else 0)
    m = np.zeros((states, states))
    m[:n, :n] = a
    # the law's power as a row over the loop state
    law = np.zeros(states)
    law[:n] = gain * sigma[0]
    if order == 2:
        law[n] = 1.0
        m[n, :n] = fast_root * gain * sigma[0]
    if lag > 0.0:
        j = states - 1
        m[j, :] += law / lag
        m[j, j] -= 1.0 / lag
        m[:n, j] += b_power[:, 0]
    else:
        m[:n, :] += b_power @ law.reshape(1, -1)
    return m


def _stability(a, b_power, cm, order, alpha, gain, fast_root):
    def slowest(lag):
        poles = np.linalg.eigvals(surface_loop(a, b_power, cm, order, alpha, gain, fast_root,
                                               lag))
        return poles, float(max(p.real for p in poles))

    poles, worst = slowest(0.0)
    tol = 1e-9
    if worst >= -tol:
        margin = 0.0
    elif slowest(LAG_MARGIN_MAX)[1] < -tol:
        margin = LAG_MARGIN_MAX
    else:
        lo, hi = 0.0, LAG_MARGIN_MAX
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            if slowest(mid)[1] < -tol:
                lo = mid
            else:
                hi = mid
        margin = lo
    return SurfaceStability(order=order, poles=tuple(sorted(poles, key=lambda z: -z.real)),
                            slowest_pole=worst, lag_margin=margin)


def surface_stability(params=None, design=None, alpha=None, table=None):
    """First- against second-order sliding surface on each LPV snapshot (the paper's future
    work): a list of `SurfaceComparison`, with the design's gains (``alpha`` overrides the
    design's sliding bandwidth, e.g. the controller's scheduled one).

    Only the snapshots where the angle sees the temperature (``dxi/dT != 0``): in the
    hysteresis gap the loop is open whatever the surface.
    """
    params = params or PlantParameters()
    table = table if table is not None else lpv_table(params)
    design = design or design_controller(params, table=table)
    alpha = design.sliding_bandwidth if alpha is None else alpha
    c = DerivedConstants.of(params)
    v2 = params.supply_voltage ** 2
    out = []
    for s in table:
        if s.xi_slope == 0.0 or v2 <= 0.0:
            continue
        a, b, cm = linearise(params, s.martensite_fraction, s.xi_slope, s.temperature,
                             min(1.0, max(0.0, s.hold_duty)), c)
        b_power = b * wire_resistance(c, s.martensite_fraction) / v2   # per W
        label = f'{s.branch} xi={s.martensite_fraction:g}'
        if s.branch == 'minor':
            label = f'minor slope {s.xi_slope:.3g}/K'
        out.append(SurfaceComparison(
            label=label,
            first=_stability(a, b_power, cm, 1, alpha, design.gain, design.fast_root),
            second=_stability(a, b_power, cm, 2, alpha, design.gain, design.fast_root)))
    return out
