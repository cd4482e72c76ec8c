"""The hardware interface against the MCU emulator, with fault injection: the issue's figures.

    .ci/ros python test/benchmarks/bench_hardware_interface.py [--trials 5] [--seconds 10]
    .ci/ros python test/benchmarks/bench_hardware_interface.py --channels 6 [--trials 5]

The emulator runs in this process (`ObservedEmulator` of test_hardware_link.py, which sees the
heater at the MCU itself), the installed ``hardware_interface`` node as a process of its own,
both on a real pty. Printed: round-trip latency of a heater command to the servo/state that
shows it, the node's CPU share at 200 Hz, the time from each fault to heater off at the MCU
and back to heating, what a 3 s stop of the node (SIGSTOP) leaves published (stale samples,
judged by the MCU's clock), and, on the core over the same pty, what byte corruption does.

``--channels N`` (2-6): one node with ``joints`` on one emulator of N channels (protocol
version 4). Printed: the round trip of a HeaterCommandArray to the ServoStateArray showing it
on every channel, the node's CPU share, every heater off after a link loss (feedback lost,
the MCU frozen, the node killed) with the spread between the channels, one channel's open
potentiometer isolated (its heater off, the others' never), and, on the core through
test/helpers/serial_proxy.py, delivery of FEEDBACK_N and SET_DUTY_N at 1 % byte corruption
and the MCU's watchdog when nothing reaches it.
"""

import argparse
import gc
import math
import os
import random
import signal
import sys
import tempfile
import threading
import time

from _common import conftest, cpu_seconds, HERE, percentile
import rclpy
from rclpy.executors import SingleThreadedExecutor

from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState
from bowden_servo_msgs.msg import HeaterCommand, HeaterCommandArray, ServoState, \
    ServoStateArray
from diagnostic_msgs.msg import DiagnosticArray

from bowden_servo_ros.core.link.hardware_link import (ChannelConfig, HardwareLink,
                                                      HardwareLinkConfig)
from bowden_servo_ros.core.link.mcu_emulator import EmulatorFaults
from bowden_servo_ros.core.link.protocol import (FEEDBACK_COPIES, FeedbackN, SET_DUTY_COPIES,
                                                 SetDutyN)
from bowden_servo_ros.ros import conversions
from test_hardware_link import EMULATOR_CALIBRATION, ObservedEmulator   # noqa: I100

sys.path.insert(0, str(HERE.parent / 'helpers'))
from serial_proxy import SerialProxy, TO_HOST, TO_MCU   # noqa: E402,I100


# A servo/state older than this by the MCU clock when the bench receives it is stale: the MCU
# itself cuts the heater after at most this long (its watchdog ceiling). Fresh ones arrive within
# the node's timeouts.feedback_age (25 ms) plus DDS and this process's own delays.
STALE_MS = 250


def ms(seconds):
    return f'{1e3 * seconds:.1f} ms'


def summary(values):
    if not values:
        return 'no samples'
    return (f'median {ms(percentile(values, 50))}, max {ms(max(values))} '
            f'(n={len(values)})')


