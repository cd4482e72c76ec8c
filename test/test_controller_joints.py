"""The controller with ``joints``: one process, one law per joint, array messages, trajectories.

The servo-set tests run the simulator with the same joints in lockstep on sim time, so the loop
is the controller's own on a loaded machine; the fault tests feed joint_states from the test (a
second source of feedback, as a set spanning two hardware interfaces has) so that one joint's
feedback can stop while the others' goes on.
"""

import math

from builtin_interfaces.msg import Duration, Time
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.clock import Clock, ClockType
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from bowden_servo_msgs.msg import ControllerState, ControllerStateArray, HeaterCommandArray, \
    PlantTruthArray

from conftest import executable, TOP

NS = '/ctl_joints'
JOINTS = ['a', 'b', 'c']


def stamp(msg):
    return msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec


def start_controller(process, *ros_args, joints=JOINTS):
    return process([executable('controller'), '--ros-args', '--params-file',
                    TOP / 'config/controller.yaml', '-r', f'__ns:={NS}',
                    '-p', f'joints:=[{", ".join(joints)}]', *ros_args])


def start_simulator(process, joints=JOINTS):
    return process([executable('simulator'), '--ros-args', '--params-file',
                    TOP / 'config/simulator.yaml', '-r', f'__ns:={NS}',
                    '-p', f'joints:=[{", ".join(joints)}]', '-p', 'publish_clock:=true',
                    '-p', 'lockstep:=true', '-p', 'time_scale:=16.0'])


