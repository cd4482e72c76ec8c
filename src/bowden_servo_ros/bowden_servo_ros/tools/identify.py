"""``identify``: fit the truth plant's parameters to recorded experiments (bags of `excite`).

    identify --bag DIR [--bag DIR ...] --output FILE.yaml [--holdout DIR] [--namespace NS]
             [--initial FILE.yaml] [--fix NAME ...] [--step S] [--workers N] [--plot FILE.png]

Reads ``joint_states`` (the measured angle) and ``servo/state`` (the applied duty, after the
servo's own guards, and the measured supply) of one servo from each bag, which must also hold
its ``servo/heater_command`` (a run that heated), fits `core.ident.fit`'s
parameters by bounded least squares, and prints each estimate with its 95 % interval, the pairs
the data cannot separate, the fit's RMS and largest angle error on the training bags and on
``--holdout``, and the time it took. Writes FILE.yaml for the simulator (``plant.*``) and the
controller (``model.*``): ``simulator --ros-args --params-file config/simulator.yaml
--params-file FILE.yaml``.
"""

import argparse
import math
import pathlib
import sys
import time

import numpy as np

from bowden_servo_ros.core.bags.bag import BagReader
from bowden_servo_ros.core.bags.cdr import CdrReader
from bowden_servo_ros.core.errors import BowdenServoError, ExperimentError
from bowden_servo_ros.core.ident import fit as ident
from bowden_servo_ros.core.ident.parameter_file import parameter_text, read_truth
from bowden_servo_ros.core.model.truth import TruthParameters

JOINT_STATES = 'joint_states'
SERVO_STATE = 'servo/state'
HEATER_COMMAND = 'servo/heater_command'


def namespace_of(reader, namespace):
    """The servo's namespace: the one given, or the bag's only one with joint_states."""
    if namespace is not None:
        return namespace.rstrip('/')
    found = sorted(t.name[:-len(JOINT_STATES)].rstrip('/') for t in reader.topics
                   if t.name.endswith('/' + JOINT_STATES))
    if len(found) != 1:
        raise ExperimentError(f'{reader.path}: {len(found)} servos with joint_states '
                              f'({", ".join(found) or "none"}): name one with --namespace')
    return found[0]


def joint_state_fields(data):
    """(stamp ns, names, positions) of a CDR sensor_msgs/JointState."""
    r = CdrReader(data)
    stamp, _ = r.header()
    return stamp, r.strings(), r.float64s()


def servo_state_fields(data):
    """(stamp ns, duty_applied, supply_voltage) of a CDR bowden_servo_msgs/ServoState."""
    r = CdrReader(data)
    stamp, _ = r.header()
    r.string()      # joint_name
    r.uint32()      # potentiometer_counts
    r.uint32()      # potentiometer_full_scale
    r.float64()     # position
    duty = r.float64()
    r.float64()     # duty_commanded
    return stamp, duty, r.float64()


def read_record(bag, namespace=None, joint=None):
    """A `fit.Record` from one bag: joint_states' angle, servo/state's duty and supply."""
    with BagReader(bag) as reader:
        ns = namespace_of(reader, namespace)
        joint_topic, state_topic = f'{ns}/{JOINT_STATES}', f'{ns}/{SERVO_STATE}'
        counts = {t.name: t.message_count for t in reader.topics}
        if not counts.get(f'{ns}/{HEATER_COMMAND}'):
            raise ExperimentError(f'{bag}: no {ns}/{HEATER_COMMAND} messages: a bag of a run '
                                  'that heated is needed (record one with `excite`)')
        for topic in (joint_topic, state_topic):
            if not counts.get(topic):
                raise ExperimentError(f'{bag}: no {topic} messages')
        angles, states = [], []
        for m in reader.messages(topics=[joint_topic, state_topic]):
            if m.topic == joint_topic:
                stamp, names, positions = joint_state_fields(m.data)
                name = joint or (names[0] if names else '')
                if name in names and len(positions) == len(names):
                    angles.append((stamp, positions[names.index(name)]))
            else:
                states.append(servo_state_fields(m.data))
    if not angles:
        raise ExperimentError(f'{bag}: no joint_states position of joint {joint!r}')
    t = np.array([a[0] for a in angles], dtype=float) * 1e-9
    order = np.argsort(t, kind='stable')
    t, angle = t[order], np.array([a[1] for a in angles])[order]
    keep = np.concatenate([[True], np.diff(t) > 0.0])   # a stamp twice: the first
    t, angle = t[keep], angle[keep]
    st = np.array([s[0] for s in states], dtype=float) * 1e-9
    so = np.argsort(st, kind='stable')
    duty = np.array([s[1] for s in states])[so]
    supply = np.array([s[2] for s in states])[so]
    # servo/state of the same sample as each joint_states (held: the last one at or before it)
    index = np.clip(np.searchsorted(st[so], t, side='right') - 1, 0, len(so) - 1)
    return ident.Record(pathlib.Path(bag).name, t, duty[index], supply[index], angle)


def format_estimates(result):
    """Each estimate with its 95 % interval, its start, and whether it is well determined."""
    lines = [f'  {"parameter":36} {"estimate":>11} {"95 % interval":>25} {"start":>11}']
    for e in result.estimates:
        wide = e.relative_width >= ident.DETERMINED_WIDTH
        verdict = ('well determined' if e.determined else
                   f'+/-{100 * e.relative_width:.0f} %' if wide else
                   f'inseparable (inflation {e.inflation:.2g})')
        lines.append(f'  {e.name:36} {e.value:11.5g} [{e.low:11.5g}, {e.high:11.5g}] '
                     f'{e.initial:11.5g}  {verdict}')
    return '\n'.join(lines)


