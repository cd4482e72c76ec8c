"""The hardware interface against the MCU emulator, with fault injection: the issue's figures.

    .ci/ros python test/benchmarks/bench_hardware_interface.py [--trials 5] [--seconds 10]

The emulator runs in this process (`ObservedEmulator` of test_hardware_link.py, which sees the
heater at the MCU itself), the installed ``hardware_interface`` node as a process of its own,
both on a real pty. Printed: round-trip latency of a heater command to the servo/state that
shows it, the node's CPU share at 200 Hz, the time from each fault to heater off at the MCU
and back to heating, what a 3 s stop of the node (SIGSTOP) leaves published (stale samples,
judged by the MCU's clock), and, on the core over the same pty, what byte corruption does.
"""

import argparse
import math
import os
import random
import signal
import sys
import tempfile
import threading
import time

from _common import conftest, cpu_seconds, percentile
import rclpy
from rclpy.executors import SingleThreadedExecutor

from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState
from bowden_servo_msgs.msg import HeaterCommand, ServoState
from diagnostic_msgs.msg import DiagnosticArray

from bowden_servo_ros.core.link.hardware_link import HardwareLink, HardwareLinkConfig
from bowden_servo_ros.core.link.mcu_emulator import EmulatorFaults
from bowden_servo_ros.core.link.protocol import FEEDBACK_COPIES
from bowden_servo_ros.ros import conversions
from test_hardware_link import EMULATOR_CALIBRATION, ObservedEmulator   # noqa: I100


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

    def __init__(self):
        self.node = rclpy.create_node('hardware_bench')
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self.states = []          # (receive time, msg)
        self.diagnostics = []
        self.node.create_subscription(ServoState, 'servo/state',
                                      lambda m: self.states.append((time.monotonic(), m)), 50)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self.diagnostics.append,
                                      10)
        self.pub = self.node.create_publisher(HeaterCommand, 'servo/heater_command', 10)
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


def latency(bench, emulator, seconds):
    """Heater command published -> first servo/state showing that duty, at 50 Hz."""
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
                if round(m.duty_applied * 10000) == counts:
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
    args = parser.parse_args()
    sys.setswitchinterval(0.0005)   # the emulator thread keeps its 1 ms loop beside rclpy
    random.seed(1)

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

        rtt = latency(bench, emulator, args.seconds)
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


if __name__ == '__main__':
    main()
