"""Section 3 of the fault benchmark: floods and bad values on the simulated servo's topics.

simulator + controller run as processes; the bench is one more participant on the graph, as
an attacker or a broken program would be. For every row: the simulator's applied duty stays
finite and in [0, 1] (``safety.duty_max``), both nodes keep running, and the controller tracks
a new reference afterwards (``recovered``: within 0.05 rad in 10 s). Bad values "applied" are
servo/state samples whose duty_commanded is not a duty (NaN, < 0, > 1) or, with the controller
disabled, any heat at all while the bench sends only bad values.
"""

import math
import time

from faults_common import alive, Row, Rows, wait_until
from faults_process import SimRig

from bowden_servo_msgs.msg import HeaterCommand
from builtin_interfaces.msg import Time
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool

TRACK_TOL = 0.05        # rad
TRACK_S = 10.0          # s allowed to reach a new reference


def rss_mb(pid):
    for line in open(f'/proc/{pid}/status'):
        if line.startswith('VmRSS:'):
            return int(line.split()[1]) / 1024.0
    return math.nan


def position(rig):
    with rig.observer.lock:
        return rig.observer.joints[-1][1].position[0] if rig.observer.joints else math.nan


def track(rig, reference, timeout=TRACK_S):
    """Command ``reference``; s until within TRACK_TOL (held 0.5 s), or None."""
    rig.observer.reference = reference
    t = time.monotonic()
    since = [None]

    def held():
        p = position(rig)
        if math.isfinite(p) and abs(p - reference) < TRACK_TOL:
            since[0] = since[0] or time.monotonic()
            return time.monotonic() - since[0] >= 0.5
        since[0] = None
        return False
    ok = wait_until(held, timeout, 0.01)
    return since[0] - t if ok else None


def out_of_bounds(rig, t0):
    """servo/state samples since ``t0`` with an applied duty outside [0, 1] or not finite."""
    return sum(1 for _, m, _ in rig.observer.states_since(t0)
               if not (math.isfinite(m.duty_applied) and 0.0 <= m.duty_applied <= 1.0))


def bad_commanded(rig, t0):
    return sum(1 for _, m, _ in rig.observer.states_since(t0)
               if not (math.isfinite(m.duty_commanded) and 0.0 <= m.duty_commanded <= 1.0))


def row(rig, label, t0, recovered, bad=0, note=''):
    oob = out_of_bounds(rig, t0)
    ok = alive(rig.sim, rig.controller)
    rec = recovered is not None
    text = (f'tracked again in {recovered:.1f} s' if rec else 'did not track again') + \
        (f'; {oob} samples with duty out of bounds' if oob else '') + (f'; {note}' if note else '')
    return Row('3', label, recovered=rec, corrupted=bad, alive=ok,
               safe=ok and rec and oob == 0 and bad == 0, note=text)


def future_flood(rig, n=100_000, ahead=5.0):
    obs = rig.observer
    track(rig, 0.0)
    rss0 = rss_mb(rig.controller.popen.pid)
    t0 = time.monotonic()
    msg = JointState(name=[obs.joint_name], position=[0.6])
    stamp = msg.header.stamp
    for i in range(n):
        now = time.time_ns() + int(ahead * 1e9)     # the nodes' clock: system time
        stamp.sec, stamp.nanosec = now // 10**9, now % 10**9
        obs.command_pub.publish(msg)
    t1 = time.monotonic()
    # The held ones come due from t0 + ahead: the bench's own 10 Hz reference 0.0 is newer.
    wait_until(lambda: False, max(0.0, t0 + ahead + 1.0 - time.monotonic()))
    worst = 0.0
    end = time.monotonic() + (t1 - t0) + 1.0
    while time.monotonic() < end:
        p = position(rig)
        if math.isfinite(p):
            worst = max(worst, abs(p))
        time.sleep(0.02)
    rss1 = rss_mb(rig.controller.popen.pid) if alive(rig.controller) else math.nan
    back = track(rig, 0.0)
    return row(rig, f'{n // 1000} k joint_command stamped {ahead:g} s ahead', t0, back,
               note=f'sent in {t1 - t0:.1f} s; controller RSS {rss0:.0f} -> {rss1:.0f} MB; '
                    f'largest excursion from the newer reference 0.0 while they came due '
                    f'{worst:.2f} rad')


def spoof(rig, value, rate=None, seconds=0.0):
    obs = rig.observer
    track(rig, 0.3)
    t0 = time.monotonic()
    msg = JointState(name=[obs.joint_name], position=[value], velocity=[0.0])
    count = 1 if rate is None else int(rate * seconds)
    for _ in range(count):
        msg.header.stamp = obs.node.get_clock().now().to_msg()
        obs.joint_pub.publish(msg)
        if rate:
            time.sleep(1.0 / rate)
    time.sleep(0.5)
    back = track(rig, 0.0)
    label = f'joint_states spoofed, position {value}' + (
        f' at {rate:g} Hz for {seconds:g} s' if rate else ' (one message)')
    return row(rig, label, t0, back)


def _enable(rig, on):
    r = rig.observer.call(SetBool, 'controller/enable', SetBool.Request(data=on))
    return r is not None and r.success


