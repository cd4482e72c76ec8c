"""The controller node across processes: it moves the simulated servo, times out, disables."""

import math
import signal

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
import pytest

from rcl_interfaces.srv import SetParameters
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool

from bowden_servo_msgs.msg import ControllerState, HeaterCommand, PlantTruth

from bowden_servo_ros.core.control.command_schedule import CAPACITY

from conftest import executable, TOP

NS = '/ctl_test'
TIME_SCALE = 4.0   # the simulator publishes /clock; the controller runs on sim time
# Sim seconds the move from rest (-48 deg) to within 0.5 deg of 0 takes in the core's closed
# loop on the truth plant, with the default 100 ms heating-lag budget: 3.3-5.2 s for 0-1
# control periods of transport (closed_loop.simulate, seed 0). The budget caps the approach.
MOVE_TIME = 5.2


def stamp(msg):
    """A message's header stamp, s."""
    return msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec


def start_pair(process, *controller_args, time_scale=TIME_SCALE, lockstep=False):
    sim = process([executable('simulator'), '--ros-args', '--params-file',
                   TOP / 'config/simulator.yaml', '-r', f'__ns:={NS}', '-p',
                   f'time_scale:={time_scale}', '-p', 'publish_clock:=true',
                   '-p', f'lockstep:={str(lockstep).lower()}'])
    ctl = process([executable('controller'), '--ros-args', '--params-file',
                   TOP / 'config/controller.yaml', '-r', f'__ns:={NS}', '-p',
                   'use_sim_time:=true', *controller_args])
    return sim, ctl


class Loop:
    """The test's side of the graph: commands out, states in, sim time from /clock."""

    def __init__(self, ros):
        self.ros = ros
        self.node = ros.node('controller_test', parameter_overrides=[
            Parameter('use_sim_time', value=True)])
        self.joint, self.state, self.heater = [], [], []
        self.node.create_subscription(JointState, f'{NS}/joint_states', self.joint.append,
                                      qos_profile_sensor_data)
        self.node.create_subscription(ControllerState, f'{NS}/controller/state',
                                      self.state.append, 10)
        self.node.create_subscription(HeaterCommand, f'{NS}/servo/heater_command',
                                      self.heater.append, 10)
        self.pub = self.node.create_publisher(JointState, f'{NS}/joint_command', 10)
        self.target = None
        self.timer = self.node.create_timer(0.05, self._send)
        assert ros.spin_until(lambda: self.state and self.heater and self.joint
                              and self.pub.get_subscription_count(), 30)

    def _send(self):
        if self.target is not None:
            self.pub.publish(JointState(name=['servo_joint'], position=[self.target]))

    def sim_time(self):
        return self.node.get_clock().now().nanoseconds * 1e-9

    def angle(self):
        return self.joint[-1].position[0]


