"""The ROS-free controllers: interface, signs, saturation, anti-windup, resets, closed loop."""

import math
import random

import pytest

from bowden_servo_ros.core.control import metrics
from bowden_servo_ros.core.model.bangbang import plan_move
from bowden_servo_ros.core.control.closed_loop import SETTLE_FLOOR, simulate, step_metrics
from bowden_servo_ros.core.control.laws import (
    ControllerConfig, ControlOutput, LatencyEstimate, PidController, SlidingModeController,
    make_controller)
from bowden_servo_ros.core.errors import ParameterError
from bowden_servo_ros.core.model.lpv import HoldCurve, potentiometer_count
from bowden_servo_ros.core.control.moves import CommandStream, Move, standard_moves
from bowden_servo_ros.core.model.plant import PlantParameters, SmaServoPlant

ALGORITHMS = ('smc', 'pid')
DT = 0.005
V = 10.0


def run(ctl, n, position, reference, t0=0.0, voltage=V):
    out = None
    for k in range(1, n + 1):
        out = ctl.update(t0 + k * DT, position, reference, voltage)
    return out


@pytest.mark.parametrize('algorithm', ALGORITHMS)
def test_make_controller_and_output_shape(algorithm):
    ctl = make_controller(algorithm, ControllerConfig())
    assert isinstance(ctl, SlidingModeController if algorithm == 'smc' else PidController)
    ctl.reset(0.0, 0.0)
    out = ctl.update(DT, 0.0, 0.0, V)
    assert isinstance(out, ControlOutput)
    for name in ('duty', 'reference', 'position', 'error', 'error_rate', 'error_acceleration',
                 'sliding_variable'):
        assert math.isfinite(getattr(out, name))
    assert isinstance(out.saturated, bool)


def test_unknown_algorithm_is_refused():
    with pytest.raises(ParameterError) as info:
        make_controller('lqr')
    assert info.value.name == 'algorithm'


@pytest.mark.parametrize('changes', [
    {'control_rate_hz': 0.0}, {'duty_max': 0.0}, {'duty_max': 1.5}, {'rate_loop_gain': 10.0},
    {'sliding_bandwidth_rad_s': -1.0}, {'observer_bandwidth_rad_s': 1e5},
    {'sliding_bandwidth_rad_s': 20.0, 'fast_root_rad_s': 5.0}, {'max_update_gap_s': 0.0},
    {'duty_max': math.nan}, {'plant': 'tube'}, {'reference_feedforward': 1},
    {'dead_zone_rad': 0.01, 'reversal_dead_zone_rad': 0.001},
])
def test_bad_configuration_is_refused(changes):
    with pytest.raises(ParameterError):
        ControllerConfig(**changes)


@pytest.mark.parametrize('algorithm', ALGORITHMS)
def test_sign_positive_error_heats_more(algorithm):
    """Error = reference - position; a reference above the position asks for more heat."""
    duties = {}
    for sign in (1, -1):
        ctl = make_controller(algorithm)
        ctl.reset(0.0, 0.0)
        out = run(ctl, 3, 0.0, sign * math.radians(2.0))
        assert math.copysign(1.0, out.error) == sign
        duties[sign] = out.duty
    assert duties[1] > duties[-1]


@pytest.mark.parametrize('algorithm', ALGORITHMS)
def test_bumpless_start_from_the_measured_position(algorithm):
    """Reset at a position and hold it: the duty starts at the model's hold duty, no kick."""
    cfg = ControllerConfig()
    curve = HoldCurve.of(cfg.plant)
    position = math.radians(12.0)
    ctl = make_controller(algorithm, cfg)
    ctl.reset(position, 3.0)
    out = ctl.update(3.0 + DT, position, position, V)
    expected = curve.hold_power(position) * curve.resistance_at(position) / V ** 2
    assert out.duty == pytest.approx(expected, rel=1e-6)
    assert out.error == pytest.approx(0.0, abs=1e-12)
    assert out.error_rate == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize('algorithm', ALGORITHMS)
