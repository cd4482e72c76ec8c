"""The hardware_interface node against the MCU emulator over a real pty, in separate processes.

The lifecycle is driven through ``hardware_interface/change_state`` as a robot's lifecycle
manager would. The lifecycle, signal and calibration tests run the ``mcu_emulator``
executable; the fault tests run the same emulator in this process (`ObservedEmulator`) so
that they inject each fault at the moment they choose and see the heater at the MCU itself.
"""

import math
import signal
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from lifecycle_msgs.msg import State, Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rcl_interfaces.srv import SetParameters
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import JointState
import pytest

from bowden_servo_msgs.msg import HeaterCommand, HeaterCommandArray, ServoState, \
    ServoStateArray
from bowden_servo_ros.core.link.mcu_link import McuLink
from bowden_servo_ros.core.link.protocol import (
    FaultFlags, PROTOCOL_VERSION, StatusFlags,
)

from conftest import executable, TOP
from test_hardware_link import no_gc_pauses, ObservedEmulator   # noqa: F401 (a fixture)

NS = '/hw_test'
PARAMS = TOP / 'config/hardware_interface.yaml'
DUTY = 0.3


class Graph:
    """The test's side: lifecycle clients, servo/state and joint_states in, commands out."""

    NAME, STATE, HEATER = 'hardware_test', ServoState, HeaterCommand

    def __init__(self, ros):
        self.ros = ros
        self.node = ros.node(self.NAME)
        self.states, self.joints, self.diagnostics = [], [], []
        self.node.create_subscription(self.STATE, f'{NS}/servo/state',
                                      lambda m: self.states.append((time.monotonic(), m)), 50)
        self.node.create_subscription(JointState, f'{NS}/joint_states', self.joints.append,
                                      qos_profile_sensor_data)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self.diagnostics.append,
                                      10)
        self.change = self.node.create_client(ChangeState,
                                              f'{NS}/hardware_interface/change_state')
        self.get = self.node.create_client(GetState, f'{NS}/hardware_interface/get_state')
        self.params = self.node.create_client(SetParameters,
                                              f'{NS}/hardware_interface/set_parameters')
        self.heater = self.node.create_publisher(self.HEATER, f'{NS}/servo/heater_command', 10)
        self.duty = None          # published every 10 ms while not None
        self.last_sent = None
        self.node.create_timer(0.01, self._drive)

    def _command(self):
        return None if self.duty is None else HeaterCommand(duty=self.duty)

    def _drive(self):
        command = self._command()
        if command is not None:
            # Answering the latest joint_states, as a controller does (source_stamp).
            if self.joints:
                command.source_stamp = self.joints[-1].header.stamp
            self.heater.publish(command)
            self.last_sent = time.monotonic()

    def ready(self, proc, timeout=30):
        assert self.ros.spin_until(lambda: self.change.service_is_ready()
                                   and self.get.service_is_ready(), timeout), proc.output()

    def call(self, client, request, timeout=10):
        future = client.call_async(request)
        assert self.ros.spin_until(future.done, timeout)
        return future.result()

    def transition(self, transition_id):
        """Request a transition; True if it succeeded."""
        request = ChangeState.Request(transition=Transition(id=transition_id))
        return self.call(self.change, request).success

    def lifecycle(self):
        return self.call(self.get, GetState.Request()).current_state.id

    def set_parameter(self, name, value):
        request = SetParameters.Request(parameters=[Parameter(name, value=value)
                                                    .to_parameter_msg()])
        return self.call(self.params, request).results[0]

    def wait_state(self, predicate, timeout=5.0, since=None):
        """The first servo/state (received after ``since``, default now) that satisfies it."""
        since = time.monotonic() if since is None else since
        found = []

        def check():
            for t, m in self.states:
                if t >= since and predicate(m):
                    found.append((t, m))
                    return True
            return False

        assert self.ros.spin_until(check, timeout), (
            f'no matching servo/state within {timeout} s; last: '
            f'{self.states[-1][1] if self.states else None}')
        return found[0]

    def spin(self, seconds):
        self.ros.spin_until(lambda: False, seconds)

    def heat(self, duty=DUTY):
        self.duty = duty
        return self.wait_state(lambda m: m.duty_applied == duty and m.heater_enabled)

    def diagnostic(self, predicate, timeout=5.0):
        since = len(self.diagnostics)
        found = []

        def check():
            for array in self.diagnostics[since:]:
                for status in array.status:
                    if 'hardware interface' in status.name and predicate(status):
                        found.append(status)
                        return True
            return False

        assert self.ros.spin_until(check, timeout)
        return found[0], {kv.key: kv.value for kv in found[0].values}