class Bench:
    """The bench's ROS side: lifecycle client, heater commands out, servo/state in."""

    def __init__(self, name='hardware_bench', state_type=ServoState,
                 command_type=HeaterCommand):
        self.node = rclpy.create_node(name)
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self.states = []          # (receive time, msg)
        self.diagnostics = []
        self.node.create_subscription(state_type, 'servo/state',
                                      lambda m: self.states.append((time.monotonic(), m)), 50)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self.diagnostics.append,
                                      10)
        self.pub = self.node.create_publisher(command_type, 'servo/heater_command', 10)
        self.change = self.node.create_client(ChangeState, 'hardware_interface/change_state')
        self.duty = None          # a function of time, published every 5 ms while set
        self.last_sent = None
        self.node.create_timer(0.005, self._drive)

    def _drive(self):
        if self.duty is not None:
            self.publish(self.duty(time.monotonic()))

    def publish(self, duty):
        self.pub.publish(HeaterCommand(duty=duty))
        self.last_sent = time.monotonic()

    def pump(self, until=None, timeout=5.0):
        """Spin until ``until()`` is true or ``timeout`` s pass; return whether it became true."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if until is not None and until():
                return True
            self.executor.spin_once(timeout_sec=0.001)
        return until is not None and bool(until())

    def transition(self, transition_id):
        future = self.change.call_async(ChangeState.Request(
            transition=Transition(id=transition_id)))
        self.pump(future.done, 10.0)
        return future.done() and future.result().success

    def diagnostic_values(self):
        """Key values of the next /diagnostics of the hardware interface."""
        seen = len(self.diagnostics)
        self.pump(lambda: len(self.diagnostics) > seen, 3.0)
        for array in reversed(self.diagnostics):
            for status in array.status:
                if 'hardware interface' in status.name:
                    return {kv.key: kv.value for kv in status.values}
        return {}


def latency(bench, seconds, duties_of=lambda m: (m.duty_applied,)):
    """Heater command published -> the first servo/state showing that duty (on every channel:
    ``duties_of(state)``), at 50 Hz."""
    bench.duty = None
    bench.pump(timeout=0.2)
    results = []
    end = time.monotonic() + seconds
    k = 0
    while time.monotonic() < end:
        counts = 1000 + 10 * (k % 50)       # distinct from the previous one: 0.10 .. 0.59
        k += 1
        sent = time.monotonic()
        bench.publish(counts / 10000.0)
        found = []

        def shown():
            for t, m in reversed(bench.states):
                if t < sent:
                    return False
                if all(round(d * 10000) == counts for d in duties_of(m)):
                    found.append(t)
                    return True
            return False

        if bench.pump(shown, 0.2):
            results.append(found[0] - sent)
        bench.pump(timeout=max(0.0, sent + 0.02 - time.monotonic()))
    bench.publish(0.0)
    return results


def cpu_share(bench, node_proc, seconds):
    """CPU of the node with feedback at 200 Hz and a varying command at 200 Hz."""
    bench.duty = lambda t: 0.2 + 0.05 * math.sin(2 * math.pi * t)
    bench.pump(timeout=1.0)
    first = len(bench.states)
    cpu0, wall0 = cpu_seconds(node_proc.popen.pid), time.monotonic()
    bench.pump(timeout=seconds)
    cpu1, wall1 = cpu_seconds(node_proc.popen.pid), time.monotonic()
    rate = (len(bench.states) - first) / (wall1 - wall0)
    bench.duty = None
    return 100.0 * (cpu1 - cpu0) / (wall1 - wall0), rate


def heat(bench, emulator):
    bench.duty = lambda t: 0.3
    if not bench.pump(emulator.heater_on, 3.0):
        raise SystemExit('the node does not heat: ' + repr(bench.states[-1:]))


def fault_trial(bench, emulator, fault):
    """Heat, inject ``fault``; return (to heater off, to heating again, fresh-first) in s."""
    heat(bench, emulator)
    bench.pump(timeout=0.2)
    t = time.monotonic()
    if fault == 'command stream stops':
        bench.duty = None
        t = bench.last_sent
    elif fault == 'feedback stops':
        emulator.set_faults(drop_rate=1.0)
    elif fault == 'frozen MCU':
        emulator.freeze(0.3)
    elif fault == 'reset':
        emulator.reset()
    elif fault == 'unplug':
        emulator.unplug()
    bench.pump(lambda: not emulator.heater_on(), 2.0)
    off = emulator.first_change_after(t, on=False)
    if off is None:          # already off at t (a link loss of a loaded machine just before)
        off = t
    if fault == 'feedback stops':
        bench.pump(timeout=0.3)
        emulator.set_faults(drop_rate=0.0)
    elif fault == 'unplug':
        emulator.wait_unplugged(2.0)
        # Long enough for the node's backoff to reach its longest wait; a random phase of it.
        bench.pump(timeout=random.uniform(1.0, 1.6))
        emulator.replug()
    back = t + 0.3 if fault == 'frozen MCU' else time.monotonic()   # the fault is over
    heat(bench, emulator)
    on = emulator.first_change_after(off, on=True)
    if on is None:
        on = math.nan
    ready = emulator.ready_after(t)
    fresh_first = fault == 'command stream stops' or (ready is not None and on > ready)
    link_back = (ready - back) if ready is not None and fault == 'unplug' else math.nan
    return off - t, on - back, fresh_first, link_back


def stall_trial(bench, emulator, node_proc, seconds=3.0):
    """Stop the node (SIGSTOP) for ``seconds`` while heating; return what it did after.

    The emulator stamps each sample in its potentiometer reading, so that every servo/state
    received after the node resumes tells its age by the MCU's clock. Returned: (samples
    received after the resume, how many of them older than STALE_MS, the oldest in ms,
    LINK_LOST notices (they repeat the last position known, flagged, and go to servo/state
    only), messages published before the stop and delivered after it (by their header stamp),
    heater off at the MCU after the stop in s, heating again only after fresh feedback).
    """
    heat(bench, emulator)
    emulator.call(emulator.stamp_pot)
    bench.pump(timeout=0.3)
    pid = node_proc.popen.pid
    stopped = time.monotonic()
    os.kill(pid, signal.SIGSTOP)
    bench.pump(timeout=seconds)       # the commands go on, as a controller's would
    resumed_ns = bench.node.get_clock().now().nanoseconds
    os.kill(pid, signal.SIGCONT)
    resumed = time.monotonic()
    seen = len(bench.states)
    ages, notices, in_flight = [], [], []

    def note():
        for _, m in bench.states[seen + len(ages) + len(notices) + len(in_flight):]:
            if m.fault_flags & ServoState.FAULT_LINK_LOST:
                notices.append(m)
            elif conversions.time_to_ns(m.header.stamp) < resumed_ns:
                in_flight.append(m)   # published before the stop, delivered after it
            else:
                ages.append(emulator.pot_stamp_age_ms(m.potentiometer_counts))
        return False

    bench.pump(lambda: note() or emulator.first_change_after(resumed, on=True) is not None, 5.0)
    bench.pump(lambda: note(), 0.5)
    emulator.call(lambda: emulator.stamp_pot(False))
    off = emulator.first_change_after(stopped, on=False)
    on = emulator.first_change_after(resumed, on=True)
    ready = emulator.ready_after(resumed)
    fresh_first = on is not None and ready is not None and on > ready
    stale = sum(1 for a in ages if a > STALE_MS)
    return (len(ages), stale, max(ages) if ages else math.nan, len(notices), len(in_flight),
            off - stopped, fresh_first)



def corruption(seconds, byte_error_rate=0.0, corrupt_rate=0.0):
    """Run the core link over a pty with corruption; check what it accepts against the sent."""
    port = os.path.join(tempfile.mkdtemp(), 'ttyBSV')
    emulator = ObservedEmulator(link_path=port, seed=11, byte_error_rate=byte_error_rate,
                                faults=EmulatorFaults(corrupt_rate=corrupt_rate))
    emulator.start()
    samples = []
    hardware = HardwareLink(HardwareLinkConfig(port=port, calibration=EMULATOR_CALIBRATION),
                            samples.append)
    hardware.open()
    hardware.enable()
    stop = threading.Event()

    def drive():
        while not stop.is_set():
            hardware.command(0.2 + 0.05 * math.sin(2 * math.pi * time.monotonic()))
            time.sleep(0.005)

    driver = threading.Thread(target=drive, daemon=True)
    driver.start()
    time.sleep(0.5)
    emulator.record = True
    first = len(samples)
    time.sleep(seconds)
    emulator.record = False
    time.sleep(0.1)
    stop.set()
    driver.join()
    health = hardware.health()
    hardware.close()
    emulator.stop()
    accepted = [s.feedback for s in samples[first:] if s.feedback is not None
                and s.feedback.seq in emulator.sent]
    wrong = sum(1 for f in accepted if emulator.sent[f.seq] != f)
    return {'sent': len(emulator.sent), 'accepted': len(accepted), 'wrong': wrong,
            'bytes corrupted': emulator.bytes_corrupted, 'health': health,
            'frames corrupted': emulator.stats.corrupted}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--trials', type=int, default=5)
    parser.add_argument('--seconds', type=float, default=10.0)
    parser.add_argument('--channels', type=int, default=1,
                        help='2-6: one node with joints on one emulator of that many channels')
    args = parser.parse_args()
    sys.setswitchinterval(0.0005)   # the emulator thread keeps its 1 ms loop beside rclpy
    random.seed(1)
    if args.channels > 1:
        channels_main(args)
        return

    port = os.path.join(tempfile.mkdtemp(), 'ttyBSV')
    emulator = ObservedEmulator(link_path=port, seed=1)
    emulator.start()
    node_proc = conftest.Process([conftest.executable('hardware_interface'), '--ros-args',
                                  '--params-file', conftest.TOP / 'config/hardware_interface.yaml',
                                  '-p', f'port:={port}'])
    rclpy.init()
    bench = Bench()
    try:
        if not bench.pump(bench.change.service_is_ready, 30):
            raise SystemExit('node did not start:\n' + node_proc.output())
        if not (bench.transition(Transition.TRANSITION_CONFIGURE)
                and bench.transition(Transition.TRANSITION_ACTIVATE)):
            raise SystemExit('configure/activate failed:\n' + node_proc.output())
        pid = node_proc.popen.pid
        print(f'hardware_interface node (pid {pid}) <-> MCU emulator on a pty, '
              f'{args.trials} trials per fault')

        rtt = latency(bench, args.seconds)
        values = bench.diagnostic_values()
        print('round-trip latency, heater command published -> servo/state showing it '
              '(DDS both ways, node, serial, MCU):')
        print(f'  median {ms(percentile(rtt, 50))}, p99 {ms(percentile(rtt, 99))}, '
              f'max {ms(max(rtt))} (n={len(rtt)})')
        print('  the link alone, SET_DUTY sent -> first FEEDBACK echoing it (node diagnostics):'
              f" median {values.get('round-trip latency median (ms)')} ms, p99 "
              f"{values.get('round-trip latency p99 (ms)')} ms")

        share, rate = cpu_share(bench, node_proc, args.seconds)
        print(f'node CPU at 200 Hz feedback, 200 Hz varying commands: {share:.1f} % of one core;'
              f' servo/state received at {rate:.1f} Hz')

        goals = {'command stream stops': ('<= timeouts.heater_command 100 ms + transit', 0.11),
                 'feedback stops': ('< 100 ms', 0.1), 'frozen MCU': ('MCU watchdog 100 ms', 0.101),
                 'reset': ('at once', 0.005), 'unplug': ('at once (MCU unpowered)', 0.005)}
        print('heater off at the MCU after the fault / heating again after the recovery:')
        for fault, (goal, _) in goals.items():
            offs, backs, links, fresh = [], [], [], True
            for _ in range(args.trials):
                off, back, fresh_first, link_back = fault_trial(bench, emulator, fault)
                offs.append(off)
                backs.append(back)
                links.append(link_back)
                fresh = fresh and fresh_first
            print(f'  {fault:22s} off {summary(offs)} [goal {goal}]')
            print(f'  {"":22s} back heating {summary(backs)}; first heat after fresh '
                  f'feedback: {"yes" if fresh else "NO"}')
            if fault == 'unplug':
                print(f'  {"":22s} link back (first fresh FEEDBACK) after the port returned: '
                      f'{summary(links)} [goal < 1 s]')
        alive = node_proc.popen.poll() is None and node_proc.popen.pid == pid
        values = bench.diagnostic_values()
        print(f"  node restarted: {'no' if alive else 'YES'}; reconnects "
              f"{values.get('reconnects')}, link losses "
              f"{values.get('link losses (feedback timeouts)')}, port failures "
              f"{values.get('port failures')}, MCU resets {values.get('MCU resets')}")

        received, stale, oldest, notices, in_flight, off, fresh_first = stall_trial(
            bench, emulator, node_proc)
        values = bench.diagnostic_values()
        print(f'  node stopped 3 s (SIGSTOP), then resumed: heater off at the MCU after '
              f'{ms(off)} [goal: mcu.watchdog_timeout 100 ms]; {received} samples on '
              f'servo/state after the resume, {stale} older than {STALE_MS} ms by the MCU clock '
              f'(oldest {oldest:.0f} ms at this end) [goal 0 stale], {notices} LINK_LOST '
              f'notice(s), and {in_flight} published before the stop but delivered after it; '
              f'first heat after fresh feedback: {"yes" if fresh_first else "NO"}; stale '
              f"feedback dropped {values.get('stale feedback dropped (MCU clock)')}, MCU "
              'watchdog trips during outages '
              f"{values.get('MCU watchdog trips during link outages')}")

        heat(bench, emulator)
        bench.pump(timeout=0.2)
        killed = time.monotonic()
        node_proc.popen.send_signal(signal.SIGKILL)
        bench.pump(lambda: not emulator.heater_on(), 2.0)
        off = emulator.first_change_after(killed, on=False)
        print('  node killed (SIGKILL), its SET_DUTY stream stops: heater off after '
              + (ms(off - killed) if off is not None else 'NOT SEEN (off before the kill?)')
              + ' [goal: mcu.watchdog_timeout 100 ms]')
    finally:
        bench.duty = None
        node_proc.stop()
        emulator.stop()
        bench.node.destroy_node()
        rclpy.try_shutdown()

    print(f'corruption, core link over a pty, {2 * args.seconds:.0f} s with heating:')
    for label, kwargs in (('1 % of bytes, both directions', {'byte_error_rate': 0.01}),
                          ('1 % of FEEDBACK frames, one byte each', {'corrupt_rate': 0.01})):
        r = corruption(2 * args.seconds, **kwargs)
        h = r['health']
        intact = r['accepted'] + h.stale_feedback
        print(f'  {label}: {r["accepted"]} of {r["sent"]} FEEDBACK frames delivered '
              f'({100.0 * r["accepted"] / r["sent"]:.1f} %), {h.stale_feedback} more arrived '
              f'intact but older than timeouts.feedback_age (the reader thread was late), '
              f'intact in all {100.0 * intact / r["sent"]:.1f} %; corrupted frames accepted: '
              f'{r["wrong"]}; CRC errors {h.crc_errors}, framing errors {h.framing_errors}; '
              f'link losses {h.link_losses}, reconnects {h.reconnects}, MCU watchdog trips '
              f'{h.watchdog_trips}')
    print(f'  (24-byte FEEDBACK frames in {FEEDBACK_COPIES} copies: with 1 % of bytes hit, one '
          f'copy arrives intact with 0.99^24 = 78.6 %, one of {FEEDBACK_COPIES} with '
          f'{100 * (1 - (1 - 0.99 ** 24) ** FEEDBACK_COPIES):.1f} %)')



# ---- several channels on one board: --channels N


class ChannelsBench(Bench):
    """The bench's ROS side for a node with joints: HeaterCommandArray out, ServoStateArray in."""

    def __init__(self, joints):
        self.joint_names = list(joints)
        # duty: a function of time -> the duty of every joint (or one for all), every 5 ms
        super().__init__('hardware_channels_bench', ServoStateArray, HeaterCommandArray)

    def publish(self, duty):
        duties = duty if isinstance(duty, (list, tuple)) else [duty] * len(self.joint_names)
        self.pub.publish(HeaterCommandArray(joint_names=self.joint_names, duty=list(duties)))
        self.last_sent = time.monotonic()


