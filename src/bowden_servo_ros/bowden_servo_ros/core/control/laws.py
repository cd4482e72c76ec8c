"""Position controllers for the servo: second-order sliding mode (the paper's) and a PID baseline.

Both sit behind one interface, free of ROS (times are float seconds)::

    cfg = ControllerConfig()                  # validated, frozen
    ctl = make_controller('smc', cfg)         # or 'pid'
    ctl.reset(position_rad, time_s)           # bumpless start from the measured position
    out = ctl.update(time_s, position_rad, reference_rad, supply_voltage_v)  # ControlOutput

Sign convention: ``error = reference - position`` (rad); heating turns the rocker towards +45
deg, so a positive error asks for heat. The laws compute a heating power P (W) and turn it into
duty through the measured supply voltage and the wire resistance the model gives at the
measured angle (``duty = P R / V^2``), clipped to ``[0, duty_max]``: heating only, cooling is
passive (duty 0).

Sliding mode (`SlidingModeController`). The LPV analysis (`lpv.py`) gives relative degree 3
from duty to angle, so the sliding surface is second order in the error::

    s = e'' + (alpha + gamma) e' + alpha gamma e = (d/dt + gamma)(d/dt + alpha) e

with ``alpha`` the sliding bandwidth (the closed loop's dominant pole) and ``gamma`` a fast
root; ``gamma = alpha`` is the paper's ``e'' + 2 alpha e' + alpha^2 e``. It is used in its
integral form, which needs only e' (a second derivative of a 12-bit potentiometer is noise)::

    sigma_1 = e' + alpha e,     P = v + K sat(sigma_1 / Phi),     v' = gamma K sat(sigma_1 / Phi)

so that ``dP/dt = (K / Phi) s`` inside the boundary layer ``Phi``: the power's rate follows the
second-order surface, and ``v`` (W) is the running estimate of the equivalent control (the hold
power), started from the model's hold power (bumpless) and clamped to ``[0, P_max]``
(anti-windup). Chattering is limited by the boundary layer: the law is continuous in it.
``K / Phi = Gamma / b_max`` comes from the LPV peak gain, so the loop is stable on the stiffest
snapshot; on softer ones the fast root slows and ``alpha`` stays.

The surface has a knee (`lpv.design_controller` gives the numbers): the error term is
``alpha e`` within ``knee`` (three reversal dead zones) of the target and rises with the
steeper reaching slope (1 / stop delay) beyond it. Inside the transformation the wire stops as
soon as the heating drops to the hold power, so only the stop delay (half a sample, the
mechanical pole, the fast observer) carries a move past the instant the law decides to stop:
the reaching slope keeps full heat until that delay would land the move on the knee, and
``alpha`` brings it in from there. On reaching the surface the equivalent control, wound up on
the approach, restarts from the model's hold power on the branch of the move, and is not
integrated past it while the stop lands (see `_reach`). The loop's transport adds to the stop
delay: `observe_latency` takes it as the servo measures it (ServoState.command_latency) and
both slopes are scheduled on a cautious estimate of it (`LatencyEstimate`). With a heating-lag
budget (``heating_lag_s``) the wire does not stop when the heating drops (the heat in the lag
still arrives), so the approach rate is also capped at ``knee (alpha + reaching)``, the rate
from which the stop delay, lag included, carries the move one knee.

Hysteresis-aware integration: the equivalent control is frozen inside a dead zone of about one
ADC count, and after a stop just past the reference (an overshoot below the reversal dead zone)
it is not driven the other way: correcting it would mean crossing the whole hysteresis gap and
coming back, a limit cycle of the size of the overshoot, for nothing.

Hysteresis compensation from the model (`HoldCurve`): (1) on passing the target, the
equivalent control is moved half the model's gap in hold power towards the other branch, so
the temperature settles inside the gap and the angle stops instead of creeping on; (2) ahead of
a turn of a moving reference (predicted from its rate and acceleration), the heater is reversed
(off before a top, full before a bottom) half the model's gap-crossing time early, centring
the plateau that the gap makes unavoidable on the turn (gated by ``reference_feedforward``).

Derivative estimates: an alpha-beta (constant-velocity) observer with both poles at the LPV
observer bandwidth (a quarter of the slowest mechanical pole), re-discretised for each actual
time step; its noise gains are computed from the potentiometer's count and noise. A second one
at the mechanical pole gives the estimate while its rate exceeds ten of its noise deviations:
at speed its noise is small beside the rate, and its lag sets where a stop lands. The reference
rate is a filtered difference of the reference, zeroed on jumps that no plant could follow (a
step command has no derivative kick). e'' is reported from a filtered difference of e' only.

Hold band (both laws, a shared piece of `_Controller`, `_hold`): a still reference held within
1.5 ADC counts (the error filtered at the motion bandwidth) with the angle at rest freezes the
heater power: through the hysteresis gap a constant power holds a constant temperature and, by
return-point memory, a constant angle, where the integrators would chase a sub-degree error
through the 26 K gap and back. The frozen power is the law's power through the heating-lag
budget (the heat arriving now) moved half the model's gap off the branch of the last move; a
creep of 1.5 counts away from the target at that power means the wire has reached a branch
(the tube still warming or cooling) and steps the power another half gap back; the law
re-engages from the frozen power (no kick) when the filtered error leaves 6 counts (0.5 deg)
or the reference moves. Its entry half-width is ``hold_band_rad``.

Transport lengthens the rate loop's delay as well as the stop delay: the fast root ``gamma``
is scheduled on the typical (median) latency (a quarter of the rate of one sample plus
the transport).

Gain scheduling (``gain_scheduling``, off by default; `GainSchedule`): the SMC runs a
`StateEstimator` on its own measurements (the angle, the duty it sent over the interval, the
supply) and takes the rate gain ``Gamma / b(xi, branch)`` from the LPV table at the estimated
xi and branch (linear in xi between the snapshots of that branch) instead of the peak
snapshot's ``Gamma / b_max``, for the next step. ``b`` is what varies most across the table
(ten times, from the middle of the transformation to its ends); the scheduled gain is never
below the fixed one and at most `SCHEDULE_MAX_RATIO` times it. Everything else (the slopes and
the lag budget, the approach-rate cap, the hold band, the clamps) is the fixed design's.
Measured (``bench_scheduling.py``, node design, truth plant): the moves of the issue live in xi
0.26-0.70, where ``b`` is within 25 % of its peak, so the schedule is in effect a gain 1.1-1.25
times the fixed one; it does not meet the 20 % goal on the sines (mean RMS of seeds 1-5:
0.05 Hz -3 %, 0.1 Hz -20 %, one seed +23 %; a fixed ``Gamma`` of 1.15 does as well: -6 % and
-18 %) and it spends the delay margin the peak-gain design keeps: with 60 s holds goals 17/18
against 18/18, settled 12/18 against 16/18, a 0.55 deg limit cycle on 'pot noise x3' (1.05 deg
on 'lag 30 ms + 2 periods + noise x3' with 20 s holds). Hence off.

PID (`PidController`): ISA form on the same observer, derivative on the measurement, static
bias (the model's hold power at the start, bumpless), with ``reference_feedforward`` the SMC's
reference feed-forward (``k r'`` and the turn anticipation, so the baseline is fair),
conditional integration (frozen while the output is saturated in the error's direction) with
the same hysteresis-aware dead zones as the sliding mode (without them it hunts through the gap
by several degrees), integral clamped to ``[0, P_max]``; gains by SIMC from the same LPV peak
gain and delay.
"""