def start_node(process, port, *args):
    return process([executable('hardware_interface'), '--ros-args', '--params-file', PARAMS,
                    '-r', f'__ns:={NS}', '-p', f'port:={port}', *args])


def start_emulator(process, port, *args):
    emu = process([executable('mcu_emulator'), '--link', port, *args])
    assert emu.wait_for_line(lambda line: line.startswith('/dev/'), 30), emu.output()
    return emu


def mcu_after_exit(port):
    """The MCU's state as its feedback shows it, read by this test once the node is gone."""
    with McuLink.open(port) as link:
        frame = link.read_feedback(timeout=1.0)
        frame = link.read_feedback(timeout=1.0)   # a whole frame, after any partial one
    assert frame is not None
    return frame


def test_lifecycle_heats_only_while_active(ros, process, tmp_path):
    port = str(tmp_path / 'ttyBSV')
    node_proc = start_node(process, port)
    start_emulator(process, port)
    g = Graph(ros)
    g.ready(node_proc)
    assert g.lifecycle() == State.PRIMARY_STATE_UNCONFIGURED
    assert not g.states, 'nothing published before configure'
    # configure: port open, handshake done, feedback flowing, heater off.
    assert g.transition(Transition.TRANSITION_CONFIGURE), node_proc.output()
    assert g.lifecycle() == State.PRIMARY_STATE_INACTIVE
    _, state = g.wait_state(lambda m: True)
    assert not state.heater_enabled and state.duty_applied == 0.0 and state.fault_flags == 0
    assert state.position == pytest.approx(-0.84, abs=0.05), 'the cold end of the stroke'
    assert g.ros.spin_until(lambda: len(g.joints) > 5)
    assert g.joints[-1].name == ['servo_joint'] and abs(g.joints[-1].velocity[0]) < 0.5
    g.duty = DUTY
    g.spin(0.3)
    assert all(m.duty_applied == 0.0 for _, m in g.states[-20:]), 'inactive never heats'
    # activate: heats; the diagnostics show a healthy link.
    assert g.transition(Transition.TRANSITION_ACTIVATE), node_proc.output()
    g.heat()
    status, values = g.diagnostic(lambda s: values_of(s)['lifecycle state'] == 'active')
    assert status.level == DiagnosticStatus.OK, status.message
    assert float(values['feedback rate (Hz)']) == pytest.approx(200, abs=15)
    assert float(values['round-trip latency median (ms)']) < 10.0
    assert values['CRC errors'] == '0' and values['calibrated'] == 'True'
    # The loop latency of the commands: the graph's share plus the serial link's (3.6 ms).
    latency = g.states[-1][1].command_latency
    assert 0.0036 < latency < 0.1, latency
    # The command stream stops: the host's timeout turns the heater off.
    g.duty = None
    t, state = g.wait_state(lambda m: m.duty_applied == 0.0, since=g.last_sent)
    assert t - g.last_sent < 0.3
    assert state.fault_flags & ServoState.FAULT_WATCHDOG_TRIPPED and state.heater_enabled
    g.heat()
    # deactivate: heater off at once; commands no longer heat.
    assert g.transition(Transition.TRANSITION_DEACTIVATE)
    _, state = g.wait_state(lambda m: not m.heater_enabled)
    g.spin(0.1)
    assert g.states[-1][1].duty_applied == 0.0
    assert g.transition(Transition.TRANSITION_ACTIVATE)
    g.heat()
    assert g.transition(Transition.TRANSITION_DEACTIVATE)
    # cleanup closes the port: the states stop; configure opens it again.
    assert g.transition(Transition.TRANSITION_CLEANUP)
    assert g.lifecycle() == State.PRIMARY_STATE_UNCONFIGURED
    g.spin(0.1)
    count = len(g.states)
    g.spin(0.3)
    assert len(g.states) == count
    assert g.transition(Transition.TRANSITION_CONFIGURE)
    g.wait_state(lambda m: True)
    assert g.transition(Transition.TRANSITION_INACTIVE_SHUTDOWN)
    assert g.lifecycle() == State.PRIMARY_STATE_FINALIZED
    g.duty = None
    assert node_proc.stop() == 0, node_proc.output()
    frame = mcu_after_exit(port)
    assert frame.duty_counts == 0 and not frame.status & StatusFlags.ENABLED


