"""Conversions of a controller serving several joints: round trips through the real messages."""

import math

from builtin_interfaces.msg import Duration, Time
from hypothesis import given, settings, strategies as st
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from bowden_servo_msgs.msg import ControllerState, ControllerStateArray, HeaterCommandArray

from bowden_servo_ros.core.errors import CommandError
from bowden_servo_ros.ros import conversions

NAMES = ['a', 'b', 'c']


def test_joint_positions_takes_its_own_joints_and_refuses_each_bad_entry_alone():
    msg = JointState(name=['b', 'zz', 'a', 'c', 'c'], position=[0.1, 9.0, 0.2, 0.3, 0.4])
    positions, refused = conversions.joint_positions_from_ros(msg, NAMES)
    assert positions == {'b': 0.1, 'a': 0.2}   # zz is another node's; c is named twice
    assert [name for name, _ in refused] == ['c'] and 'more than once' in refused[0][1]
    msg = JointState(name=['a', 'b'], position=[math.nan, 0.5])
    positions, refused = conversions.joint_positions_from_ros(msg, NAMES, 'joint_states')
    assert positions == {'b': 0.5}
    assert refused == [('a', "joint_states position of 'a' is not finite")]
    # Malformed arrays: no joint of it is taken.
    for bad in (JointState(name=['a', 'b'], position=[0.1]),
                JointState(name=['a', 'b'], position=[0.1, 0.2], velocity=[0.0])):
        positions, refused = conversions.joint_positions_from_ros(bad, NAMES)
        assert positions == {} and [n for n, _ in refused] == ['a', 'b']
    assert conversions.joint_positions_from_ros(JointState(name=['x'], position=[1.0]),
                                                NAMES) == ({}, [])


def test_heater_commands_round_trip():
    msg = conversions.heater_commands_to_ros(['c', 'a'], 5_000_000_123, [0.25, 0.0],
                                             4_000_000_000)
    back = deserialize_message(serialize_message(msg), HeaterCommandArray)
    assert list(back.joint_names) == ['c', 'a'] and list(back.duty) == [0.25, 0.0]
    assert conversions.time_to_ns(back.header.stamp) == 5_000_000_123
    assert conversions.time_to_ns(back.source_stamp) == 4_000_000_000
    # and the receiving side's reading of it
    assert conversions.heater_duties_from_ros(back, ['a', 'c']) == ({'c': 0.25, 'a': 0.0}, [])


@pytest.mark.parametrize('count', [1, 3, 12])
def test_heater_commands_packed_in_place_are_heater_commands_to_ros(count):
    names = [f'joint_{i}' for i in range(count)]
    out = conversions.HeaterCommandsOut(names)
    for stamp_ns, duties, source_ns in (
            (5_000_000_123, [0.25 * (i % 5) for i in range(count)], 4_000_000_000),
            (6_000_000_000, [1.0 - 0.01 * i for i in range(count)], 0),   # refilled whole
            (-5, [0.0] * count, -1)):                                       # negative: 0
        back = deserialize_message(out.serialised(stamp_ns, duties, source_ns),
                                   HeaterCommandArray)
        built = conversions.heater_commands_to_ros(names, stamp_ns, duties, source_ns)
        assert list(back.joint_names) == list(built.joint_names) == names
        assert list(back.duty) == list(built.duty) == duties
        assert back.header.stamp == built.header.stamp
        assert back.source_stamp == built.source_stamp
        assert conversions.time_to_ns(back.header.stamp) == max(0, stamp_ns)
        assert conversions.time_to_ns(back.source_stamp) == max(0, source_ns)


@pytest.mark.parametrize('count', [1, 3, 12])
def test_controller_states_packed_in_place_are_the_message_rclpy_builds(count):
    names = [f'joint_{i}' for i in range(count)]
    algorithms = ['smc' if i % 2 else 'pid' for i in range(count)]
    out = conversions.ControllerStatesOut(names, algorithms)
    expected = ControllerStateArray()
    for step in range(3):   # refilled: each step's values, none of the last one's
        stamp = Time(sec=10 + step, nanosec=1000 * step)
        expected.header.stamp = stamp
        expected.joints = []
        velocities = []
        for i in range(count):
            values = dict(mode=(i + step) % 6, reference=0.1 * i - step, position=-0.2 * i,
                          error=math.nan if (i + step) % 3 == 0 else 0.01 * i,
                          error_rate=1.5 * step, error_acceleration=-3.0,
                          sliding_variable=7.0 * i, duty=0.5 / (i + 1),
                          saturated=(i + step) % 2 == 0)
            s = ControllerState(joint_name=names[i], algorithm=algorithms[i], **values)
            s.header.stamp = stamp
            expected.joints.append(s)
            velocities.append(0.25 * i * step)
            out.fill(i, stamp, reference_velocity=velocities[-1], **values)
        expected.reference_velocity = velocities
        data = out.publishable(stamp)
        back = deserialize_message(data, ControllerStateArray)
        assert len(back.joints) == count
        for got, want in zip(back.joints, expected.joints):
            for field in ('joint_name', 'algorithm', 'mode', 'reference', 'position',
                          'error_rate', 'error_acceleration', 'sliding_variable', 'duty',
                          'saturated'):
                assert getattr(got, field) == getattr(want, field), field
            assert got.error == want.error or math.isnan(got.error) and math.isnan(want.error)
            assert got.header.stamp == stamp
        assert list(back.reference_velocity) == velocities
        assert back.header.stamp == stamp
        assert len(data) == len(serialize_message(expected))   # the same layout

