"""Controllers on plants they were not designed on: the loop effects added around a plant,
the cases, the hold figures, the fair PID baseline, the bandwidth scan, and the robustness
goals (limit cycle < 0.5 deg, overshoot < 1.5 deg, steady error < 0.5 deg)."""

import math

import numpy as np
import pytest

from bowden_servo_ros.core.control import metrics
from bowden_servo_ros.core.control.closed_loop import (
    LaggedHeater, PlantCase, Trace, hold_metrics, robustness_cases, run_case, simulate)
from bowden_servo_ros.core.control.laws import (
    ControllerConfig, SlidingModeController, make_controller)
from bowden_servo_ros.core.control.moves import Move
from bowden_servo_ros.core.errors import ParameterError
from bowden_servo_ros.core.model.plant import (
    PlantParameters, PotentiometerParameters, SmaServoPlant, safe_load_torque)

DEG = math.radians(1.0)
GOALS = {'limit_cycle': 0.5 * DEG, 'overshoot': 1.5 * DEG, 'steady_error': 0.5 * DEG}


def test_a_lagged_heater_passes_the_duty_through_a_first_order_lag():
    lag = 0.1
    plant = LaggedHeater(SmaServoPlant(), lag)
    for _ in range(100):                 # one time constant at 1 ms
        plant.step(1.0, 1e-3)
    assert plant.state.duty == pytest.approx(1.0 - math.exp(-1.0), rel=1e-6)
    assert plant.angle == plant.plant.angle and plant.params is plant.plant.params
    for _ in range(1000):
        plant.step(0.0, 1e-3)
    assert plant.state.duty < 1e-4
    with pytest.raises(ParameterError):
        LaggedHeater(SmaServoPlant(), -0.01)


def test_a_lagged_heater_copies_with_its_state():
    import copy
    plant = LaggedHeater(SmaServoPlant(), 0.05)
    plant.step(1.0, 0.01)
    twin = copy.deepcopy(plant)
    for p in (plant, twin):
        p.step(0.0, 0.02)
    assert twin.lagged_duty == plant.lagged_duty > 0.0 and twin.angle == plant.angle


def test_the_cases_change_what_they_name():
    base = PlantParameters()
    cases = {c.name: c for c in robustness_cases()}
    assert cases['h x2'].params(base).heat_transfer_coefficient == \
        pytest.approx(2.0 * base.heat_transfer_coefficient)
    hot = cases['transformation +8 K'].params(base)
    assert hot.austenite_centre_temperature - base.austenite_centre_temperature == 8.0
    assert hot.martensite_centre_temperature - base.martensite_centre_temperature == 8.0
    assert cases['load 30 %'].params(base).load_torque == \
        pytest.approx(0.3 * safe_load_torque(base))
    assert cases['pot noise x3'].potentiometer().noise_counts == \
        pytest.approx(3.0 * PotentiometerParameters().noise_counts)
    assert cases['nominal'].params(base) == base
    assert len(cases) == len(robustness_cases()), 'names are unique'


def test_hold_metrics_on_a_synthetic_trace():
    """A step to 10 deg that overshoots by 1 deg, then oscillates +-0.3 deg around 10.2."""
    move = Move('one', 0.0, ((20.0, 10 * DEG),), lead_in=0.0)
    t = np.arange(0.0, 20.0, 0.005)
    angle = np.where(t < 1.0, 11 * DEG * t, 10.2 * DEG + 0.3 * DEG * np.sin(2 * math.pi * t))
    angle[(t >= 1.0) & (t < 2.0)] = 11 * DEG
    trace = Trace(times=t, reference=np.full_like(t, 10 * DEG), angle=angle, measured=angle,
                  duty=np.zeros_like(t), power=np.zeros_like(t), limits=[], plant=None)
    f = hold_metrics(move, trace, limits=[0.5])
    assert f['overshoot'] == pytest.approx(1.0 * DEG, rel=1e-6)
    assert f['limit_cycle'] == pytest.approx(0.6 * DEG, rel=1e-3)
    assert f['steady_error'] == pytest.approx(0.2 * DEG, abs=1e-3 * DEG)
    assert not f['stable'] and math.isnan(f['settle_ratio']), 'never inside the 2 % band'