from dataclasses import dataclass, field, fields
import bisect
import collections
import math

from bowden_servo_ros.core.errors import ParameterError
from bowden_servo_ros.core.model.estimator import EstimatorConfig, StateEstimator
from bowden_servo_ros.core.model.lpv import (
    DEFAULT_FRACTIONS, HoldCurve, KNEE_DEAD_ZONES, design_controller, lpv_table, observer_noise,
    potentiometer_count)
from bowden_servo_ros.core.model.plant import (
    COOLING, DerivedConstants, HEATING, PlantParameters, PotentiometerParameters,
    wire_resistance)

ALGORITHMS = ('smc', 'pid')
FAST_RATE_NOISE_SD = 10.0   # the fast observer's rate is used above this many noise sd
LATENCY_WINDOW_S = 5.0      # s: the loop latency is the largest one seen over this window
# Hold band (`_Controller._hold`), in ADC counts of the potentiometer:
HOLD_ENTER_COUNTS = 1.5   # enter: as close as the one-count flicker of a still angle allows
HOLD_LEAVE_COUNTS = 6.0   # leave: 0.5 deg, the steady-error goal of issue 11 part 4
HOLD_CREEP_COUNTS = 1.5   # creep: more than the one-count flicker a still angle shows
# Gain scheduling (`GainSchedule`): the scheduled rate gain is at most this many times the
# peak-snapshot one, so an estimate wrong by the whole table (the plant at its peak gain while
# the estimate says an end of the transformation) puts the rate loop at Gamma times this,
# inside the (0, 4] the sampled rate loop tolerates at the default Gamma of 1.
SCHEDULE_MAX_RATIO = 4.0


