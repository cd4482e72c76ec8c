"""Benchmark (prints numbers, not a test): the SMC with its rate gain scheduled on the estimated
state against the fixed-gain SMC (issue 12 part 4).

Both are the controller node's default design (``heating_lag_s`` 0.1 s, the hold band), designed
on the design model (the controller's ``model.*``) and run on the truth plant. The scheduled one
(``ControllerConfig.gain_scheduling``) runs a `StateEstimator` on its own measurements and takes
``Gamma / b(xi, branch)`` from the LPV table at the estimate (`laws.GainSchedule`) instead of
``Gamma / b_max``.

Figures: RMS tracking error (deg) of the 0.05 and 0.1 Hz +/-20 deg sines of `standard_moves`
(after their lead-in), goal: scheduled at least 20 % lower; then each robustness case of
`closed_loop.robustness_cases` on the holds of `bench_robustness` (15, 0, 10 deg): stable
(every hold settles into its band, 2 % of the step or 0.25 deg, before its limit-cycle window),
limit cycle, overshoot, steady error, goals met as bench_robustness scores them (limit cycle
< 0.5 deg, overshoot < 1.5 deg, |steady error| < 0.5 deg), for both. A case is lost when the
schedule misses goals the fixed gain meets, fails to settle where it settles, or shows a limit
cycle of 0.5 deg or more that the fixed gain does not.

The sines are scored on the mean RMS over ``--seeds`` potentiometer-noise seeds (default 3):
one seed's RMS moves by +/-20 % from seed to seed at 0.1 Hz, as much as the goal.

Usage: ``bench_scheduling.py [--full] [--seed S] [--seeds N] [--cases SUBSTRING] [--ratio R]
[--no-cases]``; quick mode (20 s holds) is the default, ``--full`` holds 60 s.
"""

import argparse
import math
import os
import pathlib
import sys
import time

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1] / 'src/bowden_servo_ros'))

from bowden_servo_ros.core.control import laws, metrics  # noqa: E402
from bowden_servo_ros.core.control.closed_loop import (  # noqa: E402
    hold_metrics, robustness_cases, run_case, simulate)
from bowden_servo_ros.core.control.laws import ControllerConfig, make_controller  # noqa: E402
from bowden_servo_ros.core.control.moves import Move, standard_moves  # noqa: E402
from bowden_servo_ros.core.model.truth import (  # noqa: E402
    TruthParameters, TruthPlant, design_parameters)

DEG = math.degrees
NODE_HEATING_LAG_S = 0.1   # the controller node's default gains.heating_lag
GOALS = {'limit_cycle': 0.5, 'overshoot': 1.5, 'steady_error': 0.5}   # deg
SINE_GOAL = 0.2   # the scheduled RMS at least this fraction lower


def hold_move(hold_s):
    """Up 15 deg, down 15, up 10, each held (as bench_robustness)."""
    return Move('holds', 0.0, tuple((hold_s, math.radians(a)) for a in (15.0, 0.0, 10.0)),
                lead_in=5.0)


def config(design, scheduled):
    return ControllerConfig(plant=design, heating_lag_s=NODE_HEATING_LAG_S,
                            gain_scheduling=scheduled)


def sine_rms(move, design, truth, scheduled, seed):
    trace = simulate(move, make_controller('smc', config(design, scheduled)), params=truth,
                     plant_factory=TruthPlant, seed=seed)
    m = trace.window(move.lead_in, move.duration)
    return DEG(metrics.rms_error(trace.reference[m], trace.angle[m]))


def case_row(case, move, design, truth, scheduled, seed, limits):
    trace = run_case(case, move, make_controller('smc', config(design, scheduled)), truth,
                     seed=seed, plant_factory=TruthPlant)
    f = hold_metrics(move, trace, limits)
    r = {'stable': bool(f['stable']), 'limit_cycle': DEG(f['limit_cycle']),
         'overshoot': DEG(f['overshoot']), 'steady_error': DEG(f['steady_error']),
         'settle_ratio': f['settle_ratio']}
    # The goals as bench_robustness scores them (the three figures); 'stable' (every hold
    # settles into its band, 2 % or 0.25 deg, before the limit-cycle window) apart.
    r['met'] = all(r[k] < v for k, v in GOALS.items())
    return r


