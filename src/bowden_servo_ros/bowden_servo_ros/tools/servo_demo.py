"""``servo_demo``: the main job. Brings up the simulated servo and drives it like Fig. 12.

Starts the `simulator`, `controller` and `bag_recorder` executables as processes (with their
YAML files from the package's share directory), sends a sequence of moves on
``joint_command`` with a progress bar, then reads the bag back and prints the tracking
figures and the paths of the bag and of the PNG plot::

    servo_demo [--time-scale 4] [--lockstep] [--emulator] [--moves N] [--output DIR]
               [--namespace NS]
"""

import argparse
import math
import pathlib
import shutil
import signal
import subprocess
import sys
import time

from ament_index_python.packages import get_package_prefix, get_package_share_directory
import rclpy
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState

from bowden_servo_msgs.msg import ControllerState, PlantTruth

from bowden_servo_ros.core.control.moves import CommandStream, Move
from bowden_servo_ros.ros.conversions import time_from_ns, time_to_seconds
from bowden_servo_ros.tools.analyse_bag import read_run
from bowden_servo_ros.tools.analysis import format_figures, run_figures, step_figures, Trace
from bowden_servo_ros.tools.plots import plot_run

PACKAGE = 'bowden_servo_ros'
JOINT = 'servo_joint'
COMMAND_PERIOD = 0.05   # s between joint commands, as a robot's 20 Hz motion loop would send
COMMAND_LEAD = 0.1      # s that each command is sent ahead of its stamp (core.control.moves)
START_WAIT = 2.0        # wall s from the servo being up to the first command's stamp


def fig12_move(moves=None):
    """Steps both ways across the stroke: the paper's Fig. 12 kind of run (its first
    ``moves`` steps only, if given).

    8 s a step, and 10 s for the last, 50 deg of cooling to near the martensite end: on the
    truth plant it takes 5-7 s with the controller's default heating-lag budget (the tube
    cools the wire only as fast as it sheds its own heat), and a step is judged on its last
    seconds.
    """
    deg = math.radians
    steps = ((8.0, 0.0), (8.0, 30.0), (8.0, 10.0), (8.0, -20.0), (8.0, 20.0), (10.0, -30.0))
    return Move('fig. 12 sequence', deg(-30.0), tuple(
        (duration, deg(r)) for duration, r in steps[:moves]), lead_in=8.0)