def values_of(status):
    return {kv.key: kv.value for kv in status.values}


def test_safety_parameters_are_bounded_and_read_only_while_active(ros, process, tmp_path):
    port = str(tmp_path / 'ttyBSV')
    node_proc = start_node(process, port)
    start_emulator(process, port)
    g = Graph(ros)
    g.ready(node_proc)
    # Looser than the firmware's ceilings: refused in any state.
    for name, value in (('timeouts.heater_command', 10.0), ('mcu.watchdog_timeout', 5.0),
                        ('mcu.thermal_limit', 200.0), ('timeouts.feedback', 1.0)):
        result = g.set_parameter(name, value)
        assert not result.successful, (name, value)
    assert g.transition(Transition.TRANSITION_CONFIGURE), node_proc.output()
    # Inactive: stricter values are taken (and sent to the MCU).
    assert g.set_parameter('mcu.thermal_limit', 100.0).successful
    assert g.transition(Transition.TRANSITION_ACTIVATE), node_proc.output()
    g.heat()
    # Active: every safety parameter is read-only, and the refusal names it.
    for name, value in (('timeouts.heater_command', 0.05), ('mcu.watchdog_timeout', 0.05),
                        ('mcu.duty_max', 0.5), ('mcu.thermal_limit', 90.0),
                        ('timeouts.feedback', 0.1), ('timeouts.feedback_age', 0.02)):
        result = g.set_parameter(name, value)
        assert not result.successful and name in result.reason, (name, result.reason)
        assert 'read-only while active' in result.reason
    _, values = g.diagnostic(lambda s: values_of(s)['lifecycle state'] == 'active')
    assert float(values['thermal limit (K above ambient)']) == 100.0
    assert g.set_parameter('velocity_filter', 0.05).successful, 'other parameters stay live'
    assert g.transition(Transition.TRANSITION_DEACTIVATE)
    assert g.set_parameter('timeouts.heater_command', 0.05).successful
    g.duty = None
    assert node_proc.stop() == 0, node_proc.output()