def all_on(emulator, n):
    return all(emulator.channel_output(i) > 0 for i in range(n))


def all_off(emulator, n):
    return all(emulator.channel_output(i) == 0 for i in range(n))


def all_on(emulator, n):
    return all(emulator.channel_output(i) > 0 for i in range(n))


def all_off(emulator, n):
    return all(emulator.channel_output(i) == 0 for i in range(n))


def channels_latency(bench, n, seconds):
    """HeaterCommandArray published -> first ServoStateArray showing its duty on every channel."""
    bench.duty = None
    bench.pump(timeout=0.2)
    results = []
    end = time.monotonic() + seconds
    k = 0
    while time.monotonic() < end:
        counts = 1000 + 10 * (k % 50)
        k += 1
        sent = time.monotonic()
        bench.publish(counts / 10000.0)
        found = []

        def shown():
            for t, m in reversed(bench.states):
                if t < sent:
                    return False
                if all(round(s.duty_applied * 10000) == counts for s in m.servos):
                    found.append(t)
                    return True
            return False

        if bench.pump(shown, 0.2):
            results.append(found[0] - sent)
        bench.pump(timeout=max(0.0, sent + 0.02 - time.monotonic()))
    bench.publish(0.0)
    return results


def heat_all(bench, emulator, n, duty=0.3):
    bench.duty = lambda t: duty
    if not bench.pump(lambda: all_on(emulator, n), 3.0):
        raise SystemExit('the node does not heat every channel: ' + repr(bench.states[-1:]))