def format_inseparable(result):
    """A warning per group of parameters the data cannot separate."""
    return '\n'.join(
        f'  WARNING: the data cannot separate {", ".join(members)} (variance inflation '
        f'{inflation:.2g}): only a combination of them is measured, so their values and '
        'intervals rest on the model; fix one you know (--fix) to determine the others'
        for members, inflation in result.inseparable)


def format_errors(title, errors):
    """One line per record: its RMS and (where known) largest angle error."""
    return '\n'.join(f'  {title:16} {name}: RMS {math.degrees(rms):.3f} deg'
                     + (f', max {math.degrees(worst):.3f} deg' if worst == worst else '')
                     for name, (rms, worst) in errors.items())


def build_parser():
    parser = argparse.ArgumentParser(prog='identify', description=__doc__.splitlines()[0])
    parser.add_argument('--bag', action='append', required=True, metavar='DIR',
                        help='a bag to fit (repeatable)')
    parser.add_argument('--output', required=True, metavar='FILE.yaml',
                        help='parameter file to write (plant.* and model.*)')
    parser.add_argument('--holdout', action='append', default=[], metavar='DIR',
                        help='a bag to check the fit on, not fitted (repeatable)')
    parser.add_argument('--namespace', help="the servo's namespace in the bags (default: the "
                        'only one with joint_states)')
    parser.add_argument('--joint', help='the joint in joint_states (default: the first)')
    parser.add_argument('--initial', metavar='FILE.yaml', help='start from this parameter '
                        'file (its plant.* group) instead of the shipped device')
    parser.add_argument('--fix', action='append', default=[], metavar='NAME',
                        help='hold this parameter at its start value (repeatable), e.g. one '
                        'you measured')
    parser.add_argument('--step', type=float, default=0.05, help='simulation step of the '
                        "fit's search, s (default 0.05; the refinement's is "
                        f'{ident.FINE_DT:g} s)')
    parser.add_argument('--workers', type=int, default=0, help='processes for the Jacobian '
                        '(default: one per core)')
    parser.add_argument('--plot', metavar='FILE.png', help='plot the fit against the first '
                        'bag (and the first holdout)')
    return parser


def main(argv=None):
    args = build_parser().parse_args(argv)
    try:
        started = time.perf_counter()
        initial = read_truth(args.initial) if args.initial else TruthParameters()
        records = [read_record(b, args.namespace, args.joint) for b in args.bag]
        holdouts = [read_record(b, args.namespace, args.joint) for b in args.holdout]
        read = time.perf_counter() - started
        count = len(ident.fitted_parameters(initial, args.fix))
        print(f'identify: {len(records)} bag(s), {sum(r.duration for r in records):.0f} s of '
              f'data ({read:.1f} s to read); fitting {count} parameters at a '
              f'{args.step * 1e3:g} ms step, refined at {ident.FINE_DT * 1e3:g} ms with the '
              f'{ident.EXACT_DT * 1e3:g} ms step\'s correction')
        result = ident.fit(records, initial, dt=args.step, workers=args.workers or None,
                           fixed=args.fix)
    except BowdenServoError as error:
        print(f'identify: {error}', file=sys.stderr)
        return 1
    print(format_estimates(result))
    print(f'  well determined: the 95 % half-interval under '
          f'{100 * ident.DETERMINED_WIDTH:.0f} %, a variance inflation under '
          f'{ident.INFLATION_LIMIT:g}, in no group below and not on an unset temperature '
          f'scale (the intervals count the residuals\' correlation over '
          f'{ident.HAC_WINDOW:g} s)')
    if result.inseparable:
        print(format_inseparable(result))
    if result.temperature_scale:
        print(f'  WARNING: the data cannot set the temperature scale: '
              f'{", ".join(result.temperature_scale)} move together with it (every '
              'temperature above the ambient a times as high, the capacities, conductances '
              'and steepness over a fit about as well: the angle sees the temperature only '
              'through the phase), so none of them is called well determined; fix one you '
              'know (e.g. --fix heat_transfer_coefficient) to set it')
    print(format_errors('training', {k: (result.rms[k], result.max_error[k])
                                     for k in result.rms}))
    print(format_errors('training, start', {k: (v, math.nan)
                                            for k, v in result.initial_rms.items()}))
    if holdouts:
        print(format_errors('holdout', ident.errors(result.params, holdouts)))
        print(format_errors('holdout, start', ident.errors(initial, holdouts)))
    print(f'  fit time {result.seconds:.1f} s, CPU {result.cpu_seconds:.1f} s '
          f'({result.evaluations} simulations; {result.message})')
    text = parameter_text(result.params, [
        f'Fitted by identify from {", ".join(args.bag)}',
        f'training RMS ' + ', '.join(f'{math.degrees(v):.3f} deg' for v in result.rms.values()),
        'plant.*: the simulator; model.*: the controller (design_parameters of plant.*)'])
    pathlib.Path(args.output).write_text(text)
    print(f'parameters: {args.output}')
    if args.plot:
        from bowden_servo_ros.tools.plots import plot_fit
        # At the step of the RMS printed above (`errors`), so that the figure shows those.
        png = plot_fit(args.plot, result.params, records[0], holdouts[0] if holdouts else None,
                       ident.EXACT_DT)
        print(f'plot: {png}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
