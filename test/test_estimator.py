"""The state estimator (core.model.estimator) against the truth plant, and its node.

Core: the SMC in closed loop on the truth plant (bench_estimator.run, the benchmark's loop),
the estimator on the design model fed the potentiometer's angle and the applied duty. Node: the
simulator (4x real time, /clock) and the estimator as processes; servo/estimate against
simulator/truth.
"""

import math
import pathlib
import sys

import numpy as np
import pytest

from bowden_servo_ros.core.control.moves import Move
from bowden_servo_ros.core.errors import CommandError, ParameterError
from bowden_servo_ros.core.model.estimator import EstimatorConfig, StateEstimator
from bowden_servo_ros.core.model.plant import COOLING, HEATING
from bowden_servo_ros.core.model.truth import TruthParameters, design_parameters

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent / 'benchmarks'))
import bench_estimator as bench  # noqa: E402

DESIGN = design_parameters(TruthParameters())
DEG = math.radians
STEPS = Move('steps', DEG(0.0), ((6.0, DEG(25.0)), (8.0, DEG(-10.0)), (6.0, DEG(15.0))),
             lead_in=3.0)


def test_the_angle_map_inverts_and_bad_input_is_refused():
    est = StateEstimator(EstimatorConfig(plant=DESIGN))
    for xi in (0.0, 0.1, 0.5, 0.93, 1.0):
        assert est.xi_of(est.angle_of(xi)) == pytest.approx(xi, abs=1e-9)
    assert est.angle_of(0.0) > est.angle_of(1.0)   # heating (xi -> 0) turns towards +45 deg
    with pytest.raises(CommandError):
        est.update(0.0, math.nan, 0.0, 10.0)
    with pytest.raises(ParameterError):   # G_wt must exceed the series conductance (0.086 W/K)
        EstimatorConfig(plant=DESIGN, wire_tube_conductance=0.05)
    with pytest.raises(ParameterError):
        EstimatorConfig(plant=DESIGN, hysteresis_std_k=-1.0)


def test_at_rest_cold_it_reads_ambient_and_martensite():
    est = StateEstimator(EstimatorConfig(plant=DESIGN))
    for k in range(400):
        e = est.update(k * 0.005, est.angle_of(1.0), 0.0, 10.0)
    assert e.temperature == pytest.approx(DESIGN.ambient_temperature, abs=0.5)
    assert e.martensite_fraction == pytest.approx(1.0, abs=1e-3)
    assert 0.0 < e.temperature_variance < 10.0 ** 2
    assert e.branch in (HEATING, COOLING)
    # Time running back (a restarted simulator) starts again instead of predicting backwards.
    e = est.update(0.5, est.angle_of(1.0), 0.0, 10.0)
    assert math.isfinite(e.temperature) and e.time == 0.5


def test_it_tracks_temperature_and_phase_on_moves_with_honest_variances():
    out = bench.run(STEPS)
    f = bench.figures(out, STEPS.lead_in)
    # Bounds: the benchmark gives 0.3-1.7 K RMS on the standard moves, xi to 0.001.
    assert f['rms_T'] < 2.0, f
    assert f['max_T'] < 6.0, f
    assert f['rms_xi'] < 0.005, f
    assert f['max_xi'] < 0.05, f
    # Not overconfident: 95 % of the samples within 2 sd (a Gaussian: 95.4 %), NEES <= 1.5.
    assert f['within_2sd_T'] > 0.95, f
    assert f['nees_T'] < 1.5, f
    assert f['nees_xi'] < 3.0, f
    # The tube node too: within a few K (it is seen only through the wire).
    m = out['t'] >= STEPS.lead_in
    assert np.sqrt(np.mean((out['Tte'][m] - out['Tt'][m]) ** 2)) < 4.0
    # The branch is the truth's most of the time (they differ in the 2 K reversal band).
    assert np.mean(out['branch'][m] == out['branch_true'][m]) > 0.7


def test_it_recovers_from_a_start_20_k_off():
    for offset in (20.0, -20.0):
        out = bench.run(STEPS, start_offset_k=offset)
        err = out['Te'] - out['T']
        # The prior spread covers the wrong start (it is told 20 K), then the error shrinks.
        assert abs(err[0]) == pytest.approx(20.0, abs=0.5)
        assert out['Tv'][0] >= 19.0 ** 2
        recovery = bench.recovery_time(out)
        assert recovery < 12.0, (offset, recovery)
        after = out['t'] >= recovery
        assert np.sqrt(np.mean(err[after] ** 2)) < 2.0