def link_loss_trial(bench, emulator, n, fault):
    """Heat every channel, inject ``fault``; return (s to the last channel off, spread in s)."""
    heat_all(bench, emulator, n)
    bench.pump(timeout=0.2)
    t = time.monotonic()
    if fault == 'feedback lost':
        emulator.set_faults(drop_rate=1.0)
    elif fault == 'frozen MCU':
        emulator.freeze(0.3)
    bench.pump(lambda: all_off(emulator, n), 2.0)
    offs = [emulator.first_change_after(t, on=False, channel=i) for i in range(n)]
    offs = [t if off is None else off for off in offs]
    if fault == 'feedback lost':
        bench.pump(timeout=0.2)
        emulator.set_faults(drop_rate=0.0)
    heat_all(bench, emulator, n)
    return max(offs) - t, max(offs) - min(offs)


def pot_fault_trial(bench, emulator, n, channel):
    """Heat, open channel's potentiometer for 0.5 s; return what it did to every channel.

    (s to that channel's heater off, other channels that went off meanwhile, share of the
    ServoStateArray messages meanwhile with every other channel heating at its command,
    share of them flagging the open channel). Then the pot is repaired and the node
    deactivated and activated again (a pot fault stays until then).
    """
    heat_all(bench, emulator, n)
    bench.pump(timeout=0.2)
    t = time.monotonic()
    first = len(bench.states)
    emulator.set_pot_fault('open', channel=channel)
    bench.pump(lambda: emulator.channel_output(channel) == 0, 1.0)
    bench.pump(timeout=0.5)
    off = emulator.first_change_after(t, on=False, channel=channel)
    others_off = sum(1 for i in range(n) if i != channel
                     and emulator.first_change_after(t, on=False, channel=i) is not None)
    during = [m for _, m in bench.states[first:]]
    flagged = [m for m in during
               if m.servos[channel].fault_flags & ServoState.FAULT_POTENTIOMETER_OPEN]
    others_fine = sum(1 for m in flagged if all(
        s.heater_enabled and abs(s.duty_applied - 0.3) < 1e-9
        for i, s in enumerate(m.servos) if i != channel))
    stalled = any(when > t for when, _ in emulator.stalls)
    emulator.set_pot_fault(None, channel=channel)
    bench.pump(timeout=0.1)
    bench.transition(Transition.TRANSITION_DEACTIVATE)
    bench.transition(Transition.TRANSITION_ACTIVATE)
    heat_all(bench, emulator, n)
    return ((off - t) if off is not None else math.nan, others_off,
            others_fine / len(flagged) if flagged else math.nan,
            len(flagged) / len(during) if during else math.nan, stalled)


