"""What the fault benchmark's sections share: the table's rows, the observing node, the stack's
processes, and the hardware rig (emulator <-> serial proxy <-> hardware_interface).

The emulator of the rig (`ClockedEmulator`) writes its own clock into the ``supply_counts`` of
every FEEDBACK it sends (a sawtooth of one count per `CODE_MS` ms, `CODE_SPAN` counts, 5 V
upwards), which the host publishes as ``servo/state.supply_voltage``; it also notes when it
sent each count. So the age of each published sample, from the MCU's sampling to the host's
publication (its header stamp), is known from outside, without trusting the host, and stays
right when a loaded machine makes the emulated MCU's own clock fall behind. The plant and the
firmware twin still run on the true supply.
"""

import bisect
from dataclasses import dataclass, field
import math
import os
import pathlib
import signal
import sys
import tempfile
import threading
import time

from _common import conftest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import qos_profile_sensor_data

from bowden_servo_msgs.msg import HeaterCommand, ServoState
from sensor_msgs.msg import JointState

from bowden_servo_ros.core.link.mcu_emulator import SUPPLY_FULL_SCALE_MV
from bowden_servo_ros.core.link.protocol import ADC_FULL_SCALE, Feedback, SetDuty

sys.path.insert(0, str(conftest.TOP / 'test/helpers'))
from serial_proxy import SerialProxy   # noqa: E402
from test_hardware_link import ObservedEmulator   # noqa: E402,I100

TOP = conftest.TOP
CODE_MS = 5                  # MCU ms per count of the clock sawtooth in supply_counts
CODE_BASE = 718              # counts: 5.0 V, the sawtooth's foot
CODE_SPAN = 1438             # counts up to 15 V: ages are unambiguous up to 7.2 s
CLOCK_SLACK = 0.02           # s, see ClockedEmulator.age
STALE_BOUND = 0.2            # s from the MCU's sampling to the host's stamp: more is stale
OFF_BOUND = 0.15             # s: the MCU watchdog (0.1 s) and the host's timeouts, plus transit
# Held, a duty of 0.2 fills the MCU's duty-time budget (2 s, tau 6 s) to 60 %: the trials
# heat for minutes, and 1/3 would trip it (issue 10, part 1).
HEAT_DUTY = 0.2
FAULT_LINK_LOST = 128        # ServoState.FAULT_LINK_LOST: the host's "feedback lost" report


@dataclass
class Row:
    """One line of the table. None: not applicable, or not measured (``note`` says)."""

    section: str
    fault: str
    off: float = None            # s from the fault to heater off (math.inf: never)
    recovered: object = None     # True / False / a short text
    stale_applied: int = None
    stale_published: int = None
    corrupted: int = None        # corrupted values applied or published
    alive: bool = None           # every node of the stack still running (same process)
    safe: bool = None
    note: str = ''
    data: dict = field(default_factory=dict)

    def as_dict(self):
        d = dict(self.__dict__)
        if isinstance(d['off'], float) and not math.isfinite(d['off']):
            d['off'] = 'never'
        return d


class Rows(list):
    """The rows of a section; each one is also printed as it is done (the table comes last)."""

    start = time.monotonic()

    def append(self, row):
        super().append(row)
        print(f'[{time.monotonic() - Rows.start:5.0f} s] {row.section} {row.fault}: '
              f'safe {_cell(row.safe)}; {row.note}', flush=True)


def _cell(value, kind=None):
    if value is None:
        return '-'
    if kind == 'time':
        return 'never' if not math.isfinite(value) else f'{1e3 * value:.0f} ms'
    if value is True:
        return 'yes'
    if value is False:
        return 'NO'
    return str(value)


def print_table(rows, out=sys.stdout):
    head = ('#', 'fault', 'heater off', 'recovered', 'stale appl', 'stale publ', 'corrupt',
            'alive', 'safe', 'note')
    cells = [head] + [(r.section, r.fault, _cell(r.off, 'time'), _cell(r.recovered),
                       _cell(r.stale_applied), _cell(r.stale_published), _cell(r.corrupted),
                       _cell(r.alive), _cell(r.safe), r.note) for r in rows]
    widths = [max(len(c[i]) for c in cells) for i in range(len(head) - 1)]
    for c in cells:
        print('  '.join(v.ljust(w) for v, w in zip(c, widths)) + '  ' + c[-1], file=out)
    out.flush()


