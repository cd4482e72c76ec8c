"""``characterise``: the paper's open-loop characterisation (Figs. 9 and 10) in simulation.

Runs `bowden_servo_ros.core.model.characterisation` on the tube and the bare wire, prints the
results beside the paper's figures and writes the two figures' analogues as PNG files::

    characterise [--output DIR] [--quick] [--no-progress] [--set NAME=VALUE ...] [--json FILE]

The plant is the truth plant (`TruthParameters` defaults); ``--json FILE`` writes the figures'
numbers: ``fig9_tube_hz``, ``fig9_bare_hz``, ``fig10_crossover_v``, ``fig10`` (a list of
``{supply_v, tube_cycle_s, bare_cycle_s}``, null where no cycle completes),
``hysteresis_return_point_error`` and ``step_cycle_5v_s`` (the tube at the paper's 5 V).
"""

import argparse
from dataclasses import fields
import json
import math
import os
import sys

from bowden_servo_ros.core.model import characterisation as ch
from bowden_servo_ros.core.errors import BowdenServoError, ParameterError
from bowden_servo_ros.core.model.truth import TruthParameters

LABELS = {'tube': 'Bowden tube', 'bare': 'bare wire'}
FIGURE_9 = 'fig9_sine_tracking.png'
FIGURE_10 = 'fig10_cycle_time.png'


def parse_assignment(text):
    """Turn ``NAME=VALUE`` into a (name, value) pair typed like the PlantParameters field."""
    name, sep, value = text.partition('=')
    kinds = {f.name: f.type for f in fields(TruthParameters)}
    if not sep or name not in kinds:
        raise argparse.ArgumentTypeError(
            f'{text!r}: expected NAME=VALUE with NAME one of {", ".join(sorted(kinds))}')
    if kinds[name] in (bool, 'bool'):
        if value.lower() not in ('true', 'false', '1', '0'):
            raise argparse.ArgumentTypeError(f'{text!r}: {name} takes true or false')
        return name, value.lower() in ('true', '1')
    try:
        return name, float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f'{text!r}: {value!r} is not a number') from None


def build_parser():
    parser = argparse.ArgumentParser(
        prog='characterise',
        description='Simulate the open-loop sine-tracking (Fig. 9) and step-cycle (Fig. 10) '
                    'experiments of the Bowden-tube SMA servo, tube against bare wire.')
    parser.add_argument('--output', default='characterisation',
                        help='directory for the PNG plots (default: ./characterisation)')
    parser.add_argument('--quick', action='store_true',
                        help='few points and shorter settling: seconds, for tests')
    parser.add_argument('--no-progress', action='store_true',
                        help='no progress bar (it is off anyway when stderr is not a tty)')
    parser.add_argument('--set', dest='changes', action='append', default=[],
                        type=parse_assignment, metavar='NAME=VALUE',
                        help='change a plant parameter (SI units, degC), repeatable; '
                             'has_tube and supply_voltage are set by each experiment')
    parser.add_argument('--json', metavar='FILE', default=None,
                        help='also write the numbers as JSON to FILE')
    return parser


def _seconds(value):
    return f'{value:7.2f}' if math.isfinite(value) else ' no cycle'


def _percent(value):
    return f'{100.0 * value:+5.1f} %' if math.isfinite(value) else '    --'