def _point(t, positions, velocities=()):
    return JointTrajectoryPoint(positions=positions, velocities=list(velocities),
                                time_from_start=Duration(sec=int(t),
                                                         nanosec=int(round(t % 1 * 1e9))))


def test_trajectory_from_ros_keeps_names_points_and_the_start():
    msg = JointTrajectory(joint_names=['b', 'a'],
                          points=[_point(0.5, [0.1, 0.2]), _point(1.25, [0.3, 0.4], [0.0, 1.0])])
    msg.header.stamp = Time(sec=3, nanosec=5)
    names, points, start_ns = conversions.trajectory_from_ros(msg)
    assert names == ['b', 'a'] and start_ns == 3_000_000_005
    assert [p.time_from_start_s for p in points] == [0.5, 1.25]
    assert points[0].positions == (0.1, 0.2) and points[0].velocities == ()
    assert points[1].velocities == (0.0, 1.0) and points[1].accelerations == ()
    msg.header.stamp = Time()
    assert conversions.trajectory_from_ros(msg)[2] is None   # 0 = now
    msg.points[1].time_from_start = Duration(sec=-1)
    with pytest.raises(CommandError, match='point 1'):
        conversions.trajectory_from_ros(msg)


def test_the_supply_and_latency_read_from_a_serialised_servo_state_array():
    from bowden_servo_msgs.msg import ServoState, ServoStateArray
    from bowden_servo_ros.core.errors import BowdenServoError
    msg = ServoStateArray()
    msg.header.frame_id = 'board'
    msg.servos = [ServoState(joint_name=name, potentiometer_counts=2048 + i,
                             potentiometer_full_scale=4095, position=0.1 * i,
                             duty_applied=0.5, duty_commanded=0.6, supply_voltage=9.5 + i,
                             heater_enabled=i % 2 == 0, fault_flags=i,
                             command_latency=math.nan if i == 1 else 0.001 * i)
                  for i, name in enumerate(['thumb', 'b', 'a_long_joint_name'])]
    got = conversions.servo_states_supply_from_cdr(serialize_message(msg))
    assert [g[0] for g in got] == ['thumb', 'b', 'a_long_joint_name']
    assert [g[1] for g in got] == [9.5, 10.5, 11.5]
    assert got[0][2] == 0.0 and math.isnan(got[1][2]) and got[2][2] == 0.002
    assert conversions.servo_states_supply_from_cdr(serialize_message(ServoStateArray())) == []
    with pytest.raises(BowdenServoError):
        conversions.servo_states_supply_from_cdr(serialize_message(msg)[:60])


_names = st.lists(st.text(min_size=0, max_size=12), max_size=6)
_values = st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=6)


@settings(max_examples=300, deadline=None)
@given(frame_id=st.text(max_size=9), names=_names, position=_values, velocity=_values,
       effort=_values, sec=st.integers(-2 ** 31, 2 ** 31 - 1),
       nanosec=st.integers(0, 2 ** 32 - 1), again=_names)
def test_joint_states_read_from_bytes_are_what_rclpy_reads(frame_id, names, position, velocity,
                                                           effort, sec, nanosec, again):
    def message(names, frame_id):
        msg = JointState(name=names, position=position, velocity=velocity, effort=effort)
        msg.header.frame_id = frame_id
        msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nanosec
        return serialize_message(msg)

    reader = conversions.JointStatesIn()
    # The same reader for a second message: the names it keeps, and others after them.
    for data in (message(names, frame_id), message(names, frame_id + 'x'),
                 message(again, frame_id), message(names, '')):
        view, back = reader.parse(data), deserialize_message(data, JointState)
        assert (view.header.stamp.sec, view.header.stamp.nanosec) == (back.header.stamp.sec,
                                                                      back.header.stamp.nanosec)
        assert view.header.frame_id == back.header.frame_id
        assert list(view.name) == list(back.name)
        for field in ('position', 'velocity', 'effort'):
            assert [repr(v) for v in getattr(view, field)] == \
                [repr(v) for v in getattr(back, field)]
        own = list(dict.fromkeys(back.name))[:3] + ['not_there']
        assert conversions.joint_positions_from_ros(view, own, 'joint_states') == \
            conversions.joint_positions_from_ros(back, own, 'joint_states')


def test_bytes_that_are_no_joint_state_are_refused_not_misread():
    msg = JointState(name=['thumb', 'index'], position=[0.1, 0.2], velocity=[1.0, 2.0])
    data = serialize_message(msg)
    reader = conversions.JointStatesIn()
    assert list(reader.parse(data).position) == [0.1, 0.2]
    # By the CDR rules the message ends at byte 96 (effort's count); rmw may send more (its
    # buffer's padding). A cut anywhere before that end is refused.
    assert len(data) >= 96
    for end in range(96):
        with pytest.raises(CommandError, match='joint_states'):
            reader.parse(data[:end])
    with pytest.raises(CommandError, match='not CDR'):
        reader.parse(b'\x07\x01\x00\x00' + data[4:])
