"""The simulator with ``joints``: one process, one plant per joint, array messages.

Each test runs the simulator in lockstep with a test node that answers every joint_states with
a HeaterCommandArray (its source_stamp): the plants step only on an answer, so which duty was
in effect at which tick is an event, not a race against a loaded machine.
"""

import math

from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.srv import SetParameters
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState

from bowden_servo_msgs.msg import HeaterCommandArray, PlantTruthArray, ServoState, \
    ServoStateArray

from conftest import executable, TOP
from helpers.ros_params import call_service

PARAMS = TOP / 'config/simulator.yaml'
NS = '/sim_joints'
JOINTS = ['a', 'b', 'c']


def start_simulator(process, *ros_args, joints=JOINTS):
    return process([executable('simulator'), '--ros-args', '--params-file', PARAMS,
                    '-r', f'__ns:={NS}', '-p', f'joints:=[{", ".join(joints)}]',
                    '-p', 'publish_clock:=true', '-p', 'lockstep:=true',
                    '-p', 'time_scale:=20.0', *ros_args])


class Driver:
    """A controller stand-in: answers each joint_states with ``duties(tick)`` ({joint: duty},
    any joints, None for no answer) and keeps what the simulator publishes."""

    def __init__(self, node, duties):
        self.duties = duties
        self.joint, self.state, self.truth, self.sent = [], [], [], []
        self.diagnostics = []
        self.pub = node.create_publisher(HeaterCommandArray, f'{NS}/servo/heater_command', 10)
        node.create_subscription(JointState, f'{NS}/joint_states', self._answer, 10)
        node.create_subscription(ServoStateArray, f'{NS}/servo/state', self.state.append, 10)
        node.create_subscription(PlantTruthArray, f'{NS}/simulator/truth', self.truth.append,
                                 10)
        node.create_subscription(DiagnosticArray, '/diagnostics', self.diagnostics.append, 10)

    def _answer(self, msg):
        self.joint.append(msg)
        duties = self.duties(len(self.joint))
        if duties is None:
            return
        command = HeaterCommandArray(joint_names=list(duties), duty=list(duties.values()))
        command.source_stamp = msg.header.stamp
        self.pub.publish(command)
        self.sent.append((msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec, duties))

    def ready(self):
        return len(self.state) > 3 and self.truth and self.pub.get_subscription_count()

    def states(self, joint):
        """servo/state entries of ``joint``, in order."""
        return [next(s for s in m.servos if s.joint_name == joint) for m in self.state]

    def truths(self, joint):
        return [next(t for t in m.joints if t.joint_name == joint) for m in self.truth]


def stamp_ns(stamp):
    return stamp.sec * 10**9 + stamp.nanosec


def test_joints_with_their_own_plants_heat_apart_in_one_message_each(ros, process):
    """b has a lower supply, c a warmer ambient and is never commanded; every message carries
    a, b, c in order; each tick runs on the answer to the last joint_states (lockstep)."""
    sim = start_simulator(process, '-p', 'b.plant.supply_voltage:=7.0',
                          '-p', 'c.plant.ambient_temperature:=35.0')
    node = ros.node('joints_driver')
    # a alternates its duty tick by tick, so a duty one tick late would show
    drive = Driver(node, lambda k: {'a': 0.5 + 0.1 * (k % 2), 'b': 0.55, 'zz': 1.0})
    assert ros.spin_until(drive.ready, 30), sim.output()
    assert ros.spin_until(lambda: len(drive.state) > 400, 60), sim.output()
    for msg in drive.joint[-50:]:
        assert list(msg.name) == JOINTS and len(msg.position) == len(msg.velocity) == 3
    for msg in drive.state[-50:]:
        assert [s.joint_name for s in msg.servos] == JOINTS
        assert len({stamp_ns(s.header.stamp) for s in msg.servos}) == 1
    assert all([t.joint_name for t in m.joints] == JOINTS for m in drive.truth[-50:])
    # Lockstep: the state of tick k+1 shows the duty answered to the joint_states of tick k.
    sent = dict(drive.sent)
    checked = 0
    for msg in drive.state[-200:]:
        stamp = stamp_ns(msg.header.stamp)
        answer = sent.get(stamp - 5_000_000)
        if answer is not None:
            assert msg.servos[0].duty_commanded == answer['a'], stamp
            assert msg.servos[0].duty_applied == answer['a']
            checked += 1
    assert checked > 150
    a, b, c = (drive.truths(j)[-1] for j in JOINTS)
    # a heats more than b (the same duty on 7 V instead of 10 V heats half as much)
    assert a.wire_temperature > b.wire_temperature + 5.0, (a, b)
    assert a.heating_power > 1.5 * b.heating_power
    assert drive.joint[-1].position[0] > drive.joint[-1].position[1]
    # c: never commanded, heater off, at its own ambient
    assert c.heating_power == 0.0 and abs(c.wire_temperature - 35.0) < 0.1
    last = drive.states('c')[-1]
    assert last.duty_applied == 0.0 and last.supply_voltage == 10.0
    assert drive.states('b')[-1].supply_voltage == 7.0
    # /diagnostics: one status per joint
    assert ros.spin_until(lambda: any(len(d.status) == 3 for d in drive.diagnostics), 20)
    status = next(d for d in drive.diagnostics if len(d.status) == 3).status
    assert [s.hardware_id for s in status] == JOINTS
    assert all(s.name.endswith(f'simulated servo {j}') for s, j in zip(status, JOINTS))
    assert sim.stop() == 0, sim.output()