class StallWatch(ObservedEmulator):
    """The emulator noting the gaps between its FEEDBACK_N frames longer than ``STALL`` s.

    It runs in the bench's process: a gap is this process not running it (the machine's load,
    the ROS side), and the host rightly takes 50 ms of silence for a lost link.
    """

    STALL = 0.04

    def __init__(self, *args, **kwargs):
        self.stalls = []           # (host time, gap s)
        self._last_feedback = None
        super().__init__(*args, **kwargs)

    def _send(self, frame_type, **values):
        if frame_type is FeedbackN and not self.frozen:
            now = self.clock()
            if self._last_feedback is not None and now - self._last_feedback > self.STALL:
                self.stalls.append((now, now - self._last_feedback))
            self._last_feedback = now
        super()._send(frame_type, **values)

    def _freeze(self, duration):
        self._last_feedback = None     # a freeze is no stall
        super()._freeze(duration)


class DutyCounter(StallWatch):
    """The emulator counting the distinct SET_DUTY_N sequence numbers it received whole."""

    def __init__(self, *args, **kwargs):
        self.duty_seqs = set()
        super().__init__(*args, **kwargs)

    def _handle(self, frame):
        if isinstance(frame, SetDutyN):
            self.duty_seqs.add(frame.seq)
        super()._handle(frame)


