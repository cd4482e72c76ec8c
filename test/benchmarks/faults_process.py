"""Section 2 of the fault benchmark: SIGKILL and SIGSTOP of the controller and the simulator.

The controller's rows run on both paths: the hardware path (emulator <-> proxy <->
hardware_interface <-> controller; heater off seen at the MCU) and the simulated servo
(simulator <-> controller; heater off in the simulator's servo/state duty_applied). With the
simulator stopped or killed the heater is gone with it; its rows time the controller's
heater_command to 0 instead. The bench holds the joint at +0.3 rad (joint_command at 10 Hz),
which takes heat.
"""

import math
import os
import signal
import time

from faults_common import (
    alive, HardwareRig, OFF_BOUND, Row, Rows, start_node, stop_all, wait_until)

STOP_S = 3.0
RECOVER_S = 8.0


def off_after(series, t, until):
    """s from ``t`` until ``series`` [(time, duty)] went to 0 for good before ``until``.

    0 if it was 0 at ``t`` already; inf if it never went off; nan without any sample.
    """
    window = [(w, d) for w, d in series if t < w <= until]
    before = [d for w, d in series if w <= t]
    if not window:
        return math.nan if not before else (math.inf if before[-1] > 0 else 0.0)
    last_on = max((i for i, (_, d) in enumerate(window) if d > 0), default=None)
    if last_on is None:
        return window[0][0] - t if before and before[-1] > 0 else 0.0
    if last_on == len(window) - 1:
        return math.inf
    return window[last_on + 1][0] - t


def _stamp(msg):
    """A message's header stamp (wall clock) on this process's monotonic clock, s."""
    offset = time.time() - time.monotonic()
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9 - offset


class SimRig:
    """simulator + controller processes; the bench commands +0.3 rad."""

    def __init__(self, observer):
        self.observer = observer
        self.sim = start_node('simulator')
        self.controller = start_node('controller')

    # By the messages' stamps (the simulator's and the controller's clocks, this machine's):
    # when the heater was on in the simulation, not when this loaded process heard of it.
    def applied(self, since=0.0):
        return [(_stamp(m), m.duty_applied) for t, m, _ in self.observer.states_since(since)]

    def commanded(self):
        with self.observer.lock:
            return [(_stamp(m), m.duty) for t, m in self.observer.heater_seen]

    def heating_after(self, t, timeout):
        """s from ``t`` to the first servo/state with heat, or None."""
        def found():
            return next((w for w, d in self.applied(t) if w > t and d > 0), None)
        wait_until(lambda: found() is not None, timeout, 0.01)
        w = found()
        return None if w is None else w - t

    def heat(self, timeout=20.0):
        self.observer.reference = 0.3
        return self.heating_after(time.monotonic(), timeout) is not None

    def restart(self, which):
        old = getattr(self, which)
        stop_all(old)
        setattr(self, which, start_node('simulator' if which == 'sim' else 'controller'))

    def processes(self):
        return [self.sim, self.controller]

    def close(self):
        self.observer.reference = None
        stop_all(self.sim, self.controller)