def test_saturation_and_duty_limits(algorithm):
    cfg = ControllerConfig(duty_max=0.6)
    ctl = make_controller(algorithm, cfg)
    ctl.reset(0.0, 0.0)
    out = run(ctl, 20, 0.0, math.radians(40.0))
    assert out.duty == pytest.approx(0.6) and out.saturated
    out = run(ctl, 20, math.radians(40.0), 0.0, t0=20 * DT)
    assert out.duty == 0.0 and out.saturated


@pytest.mark.parametrize('algorithm', ALGORITHMS)
def test_no_windup_after_long_saturation(algorithm):
    """Minutes of full heat against an unreachable reference, then the angle is past it:
    the heater goes off at once instead of unwinding an integral."""
    ctl = make_controller(algorithm)
    ctl.reset(0.0, 0.0)
    run(ctl, 24000, 0.0, math.radians(45.0))            # 120 s saturated
    out = run(ctl, 4, math.radians(30.0), math.radians(10.0), t0=24000 * DT)
    assert out.duty == 0.0


@pytest.mark.parametrize('algorithm', ALGORITHMS)
def test_duty_always_within_limits(algorithm):
    rng = random.Random(7)
    ctl = make_controller(algorithm, ControllerConfig(duty_max=0.8))
    ctl.reset(0.0, 0.0)
    t = 0.0
    for _ in range(3000):
        t += rng.choice((DT, DT, DT, 0.0, 0.02, -0.5)) if rng.random() < 0.05 else DT
        out = ctl.update(t, rng.uniform(-1.0, 1.0), rng.uniform(-0.8, 0.8),
                         rng.choice((V, 8.0, 12.0, 0.0, math.nan)))
        assert 0.0 <= out.duty <= 0.8


@pytest.mark.parametrize('algorithm', ALGORITHMS)
def test_duty_scales_with_supply_voltage_and_stops_without_it(algorithm):
    duties = {}
    for voltage in (8.0, 12.0):
        ctl = make_controller(algorithm)
        ctl.reset(0.1, 0.0)
        duties[voltage] = run(ctl, 2, 0.1, 0.1, voltage=voltage).duty
    assert duties[8.0] / duties[12.0] == pytest.approx((12.0 / 8.0) ** 2, rel=1e-6)
    ctl = make_controller(algorithm)
    ctl.reset(0.0, 0.0)
    for voltage in (0.0, math.nan):
        out = run(ctl, 2, 0.0, 0.3, voltage=voltage)
        assert out.duty == 0.0 and out.saturated


@pytest.mark.parametrize('algorithm', ALGORITHMS)
def test_backwards_time_resets(algorithm):
    """A bag replayed in a loop: the first update after the jump equals a fresh start."""
    ctl = make_controller(algorithm)
    ctl.reset(0.0, 100.0)
    run(ctl, 400, 0.05, 0.3, t0=100.0)
    jumped = ctl.update(1.0, 0.2, 0.2, V)
    fresh = make_controller(algorithm)
    fresh.reset(0.2, 1.0)
    assert jumped == fresh.update(1.0, 0.2, 0.2, V)
    assert run(ctl, 3, 0.2, 0.2, t0=1.0) == run(fresh, 3, 0.2, 0.2, t0=1.0)


@pytest.mark.parametrize('algorithm', ALGORITHMS)
def test_first_update_without_reset_and_repeated_time(algorithm):
    ctl = make_controller(algorithm)
    first = ctl.update(5.0, 0.1, 0.1, V)
    assert first.error == pytest.approx(0.0) and first.error_rate == 0.0
    assert ctl.update(5.0, 0.3, 0.4, V) is first    # no time passed: nothing new
    assert ctl.update(5.0 + 0.6, 0.1, 0.1, V).error_rate == 0.0   # stale gap: reset


def test_step_reference_has_no_derivative_kick():
    ctl = make_controller('smc')
    ctl.reset(0.0, 0.0)
    run(ctl, 10, 0.0, 0.0)
    out = ctl.update(11 * DT, 0.0, math.radians(10.0), V)
    assert out.error_rate == pytest.approx(0.0, abs=1e-6)


