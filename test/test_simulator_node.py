"""The simulator node: heated from another process, its parameters, its safety rules."""

import math

import pytest

from rcl_interfaces.srv import SetParameters
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import JointState

from bowden_servo_msgs.msg import HeaterCommand, PlantTruth, ServoState

from conftest import executable, TOP

PARAMS = TOP / 'config/simulator.yaml'


class Recorder:
    """Keeps the latest messages of the simulator's topics."""

    def __init__(self, node, ns=''):
        self.joint = []
        self.state = []
        self.truth = []
        node.create_subscription(JointState, f'{ns}/joint_states', self.joint.append,
                                 qos_profile_sensor_data)
        node.create_subscription(ServoState, f'{ns}/servo/state', self.state.append, 10)
        node.create_subscription(PlantTruth, f'{ns}/simulator/truth', self.truth.append, 10)


def start_simulator(process, *ros_args):
    return process([executable('simulator'), '--ros-args', '--params-file', PARAMS,
                    '-r', '__ns:=/sim_test', *ros_args])


def test_heating_raises_the_angle_and_the_command_timeout_turns_it_off(ros, process):
    # Five times real time: the simulator publishes /clock and its timeout is in sim time.
    sim = start_simulator(process, '-p', 'time_scale:=5.0', '-p',
                          'safety.command_timeout:=0.25')
    node = ros.node('heater_driver')
    seen = Recorder(node, '/sim_test')
    pub = node.create_publisher(HeaterCommand, '/sim_test/servo/heater_command', 10)
    assert ros.spin_until(lambda: len(seen.joint) > 5 and pub.get_subscription_count(), 30), \
        sim.output()
    start = seen.joint[-1].position[0]
    assert start < math.radians(-40), 'starts cold at the martensite end of the stroke'
    heating = {'duty': 0.6}

    def drive():
        pub.publish(HeaterCommand(duty=heating['duty']))
        return True

    driver = node.create_timer(0.01, drive)   # 0.05 s of sim time: 5 within the timeout
    # Heated: the angle rises by more than 30 degrees, the state reports the applied duty.
    assert ros.spin_until(lambda: seen.joint[-1].position[0] > start + math.radians(30), 60)
    assert seen.state[-1].duty_applied == 0.6
    assert seen.truth[-1].branch == PlantTruth.BRANCH_HEATING
    hot = seen.truth[-1].wire_temperature
    assert hot > 60.0
    # The truth plant: the heated wire runs ahead of its tube, and carries the band's stress
    # (2 N on 0.049 mm^2: about 41 MPa).
    assert 22.0 < seen.truth[-1].tube_temperature < hot
    assert 30e6 < seen.truth[-1].wire_stress < 60e6, seen.truth[-1].wire_stress
    peak = seen.joint[-1].position[0]
    # Heater stopped (duty 0 commanded): the wire cools, the angle falls.
    heating['duty'] = 0.0
    assert ros.spin_until(lambda: seen.joint[-1].position[0] < peak - math.radians(30), 90)
    assert seen.truth[-1].wire_temperature < hot
    assert seen.truth[-1].branch == PlantTruth.BRANCH_COOLING
    # Commands resume, then stop altogether: the timeout turns the heater off.
    heating['duty'] = 0.5
    assert ros.spin_until(lambda: seen.state[-1].duty_applied == 0.5, 20)
    node.destroy_timer(driver)
    assert ros.spin_until(
        lambda: seen.state[-1].duty_applied == 0.0
        and seen.state[-1].fault_flags & ServoState.FAULT_WATCHDOG_TRIPPED, 20)
    assert sim.stop() == 0, sim.output()


def test_bad_parameter_values_are_refused_with_a_reason(ros, process):
    sim = start_simulator(process)
    node = ros.node('param_client')
    client = node.create_client(SetParameters, '/sim_test/simulator/set_parameters')
    assert ros.spin_until(client.service_is_ready, 30), sim.output()

    def set_one(name, value):
        future = client.call_async(SetParameters.Request(
            parameters=[Parameter(name, value=value).to_parameter_msg()]))
        assert ros.spin_until(future.done, 10)
        return future.result().results[0]

    result = set_one('safety.duty_max', 1.5)
    assert not result.successful and 'range' in result.reason.lower()
    result = set_one('plant.supply_voltage', -3.0)
    assert not result.successful and 'supply_voltage' in result.reason
    result = set_one('plant.wire_length', 0.3)
    assert not result.successful and 'read-only' in result.reason.lower()
    result = set_one('safety.temperature_hysteresis', float('nan'))
    assert not result.successful
    assert set_one('plant.supply_voltage', 12.0).successful
    assert set_one('safety.duty_max', 0.5).successful


