"""Closed-loop simulation: controller at its rate on the potentiometer, plant at 1 kHz.

Shared by the tests and the benchmark. ``controller`` is anything with the controller interface
(``reset`` / ``update``) or the string ``'bangbang'`` for the minimum-time limit (open loop,
re-planned at each step of the reference).
"""

import collections
import copy
from dataclasses import dataclass
import math

import numpy as np

from bowden_servo_ros.core.control import metrics
from bowden_servo_ros.core.model.bangbang import BangBangRunner, plan_move
from bowden_servo_ros.core.model.plant import (
    PlantParameters, Potentiometer, PotentiometerParameters, SmaServoPlant)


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
             plant_dt=1e-3, limits=False, duty_max=1.0, plant=None, command_delay=0):
    """Run ``move`` on a fresh plant (or ``plant``); return a `Trace`.

    ``command_delay``: control periods between a measurement and the plant getting the duty
    computed from it (0: at once); the heater is off meanwhile. It stands for the transport of
    a real loop (the ROS graph, the serial link), and the controller is told of it as a servo
    tells it in ServoState.command_latency.
    """
    params = params or PlantParameters()
    pot_params = pot_params or PotentiometerParameters()
    plant = plant or SmaServoPlant(params)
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