def test_a_joint_command_moves_the_servo_to_the_target(ros, process):
    # In lockstep on sim time: the plant steps once the controller has answered, so the loop's
    # latency is the controller's own on any machine. Free-running, the graph transport of a
    # loaded 2-core CI machine alone slowed the move and left a 0.75 deg limit cycle.
    sim, ctl = start_pair(process, '-p', 'command_timeout:=1.0', lockstep=True)
    loop = Loop(ros)
    truth = []
    loop.node.create_subscription(PlantTruth, f'{NS}/simulator/truth', truth.append, 1000)
    assert loop.state[-1].mode == ControllerState.MODE_IDLE
    assert loop.heater[-1].duty == 0.0, 'no command yet: heater off'
    loop.target = 0.0
    assert ros.spin_until(lambda: abs(loop.angle()) < math.radians(0.5), 60)
    # By stamps, from the controller taking the command: on a loaded machine the test's own
    # command and callbacks take wall time, which the lockstep does not wait for.
    arrived = stamp(loop.joint[-1])
    assert ros.spin_until(lambda: loop.state[-1].mode == ControllerState.MODE_TRACKING, 10)
    elapsed = arrived - min(stamp(s) for s in loop.state
                            if s.mode == ControllerState.MODE_TRACKING)
    assert elapsed < 1.5 * MOVE_TIME, f'{elapsed:.2f} s of sim time'
    # It stays there: no limit cycle beyond 0.5 deg over the next 2 s. Judged on the true
    # angle (simulator/truth): the hold band freezes the power while the error filtered at the
    # motion bandwidth is within 6 counts (0.5 deg), so a hold 5 counts off is the design, and
    # its raw readings (0.5-count noise sd, 1 count = 0.083 deg) flicker to 7 counts, 0.58 deg:
    # that, not the lockstep (its one timeout on a loaded machine is at start-up, before the
    # move), failed a CI run.
    # By stamp, and waited for on truth's own stamps: the test's reliable subscription lags
    # the simulation by seconds on a loaded machine (the test process takes 800 messages/s).
    hold_start = loop.sim_time()
    assert ros.spin_until(lambda: truth and stamp(truth[-1]) > hold_start + 2.0, 60)
    recent = [m.position for m in truth if stamp(m) > hold_start + 0.5]
    assert len(recent) > 50, len(recent)
    assert max(abs(p) for p in recent) < math.radians(0.5), (
        f'duty {[round(h.duty, 2) for h in loop.heater[-20:]]}\n' + ctl.output())

    # Commands stop: after command_timeout the controller relaxes, heater off, it falls.
    loop.target = None
    assert ros.spin_until(lambda: loop.state[-1].mode == ControllerState.MODE_RELAXED, 30)
    assert ros.spin_until(lambda: loop.heater[-1].duty == 0.0, 5)
    assert ros.spin_until(lambda: loop.angle() < math.radians(-10), 60)
    assert ctl.stop() == 0, ctl.output()
    assert sim.stop() == 0, sim.output()


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM])
def test_a_signal_stops_the_controller_with_the_heater_off(ros, process, sig):
    sim, ctl = start_pair(process)
    loop = Loop(ros)
    loop.target = math.radians(20)
    assert ros.spin_until(lambda: loop.heater[-1].duty > 0.0, 30), ctl.output()
    assert ctl.stop(sig) == 0, ctl.output()
    # The last command the controller sent, after the signal: heater off.
    assert ros.spin_until(lambda: loop.heater[-1].duty == 0.0, 5), loop.heater[-3:]
    assert sim.stop() == 0, sim.output()


def test_bad_commands_are_refused_and_change_nothing(ros, process):
    sim, ctl = start_pair(process, '-p', 'command_timeout:=0.0')
    loop = Loop(ros)
    loop.target = math.radians(10)
    assert ros.spin_until(lambda: loop.state[-1].mode == ControllerState.MODE_TRACKING, 30)
    loop.target = None
    bad = [JointState(name=['servo_joint'], position=[math.nan]),
           JointState(name=['servo_joint'], position=[math.inf]),
           JointState(name=['servo_joint'], position=[math.radians(60)]),
           JointState(name=['other_joint'], position=[0.2]),
           JointState(name=['servo_joint', 'b'], position=[0.2])]
    diagnostics = []
    loop.node.create_subscription(DiagnosticArray, '/diagnostics', diagnostics.append, 10)
    for msg in bad:
        loop.pub.publish(msg)

    def refused():
        for array in diagnostics:
            for status in array.status:
                values = {kv.key: kv.value for kv in status.values}
                if values.get('commands refused') == str(len(bad)):
                    return True
        return False

    assert ros.spin_until(refused, 20), 'every bad command counted as refused'
    # The warning is throttled: the first one is logged with its reason.
    assert ctl.wait_for_line(lambda line: 'WARN' in line and 'not finite' in line, 5)
    assert math.isclose(loop.state[-1].reference, math.radians(10))
    assert loop.state[-1].mode == ControllerState.MODE_TRACKING


