"""Closed-loop simulation: controller at its rate on the potentiometer, plant at 1 kHz.

Shared by the tests and the benchmarks. ``controller`` is anything with the controller
interface (``reset`` / ``update``) or the string ``'bangbang'`` for the minimum-time limit (open
loop, re-planned at each step of the reference).

The plant is any object with `SmaServoPlant`'s duck interface (``step(duty, dt)``, ``angle``,
``angular_velocity``, ``state``, ``params``, ``constants``): pass one as ``plant`` or a
``plant_factory(params)``. Effects a plant model leaves out are added around it here, so that a
controller can be run on plants it was not designed on: a heating lag (`LaggedHeater`), a
transport delay (``command_delay``) and the potentiometer's noise (``pot_params``).
"""

import collections
import copy
from dataclasses import dataclass, replace
import math

import numpy as np

from bowden_servo_ros.core.control import metrics
from bowden_servo_ros.core.errors import ParameterError
from bowden_servo_ros.core.model.bangbang import BangBangRunner, plan_move
from bowden_servo_ros.core.model.plant import (
    PlantParameters, Potentiometer, PotentiometerParameters, SmaServoPlant, safe_load_torque)


class LaggedHeater:
    """A plant whose heating power follows the duty through a first-order lag of ``lag_s`` s.

    It stands for what a lumped heating law omits between the gate and the wire's heat (the
    wire's own heat capacity against the tube's, the driver's filtering): the duty the plant
    sees is ``d_lag' = (d - d_lag) / lag_s``, solved exactly over each step. Everything else
    is the wrapped plant's (so the bang-bang limit and the metrics see the same plant).
    """

    def __init__(self, plant, lag_s):
        if not (math.isfinite(lag_s) and lag_s >= 0.0):
            raise ParameterError('heating_lag', lag_s, 'must be finite and >= 0 s')
        self.__dict__['plant'] = plant
        self.__dict__['lag_s'] = float(lag_s)
        self.__dict__['lagged_duty'] = 0.0

    def step(self, duty, dt):
        duty = 0.0 if not duty > 0.0 else (1.0 if duty > 1.0 else duty)
        if self.lag_s > 0.0:
            k = 1.0 - math.exp(-dt / self.lag_s)
            self.__dict__['lagged_duty'] = self.lagged_duty + k * (duty - self.lagged_duty)
        else:
            self.__dict__['lagged_duty'] = duty
        self.plant.step(self.lagged_duty, dt)

    def __getattr__(self, name):
        if name.startswith('__'):
            raise AttributeError(name)   # copy / pickle probes before __dict__ is filled
        return getattr(self.__dict__['plant'], name)


def make_plant(params, plant_factory=None, heating_lag=0.0):
    """A fresh plant of ``params`` from ``plant_factory`` (default `SmaServoPlant`), behind a
    `LaggedHeater` when ``heating_lag`` s > 0."""
    plant = (plant_factory or SmaServoPlant)(params)
    return LaggedHeater(plant, heating_lag) if heating_lag > 0.0 else plant


@dataclass
class Trace:
    """Samples at the control rate (s, rad, duty, W); ``limits`` per step segment."""

    times: np.ndarray
    reference: np.ndarray
    angle: np.ndarray      # true angle
    measured: np.ndarray   # potentiometer angle
    duty: np.ndarray
    power: np.ndarray      # mean heating power over the control period
    limits: list           # bang-bang settling time (s) from the same state, per segment
    plant: object          # the plant at the end

    def window(self, t0, t1):
        """Boolean mask of samples with t0 <= t < t1."""
        return (self.times >= t0) & (self.times < t1)


def _limit_settling(plant, target, previous, duration, duty_max, plant_dt, control_period):
    """Settling time (s) of the bang-bang limit from a copy of ``plant``."""
    trial = copy.deepcopy(plant)
    runner = BangBangRunner(plan_move(trial, target, duty_max, plant_dt))
    times, angles = [], []
    per = max(1, int(round(control_period / plant_dt)))
    for n in range(int(duration / plant_dt)):
        if n % per == 0:
            times.append(n * plant_dt)
            angles.append(trial.angle)
        trial.step(runner.duty(trial), plant_dt)
    return metrics.settling_time(times, angles, target, target - previous)


