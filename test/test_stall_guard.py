"""The stall guard: full duty without progress backs off to duty 0; normal moves never stall."""

import math

import pytest

from bowden_servo_ros.core.control.laws import ControllerConfig, make_controller
from bowden_servo_ros.core.control.moves import standard_moves
from bowden_servo_ros.core.model.plant import (
    PlantParameters, Potentiometer, PotentiometerParameters, SmaServoPlant, reachable_stroke)
from bowden_servo_ros.core.control.supervisor import Mode, StallGuard, Supervisor, SupervisorConfig

RATE = 200.0       # Hz, control
PLANT_STEPS = 5    # 1 kHz plant
TIMEOUT = SupervisorConfig().stall_timeout_s


def feed(guard, t0, t1, error, duty, dt=0.1):
    """Steps every ``dt`` from t0 to t1 (s) at ``error`` (rad) and ``duty`` (fraction)."""
    stalled = False
    for k in range(int(round((t1 - t0) / dt)) + 1):
        stalled = guard.update(t0 + k * dt, 0.5, error, duty)
    return stalled


def test_full_duty_without_progress_stalls_after_the_timeout():
    guard = StallGuard(timeout_s=2.0, progress_rad=0.01)
    assert not feed(guard, 0.0, 1.9, 0.30, 1.0)
    assert not guard.update(1.95, 0.5, 0.295, 1.0)      # 5 mrad: not progress
    assert guard.update(2.0, 0.5, 0.295, 1.0) and guard.count == 1
    assert guard.update(2.1, 0.5, 0.0, 0.0), 'latched until re-armed'
    assert 'stalled: full duty for 2 s' in guard.reason()
    guard.rearm()
    assert not guard.stalled


def test_progress_restarts_the_clock():
    guard = StallGuard(timeout_s=2.0, progress_rad=0.01)
    assert not feed(guard, 0.0, 1.5, 0.30, 1.0)
    assert not guard.update(1.6, 0.5, 0.28, 1.0)        # 20 mrad of progress
    assert not feed(guard, 1.7, 3.5, 0.28, 1.0)
    assert feed(guard, 3.6, 3.7, 0.28, 1.0)


def test_brief_dips_do_not_hide_a_stall():
    # A temperature guard cuts the heater now and then; the law restarts on the sag.
    guard = StallGuard(timeout_s=2.0, progress_rad=0.01)
    t, stalled = 0.0, False
    while not stalled and t < 5.0:
        stalled = feed(guard, t, t + 0.9, 0.30, 1.0) or feed(guard, t + 1.0, t + 1.0, 0.30, 0.3)
        t += 1.1
    assert stalled and t < 3.5, t


def test_a_law_that_eased_off_on_the_whole_is_no_stall():
    # Tracking a slow sine: full heat before each bottom, little in between, and no progress
    # past the smallest error of the stretch.
    guard = StallGuard(timeout_s=2.0, progress_rad=0.01)
    for cycle in range(20):
        t = cycle * 1.0
        assert not feed(guard, t, t + 0.3, 0.02, 1.0)
        assert not feed(guard, t + 0.4, t + 0.9, 0.03, 0.2)


class Loop:
    """Plant at 1 kHz, the SMC at 200 Hz on the potentiometer, behind the supervisor."""

    def __init__(self, params, model=None, config=None):
        self.plant = SmaServoPlant(params)
        self.pot = Potentiometer(PotentiometerParameters(), seed=1)
        self.supply = params.supply_voltage
        model = model or PlantParameters(supply_voltage=params.supply_voltage)
        self.controller = make_controller('smc', ControllerConfig(plant=model))
        self.supervisor = Supervisor(config or SupervisorConfig(command_timeout_s=0.0))
        self.k = 0
        self.rows = []   # (t s, true angle rad, duty, wire temperature degC, mode)

    def run(self, duration, reference=None):
        if reference is not None:
            self.supervisor.command(reference, self.k / RATE)
        for _ in range(int(round(duration * RATE))):
            t = self.k / RATE
            self.k += 1
            position = PotentiometerParameters().angle_of(self.pot.read(self.plant.angle))
            self.supervisor.feedback(t)
            decision = self.supervisor.step(t)
            duty = 0.0
            if decision.run_controller:
                if decision.reset_controller:
                    self.controller.reset(position, t)
                out = self.controller.update(t, position, decision.reference, self.supply)
                duty = out.duty
                if self.supervisor.observe(t, out.error, out.duty, 1.0):
                    duty = 0.0
            for _ in range(PLANT_STEPS):
                self.plant.step(duty, 1.0 / (RATE * PLANT_STEPS))
            self.rows.append((t, self.plant.angle, duty, self.plant.state.temperature,
                              decision.mode))
        return self


def test_a_target_beyond_a_load_ends_with_the_heater_off_and_the_wire_cooling():
    load = PlantParameters(load_torque=0.04)   # N m, within the wire's safe 0.043
    top = reachable_stroke(load)[1]
    target = math.radians(40.0)                # the default limit, beyond the loaded stroke
    assert top < target - math.radians(0.5)
    loop = Loop(load).run(40.0, target)
    rows = loop.rows
    # Progress ends where the loaded stroke does (within the progress threshold) ...
    arrived = next(r[0] for r in rows if r[1] > top - math.radians(0.5))
    # ... and within the stall time plus a margin of a second the heater is off for good.
    stalled = next(r[0] for r in rows if r[4] == Mode.FAULT)
    assert arrived + TIMEOUT - 1.0 < stalled < arrived + TIMEOUT + 1.0, (arrived, stalled)
    after = [r for r in rows if r[0] >= stalled]
    assert all(r[2] == 0.0 for r in after)
    assert loop.supervisor.stall.count == 1 and 'stalled' in loop.supervisor.reason
    # Bounded: below the full-power equilibrium (225 degC at 10 V) and back under As after.
    full_power = load.ambient_temperature + 10.0 ** 2 / 4.07 / 0.1207
    peak = max(r[3] for r in rows)
    assert peak < full_power - 15.0, peak
    assert rows[-1][3] < 60.0, rows[-1][3]
    # The same reference again is not a new command; a reachable one re-arms the guard.
    loop.run(1.0, target)
    assert loop.supervisor.mode == Mode.FAULT
    loop.run(20.0, math.radians(20.0))
    assert loop.supervisor.mode == Mode.TRACKING
    assert abs(loop.rows[-1][1] - math.radians(20.0)) < math.radians(0.5)


@pytest.mark.parametrize('supply', [6.0, 7.0])
def test_a_slow_warm_up_from_cold_is_not_a_stall(supply):
    # From the rest (fully martensite, 22 degC) the wire must heat to As before anything
    # moves: 4.2 s at 7 V, 6.9 s at 6 V of full duty without progress, inside the 10 s.
    loop = Loop(PlantParameters(supply_voltage=supply)).run(30.0, math.radians(10.0))
    assert loop.supervisor.stall.count == 0
    assert abs(loop.rows[-1][1] - math.radians(10.0)) < math.radians(0.5)


@pytest.mark.parametrize('move', [m for m in standard_moves() if not m.is_sine],
                         ids=lambda m: m.name)
def test_the_benchmark_moves_never_stall(move):
    loop = Loop(PlantParameters()).run(move.lead_in, move.start)
    for t0, t1, _, target in move.segment_bounds():
        loop.run(t1 - t0, target)
    assert loop.supervisor.stall.count == 0
