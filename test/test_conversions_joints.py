"""Conversions of the nodes serving several joints, simulator side (ros/conversions.py).

Each reused message goes through CDR as publish sends it (the JointState serialised, the
arrays kept as their serialised bytes and deserialised here), filled twice: the second tick's
values arrive whole, nothing of the first left over.
"""

import math

from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState

from bowden_servo_msgs.msg import HeaterCommandArray, PlantTruthArray, ServoStateArray

from bowden_servo_ros.ros import conversions as c

NAMES = ['thumb', 'index', 'middle']


def wire(msg):
    return deserialize_message(serialize_message(msg), type(msg))


def test_joint_states_of_several_joints_refilled_in_place():
    out = c.JointStatesOut(NAMES)
    first = wire(out.fill(c.time_from_ns(1_500_000_000), [0.1, -0.2, 0.3], [1.0, 2.0, 3.0]))
    msg = out.fill(c.time_from_ns(1_505_000_000), [0.4, 0.5, -0.6], [-1.0, 0.0, 7.5])
    assert msg is out.msg
    back = wire(msg)
    assert isinstance(back, JointState) and list(back.name) == NAMES
    assert list(back.position) == [0.4, 0.5, -0.6] and list(back.velocity) == [-1.0, 0.0, 7.5]
    assert c.time_to_ns(back.header.stamp) == 1_505_000_000 and not list(back.effort)
    assert list(first.position) == [0.1, -0.2, 0.3]


def test_joint_states_as_bytes_are_the_message_fill_makes():
    out = c.JointStatesOut(NAMES)
    for stamp_ns, positions, velocities in ((1_500_000_000, [0.1, -0.2, 0.3], [1.0, 2.0, 3.0]),
                                            (1_505_000_007, [0.4, math.nan, -0.6],
                                             [-1.0, 0.0, math.inf])):
        stamp = c.time_from_ns(stamp_ns)
        back = deserialize_message(out.serialised(stamp, positions, velocities), JointState)
        made = wire(out.fill(stamp, positions, velocities))
        assert list(back.name) == list(made.name) == NAMES
        assert back.header == made.header and c.time_to_ns(back.header.stamp) == stamp_ns
        for field in ('position', 'velocity'):
            assert [repr(v) for v in getattr(back, field)] == \
                [repr(v) for v in getattr(made, field)]
        assert not list(back.effort)
        assert [repr(v) for v in back.position] == [repr(v) for v in positions]


def test_servo_states_field_for_field():
    out = c.ServoStatesOut(NAMES, [4095, 1023, 65535])
    stamp = c.time_from_ns(2_000_000_007)
    for tick in range(2):
        for i in range(3):
            out.fill(i, stamp, 100 * i + tick, 0.1 * i - tick, 0.25 * i, 0.5, 10.0 + i,
                     i if tick else 0, math.nan if i == 0 else 0.001 * i)
    back = deserialize_message(out.publishable(stamp), ServoStateArray)
    assert c.time_to_ns(back.header.stamp) == 2_000_000_007
    assert [s.joint_name for s in back.servos] == NAMES
    for i, s in enumerate(back.servos):
        assert (s.potentiometer_counts, s.potentiometer_full_scale) == (100 * i + 1,
                                                                        [4095, 1023, 65535][i])
        assert (s.position, s.duty_applied, s.duty_commanded, s.supply_voltage) == (
            0.1 * i - 1, 0.25 * i, 0.5, 10.0 + i)
        assert s.heater_enabled and s.fault_flags == i
        assert c.time_to_ns(s.header.stamp) == 2_000_000_007
    assert math.isnan(back.servos[0].command_latency)
    assert back.servos[2].command_latency == 0.002


def test_plant_truths_field_for_field():
    out = c.PlantTruthsOut(NAMES)
    stamp = c.time_from_ns(3_000_000_000)
    for i in range(3):
        out.fill(i, stamp, 30.0 + i, math.nan if i == 1 else 25.0, 4e7, 0.9 - 0.1 * i,
                 (-1) ** i, 0.01 * i, -0.5, 1.5 * i, 19.0 + i, -0.01 * i)
    back = deserialize_message(out.publishable(stamp), PlantTruthArray)
    assert [t.joint_name for t in back.joints] == NAMES
    for i, t in enumerate(back.joints):
        assert (t.wire_temperature, t.wire_stress, t.martensite_fraction, t.branch) == (
            30.0 + i, 4e7, 0.9 - 0.1 * i, (-1) ** i)
        assert (t.position, t.velocity, t.heating_power, t.wire_resistance, t.load_torque) == (
            0.01 * i, -0.5, 1.5 * i, 19.0 + i, -0.01 * i)
        assert c.time_to_ns(t.header.stamp) == 3_000_000_000
    assert math.isnan(back.joints[1].tube_temperature) and back.joints[0].tube_temperature == 25.0


def command(names, duties, source_ns=5_000_000, stamp_sec=1):
    msg = HeaterCommandArray(joint_names=names, duty=duties)
    msg.header.stamp.sec = stamp_sec
    msg.source_stamp = c.time_from_ns(source_ns)
    return wire(msg)


def test_heater_duties_take_ours_ignore_others_and_refuse_per_joint():
    duties, refused = c.heater_duties_from_ros(
        command(['pinky', 'index', 'thumb'], [0.9, 0.25, 1.0]), NAMES)
    assert duties == {'index': 0.25, 'thumb': 1.0} and refused == []
    duties, refused = c.heater_duties_from_ros(
        command(['thumb', 'index', 'middle', 'other'], [math.nan, 1.5, 0.3, -7.0]), NAMES)
    assert duties == {'thumb': 0.0, 'index': 0.0, 'middle': 0.3}
    assert [name for name, _ in refused] == ['thumb', 'index']
    assert 'nan' in refused[0][1] and '1.5' in refused[1][1]
    duties, refused = c.heater_duties_from_ros(command(['index', 'index'], [0.2, 0.2]), NAMES)
    assert duties == {'index': 0.0} and refused[0][0] == 'index' and '2 times' in refused[0][1]
    # Another node's joints only: nothing for us, nothing refused.
    assert c.heater_duties_from_ros(command(['pinky'], [math.inf]), NAMES) == ({}, [])


def test_a_malformed_heater_array_is_no_command_for_any_of_our_joints():
    duties, refused = c.heater_duties_from_ros(command(['thumb', 'pinky'], [0.5]), NAMES)
    assert duties == {'thumb': 0.0} and 'joint_names but 1 duties' in refused[0][1]
    bad = command(['thumb', 'index'], [0.5, 0.5])
    bad.source_stamp.nanosec = 2_000_000_000
    duties, refused = c.heater_duties_from_ros(bad, NAMES)
    assert duties == {'thumb': 0.0, 'index': 0.0}
    assert all('source_stamp' in reason for _, reason in refused)
