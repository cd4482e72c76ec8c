"""Gain scheduling of the SMC on the estimated state (`laws.GainSchedule`, issue 12 part 4)."""

import math

import pytest

from bowden_servo_ros.core.control.closed_loop import hold_metrics, simulate
from bowden_servo_ros.core.control.laws import (
    ControllerConfig, GainSchedule, SCHEDULE_MAX_RATIO, make_controller)
from bowden_servo_ros.core.control.moves import Move
from bowden_servo_ros.core.errors import ParameterError
from bowden_servo_ros.core.model.lpv import lpv_table
from bowden_servo_ros.core.model.plant import (
    COOLING, DerivedConstants, HEATING, wire_resistance)
from bowden_servo_ros.core.model.truth import TruthParameters, TruthPlant, design_parameters

DESIGN = design_parameters(TruthParameters())


@pytest.fixture(scope='module')
def table():
    return lpv_table(DESIGN)


def _b(params, s):
    """A snapshot's input gain in rad/s per W."""
    c = DerivedConstants.of(params)
    return s.rate_gain * wire_resistance(c, s.martensite_fraction) / params.supply_voltage ** 2


def test_the_schedule_follows_the_table_on_each_branch(table):
    schedule = GainSchedule(DESIGN, rate_loop_gain=1.5, table=table)
    for branch, name in ((HEATING, 'heating'), (COOLING, 'cooling')):
        rows = sorted((s for s in table if s.branch == name), key=lambda s: s.martensite_fraction)
        for s in rows:
            b = _b(DESIGN, s)
            assert schedule.input_gain(s.martensite_fraction, branch) == pytest.approx(b)
            assert schedule.gain(s.martensite_fraction, branch) == pytest.approx(
                1.5 / max(b, schedule.peak / SCHEDULE_MAX_RATIO))
        # linear between two snapshots, held beyond the end ones
        lo, hi = rows[2], rows[3]
        mid = 0.5 * (lo.martensite_fraction + hi.martensite_fraction)
        assert schedule.input_gain(mid, branch) == pytest.approx(
            0.5 * (_b(DESIGN, lo) + _b(DESIGN, hi)))
        assert schedule.input_gain(0.0, branch) == pytest.approx(_b(DESIGN, rows[0]))
        assert schedule.input_gain(1.0, branch) == pytest.approx(_b(DESIGN, rows[-1]))


def test_the_scheduled_gain_lies_between_the_fixed_one_and_its_cap(table):
    schedule = GainSchedule(DESIGN, table=table, max_ratio=3.0)
    fixed = make_controller('smc', ControllerConfig(plant=DESIGN)).gain
    assert 1.0 / schedule.peak == pytest.approx(fixed)
    for branch in (HEATING, COOLING):
        gains = [schedule.gain(i / 100.0, branch) for i in range(101)]
        assert min(gains) == pytest.approx(fixed)          # at the peak snapshot
        assert max(gains) == pytest.approx(3.0 * fixed)    # the ends, capped
        assert all(fixed * (1 - 1e-9) <= g <= 3.0 * fixed * (1 + 1e-9) for g in gains)
    with pytest.raises(ParameterError):
        GainSchedule(DESIGN, table=table, max_ratio=0.5)


def test_scheduling_is_off_by_default_and_must_be_a_bool():
    assert ControllerConfig().gain_scheduling is False
    assert make_controller('smc').estimator is None
    with pytest.raises(ParameterError):
        ControllerConfig(gain_scheduling=1)


def test_the_controller_schedules_on_its_own_estimate():
    ctl = make_controller('smc', ControllerConfig(plant=DESIGN, gain_scheduling=True))
    angle = math.radians(-20.0)
    ctl.reset(angle, 0.0)
    duties = []
    for k in range(1, 200):
        out = ctl.update(k * 0.005, angle, angle + math.radians(5.0), DESIGN.supply_voltage)
        duties.append(out.duty)
        e = ctl.estimate
        assert ctl.gain == pytest.approx(ctl.schedule.gain(e.martensite_fraction, e.branch))
    # the estimator was fed the duty the law sent: its model power is that duty's
    c = DerivedConstants.of(DESIGN)
    assert duties[-2] > 0.0
    assert ctl.estimate.heating_power == pytest.approx(
        duties[-2] * DESIGN.supply_voltage ** 2
        / wire_resistance(c, ctl.estimate.martensite_fraction), rel=0.1)
    # a restart of the law restarts the estimate (and the fixed gain until the next sample)
    ctl.reset(angle, 10.0)
    assert ctl.estimate is None and ctl.gain == ctl.design.gain


def test_the_scheduled_loop_is_stable_on_the_nominal_truth_plant():
    move = Move('holds', 0.0, ((8.0, math.radians(15.0)), (8.0, 0.0)), lead_in=2.0)
    ctl = make_controller('smc', ControllerConfig(plant=DESIGN, heating_lag_s=0.1,
                                                  gain_scheduling=True))
    trace = simulate(move, ctl, params=TruthParameters(), plant_factory=TruthPlant, seed=1)
    f = hold_metrics(move, trace, cycle_window=4.0, steady_window=3.0)
    assert f['stable'], f
    assert math.degrees(f['limit_cycle']) < 0.5
    assert math.degrees(f['overshoot']) < 1.5
    assert math.degrees(f['steady_error']) < 0.5
    assert ctl.gain != ctl.design.gain   # it did schedule