class Graph:
    """The test's side: commands and trajectories out; states, heater commands, truth in."""

    def __init__(self, ros, name, sim_time=True):
        from rclpy.parameter import Parameter
        self.node = ros.node(name, parameter_overrides=[
            Parameter('use_sim_time', value=sim_time)])
        self.state, self.heater, self.truth, self.diagnostics = [], [], [], []
        self.node.create_subscription(ControllerStateArray, f'{NS}/controller/state',
                                      self.state.append, 1000)
        self.node.create_subscription(HeaterCommandArray, f'{NS}/servo/heater_command',
                                      self.heater.append, 1000)
        self.node.create_subscription(PlantTruthArray, f'{NS}/simulator/truth',
                                      self.truth.append, 1000)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self.diagnostics.append,
                                      10)
        self.command_pub = self.node.create_publisher(JointState, f'{NS}/joint_command', 10)
        self.trajectory_pub = self.node.create_publisher(JointTrajectory,
                                                         f'{NS}/joint_trajectory', 10)
        self.targets = {}
        # On wall time: 20 Hz however fast sim time runs.
        self.node.create_timer(0.05, self._send, clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _send(self):
        if self.targets:
            self.command_pub.publish(JointState(name=list(self.targets),
                                                position=list(self.targets.values())))

    def entry(self, msg, joint):
        return next((s for s in msg.joints if s.joint_name == joint), None)

    def last(self, joint):
        """The latest controller/state entry of ``joint`` (ControllerState) and its reference
        velocity, or (None, None)."""
        for msg in reversed(self.state):
            for i, s in enumerate(msg.joints):
                if s.joint_name == joint:
                    return s, msg.reference_velocity[i]
        return None, None

    def status(self, joint):
        """{key: value} of ``joint``'s latest /diagnostics status, or {}."""
        for array in reversed(self.diagnostics):
            for s in array.status:
                if s.hardware_id == joint and s.name.endswith('position control'):
                    return dict((v.key, v.value) for v in s.values) | {'_level': s.level,
                                                                     '_message': s.message}
        return {}


def test_three_joints_track_their_own_targets_in_one_process(ros, process):
    """One joint_command names a and b; c, never commanded, stays idle with its heater off;
    b has its own limit (b.limits.position_max) and refuses a target beyond it."""
    sim = start_simulator(process)
    ctl = start_controller(process, '-p', 'use_sim_time:=true', '-p', 'command_timeout:=0.0',
                           '-p', 'b.limits.position_max:=0.0')
    g = Graph(ros, 'joints_test')
    assert ros.spin_until(lambda: g.state and g.truth and g.command_pub.get_subscription_count(),
                          30), ctl.output() + sim.output()
    assert [s.joint_name for s in g.state[-1].joints] == JOINTS
    assert len(g.state[-1].reference_velocity) == 3
    g.targets = {'a': math.radians(10), 'b': math.radians(-20)}
    t0 = stamp(g.truth[-1])

    def settled():
        t = g.truth[-1]
        return stamp(t) > t0 + 6.0 and all(
            abs(g.entry(t, j).position - g.targets[j]) < math.radians(1.0) for j in 'ab')

    assert ros.spin_until(settled, 60), (
        [(round(math.degrees(g.entry(g.truth[-1], j).position), 2)) for j in JOINTS],
        ctl.output())
    a, _ = g.last('a')
    c, _ = g.last('c')
    assert a.mode == ControllerState.MODE_TRACKING and math.isclose(a.reference,
                                                                    math.radians(10))
    assert c.mode == ControllerState.MODE_IDLE and c.duty == 0.0
    truth_c = g.entry(g.truth[-1], 'c')
    assert truth_c.heating_power == 0.0 and truth_c.position < math.radians(-40)
    # Each heater command answers one joint_states (its stamp) for the three joints.
    assert list(g.heater[-1].joint_names) == JOINTS and g.heater[-1].source_stamp.sec + \
        g.heater[-1].source_stamp.nanosec > 0
    # b beyond its own limit (0 rad) is refused; a in the same message is taken.
    g.targets = {'a': math.radians(15), 'b': math.radians(5)}
    assert ros.spin_until(lambda: g.status('b').get('commands refused', '0') != '0', 20)
    assert ros.spin_until(lambda: math.isclose(g.last('a')[0].reference, math.radians(15)), 10)
    assert math.isclose(g.last('b')[0].reference, math.radians(-20))
    assert g.status('a')['commands refused'] == '0'
    assert ctl.wait_for_line(lambda line: 'WARN' in line and "'b'" in line, 5)
    # /diagnostics: one status per joint, named by the node.
    array = next(d for d in reversed(g.diagnostics)
                 if d.status[0].name == f'{NS}/controller: position control')
    assert [s.hardware_id for s in array.status] == JOINTS
    assert ctl.stop() == 0, ctl.output()
    assert sim.stop() == 0, sim.output()


class Feedback:
    """joint_states from the test for ``joints`` (a set's second source), on wall time."""

    def __init__(self, node, positions):
        self.positions = positions     # {joint: rad}; the joints named in each message
        self.pub = node.create_publisher(JointState, f'{NS}/joint_states', 10)
        self.clock = node.get_clock()
        node.create_timer(0.005, self._send)

    def _send(self):
        if self.positions:
            msg = JointState(name=list(self.positions), position=list(self.positions.values()))
            msg.header.stamp = self.clock.now().to_msg()
            self.pub.publish(msg)


def test_a_fault_on_one_joint_turns_its_heater_off_and_leaves_the_others_running(ros,
                                                                                   process):
    ctl = start_controller(process, '-p', 'command_timeout:=0.0')
    g = Graph(ros, 'joints_fault_test', sim_time=False)
    feedback = Feedback(g.node, {'a': -0.3, 'b': -0.3, 'c': -0.3})
    assert ros.spin_until(lambda: g.heater and g.command_pub.get_subscription_count(), 30), \
        ctl.output()
    g.targets = {'a': 0.2, 'b': 0.2, 'c': 0.2}

    def duty(joint):
        """The duty of the latest heater command naming ``joint``."""
        msg = next(m for m in reversed(g.heater) if joint in m.joint_names)
        return msg.duty[list(msg.joint_names).index(joint)]

    def heating(joints):
        return all(any(j in m.joint_names for m in g.heater) and duty(j) > 0.0 for j in joints)

    assert ros.spin_until(lambda: heating('abc'), 20), ctl.output()
    # c's feedback stops (its hardware interface gone): c faults, the watchdog sends it duty 0;
    # a and b run on, each joint_states answered for the joints it named.
    feedback.positions = {'a': -0.3, 'b': -0.3}
    assert ros.spin_until(lambda: g.last('c')[0].mode == ControllerState.MODE_FAULT, 10)
    assert ros.spin_until(lambda: duty('c') == 0.0, 5)
    count = len(g.heater)
    assert ros.spin_until(lambda: len(g.heater) > count + 20, 10)
    assert all(m.joint_names == ['a', 'b'] or m.joint_names == ['c'] for m in g.heater[-20:])
    assert heating('ab') and duty('c') == 0.0
    assert ros.spin_until(lambda: g.status('c').get('_message') == 'feedback timeout', 10)
    assert g.status('a')['_message'] == 'tracking'
    # b reads beyond what the sensor can: refused, b faults on its own; a runs on.
    feedback.positions = {'a': -0.3, 'b': 4.0}
    assert ros.spin_until(lambda: g.last('b')[0].mode == ControllerState.MODE_FAULT, 10)
    assert ros.spin_until(lambda: duty('b') == 0.0, 5)
    assert ros.spin_until(lambda: g.status('b').get('joint_states refused', '0') != '0', 10)
    assert ctl.wait_for_line(lambda line: 'WARN' in line and "measurement of 'b'" in line, 5)
    count = len(g.heater)
    assert ros.spin_until(lambda: len(g.heater) > count + 10, 10)
    assert heating('a') and duty('b') == 0.0 and duty('c') == 0.0
    # c and b come back: each waits for a new command (as the single form does), then runs.
    feedback.positions = {'a': -0.3, 'b': -0.3, 'c': -0.3}
    assert ros.spin_until(lambda: heating('abc'), 10), ctl.output()
    # ~/enable false applies to every joint.
    client = g.node.create_client(SetBool, f'{NS}/controller/enable')
    assert client.wait_for_service(timeout_sec=10)
    future = client.call_async(SetBool.Request(data=False))
    assert ros.spin_until(future.done, 10)
    assert ros.spin_until(lambda: all(s.mode == ControllerState.MODE_DISABLED
                                      for s in g.state[-1].joints), 10)
    assert ros.spin_until(lambda: list(g.heater[-1].duty) == [0.0, 0.0, 0.0], 10)
    assert ctl.stop() == 0, ctl.output()
    # On the way out: one last duty 0 for every joint.
    assert ros.spin_until(lambda: list(g.heater[-1].joint_names) == JOINTS
                          and not any(g.heater[-1].duty), 5)


def point(t, positions, velocities=()):
    return JointTrajectoryPoint(positions=list(positions), velocities=list(velocities),
                                time_from_start=Duration(sec=int(t),
                                                         nanosec=int(round(t % 1 * 1e9))))


def test_a_trajectory_is_followed_replaced_refused_whole_and_ended_by_a_command(ros, process):
    sim = start_simulator(process, joints=['a', 'b'])
    ctl = start_controller(process, '-p', 'use_sim_time:=true', '-p', 'command_timeout:=0.0',
                           joints=['a', 'b'])
    g = Graph(ros, 'joints_trajectory_test')
    assert ros.spin_until(lambda: g.state and g.trajectory_pub.get_subscription_count(), 30), \
        ctl.output() + sim.output()
    g.targets = {'a': math.radians(-10), 'b': math.radians(-10)}
    assert ros.spin_until(lambda: g.truth and all(
        abs(g.entry(g.truth[-1], j).position - math.radians(-10)) < math.radians(1.0)
        for j in 'ab'), 60), ctl.output()
    g.targets = {}
    # A linear ramp of a from -10 to +10 deg over 4 s, from now (stamp 0); b is not named.
    ramp = JointTrajectory(joint_names=['a'], points=[point(1.0, [math.radians(-10)]),
                                                      point(5.0, [math.radians(10)])])
    g.trajectory_pub.publish(ramp)
    assert ctl.wait_for_line(lambda line: 'trajectory of 2 points for a' in line, 10)
    slope = math.radians(20) / 4.0
    assert ros.spin_until(lambda: abs(g.last('a')[1] - slope) < 1e-9, 20)
    moving = [(stamp(m), m.joints[0].reference, m.reference_velocity[0]) for m in g.state
              if m.reference_velocity[0] > 0.0]
    start = moving[0][0]
    # The reference is the ramp, sampled at each step; its velocity the ramp's slope.
    assert ros.spin_until(lambda: stamp(g.state[-1]) > start + 2.0, 20)
    ramp_states = [m for m in g.state if start < stamp(m) < start + 2.0]
    assert len(ramp_states) > 100
    references = [m.joints[0].reference for m in ramp_states]
    assert all(b > a for a, b in zip(references, references[1:]))
    for m in ramp_states:
        assert math.isclose(m.reference_velocity[0], slope)
        assert m.joints[1].reference == math.radians(-10) and m.reference_velocity[1] == 0.0
    # The error against the trajectory is reported, and the servo follows it (5 deg/s is well
    # within what heating and cooling allow).
    late = [m.joints[0] for m in ramp_states[-50:]]
    assert all(math.isclose(s.error, s.reference - s.position, abs_tol=0.02) for s in late)
    assert max(abs(s.error) for s in late) < math.radians(2.0), [s.error for s in late]
    # A trajectory beyond b's limits (45 deg > 40 deg) is refused whole: a keeps its ramp.
    bad = JointTrajectory(joint_names=['a', 'b'], points=[point(1.0, [0.0, math.radians(45)])])
    g.trajectory_pub.publish(bad)
    assert ctl.wait_for_line(lambda line: 'WARN' in line and 'refused' in line
                             and "'b'" in line, 10)
    assert ros.spin_until(lambda: g.status('a').get('trajectories refused') == '1', 20)
    # a is still on its ramp (or at its end, held, when a loaded machine took more than the
    # ramp's 4 s to show the refusal); replaced, it would head for the bad trajectory's 0
    # (the state's stamp is the controller's, the sample's the measurement's: 50 ms allowed)
    state = next(m for m in reversed(g.state) if m.joints[0].joint_name == 'a')
    on_ramp = min(math.radians(10), moving[0][1] + slope * (stamp(state) - start))
    assert math.isclose(state.joints[0].reference, on_ramp, abs_tol=slope * 0.05), (
        state.joints[0].reference, on_ramp)
    velocity = state.reference_velocity[0]
    assert math.isclose(velocity, slope) or (velocity == 0.0 and on_ramp == math.radians(10))
    # Times not increasing: refused too.
    g.trajectory_pub.publish(JointTrajectory(joint_names=['a'], points=[
        point(2.0, [0.0]), point(1.0, [0.1])]))
    assert ros.spin_until(lambda: g.status('a').get('trajectories refused') == '2', 20)
    # A new trajectory replaces the ramp from its start: a to 0 deg in 1 s, b to 0 too.
    g.trajectory_pub.publish(JointTrajectory(joint_names=['b', 'a'], points=[
        point(1.0, [0.0, 0.0], [0.0, 0.0])]))
    assert ros.spin_until(lambda: g.last('a')[0].reference == 0.0
                          and g.last('b')[0].reference == 0.0, 20)
    assert g.last('a')[1] == 0.0 and g.last('b')[1] == 0.0
    # A joint_command ends a's trajectory: a ramp of a, then a command.
    g.trajectory_pub.publish(JointTrajectory(joint_names=['a'], points=[
        point(10.0, [math.radians(20)])]))
    assert ros.spin_until(lambda: g.last('a')[1] > 0.0, 20)
    g.targets = {'a': math.radians(-5)}
    assert ros.spin_until(lambda: g.last('a')[0].reference == math.radians(-5)
                          and g.last('a')[1] == 0.0, 20)
    assert ctl.stop() == 0, ctl.output()
    assert sim.stop() == 0, sim.output()


def test_the_single_joint_form_follows_a_trajectory_too(ros, process):
    """joint_name alone: ControllerState (no velocity field) shows the sampled reference."""
    from rclpy.parameter import Parameter
    sim = process([executable('simulator'), '--ros-args', '--params-file',
                   TOP / 'config/simulator.yaml', '-r', f'__ns:={NS}', '-p', 'publish_clock:=true',
                   '-p', 'lockstep:=true', '-p', 'time_scale:=16.0'])
    ctl = process([executable('controller'), '--ros-args', '--params-file',
                   TOP / 'config/controller.yaml', '-r', f'__ns:={NS}', '-p', 'use_sim_time:=true',
                   '-p', 'command_timeout:=0.0'])
    node = ros.node('single_trajectory_test',
                    parameter_overrides=[Parameter('use_sim_time', value=True)])
    states = []
    node.create_subscription(ControllerState, f'{NS}/controller/state', states.append, 1000)
    pub = node.create_publisher(JointTrajectory, f'{NS}/joint_trajectory', 10)
    assert ros.spin_until(lambda: states and pub.get_subscription_count(), 30), ctl.output()
    # Not this controller's joint: refused whole, nothing changes.
    pub.publish(JointTrajectory(joint_names=['other'], points=[point(1.0, [0.0])]))
    assert ctl.wait_for_line(lambda line: 'WARN' in line and "'other'" in line
                             and 'refused' in line, 10), ctl.output()
    assert states[-1].mode == ControllerState.MODE_IDLE
    # From the rest position (no reference yet) to -20 deg in 2 s, then held.
    pub.publish(JointTrajectory(joint_names=['servo_joint'], points=[
        point(2.0, [math.radians(-20)])]))
    assert ros.spin_until(lambda: states[-1].reference == math.radians(-20), 30), ctl.output()
    ramp = [s.reference for s in states if s.mode == ControllerState.MODE_TRACKING]
    assert len(ramp) > 100 and ramp[0] < math.radians(-40)
    assert all(b >= a for a, b in zip(ramp, ramp[1:]))
    assert ctl.stop() == 0, ctl.output()
    assert sim.stop() == 0, sim.output()


def _values(**given):
    """The controller's parameter values as the node would hold them: defaults and ``given``."""
    from bowden_servo_ros.nodes.controller_node import node_specs
    values = {s.name: s.default for s in node_specs(given)}
    values.update(given)
    return values


def test_a_joint_takes_its_own_fitted_model_file(tmp_path):
    """identify's file (keyed /**, model.* and plant.*) given as b.model_file is b's model;
    a and c keep the shared one."""
    from bowden_servo_ros.core.ident.parameter_file import parameter_text
    from bowden_servo_ros.core.model.truth import design_parameters, TruthParameters
    from bowden_servo_ros.nodes.controller_node import ControllerSetConfig
    truth = TruthParameters(supply_voltage=7.5, ambient_temperature=30.0)
    fitted = tmp_path / 'b_fit.yaml'
    fitted.write_text(parameter_text(truth, ['fitted b']))
    config = ControllerSetConfig.from_values(_values(joints=JOINTS, **{
        'b.model_file': str(fitted), 'c.gains.rate_loop_gain': 0.5}))
    a, b, c = config.joints
    assert b.control.plant == design_parameters(truth)
    assert a.control.plant == c.control.plant != b.control.plant
    assert c.control.rate_loop_gain == 0.5 and a.control.rate_loop_gain == 1.0
    assert [j.joint_name for j in config.joints] == JOINTS


def test_bad_joint_values_end_the_start_naming_the_joint_and_the_parameter(process, tmp_path):
    broken = tmp_path / 'broken.yaml'
    broken.write_text('/**:\n  ros__parameters:\n    model:\n      wire_lenght: 0.3\n')
    cases = [(['-p', 'b.limits.position_max:=1.2'], 'b.limits.position_max', 'stroke'),
             (['-p', 'c.control_rate:=100.0'], 'c.control_rate', 'node-wide'),
             (['-p', f'a.model_file:={broken}'], 'a.model_file', 'not a parameter'),
             (['-p', f'b.model_file:={tmp_path / "missing.yaml"}'], 'b.model_file',
              'cannot be read')]
    ctls = [(start_controller(process, *args), name, words) for args, name, words in cases]
    for ctl, name, words in ctls:
        assert ctl.popen.wait(30) == 1, ctl.output()
        fatal = ctl.wait_for_line(lambda line: 'FATAL' in line, 5)
        assert fatal and name in fatal and words in fatal, ctl.output()
