"""Benchmark (prints numbers, not a test): the state estimator against the truth plant.

The SMC (designed on the design model, as the controller node is) runs in closed loop on the
truth plant at 200 Hz, the plant at 1 kHz, as `closed_loop.simulate` does; the estimator
(`core.model.estimator`, on the same design model) is fed what the servo measures: the
potentiometer's angle, the duty applied over the last period and the supply. Per move of
`moves.standard_moves` and per case of `closed_loop.robustness_cases` (on the '0 -> 40 deg'
and staircase moves): the RMS error of the wire temperature (K) and of xi after the lead-in,
the largest error, the NEES (mean of e^2 / variance: ~1 is honest, > 1 overconfident), the
recovery time from a start 20 K too hot (first time after which |T error| stays < 3 K), and
the cost of one update (us, best of N, % of a core at 200 Hz).

Usage: ``bench_estimator.py [--quick] [--cases SUBSTRING] [--seed S] [--node]`` (``--node``:
the estimator node's CPU share at 200 Hz, beside the controller, on the simulator and on the
hardware path (hardware_interface on the MCU emulator), and the core step's CPU per update).
"""

import argparse
import collections
import math
import os
import pathlib
import struct
import sys
import time

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1] / 'src/bowden_servo_ros'))

import numpy as np  # noqa: E402

from bowden_servo_ros.core.control.closed_loop import (  # noqa: E402
    make_plant, robustness_cases)
from bowden_servo_ros.core.control.laws import ControllerConfig, make_controller  # noqa: E402
from bowden_servo_ros.core.control.moves import standard_moves  # noqa: E402
from bowden_servo_ros.core.model.estimator import EstimatorConfig, StateEstimator  # noqa: E402
from bowden_servo_ros.core.model.plant import Potentiometer, PotentiometerParameters  # noqa
from bowden_servo_ros.core.model.truth import (  # noqa: E402
    TruthParameters, TruthPlant, design_parameters)

RECOVERY_BAND_K = 3.0


def run(move, case=None, seed=0, start_offset_k=0.0, control_rate_hz=200.0, plant_dt=1e-3,
        truth=None, estimator_config=None):
    """Closed loop SMC on the truth plant with the estimator alongside; arrays per sample.

    Returns a dict of numpy arrays: t, T (truth wire degC), Tt (truth tube), xi (truth),
    Te, Tv, Tte, xie, xiv (estimates and variances), branch (estimate), branch_true.
    """
    from bowden_servo_ros.core.control.closed_loop import PlantCase
    case = case or PlantCase('nominal')
    base = truth or TruthParameters()
    design = design_parameters(TruthParameters())   # the controller's and estimator's model
    params = case.params(base)
    plant = make_plant(params, TruthPlant, case.heating_lag)
    pot_params = case.potentiometer()
    pot = Potentiometer(pot_params, seed=seed)
    ctl = make_controller('smc', ControllerConfig(plant=design))
    est = StateEstimator(estimator_config or EstimatorConfig(
        plant=design, potentiometer=PotentiometerParameters()))
    truth_t0 = plant.state.temperature
    est.reset(temperature=truth_t0 + start_offset_k,
              temperature_std=max(abs(start_offset_k), est.config.initial_temperature_std_k)
              if start_offset_k else None)
    period = 1.0 / control_rate_hz
    per = max(1, int(round(period / plant_dt)))
    n = int(round(move.duration / period))
    in_flight = collections.deque([0.0] * case.command_delay)
    ctl.reset(pot_params.angle_of(pot.read(plant.angle)), 0.0)
    keys = ('t', 'T', 'Tt', 'xi', 'Te', 'Tv', 'Tte', 'xie', 'xiv', 'branch', 'branch_true')
    out = {k: np.empty(n) for k in keys}
    applied = 0.0   # the duty the heater ran at over the last period
    volt = params.supply_voltage
    for k in range(n):
        t = k * period
        measured = pot_params.angle_of(pot.read(plant.angle))
        e = est.update(t, measured, applied, volt)
        s = plant.state
        out['t'][k] = t
        out['T'][k] = s.temperature
        out['Tt'][k] = s.extra.get('tube_temperature', math.nan)
        out['xi'][k] = s.martensite_fraction
        out['branch_true'][k] = s.branch
        out['Te'][k], out['Tv'][k] = e.temperature, e.temperature_variance
        out['Tte'][k] = e.tube_temperature
        out['xie'][k], out['xiv'][k] = e.martensite_fraction, e.martensite_fraction_variance
        out['branch'][k] = e.branch
        ctl.observe_latency(case.command_delay * period, t)
        in_flight.append(ctl.update(t, measured, move.reference(t + 1e-9), volt).duty)
        applied = in_flight.popleft()
        applied = 0.0 if not applied > 0.0 else min(1.0, applied)
        for _ in range(per):
            plant.step(applied, plant_dt)
    return out