def test_an_impossible_lifecycle_transition_is_refused_and_the_node_lives(ros, process,
                                                                         tmp_path):
    port = str(tmp_path / 'ttyBSV')
    node_proc = start_node(process, port)
    start_emulator(process, port)
    g = Graph(ros)
    g.ready(node_proc)
    assert g.transition(Transition.TRANSITION_CONFIGURE), node_proc.output()
    assert g.transition(Transition.TRANSITION_ACTIVATE), node_proc.output()
    g.heat()
    # configure while active, activate again, an unknown id, and an unknown label.
    for transition_id in (Transition.TRANSITION_CONFIGURE, Transition.TRANSITION_ACTIVATE, 99):
        assert not g.transition(transition_id), transition_id
    request = ChangeState.Request(transition=Transition(label='explode'))
    assert not g.call(g.change, request).success
    assert node_proc.popen.poll() is None, node_proc.output()
    assert g.lifecycle() == State.PRIMARY_STATE_ACTIVE
    g.heat()                                   # still serving, still heating
    _, values = g.diagnostic(lambda s: values_of(s)['lifecycle state'] == 'active')
    assert values['lifecycle transitions refused'] == '3'
    assert 'lifecycle transition id 99 refused' in node_proc.output()
    assert g.transition(Transition.TRANSITION_DEACTIVATE)
    g.duty = None
    assert node_proc.stop() == 0, node_proc.output()


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM])
def test_a_signal_turns_the_heater_off_first(ros, process, tmp_path, sig):
    port = str(tmp_path / 'ttyBSV')
    node_proc = start_node(process, port)
    start_emulator(process, port)
    g = Graph(ros)
    g.ready(node_proc)
    assert g.transition(Transition.TRANSITION_CONFIGURE), node_proc.output()
    assert g.transition(Transition.TRANSITION_ACTIVATE), node_proc.output()
    g.heat()
    assert node_proc.stop(sig) == 0, node_proc.output()
    frame = mcu_after_exit(port)
    # Disabled by the node on its way out, not cut by the MCU's watchdog after it died.
    assert frame.duty_counts == 0 and not frame.status & StatusFlags.ENABLED
    assert not frame.faults & FaultFlags.WATCHDOG_TRIPPED


def test_an_uncalibrated_node_refuses_to_activate(ros, process, tmp_path):
    port = str(tmp_path / 'ttyBSV')
    node_proc = start_node(process, port, '-p', 'calibration.counts_per_radian:=0.0')
    start_emulator(process, port)
    g = Graph(ros)
    g.ready(node_proc)
    assert g.transition(Transition.TRANSITION_CONFIGURE), node_proc.output()
    _, state = g.wait_state(lambda m: True)
    assert math.isnan(state.position) and 0 < state.potentiometer_counts < 4095
    g.spin(0.2)
    assert not g.joints, 'no joint_states without a calibration'
    assert not g.transition(Transition.TRANSITION_ACTIVATE)
    assert g.lifecycle() == State.PRIMARY_STATE_INACTIVE
    assert node_proc.wait_for_line(lambda line: 'not calibrated' in line and 'activate' in line)
    # The calibration procedure, step 5: set it while inactive, then activate.
    assert not g.set_parameter('port', '/dev/null').successful, 'read-only'
    assert g.set_parameter('calibration.counts_per_radian', 690.0).successful
    assert g.transition(Transition.TRANSITION_ACTIVATE), node_proc.output()
    assert g.ros.spin_until(lambda: len(g.joints) > 5)
    result = g.set_parameter('calibration.zero_counts', 2000.0)
    assert not result.successful and 'deactivate first' in result.reason


def test_autostart_configures_and_activates_as_the_launch_files_ask(ros, process, tmp_path):
    port = str(tmp_path / 'ttyBSV')
    start_emulator(process, port)
    node_proc = start_node(process, port, '-p', 'autostart:=true')
    g = Graph(ros)
    g.ready(node_proc)
    assert g.ros.spin_until(lambda: g.lifecycle() == State.PRIMARY_STATE_ACTIVE, 20), \
        node_proc.output()
    assert g.ros.spin_until(lambda: len(g.joints) > 5)


def test_another_protocol_version_fails_configure(ros, process, tmp_path):
    port = str(tmp_path / 'ttyBSV')
    emulator = ObservedEmulator(link_path=port, protocol_version=PROTOCOL_VERSION + 1)
    emulator.start()
    try:
        node_proc = start_node(process, port, '-p', 'timeouts.handshake:=1.0')
        g = Graph(ros)
        g.ready(node_proc)
        assert not g.transition(Transition.TRANSITION_CONFIGURE)
        assert g.lifecycle() == State.PRIMARY_STATE_UNCONFIGURED
        line = node_proc.wait_for_line(lambda line: 'configure failed' in line)
        assert (f'protocol version mismatch: host speaks {PROTOCOL_VERSION}' in line
                and f'speaks {PROTOCOL_VERSION + 1}' in line), line
    finally:
        emulator.stop()