def test_disable_sends_duty_zero_and_gains_are_validated(ros, process):
    sim, ctl = start_pair(process)
    loop = Loop(ros)
    loop.target = math.radians(20)
    assert ros.spin_until(lambda: loop.heater and loop.heater[-1].duty > 0.0, 30)
    enable = loop.node.create_client(SetBool, f'{NS}/controller/enable')
    assert ros.spin_until(enable.service_is_ready, 10)
    future = enable.call_async(SetBool.Request(data=False))
    assert ros.spin_until(future.done, 10) and future.result().success
    assert ros.spin_until(lambda: loop.state[-1].mode == ControllerState.MODE_DISABLED, 10)
    n = len(loop.heater)
    ros.spin_until(lambda: len(loop.heater) > n + 50, 10)
    assert all(m.duty == 0.0 for m in loop.heater[n + 2:]), 'disabled means duty 0'

    params = loop.node.create_client(SetParameters, f'{NS}/controller/set_parameters')
    assert ros.spin_until(params.service_is_ready, 10)

    def set_values(**values):
        future = params.call_async(SetParameters.Request(parameters=[
            Parameter(k.replace('__', '.'), value=v).to_parameter_msg()
            for k, v in values.items()]))
        assert ros.spin_until(future.done, 10)
        return future.result().results[0]

    refused = set_values(gains__rate_loop_gain=5.0)
    assert not refused.successful and 'range' in refused.reason.lower()
    assert set_values(gains__sliding_bandwidth=50.0).successful
    refused = set_values(gains__fast_root=20.0)
    assert not refused.successful and 'fast_root' in refused.reason
    refused = set_values(algorithm='bang')
    assert not refused.successful and 'smc' in refused.reason
    assert set_values(gains__sliding_bandwidth=8.0).successful
    assert ctl.wait_for_line(lambda line: 'alpha 8 1/s' in line, 10), ctl.output()


def controller_status(diagnostics):
    """The controller's latest DiagnosticStatus (level, message, {key: value}), or None."""
    for array in reversed(diagnostics):
        for status in array.status:
            if status.name.endswith('controller: position control'):
                return status.level, status.message, {kv.key: kv.value for kv in status.values}
    return None


def stamped_now(loop, msg, ahead_ns=0):
    ns = loop.node.get_clock().now().nanoseconds + ahead_ns
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(ns, 10 ** 9)
    return msg


def test_absurd_joint_states_are_refused_and_the_servo_keeps_tracking(ros, process):
    """One joint_states at 1e308 used to leave the observers at NaN for good (duty 0, mode
    still TRACKING, no warning). Now it is refused, named for its topic, and counted."""
    # In real time: at 4x a busy machine can starve the loop into a feedback timeout.
    sim, ctl = start_pair(process, '-p', 'command_timeout:=0.0', time_scale=1.0)
    loop = Loop(ros)
    diagnostics = []
    loop.node.create_subscription(DiagnosticArray, '/diagnostics', diagnostics.append, 10)
    spoof = loop.node.create_publisher(JointState, f'{NS}/joint_states', 10)
    loop.target = 0.0
    assert ros.spin_until(lambda: abs(loop.angle()) < math.radians(0.5), 60), ctl.output()
    assert ros.spin_until(lambda: spoof.get_subscription_count() >= 2, 10)  # ours, the ctl's
    bad = [JointState(name=['servo_joint'], position=[1e308]),
           JointState(name=['servo_joint'], position=[math.radians(200.0)]),
           JointState(name=['servo_joint', 'servo_joint'], position=[0.1, 0.2])]
    for msg in bad:
        spoof.publish(stamped_now(loop, msg))
    # The first is logged (the warning is throttled), with its topic's name.
    assert ctl.wait_for_line(lambda line: 'WARN' in line and 'joint_states refused' in line
                             and 'outside what the sensor reads' in line, 10), ctl.output()
    assert 'joint_command refused' not in ctl.output()

    def refused():   # the subscription is best effort: a spoof may be lost, so count to 1+
        status = controller_status(diagnostics)
        return status and int(status[2]['joint_states refused']) >= 1
    assert ros.spin_until(refused, 20), controller_status(diagnostics)
    # Still tracking, with sound numbers (the hold's figures are the first test's).
    mark = len(loop.state)
    assert ros.spin_until(lambda: len(loop.state) > mark + 100, 20)
    recent = loop.state[-50:]
    assert all(s.mode == ControllerState.MODE_TRACKING and 0.0 <= s.duty <= 1.0
               and math.isfinite(s.error) and math.isfinite(s.sliding_variable)
               for s in recent), recent[-1]
    level, _, values = controller_status(diagnostics)
    assert level == DiagnosticStatus.OK and values['law resets (non-finite state)'] == '0'


