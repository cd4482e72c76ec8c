"""Benchmark (prints numbers, not a test): the controller on plants it was not designed on.

The controllers are designed on the design model (``design_parameters`` of the truth plant's
defaults, the controller's ``model.*``) and run on the truth plant and on each case of
`closed_loop.robustness_cases`: an unmodelled heating lag, transport delay, potentiometer noise,
h, transformation temperatures, supply, ambient, load, and a few combined. Per case and
controller (SMC, PID with the SMC's reference feed-forward, PID without): the largest limit
cycle (peak-to-peak over the last 30 s of each 60 s hold), overshoot, steady-state error (last
10 s) and the worst 2 % settling time over the bang-bang limit on the same plant.
Goals: limit cycle < 0.5 deg, overshoot < 1.5 deg, steady-state error < 0.5 deg.

Every row has the hold band (`laws`, "Hold band": the power frozen at rest within 1.5 counts,
stepped back into the gap on a creep, the law re-engaged past 6 counts), the core's default
and a shared piece of both laws, so the PID rows get it too. ``--no-hold`` adds the SMC with
the lag budget and without it (``hold_band_rad`` 0), to show what it does.

``--surface``: first- against second-order sliding surface, on the LPV snapshots (closed-loop
eigenvalues, lag margin) and in closed loop on the truth plant.

Usage: ``bench_robustness.py [--json FILE] [--quick] [--seed S] [--cases SUBSTRING]
[--surface] [--no-hold]``.
"""

import argparse
import json
import math
import pathlib
import sys
import time

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1] / 'src/bowden_servo_ros'))

from bowden_servo_ros.core.control.closed_loop import (  # noqa: E402
    PlantCase, hold_metrics, robustness_cases, run_case)
from bowden_servo_ros.core.control.laws import ControllerConfig, make_controller  # noqa: E402
from bowden_servo_ros.core.control.moves import Move  # noqa: E402
from bowden_servo_ros.core.model import lpv  # noqa: E402
from bowden_servo_ros.core.model.plant import PlantParameters, SmaServoPlant  # noqa: E402

try:   # the truth plant (issue 11 parts 2-3); the lumped model until it exists
    from bowden_servo_ros.core.model.truth import (  # noqa: E402
        TruthParameters, TruthPlant, design_parameters)
    PLANT_NAME = 'truth plant'
except ImportError:
    from bowden_servo_ros.core.model.plant import (  # noqa: E402
        PlantParameters as TruthParameters, SmaServoPlant as TruthPlant)

    def design_parameters(params):
        return params
    PLANT_NAME = 'lumped model (core/model/truth.py not found)'

DEG = math.degrees
GOALS = {'limit_cycle_deg': 0.5, 'overshoot_deg': 1.5, 'steady_error_deg': 0.5}
# label -> law, reference feed-forward, configuration changes. 'smc lag' is the design rule
# with a heating-lag budget of 100 ms (the largest lag of the cases) in the stop delay.
LAG_BUDGET_S = 0.1
CONTROLLERS = (('smc', 'smc', True, {}),
               ('smc lag', 'smc', True, {'heating_lag_s': LAG_BUDGET_S}),
               ('pid+ff', 'pid', True, {}), ('pid', 'pid', False, {}))
NO_HOLD = (('lag -hb', 'smc', True, {'heating_lag_s': LAG_BUDGET_S, 'hold_band_rad': 0.0}),)


def hold_move(hold_s):
    """Up 15 deg, down 15, up 10, each held."""
    return Move('holds', 0.0, tuple((hold_s, math.radians(a)) for a in (15.0, 0.0, 10.0)),
                lead_in=5.0)


def controller_config(design, feedforward=True, **changes):
    return ControllerConfig(plant=design, reference_feedforward=feedforward, **changes)


def measure(case, move, truth, design, seed, name, feedforward, **changes):
    ctl = make_controller(name, controller_config(design, feedforward, **changes))
    trace = run_case(case, move, ctl, truth, seed=seed, plant_factory=TruthPlant)
    return trace


def bang_bang_limits(case, move, truth, seed):
    """Settling times (s) of the bang-bang limit per segment, on the case's plant."""
    trace = run_case(case, move, 'bangbang', truth, seed=seed, plant_factory=TruthPlant)
    return hold_metrics(move, trace)['settling']


def row(case, figures):
    return {
        'name': case.name,
        'stable': bool(figures['stable']),
        'limit_cycle_deg': DEG(figures['limit_cycle']),
        'overshoot_deg': DEG(figures['overshoot']),
        'steady_error_deg': DEG(figures['steady_error']),
        'settle_ratio': (figures['settle_ratio'] if math.isfinite(figures['settle_ratio'])
                         else None),   # null: a segment never settled
    }


def met(r):
    return all(r[k] < v for k, v in GOALS.items())


def _fmt(value, digits=2):
    return 'nan' if value is None or not math.isfinite(value) else f'{value:.{digits}f}'


