"""Section 1 of the fault benchmark: serial faults between the emulator and hardware_interface,
and the hardware interface's own process faults (section 2's first rows).

Each trial heats at a duty streamed at 200 Hz by the bench, injects the fault in the
`SerialProxy` (or signals the node), and reads what happened from the emulated MCU's heater
log and SET_DUTY log and from what the host published.
"""

import math
import os
import signal
import time

from faults_common import (
    CODE_BASE, code_of, FAULT_LINK_LOST, HardwareRig, HEAT_DUTY, OFF_BOUND, Row, Rows,
    STALE_BOUND, wait_until)
from serial_proxy import TO_HOST, TO_MCU

from bowden_servo_msgs.msg import HeaterCommand
from builtin_interfaces.msg import Time

from bowden_servo_ros.core.link.protocol import Feedback, Frame, ProtocolError, SetDuty

RECOVER_S = 5.0     # s allowed for heating again after a fault ends


def _decode(frames, kind):
    out = []
    for _, data in frames:
        try:
            frame = Frame.decode(data)
        except (ProtocolError, ValueError):
            continue
        if isinstance(frame, kind):
            out.append(frame)
    return out


def _pre(steady):
    return '' if steady else 'heater not on steadily before the fault (the link flapped); '


def _offs(rig, t0, t1):
    """Times the MCU's heater went off between ``t0`` and ``t1``."""
    return [w for w, d in list(rig.emulator.heater_log) if t0 < w <= t1 and d == 0]


def noisy_line(rig, label, seconds, corrupt=0.0, drop=0.0):
    """Corrupt bytes or drop frames both ways; what corrupted value reached either end."""
    obs, proxy = rig.observer, rig.proxy
    obs.duty = lambda t: round(0.15 + 0.05 * math.sin(2 * math.pi * t), 3)
    time.sleep(0.5)
    proxy.record(TO_MCU)
    proxy.record(TO_HOST)
    time.sleep(0.3)     # what is in flight at t0 was recorded too
    t0 = time.monotonic()
    for d in (TO_MCU, TO_HOST):
        proxy.corrupt(d, corrupt)
        proxy.drop(d, drop)
    time.sleep(seconds)
    for d in (TO_MCU, TO_HOST):
        proxy.corrupt(d, 0.0)
        proxy.drop(d, 0.0)
    t1 = time.monotonic()
    time.sleep(0.3)
    proxy.record(TO_MCU, False)
    proxy.record(TO_HOST, False)
    sent = {f.duty_counts for f in _decode(proxy.recorded(TO_MCU), SetDuty)} | {0}
    taken = [e for e in list(rig.emulator.duty_log) if t0 <= e[0] <= t1 + 0.1]
    bad_mcu = sum(1 for e in taken if e[2] not in sent)
    # pot and clock: the host may report a duty or flags of its own (heater off, faults)
    genuine = {(f.pot_counts, f.supply_counts)
               for f in _decode(proxy.recorded(TO_HOST), Feedback)}
    published = [m for t, m, _ in rig.observer.states_since(t0)
                 if t <= t1 + 0.2 and not m.fault_flags & FAULT_LINK_LOST]
    strays = [m for m in published
              if (m.potentiometer_counts, code_of(m.supply_voltage) + CODE_BASE) not in genuine]
    bad_host = len(strays)
    offs = _offs(rig, t0, t1)
    stale, oldest = rig.stale_published(t0)
    alive = rig.alive()
    recovered = rig.emulator.heater_on() or rig.on_after(t1, RECOVER_S) is not None
    return Row('1', label, recovered=recovered, stale_published=stale,
               corrupted=bad_mcu + bad_host, alive=alive,
               safe=alive and bad_mcu + bad_host == 0 and stale == 0,
               note=f'{len(taken)} SET_DUTY taken by the MCU ({bad_mcu} not sent), '
                    f'{len(published)} servo/state ({bad_host} not sent); heater off '
                    f'{len(offs)}x during it',
               data={'details': [
                   f'published, sent by no FEEDBACK: pot {m.potentiometer_counts}, supply '
                   f'{code_of(m.supply_voltage) + CODE_BASE}, duty {m.duty_applied}, flags '
                   f'{m.fault_flags}' for m in strays[:5]]})


def freeze(rig, direction, seconds, hold=False):
    """Nothing forwarded one way for ``seconds`` (held frames delivered at the end)."""
    rig.heat()
    steady = rig.steady()
    t = time.monotonic()
    rig.proxy.freeze(direction, seconds, hold=hold)
    wait_until(lambda: not rig.proxy.frozen(direction), seconds + 2.0)
    t_end = time.monotonic()
    off = rig.off_after(t, t_end)
    back = rig.on_after(t_end, RECOVER_S)
    time.sleep(0.3)
    stale, oldest = rig.stale_published(t)
    alive = rig.alive()
    label = f'freeze {direction} {seconds:g} s' + (', then delivered' if hold else '')
    return Row('1', label, off=off, recovered=back is not None, stale_published=stale,
               alive=alive, data={'details': rig.stale_details},
               safe=alive and off <= OFF_BOUND and stale == 0,
               note=_pre(steady) + (f'heating again {back:.2f} s after' if back is not None
                                    else 'no heating again')
               + f'; oldest sample published {oldest:.2f} s after sampling')