# ---- heater off on each fault, and back without a restart


def inject(emulator, fault):
    """Inject ``fault``; return (host time, bound on the time to heater off at the MCU, s)."""
    t = time.monotonic()
    if fault == 'feedback stops':
        emulator.set_faults(drop_rate=1.0)    # the MCU's frames are lost; it still listens
        return t, 0.1                         # timeouts.feedback 0.05 s, then SET_ENABLE 0
    if fault == 'frozen MCU':
        emulator.freeze(0.4)
        return t, 0.13                        # the MCU's own watchdog, 0.1 s
    if fault == 'reset':
        emulator.reset()
        return t, 0.05                        # at once (the emulator's loop may lag)
    if fault == 'unplug':
        emulator.unplug()
        return t, 0.05                        # USB-powered: the MCU is off at once
    raise ValueError(fault)


def recover(emulator, fault):
    if fault == 'feedback stops':
        emulator.set_faults(drop_rate=0.0)
    elif fault == 'unplug':
        emulator.wait_unplugged(2.0)
        time.sleep(0.8)                       # the node's backoff reaches its longest wait
        emulator.replug()
    return time.monotonic()


@pytest.mark.parametrize('fault', ['command stream stops', 'feedback stops', 'frozen MCU',
                                   'reset', 'unplug'])
def test_heater_off_on_each_fault_and_back_without_a_restart(ros, process, tmp_path, fault):
    port = str(tmp_path / 'ttyBSV')
    emulator = ObservedEmulator(link_path=port, seed=3)
    emulator.start()
    try:
        node_proc = start_node(process, port)
        g = Graph(ros)
        g.ready(node_proc)
        assert g.transition(Transition.TRANSITION_CONFIGURE), node_proc.output()
        assert g.transition(Transition.TRANSITION_ACTIVATE), node_proc.output()
        g.heat()
        assert emulator.heater_on()
        if fault == 'command stream stops':
            g.duty = None
            g.spin(0.05)
            t, bound = g.last_sent, 0.15      # timeouts.heater_command 0.1 s, then DDS
        else:
            t, bound = inject(emulator, fault)
        assert g.ros.spin_until(lambda: not emulator.heater_on(), 1.0)
        off = emulator.first_change_after(t, on=False)
        assert off - t < bound, f'heater off after {off - t:.3f} s'
        if fault != 'command stream stops':
            g.wait_state(lambda m: m.fault_flags & ServoState.FAULT_LINK_LOST
                         and not m.heater_enabled, since=t)
        back = recover(emulator, fault)
        g.duty = DUTY
        assert g.ros.spin_until(emulator.heater_on, 3.0), node_proc.output()
        first_heat = emulator.first_change_after(back, on=True)
        assert first_heat - back < 1.0, 'link back and heating within 1 s'
        if fault != 'command stream stops':   # else the MCU stayed ready all along
            fresh = emulator.ready_after(t)
            assert fresh is not None and first_heat > fresh, (
                f'no heat before fresh feedback: t={t:.3f}, ready {emulator.ready_log[-5:]}, '
                f'heater {emulator.heater_log[-5:]}')
        assert node_proc.popen.poll() is None, 'no restart'
        assert g.lifecycle() == State.PRIMARY_STATE_ACTIVE
    finally:
        emulator.stop()


# ---- one node per microcontroller: joints on its channels (protocol version 4)

JOINTS = ['j0', 'j1', 'j2', 'j3', 'j4', 'j5']
JOINT_DUTIES = [0.10, 0.15, 0.20, 0.25, 0.30, 0.35]
SHIFT = -100.0     # counts: j2's potentiometer is mounted off by this (its own calibration)


def joints_params(tmp_path, joints=JOINTS):
    """A parameter file with ``joints`` and per-joint values: j1 capped at 0.12, j2 calibrated
    SHIFT counts off."""
    path = tmp_path / 'joints.yaml'
    zero = 2048.0 + SHIFT
    path.write_text(f'/**/hardware_interface:\n  ros__parameters:\n'
                    f'    joints: [{", ".join(joints)}]\n'
                    f'    j1: {{mcu: {{duty_max: 0.12}}}}\n'
                    f'    j2: {{calibration: {{zero_counts: {zero}}}}}\n')
    return path