def test_ramp_reference_is_fed_forward():
    ctl = make_controller('smc')
    ctl.reset(0.0, 0.0)
    rate = math.radians(20.0)
    out = None
    for k in range(1, 200):
        out = ctl.update(k * DT, 0.0, rate * k * DT, V)
    assert out.error_rate == pytest.approx(rate, rel=0.02)


@pytest.mark.parametrize('seed', [1, 2])
def test_closed_loop_reaches_a_10_deg_step(seed):
    """SMC on the plant through the potentiometer: within 0.5 deg, no overshoot above 1 deg."""
    move = Move('10 deg', 0.0, ((5.0, math.radians(10.0)),), lead_in=6.0)
    trace = simulate(move, make_controller('smc'), seed=seed)
    row = step_metrics(move, trace)[0]
    assert abs(row['steady_state']) < math.radians(0.5)
    assert row['overshoot'] < math.radians(1.0)
    m = trace.window(move.duration - 1.0, move.duration)
    assert metrics.max_error(trace.reference[m], trace.angle[m]) < math.radians(0.5)


def test_closed_loop_pid_stays_bounded():
    move = Move('10 deg', 0.0, ((5.0, math.radians(10.0)),), lead_in=6.0)
    trace = simulate(move, make_controller('pid'), seed=3)
    m = trace.window(move.lead_in + 2.0, move.duration)
    assert metrics.max_error(trace.reference[m], trace.angle[m]) < math.radians(6.0)


def test_bang_bang_limit_is_faster_than_any_controller():
    plant = SmaServoPlant(PlantParameters())
    target = math.radians(-20.0)
    plan = plan_move(plant, target)
    assert plan.reachable and plan.actuation == 1.0
    move = Move('-20 deg', target, ((4.0, target),), lead_in=0.0)
    limit = simulate(move, 'bangbang')
    smc = simulate(move, make_controller('smc'), seed=4)
    t_limit = metrics.settling_time(limit.times, limit.angle, target, target - plant.angle)
    t_smc = metrics.settling_time(smc.times, smc.angle, target, target - plant.angle)
    assert abs(limit.angle[-1] - target) < math.radians(0.3)
    assert t_limit <= t_smc


def test_unreachable_target_has_no_plan():
    plant = SmaServoPlant(PlantParameters())
    assert not plan_move(plant, math.radians(80.0), horizon=2.0).reachable


def test_metrics_on_a_synthetic_trace():
    times = [0.01 * k for k in range(301)]
    angle = [1.0 - math.exp(-t / 0.2) * math.cos(20.0 * t) for t in times]
    ts = metrics.settling_time(times, angle, 1.0, 1.0)
    assert 0.5 < ts < 1.0
    assert metrics.overshoot(angle, 1.0, 0.0) > 0.0
    assert metrics.overshoot([0.0, 0.5, 0.9], 1.0, 0.0) == 0.0
    assert metrics.settling_time(times, [0.0] * 301, 1.0, 1.0) != metrics.settling_time(
        times, [1.0] * 301, 1.0, 1.0)
    assert metrics.heating_energy([0.0, 1.0, 2.0], [3.0, 3.0, 0.0]) == pytest.approx(6.0)
    assert metrics.duty_variation_rate([0.0, 1.0, 2.0], [0.0, 1.0, 0.0]) == pytest.approx(1.0)
    assert metrics.swing_ratio([-0.5, 0.5], [-1.0, 1.0]) == pytest.approx(0.5)


def test_hold_curve_reversal_times_and_gap_margin():
    """Crossing the gap takes longer passively (top) than at full heat (bottom), from the model."""
    curve = HoldCurve.of(PlantParameters())
    from bowden_servo_ros.core.model.plant import COOLING, HEATING
    for degrees in (-20.0, 0.0, 20.0):
        angle = math.radians(degrees)
        cool, heat = curve.reversal_time(angle, HEATING), curve.reversal_time(angle, COOLING)
        assert 0.0 < heat < cool < 5.0
        assert curve.gap_margin(angle) > 0.0
    assert HoldCurve.of(PlantParameters()) is curve   # cached per parameter set


