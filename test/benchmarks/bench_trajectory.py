"""Benchmark (prints numbers, not a test): trajectories (core/control/trajectory.py), issue 13
part 3: what sampling costs, and how the closed loop tracks a trajectory the plant can follow
and one it cannot.

Cost: `TrajectoryFollower.sample` for 1-16 joints (a 20-point quintic trajectory), in us per
call (the best of 7 repeats; the median beside it shows the machine's load) and in % of one
core at 200 Hz; validating and submitting a 12-joint 100-point one.

The plant's rates (the bang-bang limit, `core/model/bangbang.py`, on the truth plant over the
trajectories' range, -20..+20 deg, from 20 s holds): full heat up; passive cooling down after a
rise (the wire on its heating branch: it crosses the hysteresis gap before the angle moves, the
dead time) and after a fall (on its cooling branch already); the mean rate over 10-90 % of the
move, its peak and the dead time (1 % of the move). Heating is far faster than cooling, so
cooling is what bounds a trajectory, and cooling after a rise (a trajectory's turn at a top) is
the slower one.

Tracking, on the truth plant through `closed_loop.simulate` (1 kHz plant, 200 Hz control, 0.5
count potentiometer noise), designed on the design model, over ``--seeds`` noise seeds, for the
controller node's default design ('smc': SMC, heating-lag budget 0.1 s, hold band), 'pid' (the
PID with the SMC's feed-forward) and 'smc-nolag' (the SMC without the lag budget, so without
its approach-rate cap):

* feasible: quintic waypoints 0 -> +20 -> 0 -> -20 -> 0 deg in 15 s, at rest at each except
  through 0 on the way down; its peak velocity is half the mean cooling rate after a rise;
  'feasible x2', the same twice as fast, at that rate;
* infeasible: 0 -> +20 deg, held 2 s, then down to -20 deg in 0.25 s (a peak of 300 deg/s,
  beyond every cooling rate) and held 8 s.

Figures: RMS and max error over the trajectory, the final error (mean |error| over the last 2 s
of the hold after it), the overshoot past its end (windup would show there), the lag (from the
trajectory's end until the angle is within 0.5 deg of it), the share of the time the
reference descends with the heater off (saturated: nothing more a heating-only law can do), and
the angle's mean rate over 10-90 % of the descent from the top to the bottom (beside the SMC's
approach-rate cap).

The desired velocity as the laws' reference rate (instead of their filtered difference of the
reference, a 10 ms lag at the 98 rad/s observer bandwidth) was tried (session 7, 5 seeds, the
first version of these trajectories) and not kept: RMS SMC 0.72 -> 0.75 deg (feasible), 1.92 ->
1.98 (x2); PID 0.74 -> 0.74, 1.40 -> 1.46, and on a 75 deg/s descent the PID 1.87 -> 3.57 deg
(one seed 10.6); the SMC 9.57 -> 8.58 there.

Usage: ``bench_trajectory.py [--seeds N] [--no-cost] [--no-tracking] [--laws smc,pid,...]``.
"""

import argparse
import math
import pathlib
import sys
import time

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1] / 'src/bowden_servo_ros'))

from bowden_servo_ros.core.control import metrics  # noqa: E402
from bowden_servo_ros.core.control.closed_loop import simulate  # noqa: E402
from bowden_servo_ros.core.control.laws import ControllerConfig, make_controller  # noqa: E402
from bowden_servo_ros.core.control.trajectory import (  # noqa: E402
    Trajectory, TrajectoryFollower, TrajectoryMove, TrajectoryPoint)
from bowden_servo_ros.core.model.bangbang import BangBangRunner, plan_move  # noqa: E402
from bowden_servo_ros.core.model.truth import (  # noqa: E402
    TruthParameters, TruthPlant, design_parameters)