def start_joints_node(process, port, params, *args):
    return process([executable('hardware_interface'), '--ros-args', '--params-file', PARAMS,
                    '--params-file', params, '-r', f'__ns:={NS}', '-p', f'port:={port}', *args])


class JointsGraph(Graph):
    """Graph for a node with joints: ServoStateArray in, HeaterCommandArray out."""

    NAME, STATE, HEATER = 'hardware_joints_test', ServoStateArray, HeaterCommandArray

    def __init__(self, ros):
        super().__init__(ros)
        self.duties = None        # {joint: duty} published every 10 ms while not None

    def _command(self):
        if self.duties is None:
            return None
        # Another board's joint in the same message, at full duty: not ours, ignored.
        return HeaterCommandArray(joint_names=list(self.duties) + ['other_board_joint'],
                                  duty=list(self.duties.values()) + [1.0])

    def statuses(self, predicate, timeout=5.0):
        """The next /diagnostics array of the node whose {status name: status} satisfies it."""
        since = len(self.diagnostics)
        found = []

        def check():
            for array in self.diagnostics[since:]:
                named = {s.name.rsplit(': ', 1)[-1]: s for s in array.status
                         if 'hardware interface' in s.name}
                if named and predicate(named):
                    found.append(named)
                    return True
            return False

        assert self.ros.spin_until(check, timeout), [
            (s.name, s.message) for a in self.diagnostics[-1:] for s in a.status]
        return found[0]


def heating_all(g, emulator, want):
    """Command JOINT_DUTIES until every channel applies ``want`` (counts) at the MCU."""
    g.duties = dict(zip(JOINTS, JOINT_DUTIES))
    assert g.ros.spin_until(lambda: [emulator.channel_output(i) for i in range(6)] == want,
                            5.0), [emulator.channel_output(i) for i in range(6)]


