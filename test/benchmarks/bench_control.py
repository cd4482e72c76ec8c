"""Benchmark (prints numbers, not a test): SMC vs PID vs the bang-bang limit on the paper's device.

The controller reads the simulated potentiometer (12 bit over 340 deg, 0.5 count noise) at
200 Hz; the plant runs at 1 kHz. Figures per move: 2 % settling time up and down (and its ratio
to the bang-bang limit from the same plant state), overshoot, steady-state error of the true
angle, RMS and max tracking error, duty total variation per second, heating energy. Then the
closed-loop bandwidth (the paper's 70 % swing measure: the first frequency, scanning upward,
where the swing falls below 70 %, with the phase lag beside it) and robustness on perturbed
plants. The controllers: SMC, PID+FF (the PID with the SMC's reference feed-forward and turn
anticipation: the fair baseline) and the PID without it.

The controllers are designed on the design model (``design_parameters`` of the truth plant's
defaults) and, with ``--plant truth`` (the default once core/model/truth.py exists), run on
the truth plant; ``--plant lumped`` runs them on the design model itself, as before.

Usage: ``bench_control.py [--quick] [--plants N] [--seed S] [--alpha A] [--observer W]
[--delay N] [--plant truth|lumped]`` (N control periods of transport between a measurement
and its duty).
"""

import argparse
from dataclasses import replace
import math
import pathlib
import random
import sys
import time

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1] / 'src/bowden_servo_ros'))

from bowden_servo_ros.core.control import metrics  # noqa: E402
from bowden_servo_ros.core.control.closed_loop import simulate, step_metrics  # noqa: E402
from bowden_servo_ros.core.control.laws import ControllerConfig, make_controller  # noqa: E402
from bowden_servo_ros.core.control.moves import Move, sine_move, standard_moves  # noqa: E402
from bowden_servo_ros.core.model.plant import PlantParameters, SmaServoPlant  # noqa: E402

try:   # the truth plant (issue 11 parts 2-3)
    from bowden_servo_ros.core.model.truth import (  # noqa: E402
        TruthParameters, TruthPlant, design_parameters)
except ImportError:
    TruthParameters = TruthPlant = design_parameters = None

RATED_TORQUE = 49e-3          # N m, the paper's output torque with no antagonist
OPEN_LOOP_PAPER = 0.10        # Hz, the paper's open-loop 70 % figure for the tube
DEG = math.degrees


COMMAND_DELAY = [0]   # control periods of transport (--delay); a list so main can set it
# The plant the controllers run on (--plant): its parameters and factory; main sets them.
PLANT = {'name': 'lumped', 'params': PlantParameters(), 'factory': SmaServoPlant}
# name -> (law, reference feed-forward)
LAWS = {'smc': ('smc', True), 'pid+ff': ('pid', True), 'pid': ('pid', False)}


def run(move, controller, params=None, **options):
    """`simulate` with the transport delay and the plant of this run."""
    return simulate(move, controller, command_delay=COMMAND_DELAY[0],
                    params=params or PLANT['params'], plant_factory=PLANT['factory'],
                    **options)


def controller(name, cfg):
    law, feedforward = LAWS[name]
    return make_controller(law, replace(cfg, reference_feedforward=feedforward))


def _fmt(value, digits=2):
    return 'nan' if not math.isfinite(value) else f'{value:.{digits}f}'


def move_figures(move, trace):
    """Scored figures of one run (deg, s, J)."""
    m = trace.window(move.lead_in, move.duration)
    t, r, a = trace.times[m], trace.reference[m], trace.angle[m]
    fig = {
        'rms': DEG(metrics.rms_error(r, a)),
        'max': DEG(metrics.max_error(r, a)),
        'tv': metrics.duty_variation_rate(t, trace.duty[m]),
        'energy': metrics.heating_energy(t, trace.power[m]),
        'rows': [],
    }
    if not move.is_sine:
        fig['rows'] = step_metrics(move, trace)
    return fig