def start(name, namespace, *ros_args):
    share = pathlib.Path(get_package_share_directory(PACKAGE))
    exe = pathlib.Path(get_package_prefix(PACKAGE)) / 'lib' / PACKAGE / name
    argv = [str(exe), '--ros-args', '--params-file', str(share / 'config' / f'{name}.yaml'),
            '-r', f'__ns:={namespace}', *ros_args]
    return subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def start_emulator(link):
    """The emulated microcontroller on a pty, reachable at ``link``; waits for its port."""
    exe = pathlib.Path(get_package_prefix(PACKAGE)) / 'lib' / PACKAGE / 'mcu_emulator'
    proc = subprocess.Popen([str(exe), '--link', str(link)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    proc.stdout.readline()   # the port's path: the pty exists from here on
    return proc


def stop(proc):
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
    return proc.returncode


class Run:
    """What the demo node sees live, until the run starts: enough to know the servo is up."""

    def __init__(self, node, namespace):
        self.control, self.truth = [], []
        self.node = node
        self.subscriptions = [
            node.create_subscription(ControllerState, f'{namespace}/controller/state',
                                     self.control.append, 100),
            node.create_subscription(PlantTruth, f'{namespace}/simulator/truth',
                                     self.truth.append, 100)]

    def close(self):
        """Stop listening: the bag has the run, and at a high time scale this node would
        compete with the servo's own for the CPU."""
        for sub in self.subscriptions:
            self.node.destroy_subscription(sub)


def main(argv=None):
    parser = argparse.ArgumentParser(prog='servo_demo', description=__doc__.splitlines()[0])
    parser.add_argument('--time-scale', type=float, default=1.0,
                        help='sim seconds per wall second (default 1: real time)')
    parser.add_argument('--output', default='servo_run', help='directory for the plot')
    parser.add_argument('--namespace', default='/servo_demo')
    parser.add_argument('--lockstep', action='store_true',
                        help='on sim time, the simulator steps only once the controller has '
                        'answered: a run that a replay of its bag reproduces exactly, on any '
                        'machine (--time-scale is the top speed)')
    parser.add_argument('--emulator', action='store_true',
                        help='the hardware path: mcu_emulator on a pty + hardware_interface '
                        'instead of the simulator (real time only)')
    parser.add_argument('--moves', type=int, default=6,
                        help='drive only the first N of the six steps (a quick check)')
    parser.add_argument('--no-progress', action='store_true')
    args = parser.parse_args(argv)
    if not 1 <= args.moves <= 6:
        parser.error('--moves must be in [1, 6]')
    if not 0.1 <= args.time_scale <= 20.0:
        parser.error('--time-scale must be in [0.1, 20]')
    if args.emulator and (args.time_scale != 1.0 or args.lockstep):
        parser.error('--emulator runs in real time: drop --time-scale and --lockstep')
    sim_time = args.time_scale != 1.0 or args.lockstep
    output = pathlib.Path(args.output).resolve()
    bag = output / 'bag'
    if bag.exists():
        shutil.rmtree(bag)
    output.mkdir(parents=True, exist_ok=True)
    on_sim_time = ['-p', 'use_sim_time:=true'] if sim_time else []
    if args.emulator:
        port = output / 'tty'
        procs = [start_emulator(port),
                 start('hardware_interface', args.namespace, '-p', f'port:={port}', '-p',
                       'autostart:=true')]
    else:
        procs = [start('simulator', args.namespace, '-p', f'time_scale:={args.time_scale}',
                       '-p', f'publish_clock:={str(sim_time).lower()}',
                       '-p', f'lockstep:={str(args.lockstep).lower()}')]
    procs += [start('controller', args.namespace, '-p', 'command_timeout:=0.0', *on_sim_time),
              start('bag_recorder', args.namespace, '-p', f'output:={bag}', *on_sim_time)]
    rclpy.init()
    node = rclpy.create_node('servo_demo', parameter_overrides=[
        Parameter('use_sim_time', value=sim_time)])
    try:
        status = drive(node, args, fig12_move(args.moves))
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        # The recorder first, so that its bag closes with the whole run in it.
        codes = [stop(p) for p in reversed(procs)]
        if any(codes):
            for p in procs:
                sys.stderr.write(p.stderr.read())
    if status:
        return status
    if codes[0]:
        print(f'servo_demo: the bag recorder failed (exit {codes[0]})', file=sys.stderr)
        return 1
    # The figures come from the bag, as anyone analysing the run later would get them.
    control, truth, servo = read_run(bag, args.namespace)
    # With the emulator there is no ground truth: the energy comes from servo/state and the
    # wire of the emulator's plant (the default TruthParameters, as mcu_emulator runs it).
    trace = Trace.of(control, truth, servo_states=servo)
    servo = 'emulated hardware' if args.emulator else 'simulated'
    print(f'fig. 12 sequence: {servo} Bowden-tube servo, '
          f'{control[-1].algorithm if control else "?"} control (from the bag)')
    print(format_figures(step_figures(trace), run_figures(trace), trace.power_estimated))
    png = plot_run(output / 'run.png', control, truth, trace_start(control))
    print(f'bag: {bag}')
    print(f'plot: {png}')
    return 0


def trace_start(control):
    return time_to_seconds(control[0].header.stamp) if control else 0.0


def drive(node, args, move):
    run = Run(node, args.namespace)
    pub = node.create_publisher(JointState, f'{args.namespace}/joint_command', 10)
    deadline = time.monotonic() + 30.0
    while not (run.control and (run.truth or args.emulator)
               and pub.get_subscription_count() >= 2):
        if time.monotonic() > deadline:
            print('servo_demo: the servo and its controller did not come up', file=sys.stderr)
            return 1
        rclpy.spin_once(node, timeout_sec=0.05)
    run.close()
    clock = node.get_clock()
    start = clock.now().nanoseconds * 1e-9
    commands = CommandStream(move, start, start + max(START_WAIT * args.time_scale, COMMAND_LEAD),
                             COMMAND_PERIOD, COMMAND_LEAD)
    progress = None
    if not args.no_progress and sys.stderr.isatty():
        from tqdm import tqdm
        progress = tqdm(total=round(move.duration), unit='s', desc=move.name, file=sys.stderr)
    shown = 0
    while True:
        now = clock.now().nanoseconds * 1e-9
        command = commands.due(now)
        if command is not None:
            stamp, reference = command
            msg = JointState(name=[JOINT], position=[reference])
            msg.header.stamp = time_from_ns(int(round(stamp * 1e9)))
            pub.publish(msg)
            continue
        if commands.finished(now):
            break
        if progress is not None and int(now - commands.t0) > shown:
            progress.update(int(now - commands.t0) - shown)
            shown = int(now - commands.t0)
        rclpy.spin_once(node, timeout_sec=0.005)
    if progress is not None:
        progress.close()
    return 0


if __name__ == '__main__':
    sys.exit(main())