def report(result):
    """Format the result as text: tables beside the paper's figures."""
    lines = []
    level = result.settings.reference_frequency
    lines.append('Open-loop sine tracking (Fig. 9): power sine from 0 to 2 h A_s (T_c - T_inf), '
                 'T_c the band middle;')
    lines.append(f'frequency where the angle swing falls to 70 % of its swing at {level} Hz '
                 f'({result.settings.sine_voltage:g} V supply)')
    lines.append(f'  {"":12} {"model":>9} {"paper":>9} {"model/paper":>12} {"T range, degC":>17}')
    for name in ch.CONFIGURATIONS:
        tracking = result.tracking[name]
        paper = ch.PAPER_TRACKING_FREQUENCY[name]
        ref = tracking.reference
        lines.append(f'  {LABELS[name]:12} {tracking.frequency:7.4f}Hz {paper:7.3f}Hz '
                     f'{tracking.frequency / paper:12.2f} '
                     f'{ref.temperature_min:8.1f}..{ref.temperature_max:5.1f}')
    paper_ratio = ch.PAPER_TRACKING_FREQUENCY['tube'] / ch.PAPER_TRACKING_FREQUENCY['bare']
    lines.append(f'  {"tube / bare":12} {result.tracking_ratio:9.3f} {paper_ratio:9.3f}')
    lines.append('')
    cycles = result.cycles
    lines.append('Step cycle time (Fig. 10): full heat until 90 % of the stroke, off until back '
                 'to 10 %; periodic cycle')
    lines.append(f'  {"V":>5} {"tube, s":>9} {"bare, s":>9} {"tube ahead":>11}')
    for tube, bare, advantage in zip(cycles.tube, cycles.bare, cycles.advantages()):
        lines.append(f'  {tube.voltage:5.1f} {_seconds(tube.cycle_time):>9} '
                     f'{_seconds(bare.cycle_time):>9} {_percent(advantage):>11}')
    lines.append(f'  crossover: model {cycles.crossover_voltage:.2f} V, paper about '
                 f'{ch.PAPER_CROSSOVER_VOLTAGE:.0f} V')
    lines.append(f'  tube ahead from {cycles.crossover_voltage + cycles.advantage_margin:.1f} V '
                 f'(mean): model {_percent(cycles.advantage).strip()}, paper about '
                 f'{100 * ch.PAPER_CYCLE_ADVANTAGE:.0f} %')
    five = ch.step_cycle(ch.configurations(result.params)['tube'], 5.0)
    lines.append(f'  tube at the paper\'s 5 V: cycle {_seconds(five.cycle_time).strip()} s '
                 f'(heating {five.heating_time:.2f} s, cooling {five.cooling_time:.2f} s)')
    if math.isfinite(cycles.crossover_voltage):
        at = ', '.join(f'{ch.crossover_at_duty(cycles.crossover_voltage, d):.2f} V at {d:g}'
                       for d in (0.8, 0.6, 0.4))
        needed = (cycles.crossover_voltage / ch.PAPER_CROSSOVER_VOLTAGE) ** 2
        lines.append(f'  drive: full duty; at duty d, {ch.STEP_DUTY_SENSITIVITY}:')
        lines.append(f'    {at}; the paper\'s {ch.PAPER_CROSSOVER_VOLTAGE:.0f} V at '
                     f'd = {needed:.2f}')
    lines.append('')
    error = ch.hysteresis_return_point_error(result.params)
    lines.append(f'Return-point memory: xi drift over ten C_A..C_A+0.5 K cycles {error:+.2e}')
    return '\n'.join(lines)


def _finite(value):
    return value if math.isfinite(value) else None


def summary(result):
    """The numbers ``--json`` writes (module docstring)."""
    cycles = result.cycles
    five = ch.step_cycle(ch.configurations(result.params)['tube'], 5.0)
    return {
        'fig9_tube_hz': _finite(result.tracking['tube'].frequency),
        'fig9_bare_hz': _finite(result.tracking['bare'].frequency),
        'fig10_crossover_v': _finite(cycles.crossover_voltage),
        'fig10': [{'supply_v': t.voltage, 'tube_cycle_s': _finite(t.cycle_time),
                   'bare_cycle_s': _finite(b.cycle_time)}
                  for t, b in zip(cycles.tube, cycles.bare)],
        'hysteresis_return_point_error': ch.hysteresis_return_point_error(result.params),
        'step_cycle_5v_s': _finite(five.cycle_time),
    }