@dataclass(frozen=True)
class ControllerConfig:
    """Everything a controller needs; zero (or negative) design values mean 'from the LPV model'.

    Fields and units:

    * ``plant``: the model the LPV design linearises (`PlantParameters`);
    * ``potentiometer``: the feedback sensor, for its count size and noise;
    * ``control_rate_hz``: nominal update rate, Hz (the design's sample period);
    * ``duty_max``: heater duty ceiling, 0..1;
    * ``rate_loop_gain``: Gamma, loop gain of the rate feedback on the LPV peak snapshot;
    * ``sliding_bandwidth_rad_s``: alpha, 1/s, the surface's slope near the target (0: LPV);
    * ``reaching_bandwidth_rad_s``: the surface's slope beyond the knee, 1/s (0: LPV design);
    * ``fast_root_rad_s``: gamma, 1/s (0: LPV design);
    * ``observer_bandwidth_rad_s``: derivative observer's poles, rad/s (0: LPV design);
    * ``dead_zone_rad``: no integration inside it, rad (< 0: one ADC count or 3 noise sd);
    * ``reversal_dead_zone_rad``: overshoots below it are accepted, rad (< 0: 3 ADC counts);
    * ``reference_feedforward``: use the reference rate in e' and anticipate its turns (both
      laws: the PID adds ``k r'`` with the SMC's rate gain ``k`` and the same anticipation);
    * ``max_update_gap_s``: a longer gap between updates resets the controller, s;
    * ``assumed_latency_s``: the loop's transport latency until one is observed, s;
    * ``heating_lag_s``: a lag between duty and heat that the model does not have, budgeted
      for: added to the stop delay the surface's slopes are scheduled on (as the latency is), s;
    * ``surface_order``: 2, the paper's second-order surface (the equivalent control
      integrated); 1, the first-order surface ``e' + alpha e`` on the model's hold power
      (no integrator: the LPV comparison of `lpv.surface_stability`);
    * ``min_supply_voltage_v``: below it the heater cannot work: duty 0, integrators held, V;
    * ``hold_band_rad``: the hold band's entry half-width, rad (< 0: 1.5 ADC counts; 0: no
      hold band); it is left at 6 counts or twice that (see the module doc, "Hold band");
    * ``pid_kp_w_per_rad``, ``pid_ti_s``, ``pid_td_s``: PID gains (0: LPV/SIMC design);
    * ``gain_scheduling``: SMC only: the rate gain ``Gamma / b`` follows the operating point a
      `StateEstimator` on the loop's own measurements gives (`GainSchedule`), instead of the
      LPV peak snapshot's ``Gamma / b_max`` (see the module doc, "Gain scheduling").
    """

    plant: PlantParameters = field(default_factory=PlantParameters)
    potentiometer: PotentiometerParameters = field(default_factory=PotentiometerParameters)
    control_rate_hz: float = 200.0
    duty_max: float = 1.0
    rate_loop_gain: float = 1.0
    sliding_bandwidth_rad_s: float = 0.0
    reaching_bandwidth_rad_s: float = 0.0
    fast_root_rad_s: float = 0.0
    observer_bandwidth_rad_s: float = 0.0
    dead_zone_rad: float = -1.0
    reversal_dead_zone_rad: float = -1.0
    reference_feedforward: bool = True
    max_update_gap_s: float = 0.5
    assumed_latency_s: float = 0.005
    heating_lag_s: float = 0.0
    surface_order: int = 2
    min_supply_voltage_v: float = 1.0
    hold_band_rad: float = -1.0
    pid_kp_w_per_rad: float = 0.0
    pid_ti_s: float = 0.0
    pid_td_s: float = 0.0
    gain_scheduling: bool = False

    def __post_init__(self):
        if not isinstance(self.plant, PlantParameters):
            raise ParameterError('plant', self.plant, 'must be a PlantParameters')
        if not isinstance(self.potentiometer, PotentiometerParameters):
            raise ParameterError('potentiometer', self.potentiometer,
                                 'must be a PotentiometerParameters')
        for name in ('reference_feedforward', 'gain_scheduling'):
            if not isinstance(getattr(self, name), bool):
                raise ParameterError(name, getattr(self, name), 'must be a bool')
        for f in fields(self):
            value = getattr(self, f.name)
            if f.type in (float, 'float') and not (isinstance(value, (int, float))
                                                   and not isinstance(value, bool)
                                                   and math.isfinite(value)):
                raise ParameterError(f.name, value, 'must be a finite number')
        if not 1.0 <= self.control_rate_hz <= 10000.0:
            raise ParameterError('control_rate_hz', self.control_rate_hz,
                                 'must be in [1, 10000] Hz')
        if not 0.0 < self.duty_max <= 1.0:
            raise ParameterError('duty_max', self.duty_max, 'must be in (0, 1]')
        if not 0.0 < self.rate_loop_gain <= 4.0:
            raise ParameterError('rate_loop_gain', self.rate_loop_gain,
                                 'must be in (0, 4]: above it the sampled rate loop oscillates')
        nonnegative = ('sliding_bandwidth_rad_s', 'reaching_bandwidth_rad_s', 'fast_root_rad_s',
                       'observer_bandwidth_rad_s',
                       'pid_kp_w_per_rad', 'pid_ti_s', 'pid_td_s', 'min_supply_voltage_v')
        for name in nonnegative:
            if getattr(self, name) < 0.0:
                raise ParameterError(name, getattr(self, name), 'must be >= 0 (0: from the model)')
        nyquist = math.pi * self.control_rate_hz
        if self.observer_bandwidth_rad_s > nyquist:
            raise ParameterError('observer_bandwidth_rad_s', self.observer_bandwidth_rad_s,
                                 f'must not exceed the Nyquist rate {nyquist:.0f} rad/s')
        if self.sliding_bandwidth_rad_s and self.fast_root_rad_s and \
                self.fast_root_rad_s < self.sliding_bandwidth_rad_s:
            raise ParameterError('fast_root_rad_s', self.fast_root_rad_s,
                                 'must be >= sliding_bandwidth_rad_s')
        if self.sliding_bandwidth_rad_s and self.reaching_bandwidth_rad_s and \
                self.reaching_bandwidth_rad_s < self.sliding_bandwidth_rad_s:
            raise ParameterError('reaching_bandwidth_rad_s', self.reaching_bandwidth_rad_s,
                                 'must be >= sliding_bandwidth_rad_s')
        if self.surface_order not in (1, 2) or isinstance(self.surface_order, bool):
            raise ParameterError('surface_order', self.surface_order, 'must be 1 or 2')
        if not 0.0 <= self.heating_lag_s <= 1.0:
            raise ParameterError('heating_lag_s', self.heating_lag_s, 'must be in [0, 1] s')
        if not 0.0 <= self.assumed_latency_s <= 1.0:
            raise ParameterError('assumed_latency_s', self.assumed_latency_s,
                                 'must be in [0, 1] s')
        if not 0.0 < self.max_update_gap_s <= 10.0:
            raise ParameterError('max_update_gap_s', self.max_update_gap_s,
                                 'must be in (0, 10] s')
        if not self.hold_band_rad <= 0.1:
            raise ParameterError('hold_band_rad', self.hold_band_rad,
                                 'must be <= 0.1 rad (< 0: from the model, 0: no hold band)')
        if 0.0 <= self.reversal_dead_zone_rad < self.dead_zone_rad:
            raise ParameterError('reversal_dead_zone_rad', self.reversal_dead_zone_rad,
                                 'must be >= dead_zone_rad')


@dataclass(frozen=True)
class ControlOutput:
    """One controller update: angles in rad, rates in rad/s, rad/s^2; duty 0..duty_max."""

    duty: float
    reference: float
    position: float            # the estimate the law used (observer output), rad
    error: float               # reference - position, rad
    error_rate: float          # rad/s
    error_acceleration: float  # rad/s^2, reported only
    sliding_variable: float    # rad/s: e' + alpha e + (v - hold) / k (SMC); PID: e' + e / Ti
    saturated: bool            # duty at 0 or duty_max while the law wanted more (or no supply)

    def __init__(self, duty, reference, position, error, error_rate, error_acceleration,
                 sliding_variable, saturated):
        # Frozen, set at once: the generated __init__'s eight object.__setattr__ calls took
        # 2 us, one a step and joint.
        self.__dict__.update(duty=duty, reference=reference, position=position, error=error,
                             error_rate=error_rate, error_acceleration=error_acceleration,
                             sliding_variable=sliding_variable, saturated=saturated)


class RateObserver:
    """Alpha-beta observer of angle and angle rate; both poles at ``bandwidth`` rad/s.

    Discretised anew for each step ``dt`` (``l1 = 1 - p^2``, ``l2 = (1 - p)^2 / dt`` with
    ``p = exp(-bandwidth dt)``), so jitter in the update times is handled.
    """

    __slots__ = ('bandwidth', 'angle', 'rate')

    def __init__(self, bandwidth):
        self.bandwidth = bandwidth
        self.angle = 0.0
        self.rate = 0.0

    def reset(self, angle):
        self.angle = angle
        self.rate = 0.0

    def update(self, measured, dt):
        """Fold in one measurement (rad) taken ``dt`` s after the previous one."""
        p = math.exp(-self.bandwidth * dt)
        predicted = self.angle + dt * self.rate
        innovation = measured - predicted
        self.angle = predicted + (1.0 - p * p) * innovation
        self.rate += (1.0 - p) ** 2 / dt * innovation