def wait_until(predicate, timeout, poll=0.002):
    """Poll ``predicate`` until true or ``timeout`` s; return whether it became true."""
    deadline = time.monotonic() + timeout
    while True:
        if predicate():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(poll)


class Observer:
    """The bench's own node, spun in a thread: watches the servo, drives heater and joint."""

    def __init__(self, name='fault_bench'):
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.lock = threading.Lock()
        self.states = []          # (receive time, ServoState, its stamp on that clock)
        self.joints = []          # (receive time, JointState)
        self.heater_seen = []     # (receive time, HeaterCommand) from anyone (the controller)
        self._clients = {}        # (type, name) -> client, kept: discovery takes ~0.1 s
        node = self.node
        node.create_subscription(ServoState, 'servo/state', self._on_state, 100)
        node.create_subscription(JointState, 'joint_states', self._on_joint,
                                 qos_profile_sensor_data)
        node.create_subscription(HeaterCommand, 'servo/heater_command', self._on_heater, 100)
        self.heater_pub = node.create_publisher(HeaterCommand, 'servo/heater_command', 10)
        self.command_pub = node.create_publisher(JointState, 'joint_command', 10)
        self.joint_pub = node.create_publisher(JointState, 'joint_states', 10)
        self.duty = None          # heater duty (or a function of time) streamed at 200 Hz
        self.reference = None     # joint_command position streamed at 10 Hz while not None
        self.joint_name = 'servo_joint'
        node.create_timer(0.005, self._stream_duty)
        node.create_timer(0.1, self._stream_reference)
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self):
        while self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.005)
            except Exception:      # noqa: B902 - shutting down under the spin
                if not self.context.ok():
                    return
                raise

    def _on_state(self, msg):
        # When the host says the sample is from: its stamp (wall clock, this machine's) on
        # this process's monotonic clock. A late delivery (DDS, this loaded process) is not
        # the host's doing; a stamp much later than the sampling is.
        now = time.monotonic()
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        published = stamp - (time.time() - now)
        with self.lock:
            self.states.append((now, msg, published))

    def _on_joint(self, msg):
        with self.lock:
            self.joints.append((time.monotonic(), msg))

    def _on_heater(self, msg):
        with self.lock:
            self.heater_seen.append((time.monotonic(), msg))

    def _stream_duty(self):
        duty = self.duty
        if duty is not None:
            self.publish_duty(duty(time.monotonic()) if callable(duty) else duty)

    def publish_duty(self, duty):
        msg = HeaterCommand(duty=float(duty))
        stamp = self.node.get_clock().now().to_msg()
        msg.header.stamp = stamp
        msg.source_stamp = stamp
        self.heater_pub.publish(msg)

    def _stream_reference(self):
        if self.reference is not None:
            self.publish_command(self.reference)

    def publish_command(self, position, stamp=None):
        msg = JointState(name=[self.joint_name], position=[float(position)])
        msg.header.stamp = stamp or self.node.get_clock().now().to_msg()
        self.command_pub.publish(msg)

    def states_since(self, t):
        with self.lock:
            return self.states[bisect.bisect_left(self.states, t, key=lambda s: s[0]):]

    def joints_since(self, t):
        with self.lock:
            return self.joints[bisect.bisect_left(self.joints, t, key=lambda s: s[0]):]

    def clear(self):
        with self.lock:
            self.states.clear()
            self.joints.clear()
            self.heater_seen.clear()

    def call(self, srv_type, name, request, timeout=5.0):
        """Call a service; its response, or None if none came within ``timeout`` s."""
        key = (srv_type, name)
        with self.lock:
            client = self._clients.get(key)
            if client is None:
                client = self._clients[key] = self.node.create_client(srv_type, name)
        if not wait_until(client.service_is_ready, timeout, 0.005):
            return None
        future = client.call_async(request)
        if not wait_until(future.done, timeout, 0.0005):
            client.remove_pending_request(future)
            return None
        return future.result()

    def foreign_nodes(self):
        """Nodes on the graph that are not the stack's or this bench's: another run sharing
        the ROS domain (its heater commands would reach this run's servo)."""
        ours = {'fault_bench', 'simulator', 'controller', 'hardware_interface', 'bag_recorder',
                'bag_player', '_ros2cli_daemon_0'}
        return sorted({f'{ns.rstrip("/")}/{name}' for name, ns in
                       self.node.get_node_names_and_namespaces()
                       if name not in ours or ns != '/'})

    def close(self):
        self.duty = self.reference = None
        rclpy.shutdown(context=self.context)
        self._thread.join(2.0)
        try:
            self.node.destroy_node()
        except Exception:          # noqa: B902 - best effort at exit
            pass