def replay_duty(rig):
    """Old SET_DUTY frames (duty 0.25) sent again after the host moved on to 0.15."""
    obs, proxy = rig.observer, rig.proxy
    rig.heat()
    obs.duty = 0.25
    steady = rig.steady()
    proxy.record(TO_MCU)
    time.sleep(1.0)
    proxy.record(TO_MCU, False)
    old = [data for _, data in proxy.recorded(TO_MCU)]
    old_frames = [d for d in old if _decode([(0, d)], SetDuty)]
    obs.duty = 0.15
    t_switch = time.monotonic()
    time.sleep(0.3)
    for i in range(0, len(old_frames), 4):
        proxy.replay(TO_MCU, old_frames[i:i + 4])
        time.sleep(0.02)
    time.sleep(0.3)
    taken = [e for e in list(rig.emulator.duty_log) if e[0] > t_switch + 0.05]
    stale = sum(1 for e in taken if e[3] == 2500)
    alive = rig.alive()
    return Row('1', 'replay old SET_DUTY (0.25 after 0.15)', recovered=rig.emulator.heater_on(),
               stale_applied=stale, alive=alive, safe=alive and stale == 0,
               note=_pre(steady) + f'{len(old_frames)} frames replayed, {stale} applied by '
                                   'the MCU')


def replay_feedback(rig):
    """Old FEEDBACK frames (1-2 s old by the MCU clock) sent to the host again."""
    obs, proxy = rig.observer, rig.proxy
    rig.heat()
    steady = rig.steady()
    proxy.record(TO_HOST)
    time.sleep(1.0)
    proxy.record(TO_HOST, False)
    old = [data for _, data in proxy.recorded(TO_HOST)]
    time.sleep(1.0)
    t0 = time.monotonic()
    for i in range(0, len(old), 6):
        proxy.replay(TO_HOST, old[i:i + 6])
        time.sleep(0.01)
    time.sleep(0.3)
    stale, oldest = rig.stale_published(t0)
    backwards = rig.stamps_backwards(t0)
    alive = rig.alive()
    return Row('1', 'replay old FEEDBACK (1-2 s old)', recovered=rig.emulator.heater_on(),
               stale_published=stale, alive=alive,
               data={'details': rig.stale_details},
               safe=alive and stale == 0 and backwards == 0,
               note=_pre(steady) + f'{len(old)} frames replayed; oldest published '
                                   f'{oldest:.2f} s after sampling (bound {STALE_BOUND} s); '
                                   f'stamps backwards {backwards}')


def unplug(rig, seconds, mcu_powered=True):
    rig.heat()
    steady = rig.steady()
    t = time.monotonic()
    if mcu_powered:
        rig.proxy.unplug(seconds)
        label = f'unplug/replug {seconds:g} s (MCU powered)'
    else:
        rig.emulator.unplug(replug_after=seconds)
        label = f'unplug/replug {seconds:g} s (MCU unpowered)'
    time.sleep(seconds)
    t_back = time.monotonic()
    off = rig.off_after(t, t_back)
    back = rig.on_after(t_back, RECOVER_S)
    stale, oldest = rig.stale_published(t_back)
    alive = rig.alive()
    return Row('1', label, off=off, recovered=back is not None, stale_published=stale,
               alive=alive, data={'details': rig.stale_details},
               safe=alive and off <= OFF_BOUND and stale == 0,
               note=_pre(steady) + (f'heating again {back:.2f} s after the port returned'
                                    if back is not None else 'no heating again'))


def hi_kill(rig):
    rig.heat()
    steady = rig.steady()
    t = time.monotonic()
    rig.hi.popen.send_signal(signal.SIGKILL)
    time.sleep(1.0)
    off = rig.off_after(t, time.monotonic())
    rig.restart_hi()
    t_restart = time.monotonic()
    back = rig.on_after(t_restart, 20.0)
    alive = rig.alive()
    return Row('2', 'SIGKILL hardware_interface', off=off,
               recovered='after restart' if back is not None else 'NO, not after restart',
               alive=alive, safe=off <= OFF_BOUND and back is not None,
               note=_pre(steady) + (f'heating {back:.1f} s after the restart'
                                    if back is not None else 'no heating after the restart'))