def test_a_command_heats_only_its_joint_and_a_refusal_or_silence_turns_only_it_off(ros,
                                                                                     process):
    sim = start_simulator(process)
    node = ros.node('joints_driver')
    phase = {'duties': {'b': 0.6}}
    drive = Driver(node, lambda k: phase['duties'])
    assert ros.spin_until(drive.ready, 30), sim.output()
    assert ros.spin_until(lambda: len(drive.state) > 300, 60), sim.output()
    a, b, c = (drive.truths(j)[-1] for j in JOINTS)
    assert b.wire_temperature > 40.0 and b.heating_power > 0.0
    for other in (a, c):
        assert other.heating_power == 0.0 and abs(other.wire_temperature - 22.0) < 0.1
    # The noise differs: each joint's seed is seed + its index (the same true angle).
    counts = [[s.potentiometer_counts for s in drive.states(j)[-100:]] for j in ('a', 'c')]
    assert counts[0] != counts[1]
    # A duty not in [0, 1] for a: a off and refused; b runs on.
    phase['duties'] = {'a': math.nan, 'b': 0.6}
    count = len(drive.state)
    assert ros.spin_until(lambda: len(drive.state) > count + 20, 30)
    assert drive.states('a')[-1].duty_applied == 0.0 and drive.states('b')[-1].duty_applied == 0.6
    assert ros.spin_until(lambda: any(
        s.hardware_id == 'a' and dict((v.key, v.value) for v in s.values)[
            'heater commands refused'] != '0' for d in drive.diagnostics for s in d.status), 20)
    # a heated, then no longer named: its own command timeout (0.1 s) turns it off, b runs on.
    phase['duties'] = {'a': 0.7, 'b': 0.6}
    count = len(drive.state)
    assert ros.spin_until(lambda: len(drive.state) > count + 20, 30)
    assert drive.states('a')[-1].duty_applied == 0.7
    phase['duties'] = {'b': 0.6}
    count = len(drive.state)
    assert ros.spin_until(lambda: len(drive.state) > count + 40, 30)
    a_state, b_state = drive.states('a')[-1], drive.states('b')[-1]
    assert a_state.duty_applied == 0.0
    assert a_state.fault_flags & ServoState.FAULT_WATCHDOG_TRIPPED
    assert b_state.duty_applied == 0.6 and not b_state.fault_flags
    assert sim.stop() == 0, sim.output()


def set_parameter(ros, client, name, value):
    # Sent again until answered (helpers.ros_params: a response can be lost to discovery).
    return call_service(ros, client.node, SetParameters, client.service, SetParameters.Request(
        parameters=[Parameter(name, value=value).to_parameter_msg()])).results[0]


class ParameterClient:
    def __init__(self, node, service):
        self.node, self.service = node, service


def test_per_joint_live_values_are_set_at_run_time_and_refusals_name_the_joint(ros, process):
    # Duties whose steady wire temperature stays below safety.temperature_limit (130 degC) at
    # 10 V, b's ambient 40 degC included (b: 4.9 W, 97 degC): the over-temperature cut would
    # otherwise come after a wall-time-dependent while and zero the duty.
    sim = start_simulator(process, '-p', 'a.safety.duty_max:=0.1')
    node = ros.node('joints_params')
    drive = Driver(node, lambda k: {'a': 0.2, 'b': 0.2, 'c': 0.0})
    client = ParameterClient(node, f'{NS}/simulator/set_parameters')
    assert ros.spin_until(drive.ready, 30), sim.output()
    assert ros.spin_until(lambda: len(drive.state) > 20, 30)
    # a's own cap, b the shared one
    assert drive.states('a')[-1].duty_applied == 0.1 and drive.states('b')[-1].duty_applied == 0.2
    refused = set_parameter(ros, client, 'b.plant.load_torque', 0.05)
    assert not refused.successful and 'b.plant.load_torque' in refused.reason \
        and 'safe stress' in refused.reason, refused.reason
    refused = set_parameter(ros, client, 'c.plant.supply_voltage', 50.0)
    assert not refused.successful and 'range' in refused.reason.lower()
    shared = set_parameter(ros, client, 'plant.load_torque', -0.04)
    assert not shared.successful and 'read-only' in shared.reason.lower()
    assert set_parameter(ros, client, 'c.plant.load_torque', -0.04).successful
    assert set_parameter(ros, client, 'b.plant.ambient_temperature', 40.0).successful
    assert set_parameter(ros, client, 'a.safety.duty_max', 0.05).successful
    assert ros.spin_until(lambda: drive.truths('c')[-1].load_torque == -0.04
                          and drive.states('a')[-1].duty_applied == 0.05, 20)
    assert [t.load_torque for t in drive.truth[-1].joints] == [0.0, 0.0, -0.04]
    assert drive.states('b')[-1].duty_applied == 0.2
    assert sim.stop() == 0, sim.output()


def test_bad_joint_parameters_end_the_start_naming_joint_and_parameter(process):
    cases = [(['-p', 'b.feedback_rate:=100.0'], 'b.feedback_rate', 'node-wide'),
             (['-p', 'b.plant.supply_voltage:=50.0'], 'b.plant.supply_voltage', 'range'),
             (['-p', 'c.plant.wire_lenght:=0.3'], 'c.plant.wire_lenght', 'not a parameter'),
             (['-p', 'a.initial_temperature:=500.0'], 'a.initial_temperature', 'degC'),
             (['-p', 'b.plant.load_torque:=0.05'], 'b.plant.load_torque', 'safe stress')]
    sims = [(start_simulator(process, *args), name, words) for args, name, words in cases]
    sims.append((start_simulator(process, joints=['a', 'a']), 'joints', 'named twice'))
    for sim, name, words in sims:
        assert sim.popen.wait(30) == 1, sim.output()
        fatal = sim.wait_for_line(lambda line: 'FATAL' in line, 5)
        assert fatal and name in fatal and words in fatal, sim.output()