def figures(out, t_from=0.0):
    """RMS and max errors (K, 1), NEES of T and xi, over samples with t >= t_from."""
    m = out['t'] >= t_from
    et = out['Te'][m] - out['T'][m]
    ex = out['xie'][m] - out['xi'][m]
    return {
        'rms_T': float(np.sqrt(np.mean(et ** 2))), 'max_T': float(np.max(np.abs(et))),
        'rms_xi': float(np.sqrt(np.mean(ex ** 2))), 'max_xi': float(np.max(np.abs(ex))),
        'nees_T': float(np.mean(et ** 2 / out['Tv'][m])),
        'nees_xi': float(np.mean(ex ** 2 / np.maximum(out['xiv'][m], 1e-12))),
        'within_2sd_T': float(np.mean(et ** 2 <= 4.0 * out['Tv'][m])),
    }


def recovery_time(out, band=RECOVERY_BAND_K, reference=None):
    """s from the start until the T error stays within ``band`` K (NaN if it never does).

    With ``reference`` (the same run started right) the error is the difference of the two
    estimates: how long the wrong start is remembered, whatever the filter's own error.
    """
    base = out['T'] if reference is None else reference['Te']
    bad = np.nonzero(np.abs(out['Te'] - base) >= band)[0]
    if not len(bad):
        return 0.0
    last = bad[-1]
    return math.nan if last == len(out['t']) - 1 else float(out['t'][last + 1])


def recoveries(move, case=None, seed=0):
    """(s to within 3 K of the truth, s to within 1 K of the right start), from +20 K."""
    right = run(move, case, seed=seed)
    wrong = run(move, case, seed=seed, start_offset_k=20.0)
    return right, recovery_time(wrong), recovery_time(wrong, 1.0, right)