def test_limits_beyond_the_reachable_stroke_are_refused(ros, process):
    ctl = process([executable('controller'), '--ros-args', '--params-file',
                   TOP / 'config/controller.yaml', '-r', f'__ns:={NS}',
                   '-p', 'limits.position_max:=0.7853981633974483'])
    assert ctl.popen.wait(30) == 1, ctl.output()
    assert 'limits.position_max' in ctl.output() and 'reachable stroke' in ctl.output()
    assert '[-48.3, 43.9] deg' in ctl.output(), ctl.output()
    sim, ctl = start_pair(process)
    loop = Loop(ros)
    params = loop.node.create_client(SetParameters, f'{NS}/controller/set_parameters')
    assert ros.spin_until(params.service_is_ready, 10)
    for name, value in (('limits.position_max', math.radians(45.0)),
                        ('limits.position_min', math.radians(-50.0))):
        future = params.call_async(SetParameters.Request(parameters=[
            Parameter(name, value=value).to_parameter_msg()]))
        assert ros.spin_until(future.done, 10)
        result = future.result().results[0]
        assert not result.successful and name in result.reason, result.reason
        assert 'reachable stroke' in result.reason
    future = params.call_async(SetParameters.Request(parameters=[
        Parameter('limits.position_max', value=math.radians(43.0)).to_parameter_msg()]))
    assert ros.spin_until(future.done, 10) and future.result().results[0].successful


def test_a_target_beyond_a_load_stalls_to_heater_off(ros, process):
    """With 40 N mm of load the stroke ends at 39.1 deg: the default limit, 40 deg, is beyond
    it. Without the guard both controllers held full duty for good."""
    stall_timeout = 4.0
    # In lockstep: free-running at 4x, a busy machine starved the loop into the simulator's
    # command timeout, and the heater cut out under the guard's feet.
    sim = process([executable('simulator'), '--ros-args', '--params-file',
                   TOP / 'config/simulator.yaml', '-r', f'__ns:={NS}', '-p',
                   f'time_scale:={TIME_SCALE}', '-p', 'publish_clock:=true', '-p',
                   'lockstep:=true', '-p', 'plant.load_torque:=0.04'])
    ctl = process([executable('controller'), '--ros-args', '--params-file',
                   TOP / 'config/controller.yaml', '-r', f'__ns:={NS}', '-p',
                   'use_sim_time:=true', '-p', 'command_timeout:=0.0', '-p',
                   f'stall_timeout:={stall_timeout}'])
    loop = Loop(ros)
    truth, diagnostics = [], []
    loop.node.create_subscription(PlantTruth, f'{NS}/simulator/truth', truth.append, 1000)
    loop.node.create_subscription(DiagnosticArray, '/diagnostics', diagnostics.append, 10)
    loop.target = math.radians(40.0)
    assert ros.spin_until(lambda: loop.angle() > math.radians(38.5), 60), ctl.output()
    # (A FAULT alone could be a feedback timeout on a busy machine: the log says which.)
    assert ros.spin_until(lambda: any('ERROR' in line and 'stalled' in line
                                      for line in ctl.lines), 60), ctl.output()
    stalled = loop.sim_time()
    # Progress ends where the loaded stroke does: the angle within 0.1 deg of its highest.
    stamped = [(m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec, m.position[0])
               for m in loop.joint if len(m.position) == 1]
    top = max(a for t, a in stamped if t < stalled)
    arrived = next(t for t, a in stamped if a > top - math.radians(0.1))
    # Within the stall time plus a margin (the law's restart on reaching its surface, 1-2 s).
    assert stall_timeout - 1.0 < stalled - arrived < stall_timeout + 3.0, (arrived, stalled)
    assert ros.spin_until(lambda: loop.state[-1].mode == ControllerState.MODE_FAULT, 5)
    assert ros.spin_until(lambda: (controller_status(diagnostics) or (0, '', {}))[1]
                          .startswith('stalled'), 20), controller_status(diagnostics)
    level, _, values = controller_status(diagnostics)
    assert level == DiagnosticStatus.ERROR and values['stalls'] == '1'
    # Heater off for good (the target is streamed on: the same target is no new command).
    mark = len(loop.heater)
    ros.spin_until(lambda: loop.sim_time() > stalled + 3.0, 30)
    assert len(loop.heater) > mark + 100 and all(h.duty == 0.0 for h in loop.heater[mark:])
    assert max(t.wire_temperature for t in truth) < 135.0    # the simulator's own cut: 130
    assert truth[-1].wire_temperature < max(t.wire_temperature for t in truth) - 10.0
    # A reachable target re-arms it.
    loop.target = math.radians(20.0)
    assert ros.spin_until(lambda: loop.state[-1].mode == ControllerState.MODE_TRACKING, 20)
    assert ros.spin_until(lambda: abs(loop.angle() - math.radians(20.0)) < math.radians(1.0),
                          60), ctl.output()