def update_cost_us(design, scheduled, n=2000, repeats=5):
    """Best-of-``repeats`` mean time (us) of one SMC update on a slow ramp (open loop)."""
    best = math.inf
    for _ in range(repeats):
        ctl = make_controller('smc', config(design, scheduled))
        ctl.reset(0.0, 0.0)
        t0 = time.perf_counter()
        for k in range(1, n + 1):
            ctl.update(k * 0.005, 1e-4 * k, 0.1, design.supply_voltage)
        best = min(best, (time.perf_counter() - t0) / n)
    return 1e6 * best


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--full', action='store_true', help='60 s holds (default 20 s)')
    parser.add_argument('--seed', type=int, default=1)
    parser.add_argument('--seeds', type=int, default=3, help='seeds the sine RMS is averaged on')
    parser.add_argument('--cases', default='', help='only cases whose name contains this')
    parser.add_argument('--ratio', type=float, default=laws.SCHEDULE_MAX_RATIO,
                        help='cap of the scheduled gain over the fixed one')
    parser.add_argument('--no-cases', action='store_true', help='the sines only')
    args = parser.parse_args(argv)
    laws.SCHEDULE_MAX_RATIO = args.ratio
    start = time.monotonic()
    truth = TruthParameters()
    design = design_parameters(truth)
    print(f'SMC, node design (heating lag budget {NODE_HEATING_LAG_S} s, hold band), designed '
          f'on the design model, run on the truth plant; schedule cap {args.ratio:g}x; load '
          f'average {os.getloadavg()[0]:.2f}')
    seeds = range(args.seed, args.seed + max(1, args.seeds))
    print(f'\n== sines (RMS deg after the lead-in; per seed {list(seeds)}, then the mean) ==')
    print(f'{"move":26} {"fixed":>7} {"sched":>7} {"change":>8}  goal (>= 20 % lower)')
    sines_ok = True
    for move in standard_moves():
        if not move.is_sine:
            continue
        fixed = [sine_rms(move, design, truth, False, s) for s in seeds]
        sched = [sine_rms(move, design, truth, True, s) for s in seeds]
        for s, f, g in zip(seeds, fixed, sched):
            label = f'{move.name} seed {s}'
            print(f'{label:26} {f:7.3f} {g:7.3f} {100 * (g / f - 1):+7.1f} %')
        fixed, sched = sum(fixed) / len(fixed), sum(sched) / len(sched)
        change = sched / fixed - 1.0
        ok = change <= -SINE_GOAL
        sines_ok = sines_ok and ok
        print(f'{move.name + " mean":26} {fixed:7.3f} {sched:7.3f} {100 * change:+7.1f} %  '
              f'{"met" if ok else "NOT met"}', flush=True)
    fixed_us, sched_us = update_cost_us(design, False), update_cost_us(design, True)
    print(f'\nupdate cost (best of 5, load average {os.getloadavg()[0]:.2f}): fixed '
          f'{fixed_us:.0f} us, scheduled {sched_us:.0f} us')
    if args.no_cases:
        return 0
    move = hold_move(60.0 if args.full else 20.0)
    print(f'\n== robustness cases, holds of {move.segments[0][0]:.0f} s at 15, 0, 10 deg: '
          f'cycle = limit cycle p-p, ov = overshoot, ss = |steady error| deg ==')
    print(f'{"case":50} {"fixed: cycle":>12} {"ov":>5} {"ss":>5} {"st":>3} {"goals":>7} | '
          f'{"sched: cycle":>12} {"ov":>5} {"ss":>5} {"st":>3} {"goals":>7}')
    tally = {False: 0, True: 0}
    settled = {False: 0, True: 0}
    lost = []
    cases = [c for c in robustness_cases() if args.cases.lower() in c.name.lower()]
    for case in cases:
        limits = hold_metrics(move, run_case(case, move, 'bangbang', truth, seed=args.seed,
                                             plant_factory=TruthPlant))['settling']
        line = f'{case.name:50}'
        rows = {}
        for scheduled in (False, True):
            r = case_row(case, move, design, truth, scheduled, args.seed, limits)
            rows[scheduled] = r
            tally[scheduled] += r['met']
            settled[scheduled] += r['stable']
            line += (f' {r["limit_cycle"]:12.2f} {r["overshoot"]:5.2f} {r["steady_error"]:5.2f} '
                     f'{"y" if r["stable"] else "NO":>3} {"met" if r["met"] else "NOT":>7}'
                     + (' |' if not scheduled else ''))
        fixed, sched = rows[False], rows[True]
        if (fixed['met'] and not sched['met']) or (fixed['stable'] and not sched['stable']) \
                or (sched['limit_cycle'] >= GOALS['limit_cycle'] > fixed['limit_cycle']):
            lost.append(case.name)
        print(line, flush=True)
    print(f'\ngoals met: fixed {tally[False]}/{len(cases)}, scheduled {tally[True]}/{len(cases)}'
          f'; stable: fixed {settled[False]}/{len(cases)}, scheduled {settled[True]}/'
          f'{len(cases)}; cases the schedule loses (goals, stability or a limit cycle the fixed '
          f'gain has not): {", ".join(lost) or "none"}')
    verdict = sines_ok and not lost
    print(f'decision: gain scheduling {"pays" if verdict else "does not pay"} '
          f'({"sine goal met" if sines_ok else "sine goal NOT met"}, '
          f'{len(lost)} case(s) lost) -> default {"on" if verdict else "off"}')
    print(f'({time.monotonic() - start:.0f} s, load average {os.getloadavg()[0]:.2f})')
    return 0


if __name__ == '__main__':
    sys.exit(main())
