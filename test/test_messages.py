"""Every custom message crosses two processes intact (real rclpy, real DDS)."""

import math
import pathlib

from builtin_interfaces.msg import Time
from rclpy.qos import QoSDurabilityPolicy, QoSProfile, QoSReliabilityPolicy

from bowden_servo_msgs.msg import ControllerState, HeaterCommand, PlantTruth, ServoState

HERE = pathlib.Path(__file__).parent


def filled_messages():
    """One message of each type with every field set to a distinctive value."""
    stamp = Time(sec=1_700_000_123, nanosec=456_789)
    heater = HeaterCommand(duty=0.625, source_stamp=Time(sec=3, nanosec=999_999_999))
    heater.header.stamp, heater.header.frame_id = stamp, 'servo'
    state = ServoState(joint_name='elbow', potentiometer_counts=3071,
                       potentiometer_full_scale=4095, position=-0.5, duty_applied=0.25,
                       duty_commanded=0.75, supply_voltage=9.5, heater_enabled=True,
                       fault_flags=ServoState.FAULT_DUTY_CAPPED | ServoState.FAULT_LINK_LOST,
                       command_latency=0.0035)
    state.header.stamp = stamp
    control = ControllerState(joint_name='elbow', algorithm='smc',
                              mode=ControllerState.MODE_HOLDING, reference=0.7, position=0.69,
                              error=0.01, error_rate=-0.02, error_acceleration=0.5,
                              sliding_variable=-1.25, duty=0.125, saturated=True)
    control.header.stamp = stamp
    truth = PlantTruth(joint_name='elbow', wire_temperature=81.5, martensite_fraction=0.125,
                       branch=PlantTruth.BRANCH_HEATING, position=0.3, velocity=-0.1,
                       heating_power=12.5, wire_resistance=3.9, load_torque=0.0098)
    truth.header.stamp = stamp
    return {'heater': heater, 'state': state, 'control': control, 'truth': truth}


def test_constants_are_distinct_bits():
    faults = [v for k, v in vars(ServoState).items() if k.startswith('FAULT_') and v]
    assert len(faults) == 8
    assert all(v & (v - 1) == 0 for v in faults), 'each fault is one bit'
    assert len(set(faults)) == len(faults)
    modes = [v for k, v in vars(ControllerState).items() if k.startswith('MODE_')]
    assert sorted(modes) == list(range(6))


def test_every_custom_message_crosses_two_processes(ros, process, python):
    sent = filled_messages()
    types = {'heater': 'bowden_servo_msgs/msg/HeaterCommand',
             'state': 'bowden_servo_msgs/msg/ServoState',
             'control': 'bowden_servo_msgs/msg/ControllerState',
             'truth': 'bowden_servo_msgs/msg/PlantTruth'}
    echo = process([python, HERE / 'helpers/echo.py']
                   + [f'/roundtrip/{k}={v}' for k, v in types.items()])
    assert echo.wait_for_line(lambda line: line == 'ready', 20), echo.output()
    node = ros.node('roundtrip_test')
    qos = QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE,
                     durability=QoSDurabilityPolicy.VOLATILE)
    received = {}
    pubs = {}
    for key, msg in sent.items():
        pubs[key] = node.create_publisher(type(msg), f'/roundtrip/{key}', qos)
        node.create_subscription(type(msg), f'/roundtrip/{key}/echo',
                                 lambda m, key=key: received.setdefault(key, m), qos)

    def all_matched():
        return all(p.get_subscription_count() > 0 for p in pubs.values()) and all(
            node.count_publishers(f'/roundtrip/{k}/echo') > 0 for k in sent)

    assert ros.spin_until(all_matched, 20), 'echo process not discovered'

    def publish_until_echoed():
        for key, pub in pubs.items():
            if key not in received:
                pub.publish(sent[key])
        return len(received) == len(sent)

    assert ros.spin_until(publish_until_echoed, 20), f'echoed only {sorted(received)}'
    for key, msg in sent.items():
        assert received[key] == msg, key
    assert math.isclose(received['heater'].duty, 0.625)