def test_a_flood_of_future_stamped_commands_is_bounded_and_the_servo_stays_responsive(
        ros, process):
    """Joint_commands stamped ahead (100 k once) grew the held schedule without bound, and a
    held one overrode a newer command when it came due. (The schedule's own rules and its
    100 k bound are test_command_schedule's; the latency under a flood is bench_command_flood's.)
    """
    sim, ctl = start_pair(process, '-p', 'command_timeout:=0.0')
    loop = Loop(ros)
    diagnostics = []
    loop.node.create_subscription(DiagnosticArray, '/diagnostics', diagnostics.append, 100)
    loop.target = 0.0
    assert ros.spin_until(lambda: loop.state[-1].mode == ControllerState.MODE_TRACKING, 30)
    loop.target = None
    # Depth 10 as a sender would have it: a deeper reliable queue backs up in the sender.
    flood = loop.node.create_publisher(JointState, f'{NS}/joint_command', 10)
    # The heater commands of the flood's time, kept whole: the flood's spin_once calls take one
    # callback each, so what they hand over depends on the machine, not on the controller.
    during = []
    heater_sub = loop.node.create_subscription(HeaterCommand, f'{NS}/servo/heater_command',
                                               during.append, 10000)
    assert ros.spin_until(lambda: heater_sub.get_publisher_count() and during, 10)
    flood_start_ns = loop.node.get_clock().now().nanoseconds
    stamp = 0
    # Three times the schedule's capacity (10 k): the bound must hold it back.
    for k in range(3 * CAPACITY):
        # 9 s ahead of the feedback, rising, so that as many as can be are held at once.
        stamp = max(stamp + 1, loop.node.get_clock().now().nanoseconds + 9 * 10 ** 9)
        msg = JointState(name=['servo_joint'], position=[0.0])
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 10 ** 9)
        flood.publish(msg)
        if k % 200 == 0:
            loop.ros.executor.spin_once(timeout_sec=0.0)   # sim time and our subscriptions
    assert ctl.popen.poll() is None, ctl.output()
    # The heater kept being commanded while the flood went on (sim time, from /clock as the
    # flood's spin_once calls took it; seen: 409-473 commands over 12-36 s of sim time, the
    # controller slowed by the flood but answering).
    flood_end_ns = loop.node.get_clock().now().nanoseconds
    ros.spin_until(lambda: False, 0.5)   # what was sent meanwhile arrives
    answered = [m for m in during if flood_start_ns <= m.header.stamp.sec * 10 ** 9
                + m.header.stamp.nanosec <= flood_end_ns]
    span_s = (flood_end_ns - flood_start_ns) * 1e-9
    assert len(answered) > 20, (len(answered), span_s)
    # Bounded: never more held than the capacity.
    ros.spin_until(lambda: False, 2.0)
    held = [int(v['commands held']) for v in
            (controller_status([d])[2] for d in diagnostics if controller_status([d]))]
    assert held and max(held) <= CAPACITY, held
    # Responsive: a command that takes effect at once ends the flood's schedule ...
    target = math.radians(10.0)
    loop.pub.publish(JointState(name=['servo_joint'], position=[target]))
    assert ros.spin_until(lambda: math.isclose(loop.state[-1].reference, target), 10)
    assert loop.state[-1].mode == ControllerState.MODE_TRACKING
    assert ros.spin_until(lambda: controller_status(diagnostics)[2]['commands held'] == '0', 10)
    # ... and no held one overrides it when its stamp comes (up to 9 s later).
    start = loop.sim_time()
    mark = len(loop.state)
    ros.spin_until(lambda: loop.sim_time() > start + 10.0, 60)
    # (NaN while the law does not run: a busy machine can starve the loop into a feedback
    # timeout, heater off, and that is the safe answer; the flood's references were 0.)
    assert all(math.isclose(s.reference, target) or math.isnan(s.reference)
               for s in loop.state[mark:]), [s.reference for s in loop.state[mark:]
                                             if not math.isclose(s.reference, target)][:5]
    assert ctl.popen.poll() is None and 'Traceback' not in ctl.output()