# --- the node ---------------------------------------------------------------------------------

def test_the_node_publishes_an_estimate_per_joint_states_near_the_truth(ros, process):
    from bowden_servo_msgs.msg import HeaterCommand, PlantTruth, ServoEstimate

    from conftest import executable, TOP
    ns = '/est_test'
    sim = process([executable('simulator'), '--ros-args', '--params-file',
                   TOP / 'config/simulator.yaml', '-r', f'__ns:={ns}', '-p', 'time_scale:=4.0',
                   '-p', 'publish_clock:=true', '-p', 'safety.command_timeout:=0.25'])
    est = process([executable('estimator'), '--ros-args', '--params-file',
                   TOP / 'config/estimator.yaml', '-r', f'__ns:={ns}', '-p',
                   'use_sim_time:=true'])
    node = ros.node('estimate_checker')
    estimates, truths = [], []
    node.create_subscription(ServoEstimate, f'{ns}/servo/estimate', estimates.append, 100)
    node.create_subscription(PlantTruth, f'{ns}/simulator/truth', truths.append, 100)
    pub = node.create_publisher(HeaterCommand, f'{ns}/servo/heater_command', 10)
    assert ros.spin_until(lambda: len(estimates) > 10 and pub.get_subscription_count(), 60), \
        sim.output() + est.output()
    e = estimates[-1]
    assert e.joint_name == 'servo_joint'
    assert e.martensite_fraction == pytest.approx(1.0, abs=0.01)
    assert abs(e.wire_temperature - 22.0) < 3.0
    # Heat at 0.45 (about 13 W): the wire passes through the transformation; then let it cool.
    duty = {'value': 0.45}
    node.create_timer(0.02, lambda: pub.publish(HeaterCommand(duty=duty['value'])))
    assert ros.spin_until(lambda: truths and truths[-1].martensite_fraction < 0.5, 120), \
        est.output()
    duty['value'] = 0.0
    assert ros.spin_until(lambda: truths and truths[-1].martensite_fraction > 0.7, 120)
    # One estimate per joint_states, stamped as it: simulator/truth (reliable, one per tick,
    # the joint_states' stamp) is the reference; a best-effort subscriber may miss a few.
    assert ros.spin_until(lambda: len(estimates) > 400, 30)
    stamps = sorted({(m.header.stamp.sec, m.header.stamp.nanosec) for m in estimates[-300:-100]})
    truth_stamps = {(m.header.stamp.sec, m.header.stamp.nanosec) for m in truths}
    assert set(stamps) <= truth_stamps
    in_range = [s for s in truth_stamps if stamps[0] <= s <= stamps[-1]]
    assert len(stamps) >= 0.9 * len(in_range)
    seconds = np.array([a + b * 1e-9 for a, b in stamps])
    assert np.median(np.diff(seconds)) == pytest.approx(1.0 / 200.0, rel=1e-6)   # 200 Hz
    # Near the truth of the same stamp, finite, with finite variances.
    by_stamp = {(m.header.stamp.sec, m.header.stamp.nanosec): m for m in truths}
    pairs = [(m, by_stamp[k]) for m in estimates
             if (k := (m.header.stamp.sec, m.header.stamp.nanosec)) in by_stamp]
    assert len(pairs) > 200
    for m, t in pairs:
        for value in (m.wire_temperature, m.wire_temperature_variance, m.tube_temperature,
                      m.martensite_fraction, m.martensite_fraction_variance):
            assert math.isfinite(value)
        assert m.branch in (ServoEstimate.BRANCH_HEATING, ServoEstimate.BRANCH_COOLING)
    err_t = np.array([m.wire_temperature - t.wire_temperature for m, t in pairs])
    err_xi = np.array([m.martensite_fraction - t.martensite_fraction for m, t in pairs])
    assert np.sqrt(np.mean(err_t ** 2)) < 4.0, np.abs(err_t).max()
    assert np.sqrt(np.mean(err_xi ** 2)) < 0.02
    assert est.stop() == 0, est.output()