def summarise_steps(rows):
    """Worst figures per direction: settling (s), ratio to the limit, overshoot, error (deg)."""
    out = {}
    for direction in ('up', 'down'):
        sel = [r for r in rows if r['direction'] == direction]
        if not sel:
            continue
        settle = [r['settling'] for r in sel]
        ratios = [r['settling'] / r['limit'] if r['limit'] and math.isfinite(r['limit'])
                  else math.nan for r in sel]
        out[direction] = {
            'settle': max(settle) if all(map(math.isfinite, settle)) else math.nan,
            'ratio': max(ratios) if all(map(math.isfinite, ratios)) else math.nan,
            'limit': max(r['limit'] for r in sel),
            'unsettled': sum(not math.isfinite(s) for s in settle),
        }
    out['overshoot'] = DEG(max(r['overshoot'] for r in rows))
    out['steady'] = DEG(max(abs(r['steady_state']) for r in rows))
    return out


def bench_moves(cfg, seed):
    print(f'== moves on the nominal device (tube, 10 V, 22 degC), {PLANT["name"]} plant ==')
    print('settle = worst 2 % settling time s (x = worst ratio to the bang-bang limit from the '
          'same state, ! = n segments never settled); ov, ss = worst overshoot and |steady-state '
          'error| deg; rms, max deg; tv = duty variation 1/s; E = heating energy J')
    results = {}
    for move in standard_moves():
        names = tuple(LAWS) + (() if move.is_sine else ('bangbang',))
        for name in names:
            ctl = 'bangbang' if name == 'bangbang' else controller(name, cfg)
            trace = run(move, ctl, seed=seed, limits=(name != 'bangbang'
                                                           and not move.is_sine))
            fig = move_figures(move, trace)
            results[(move.name, name)] = fig
            line = f'{move.name:24} {name:8} rms {fig["rms"]:5.2f} max {fig["max"]:5.2f} ' \
                   f'tv {fig["tv"]:5.2f} E {fig["energy"]:5.0f}'
            if fig['rows']:
                s = summarise_steps(fig['rows'])
                fig['summary'] = s
                for direction in ('up', 'down'):
                    if direction in s:
                        d = s[direction]
                        bang = ' ' * 7 if name == 'bangbang' else f' x{_fmt(d["ratio"], 1):>5}'
                        flag = f'!{d["unsettled"]}' if d['unsettled'] else '  '
                        line += f' | {direction:4} {_fmt(d["settle"]):>5}{bang}{flag}'
                line += f' | ov {s["overshoot"]:4.2f} ss {s["steady"]:4.2f}'
            print(line, flush=True)
    return results


def check_goals(results):
    print('\n== goals ==')
    steps = [k for k in results if 'summary' in results[k] and k[1] != 'bangbang']
    for name in LAWS:
        mine = [results[k]['summary'] for k in steps if k[1] == name]
        ov = max(s['overshoot'] for s in mine)
        ss = max(s['steady'] for s in mine)
        ratios = [s[d]['ratio'] for s in mine for d in ('up', 'down') if d in s]
        worst = max(ratios) if all(map(math.isfinite, ratios)) else math.nan
        ok = sum(1 for r in ratios if math.isfinite(r) and r <= 1.3)
        print(f'{name}: overshoot < 1 deg: {ov:.2f} -> {"met" if ov < 1.0 else "NOT met"}; '
              f'steady-state < 0.5 deg: {ss:.2f} -> {"met" if ss < 0.5 else "NOT met"}; '
              f'settling <= 1.3x limit: {ok}/{len(ratios)} directions, worst x{_fmt(worst, 1)} '
              f'-> {"met" if ok == len(ratios) else "NOT met"}')
    for move in standard_moves():
        if move.is_sine:
            smc = results[(move.name, 'smc')]['rms']
            for base in ('pid+ff', 'pid'):
                pid = results[(move.name, base)]['rms']
                gain = 1.0 - smc / pid
                print(f'{move.name}: RMS smc {smc:.2f} vs {base} {pid:.2f} deg: '
                      f'{100 * gain:.0f} % lower -> {"met" if gain >= 0.25 else "NOT met"} '
                      f'(goal 25 %)')


def response(cfg, name, frequency, seed):
    """`metrics.FrequencyPoint` of a +/-20 deg sine at ``frequency`` Hz, last two periods."""
    move = sine_move(frequency, cycles=4.0)
    trace = run(move, controller(name, cfg), seed=seed)
    t0 = move.duration - 2.0 / frequency
    m = trace.window(t0, move.duration)
    return metrics.frequency_response(trace.times[m], trace.angle[m], trace.reference[m],
                                      frequency)


