"""Conversions between messages and plain values round-trip, and refuse what is malformed."""

import math

from hypothesis import given, settings, strategies as st
import pytest
from sensor_msgs.msg import JointState

from bowden_servo_ros.core.errors import CommandError
from bowden_servo_ros.ros import conversions


@settings(derandomize=True, max_examples=200)
@given(st.integers(min_value=0, max_value=2 ** 62))
def test_time_round_trips_in_nanoseconds(ns):
    assert conversions.time_to_ns(conversions.time_from_ns(ns)) == ns


def test_time_in_seconds():
    stamp = conversions.time_from_ns(12_250_000_000)
    assert (stamp.sec, stamp.nanosec) == (12, 250_000_000)
    assert conversions.time_to_seconds(stamp) == 12.25


@settings(derandomize=True, max_examples=200)
@given(st.floats(-math.pi, math.pi), st.floats(-100, 100), st.integers(0, 2 ** 40))
def test_joint_state_round_trips(position, velocity, ns):
    msg = conversions.joint_state_to_ros('j', ns, position, velocity)
    assert conversions.joint_position_from_ros(msg, 'j') == position
    assert conversions.joint_velocity_from_ros(msg, 'j') == velocity
    assert conversions.time_to_ns(msg.header.stamp) == ns


def test_joint_position_is_found_by_name():
    msg = JointState(name=['a', 'servo_joint', 'b'], position=[1.0, 0.25, 3.0])
    assert conversions.joint_position_from_ros(msg, 'servo_joint') == 0.25
    assert conversions.joint_velocity_from_ros(msg, 'servo_joint') is None


@pytest.mark.parametrize('msg, match', [
    (JointState(name=['other'], position=[0.1]), 'no entry named'),
    (JointState(name=['j', 'k'], position=[0.1]), '2 names but 1 positions'),
    (JointState(name=['j'], position=[0.1], velocity=[1.0, 2.0]), 'velocity'),
    (JointState(name=['j'], position=[math.nan]), 'not finite'),
    (JointState(name=['j'], position=[math.inf]), 'not finite'),
])
def test_malformed_joint_commands_are_refused(msg, match):
    with pytest.raises(CommandError, match=match):
        conversions.joint_position_from_ros(msg, 'j')


@settings(derandomize=True, max_examples=100)
@given(st.floats(0.0, 1.0), st.integers(0, 2 ** 40), st.integers(0, 2 ** 40))
def test_heater_command_round_trips(duty, ns, source_ns):
    msg = conversions.heater_command_to_ros(ns, duty, source_ns)
    assert conversions.heater_duty_from_ros(msg) == duty
    assert conversions.time_to_ns(msg.header.stamp) == ns
    assert conversions.time_to_ns(msg.source_stamp) == source_ns


@pytest.mark.parametrize('duty', [-0.01, 1.01, math.nan, math.inf, -math.inf])
def test_heater_duty_outside_the_unit_interval_is_refused(duty):
    with pytest.raises(CommandError, match=r'not in \[0, 1\]'):
        conversions.heater_duty_from_ros(conversions.heater_command_to_ros(0, duty))


@pytest.mark.parametrize('field, sec, nanosec, match', [
    ('header', 0, 1_000_000_000, r'header\.stamp\.nanosec .* not below 1e9'),
    ('header', -1, 0, r'header\.stamp\.sec -1 is negative'),
    ('source_stamp', 0, 2_000_000_000, r'source_stamp\.nanosec .* not below 1e9'),
])
def test_a_heater_command_with_a_malformed_stamp_is_refused(field, sec, nanosec, match):
    msg = conversions.heater_command_to_ros(0, 0.9)
    stamp = msg.header.stamp if field == 'header' else msg.source_stamp
    stamp.sec, stamp.nanosec = sec, nanosec
    with pytest.raises(CommandError, match=match):
        conversions.heater_duty_from_ros(msg)


@pytest.mark.parametrize('topic', ['joint_command', 'joint_states'])
def test_a_refusal_names_the_topic_it_came_on(topic):
    with pytest.raises(CommandError, match=f'^{topic} refused: .*not finite'):
        conversions.joint_position_from_ros(JointState(name=['j'], position=[math.nan]), 'j',
                                            topic)


@pytest.mark.parametrize('topic', ['joint_command', 'joint_states'])
def test_a_joint_named_twice_is_refused(topic):
    # Before, the first entry won silently.
    msg = JointState(name=['j', 'k', 'j'], position=[0.1, 0.2, 0.3])
    with pytest.raises(CommandError, match=f"^{topic} refused: names 'j' 2 times"):
        conversions.joint_position_from_ros(msg, 'j', topic)
    # A duplicate of another joint is that joint's sender's business.
    msg = JointState(name=['k', 'j', 'k'], position=[0.1, 0.2, 0.3])
    assert conversions.joint_position_from_ros(msg, 'j', topic) == 0.2


def stamp(sec, nanosec):
    msg = JointState()
    msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nanosec
    return msg.header.stamp


def test_a_stamp_is_a_time_or_refused():
    assert conversions.stamp_to_ns(stamp(3, 999_999_999), 'joint_command') == 3_999_999_999
    with pytest.raises(CommandError, match='joint_command refused: .*nanosec 1000000000'):
        conversions.stamp_to_ns(stamp(3, 1_000_000_000), 'joint_command')
    with pytest.raises(CommandError, match='joint_states refused: .*nanosec 4294967295'):
        conversions.stamp_to_ns(stamp(0, 2 ** 32 - 1), 'joint_states')
    with pytest.raises(CommandError, match='sec -1 is negative'):
        conversions.stamp_to_ns(stamp(-1, 0), 'joint_command')


def test_an_estimate_becomes_a_servo_estimate_field_for_field():
    from dataclasses import fields
    from rclpy.serialization import deserialize_message, serialize_message
    from bowden_servo_msgs.msg import ServoEstimate
    from bowden_servo_ros.core.model.estimator import Estimate
    estimate = Estimate(time=1.5, temperature=81.25, temperature_variance=0.5,
                        tube_temperature=float('nan'), tube_temperature_variance=float('nan'),
                        martensite_fraction=0.375, martensite_fraction_variance=1e-4,
                        branch=-1, branch_slope=-0.0625, heating_power=2.5)
    msg = deserialize_message(serialize_message(conversions.servo_estimate_to_ros(
        'j', stamp(1, 500_000_000), estimate)), ServoEstimate)
    assert msg.joint_name == 'j' and conversions.stamp_to_ns(msg.header.stamp, 'x') == 1.5e9
    wire = {'temperature': 'wire_temperature',
            'temperature_variance': 'wire_temperature_variance'}
    for f in fields(Estimate):
        if f.name == 'time':   # the stamp's
            continue
        mine, theirs = getattr(estimate, f.name), getattr(msg, wire.get(f.name, f.name))
        assert mine == theirs or (math.isnan(mine) and math.isnan(theirs)), f.name