def test_joints_track_their_commands_and_an_open_pot_cuts_only_its_channel(ros, process,
                                                                            tmp_path, no_gc_pauses):
    port = str(tmp_path / 'ttyBSV')
    emulator = ObservedEmulator(link_path=port, seed=3, channels=6)
    emulator.start()
    try:
        node_proc = start_joints_node(process, port, joints_params(tmp_path))
        g = JointsGraph(ros)
        g.ready(node_proc)
        assert g.transition(Transition.TRANSITION_CONFIGURE), node_proc.output()
        assert g.transition(Transition.TRANSITION_ACTIVATE), node_proc.output()
        want = [1200 if i == 1 else round(d * 10000) for i, d in enumerate(JOINT_DUTIES)]
        heating_all(g, emulator, want)
        _, msg = g.wait_state(lambda m: [round(s.duty_applied * 1e4) for s in m.servos] == want)
        assert [s.joint_name for s in msg.servos] == JOINTS
        assert all(s.heater_enabled for s in msg.servos)
        assert msg.servos[1].fault_flags & ServoState.FAULT_DUTY_CAPPED   # j1's own cap
        assert [s.duty_commanded for s in msg.servos] == JOINT_DUTIES     # not 1.0: not ours
        assert all(0.0036 < s.command_latency < 0.5 for s in msg.servos)   # measured, finite
        # One joint_states with every joint; j2 through its own calibration.
        states = g.joints[-1]
        assert states.name == JOINTS
        counts = {s.joint_name: s.potentiometer_counts for s in msg.servos}
        gain = 690.0771091355061
        assert msg.servos[2].position == pytest.approx((counts['j2'] - 2048.0 - SHIFT) / gain)
        assert msg.servos[0].position == pytest.approx((counts['j0'] - 2048.0) / gain)
        named = g.statuses(lambda n: len(n) == 7 and all(
            values_of(s).get('lifecycle state') == 'active' for s in n.values()))
        levels = {j: named[f'joint {j}'].level for j in JOINTS}
        assert levels == {**dict.fromkeys(JOINTS, DiagnosticStatus.OK),
                          'j1': DiagnosticStatus.WARN}, {k: s.message for k, s in named.items()}
        assert 'duty capped' in named['joint j1'].message
        assert float(values_of(named['joint j2'])['calibration zero (counts)']) == 2048 + SHIFT
        assert values_of(named['hardware interface'])['MCU heater channels'] == '6'
        # A joint's own safety value is read-only while active, and the refusal names it.
        result = g.set_parameter('j1.mcu.duty_max', 0.1)
        assert not result.successful and 'j1.mcu.duty_max' in result.reason, result.reason
        assert 'read-only while active' in result.reason
        # j3's potentiometer opens: its channel is cut and reported; the others go on.
        t = time.monotonic()
        emulator.set_pot_fault('open', channel=3)
        _, msg = g.wait_state(lambda m: m.servos[3].fault_flags
                              & ServoState.FAULT_POTENTIOMETER_OPEN, since=t)
        assert not msg.servos[3].heater_enabled
        assert g.ros.spin_until(lambda: emulator.channel_output(3) == 0, 1.0)
        g.spin(0.3)
        assert [emulator.channel_output(i) for i in (0, 1, 2, 4, 5)] == \
            [want[i] for i in (0, 1, 2, 4, 5)]
        assert all(emulator.first_change_after(t, on=False, channel=i) is None
                   for i in (0, 1, 2, 4, 5)), 'the other channels never went off'
        _, msg = g.wait_state(lambda m: True)
        assert all(msg.servos[i].heater_enabled and msg.servos[i].duty_applied > 0
                   for i in (0, 1, 2, 4, 5))
        assert g.joints[-1].name == ['j0', 'j1', 'j2', 'j4', 'j5'], 'j3 has no angle now'
        named = g.statuses(lambda n: n['joint j3'].level == DiagnosticStatus.ERROR)
        assert 'POT_OPEN' in named['joint j3'].message
        assert all(named[f'joint {j}'].level == DiagnosticStatus.OK for j in JOINTS
                   if j not in ('j1', 'j3')), {k: s.message for k, s in named.items()}
        assert "joint 'j3' (channel 3): MCU fault: POT_OPEN" in node_proc.output()
        assert node_proc.popen.poll() is None
        g.duties = None
        assert node_proc.stop() == 0, node_proc.output()
        assert [emulator.channel_output(i) for i in range(6)] == [0] * 6
    finally:
        emulator.stop()


def test_link_loss_turns_every_joint_off_and_a_small_board_fails_configure(ros, process,
                                                                          tmp_path, no_gc_pauses):
    port = str(tmp_path / 'ttyBSV')
    emulator = ObservedEmulator(link_path=port, seed=4, channels=6)
    emulator.start()
    try:
        node_proc = start_joints_node(process, port, joints_params(tmp_path))
        g = JointsGraph(ros)
        g.ready(node_proc)
        assert g.transition(Transition.TRANSITION_CONFIGURE), node_proc.output()
        assert g.transition(Transition.TRANSITION_ACTIVATE), node_proc.output()
        want = [1200 if i == 1 else round(d * 10000) for i, d in enumerate(JOINT_DUTIES)]
        heating_all(g, emulator, want)
        t = time.monotonic()
        emulator.set_faults(drop_rate=1.0)    # the MCU's frames are lost; it still listens
        assert g.ros.spin_until(lambda: all(emulator.channel_output(i) == 0 for i in range(6)),
                                1.0)
        offs = [emulator.first_change_after(t, on=False, channel=i) - t for i in range(6)]
        assert max(offs) < 0.3, offs   # feedback timeout 50 ms; the times: a benchmark
        _, msg = g.wait_state(lambda m: m.servos[0].fault_flags & ServoState.FAULT_LINK_LOST,
                              since=t)
        assert all(s.fault_flags & ServoState.FAULT_LINK_LOST and not s.heater_enabled
                   for s in msg.servos)
        emulator.set_faults(drop_rate=0.0)
        heating_all(g, emulator, want)
        g.duties = None
        assert node_proc.stop() == 0, node_proc.output()
    finally:
        emulator.stop()
    # Six joints on a board of two channels: configure fails and says why.
    small = ObservedEmulator(link_path=port, seed=4, channels=2)
    small.start()
    try:
        node_proc = start_joints_node(process, port, joints_params(tmp_path))
        g = JointsGraph(ros)
        g.ready(node_proc)
        assert not g.transition(Transition.TRANSITION_CONFIGURE)
        line = node_proc.wait_for_line(lambda line: 'configure failed' in line)
        assert 'drives 2 heater channel(s), but 6 joints' in line, line
    finally:
        small.stop()