def bandwidth(cfg, name, seed, step):
    """Scan upward from 0.03 Hz by factors of ``step`` to the first swing below 70 %;
    returns (`metrics.Bandwidth`, the points measured)."""
    points, f = [], 0.03
    while f <= 1.0 + 1e-9:
        points.append(response(cfg, name, f, seed))
        if points[-1].swing < 0.7:
            break
        f *= step
    return metrics.bandwidth_scan(points), points


def open_loop_figure():
    """The model's own open-loop 70 % frequency (characterisation module), else the paper's."""
    try:
        from bowden_servo_ros.core.model.characterisation import tracking_frequency
        return tracking_frequency(PLANT['params'], iterations=4).frequency, 'model'
    except Exception as error:  # another engineer's module: do not let it stop the bench
        return OPEN_LOOP_PAPER, f'paper ({type(error).__name__})'


def bench_bandwidth(cfg, seed, quick):
    print('\n== closed-loop bandwidth (first frequency, scanning upward, where the swing of a '
          '+/-20 deg sine falls below 70 %; phase lag of the fundamental beside it) ==')
    step = 1.5 if quick else 1.25
    open_loop, source = open_loop_figure()
    print(f'open loop: {open_loop:.3f} Hz ({source}); goal >= 2x = {2 * open_loop:.3f} Hz')
    for name in LAWS:
        bw, points = bandwidth(cfg, name, seed, step)
        scan = ', '.join(f'{p.frequency:.3g} Hz {p.swing:.2f}/{DEG(p.phase_lag):.0f} deg'
                         for p in points)
        verdict = 'met' if math.isfinite(bw.frequency) and bw.frequency >= 2 * open_loop \
            else 'NOT met'
        print(f'{name}: {_fmt(bw.frequency, 3)} Hz ({_fmt(bw.frequency / open_loop, 1)}x open '
              f'loop), phase lag {_fmt(DEG(bw.phase_lag), 0)} deg -> {verdict}')
        print(f'   scan (swing/lag): {scan}')
    print('limit: every reversal of the sine needs the temperature to cross the hysteresis gap '
          '(C_A - C_M) before the angle moves back; at the top the gap is crossed by passive '
          'cooling, so the swing is cut as soon as a half period is comparable with that time')


def perturbed(rng, base):
    """One plant with the parameters drawn as issue 3 asks."""
    def scale():
        return rng.uniform(0.7, 1.3)
    r = scale()
    return base.with_values(
        heat_transfer_coefficient=base.heat_transfer_coefficient * scale(),
        latent_heat=base.latent_heat * scale(),
        wire_density=base.wire_density * scale(),
        tube_density=base.tube_density * scale(),
        effective_mass=base.effective_mass * scale(),
        resistivity_martensite=base.resistivity_martensite * r,
        resistivity_austenite=base.resistivity_austenite * r,
        ambient_temperature=rng.uniform(10.0, 40.0),
        supply_voltage=rng.uniform(8.0, 12.0),
        load_torque=rng.uniform(0.0, 0.2 * RATED_TORQUE))


ROBUST_STEPS = Move('robustness steps', 0.0, tuple(
    (7.0, math.radians(a)) for a in (15.0, -15.0, 5.0, 0.0)), lead_in=10.0)
ROBUST_SINE = sine_move(0.1, cycles=2.0)


def robust_run(cfg, name, params, seed):
    """RMS (deg) over steps + sine, worst hold peak-to-peak and steady error (deg)."""
    steps = run(ROBUST_STEPS, controller(name, cfg), params=params, seed=seed)
    sine = run(ROBUST_SINE, controller(name, cfg), params=params, seed=seed)
    sq, n = 0.0, 0
    for move, trace in ((ROBUST_STEPS, steps), (ROBUST_SINE, sine)):
        m = trace.window(move.lead_in, move.duration)
        sq += float(((trace.angle[m] - trace.reference[m]) ** 2).sum())
        n += int(m.sum())
    cycle, steady = 0.0, 0.0
    for t0, t1, _, target in ROBUST_STEPS.segment_bounds():
        m = steps.window(t0, t1)
        tail = steps.window(t1 - 3.0, t1)
        around = steps.angle[tail].min() < target < steps.angle[tail].max()
        if around:   # a slow one-sided approach is not a limit cycle
            cycle = max(cycle, DEG(metrics.limit_cycle_amplitude(steps.times[m],
                                                                 steps.angle[m])))
        steady = max(steady, abs(DEG(metrics.steady_state_error(steps.times[m], steps.angle[m],
                                                                target))))
    return DEG(math.sqrt(sq / n)), cycle, steady