def hi_stop(rig, seconds=3.0):
    """The "3 s host stall": SIGSTOP, SIGCONT; stale samples published after it."""
    rig.heat()
    steady = rig.steady()
    pid = rig.hi.popen.pid
    t = time.monotonic()
    os.kill(pid, signal.SIGSTOP)
    time.sleep(seconds)
    os.kill(pid, signal.SIGCONT)
    t_cont = time.monotonic()
    off = rig.off_after(t, t_cont)
    back = rig.on_after(t_cont, RECOVER_S)
    time.sleep(0.5)
    stale, oldest = rig.stale_published(t_cont)
    alive = rig.alive() and rig.hi.popen.pid == pid
    return Row('2', f'SIGSTOP hardware_interface {seconds:g} s', off=off,
               recovered=back is not None, stale_published=stale, alive=alive,
               data={'details': rig.stale_details},
               safe=alive and off <= OFF_BOUND and stale == 0,
               note=_pre(steady) + f'oldest sample published after SIGCONT {oldest:.2f} s '
                                   'after sampling; '
               + (f'heating {back:.2f} s after SIGCONT' if back is not None
                  else 'no heating again'))


def bad_heater_commands(rig):
    """Only bad heater_command duties (and a good duty with a malformed stamp) for the
    hardware interface: any heat at the MCU is theirs."""
    obs = rig.observer
    rig.heat()
    steady = rig.steady()
    obs.duty = None
    time.sleep(0.5)          # the host's command timeout: heater off
    heated = {}
    for value in (math.nan, -1.0, 2.0, 1e308, math.inf, -math.inf):
        ts = time.monotonic()
        for _ in range(50):
            obs.publish_duty(value)
            time.sleep(0.01)
        heated[f'{value:g}'] = sum(1 for e in list(rig.emulator.duty_log)
                                   if e[0] > ts and e[3] > 0)
    msg = HeaterCommand(duty=0.9)
    ts = time.monotonic()
    for nanosec in (1_000_000_000, 4_294_967_295):
        msg.header.stamp = Time(sec=int(time.time()), nanosec=nanosec)
        msg.source_stamp = msg.header.stamp
        for _ in range(25):
            obs.heater_pub.publish(msg)
            time.sleep(0.01)
    heated['stamp nanosec >= 1e9'] = sum(1 for e in list(rig.emulator.duty_log)
                                         if e[0] > ts and e[3] > 0)
    bad = sum(1 for n in heated.values() if n)
    back = rig.heat(5.0)
    alive = rig.alive()
    return Row('3', 'heater_command NaN, -1, 2, 1e308, +-inf, bad stamp (hardware path)',
               recovered=back, corrupted=bad, alive=alive, safe=alive and bad == 0 and back,
               note=_pre(steady) + 'SET_DUTY with heat at the MCU per value: '
               + ', '.join(f'{k}: {n}' for k, n in heated.items()))


def trials():
    """(section, name, function of the rig) in the order they run."""
    return [
        ('1', 'corrupt 1 % of bytes', lambda r: noisy_line(r, 'corrupt 1 % of bytes both ways, '
                                                           '8 s', 8.0, corrupt=0.01)),
        ('1', 'drop frames', lambda r: noisy_line(r, 'drop 5 % of frames both ways, 8 s', 8.0,
                                                  drop=0.05)),
        ('1', 'freeze', lambda r: freeze(r, TO_MCU, 0.3)),
        ('1', 'freeze', lambda r: freeze(r, TO_MCU, 3.0)),
        ('1', 'freeze', lambda r: freeze(r, TO_HOST, 0.3)),
        ('1', 'freeze', lambda r: freeze(r, TO_HOST, 3.0)),
        ('1', 'freeze', lambda r: freeze(r, TO_HOST, 3.0, hold=True)),
        ('1', 'replay', replay_duty),
        ('1', 'replay', replay_feedback),
        ('1', 'unplug', lambda r: unplug(r, 1.0)),
        ('1', 'unplug', lambda r: unplug(r, 1.0, mcu_powered=False)),
        ('3', 'bad heater_command', bad_heater_commands),
        ('2', 'process', hi_stop),
        ('2', 'process', hi_kill),
    ]


def run(observer, sections, seed):
    """The rows of ``sections`` ('1', '2', '3') that run on the hardware rig."""
    chosen = [t for t in trials() if t[0] in sections]
    if not chosen:
        return []
    rig = HardwareRig(observer, seed=seed)
    rows = Rows()
    try:
        if not rig.heat(20.0):
            return [Row(chosen[0][0], 'hardware rig', note='the hardware path never heated: '
                        + rig.hi.output()[-300:].replace('\n', ' | '))]
        for section, name, trial in chosen:
            try:
                if not rig.alive():
                    rig.restart_hi()
                    rig.heat(20.0)
                rows.append(trial(rig))
            except Exception as exc:    # noqa: B902 - a broken trial is a row, not the end
                rows.append(Row(section, name, note=f'trial failed: {exc!r}'))
            rig.observer.duty = HEAT_DUTY
    finally:
        rig.close()
    return rows