def test_heater_is_cut_ahead_of_the_top_of_a_sine():
    """Rising reference about to turn: the SMC turns the heater off before the peak."""
    move = Move('sine', 0.0, amplitude=math.radians(20.0), frequency=0.1, cycles=1.0,
                lead_in=6.0)
    trace = simulate(move, make_controller('smc'), seed=5)
    peak = move.lead_in + 2.5   # a quarter period
    before = trace.window(peak - 0.3, peak)
    assert trace.duty[before].max() == 0.0
    m = trace.window(move.lead_in, move.duration)
    assert metrics.rms_error(trace.reference[m], trace.angle[m]) < math.radians(2.0)


def test_no_creep_past_the_target_after_a_step():
    """On arrival the hold band freezes the power in the gap and steps it back on a creep of
    1.5 counts: the angle stays within three counts (SETTLE_FLOOR, 0.25 deg) of the target."""
    move = Move('10 deg', 0.0, ((6.0, math.radians(10.0)),), lead_in=8.0)
    trace = simulate(move, make_controller('smc'), seed=1)
    m = trace.window(move.lead_in + 1.0, move.duration)
    assert metrics.max_error(trace.reference[m], trace.angle[m]) < SETTLE_FLOOR


def test_the_commanded_stretch_is_first_to_last_command():
    assert list(metrics.commanded([1, 5, 9, 12], [4, 10, 7])) == [False, True, True, False]
    assert list(metrics.commanded([1, 2], [])) == [True, True]


def test_a_command_stream_stamps_each_command_and_sends_it_ahead():
    move = Move('two steps', 0.1, ((0.2, 0.3),), lead_in=0.1)
    stream = CommandStream(move, start=0.0, t0=1.0, period=0.1, lead=0.05)

    def drain(now):
        out = []
        while (command := stream.due(now)) is not None:
            out.append(command)
        return out

    # Before t0 - lead, only early copies of command 0, one per period from the start.
    assert drain(0.0) == [(1.0, 0.1)]
    assert drain(0.05) == []
    assert drain(0.25) == [(1.0, 0.1), (1.0, 0.1)]
    # Then each command once, lead s before its stamp; references follow the move.
    assert drain(0.95) == [(1.0, 0.1)]
    assert drain(1.06) == [(pytest.approx(1.1), 0.3)]
    assert not stream.finished(1.06)
    sent = drain(5.0)
    assert [round(s, 6) for s, _ in sent] == [1.2, 1.3]
    assert stream.count == 4 and stream.finished(1.3) and not stream.finished(1.29)
    with pytest.raises(ParameterError):
        CommandStream(move, start=1.0, t0=0.5, period=0.1, lead=0.0)


@pytest.mark.parametrize('delay', [0, 2])
def test_a_command_delay_holds_each_duty_back_that_many_periods(delay):
    """The transport stand-in of `simulate`: the plant gets duty k - delay, heater off before."""
    ctl = make_controller('smc')
    outputs = []
    update = ctl.update

    def recorded(*args):
        out = update(*args)
        outputs.append(out.duty)
        return out

    ctl.update = recorded
    move = Move('10 deg', 0.0, ((0.5, math.radians(10.0)),), lead_in=0.5)
    trace = simulate(move, ctl, seed=1, command_delay=delay)
    assert len(outputs) == len(trace.duty) and max(outputs) > 0.0
    assert list(trace.duty) == pytest.approx([0.0] * delay + outputs[:len(outputs) - delay])


def test_the_latency_estimate_is_the_largest_of_its_window():
    est = LatencyEstimate(0.005, window_s=5.0)
    assert est.add(math.nan, 0.0) == 0.005, 'the prior until a sample'
    assert est.add(0.001, 0.0) == 0.001, 'the first sample replaces the prior'
    assert est.add(0.02, 1.0) == 0.02, 'larger: at once'
    assert est.add(0.0, 5.9) == 0.02, 'smaller: the late one is still in the window'
    assert est.add(0.003, 6.0) == 0.02 and est.add(0.0, 6.5) == 0.003, 'then the next largest'
    assert est.add(0.0, 11.1) == 0.0, 'exactly what the loop shows now'
    assert est.add(-1.0, 12.0) == 0.0, 'negative ignored'
    assert est.add(0.004, 1.0) == 0.004, 'time going backwards starts afresh'


