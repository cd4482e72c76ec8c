"""``analyse_bag``: tracking figures and a Fig. 12-style plot from a recorded bag.

    analyse_bag BAG [--namespace NS] [--output DIR] [--no-progress]

Reads ``<ns>/controller/state`` and, when the bag holds the simulator's ground truth,
``<ns>/simulator/truth``, over the stretch ``<ns>/joint_command`` was sent; prints the
figures of each step (settling, overshoot, steady-state error, chattering, energy) and of the
whole run, and writes ``<bag name>.png``.
"""

import argparse
import os
import pathlib
import sys

from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState

from bowden_servo_msgs.msg import (ControllerState, ControllerStateArray, PlantTruth,
                                   PlantTruthArray, ServoState, ServoStateArray)

from bowden_servo_ros.core.control import metrics
from bowden_servo_ros.core.bags.bag import BagReader
from bowden_servo_ros.core.errors import BowdenServoError
from bowden_servo_ros.ros.conversions import time_to_ns, time_to_seconds
from bowden_servo_ros.tools.analysis import format_figures, run_figures, step_figures, Trace


# The array type of a node serving several joints, and the field holding its entries.
_ARRAYS = {ControllerState: (ControllerStateArray, 'joints'),
           PlantTruth: (PlantTruthArray, 'joints'), ServoState: (ServoStateArray, 'servos')}


def read_run(bag, namespace='', progress=False, joint=None):
    """ControllerState, PlantTruth and ServoState messages of ``namespace``, in time order.

    From a node serving several joints (the array types) the entries of ``joint`` are taken,
    of the first joint if None.

    When the bag holds ``<ns>/joint_command``, only the commanded stretch counts
    (`metrics.commanded`), judged by the commands' stamps, or their times in the bag when
    unstamped.
    """
    ns = namespace.rstrip('/')
    command_topic = f'{ns}/joint_command'
    wanted = {f'{ns}/controller/state': ControllerState, f'{ns}/simulator/truth': PlantTruth,
              f'{ns}/servo/state': ServoState}
    taken = {ControllerState: [], PlantTruth: [], ServoState: []}
    command_stamps = []
    with BagReader(bag) as reader:
        total = sum(t.message_count for t in reader.topics if t.name in wanted)
        bar = None
        if progress:
            from tqdm import tqdm
            bar = tqdm(total=total, unit='msg', desc=pathlib.Path(bag).name, file=sys.stderr)
        types = {t.name: t.type for t in reader.topics}
        arrays = {name: _ARRAYS[cls] for name, cls in wanted.items()
                  if types.get(name, '').endswith('Array')}
        for m in reader.messages(topics=[*wanted, command_topic]):
            if m.topic == command_topic:
                command_stamps.append(time_to_ns(
                    deserialize_message(m.data, JointState).header.stamp) or m.log_time)
                continue
            if m.topic in arrays:
                array_type, field = arrays[m.topic]
                entries = getattr(deserialize_message(m.data, array_type), field)
                joint = joint or (entries[0].joint_name if entries else None)
                msg = next((e for e in entries if e.joint_name == joint), None)
                if msg is None:
                    continue
            else:
                msg = deserialize_message(m.data, wanted[m.topic])
            taken[wanted[m.topic]].append(msg)
            if bar is not None:
                bar.update(1)
        if bar is not None:
            bar.close()

    def in_stretch(messages):
        keep = metrics.commanded([time_to_ns(m.header.stamp) for m in messages], command_stamps)
        return [m for m, k in zip(messages, keep) if k]
    return tuple(in_stretch(taken[t]) for t in (ControllerState, PlantTruth, ServoState))


def main(argv=None):
    parser = argparse.ArgumentParser(prog='analyse_bag', description=__doc__.splitlines()[0])
    parser.add_argument('bag', help='a bag directory or an .mcap file')
    parser.add_argument('--namespace', default='', help="the servo's namespace in the bag")
    parser.add_argument('--output', default='.', help='directory for the PNG')
    parser.add_argument('--joint', help='of a many-joint bag, the joint to analyse '
                        '(default: the first)')
    parser.add_argument('--no-progress', action='store_true')
    args = parser.parse_args(argv)
    try:
        control, truth, servo = read_run(args.bag, args.namespace,
                                         progress=not args.no_progress and sys.stderr.isatty(),
                                         joint=args.joint)
    except BowdenServoError as error:
        print(f'analyse_bag: {error}', file=sys.stderr)
        return 1
    if len(control) < 10:
        print(f'analyse_bag: {args.bag} holds {len(control)} controller/state messages under '
              f'namespace {args.namespace!r}: nothing to analyse', file=sys.stderr)
        return 1
    trace = Trace.of(control, truth, servo_states=servo)
    print(format_figures(step_figures(trace), run_figures(trace), trace.power_estimated))
    from bowden_servo_ros.tools.plots import plot_run
    output = pathlib.Path(args.output)
    output.mkdir(parents=True, exist_ok=True)
    png = plot_run(output / (pathlib.Path(args.bag).stem + '.png'), control, truth,
                   time_to_seconds(control[0].header.stamp))
    print(f'plot: {os.path.abspath(png)}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
