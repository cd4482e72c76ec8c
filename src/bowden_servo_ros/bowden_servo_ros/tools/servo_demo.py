"""``servo_demo``: the main job. Brings up the simulated servo and drives it like Fig. 12.

Starts the `simulator` and `controller` executables as processes (with their YAML files from
the package's share directory), sends a sequence of moves on ``joint_command`` with a
progress bar, records what the servo did, and prints the tracking figures and the path of the
PNG plot::

    servo_demo [--time-scale 4] [--output DIR] [--namespace NS]
"""

import argparse
import math
import os
import pathlib
import signal
import subprocess
import sys
import time

from ament_index_python.packages import get_package_prefix, get_package_share_directory
import rclpy
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import JointState

from bowden_servo_msgs.msg import ControllerState, PlantTruth

from bowden_servo_ros.core import metrics
from bowden_servo_ros.core.moves import Move
from bowden_servo_ros.ros.conversions import time_to_seconds

PACKAGE = 'bowden_servo_ros'
JOINT = 'servo_joint'


def fig12_move():
    """Steps both ways across the stroke, then a slow sine: the paper's Fig. 12 kind of run."""
    deg = math.radians
    return Move('fig. 12 sequence', deg(-30.0), tuple(
        (duration, deg(r)) for duration, r in ((6.0, 0.0), (6.0, 30.0), (6.0, 10.0),
                                               (6.0, -20.0), (6.0, 20.0), (6.0, -30.0))),
        lead_in=8.0)


def start(name, namespace, *ros_args):
    share = pathlib.Path(get_package_share_directory(PACKAGE))
    exe = pathlib.Path(get_package_prefix(PACKAGE)) / 'lib' / PACKAGE / name
    argv = [str(exe), '--ros-args', '--params-file', str(share / 'config' / f'{name}.yaml'),
            '-r', f'__ns:={namespace}', *ros_args]
    return subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def stop(proc):
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
    return proc.returncode


class Run:
    """What the demo node records: samples of the servo's topics, in sim seconds."""

    def __init__(self, node, namespace):
        self.joint, self.control, self.truth = [], [], []
        node.create_subscription(
            JointState, f'{namespace}/joint_states',
            lambda m: self.joint.append((time_to_seconds(m.header.stamp), m.position[0])),
            qos_profile_sensor_data)
        node.create_subscription(ControllerState, f'{namespace}/controller/state',
                                 self.control.append, 100)
        node.create_subscription(PlantTruth, f'{namespace}/simulator/truth',
                                 self.truth.append, 100)


def figures(move, run, t0):
    """Tracking figures per step segment of ``move``; times relative to ``t0`` (sim s)."""
    times = [time_to_seconds(c.header.stamp) - t0 for c in run.control]
    truth_t = [time_to_seconds(m.header.stamp) - t0 for m in run.truth]
    rows = []
    for begin, end, previous, target in move.segment_bounds():
        seg = [i for i, t in enumerate(truth_t) if begin <= t < end]
        ctl = [i for i, t in enumerate(times) if begin <= t < end]
        if len(seg) < 10 or len(ctl) < 10:
            continue
        t = [truth_t[i] for i in seg]
        angle = [run.truth[i].position for i in seg]
        rows.append({
            'move': f'{math.degrees(previous):+.0f} -> {math.degrees(target):+.0f} deg',
            'settling_s': metrics.settling_time(t, angle, target, target - previous),
            'overshoot_deg': math.degrees(metrics.overshoot(angle, target, previous)),
            'steady_error_deg': math.degrees(metrics.steady_state_error(t, angle, target)),
            'duty_tv_per_s': metrics.duty_variation_rate([times[i] for i in ctl],
                                                         [run.control[i].duty for i in ctl]),
            'energy_j': metrics.heating_energy(t, [run.truth[i].heating_power for i in seg]),
        })
    return rows


def main(argv=None):
    parser = argparse.ArgumentParser(prog='servo_demo', description=__doc__.splitlines()[0])
    parser.add_argument('--time-scale', type=float, default=1.0,
                        help='sim seconds per wall second (default 1: real time)')
    parser.add_argument('--output', default='servo_run', help='directory for the plot')
    parser.add_argument('--namespace', default='/servo_demo')
    parser.add_argument('--no-progress', action='store_true')
    args = parser.parse_args(argv)
    if not 0.1 <= args.time_scale <= 20.0:
        parser.error('--time-scale must be in [0.1, 20]')
    sim_time = [] if args.time_scale == 1.0 else ['-p', 'use_sim_time:=true']
    procs = [start('simulator', args.namespace, '-p', f'time_scale:={args.time_scale}'),
             start('controller', args.namespace, '-p', 'command_timeout:=0.0', *sim_time)]
    rclpy.init()
    node = rclpy.create_node('servo_demo', parameter_overrides=[
        Parameter('use_sim_time', value=args.time_scale != 1.0)])
    try:
        return drive(node, args, fig12_move())
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        codes = [stop(p) for p in procs]
        if any(codes):
            for p in procs:
                sys.stderr.write(p.stderr.read())


def drive(node, args, move):
    run = Run(node, args.namespace)
    pub = node.create_publisher(JointState, f'{args.namespace}/joint_command', 10)
    deadline = time.monotonic() + 30.0
    while not (run.control and run.truth and pub.get_subscription_count()):
        if time.monotonic() > deadline:
            print('servo_demo: the simulator and controller did not come up', file=sys.stderr)
            return 1
        rclpy.spin_once(node, timeout_sec=0.05)
    clock = node.get_clock()
    t0 = clock.now().nanoseconds * 1e-9
    progress = None
    if not args.no_progress and sys.stderr.isatty():
        from tqdm import tqdm
        progress = tqdm(total=round(move.duration), unit='s', desc=move.name, file=sys.stderr)
    elapsed = 0.0
    while elapsed < move.duration:
        pub.publish(JointState(name=[JOINT], position=[move.reference(elapsed)]))
        end = time.monotonic() + 0.05 / args.time_scale
        while time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.005)
        now = clock.now().nanoseconds * 1e-9 - t0
        if progress is not None:
            progress.update(int(now) - int(elapsed))
        elapsed = now
    if progress is not None:
        progress.close()
    rows = figures(move, run, t0)
    print(f'{move.name}: simulated Bowden-tube servo, second-order sliding-mode control')
    print(f'{"move":>18} {"settle 2% s":>12} {"overshoot":>10} {"ss error":>9} '
          f'{"duty TV/s":>10} {"energy J":>9}')
    for r in rows:
        print(f'{r["move"]:>18} {r["settling_s"]:>12.2f} {r["overshoot_deg"]:>8.2f} deg '
              f'{r["steady_error_deg"]:>+6.2f} deg {r["duty_tv_per_s"]:>9.2f} '
              f'{r["energy_j"]:>9.1f}')
    output = pathlib.Path(args.output)
    output.mkdir(parents=True, exist_ok=True)
    from bowden_servo_ros.tools.plots import plot_run
    png = plot_run(output / 'run.png', run.control, run.truth, t0)
    print(f'plot: {os.path.abspath(png)}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