def simulate(move, controller, params=None, pot_params=None, seed=0, control_rate_hz=200.0,
             plant_dt=1e-3, limits=False, duty_max=1.0, plant=None, command_delay=0,
             plant_factory=None, heating_lag=0.0):
    """Run ``move`` on a fresh plant (or ``plant``); return a `Trace`.

    The fresh plant is ``make_plant(params, plant_factory, heating_lag)``; a given ``plant``
    is used as it is (its ``params`` give the supply voltage the controller measures).

    ``command_delay``: control periods between a measurement and the plant getting the duty
    computed from it (0: at once); the heater is off meanwhile. It stands for the transport of
    a real loop (the ROS graph, the serial link), and the controller is told of it as a servo
    tells it in ServoState.command_latency.
    """
    if command_delay < 0:
        raise ParameterError('command_delay', command_delay, 'must be >= 0 control periods')
    if plant is None:
        plant = make_plant(params or PlantParameters(), plant_factory, heating_lag)
    params = plant.params
    pot_params = pot_params or PotentiometerParameters()
    pot = Potentiometer(pot_params, seed=seed)
    period = 1.0 / control_rate_hz
    per = max(1, int(round(period / plant_dt)))
    n_control = int(round(move.duration / period))
    bang = controller == 'bangbang'
    bounds = move.segment_bounds() if not move.is_sine else []
    starts = {int(round(b[0] / period)): b for b in bounds}
    runner = None
    if bang:
        runner = BangBangRunner(plan_move(plant, move.start, duty_max, plant_dt))
    else:
        controller.reset(pot_params.angle_of(pot.read(plant.angle)), 0.0)
    out = {k: np.empty(n_control) for k in ('t', 'r', 'a', 'm', 'd', 'p')}
    limit_list = []
    duty = 0.0
    in_flight = collections.deque([0.0] * command_delay)
    for k in range(n_control):
        t = k * period
        reference = move.reference(t + 1e-9)
        measured = pot_params.angle_of(pot.read(plant.angle))
        if k in starts:
            seg = starts[k]
            if limits:
                limit_list.append(_limit_settling(plant, seg[3], seg[2], seg[1] - seg[0],
                                                  duty_max, plant_dt, period))
            if bang:
                runner = BangBangRunner(plan_move(plant, seg[3], duty_max, plant_dt))
        if not bang:
            # The loop measures its transport, as the servo does in ServoState.
            controller.observe_latency(command_delay * period, t)
            in_flight.append(controller.update(t, measured, reference,
                                               params.supply_voltage).duty)
            duty = in_flight.popleft()
        out['t'][k], out['r'][k], out['a'][k], out['m'][k] = t, reference, plant.angle, measured
        energy = 0.0
        duties = 0.0
        for _ in range(per):
            d = runner.duty(plant) if bang else duty
            plant.step(d, plant_dt)
            energy += plant.state.heating_power * plant_dt
            duties += d
        out['d'][k] = duties / per
        out['p'][k] = energy / (per * plant_dt)
    return Trace(times=out['t'], reference=out['r'], angle=out['a'], measured=out['m'],
                 duty=out['d'], power=out['p'], limits=limit_list, plant=plant)


def step_metrics(move, trace):
    """Per-segment figures of a step move: dicts with s and rad values."""
    rows = []
    for (t0, t1, previous, target), limit in zip(
            move.segment_bounds(), trace.limits or [math.nan] * len(move.segments)):
        m = trace.window(t0, t1)
        times, angle = trace.times[m], trace.angle[m]
        rows.append({
            'direction': 'up' if target > previous else 'down',
            'step': target - previous,
            'settling': metrics.settling_time(times, angle, target, target - previous),
            'overshoot': metrics.overshoot(angle, target, previous),
            'steady_state': metrics.steady_state_error(times, angle, target),
            'limit': limit,
        })
    return rows


@dataclass(frozen=True)
class PlantCase:
    """A plant the controller was not designed on: parameter changes plus loop effects.

    ``changes``: field -> value for ``params.with_values``, or a callable ``params -> dict``
    (for changes relative to the base, e.g. a scaled h); ``heating_lag`` s (`LaggedHeater`);
    ``command_delay`` control periods of transport; ``noise_scale`` times the potentiometer's
    noise. The controller keeps its design; only the plant and the loop change.
    """

    name: str
    changes: object = ()
    heating_lag: float = 0.0
    command_delay: int = 0
    noise_scale: float = 1.0

    def params(self, base):
        """The case's plant parameters from ``base`` (validated by ``with_values``)."""
        changes = self.changes(base) if callable(self.changes) else dict(self.changes)
        return base.with_values(**changes) if changes else base

    def potentiometer(self, base=None):
        base = base or PotentiometerParameters()
        return replace(base, noise_counts=base.noise_counts * self.noise_scale)


def _scaled(name, factor):
    return lambda p: {name: getattr(p, name) * factor}


def _shifted_transformation(kelvin):
    return lambda p: {'austenite_centre_temperature': p.austenite_centre_temperature + kelvin,
                      'martensite_centre_temperature': p.martensite_centre_temperature + kelvin}


def _load(fraction):
    return lambda p: {'load_torque': fraction * safe_load_torque(p)}


def _combined(*parts):
    def changes(p):
        out = {}
        for part in parts:
            out.update(part(p) if callable(part) else dict(part))
        return out
    return changes


