"""Benchmark (prints numbers, not a test): identification of hidden devices (issue 12).

Each trial draws a device at random: every fitted parameter of `core.ident.fit` up to +/-30 %
from the truth plant's defaults (the transformation centres up to +/-8 K, the rest angle up to
+/-0.1 rad, a mounting offset), the potentiometer with its 0.5 counts of noise. It runs
`excite`'s 5-minute program on that device (core.ident.excitation.run_on, as the node runs it)
for a training record and again with another seed for a held-out one, fits from the defaults,
and prints:

* each parameter's error against the truth, whether its 95 % interval holds the truth, and
  whether the fit calls it well determined (`Estimate.determined`: its half-interval under
  10 % and in no group the data cannot separate); the coverage (the fraction of intervals
  that hold the truth) over all and over the well-determined ones;
* the held-out RMS angle error of the fitted model against that of the defaults;
* the fit's wall and CPU time (its worker processes included: the wall time on 2 cores
  shared with other work is mostly the load);
* the controller configured from the fitted file (`model.*` = design_parameters of the fit,
  the node's default lag budget) on the TRUE device, on steps across the stroke the fit says
  the device has (15-85 % of it, as a user would set the limits): worst overshoot and
  steady-state error against the controller issue's goals (1 and 0.5 deg), beside the
  controller configured from the defaults on the same steps.

Usage: ``bench_identify.py [--trials N] [--seed S] [--duration S] [--json FILE]``
"""

import argparse
import json
import math
import os
import pathlib
import random
import sys
import time

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1] / 'src/bowden_servo_ros'))

from bowden_servo_ros.core.control.closed_loop import simulate, step_metrics  # noqa: E402
from bowden_servo_ros.core.control.laws import ControllerConfig, make_controller  # noqa: E402
from bowden_servo_ros.core.control.moves import Move  # noqa: E402
from bowden_servo_ros.core.ident import fit as ident  # noqa: E402
from bowden_servo_ros.core.ident.excitation import (  # noqa: E402
    Excitation, ExcitationConfig, run_on)
from bowden_servo_ros.core.model.plant import (  # noqa: E402
    Potentiometer, PotentiometerParameters, reachable_stroke)
from bowden_servo_ros.core.model.truth import (  # noqa: E402
    design_parameters, TruthParameters, TruthPlant)

DEG = math.degrees
HEATING_LAG = 0.1   # s, the controller node's default budget (gains.heating_lag)


def hidden_device(rng, base):
    changes = {}
    for spec in ident.fitted_parameters(base):
        value = getattr(base, spec.name)
        if spec.name in ('austenite_centre_temperature', 'martensite_centre_temperature'):
            changes[spec.name] = value + rng.uniform(-8.0, 8.0)
        elif spec.name == 'angle_at_rest':
            changes[spec.name] = value + rng.uniform(-0.1, 0.1)
        else:
            changes[spec.name] = value * rng.uniform(0.7, 1.3)
    # Martensite centre below the austenite one, as in any alloy.
    if changes['martensite_centre_temperature'] > changes['austenite_centre_temperature'] - 10:
        changes['martensite_centre_temperature'] = changes['austenite_centre_temperature'] - 10
    return base.with_values(**changes)


def record(device, seed, duration, name):
    pot = Potentiometer(PotentiometerParameters(), seed=seed)
    excitation = Excitation(ExcitationConfig(duration=duration, seed=seed),
                            design_parameters(TruthParameters()))
    return ident.Record(name, *run_on(TruthPlant(device), excitation, pot))


def device_steps(design):
    """Steps across the stroke the fitted model says the device has (the limits a user would
    set from the fitted file): 15-85 % of its reachable stroke, both ways, 10 s each."""
    low, high = reachable_stroke(design)
    at = [low + f * (high - low) for f in (0.5, 0.85, 0.3, 0.7, 0.15, 0.5)]
    return Move('device steps', low + 0.15 * (high - low),
                tuple((10.0, a) for a in at), lead_in=10.0)


