"""The state estimator (core.model.estimator) against the truth plant, and its node.

Core: the SMC in closed loop on the truth plant (bench_estimator.run, the benchmark's loop),
the estimator on the design model fed the potentiometer's angle and the applied duty. The
node's serialised messages against rclpy's own (de)serialisation. Node: the simulator (4x real
time, /clock) and the estimator as processes, servo/estimate against simulator/truth; and the
estimator process fed servo/state samples by the test, its estimates against the core's.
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

def test_the_node_publishes_an_estimate_per_sample_near_the_truth(ros, process):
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
    # Queues of 2.5 s at 4x: the estimates come in 20 ms batches (16 at once at 4x), and one
    # spin_once serves one of them at a time, so a short queue of truths overflowed meanwhile.
    node.create_subscription(ServoEstimate, f'{ns}/servo/estimate', estimates.append, 2000)
    node.create_subscription(PlantTruth, f'{ns}/simulator/truth', truths.append, 2000)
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
    # One estimate per servo/state, stamped as it: simulator/truth (reliable, one per tick,
    # the joint_states' and servo/state's stamp) is the reference.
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


# --- the node's serialised messages -----------------------------------------------------------

def _servo_state(joint, stamp_ns, position, duty, supply, frame_id=''):
    from bowden_servo_msgs.msg import ServoState
    from bowden_servo_ros.ros import conversions
    msg = ServoState(joint_name=joint, potentiometer_counts=1234, potentiometer_full_scale=4095,
                     position=position, duty_applied=duty, duty_commanded=0.875,
                     supply_voltage=supply, heater_enabled=True, fault_flags=2,
                     command_latency=0.004)
    msg.header.stamp = conversions.time_from_ns(stamp_ns)
    msg.header.frame_id = frame_id
    return msg


def test_servo_state_is_read_from_its_bytes_whatever_the_string_lengths():
    from rclpy.serialization import serialize_message
    from bowden_servo_ros.ros import conversions
    # Every alignment of the fields after the two strings.
    for joint in ('j', 'ab', 'abc', 'wrist', 'servo_joint', 'x' * 13):
        for frame_id in ('', 'f', 'fr', 'fra'):
            data = serialize_message(_servo_state(joint, 12_000_000_345, -0.625, 0.375, 9.5,
                                                  frame_id))
            assert conversions.servo_state_fields_from_cdr(data) == (
                12_000_000_345, joint, -0.625, 0.375, 9.5), (joint, frame_id)
    data = serialize_message(_servo_state('servo_joint', 1, math.nan, 0.0, math.inf))
    fields = conversions.servo_state_fields_from_cdr(data)
    assert math.isnan(fields[2]) and fields[4] == math.inf
    for bad in (b'', data[:30], b'\x00\x01\x00\x00' + b'\xff' * 40, b'\x01' + data[1:]):
        with pytest.raises(CommandError, match='servo/state refused'):
            conversions.servo_state_fields_from_cdr(bad)
    late = bytearray(data)
    late[8:12] = (1_000_000_000).to_bytes(4, 'little')   # nanosec
    with pytest.raises(CommandError, match='nanosec 1000000000'):
        conversions.servo_state_fields_from_cdr(bytes(late))


def test_the_packed_estimate_is_the_servo_estimate_rclpy_reads():
    from rclpy.serialization import deserialize_message
    from bowden_servo_msgs.msg import ServoEstimate
    from bowden_servo_ros.core.model.estimator import Estimate
    from bowden_servo_ros.ros import conversions
    estimates = [
        Estimate(time=0.0, temperature=81.25, temperature_variance=0.5, tube_temperature=60.5,
                 tube_temperature_variance=2.25, martensite_fraction=0.375,
                 martensite_fraction_variance=1e-4, branch=HEATING, branch_slope=-0.0625,
                 heating_power=2.5),
        Estimate(time=0.0, temperature=22.0, temperature_variance=100.0,
                 tube_temperature=math.nan, tube_temperature_variance=math.nan,
                 martensite_fraction=1.0, martensite_fraction_variance=0.25, branch=COOLING,
                 branch_slope=0.0, heating_power=0.0)]
    for joint in ('j', 'ab', 'abc', 'wrist', 'servo_joint'):
        out = conversions.ServoEstimateOut(joint)
        for stamp_ns, e in zip((3_500_000_000, 2 ** 33 + 999_999_999), estimates):
            got = deserialize_message(out.serialised(stamp_ns, e), ServoEstimate)
            want = conversions.servo_estimate_to_ros(joint, conversions.time_from_ns(stamp_ns),
                                                     e)
            for name in ServoEstimate.get_fields_and_field_types():
                a, b = getattr(got, name), getattr(want, name)
                assert a == b or (math.isnan(a) and math.isnan(b)), (joint, name, a, b)


# --- the node fed by hand ---------------------------------------------------------------------

def test_the_node_estimates_each_servo_state_sample_as_the_core_does(ros, process):
    """One estimate per sample with an angle, stamped as it, equal to the core's on the same
    samples; another joint's sample and a malformed supply are refused (counted), a sample
    without an angle (the hardware's link lost) gives no estimate."""
    from diagnostic_msgs.msg import DiagnosticArray
    from bowden_servo_msgs.msg import ServoEstimate, ServoState
    from bowden_servo_ros.nodes.estimator_node import DEFAULTS
    from conftest import executable, TOP
    ns = '/est_samples'
    est = process([executable('estimator'), '--ros-args', '--params-file',
                   TOP / 'config/estimator.yaml', '-r', f'__ns:={ns}', '-p',
                   'diagnostics_period:=0.2'])
    node = ros.node('sample_source')
    estimates, diagnostics = [], []
    sub = node.create_subscription(ServoEstimate, f'{ns}/servo/estimate', estimates.append,
                                   1000)
    node.create_subscription(DiagnosticArray, '/diagnostics', diagnostics.append, 100)
    pub = node.create_publisher(ServoState, f'{ns}/servo/state', 100)
    # matched at both ends, not only seen in the graph: an estimate sent before its reader is
    # matched is gone (volatile), and the count below would then be short of the first ones
    assert ros.spin_until(lambda: pub.get_subscription_count() and sub.get_publisher_count(),
                          30), est.output()
    core = StateEstimator(DEFAULTS)
    t0 = 100_000_000_000
    samples, expected = [], []
    duty, supply = 0.0, 10.0
    for k in range(100):
        stamp = t0 + k * 5_000_000
        d = 0.5 if k >= 10 else 0.0
        angle = core.angle_of(max(0.0, 1.0 - 0.004 * max(0, k - 20)))
        if k == 60:
            samples.append(_servo_state('elbow_joint', stamp, angle, d, 10.0))   # not ours
            continue
        if k == 61:
            samples.append(_servo_state('servo_joint', stamp, math.nan, d, 10.0))  # no angle
            duty = d
            continue
        if k == 62:   # a supply that is no reading: the last good duty and supply are used
            samples.append(_servo_state('servo_joint', stamp, angle, 0.25, 99.0))
        else:
            samples.append(_servo_state('servo_joint', stamp, angle, d, 10.0))
            duty, supply = d, 10.0
        expected.append((stamp, core.update(stamp * 1e-9, angle, duty, supply)))
    for k in range(0, len(samples), 10):   # at 200 Hz, in the node's 20 ms batches
        for msg in samples[k:k + 10]:
            pub.publish(msg)
        ros.spin_until(lambda: False, 0.05)
    assert ros.spin_until(lambda: len(estimates) >= len(expected), 10), (len(estimates),
                                                                         est.output())
    assert len(expected) == 98
    assert [conversions_ns(m.header.stamp) for m in estimates] == [s for s, _ in expected]
    for m, (_, e) in zip(estimates, expected):
        assert m.joint_name == 'servo_joint'
        assert (m.wire_temperature, m.wire_temperature_variance, m.tube_temperature,
                m.martensite_fraction, m.martensite_fraction_variance, m.branch,
                m.branch_slope, m.heating_power) == (
            e.temperature, e.temperature_variance, e.tube_temperature, e.martensite_fraction,
            e.martensite_fraction_variance, e.branch, e.branch_slope, e.heating_power)
    assert estimates[-1].heating_power > 0.0 and estimates[-1].wire_temperature > 25.0

    def counters():
        for array in reversed(diagnostics):
            for status in array.status:
                if status.name.startswith(f'{ns}/estimator'):
                    return {kv.key: kv.value for kv in status.values}
        return {}
    assert ros.spin_until(lambda: counters().get('estimates published') == '98', 5), counters()
    c = counters()
    assert (c['messages refused'], c['samples without an angle']) == ('2', '1'), c
    assert 'is for joint' in est.output() and 'supply_voltage 99.0 V' in est.output()
    assert est.stop() == 0, est.output()


def conversions_ns(stamp):
    from bowden_servo_ros.ros import conversions
    return conversions.time_to_ns(stamp)