DEG, RAD = math.degrees, math.radians
NODE_HEATING_LAG_S = 0.1      # the controller node's default gains.heating_lag
LIMITS = (-0.7853981633974483, 0.6981317007977318)   # the node's default limits, rad
RANGE_DEG = (-20.0, 20.0)
PLANT_DT = 1e-3
REPEATS = 7                   # timing repeats: the best is the cost, the median the load
ARRIVED_DEG = 0.5             # the infeasible one has arrived within this of its end


def quintic_points(waypoints_deg, times_s, via_rates_deg_s=None):
    """`TrajectoryPoint` s at rest (velocity, acceleration 0) except the given via rates."""
    rates = via_rates_deg_s or [0.0] * len(waypoints_deg)
    return [TrajectoryPoint(t, (RAD(a),), (RAD(v),), (0.0,))
            for t, a, v in zip(times_s, waypoints_deg, rates)]


def trajectory(points):
    return Trajectory(['j'], points, None, {'j': LIMITS})


# -- cost --------------------------------------------------------------------------------------

def cost():
    print('== cost: TrajectoryFollower.sample (20-point quintic trajectory, all joints)')
    rng = np.random.default_rng(1)
    for n in (1, 4, 12, 16):
        names = [f'j{i}' for i in range(n)]
        points = [TrajectoryPoint(0.5 * (k + 1), tuple(rng.uniform(-0.3, 0.3, n)),
                                  tuple(np.zeros(n)), tuple(np.zeros(n))) for k in range(20)]
        traj = Trajectory(names, points, None, {j: LIMITS for j in names})
        calls, runs = 2000, []
        for _ in range(REPEATS):   # 10 s of trajectory, 5 ms apart, each repeat
            f = TrajectoryFollower()
            f.submit(traj, 0.0, {j: 0.0 for j in names})
            t0 = time.perf_counter()
            for k in range(calls):
                f.sample(k * 0.005)
            runs.append((time.perf_counter() - t0) / calls * 1e6)
        us, median = min(runs), float(np.median(runs))
        print(f'  {n:2d} joints: {us:6.1f} us per sample (median of {REPEATS} repeats '
              f'{median:.1f}), {us * 200 / 1e4:5.2f} % of a core at 200 Hz')
    n, m = 12, 100
    names = [f'j{i}' for i in range(n)]
    points = [TrajectoryPoint(0.1 * (k + 1), tuple(rng.uniform(-0.3, 0.3, n)),
                              tuple(rng.uniform(-0.1, 0.1, n)), tuple(np.zeros(n)))
              for k in range(m)]
    build, submit = [], []
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        traj = Trajectory(names, points, None, {j: (-2.0, 2.0) for j in names})
        t1 = time.perf_counter()
        TrajectoryFollower().submit(traj, 0.0, {j: 0.0 for j in names})
        build.append(t1 - t0)
        submit.append(time.perf_counter() - t1)
    print(f'  validate {n} joints x {m} quintic points: {min(build) * 1e3:.2f} ms; '
          f'submit: {min(submit) * 1e3:.3f} ms (best of {REPEATS})')


# -- the plant's rates ------------------------------------------------------------------------

def settle(plant, target, seconds):
    runner = BangBangRunner(plan_move(plant, target, 1.0, PLANT_DT))
    for _ in range(int(seconds / PLANT_DT)):
        plant.step(runner.duty(plant), PLANT_DT)


def bang_bang_rate(plant, target, seconds=10.0):
    """Mean rate over 10-90 % of the bang-bang move to ``target``, its peak (rad/s) and the
    dead time before 1 % of it (s)."""
    start = plant.angle
    runner = BangBangRunner(plan_move(plant, target, 1.0, PLANT_DT))
    angles = []
    for _ in range(int(seconds / PLANT_DT)):
        plant.step(runner.duty(plant), PLANT_DT)
        angles.append(plant.angle)
    a = np.array(angles)
    frac = (a - start) / (target - start)
    i01, i10, i90 = (int(np.argmax(frac >= f)) for f in (0.01, 0.1, 0.9))
    mean = 0.8 * (target - start) / ((i90 - i10) * PLANT_DT)
    peak = float(np.max(np.abs(np.diff(a)))) / PLANT_DT
    return abs(mean), peak, i01 * PLANT_DT