def test_the_sliding_surface_is_scheduled_on_the_loop_latency():
    """More transport, gentler slopes (the stop delay grows); configured slopes stay."""
    ctl = make_controller('smc', ControllerConfig(assumed_latency_s=0.0))
    alpha, reaching = ctl.alpha, ctl.reaching
    assert (alpha, reaching) == pytest.approx(ctl.design.surface_slopes(0.0))
    ctl.observe_latency(0.0, 0.0)
    ctl.observe_latency(0.01, 0.1)
    assert (ctl.alpha, ctl.reaching) == pytest.approx(ctl.design.surface_slopes(0.01))
    assert ctl.alpha < alpha and ctl.reaching < reaching
    fixed = make_controller('smc', ControllerConfig(sliding_bandwidth_rad_s=20.0))
    fixed.observe_latency(0.05, 0.0)
    assert fixed.alpha == 20.0 and fixed.reaching >= 20.0



def test_the_typical_latency_is_the_window_median_and_spikes_do_not_move_it():
    est = LatencyEstimate(0.005, window_s=5.0)
    assert est.typical == 0.005, 'the prior until a sample'
    est.add(0.01, 0.0)
    assert est.typical == 0.01, 'the first sample replaces the prior'
    for k in range(1, 1000):
        est.add(0.0 if k % 10 else 0.035, k * DT)   # one command in ten 35 ms late
    assert est.value == 0.035, 'the stops see the spikes'
    assert est.typical == 0.0, 'the loop mostly has none'
    for k in range(1000, 3000):
        est.add(0.01, k * DT)
    assert est.typical == 0.01, 'a constant transport is its own median'
    est.add(0.002, 1.0)
    assert est.typical == 0.002, 'time going backwards starts afresh'


def test_the_fast_root_falls_with_the_typical_latency():
    """The rate loop's fast pole is a quarter of the rate of its delay: one sample plus the
    transport it mostly has (the window median)."""
    ctl = make_controller('smc', ControllerConfig(assumed_latency_s=0.0))
    assert ctl.gamma == pytest.approx(ctl.design.fast_root)
    period = ctl.design.control_period
    ctl.observe_latency(4 * period, 0.0)
    assert ctl.gamma == pytest.approx(ctl.design.fast_root / 5.0)
    assert make_controller('smc', ControllerConfig(fast_root_rad_s=80.0)).gamma == 80.0


def _hold_at(algorithm, offset_counts, **changes):
    """A controller run to rest at ``offset_counts`` ADC counts past a still 10 deg target."""
    ctl = make_controller(algorithm, ControllerConfig(**changes))
    count = potentiometer_count(ctl.config.potentiometer)
    target = math.radians(10.0)
    ctl.reset(target, 0.0)
    run(ctl, 400, target + offset_counts * count, target)
    return ctl, target, count


@pytest.mark.parametrize('algorithm', ALGORITHMS)
def test_the_hold_band_freezes_the_power_near_a_still_target(algorithm):
    """At rest within 1.5 counts the power is frozen: a steady error of one count is not
    integrated (the laws would chase it through the hysteresis gap)."""
    ctl, target, count = _hold_at(algorithm, 1.0)
    assert ctl.holding
    frozen = [run(ctl, 1, target + count, target, t0=2.0 + k * DT).duty for k in range(200)]
    assert max(frozen) == min(frozen) > 0.0
    free, *_ = _hold_at(algorithm, 1.0, hold_band_rad=0.0)
    assert not free.holding


def test_a_creep_away_from_the_target_steps_the_frozen_power_back_into_the_gap():
    ctl, target, count = _hold_at('smc', 0.0)
    assert ctl.holding
    power = ctl._hold_power
    run(ctl, 200, target + 2.0 * count, target, t0=2.0)   # creeps on past the target
    assert ctl.holding
    assert ctl._hold_power == pytest.approx(power - ctl.hold.gap_margin(target + 2.0 * count),
                                            rel=0.05)