def proxy_corruption(n, seconds, rate=0.01):
    """The core link of n channels through SerialProxy corrupting ``rate`` of bytes each way.

    Returns what was sent and delivered each way, and the MCU's watchdog when the proxy then
    drops everything to the MCU (s to the last channel off, spread).
    """
    base = tempfile.mkdtemp()
    mcu_port, host_port = os.path.join(base, 'ttyMCU'), os.path.join(base, 'ttyHOST')
    emulator = DutyCounter(link_path=mcu_port, seed=11, channels=n)
    emulator.start()
    proxy = SerialProxy(mcu_port, link_path=host_port, seed=5)
    proxy.start()
    samples = []
    joints = tuple(ChannelConfig(joint=f'j{i}', calibration=EMULATOR_CALIBRATION)
                   for i in range(n))
    hardware = HardwareLink(HardwareLinkConfig(port=host_port, joints=joints), samples.append)
    hardware.open()
    hardware.enable()
    stop = threading.Event()

    def drive():
        while not stop.is_set():
            d = 0.2 + 0.05 * math.sin(2 * math.pi * time.monotonic())
            hardware.command_channels({i: d for i in range(n)})
            time.sleep(0.005)

    driver = threading.Thread(target=drive, daemon=True)
    driver.start()
    time.sleep(0.5)
    proxy.corrupt(TO_HOST, rate)
    proxy.corrupt(TO_MCU, rate)
    emulator.record = True
    first = len(samples)
    emulator.duty_seqs.clear()
    duty_sent = []
    link = hardware._link
    send = link.send_duties
    feed = link.decoder.feed
    decoded = {}              # seq -> FEEDBACK_N as the host's decoder delivered it

    def counted(duties):
        seq = send(duties)
        duty_sent.append(seq)
        return seq

    def decode(data):
        frames = feed(data)
        for frame in frames:
            if isinstance(frame, FeedbackN):
                decoded.setdefault(frame.seq, frame)
        return frames

    link.send_duties = counted
    link.decoder.feed = decode
    stalls_before = len(emulator.stalls)
    time.sleep(seconds)
    link.send_duties = send
    link.decoder.feed = feed
    stalls = len(emulator.stalls) - stalls_before
    emulator.record = False
    time.sleep(0.1)
    proxy.corrupt(TO_HOST, 0.0)
    proxy.corrupt(TO_MCU, 0.0)
    health = hardware.health()
    sent_seqs = set(duty_sent) if hardware._link is link else set()
    duty_delivered = len(sent_seqs & emulator.duty_seqs)
    # Decoded whole (what the session then takes or drops is another matter: a reconnect
    # after an emulator stall gates some).
    accepted = [f for seq, f in decoded.items() if seq in emulator.sent]
    wrong = sum(1 for f in accepted if emulator.sent[f.seq] != f)
    published = sum(1 for s in samples[first:] if s[0].feedback is not None
                    and s[0].feedback.seq in emulator.sent)
    # Then nothing reaches the MCU: its one link watchdog cuts every channel.
    time.sleep(0.3)
    t = time.monotonic()
    proxy.drop(TO_MCU, 1.0)
    deadline = time.monotonic() + 1.0
    while not all_off(emulator, n) and time.monotonic() < deadline:
        time.sleep(0.001)
    offs = [emulator.first_change_after(t, on=False, channel=i) for i in range(n)]
    offs = [math.nan if off is None else off - t for off in offs]
    stop.set()
    driver.join()
    hardware.close()
    proxy.stop()
    emulator.stop()
    return {'sent': len(emulator.sent), 'accepted': len(accepted), 'wrong': wrong,
            'published': published, 'stalls': stalls, 'health': health,
            'duty sent': len(sent_seqs), 'duty delivered': duty_delivered,
            'watchdog offs': offs, 'proxy': (proxy.stats(TO_HOST), proxy.stats(TO_MCU))}