def test_an_inconsistent_configuration_fails_at_start_with_the_reason(process):
    sim = start_simulator(process, '-p', 'physics_rate:=1100.0')
    assert sim.popen.wait(30) != 0
    assert 'physics_rate' in sim.output() and 'multiple of feedback_rate' in sim.output()
    sim = start_simulator(process, '-p', 'lockstep:=true')
    assert sim.popen.wait(30) != 0
    assert 'lockstep' in sim.output() and 'needs sim time' in sim.output(), sim.output()


def test_servo_state_reports_the_latency_of_the_command_in_effect(ros, process):
    """command_latency: from the measurement a command answers (source_stamp) to the tick from
    which the plant runs on it; NaN before any command.

    In lockstep: the plant waits for the answer to each joint_states, so "answered within the
    tick" is an event, not a race against a 5 ms tick on a loaded machine."""
    sim = start_simulator(process, '-p', 'publish_clock:=true', '-p', 'lockstep:=true')
    node = ros.node('latency_probe')
    seen = Recorder(node, '/sim_test')
    pub = node.create_publisher(HeaterCommand, '/sim_test/servo/heater_command', 10)
    assert ros.spin_until(lambda: len(seen.state) > 3 and pub.get_subscription_count(), 30), \
        sim.output()
    assert math.isnan(seen.state[-1].command_latency)
    lag = {'s': 0.0}

    def answer(msg):   # a controller that answers each joint_states at once, from `lag` back
        command = HeaterCommand(duty=0.0)
        ns = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec - int(lag['s'] * 1e9)
        command.source_stamp.sec, command.source_stamp.nanosec = divmod(ns, 10**9)
        pub.publish(command)

    node.create_subscription(JointState, '/sim_test/joint_states', answer,
                             qos_profile_sensor_data)
    count = len(seen.state)
    assert ros.spin_until(lambda: len(seen.state) > count + 100, 30)
    prompt = [m.command_latency for m in seen.state[count + 5:]]
    period = 1.0 / 200.0
    assert min(prompt) == 0.0, 'answered within the tick: runs from the next one, no latency'
    # Otherwise the difference of two tick stamps: at least about a period.
    assert all(v == 0.0 or v > 0.5 * period for v in prompt), prompt[:20]
    lag['s'] = 0.1
    assert ros.spin_until(lambda: seen.state[-1].command_latency >= 0.1, 10), \
        [m.command_latency for m in seen.state[-5:]]
    assert sim.stop() == 0, sim.output()


def test_impossible_live_plant_values_are_refused_and_the_run_survives(ros, process):
    """Ambient -300 and 1e6 degC, supply 1e6 V and load 1e9 N m were accepted; one of them
    ruined a run for good. Each is refused with a reason naming it, the run goes on."""
    sim = start_simulator(process)
    node = ros.node('bounds_client')
    seen = Recorder(node, '/sim_test')
    client = node.create_client(SetParameters, '/sim_test/simulator/set_parameters')
    assert ros.spin_until(lambda: client.service_is_ready() and seen.truth, 30), sim.output()

    def set_one(name, value):
        future = client.call_async(SetParameters.Request(
            parameters=[Parameter(name, value=value).to_parameter_msg()]))
        assert ros.spin_until(future.done, 10), name
        return future.result().results[0]

    bad = [('plant.ambient_temperature', -300.0), ('plant.ambient_temperature', 1e6),
           ('plant.ambient_temperature', 90.0), ('plant.supply_voltage', 1e6),
           ('plant.supply_voltage', 29.0), ('plant.load_torque', 1e9),
           ('plant.load_torque', -1e9), ('plant.load_torque', 0.05),
           ('plant.ambient_temperature', math.nan), ('plant.supply_voltage', math.inf)]
    for name, value in bad:
        result = set_one(name, value)
        assert not result.successful, (name, value)
        assert name.split('.')[-1] in result.reason or 'range' in result.reason.lower(), \
            (name, value, result.reason)
    # The load beyond the wire's safe stress needs the device's other values: the core says why.
    assert 'safe stress' in set_one('plant.load_torque', 0.05).reason
    # Nothing of it reached the plant: it runs on at the defaults, finite.
    count = len(seen.truth)
    assert ros.spin_until(lambda: len(seen.truth) > count + 50, 20)
    last = seen.truth[-1]
    assert last.wire_temperature == pytest.approx(22.0, abs=0.5)
    assert last.load_torque == 0.0 and seen.state[-1].supply_voltage == 10.0
    assert all(math.isfinite(m.position[0]) for m in seen.joint[-50:])
    # Values inside the ranges are taken.
    assert set_one('plant.ambient_temperature', 40.0).successful
    assert set_one('plant.supply_voltage', 24.0).successful
    assert set_one('plant.load_torque', -0.04).successful
    assert ros.spin_until(lambda: seen.truth[-1].load_torque == -0.04, 10)
    assert sim.stop() == 0, sim.output()