class LatencyEstimate:
    """The loop's transport latency (s), read cautiously: the largest sample of the last
    ``window_s`` s, so one late command makes the next stops careful for a while.

    ``prior`` until the first sample. A window, not a decay: once the late samples have left it
    the estimate is exactly what the loop shows now, so a lockstep run (latency 0) does not
    depend on how its start-up went. Time going backwards (a bag in a loop) starts afresh.

    ``typical``: the median of the samples of the same window (``prior`` before the first).
    The stops must expect the worst delay of the last seconds, a linear loop only the delay it
    mostly has: on a loaded machine the graph's transport is 0 ms at the median and spikes to
    35-365 ms now and then (servo_demo bags), and a rate loop tuned on the spikes (their
    maximum, or even their mean) is several times slower than it need be. A window median, so
    it too forgets the start-up exactly; a constant transport is its own median.
    """

    __slots__ = ('prior', 'window_s', '_samples', '_all', '_sorted', 'typical')

    def __init__(self, prior, window_s=LATENCY_WINDOW_S):
        self.prior = float(prior)
        self.window_s = window_s
        self._samples = collections.deque()   # (time s, latency s), latencies decreasing
        self._all = collections.deque()       # (time s, latency s), every sample of the window
        self._sorted = []                     # their latencies, sorted (for the median)
        self.typical = self.prior

    @property
    def value(self):
        return self._samples[0][1] if self._samples else self.prior

    def add(self, latency_s, time_s):
        """Fold in one sample (s) observed at ``time_s``; NaN or negative is ignored."""
        if not (math.isfinite(latency_s) and latency_s >= 0.0):
            return self.value
        samples = self._samples
        if samples and time_s < samples[-1][0]:
            samples.clear()
            self._all.clear()
            self._sorted.clear()
        while samples and samples[-1][1] <= latency_s:
            samples.pop()
        samples.append((float(time_s), float(latency_s)))
        while samples[0][0] < time_s - self.window_s:
            samples.popleft()
        every, ordered = self._all, self._sorted
        every.append((float(time_s), float(latency_s)))
        bisect.insort(ordered, float(latency_s))
        while every[0][0] < time_s - self.window_s:
            del ordered[bisect.bisect_left(ordered, every.popleft()[1])]
        n = len(ordered)
        self.typical = ordered[n // 2] if n % 2 else 0.5 * (ordered[n // 2 - 1] + ordered[n // 2])
        return self.value


class GainSchedule:
    """The SMC's rate gain (W per rad/s) at an operating point, from the LPV snapshot table.

    The input gain ``b(xi, branch)`` (angle rate per heating watt, rad/s/W) is what varies most
    across the table: ten times from the middle of the transformation (the peak ``b_max`` the
    fixed design takes) to its ends. ``gain(xi, branch) = Gamma / b`` with ``b`` interpolated
    linearly in xi between the snapshots of that branch of the major loop (held at the end
    snapshots beyond them), and ``b`` not below ``b_max / max_ratio``: the scheduled gain lies
    in ``[Gamma / b_max, max_ratio Gamma / b_max]``, never below the fixed design's.
    """

    __slots__ = ('rate_loop_gain', 'peak', 'floor', '_xi', '_b')

    def __init__(self, params, rate_loop_gain=1.0, table=None, max_ratio=None):
        max_ratio = SCHEDULE_MAX_RATIO if max_ratio is None else max_ratio
        if not max_ratio >= 1.0:
            raise ParameterError('max_ratio', max_ratio, 'must be >= 1')
        table = table if table is not None else lpv_table(params)
        c = DerivedConstants.of(params)
        v2 = params.supply_voltage ** 2
        self.rate_loop_gain = rate_loop_gain
        self._xi, self._b = {}, {}
        for branch, name in ((HEATING, 'heating'), (COOLING, 'cooling')):
            rows = sorted((s for s in table if s.branch == name),
                          key=lambda s: s.martensite_fraction)
            if len(rows) < 2:
                raise ParameterError('table', name, 'needs two snapshots per branch')
            self._xi[branch] = [s.martensite_fraction for s in rows]
            # rad/s per W: duty = P R / V^2 (independent of the supply)
            self._b[branch] = [s.rate_gain * wire_resistance(c, s.martensite_fraction) / v2
                               for s in rows]
        self.peak = max(max(b) for b in self._b.values())
        self.floor = self.peak / max_ratio

    def input_gain(self, xi, branch):
        """``b`` (rad/s per W) at phase fraction ``xi`` on ``branch`` (HEATING or COOLING),
        interpolated, before the floor."""
        xs, bs = self._xi[HEATING if branch == HEATING else COOLING], \
            self._b[HEATING if branch == HEATING else COOLING]
        if not xi > xs[0]:
            return bs[0]
        if xi >= xs[-1]:
            return bs[-1]
        i = bisect.bisect_right(xs, xi)
        w = (xi - xs[i - 1]) / (xs[i] - xs[i - 1])
        return bs[i - 1] + w * (bs[i] - bs[i - 1])

    def gain(self, xi, branch):
        """The rate gain ``Gamma / max(b, floor)`` in W per rad/s."""
        return self.rate_loop_gain / max(self.input_gain(xi, branch), self.floor)


class _Controller:
    """Time handling, estimates and the power-to-duty map shared by both laws."""

    name = ''

    def __init__(self, config):
        self.config = config
        self.design = design_controller(config.plant, config.control_rate_hz,
                                        config.potentiometer, config.rate_loop_gain)
        d, c = self.design, config
        self.observer_bandwidth = c.observer_bandwidth_rad_s or d.observer_bandwidth
        self.dead_zone = c.dead_zone_rad if c.dead_zone_rad >= 0.0 else d.dead_zone
        self.reversal_dead_zone = (c.reversal_dead_zone_rad if c.reversal_dead_zone_rad >= 0.0
                                   else max(d.reversal_dead_zone, self.dead_zone))
        noise_angle, noise_rate = observer_noise(c.potentiometer, self.observer_bandwidth,
                                                 d.control_period)
        # Motion is judged on the rate filtered at the sliding bandwidth: 3 sd of its noise.
        self.motion_bandwidth = c.sliding_bandwidth_rad_s or d.sliding_bandwidth
        self.moving_rate = 3.0 * noise_rate * math.sqrt(self.motion_bandwidth
                                                        / self.observer_bandwidth)
        self.hold = HoldCurve.of(c.plant)
        self._held = (math.nan, math.nan)   # the last (angle, mid-gap power)
        # A reference moving faster than the plant can is a jump: no derivative from it.
        peak = max(d.peak_rate_gain_duty, 1e-9)
        self.jump_rate = 2.0 * peak
        self.observer = RateObserver(self.observer_bandwidth)
        # At speed the rate comes from a fast observer: its noise is small beside the rate
        # there, and its short lag is what lets a stop land where the law decided it.
        self.fast_observer = RateObserver(max(d.fast_observer_bandwidth,
                                              self.observer_bandwidth))
        _, fast_noise = observer_noise(c.potentiometer, self.fast_observer.bandwidth,
                                       d.control_period)
        self.fast_rate = FAST_RATE_NOISE_SD * fast_noise
        self.latency = LatencyEstimate(c.assumed_latency_s)
        # Hold band (see `_hold`): enter, leave and creep thresholds, rad.
        count = potentiometer_count(c.potentiometer)
        self.hold_enter = (c.hold_band_rad if c.hold_band_rad >= 0.0
                           else HOLD_ENTER_COUNTS * count)
        self.hold_leave = max(HOLD_LEAVE_COUNTS * count, 2.0 * self.hold_enter)
        self.hold_creep = HOLD_CREEP_COUNTS * count
        self.hold_power_lag = max(c.heating_lag_s, d.control_period)
        self._time = None
        self._last = None
        self._good_position = None   # rad: the measurement of the last step that ended sound
        self.law_resets = 0          # steps whose state came out non-finite (see `update`)

    # -- interface ---------------------------------------------------------------------------

    def reset(self, position_rad, time_s):
        """Start afresh from the measured position: no jump in duty, no derivative kick."""
        position = float(position_rad)
        self.observer.reset(position)
        self.fast_observer.reset(position)
        self._time = float(time_s)
        self._reference = None
        self._reference_rate = 0.0
        self._reference_acceleration = 0.0
        self._error_rate = 0.0
        self._error_acceleration = 0.0
        self._direction = 0
        self._slow_rate = 0.0
        self._reversing = 0      # +1 heating ahead of a bottom, -1 cut ahead of a top
        self._last = None
        self._band_error = None  # rad: the error filtered at the motion bandwidth
        self._holding = False
        self._hold_power = 0.0   # W, while holding
        self._hold_anchor = 0.0  # rad: the filtered angle the hold has last been centred at
        self._hold_reference = None
        self._lagged_power = None  # W: the law's power through the heating-lag budget
        self._reset_law(position)

    def observe_latency(self, latency_s, time_s):
        """Take the loop's transport latency (s) as the servo measured it (ServoState)."""
        before, typical = self.latency.value, self.latency.typical
        period = self.design.control_period
        # The median moves by a little at a time: reschedule on a change of 1 % of the delay.
        if self.latency.add(latency_s, time_s) != before or \
                abs(self.latency.typical - typical) > 0.01 * (period + typical):
            self._latency_changed()

    def _latency_changed(self):
        """The PID's SIMC tuning carries its own delay margin: nothing to reschedule."""

    def update(self, time_s, position_rad, reference_rad, supply_voltage_v):
        """One control step; returns a `ControlOutput`. A backwards time resets first.

        Should any internal state come out non-finite (an absurd but finite input overflows
        the observers), the step sends duty 0, counts itself in ``law_resets`` and the law
        restarts from the last measurement that ended a step sound: a NaN never outlives the
        step that made it.
        """
        position, reference, t = float(position_rad), float(reference_rad), float(time_s)
        if not (math.isfinite(position) and math.isfinite(reference) and math.isfinite(t)):
            return self._off(reference, position)
        out = self._step(t, position, reference, supply_voltage_v)
        if self._sound(out):
            self._good_position = position
            return out
        self.law_resets += 1
        if self._good_position is None:
            self._time = None     # nothing sound yet: the next step starts from its measurement
        else:
            self.reset(self._good_position, t)
        self._last = None
        return self._off(reference, self._good_position
                         if self._good_position is not None else math.nan)

    def _sound(self, out):
        """Whether the output and the state after a step are finite."""
        values = (out.duty, out.error, out.error_rate, out.error_acceleration,
                  out.sliding_variable, self.observer.angle, self.observer.rate,
                  self.fast_observer.angle, self.fast_observer.rate, self._slow_rate,
                  self._error_rate, self._error_acceleration, self._reference_rate,
                  self._reference_acceleration, self._band_error or 0.0,
                  self._lagged_power or 0.0, self._hold_power) + self._law_state()
        return all(map(math.isfinite, values))

    def _law_state(self):
        raise NotImplementedError

    def _step(self, t, position, reference, supply_voltage_v):
        """One step of finite floats ``t`` (s), ``position`` and ``reference`` (rad) (`update`
        checked them)."""
        config = self.config
        if self._time is None or t < self._time or t - self._time > config.max_update_gap_s:
            self.reset(position, t)
        dt = t - self._time
        observer, fast = self.observer, self.fast_observer
        if dt <= 0.0:
            if self._last is not None:
                return self._last
            dt = 0.0
        else:
            observer.update(position, dt)
            fast.update(position, dt)
        self._time = t
        reference_rate = self._track_reference(reference, dt)
        if abs(fast.rate) > self.fast_rate:
            angle, rate = fast.angle, fast.rate
        else:
            angle, rate = observer.angle, observer.rate
        slow_rate = self._slow_rate
        if dt > 0.0:
            slow_rate += (1.0 - math.exp(-self.motion_bandwidth * dt)) * (rate - slow_rate)
            self._slow_rate = slow_rate
        if slow_rate > self.moving_rate:
            self._direction = 1
        elif slow_rate < -self.moving_rate:
            self._direction = -1
        error = reference - angle
        error_rate = (reference_rate if config.reference_feedforward else 0.0) - rate
        if dt > 0.0:
            k = 1.0 - math.exp(-0.5 * self.observer_bandwidth * dt)
            self._error_acceleration += k * ((error_rate - self._error_rate) / dt
                                             - self._error_acceleration)
        self._error_rate = error_rate
        voltage = float(supply_voltage_v)
        resistance = self.hold.resistance_at(angle)
        powered = math.isfinite(voltage) and voltage >= config.min_supply_voltage_v
        p_max = config.duty_max * voltage * voltage / resistance if powered else 0.0
        held = self._hold(error, reference, dt, powered, p_max) if self.hold_enter > 0.0 \
            else None
        if held is None:
            power, sliding, saturated = self._law(error, error_rate, rate, reference, p_max, dt,
                                                  powered)
        else:
            power, sliding, saturated = held, self._held_sliding(
                error, error_rate, rate, reference, held), False
        if powered:
            lagged = self._lagged_power
            if lagged is None:
                self._lagged_power = power
            elif dt > 0.0:
                self._lagged_power = lagged + (1.0 - math.exp(-dt / self.hold_power_lag)) * (
                    power - lagged)
        duty = power * resistance / (voltage * voltage) if powered else 0.0
        duty = min(config.duty_max, max(0.0, duty))
        self._last = out = ControlOutput(
            duty, reference, angle, error, error_rate, self._error_acceleration, sliding,
            bool(saturated or not powered))
        return out

    # -- shared pieces -----------------------------------------------------------------------

    def _mid_gap_power(self, angle):
        """`HoldCurve.hold_power` (W) at ``angle`` rad, the last one kept: each step asks at the
        reference, mostly the one before (0.5 -> 0.06 us)."""
        held_angle, power = self._held
        if angle != held_angle:
            power = self.hold.hold_power(angle)
            self._held = (angle, power)
        return power

    def _off(self, reference, position):
        return ControlOutput(duty=0.0, reference=reference, position=position, error=math.nan,
                             error_rate=math.nan, error_acceleration=math.nan,
                             sliding_variable=math.nan, saturated=True)

    def _track_reference(self, reference, dt):
        """Filtered reference rate (rad/s); zero after a jump."""
        previous = self._reference
        self._reference = reference
        if previous is None or dt <= 0.0:
            return self._reference_rate
        raw = (reference - previous) / dt
        if abs(raw) > self.jump_rate:
            self._reference_rate = 0.0
            self._reference_acceleration = 0.0
        else:
            k = 1.0 - math.exp(-self.observer_bandwidth * dt)
            rate = self._reference_rate + k * (raw - self._reference_rate)
            self._reference_acceleration += k * ((rate - self._reference_rate) / dt
                                                 - self._reference_acceleration)
            self._reference_rate = rate
        return self._reference_rate

    def _integrate(self, error, rate):
        """Whether the equivalent-control estimate may move (dead zones, see module doc)."""
        if abs(self._slow_rate) >= self.moving_rate:
            return True   # moving: the estimate must follow (that is what brakes)
        if abs(error) < self.dead_zone:
            return False
        reversing = self._direction != 0 and (error > 0.0) != (self._direction > 0)
        return not (reversing and abs(error) < self.reversal_dead_zone)

    def _anticipate(self, error, angle):
        """Reverse the heater ahead of a turn of the reference (+1 heat, -1 off, 0 no).

        At a turn of a moving reference the wire must cross the hysteresis gap before the
        angle follows: the model gives that time (`HoldCurve.reversal_time`, passive cooling
        at a top, full heat at a bottom). The reference's rate and acceleration predict when it
        turns, ``t = -r' / r''``; reversing half the crossing time before the turn centres the
        unavoidable plateau on it, which halves the error it costs. The reversal lasts until
        the reference has come round past the angle or the angle has started to follow.
        """
        r1, r2 = self._reference_rate, self._reference_acceleration
        if self._reversing:
            if error * self._reversing > 0.0 or \
                    self._slow_rate * self._reversing > self.moving_rate:
                self._reversing = 0
            return self._reversing
        if abs(r1) <= self.moving_rate or r1 * r2 >= 0.0:
            return 0
        branch = HEATING if r1 > 0.0 else COOLING
        if -r1 / r2 <= 0.5 * self.hold.reversal_time(angle, branch) and \
                error * r1 < self.reversal_dead_zone * abs(r1):
            self._reversing = -1 if r1 > 0.0 else 1
        return self._reversing

    def _hold(self, error, reference, dt, powered, p_max):
        """The hold band: the power (W) to hold the angle with, or None for the law to run.

        Through the hysteresis gap a constant heater power gives a constant temperature and,
        by return-point memory, a constant angle; the laws' integrators instead chase every
        error past the dead zone through the gap and back (holds hunting 0.4-0.9 deg on the
        truth plant). So, like an RC servo's dead band: once the error, filtered at the motion
        bandwidth (the filter that judges rest; it also averages the potentiometer's noise),
        is within ``hold_enter`` (1.5 counts) of a still reference with the angle at rest, the
        power is frozen and nothing is integrated. The frozen power is the law's power through
        the heating-lag budget (the heat arriving now, what the wire's temperature answers
        to), moved half the model's gap off the branch of the last move (the wire stopped on
        it; the step `SlidingModeController._centre` takes), so the temperature sits inside
        the gap with that margin either way. It is learned, not the model's hold power: an
        ambient or heat transfer the model does not know shifts it alike.

        What makes a frozen power drift is a wire not at its equilibrium: the tube (the slow
        thermal node) still warming or cooling, heat still in a lag. The wire then reaches a
        branch and the angle creeps. A creep of ``hold_creep`` (1.5 counts) away from the
        target (or past it) is answered by one more step of half the model's gap back into
        the gap, not by the law: correcting the angle would cross the gap and come back. A
        creep towards the target is let run. The law re-engages from the frozen power (its
        integrator's state: no kick) when the filtered error leaves ``hold_leave`` (6 counts,
        0.5 deg), the reference moves by more than the dead zone or the supply fails.
        """
        if self._band_error is None or dt <= 0.0:
            self._band_error = error if self._band_error is None else self._band_error
        else:
            self._band_error += (1.0 - math.exp(-self.motion_bandwidth * dt)) * (
                error - self._band_error)
        static = abs(self._reference_rate) <= self.moving_rate
        if self._holding:
            angle = reference - self._band_error
            if (not powered or not static or self._reversing
                    or abs(reference - self._hold_reference) > self.dead_zone
                    or abs(self._band_error) > self.hold_leave):
                self._holding = False
                self._band_error = error
                self._resume_law(min(p_max, self._hold_power))
                return None
            creep = angle - self._hold_anchor
            if abs(creep) > self.hold_creep:
                if creep * (angle - reference) > 0.0:
                    # At a constant power the angle moves only on a branch: back into the gap.
                    self._hold_power = max(0.0, self._hold_power - math.copysign(
                        self.hold.gap_margin(angle), creep))
                self._hold_anchor = angle
            return min(p_max, self._hold_power)
        if (powered and static and not self._reversing and self._lagged_power is not None
                and abs(self._band_error) < self.hold_enter
                and abs(self._slow_rate) < self.moving_rate):
            self._holding = True
            self._hold_reference = reference
            self._hold_anchor = reference - self._band_error
            # The wire stopped on the branch of the last move: half the model's gap into it.
            self._hold_power = max(0.0, self._lagged_power - self._direction
                                   * self.hold.gap_margin(self._hold_anchor))
            return min(p_max, self._hold_power)
        return None

    @property
    def holding(self):
        """Whether the hold band has frozen the power (see `_hold`)."""
        return self._holding

    def _held_sliding(self, error, error_rate, rate, reference, power):
        raise NotImplementedError

    def _resume_law(self, power):
        raise NotImplementedError

    def _reset_law(self, position):
        raise NotImplementedError

    def _law(self, error, error_rate, rate, reference, p_max, dt, powered):
        raise NotImplementedError


class SlidingModeController(_Controller):
    """Second-order sliding surface in integral form, boundary layer, equivalent control."""

    name = 'smc'

    def __init__(self, config):
        super().__init__(config)
        d = self.design
        self.knee = KNEE_DEAD_ZONES * self.reversal_dead_zone
        self.gain = d.gain   # K / Phi, W per rad/s
        self.schedule = self.estimator = None
        if config.gain_scheduling:
            self.schedule = GainSchedule(config.plant, config.rate_loop_gain)
            self.estimator = StateEstimator(EstimatorConfig(plant=config.plant,
                                                            potentiometer=config.potentiometer))
        self.estimate = None       # the estimator's last `Estimate` (scheduling only)
        self._applied_duty = 0.0   # the duty this law sent last: what heated since
        self._latency_changed()

    def reset(self, position_rad, time_s):
        super().reset(position_rad, time_s)
        self.gain = self.design.gain
        if self.estimator is not None:
            self.estimator.reset()
            self.estimate = None
        self._applied_duty = 0.0

    def _step(self, time_s, position_rad, reference_rad, supply_voltage_v):
        out = super()._step(time_s, position_rad, reference_rad, supply_voltage_v)
        if self.estimator is not None:
            self._schedule(time_s, position_rad, supply_voltage_v)
        self._applied_duty = out.duty if math.isfinite(out.duty) else 0.0
        return out

    def _schedule(self, time_s, position, supply_voltage_v):
        """Gain scheduling: the estimator on this loop's own measurement and the duty it sent
        over the interval that ends here, then the rate gain at the estimated xi and branch
        (`GainSchedule`) for the next step (the estimate moves at the thermal pace, seconds:
        one sample late costs nothing). A reset of the law (in `_step`) reset the estimate."""
        t, angle, volt = float(time_s), float(position), float(supply_voltage_v)
        last = self.estimate.time if self.estimate is not None else None
        if not (math.isfinite(t) and math.isfinite(angle)) or (last is not None and t == last):
            return   # a repeated sample (`_step` repeats its output): nothing new to fold in
        self.estimate = self.estimator.update(t, angle, self._applied_duty,
                                              volt if math.isfinite(volt) else 0.0)
        gain = self.schedule.gain(self.estimate.martensite_fraction, self.estimate.branch)
        # A non-finite estimate must not reach the law: the fixed design's gain then.
        self.gain = gain if math.isfinite(gain) else self.design.gain

    def _latency_changed(self):
        """The surface's slopes for the stop delay plus the latency (unless configured)."""
        alpha, reaching = self.design.surface_slopes(self.latency.value
                                                     + self.config.heating_lag_s)
        self.alpha = self.config.sliding_bandwidth_rad_s or alpha
        self.reaching = max(self.config.reaching_bandwidth_rad_s or reaching, self.alpha)
        # With a heating-lag budget the wire does not stop when the heating drops: the heat
        # in the lag, (P - P_hold) lag, still arrives. The reaching slope cannot bound it, so
        # the approach rate is capped where the stop delay (lag included) carries the move
        # one knee: alpha knee + reaching knee (rad/s). No budget: no cap (the lumped design).
        self.approach_rate = (self.knee * (self.alpha + self.reaching)
                              if self.config.heating_lag_s > 0.0 else math.inf)
        # The fast root puts the rate loop's fast pole at a quarter of the rate of its delay,
        # one sample (`lpv.design_controller`, step 4); transport lengthens that delay, so the
        # root falls with it (with 4 periods of transport the unscheduled loop overshoots a
        # 15 deg step by 4 deg on the truth plant). On the typical latency, not the window's
        # largest (see `LatencyEstimate`): a loop's margin is for the delay it mostly has.
        period = self.design.control_period
        fast_root = self.design.fast_root * period / (period + self.latency.typical)
        self.gamma = max(self.config.fast_root_rad_s or fast_root, self.alpha)

    def describe(self):
        return (f'alpha {self.alpha:.3g} 1/s, reaching {self.reaching:.3g} 1/s beyond '
                f'{math.degrees(self.knee):.2g} deg, gamma {self.gamma:.3g} 1/s, rate gain '
                f'{self.gain:.3g} W s/rad, observer {self.observer_bandwidth:.3g} rad/s')

    def _law_state(self):
        return (self._equivalent,)

    def _held_sliding(self, error, error_rate, rate, reference, power):
        # As `_law` reports it, with the frozen power as the equivalent control.
        return (error_rate + self._shaped_error(error)
                + (power - self._mid_gap_power(reference)) / self.gain)

    def _resume_law(self, power):
        self._equivalent = power
        self._approach = 0
        self._reached = True
        self._landing = None

    def _reset_law(self, position):
        self._equivalent = self._mid_gap_power(position)
        self._approach = 0       # sign of the move under way (0: holding, centred)
        self._reached = True     # the move under way has reached the sliding surface
        self._landing = None     # W: the bound on the equivalent control while a stop lands

    def _centre(self, error, angle):
        """Move the equivalent control into the middle of the hysteresis gap on arrival.

        Stopped on a branch, the wire holds only at exactly that branch's hold power: the
        estimate ``v`` is never exact, so the angle creeps on by tenths of a degree (past the
        target, the reversal dead zone then accepts it). Half the model's gap in hold power
        away from the branch the move came on, the temperature settles between the branches
        and the hysteresis holds the angle with that margin on both sides. Only past the
        target (by more than the dead zone): short of it the move must go on. The step is taken
        from the learned ``v``, not from the model's hold power, so an ambient or heat
        transfer the model does not know shifts both alike.
        """
        if abs(error) > self.reversal_dead_zone:
            approach = 1 if error > 0.0 else -1
            # A reach lands within a reversal dead zone of the knee: farther out (or the other
            # way) the law is reaching again, a new move.
            if approach != self._approach or abs(error) > self.knee + self.reversal_dead_zone:
                self._reached = False
            self._approach = approach
        elif self._approach and error * self._approach < -self.dead_zone:
            self._equivalent -= self._approach * self.hold.gap_margin(angle)
            self._approach = 0

    def _shaped_error(self, error):
        """The surface's error term (rad/s): ``alpha e`` inside the knee, the reaching slope
        beyond it (continuous at the knee)."""
        size = abs(error)
        if size <= self.knee:
            return self.alpha * error
        return math.copysign(min(self.approach_rate, self.alpha * self.knee
                                 + self.reaching * (size - self.knee)), error)

    def _reach(self, sigma_1, angle):
        """On reaching the surface, start the equivalent control from the model's hold.

        During the approach the estimate ``v`` has wound up to full heat (or down to none);
        integrating it back on the surface takes longer than the stop itself, and the wire,
        which stops as soon as the heating drops to the hold power, would be braked to a halt
        short of the target. So at the crossing ``v`` is set to the model's hold power on the
        branch the move is on, and while the stop lands (the angle still moving that way) it is
        not integrated past that value: the estimate's lag after the sudden stop must not turn
        the heater off (or full on).
        """
        if self._approach and not self._reached and sigma_1 * self._approach < 0.0:
            self._reached = True
            self._equivalent = self._mid_gap_power(angle) + \
                self._approach * self.hold.gap_margin(angle)
            self._landing = self._equivalent

    def _bound_landing(self):
        """Keep the equivalent control at the reach value or towards the move, until the
        angle stops moving that way (see `_reach`)."""
        if self._landing is None:
            return
        if self._slow_rate * self._approach < self.moving_rate:
            self._landing = None
        elif self._approach > 0:
            self._equivalent = max(self._equivalent, self._landing)
        else:
            self._equivalent = min(self._equivalent, self._landing)

    def _law(self, error, error_rate, rate, reference, p_max, dt, powered):
        angle = reference - error
        sigma_1 = error_rate + self._shaped_error(error)
        # K sat(sigma_1 / Phi) with K = P_max: Phi = P_max / gain
        switching = max(-p_max, min(p_max, self.gain * sigma_1))
        reversing = self._anticipate(error, angle) if self.config.reference_feedforward else 0
        if reversing:
            power = p_max if reversing > 0 else 0.0
            sliding = sigma_1 + (self._equivalent - self._mid_gap_power(reference)) / self.gain
            return power, sliding, True
        if powered:
            self._centre(error, angle)
            self._reach(sigma_1, angle)
        if self.config.surface_order == 1:
            # First-order surface: the model's hold power is the equivalent control.
            self._equivalent = self._mid_gap_power(reference)
        raw = self._equivalent + switching
        power = max(0.0, min(p_max, raw))
        saturated = raw <= 0.0 or raw >= p_max
        if self.config.surface_order == 2 and powered and dt > 0.0 and \
                self._integrate(error, rate):
            self._equivalent += self.gamma * switching * dt
        if powered:
            self._bound_landing()
        self._equivalent = max(0.0, min(p_max, self._equivalent)) if powered else \
            self._equivalent
        sliding = sigma_1 + (self._equivalent - self._mid_gap_power(reference)) / self.gain
        return power, sliding, saturated


class PidController(_Controller):
    """ISA PID on the observer: derivative on measurement, clamped integral, static bias."""

    name = 'pid'

    def __init__(self, config):
        super().__init__(config)
        d = self.design
        self.kp = config.pid_kp_w_per_rad or d.pid_kp
        self.ti = config.pid_ti_s or d.pid_ti
        self.td = config.pid_td_s or d.pid_td

    def describe(self):
        return (f'kp {self.kp:.4g} W/rad, ti {self.ti:.3g} s, td {self.td:.3g} s, observer '
                f'{self.observer_bandwidth:.3g} rad/s')

    def _law_state(self):
        return (self._integral,)

    def _held_sliding(self, error, error_rate, rate, reference, power):
        return -rate + error / self.ti

    def _resume_law(self, power):
        self._integral = power

    def _reset_law(self, position):
        self._integral = self._mid_gap_power(position)   # W, includes the bias

    def _law(self, error, error_rate, rate, reference, p_max, dt, powered):
        sliding = -rate + error / self.ti
        if self.config.reference_feedforward:
            # The SMC's feed-forward, the same for both: the reference rate through the
            # model's peak rate gain (k r'), and the heater reversed ahead of a turn.
            reversing = self._anticipate(error, reference - error)
            if reversing:
                return (p_max if reversing > 0 else 0.0), sliding, True
            feedforward = self.design.gain * (error_rate + rate)
        else:
            feedforward = 0.0
        raw = self._integral + self.kp * (error - self.td * rate) + feedforward
        power = max(0.0, min(p_max, raw))
        saturated = raw <= 0.0 or raw >= p_max
        # Conditional integration: not while the output is saturated in the error's direction.
        winding = (raw >= p_max and error > 0.0) or (raw <= 0.0 and error < 0.0)
        if powered and dt > 0.0 and not winding and self._integrate(error, rate):
            self._integral += self.kp / self.ti * error * dt
            self._integral = max(0.0, min(p_max, self._integral))
        return power, sliding, saturated


def make_controller(algorithm, config=None):
    """A controller by name: ``'smc'`` (sliding mode) or ``'pid'``."""
    config = config or ControllerConfig()
    if algorithm == 'smc':
        return SlidingModeController(config)
    if algorithm == 'pid':
        return PidController(config)
    raise ParameterError('algorithm', algorithm, f'must be one of {", ".join(ALGORITHMS)}')