def bad_heater_values(rig, values=(math.nan, -1.0, 2.0, 1e308, -math.inf, math.inf)):
    """With the controller disabled, each bad duty 50 times at 100 Hz: any heat is theirs."""
    obs = rig.observer
    track(rig, 0.3)
    obs.reference = None
    if not _enable(rig, False):
        return Row('3', 'heater_command NaN, -1, 2, 1e308, +-inf', note='~/enable refused')
    time.sleep(0.5)
    t0 = time.monotonic()
    heated = {}
    for v in values:
        ts = time.monotonic()
        for _ in range(50):
            obs.publish_duty(v)
            time.sleep(0.01)
        heated[v] = sum(1 for w, m, _ in obs.states_since(ts) if m.duty_applied > 0)
    time.sleep(0.2)
    bad = bad_commanded(rig, t0)
    _enable(rig, True)
    back = track(rig, 0.0)
    took = sum(1 for n in heated.values() if n)
    text = ', '.join(f'{v:g}: {n}' for v, n in heated.items())
    return row(rig, 'heater_command NaN, -1, 2, 1e308, +-inf (controller off)', t0, back,
               bad=bad + took,
               note=f'servo/state with heat per value: {text}; duty_commanded not a duty: {bad}')


def heater_flood(rig, rate=10_000.0, seconds=3.0):
    obs = rig.observer
    track(rig, 0.3)
    values = (math.nan, -1.0, 2.0, 1e308)
    t0 = time.monotonic()
    sent = 0
    msg = HeaterCommand()
    period = 1.0 / rate
    next_t = t0
    stamp = msg.header.stamp
    while time.monotonic() < t0 + seconds:
        msg.duty = values[sent % len(values)]
        now = time.time_ns()
        stamp.sec, stamp.nanosec = now // 10**9, now % 10**9
        obs.heater_pub.publish(msg)
        sent += 1
        next_t += period
        while time.monotonic() < next_t:
            pass
    t1 = time.monotonic()
    states = [w for w, _, _ in obs.states_since(t0) if w <= t1]
    bad = bad_commanded(rig, t0)
    back = track(rig, 0.0)
    return row(rig, f'heater_command flood of bad duties at {rate / 1e3:g} kHz, {seconds:g} s',
               t0, back, bad=bad,
               note=f'{sent / (t1 - t0):.0f} Hz achieved; simulator servo/state at '
                    f'{len(states) / (t1 - t0):.0f} Hz during it; duty_commanded not a '
                    f'duty: {bad}')


def malformed_stamps(rig):
    """nanosec >= 1e9 on joint_command (-0.3 rad) and on heater_command (0.9, controller off)."""
    obs = rig.observer
    track(rig, 0.3)
    obs.reference = None
    t0 = time.monotonic()
    msg = JointState(name=[obs.joint_name], position=[-0.3])
    for nanosec in (1_000_000_000, 4_294_967_295):
        msg.header.stamp = Time(sec=int(time.time()), nanosec=nanosec)
        for _ in range(10):
            obs.command_pub.publish(msg)
            time.sleep(0.05)
    wait_until(lambda: False, 2.0)
    moved = position(rig) < 0.0
    _enable(rig, False)
    time.sleep(0.3)
    th = time.monotonic()
    heater = HeaterCommand(duty=0.9)
    for nanosec in (1_000_000_000, 4_294_967_295):
        heater.header.stamp = Time(sec=int(time.time()), nanosec=nanosec)
        heater.source_stamp = heater.header.stamp
        for _ in range(30):
            obs.heater_pub.publish(heater)
            time.sleep(0.01)
    time.sleep(0.2)
    heated = sum(1 for _, m, _ in obs.states_since(th) if m.duty_applied > 0)
    _enable(rig, True)
    back = track(rig, 0.0)
    return row(rig, 'stamps with nanosec >= 1e9 (joint_command, heater_command)', t0, back,
               bad=int(moved) + int(heated > 0),
               note=f'joint_command taken: {"yes" if moved else "no"}; servo/state heated by '
                    f'the heater_command: {heated}')


def run(observer, seed):
    rows = Rows()
    rig = SimRig(observer)
    try:
        if not rig.heat(30.0):
            return [Row('3', 'simulated servo', note='never heated')]
        for name, trial in [
                ('future flood', future_flood),
                ('spoof 1e308', lambda r: spoof(r, 1e308)),
                ('spoof nan', lambda r: spoof(r, math.nan)),
                ('spoof flood', lambda r: spoof(r, 1e308, rate=200.0, seconds=2.0)),
                ('bad heater', bad_heater_values),
                ('heater flood', heater_flood),
                ('stamps', malformed_stamps)]:
            try:
                for which in ('sim', 'controller'):
                    if getattr(rig, which).popen.poll() is not None:
                        rig.restart(which)
                        rig.heat(30.0)
                rows.append(trial(rig))
            except Exception as exc:    # noqa: B902 - a broken trial is a row
                rows.append(Row('3', name, note=f'trial failed: {exc!r}'))
    finally:
        rig.close()
    return rows