def test_several_joints_conversions_round_trip():
    from rclpy.serialization import deserialize_message, serialize_message
    from bowden_servo_ros.core.link.hardware_link import ServoSample
    from bowden_servo_ros.ros import conversions
    samples = [ServoSample(time=1.0, pot_counts=100 + i, position=0.1 * i, velocity=-0.2 * i,
                           duty_applied=0.05 * i, duty_commanded=0.06 * i,
                           supply_voltage=10.0 + i, heater_enabled=bool(i % 2),
                           fault_flags=i, thermal_load=0.1, channel=i) for i in range(3)]
    names = ['a', 'b', 'c']
    msg = conversions.servo_samples_to_ros(names, 1_500_000_123, samples, [0.01, math.nan, 0.03])
    back = deserialize_message(serialize_message(msg), ServoStateArray)
    assert [s.joint_name for s in back.servos] == names
    for s, m in zip(samples, back.servos):
        assert (m.potentiometer_counts, m.position, m.duty_applied, m.duty_commanded,
                m.supply_voltage, m.heater_enabled, m.fault_flags) == (
            s.pot_counts, s.position, s.duty_applied, s.duty_commanded, s.supply_voltage,
            s.heater_enabled, s.fault_flags)
        assert conversions.time_to_ns(m.header.stamp) == 1_500_000_123
    assert back.servos[0].command_latency == 0.01 and math.isnan(back.servos[1].command_latency)
    states = conversions.joint_states_to_ros(names, 7, [0.1, 0.2, 0.3], [1.0, 2.0, 3.0])
    back = deserialize_message(serialize_message(states), JointState)
    assert list(back.name) == names and list(back.position) == [0.1, 0.2, 0.3]
    assert list(back.velocity) == [1.0, 2.0, 3.0] and conversions.time_to_ns(back.header.stamp) == 7


def test_a_refused_per_joint_value_is_named_by_the_joint_parameter():
    from bowden_servo_ros.core.errors import ParameterError
    from bowden_servo_ros.nodes.hardware_interface_node import HardwareInterfaceConfig, SPECS
    values = {s.name: s.default for s in SPECS}
    values.update({'joints': ['a', 'b'], 'b.mcu.thermal_limit': 90.0,
                   'b.timeouts.heater_command': 0.05})
    cfg = HardwareInterfaceConfig.from_values(values)
    assert [c.joint for c in cfg.link.channels] == ['a', 'b']
    a, b = cfg.link.channels
    assert (a.thermal_limit, b.thermal_limit) == (100.0, 90.0)
    assert b.command_timeout == 0.05
    assert cfg.link.channel_mcu[1].thermal_limit_dk == 900
    values['b.timeouts.heater_command'] = 0.5      # above the firmware's watchdog ceiling
    with pytest.raises(ParameterError) as refused:
        HardwareInterfaceConfig.from_values(values)
    assert refused.value.name == 'b.timeouts.heater_command', str(refused.value)
    assert "(joint 'b')" in str(refused.value) and 'ceiling' in str(refused.value)
    with pytest.raises(ParameterError, match='at most 6'):
        HardwareInterfaceConfig.from_values({**values, 'joints': list('abcdefg')})