def plant_rates(truth):
    """The bang-bang rates over the range: heating up; cooling down after a rise (the wire on
    its heating branch: the hysteresis gap is crossed first) and after a fall (on its cooling
    branch already). Returns {name: (mean rad/s, peak rad/s, dead time s)}."""
    lo, hi = (RAD(a) for a in RANGE_DEG)
    rates = {}
    plant = TruthPlant(truth)
    settle(plant, lo, 30.0)
    rates['heating'] = bang_bang_rate(plant, hi)
    settle(plant, hi, 20.0)
    rates['cooling after a rise'] = bang_bang_rate(plant, lo)
    plant = TruthPlant(truth)
    settle(plant, hi + RAD(10.0), 30.0)
    settle(plant, hi, 20.0)
    rates['cooling after a fall'] = bang_bang_rate(plant, lo)
    print(f'== the plant\'s rates (bang-bang, truth plant, {RANGE_DEG[0]:+.0f}..'
          f'{RANGE_DEG[1]:+.0f} deg, from 20 s holds)')
    for name, (mean, peak, dead) in rates.items():
        print(f'  {name:20s}: mean {DEG(mean):7.1f} deg/s (10-90 %), peak {DEG(peak):7.1f} '
              f'deg/s, dead time {dead:.2f} s')
    return rates


# -- tracking ---------------------------------------------------------------------------------

def feasible_move(cooling_rate, speed=1.0):
    """0 -> +20 -> 0 -> -20 -> 0 deg in 15 s / ``speed``, through 0 on the way down at a sixth
    of the cooling rate times ``speed``."""
    via = -DEG(cooling_rate) / 6.0 * speed
    pts = quintic_points([20.0, 0.0, -20.0, 0.0], [t / speed for t in (3.0, 7.0, 11.0, 15.0)],
                         [0.0, via, 0.0, 0.0])
    traj = trajectory(pts)
    name = 'feasible' if speed == 1.0 else f'feasible x{speed:g}'
    return TrajectoryMove(traj, 'j', 0.0, lead_in_s=10.0, tail_s=5.0, name=name), \
        peak_rate(traj)


def infeasible_move():
    """0 -> +20 deg in 2 s, held 2 s, then down to -20 deg in 0.25 s and held."""
    pts = quintic_points([20.0, 20.0, -20.0], [2.0, 4.0, 4.25])
    traj = trajectory(pts)
    return TrajectoryMove(traj, 'j', 0.0, lead_in_s=10.0, tail_s=8.0, name='infeasible'), \
        peak_rate(traj)


def peak_rate(traj):
    f = TrajectoryFollower()
    f.submit(traj, 0.0, {'j': 0.0})
    return max(abs(f.sample(t)['j'][1]) for t in np.arange(0.0, traj.duration_s, 0.001))


# label -> law, heating-lag budget (s): the node's default, and the SMC without the budget
LAWS = {'smc': ('smc', NODE_HEATING_LAG_S), 'pid': ('pid', NODE_HEATING_LAG_S),
        'smc-nolag': ('smc', 0.0)}


def track(move, design, truth, seed, label='smc'):
    law, lag = LAWS[label]
    ctl = make_controller(law, ControllerConfig(plant=design, heating_lag_s=lag))
    return simulate(move, ctl, params=truth, plant_factory=TruthPlant, seed=seed)