def test_the_pid_gets_the_smc_reference_feedforward():
    """Tracking a ramp exactly, the PID+FF adds k r' (the SMC's rate gain) to the PID."""
    rate = 20 * DEG
    duties = {}
    for ff in (True, False):
        ctl = make_controller('pid', ControllerConfig(reference_feedforward=ff))
        ctl.reset(0.0, 0.0)
        for k in range(1, 200):
            out = ctl.update(k * 0.005, rate * k * 0.005, rate * k * 0.005, 10.0)
        duties[ff] = out.duty
    ctl = make_controller('pid')
    # duty = P R / V^2
    extra = ctl.design.gain * rate * ctl.hold.resistance_at(199 * 0.005 * rate) / 100.0
    assert duties[True] - duties[False] == pytest.approx(extra, rel=0.1)


def test_the_pid_with_feedforward_cuts_the_heater_ahead_of_a_top():
    move = Move('sine', 0.0, amplitude=20 * DEG, frequency=0.1, cycles=1.0, lead_in=6.0)
    trace = simulate(move, make_controller('pid'), seed=5)
    peak = move.lead_in + 2.5
    assert trace.duty[trace.window(peak - 0.3, peak)].max() == 0.0
    plain = simulate(move, make_controller('pid', ControllerConfig(reference_feedforward=False)),
                     seed=5)
    m = trace.window(move.lead_in, move.duration)
    assert metrics.rms_error(trace.reference[m], trace.angle[m]) < \
        metrics.rms_error(plain.reference[m], plain.angle[m])


def test_frequency_response_of_a_delayed_attenuated_sine():
    f = 0.2
    t = np.arange(0.0, 10.0, 0.005)
    ref = 0.3 * np.sin(2 * math.pi * f * t)
    out = 0.15 * np.sin(2 * math.pi * f * t - math.pi / 3) + 0.1
    p = metrics.frequency_response(t, out, ref, f)
    assert p.gain == pytest.approx(0.5, rel=1e-6)
    assert p.phase_lag == pytest.approx(math.pi / 3, abs=1e-6)
    assert p.swing == pytest.approx(0.5, rel=1e-3)
    with pytest.raises(ValueError):
        metrics.frequency_response(t, out, ref, 0.0)


def test_the_bandwidth_scan_is_not_fooled_by_a_response_that_recovers():
    """The PID case of issue 11: swing 0.31 at 0.3 Hz, 0.94 at 0.5 Hz half a period late. A
    bisection on [0.03, 1] Hz found 0.543 Hz; the upward scan stops where the swing is lost."""
    pts = [metrics.FrequencyPoint(f, s, s, math.radians(lag)) for f, s, lag in (
        (0.03, 1.0, 5.0), (0.1, 0.95, 20.0), (0.2, 0.8, 60.0), (0.3, 0.31, 120.0),
        (0.5, 0.94, 180.0), (1.0, 0.2, 180.0))]
    bw = metrics.bandwidth_scan(reversed(pts))
    assert 0.2 < bw.frequency < 0.3 and bw.bracket == (0.2, 0.3)
    assert math.radians(60.0) < bw.phase_lag < math.radians(120.0)
    assert math.isnan(metrics.bandwidth_scan(pts[:3]).frequency), 'never below: not bracketed'
    assert math.isnan(metrics.bandwidth_scan(pts[3:4]).frequency), 'below from the start'


# -- the robustness goals, short runs ------------------------------------------------------

STEP = Move('up 15 deg, held', 0.0, ((8.0, 15 * DEG),), lead_in=4.0)


def _goals(case, config, move=STEP, seed=3):
    ctl = make_controller('smc', config)
    trace = run_case(case, move, ctl, PlantParameters(), seed=seed)
    f = hold_metrics(move, trace, cycle_window=3.0, steady_window=2.0)
    return {k: f[k] for k in GOALS}