def step_goals(design, device, move, seed):
    """Worst overshoot and |steady-state error| (deg) of the SMC designed on ``design`` over
    ``move`` on the truth plant ``device``."""
    cfg = ControllerConfig(plant=design, heating_lag_s=HEATING_LAG)
    trace = simulate(move, make_controller('smc', cfg), params=device, seed=seed,
                     plant_factory=TruthPlant)
    rows = step_metrics(move, trace)
    return (max(DEG(r['overshoot']) for r in rows),
            max(abs(DEG(r['steady_state'])) for r in rows))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--trials', type=int, default=10)
    parser.add_argument('--seed', type=int, default=1)
    parser.add_argument('--duration', type=float, default=300.0,
                        help='s of each excitation (default: 5 minutes)')
    parser.add_argument('--json', metavar='FILE', help='write every trial as JSON')
    args = parser.parse_args(argv)
    base = TruthParameters()
    print(f'{args.trials} hidden devices, {args.duration:.0f} s excitations, load average '
          f'{os.getloadavg()[0]:.2f}')
    trials = []
    for k in range(args.trials):
        seed = args.seed + k
        rng = random.Random(seed)
        device = hidden_device(rng, base)
        train = record(device, seed, args.duration, 'train')
        held = record(device, seed + 1000, args.duration, 'held out')
        result = ident.fit([train], base)
        rows = []
        specs = {s.name: s for s in ident.fitted_parameters(base)}
        for e in result.estimates:
            true = getattr(device, e.name)
            error = (e.value - true) / abs(true)
            spec = specs[e.name]
            sd = (ident._to_z(spec, e.high) - ident._to_z(spec, e.low)) / 3.92
            z_score = ((ident._to_z(spec, e.value) - ident._to_z(spec, true)) / sd if sd > 0
                       else math.inf)
            rows.append({'name': e.name, 'true': true, 'fit': e.value, 'low': e.low,
                         'high': e.high, 'error': error, 'identifiable': e.determined,
                         'covered': e.low <= true <= e.high, 'inflation': e.inflation,
                         'z_score': z_score,
                         'half_width': e.relative_width})
        held_fit = ident.errors(result.params, [held])['held out'][0]
        held_default = ident.errors(base, [held])['held out'][0]
        fitted = design_parameters(result.params)
        move = device_steps(fitted)
        over, steady = step_goals(fitted, device, move, seed)
        over_d, steady_d = step_goals(design_parameters(base), device, move, seed)
        trial = {'seed': seed, 'fit_seconds': result.seconds,
                 'fit_cpu_seconds': result.cpu_seconds,
                 'evaluations': result.evaluations, 'fine_evaluations': result.fine_evaluations,
                 'message': result.message, 'inseparable': result.inseparable,
                 'held_out_rms_deg': DEG(held_fit), 'held_out_rms_default_deg': DEG(held_default),
                 'overshoot_deg': over, 'steady_error_deg': steady,
                 'overshoot_default_deg': over_d, 'steady_error_default_deg': steady_d,
                 'parameters': rows, 'correlated': result.correlated}
        trials.append(trial)
        ident_rows = [r for r in rows if r['identifiable']]
        print(f'\ntrial {k + 1} (seed {seed}): fit {result.seconds:.1f} s, CPU '
              f'{result.cpu_seconds:.1f} s, {result.evaluations} simulations '
              f'({result.fine_evaluations} at {result.fine_dt * 1e3:g} ms); held-out RMS '
              f'{DEG(held_fit):.3f} deg (defaults {DEG(held_default):.2f} deg)')
        for r in rows:
            print(f'  {r["name"]:36} true {r["true"]:10.4g} fit {r["fit"]:10.4g} '
                  f'({100 * r["error"]:+6.1f} %, +/-{100 * r["half_width"]:5.1f} %) '
                  f'{"in " if r["covered"] else "OUT"}'
                  f'{"  well determined" if r["identifiable"] else ""}')
        for members, inflation in result.inseparable:
            print(f'  inseparable (inflation {inflation:.3g}): {", ".join(members)}')
        print(f'  well determined: {len(ident_rows)} of {len(rows)}, worst error '
              f'{100 * max((abs(r["error"]) for r in ident_rows), default=0):.1f} %; '
              f'all: worst {100 * max(abs(r["error"]) for r in rows):.1f} %')
        print(f'  SMC from the fit on the device: overshoot {over:.2f} deg, steady error '
              f'{steady:.2f} deg (from the defaults: {over_d:.2f} / {steady_d:.2f})',
              flush=True)
    print('\n== summary ==')
    held = [t['held_out_rms_deg'] for t in trials]
    print(f'held-out RMS: worst {max(held):.3f} deg, mean {sum(held) / len(held):.3f} '
          f'(defaults: worst {max(t["held_out_rms_default_deg"] for t in trials):.2f}); '
          f'goal <= 1.0 deg: {"met" if max(held) <= 1.0 else "NOT met"}')
    ident_errors = [abs(r['error']) for t in trials for r in t['parameters']
                    if r['identifiable']]
    all_errors = [abs(r['error']) for t in trials for r in t['parameters']]
    verdict = ('NONE called identifiable' if not ident_errors else
               'met' if max(ident_errors) <= 0.10 else 'NOT met')
    print(f'well-determined parameters: {len(ident_errors)} of {len(all_errors)}, worst error '
          f'{100 * max(ident_errors, default=math.nan):.1f} %; goal within 10 %: {verdict}; '
          f'every parameter: worst {100 * max(all_errors):.1f} %, '
          f'{sum(e <= 0.10 for e in all_errors)} of {len(all_errors)} within 10 %')
    for spec in ident.fitted_parameters(TruthParameters()):
        errors = [abs(r['error']) for t in trials for r in t['parameters']
                  if r['name'] == spec.name]
        print(f'  {spec.name:36} worst {100 * max(errors):6.1f} %, median '
              f'{100 * sorted(errors)[len(errors) // 2]:6.1f} %')
    covered = [r['covered'] for t in trials for r in t['parameters']]
    covered_ident = [r['covered'] for t in trials for r in t['parameters'] if r['identifiable']]
    print(f'interval coverage (95 % intervals holding the truth): all {sum(covered)} of '
          f'{len(covered)} ({100 * sum(covered) / len(covered):.0f} %); well determined '
          f'{sum(covered_ident)} of {len(covered_ident)}'
          + (f' ({100 * sum(covered_ident) / len(covered_ident):.0f} %)' if covered_ident
             else ''))
    print(f'fit time: worst {max(t["fit_seconds"] for t in trials):.1f} s, mean '
          f'{sum(t["fit_seconds"] for t in trials) / len(trials):.1f} s for '
          f'{args.duration:.0f} s bags; goal < 60 s; CPU worst '
          f'{max(t["fit_cpu_seconds"] for t in trials):.1f} s, mean '
          f'{sum(t["fit_cpu_seconds"] for t in trials) / len(trials):.1f} s')
    over = max(t['overshoot_deg'] for t in trials)
    steady = max(t['steady_error_deg'] for t in trials)
    print(f'SMC from the fitted file on the true devices: worst overshoot {over:.2f} deg, '
          f'steady error {steady:.2f} deg; goals 1.0 / 0.5: '
          f'{"met" if over < 1.0 and steady < 0.5 else "NOT met"} (from the defaults: '
          f'{max(t["overshoot_default_deg"] for t in trials):.2f} / '
          f'{max(t["steady_error_default_deg"] for t in trials):.2f})')
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(trials, indent=1, default=float))
    return 0


if __name__ == '__main__':
    sys.exit(main())