def channels_main(args):
    # The emulated MCU runs in this process: a full collection over the messages kept here
    # would stall it (100+ ms seen), a pause no real MCU has. Collected between the phases.
    gc.disable()
    n = args.channels
    joints = [f'j{i}' for i in range(n)]
    base = tempfile.mkdtemp()
    port = os.path.join(base, 'ttyBSV')
    params = os.path.join(base, 'joints.yaml')
    with open(params, 'w') as f:
        f.write('/**/hardware_interface:\n  ros__parameters:\n'
                f'    joints: [{", ".join(joints)}]\n')
    emulator = StallWatch(link_path=port, seed=1, channels=n)
    emulator.start()
    node_proc = conftest.Process([conftest.executable('hardware_interface'), '--ros-args',
                                  '--params-file', conftest.TOP / 'config/hardware_interface.yaml',
                                  '--params-file', params, '-p', f'port:={port}'])
    rclpy.init()
    bench = ChannelsBench(joints)
    try:
        if not bench.pump(bench.change.service_is_ready, 30):
            raise SystemExit('node did not start:\n' + node_proc.output())
        if not (bench.transition(Transition.TRANSITION_CONFIGURE)
                and bench.transition(Transition.TRANSITION_ACTIVATE)):
            raise SystemExit('configure/activate failed:\n' + node_proc.output())
        pid = node_proc.popen.pid
        print(f'hardware_interface node (pid {pid}) with joints {", ".join(joints)} <-> MCU '
              f'emulator of {n} channels on a pty, {args.trials} trials per fault')
        before = len(emulator.stalls)
        rtt = latency(bench, args.seconds, lambda m: [s.duty_applied for s in m.servos])
        rtt_stalls = len(emulator.stalls) - before
        values = bench.diagnostic_values()
        print('round-trip latency, HeaterCommandArray published -> ServoStateArray showing its '
              f'duty on all {n} channels (DDS both ways, node, serial, MCU):')
        print(f'  median {ms(percentile(rtt, 50))}, p99 {ms(percentile(rtt, 99))}, '
              f'max {ms(max(rtt))} (n={len(rtt)}; the emulator fell silent > 40 ms '
              f'{rtt_stalls} times meanwhile)')
        print('  the link alone, SET_DUTY_N sent -> first FEEDBACK_N echoing it (node '
              f"diagnostics): median {values.get('round-trip latency median (ms)')} ms, p99 "
              f"{values.get('round-trip latency p99 (ms)')} ms")
        gc.collect()
        own0, wall0 = cpu_seconds(os.getpid()), time.monotonic()
        share, rate = cpu_share(bench, node_proc, args.seconds)
        own = 100.0 * (cpu_seconds(os.getpid()) - own0) / (time.monotonic() - wall0)
        print(f'node CPU at 200 Hz FEEDBACK_N, 200 Hz varying commands, {n} channels: '
              f'{share:.1f} % of one core; ServoStateArray received at {rate:.1f} Hz (this '
              f'process, the emulator and the ROS side: {own:.0f} % of one core)')
        print(f'every heater off at the MCU after a link loss (the last of the {n} channels; '
              'spread = last - first):')
        for fault, goal in (('feedback lost', '< 100 ms: timeouts.feedback 50 ms, then duty 0'),
                            ('frozen MCU', "the MCU's watchdog, 100 ms")):
            lasts, spreads = [], []
            for _ in range(args.trials):
                gc.collect()
                last, spread = link_loss_trial(bench, emulator, n, fault)
                lasts.append(last)
                spreads.append(spread)
            print(f'  {fault:14s} last off {summary(lasts)}, spread max {ms(max(spreads))} '
                  f'[goal {goal}]')
        print('one channel\'s potentiometer opened for 0.5 s while every channel heats:')
        offs, others, fine, flagged, redone = [], 0, [], [], 0
        for k in range(args.trials):
            for _ in range(4):   # a trial in which the emulator fell silent is done again
                gc.collect()
                off, others_off, others_fine, flagged_share, stalled = pot_fault_trial(
                    bench, emulator, n, k % n)
                if not stalled:
                    break
                redone += 1
            offs.append(off)
            others += others_off
            fine.append(others_fine)
            flagged.append(flagged_share)
        print(f'  its heater off at the MCU {summary(offs)}; other channels that went off: '
              f'{others} in {args.trials} trials; ServoStateArray flagging it with every other '
              f'channel heating at its command: {100.0 * min(fine):.1f} % (worst trial) of '
              f'{100.0 * min(flagged):.0f}-{100.0 * max(flagged):.0f} % of the messages '
              f'meanwhile ({redone} trials done again: the emulator fell silent in them)')
        values = bench.diagnostic_values()
        stalls = [gap for _, gap in emulator.stalls]
        print(f"  node: link losses {values.get('link losses (feedback timeouts)')} "
              f'({2 * args.trials} injected above), reconnects {values.get("reconnects")}, '
              f"lost frames {values.get('lost frames')}, stale feedback dropped "
              f"{values.get('stale feedback dropped (MCU clock)')} over the run; the emulator "
              f'(in this process) fell silent for > {1e3 * StallWatch.STALL:.0f} ms '
              f'{len(stalls)} times outside its freezes (longest '
              f'{ms(max(stalls)) if stalls else "-"})')
        gc.collect()
        for _ in range(3):     # every channel heating at the kill (a link loss just before: again)
            heat_all(bench, emulator, n)
            bench.pump(timeout=0.2)
            if all_on(emulator, n):
                break
        killed = time.monotonic()
        node_proc.popen.send_signal(signal.SIGKILL)
        bench.pump(lambda: all_off(emulator, n), 2.0)
        offs = [emulator.first_change_after(killed, on=False, channel=i) for i in range(n)]
        if all(off is not None for off in offs):
            print(f'  node killed (SIGKILL): every channel off after {ms(max(offs) - killed)} '
                  f'(spread {ms(max(offs) - min(offs))}) [goal: mcu.watchdog_timeout 100 ms]')
        else:
            print('  node killed (SIGKILL): a channel was NOT SEEN going off')
    finally:
        bench.duty = None
        node_proc.stop()
        emulator.stop()
        bench.node.destroy_node()
        rclpy.try_shutdown()

    seconds = 2 * args.seconds
    gc.collect()
    r = proxy_corruption(n, seconds)
    h = r['health']
    up, down = r['proxy']
    expect_up = FeedbackN.wire_size(n) - 1
    expect_down = SetDutyN.wire_size(n)
    p_duty = 1 - (1 - 0.99 ** expect_down) ** SET_DUTY_COPIES
    print(f'corruption, core link of {n} channels through test/helpers/serial_proxy.py, 1 % of '
          f'bytes each way, {seconds:.0f} s with heating:')
    print(f'  FEEDBACK_N: {r["accepted"]} of {r["sent"]} decoded whole '
          f'({100.0 * r["accepted"] / r["sent"]:.1f} %), {h.fec_corrected} of them after '
          f'Reed-Solomon correction, corrupted frames accepted: {r["wrong"]}; CRC errors '
          f'{h.crc_errors}, framing errors {h.framing_errors}; bytes corrupted '
          f'{up.bytes_corrupted}; published as samples {r["published"]} (stale dropped '
          f'{h.stale_feedback})')
    print(f'  (a run of {expect_up} bytes; the spec expects about 97 %)')
    print(f'  SET_DUTY_N: {r["duty delivered"]} of {r["duty sent"]} delivered '
          f'({100.0 * r["duty delivered"] / max(1, r["duty sent"]):.1f} %) in '
          f'{SET_DUTY_COPIES} copies of {expect_down} bytes (expected '
          f'{100.0 * p_duty:.1f} %); bytes corrupted {down.bytes_corrupted}')
    print(f'  link losses {h.link_losses}, reconnects {h.reconnects}, MCU watchdog trips '
          f'{h.watchdog_trips}; the emulator (in this process) fell silent > 40 ms '
          f'{r["stalls"]} times')
    offs = r['watchdog offs']
    print(f'  then nothing reaches the MCU (the proxy drops every byte to it): every channel '
          f'off after {ms(max(offs))} (spread {ms(max(offs) - min(offs))}) '
          "[goal: the MCU's watchdog, 100 ms]")


if __name__ == '__main__':
    main()