def _met(figures):
    return all(figures[k] < v for k, v in GOALS.items())


LAG = PlantCase('heating lag 100 ms', heating_lag=0.1)


def test_an_unbudgeted_heating_lag_overshoots():
    """Today's design (slopes for a lag-free loop) on a 100 ms heating lag: the stop lands
    degrees late (the LPV lag margin of the second-order surface is 41-72 ms, test_lpv)."""
    figures = _goals(LAG, ControllerConfig())
    assert figures['overshoot'] > 1.5 * DEG


def test_a_budgeted_heating_lag_meets_the_goals_on_a_step_from_rest():
    """Slopes scheduled on the stop delay plus the 100 ms lag budget: the step meets the
    goals on the lagged plant."""
    figures = _goals(LAG, ControllerConfig(heating_lag_s=0.1))
    assert _met(figures), {k: math.degrees(v) for k, v in figures.items()}


HOLDS = Move('15, 0, 10 deg', 0.0, tuple((12.0, a * DEG) for a in (15.0, 0.0, 10.0)),
             lead_in=4.0)


def test_the_goals_hold_with_a_100_ms_heating_lag_on_every_move():
    """With the lag budget the approach rate is capped (the heat still in the lag when the
    law stops must not carry the move past the knee): every move of the holds meets the goals,
    the up-move from the cooling branch included."""
    figures = _goals(LAG, ControllerConfig(heating_lag_s=0.1), HOLDS)
    assert _met(figures), {k: math.degrees(v) for k, v in figures.items()}


def test_without_the_approach_cap_the_lagged_holds_overshoot():
    """The cap is what meets them: the same budget with an uncapped reaching slope overshoots
    on the lagged plant (the heat in the lag carries the stop past the knee)."""
    class Uncapped(SlidingModeController):
        def _latency_changed(self):
            super()._latency_changed()
            self.approach_rate = math.inf

    ctl = Uncapped(ControllerConfig(heating_lag_s=0.1))
    trace = run_case(LAG, HOLDS, ctl, PlantParameters(), seed=3)
    f = hold_metrics(HOLDS, trace, cycle_window=3.0, steady_window=2.0)
    assert not _met({k: f[k] for k in GOALS})


def test_the_goals_hold_with_three_times_the_potentiometer_noise():
    """The hold band decides on the filtered error and freezes the power: three times the
    designed noise no longer makes the hold hunt (it did by 1-3 deg through the gap)."""
    case = PlantCase('pot noise x3', noise_scale=3.0)
    assert _met(_goals(case, ControllerConfig(heating_lag_s=0.1), HOLDS))


@pytest.mark.parametrize('case', [PlantCase('nominal'),
                                  PlantCase('pot noise x3', noise_scale=3.0)],
                         ids=lambda c: c.name)
def test_on_the_truth_plant_the_hold_band_ends_the_hunting(case):
    """The node's design (lag budget 0.1 s) on the truth plant: without the hold band the holds
    hunt through the hysteresis gap by more than the 0.5 deg goal; with it they meet every goal
    (measured: 0.66 / 0.79 deg without, 0.00 / 0.09 deg with)."""
    from bowden_servo_ros.core.model.truth import TruthParameters, TruthPlant, design_parameters
    truth = TruthParameters()
    figures = {}
    for band in (-1.0, 0.0):
        config = ControllerConfig(plant=design_parameters(truth), heating_lag_s=0.1,
                                  hold_band_rad=band)
        trace = run_case(case, HOLDS, make_controller('smc', config), truth, seed=3,
                         plant_factory=TruthPlant)
        f = hold_metrics(HOLDS, trace, cycle_window=6.0, steady_window=4.0)
        figures[band] = {k: f[k] for k in GOALS}
    assert _met(figures[-1.0]), {k: math.degrees(v) for k, v in figures[-1.0].items()}
    assert figures[0.0]['limit_cycle'] > GOALS['limit_cycle'], figures[0.0]