def robustness_cases():
    """The cases of issue 11 part 4: each effect alone, then a few combined."""
    return (
        PlantCase('nominal'),
        PlantCase('heating lag 30 ms', heating_lag=0.030),
        PlantCase('heating lag 100 ms', heating_lag=0.100),
        PlantCase('transport 2 periods', command_delay=2),
        PlantCase('transport 4 periods', command_delay=4),
        PlantCase('pot noise x3', noise_scale=3.0),
        PlantCase('h x0.5', _scaled('heat_transfer_coefficient', 0.5)),
        PlantCase('h x2', _scaled('heat_transfer_coefficient', 2.0)),
        PlantCase('transformation +8 K', _shifted_transformation(8.0)),
        PlantCase('transformation -8 K', _shifted_transformation(-8.0)),
        PlantCase('supply 7 V', {'supply_voltage': 7.0}),
        PlantCase('supply 13 V', {'supply_voltage': 13.0}),
        PlantCase('ambient 10 degC', {'ambient_temperature': 10.0}),
        PlantCase('ambient 45 degC', {'ambient_temperature': 45.0}),
        PlantCase('load 30 %', _load(0.3)),
        PlantCase('lag 30 ms + 2 periods + noise x3', heating_lag=0.030, command_delay=2,
                  noise_scale=3.0),
        PlantCase('h x2 + ambient 10 degC + 13 V', _combined(
            _scaled('heat_transfer_coefficient', 2.0),
            {'ambient_temperature': 10.0, 'supply_voltage': 13.0})),
        PlantCase('h x0.5 + ambient 45 degC + load 30 % + lag 100 ms', _combined(
            _scaled('heat_transfer_coefficient', 0.5), {'ambient_temperature': 45.0},
            _load(0.3)), heating_lag=0.100),
    )


SETTLE_FLOOR = math.radians(0.25)   # rad: half the 0.5 deg limit-cycle goal of issue 11


def hold_metrics(move, trace, limits=None, cycle_window=30.0, steady_window=10.0,
                 settle_floor=SETTLE_FLOOR):
    """Figures of a step move with long holds (rad, s), worst over its segments.

    ``limit_cycle``: the largest peak-to-peak of the true angle over the last ``cycle_window``
    s of a hold, at most its second half (any motion there, oscillation or creep);
    ``overshoot``: past the target in the move's direction; ``steady_error``: the largest
    |mean error| over the last ``steady_window`` s; ``settle_ratio``: the worst 2 % settling
    time over ``limits`` (the bang-bang limit's settling times per segment on the same plant;
    NaN unless ``stable``); ``stable``: every segment settles into its band and stays
    there over the limit-cycle window. The band is 2 % of the step but at least
    ``settle_floor`` rad: a hold inside the limit-cycle goal counts as settled.
    """
    rows = step_metrics(move, trace)
    for (t0, t1, previous, target), r in zip(move.segment_bounds(), rows):
        m = trace.window(t0, t1)
        step = target - previous
        band = max(0.02, settle_floor / abs(step)) if step else 0.02
        r['settling'] = metrics.settling_time(trace.times[m], trace.angle[m], target, step,
                                              band)
    cycle = 0.0
    stable = True
    for (t0, t1, _, _), r in zip(move.segment_bounds(), rows):
        start = max(0.5 * (t0 + t1), t1 - cycle_window)
        m = trace.window(start, t1)
        cycle = max(cycle, float(np.ptp(trace.angle[m])))
        stable = stable and math.isfinite(r['settling']) and t0 + r['settling'] <= start
    steady = 0.0
    for t0, t1, _, target in move.segment_bounds():
        m = trace.window(max(t0, t1 - steady_window), t1)
        steady = max(steady, abs(float(np.mean(trace.angle[m])) - target))
    settling = [r['settling'] for r in rows]
    limits = limits or [math.nan] * len(rows)
    ratios = [s / lim if lim and math.isfinite(lim) else math.nan
              for s, lim in zip(settling, limits)]
    return {
        'stable': stable,
        'limit_cycle': cycle,
        'overshoot': max(r['overshoot'] for r in rows),
        'steady_error': steady,
        'settle_ratio': max(ratios) if stable and all(map(math.isfinite, ratios)) else math.nan,
        'settling': settling,
    }


def run_case(case, move, controller, base, seed=0, plant_factory=None, control_rate_hz=200.0):
    """`simulate` ``move`` on ``case``'s plant (from ``base`` params) with ``controller``."""
    return simulate(move, controller, params=case.params(base), pot_params=case.potentiometer(),
                    seed=seed, control_rate_hz=control_rate_hz,
                    command_delay=case.command_delay, plant_factory=plant_factory,
                    heating_lag=case.heating_lag)