def cost_us(repeats=9, samples=2000):
    """Best-of-N CPU us per update on a recorded closed-loop input stream."""
    from bowden_servo_ros.core.control.moves import Move
    move = Move('cost', 0.0, ((5.0, math.radians(30.0)), (5.0, math.radians(-10.0))),
                lead_in=0.0)
    out = run(move)
    design = design_parameters(TruthParameters())
    # inputs: angle from the truth xi through the estimator's map, duty a square wave
    best = math.inf
    for _ in range(repeats):
        est = StateEstimator(EstimatorConfig(plant=design))
        angles = [est.angle_of(x) for x in out['xi'][:samples]]
        duties = [0.6 if (i // 100) % 2 else 0.0 for i in range(len(angles))]
        t0 = time.thread_time()   # CPU time: a shared machine's preemptions do not count
        for i, (a, d) in enumerate(zip(angles, duties)):
            est.update(i * 0.005, a, d, 10.0)
        best = min(best, (time.thread_time() - t0) / len(angles))
    return best * 1e6


def start_hardware_path(tmp):
    """mcu_emulator on a pty and hardware_interface (autostart) on it, and the controller: the
    hardware path as `servo_demo --emulator` runs it."""
    import conftest
    link = pathlib.Path(tmp) / 'tty'
    emu = conftest.Process([conftest.executable('mcu_emulator'), '--link', link])
    if emu.wait_for_line(lambda line: line.startswith('/'), 10) is None:
        raise RuntimeError(emu.output())
    hw = conftest.Process([conftest.executable('hardware_interface'), '--ros-args',
                           '--params-file', conftest.TOP / 'config/hardware_interface.yaml',
                           '-p', f'port:={link}', '-p', 'autostart:=true'])
    ctl = conftest.Process([conftest.executable('controller'), '--ros-args', '--params-file',
                            conftest.TOP / 'config/controller.yaml', '-p', 'command_timeout:=0.0'])
    return [emu, hw, ctl]


def node_cost(path='simulator', seconds=20.0):
    """(% of a core, estimates per s, latencies s) of the estimator node at 1x real time: its
    process' CPU time over ``seconds`` of wall time, beside the controller and the simulator
    (``path`` 'simulator') or hardware_interface on the MCU emulator ('hardware'). A subscriber
    in this process counts the estimates (so the node publishes to a reader, as to a
    recorder) and takes each one's latency: its arrival less its stamp (the sample's, on the
    wall clock at 1x)."""
    import tempfile
    import threading
    from _common import cpu_seconds, start_servo
    import conftest
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from bowden_servo_msgs.msg import ServoEstimate
    with tempfile.TemporaryDirectory() as tmp:
        servo = list(start_servo()) if path == 'simulator' else start_hardware_path(tmp)
        est = conftest.Process([conftest.executable('estimator'), '--ros-args', '--params-file',
                                conftest.TOP / 'config/estimator.yaml'])
        context = rclpy.Context()
        rclpy.init(context=context)
        node = rclpy.create_node('estimate_counter', context=context)
        count, latencies = [0], []

        def arrived(data):   # the stamp: the first two fields after the encapsulation
            sec, nanosec = struct.unpack_from('<iI', data, 4)
            latencies.append(time.time() - (sec + 1e-9 * nanosec))
            count[0] += 1
        node.create_subscription(ServoEstimate, 'servo/estimate', arrived, 100, raw=True)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        spinner = threading.Thread(target=executor.spin, daemon=True)
        spinner.start()
        try:
            if est.wait_for_line(lambda line: 'estimating' in line, 30) is None:
                raise RuntimeError(est.output())
            time.sleep(3.0)   # past the start-up
            c0, w0, n0 = cpu_seconds(est.popen.pid), time.monotonic(), count[0]
            time.sleep(seconds)
            c1, w1, n1 = cpu_seconds(est.popen.pid), time.monotonic(), count[0]
            return 100.0 * (c1 - c0) / (w1 - w0), (n1 - n0) / (w1 - w0), latencies[n0:n1]
        finally:
            executor.shutdown(timeout_sec=1.0)
            node.destroy_node()
            rclpy.shutdown(context=context)
            for p in [est] + servo[::-1]:
                p.stop()


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--quick', action='store_true', help='two moves, four cases')
    ap.add_argument('--cases', default='', help='only cases whose name contains this')
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--node', action='store_true',
                    help='only the node\'s CPU share (both paths) and the step\'s cost')
    args = ap.parse_args()
    if args.node:
        from _common import percentile
        for path in ('simulator', 'hardware'):
            runs = [node_cost(path) for _ in range(3)]
            shares = [x for x, _, _ in runs]
            late = [x for _, _, lat in runs for x in lat]
            print(f'estimator node on the {path} path: {min(shares):.1f} % of a core (best of '
                  f'3 x 20 s; {", ".join(f"{x:.1f}" for x in shares)}), '
                  f'{min(r for _, r, _ in runs):.0f}-{max(r for _, r, _ in runs):.0f} '
                  f'estimates/s, beside the controller; an estimate '
                  f'{1e3 * percentile(late, 50):.1f} ms after its sample (median; p99 '
                  f'{1e3 * percentile(late, 99):.1f} ms); load average '
                  f'{os.getloadavg()[0]:.2f}', flush=True)
        us = cost_us()
        print(f'core step: {us:.1f} us of CPU per update (best of 9 x 2000), '
              f'{us * 200 / 1e4:.2f} % of a core at 200 Hz')
        return
    print(f'load average {os.getloadavg()[0]:.2f}; SMC in closed loop on the truth plant, '
          'estimator on the design model (two nodes, G_wt 0.3 W/K)')
    moves = standard_moves()
    if args.quick:
        moves = moves[2:4]
    head = (f'{"move":<26} {"RMS T K":>8} {"max T K":>8} {"RMS xi":>8} {"max xi":>8} '
            f'{"NEES T":>7} {"NEES xi":>8} {"in 2sd":>6} {"to 3 K":>7} {"forget":>7}')
    print('\nStandard moves (nominal truth plant), scored after the lead-in; recovery from +20 K')
    print(head)
    for move in moves:
        out, rec, forget = recoveries(move, seed=args.seed)
        f = figures(out, move.lead_in)
        print(f'{move.name:<26} {f["rms_T"]:8.2f} {f["max_T"]:8.2f} {f["rms_xi"]:8.4f} '
              f'{f["max_xi"]:8.4f} {f["nees_T"]:7.2f} {f["nees_xi"]:8.2f} '
              f'{f["within_2sd_T"]:6.2f} {rec:7.2f} {forget:7.2f}')
    print('\nRobustness cases (closed_loop.robustness_cases), staircase move, after the lead-in')
    print(head.replace('move', 'case'))
    stair = [m for m in standard_moves() if m.name == 'staircase'][0]
    cases = [c for c in robustness_cases() if args.cases in c.name]
    if args.quick:
        cases = cases[:4]
    for case in cases:
        out, rec, forget = recoveries(stair, case, seed=args.seed)
        f = figures(out, stair.lead_in)
        print(f'{case.name[:26]:<26} {f["rms_T"]:8.2f} {f["max_T"]:8.2f} {f["rms_xi"]:8.4f} '
              f'{f["max_xi"]:8.4f} {f["nees_T"]:7.2f} {f["nees_xi"]:8.2f} '
              f'{f["within_2sd_T"]:6.2f} {rec:7.2f} {forget:7.2f}')
    us = cost_us()
    print(f'\ncost: {us:.1f} us per update (best of 9 x 2000), {us * 200 / 1e4:.2f} % of a core '
          f'at 200 Hz; load average {os.getloadavg()[0]:.2f}')


if __name__ == '__main__':
    main()