@pytest.mark.parametrize('algorithm', ALGORITHMS)
def test_the_law_reengages_from_the_frozen_power_outside_the_band_or_on_a_new_reference(
        algorithm):
    ctl, target, count = _hold_at(algorithm, 0.0)
    frozen = ctl._hold_power
    resumed = []
    resume = ctl._resume_law
    ctl._resume_law = lambda power: (resumed.append(power), resume(power))
    ctl.update(2.0 + DT, target, target - 7.0 * count, V)
    assert not ctl.holding, 'a new reference'
    assert resumed == [frozen], 'the law goes on from the frozen power (its integrator state)'
    ctl, target, count = _hold_at(algorithm, 0.0)
    run(ctl, 100, target - 7.0 * count, target, t0=2.0)
    assert not ctl.holding, 'filtered error past 6 counts'


@pytest.mark.parametrize('seed', [1, 2])
@pytest.mark.parametrize('index', [0, 3], ids=['10 deg', 'staircase'])
def test_up_steps_land_near_the_bang_bang_limit(index, seed):
    """Full heat until the reaching slope says stop, then the model's hold: each up-step of
    the benchmark's moves settles (2 %, but at least SETTLE_FLOOR: the hold band holds within
    three counts) within 1.3x of the bang-bang limit from the same state, without overshoot
    past the 2 % band."""
    move = standard_moves()[index]
    trace = simulate(move, make_controller('smc'), seed=seed, limits=True)
    rows = [(r, b) for r, b in zip(step_metrics(move, trace), move.segment_bounds())
            if r['direction'] == 'up']
    assert rows
    for row, (t0, t1, previous, target) in rows:
        m = trace.window(t0, t1)
        band = max(0.02, SETTLE_FLOOR / abs(row['step']))
        settling = metrics.settling_time(trace.times[m], trace.angle[m], target, row['step'],
                                         band)
        assert settling <= 1.3 * row['limit']
        assert row['overshoot'] < 0.02 * abs(row['step'])


@pytest.mark.parametrize('delay', [1, 2])
def test_a_slower_loop_costs_time_not_stability(delay):
    """With one or two periods of transport, known to the controller, steps still settle
    without an overshoot of a degree (the surface designed for no delay overshot and hunted)."""
    move = standard_moves()[0]
    trace = simulate(move, make_controller('smc'), seed=1, limits=True, command_delay=delay)
    for row in step_metrics(move, trace):
        assert math.isfinite(row['settling']) and row['settling'] <= 2.0 * row['limit']
        assert row['overshoot'] < math.radians(1.0)


@pytest.mark.filterwarnings('ignore::RuntimeWarning')   # the overflow is the point
@pytest.mark.parametrize('algorithm', ALGORITHMS)
@pytest.mark.parametrize('absurd', [1e308, -1e308])
def test_a_non_finite_state_restarts_the_law_from_the_last_sound_measurement(algorithm, absurd):
    """One absurd (finite) measurement used to leave the observers at NaN for good: duty 0
    and no recovery. Now that step sends duty 0, is counted, and the next one is sound."""
    ctl = make_controller(algorithm)
    ctl.reset(0.0, 0.0)
    before = run(ctl, 20, 0.0, math.radians(10.0))
    assert before.duty > 0.0 and ctl.law_resets == 0
    out = ctl.update(21 * DT, absurd, math.radians(10.0), V)
    assert out.duty == 0.0 and ctl.law_resets == 1
    assert out.position == 0.0, 'reported at the last sound measurement'
    after = run(ctl, 20, 0.0, math.radians(10.0), t0=21 * DT)
    assert ctl.law_resets == 1
    for name in ('duty', 'position', 'error', 'error_rate', 'sliding_variable'):
        assert math.isfinite(getattr(after, name)), name
    assert after.duty > 0.0 and after.position == pytest.approx(0.0, abs=1e-9)


@pytest.mark.filterwarnings('ignore::RuntimeWarning')
def test_a_non_finite_state_on_the_first_step_starts_from_the_next_measurement():
    ctl = make_controller('smc')
    assert ctl.update(0.0, 1e308, 0.1, V).duty == 0.0 and ctl.law_resets == 1
    out = ctl.update(DT, 0.0, 0.1, V)
    assert math.isfinite(out.duty) and out.position == 0.0 and ctl.law_resets == 1