def bench_cases(args, truth, design):
    move = hold_move(20.0 if args.quick else 60.0)
    cases = [c for c in robustness_cases() if args.cases.lower() in c.name.lower()]
    print(f'== robustness on the {PLANT_NAME}: holds of {move.segments[0][0]:.0f} s at 15, 0, '
          f'10 deg; goals: limit cycle < 0.5 deg, overshoot < 1.5 deg, |steady error| < 0.5 deg '
          f'==')
    print(f'{"case":50} {"law":7} {"cycle":>6} {"ov":>6} {"ss":>6} {"x limit":>8}  '
          f'stable goals')
    out = {'plant': PLANT_NAME, 'hold_s': move.segments[0][0], 'goals': GOALS, 'cases': []}
    controllers = CONTROLLERS + (NO_HOLD if args.no_hold else ())
    tally = {label: 0 for label, *_ in controllers}
    for case in cases:
        limits = bang_bang_limits(case, move, truth, args.seed)
        for label, name, feedforward, changes in controllers:
            trace = measure(case, move, truth, design, args.seed, name, feedforward, **changes)
            r = row(case, hold_metrics(move, trace, limits))
            r['controller'] = label
            ok = met(r)
            tally[label] += ok
            out['cases'].append(r)
            print(f'{case.name:50} {label:7} {r["limit_cycle_deg"]:6.2f} '
                  f'{r["overshoot_deg"]:6.2f} {r["steady_error_deg"]:6.2f} '
                  f'{_fmt(r["settle_ratio"], 1):>8}  {"yes" if r["stable"] else "NO ":6} '
                  f'{"met" if ok else "NOT met"}', flush=True)
    for label, n in tally.items():
        print(f'{label}: goals met on {n}/{len(cases)} cases')
    return out


def bench_surface(args, truth, design):
    """First- against second-order surface: LPV snapshots, then closed loop."""
    print('\n== sliding surface order: LPV snapshots (design model) ==')
    cfg = controller_config(design)
    smc = make_controller('smc', cfg)
    rows = lpv.surface_stability(design, smc.design, alpha=smc.alpha)
    print(f'alpha {smc.alpha:.2f} 1/s, gamma {smc.gamma:.1f} 1/s, k {smc.gain:.4g} W s/rad; '
          f'per snapshot: slowest closed-loop pole (1/s), largest heating lag kept stable (ms)')
    print(f'{"snapshot":22} {"1st: pole":>10} {"lag margin":>11} {"2nd: pole":>10} '
          f'{"lag margin":>11}')
    for r in rows:
        print(f'{r.label:22} {r.first.slowest_pole:10.3f} {1e3 * r.first.lag_margin:11.1f} '
              f'{r.second.slowest_pole:10.3f} {1e3 * r.second.lag_margin:11.1f}')
    print(f'\n== sliding surface order: closed loop on the {PLANT_NAME} ==')
    move = hold_move(20.0 if args.quick else 60.0)
    for case in (PlantCase('nominal'), PlantCase('heating lag 100 ms', heating_lag=0.1),
                 PlantCase('h x0.5', lambda p: {'heat_transfer_coefficient':
                                                p.heat_transfer_coefficient * 0.5})):
        limits = bang_bang_limits(case, move, truth, args.seed)
        for order in (1, 2):
            trace = measure(case, move, truth, design, args.seed, 'smc', True,
                            surface_order=order)
            r = row(case, hold_metrics(move, trace, limits))
            print(f'{case.name:22} order {order}: cycle {r["limit_cycle_deg"]:.2f} ov '
                  f'{r["overshoot_deg"]:.2f} ss {r["steady_error_deg"]:.2f} deg, x limit '
                  f'{_fmt(r["settle_ratio"], 1)} -> {"met" if met(r) else "NOT met"}',
                  flush=True)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--json', type=pathlib.Path, help='write the per-case figures here')
    parser.add_argument('--quick', action='store_true', help='20 s holds instead of 60 s')
    parser.add_argument('--seed', type=int, default=1)
    parser.add_argument('--cases', default='', help='only cases whose name contains this')
    parser.add_argument('--surface', action='store_true',
                        help='also first- vs second-order surface')
    parser.add_argument('--no-hold', action='store_true',
                        help='also the SMC with the lag budget without the hold band')
    parser.add_argument('--plant', choices=('truth', 'lumped'), default='truth',
                        help='run on the truth plant (default) or on the design model itself')
    args = parser.parse_args(argv)
    start = time.monotonic()
    global TruthPlant, PLANT_NAME
    if args.plant == 'lumped':
        TruthPlant, PLANT_NAME = SmaServoPlant, 'lumped design model'
        truth = PlantParameters()
    else:
        truth = TruthParameters()
    design = truth if args.plant == 'lumped' else design_parameters(truth)
    smc = make_controller('smc', controller_config(design))
    print(f'designed on the design model, run on the {PLANT_NAME}; SMC: {smc.describe()}\n')
    out = bench_cases(args, truth, design)
    if args.surface:
        bench_surface(args, truth, design)
    if args.json:
        args.json.write_text(json.dumps(out, indent=1) + '\n')
        print(f'wrote {args.json}')
    print(f'\n({time.monotonic() - start:.0f} s)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