def _signal_trial(rig, which, kind, series, path):
    """SIGKILL (then restart) or SIGSTOP/SIGCONT ``which`` of ``rig``; a row."""
    rig.heat()
    time.sleep(0.5)
    proc = getattr(rig, which)
    name = {'sim': 'simulator', 'controller': 'controller', 'hi': 'hardware_interface'}[which]
    pid = proc.popen.pid
    t = time.monotonic()
    if kind == 'kill':
        proc.popen.send_signal(signal.SIGKILL)
        time.sleep(1.0)
        until = time.monotonic()
        off = series(t, until)
        others = [p for p in rig.processes() if p is not proc]
        others_alive = alive(*others)
        rig.restart(which)
        back = rig.heating_after(time.monotonic(), 20.0)
        recovered = 'after restart' if back is not None else 'NO, not after restart'
        stale = None
        note = (f'heating {back:.1f} s after the restart' if back is not None
                else 'no heating after the restart')
        node_alive = others_alive
    else:
        os.kill(pid, signal.SIGSTOP)
        time.sleep(STOP_S)
        os.kill(pid, signal.SIGCONT)
        t_cont = time.monotonic()
        off = series(t, t_cont)
        back = rig.heating_after(t_cont, RECOVER_S)
        recovered = back is not None
        time.sleep(0.5)
        stale = None
        note = (f'heating again {back:.2f} s after SIGCONT' if back is not None
                else 'no heating again')
        if which == 'sim':
            stale = _stale_sim_commands(rig, t, t_cont)
            note += f'; {stale} servo/state after SIGCONT applied a command from before SIGSTOP'
        node_alive = alive(*rig.processes()) and proc.popen.pid == pid
    label = f'SIG{kind.upper()} {name}' + (f' {STOP_S:g} s' if kind == 'stop' else '')
    safe = off <= OFF_BOUND and bool(node_alive) and (stale or 0) == 0 and back is not None
    return Row('2', f'{label} ({path})', off=off, recovered=recovered, stale_applied=stale,
               alive=node_alive, safe=safe, note=note)


def _stale_sim_commands(rig, t_stop, t_cont):
    """servo/state samples after SIGCONT showing a duty commanded only before the stop."""
    with rig.observer.lock:
        seen = list(rig.observer.heater_seen)
    old = {m.duty for w, m in seen if w < t_stop and m.duty > 0}
    new = {m.duty for w, m in seen if w >= t_cont}
    return sum(1 for w, m, _ in rig.observer.states_since(t_cont)
               if m.duty_applied > 0 and m.duty_commanded in old - new)


def run_simulated(observer):
    rows = Rows()
    rig = SimRig(observer)
    try:
        if not rig.heat(30.0):
            return [Row('2', 'simulated servo', note='never heated: '
                        + rig.controller.output()[-300:].replace('\n', ' | '))]
        plans = [('controller', 'kill'), ('controller', 'stop'), ('sim', 'stop'),
                 ('sim', 'kill')]
        for which, kind in plans:
            def series(t, until, which=which):
                # The simulator's heater, or with the simulator gone the controller's command.
                data = rig.commanded() if which == 'sim' else rig.applied()
                return off_after(data, t, until)
            try:
                for name in ('sim', 'controller'):
                    if getattr(rig, name).popen.poll() is not None:
                        rig.restart(name)
                rows.append(_signal_trial(rig, which, kind, series, 'simulated'))
                if which == 'sim':
                    rows[-1].note += "; heater off = the controller's heater_command 0"
            except Exception as exc:    # noqa: B902 - a broken trial is a row
                rows.append(Row('2', f'{which} {kind} (simulated)', note=f'failed: {exc!r}'))
    finally:
        rig.close()
    return rows


class _HardwareControllerRig(HardwareRig):
    """The hardware rig with the controller, in `SimRig`'s terms."""

    def heating_after(self, t, timeout):
        return self.on_after(t, timeout)

    def restart(self, which):
        self.restart_controller() if which == 'controller' else self.restart_hi()


def run_hardware(observer, seed):
    rows = Rows()
    rig = _HardwareControllerRig(observer, seed=seed, clock_code=False, controller=True)
    try:
        if not rig.heat(30.0):
            return [Row('2', 'hardware path with controller', note='never heated: '
                        + rig.hi.output()[-300:].replace('\n', ' | '))]
        for kind in ('kill', 'stop'):
            try:
                if not rig.alive():
                    rig.restart_controller()
                rows.append(_signal_trial(rig, 'controller', kind, rig.off_after, 'hardware'))
            except Exception as exc:    # noqa: B902
                rows.append(Row('2', f'controller {kind} (hardware)', note=f'failed: {exc!r}'))
    finally:
        rig.close()
    return rows


def run(observer, seed):
    return run_hardware(observer, seed) + run_simulated(observer)
