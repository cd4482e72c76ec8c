"""The physical limit of a move: minimum-time bang-bang on the plant itself.

With heating only and passive cooling, the fastest way to a new angle is full heat (duty_max)
for a move up, or no heat for a move down, then, at a switching instant found on the model,
the duty that holds the temperature where it is (the hysteresis then keeps the angle). The
switching instant is found by bisection on copies of the plant, so it includes the mechanical
lag and the kinetics exactly: it is an open-loop optimum with perfect knowledge, not a
controller.
"""

import copy
from dataclasses import dataclass

from bowden_servo_ros.core.model.plant import wire_resistance


@dataclass(frozen=True)
class MovePlan:
    """Bang-bang plan from one plant state; steps are plant steps of ``dt`` s."""

    actuation: float     # duty during the first phase (duty_max or 0)
    switch_steps: int    # steps of actuation; -1 if the target is not reachable
    dt: float

    @property
    def reachable(self):
        return self.switch_steps >= 0

    @property
    def switch_time(self):
        """Seconds of full actuation (inf if unreachable)."""
        return self.switch_steps * self.dt if self.reachable else float('inf')


def hold_duty(plant):
    """Duty (0..1) that keeps the plant's temperature where it is now."""
    p, c, s = plant.params, plant.constants, plant.state
    loss = c.conductance * (s.temperature - p.ambient_temperature)
    v2 = p.supply_voltage ** 2
    if v2 <= 0.0:
        return 0.0
    return min(1.0, max(0.0, loss * wire_resistance(c, s.martensite_fraction) / v2))


def _final_angle(plant, actuation, steps, dt, settle_steps):
    trial = copy.deepcopy(plant)
    for _ in range(steps):
        trial.step(actuation, dt)
    duty = hold_duty(trial)
    for _ in range(settle_steps):
        trial.step(duty, dt)
    return trial.angle


def plan_move(plant, target, duty_max=1.0, dt=1e-3, horizon=20.0, settle=0.3):
    """Minimum-time `MovePlan` from ``plant``'s present state to ``target`` rad."""
    up = target > plant.angle
    actuation = duty_max if up else 0.0
    trial = copy.deepcopy(plant)
    crossed = -1
    for n in range(1, int(horizon / dt) + 1):
        trial.step(actuation, dt)
        if (trial.angle >= target) if up else (trial.angle <= target):
            crossed = n
            break
    if crossed < 0:
        return MovePlan(actuation, -1, dt)
    settle_steps = int(settle / dt)
    lo, hi = 0, crossed
    while hi - lo > 1:
        mid = (lo + hi) // 2
        angle = _final_angle(plant, actuation, mid, dt, settle_steps)
        if (angle < target) if up else (angle > target):
            lo = mid
        else:
            hi = mid
    low = _final_angle(plant, actuation, lo, dt, settle_steps)
    high = _final_angle(plant, actuation, hi, dt, settle_steps)
    best = lo if abs(low - target) <= abs(high - target) else hi
    return MovePlan(actuation, best, dt)


class BangBangRunner:
    """Plays a `MovePlan` on a plant, one plant step at a time."""

    def __init__(self, plan):
        self.plan = plan
        self.steps = 0
        self.holding = None

    def duty(self, plant):
        """Duty for the next plant step."""
        plan = self.plan
        if not plan.reachable or self.steps < plan.switch_steps:
            self.steps += 1
            return plan.actuation
        if self.holding is None:
            self.holding = hold_duty(plant)
        return self.holding