def bench_robustness(cfg, plants, seed):
    print(f'\n== robustness: {plants} perturbed plants (h, latent heat, masses, resistance '
          f'+/-30 %; ambient 10-40 degC; supply 8-12 V; load 0-20 % of 49 N mm), controllers '
          'tuned for the nominal plant ==')
    rng = random.Random(seed)
    base = PLANT['params']
    nominal = {name: robust_run(cfg, name, base, seed)[0] for name in LAWS}
    draws = [perturbed(rng, base) for _ in range(plants)]
    for name in LAWS:
        stable, ratios, worst = 0, [], None
        for i, params in enumerate(draws):
            rms, cycle, steady = robust_run(cfg, name, params, seed + i)
            ok = math.isfinite(rms) and cycle <= 1.0 and steady <= 1.0
            stable += ok
            ratios.append(rms / nominal[name])
            if worst is None or rms > worst[0]:
                worst = (rms, cycle, steady, params)
        ratios.sort()
        median = ratios[len(ratios) // 2]
        print(f'{name}: stable, no limit cycle above 1 deg about the target, steady error '
              f'<= 1 deg 7 s after each step: '
              f'{stable}/{plants}; RMS vs nominal ({nominal[name]:.2f} deg): median '
              f'x{median:.2f}, worst x{ratios[-1]:.2f}')
        rms, cycle, steady, p = worst
        print(f'   worst plant: rms {rms:.2f} deg, hold p-p {cycle:.2f} deg, steady {steady:.2f} '
              f'deg (h {p.heat_transfer_coefficient:.0f} W/m2K, ambient '
              f'{p.ambient_temperature:.1f} degC, {p.supply_voltage:.1f} V, load '
              f'{1e3 * p.load_torque:.1f} N mm)')


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--quick', action='store_true', help='fewer plants and bisections')
    parser.add_argument('--plants', type=int, default=None, help='robustness plants (30)')
    parser.add_argument('--seed', type=int, default=1)
    parser.add_argument('--alpha', type=float, default=0.0,
                        help='sliding bandwidth, 1/s (0: the LPV design)')
    parser.add_argument('--observer', type=float, default=0.0,
                        help='observer bandwidth, rad/s (0: the LPV design)')
    parser.add_argument('--delay', type=int, default=0,
                        help='control periods of transport between a measurement and its duty')
    parser.add_argument('--plant', choices=('truth', 'lumped'),
                        default='truth' if TruthPlant else 'lumped',
                        help='the plant the controllers run on (designed on the design model)')
    args = parser.parse_args(argv)
    if args.plant == 'truth':
        if TruthPlant is None:
            parser.error('--plant truth: core/model/truth.py is not there')
        truth = TruthParameters()
        PLANT.update(name='truth', params=truth, factory=TruthPlant)
        design = design_parameters(truth)
    else:
        design = PlantParameters()
    plants = args.plants or (8 if args.quick else 30)
    if args.delay < 0:
        parser.error('--delay must be >= 0 control periods')
    COMMAND_DELAY[0] = args.delay
    start = time.monotonic()
    cfg = ControllerConfig(plant=design, sliding_bandwidth_rad_s=args.alpha,
                           observer_bandwidth_rad_s=args.observer)
    smc = make_controller('smc', cfg)
    alpha, reaching = smc.design.surface_slopes(COMMAND_DELAY[0] * smc.design.control_period)
    print(f'SMC: alpha {args.alpha or alpha:.2f} 1/s, reaching {reaching:.1f} 1/s beyond '
          f'{math.degrees(smc.knee):.2f} deg (at {COMMAND_DELAY[0]} periods of latency), gamma '
          f'{smc.gamma:.1f} 1/s, k {smc.gain:.3f} W/(rad/s), observer '
          f'{smc.observer_bandwidth:.1f} rad/s (fast {smc.fast_observer.bandwidth:.0f}); '
          f'PID: Kp {smc.design.pid_kp:.1f} W/rad, '
          f'Ti {smc.design.pid_ti:.3f} s, Td {smc.design.pid_td:.4f} s\n')
    results = bench_moves(cfg, args.seed)
    check_goals(results)
    bench_bandwidth(cfg, args.seed, args.quick)
    bench_robustness(cfg, plants, args.seed)
    print(f'\n({time.monotonic() - start:.0f} s)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