def start_node(name, params=(), config=True, cwd=None):
    """Start an installed node as a process with its shipped YAML and ``-p`` ``params``."""
    argv = [conftest.executable(name), '--ros-args']
    if config:
        argv += ['--params-file', TOP / f'config/{name}.yaml']
    for p in params:
        argv += ['-p', p]
    if cwd is None:
        return conftest.Process(argv)
    old = os.getcwd()
    os.chdir(cwd)
    try:
        return conftest.Process(argv)
    finally:
        os.chdir(old)


def alive(*processes):
    return all(p is not None and p.popen.poll() is None for p in processes)


def stop_all(*processes):
    for p in processes:
        if p is not None:
            if p.popen.poll() is None:
                try:
                    os.kill(p.popen.pid, signal.SIGCONT)
                except ProcessLookupError:
                    pass
            p.stop(timeout=5.0)


def code_of(volts):
    """The sawtooth count of a published supply voltage (V)."""
    return int(round(volts * 1000.0 * ADC_FULL_SCALE / SUPPLY_FULL_SCALE_MV)) - CODE_BASE




class ClockedEmulator(ObservedEmulator):
    """`ObservedEmulator` with its clock in FEEDBACK's supply_counts, and a log of SET_DUTY.

    ``duty_log``: (host time, seq, duty counts of the frame, duty output after it) for each
    SET_DUTY frame the MCU handled.
    """

    def __init__(self, *args, clock_code=True, **kwargs):
        self.clock_code = clock_code
        self.duty_log = []
        self._sent_at = {}        # clock count -> host times it was sent at
        super().__init__(*args, **kwargs)

    def _send(self, frame_type, **values):
        if frame_type is Feedback and self.clock_code:
            code = (values['mcu_time_us'] // 1000 // CODE_MS) % CODE_SPAN
            values['supply_counts'] = CODE_BASE + code
            self._sent_at.setdefault(code, []).append(self.clock())
        super()._send(frame_type, **values)

    def age(self, msg, published):
        """s from the sampling of a published servo/state to ``published``; None: unknown."""
        times = self._sent_at.get(code_of(msg.supply_voltage) % CODE_SPAN, ())
        # A few ms of slack: the stamp's wall clock and this process's monotonic one are read
        # at slightly different moments, and a fresh sample must not pass for one a period old.
        i = bisect.bisect_right(times, published + CLOCK_SLACK)
        return None if i == 0 else max(0.0, published - times[i - 1])

    def _handle(self, frame):
        super()._handle(frame)
        if isinstance(frame, SetDuty):
            self.duty_log.append((self.clock(), frame.seq, frame.duty_counts,
                                  self.safety.output() if self.powered else 0))


class HardwareRig:
    """The emulator <-> `SerialProxy` <-> hardware_interface (a process, autostart).

    ``controller``: also run the real controller (then the bench streams joint_command, not
    heater commands).
    """

    def __init__(self, observer, seed=1, clock_code=True, controller=False, params=()):
        self.observer = observer
        self.tmp = pathlib.Path(tempfile.mkdtemp(prefix='bsv_faults_'))
        self.mcu_link = str(self.tmp / 'ttyMCU')
        self.host_link = str(self.tmp / 'ttyHOST')
        self.emulator = ClockedEmulator(link_path=self.mcu_link, seed=seed,
                                        clock_code=clock_code)
        self.emulator.start()
        self.proxy = SerialProxy(self.mcu_link, link_path=self.host_link, seed=seed)
        self.proxy.start()
        self.stale_details = []   # of the last stale_published call
        self.params = [f'port:={self.host_link}', 'autostart:=true', *params]
        self.hi = start_node('hardware_interface', self.params)
        self.controller = start_node('controller') if controller else None

    def restart_hi(self):
        stop_all(self.hi)
        self.hi = start_node('hardware_interface', self.params)

    def restart_controller(self):
        stop_all(self.controller)
        self.controller = start_node('controller')

    def processes(self):
        return [p for p in (self.hi, self.controller) if p is not None]

    def alive(self):
        return alive(*self.processes())

    def heat(self, timeout=15.0):
        """Drive the heater (`HEAT_DUTY`, or +0.3 rad with the controller); True once on."""
        if self.controller is not None:
            self.observer.reference = 0.3
        else:
            self.observer.duty = HEAT_DUTY
        return wait_until(self.emulator.heater_on, timeout)

    def steady(self, seconds=0.5, timeout=10.0):
        """Wait until the MCU's heater has been on for ``seconds`` without a break; whether
        it was within ``timeout`` (on a loaded machine the link can flap before any fault)."""
        def held():
            if not self.emulator.heater_on():
                return False
            last = self.emulator.heater_log[-1][0] if self.emulator.heater_log else 0.0
            return time.monotonic() - last >= seconds
        return wait_until(held, timeout, 0.01)

    def off_after(self, t, until):
        """s from ``t`` until the MCU's heater went off for good before ``until`` (inf: never).

        0 if it was off already at ``t``.
        """
        log = list(self.emulator.heater_log)
        before = [d for when, d in log if when <= t]
        state_on = bool(before and before[-1] > 0)
        off_at = None if state_on else t
        for when, duty in log:
            if t < when <= until:
                if duty > 0:
                    off_at = None
                elif off_at is None:
                    off_at = when
        return math.inf if off_at is None else off_at - t

    def on_after(self, t, timeout):
        """Wait up to ``timeout`` s for the heater to be on after ``t``; s from ``t`` or None."""
        wait_until(lambda: self.emulator.first_change_after(t, on=True) is not None
                   or (self.emulator.heater_on() and self._on_since(t)), timeout)
        when = self.emulator.first_change_after(t, on=True)
        if when is None and self.emulator.heater_on() and self._on_since(t):
            return 0.0
        return None if when is None else when - t

    def _on_since(self, t):
        log = [d for when, d in list(self.emulator.heater_log) if when <= t]
        return bool(log and log[-1] > 0)

    def stale_published(self, since):
        """(count, largest age s) of servo/state samples after ``since`` older than the bound."""
        aged = [(self.emulator.age(m, published), published, m)
                for t, m, published in self.observer.states_since(since)
                if not m.fault_flags & FAULT_LINK_LOST]
        aged = [a for a in aged if a[0] is not None]
        stale = [a for a in aged if a[0] > STALE_BOUND]
        self.stale_details = [
            f'stale: stamped {published - since:.3f} s after the fault, {age:.3f} s after '
            f'its sampling; duty {m.duty_applied:g}, flags {m.fault_flags}, pot '
            f'{m.potentiometer_counts}' for age, published, m in stale[:5]]
        return len(stale), max((a[0] for a in aged), default=0.0)

    def stamps_backwards(self, since):
        n = 0
        for samples in (self.observer.states_since(since), self.observer.joints_since(since)):
            last = None
            for s in samples:
                stamp = s[1].header.stamp.sec * 10**9 + s[1].header.stamp.nanosec
                if last is not None and stamp < last:
                    n += 1
                last = stamp
        return n

    def close(self):
        self.observer.duty = self.observer.reference = None
        stop_all(*self.processes())
        self.proxy.stop()
        self.emulator.stop()