def write_figures(result, directory):
    """Write the analogues of Figs. 9 and 10 as PNG files; return their paths."""
    import matplotlib
    matplotlib.use('Agg')
    from matplotlib import pyplot

    os.makedirs(directory, exist_ok=True)
    colours = {'tube': 'tab:blue', 'bare': 'tab:orange'}
    figure, (sweep, traces) = pyplot.subplots(1, 2, figsize=(11, 4.2))
    for name in ch.CONFIGURATIONS:
        tracking = result.tracking[name]
        sweep.semilogx([r.frequency for r in tracking.responses],
                       [tracking.ratio(r) for r in tracking.responses], 'o-', ms=3,
                       color=colours[name], label=f'{LABELS[name]}: {tracking.frequency:.3f} Hz')
        sweep.axvline(ch.PAPER_TRACKING_FREQUENCY[name], color=colours[name], ls=':', lw=1)
        trace = result.traces[name].trace
        traces.plot([t for t, _, _ in trace], [math.degrees(a) for _, a, _ in trace],
                    color=colours[name], label=LABELS[name])
    drive = traces.twinx()
    trace = result.traces['tube'].trace
    peak = max(p for _, _, p in trace) or 1.0
    drive.plot([t for t, _, _ in trace], [p / peak for _, _, p in trace], color='grey', lw=1,
               ls='--')
    drive.set_ylabel('heating power / peak (dashed)')
    drive.set_ylim(-0.05, 1.6)
    sweep.axhline(ch.TRACKING_LEVEL, color='grey', ls='--', lw=1)
    sweep.set_xlabel('heating sine frequency, Hz')
    sweep.set_ylabel('angle swing / low-frequency swing')
    sweep.set_title('Open-loop sine tracking (dotted: paper 0.1 / 0.08 Hz)')
    sweep.legend()
    sweep.grid(True, which='both', alpha=0.3)
    frequency = result.settings.trace_frequency
    traces.set_xlabel('time in one period, s')
    traces.set_ylabel('rocker angle, deg')
    traces.set_title(f'Periodic response at {frequency} Hz')
    traces.legend()
    traces.grid(True, alpha=0.3)
    figure.tight_layout()
    path_9 = os.path.join(directory, FIGURE_9)
    figure.savefig(path_9, dpi=110)
    pyplot.close(figure)

    figure, axes = pyplot.subplots(figsize=(6.5, 4.2))
    cycles = result.cycles
    for name, runs in (('tube', cycles.tube), ('bare', cycles.bare)):
        done = [r for r in runs if r.completed]
        axes.plot([r.voltage for r in done], [r.cycle_time for r in done], 'o-', ms=3,
                  color=colours[name], label=LABELS[name])
    if math.isfinite(cycles.crossover_voltage):
        axes.axvline(cycles.crossover_voltage, color='grey', ls='--', lw=1,
                     label=f'model crossover {cycles.crossover_voltage:.1f} V')
    axes.axvline(ch.PAPER_CROSSOVER_VOLTAGE, color='black', ls=':', lw=1,
                 label='paper crossover ~9 V')
    missing = [r.voltage for r in cycles.tube if not r.completed]
    if missing:
        axes.axvspan(min(missing) - 0.25, max(missing) + 0.25, color='tab:blue', alpha=0.1,
                     label='tube: no cycle (too little power)')
    axes.set_xlabel('supply voltage, V')
    axes.set_ylabel('step cycle time, s')
    axes.set_title('Open-loop step cycle: heat to 90 %, cool to 10 % of stroke')
    axes.set_ylim(bottom=0.0)
    axes.legend()
    axes.grid(True, alpha=0.3)
    figure.tight_layout()
    path_10 = os.path.join(directory, FIGURE_10)
    figure.savefig(path_10, dpi=110)
    pyplot.close(figure)
    return path_9, path_10


def main(argv=None):
    """Entry point of ``characterise``; returns the exit status."""
    args = build_parser().parse_args(argv)
    try:
        params = TruthParameters().with_values(**dict(args.changes))
    except (ParameterError, TypeError) as error:
        print(f'characterise: {error}', file=sys.stderr)
        return 2
    settings = ch.QUICK if args.quick else ch.FULL
    from tqdm import tqdm
    bar = tqdm(total=settings.run_count(), desc='characterise', unit='run', file=sys.stderr,
               disable=args.no_progress or not sys.stderr.isatty())
    try:
        result = ch.characterise(params, settings, progress=bar.update)
    except BowdenServoError as error:
        print(f'characterise: {error}', file=sys.stderr)
        return 1
    finally:
        bar.close()
    print(report(result))
    if args.json:
        with open(args.json, 'w', encoding='utf-8') as stream:
            json.dump(summary(result), stream, indent=2)
        print(f'wrote {args.json}')
    for path in write_figures(result, args.output):
        print(f'wrote {path}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