def scores(move, trace):
    during = trace.window(move.begin_s, move.end_s)
    error = trace.reference - trace.angle
    end = trace.reference[-1]
    last = trace.window(move.duration - 2.0, move.duration)
    after = trace.window(move.end_s, move.duration)
    # past the end in the last move's direction (down for both trajectories)
    overshoot = max(0.0, float(end - np.min(trace.angle[after])))
    arrived = np.flatnonzero(after & (np.abs(trace.angle - end) <= RAD(ARRIVED_DEG)))
    lag = trace.times[arrived[0]] - move.end_s if arrived.size else math.inf
    descent = trace.window(move.begin_s, move.end_s) & (np.gradient(trace.reference) < 0.0)
    off = float(np.mean(trace.duty[descent] <= 0.0)) if np.any(descent) else math.nan
    # the angle's mean rate over 10-90 % of the descent from the reference's top to its bottom
    top_i = int(np.argmax(trace.reference * during - 1e3 * ~during))
    top, bottom = trace.reference[top_i], float(np.min(trace.reference[during]))
    later = trace.times >= trace.times[top_i]
    t10, t90 = (trace.times[np.argmax(later & (trace.angle <= top - f * (top - bottom)))]
                for f in (0.1, 0.9))
    return {'descent': DEG(0.8 * (top - bottom) / (t90 - t10)) if t90 > t10 else math.nan,
            'rms': DEG(metrics.rms_error(trace.reference[during], trace.angle[during])),
            'max': DEG(float(np.max(np.abs(error[during])))),
            'final': DEG(float(np.mean(np.abs(error[last])))),
            'overshoot': DEG(overshoot), 'lag': lag, 'off': off}


def tracking(seeds, laws):
    truth = TruthParameters()
    design = design_parameters(truth)
    rates = plant_rates(truth)
    cooling = rates['cooling after a rise'][0]
    fastest = max(r[1] for r in rates.values() if r is not rates['heating'])
    moves = [feasible_move(cooling), feasible_move(cooling, 2.0), infeasible_move()]
    print(f'== tracking, truth plant, node default design, seeds 1-{seeds} (mean; worst)')
    for m, peak in moves:
        print(f'  {m.name:12s}: peak velocity {DEG(peak):6.1f} deg/s = {peak / cooling:5.2f} x '
              f'the mean cooling rate after a rise, {peak / fastest:5.2f} x the fastest '
              'cooling peak')
    smc = make_controller('smc', ControllerConfig(plant=design, heating_lag_s=NODE_HEATING_LAG_S))
    print(f'  the SMC\'s approach-rate cap (node design, knee (alpha + reaching slope), '
          f'`laws.SlidingModeController.approach_rate`): {DEG(smc.approach_rate):.1f} deg/s')
    print(f'  {"trajectory":12s} {"law":9s} {"RMS":>6s} {"max":>6s} {"final":>6s} '
          f'{"oversh":>6s} {"lag s":>6s} {"off %":>6s} {"down/s":>6s}   (deg; lag: to within '
          f'{ARRIVED_DEG} deg of the end; off: heater off while the reference descends; '
          'down: the angle\'s mean rate over 10-90 % of the descent)')
    for move, _ in moves:
        for label in laws:
            rows = [scores(move, track(move, design, truth, s, label))
                    for s in range(1, seeds + 1)]
            mean = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
            worst = {k: float(np.max([r[k] for r in rows])) for k in rows[0]}
            print(f'  {move.name:12s} {label:9s} '
                  + ' '.join(f'{mean[k]:6.2f}' for k in ('rms', 'max', 'final', 'overshoot'))
                  + f' {mean["lag"]:6.2f} {100 * mean["off"]:6.1f} {mean["descent"]:6.1f}'
                  + f'   worst: RMS {worst["rms"]:.2f} max {worst["max"]:.2f} final '
                  f'{worst["final"]:.2f} overshoot {worst["overshoot"]:.2f} lag '
                  f'{worst["lag"]:.2f}')


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--seeds', type=int, default=3)
    ap.add_argument('--no-cost', action='store_true')
    ap.add_argument('--no-tracking', action='store_true')
    ap.add_argument('--laws', default='smc,pid,smc-nolag',
                    help=f'comma-separated, of {", ".join(LAWS)}')
    args = ap.parse_args()
    if not args.no_cost:
        cost()
    if not args.no_tracking:
        tracking(args.seeds, args.laws.split(','))


if __name__ == '__main__':
    main()
