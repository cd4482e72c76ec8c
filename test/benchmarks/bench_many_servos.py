"""Many simulated servos with their controllers at 200 Hz: one process pair, or one per servo.

    .ci/ros python test/benchmarks/bench_many_servos.py [--counts 1 2 4 8 12 16] [--seconds 15]
    .ci/ros python test/benchmarks/bench_many_servos.py --per-servo [--counts 1 2 4]

Default (one process pair): for each count N it starts one simulator and one controller, both
with ``joints`` of N names, commands every joint with a 0.05 Hz sine of +/-20 deg (phases
spread over the joints) in one joint_command, and prints the controller's period jitter p99
(from the stamps of its HeaterCommandArray; goal under 2 ms), the total CPU of the two
processes (goal at 12 joints: under 60 % of the 2 cores), the CPU per joint and the latency
from a joint_states message to the heater command answering it (the command's stamp minus its
source_stamp; goal p99 under 2 ms at 12 joints), beside the one-process-per-servo figures of
README "Many servos" at the counts measured there.

``--per-servo``: the old layout, N simulators and N controllers (2N processes), each servo in
its own namespace: the figures of that table.
"""

import argparse
import math
import os
import time

import rclpy
from sensor_msgs.msg import JointState

from _common import conftest, cpu_seconds, percentile
from bowden_servo_msgs.msg import HeaterCommand, HeaterCommandArray
from bowden_servo_ros.ros.conversions import time_to_ns

# README "Many servos", one simulator and one controller process per servo (--per-servo,
# 10 s per count): servos -> (jitter p99 ms, CPU % of the 2 cores, CPU per servo % of a core).
PER_SERVO = {1: (1.37, 10.7, 21.4), 2: (1.46, 21.7, 21.7), 3: (2.36, 32.1, 21.4),
             4: (4.65, 50.2, 25.1)}
SINE_HZ = 0.05
AMPLITUDE = math.radians(20)


def _settle_and_measure(node, procs, stamps, ready, seconds):
    deadline = time.monotonic() + 60
    while not ready() and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.05)
    if not ready():
        raise SystemExit('no heater commands:\n' + ''.join(p.output() for p in procs))
    for s in stamps:
        s.clear()
    pids = [p.popen.pid for p in procs]
    cpu0, wall0 = sum(cpu_seconds(p) for p in pids), time.monotonic()
    while time.monotonic() - wall0 < seconds:
        rclpy.spin_once(node, timeout_sec=0.05)
    cpu1, wall = sum(cpu_seconds(p) for p in pids), time.monotonic() - wall0
    for p in procs:
        p.stop()
    return 100.0 * (cpu1 - cpu0) / wall, wall


def run_joints(count, seconds):
    """One simulator and one controller serving ``count`` joints."""
    top = conftest.TOP
    names = [f'joint_{i}' for i in range(count)]
    joints = f'joints:=[{", ".join(names)}]'
    procs = [conftest.Process([conftest.executable('simulator'), '--ros-args',
                               '--params-file', top / 'config/simulator.yaml',
                               '-r', '__ns:=/servo_set', '-p', joints]),
             conftest.Process([conftest.executable('controller'), '--ros-args',
                               '--params-file', top / 'config/controller.yaml',
                               '-r', '__ns:=/servo_set', '-p', joints,
                               '-p', 'command_timeout:=0.0'])]
    node = rclpy.create_node(f'bench_joints_{count}')
    stamps, latency = [], []

    def on_heater(msg):
        stamp = time_to_ns(msg.header.stamp)
        source = time_to_ns(msg.source_stamp)
        if source:   # the watchdog's heater-off commands answer no joint_states
            stamps.append(stamp)
            latency.append((stamp - source) * 1e-6)

    node.create_subscription(HeaterCommandArray, '/servo_set/servo/heater_command', on_heater,
                             100)
    pub = node.create_publisher(JointState, '/servo_set/joint_command', 10)
    start = time.monotonic()

    def command():
        t = time.monotonic() - start
        pub.publish(JointState(name=names, position=[
            AMPLITUDE * math.sin(2 * math.pi * (SINE_HZ * t + i / count))
            for i in range(count)]))

    node.create_timer(0.1, command)
    cpu, wall = _settle_and_measure(node, procs, [stamps, latency], lambda: len(stamps) > 50,
                                    seconds)
    node.destroy_node()
    jitter = [abs((b - a) * 1e-6 - 5.0) for a, b in zip(stamps, stamps[1:])]
    return {'count': count, 'jitter_p99_ms': percentile(jitter, 99), 'cpu_total': cpu,
            'cpu_share': cpu / os.cpu_count(), 'cpu_per_servo': cpu / count,
            'latency_p99_ms': percentile(latency, 99), 'min_rate': len(stamps) / wall}


def run_per_servo(count, seconds):
    """``count`` simulators and ``count`` controllers, each servo in its own namespace."""
    top = conftest.TOP
    procs = []
    for i in range(count):
        ns = f'__ns:=/servo{i}'
        procs.append(conftest.Process([conftest.executable('simulator'), '--ros-args',
                                       '--params-file', top / 'config/simulator.yaml',
                                       '-r', ns, '-p', f'seed:={i}']))
        procs.append(conftest.Process([conftest.executable('controller'), '--ros-args',
                                       '--params-file', top / 'config/controller.yaml',
                                       '-r', ns, '-p', 'command_timeout:=0.0']))
    node = rclpy.create_node(f'bench_many_{count}')
    stamps = [[] for _ in range(count)]
    latency = []
    pubs = []

    def on_heater(msg, i):
        stamps[i].append(time_to_ns(msg.header.stamp))
        if time_to_ns(msg.source_stamp):
            latency.append((time_to_ns(msg.header.stamp) - time_to_ns(msg.source_stamp)) * 1e-6)

    for i in range(count):
        node.create_subscription(HeaterCommand, f'/servo{i}/servo/heater_command',
                                 lambda m, i=i: on_heater(m, i), 100)
        pubs.append(node.create_publisher(JointState, f'/servo{i}/joint_command', 10))
    start = time.monotonic()

    def command():
        angle = AMPLITUDE * math.sin(2 * math.pi * SINE_HZ * (time.monotonic() - start))
        for pub in pubs:
            pub.publish(JointState(name=['servo_joint'], position=[angle]))

    node.create_timer(0.1, command)
    cpu, wall = _settle_and_measure(node, procs, stamps + [latency],
                                    lambda: min(len(s) for s in stamps) > 50, seconds)
    node.destroy_node()
    jitter = []
    for s in stamps:
        jitter += [abs((b - a) * 1e-6 - 5.0) for a, b in zip(s, s[1:])]
    return {'count': count, 'jitter_p99_ms': percentile(jitter, 99), 'cpu_total': cpu,
            'cpu_share': cpu / os.cpu_count(), 'cpu_per_servo': cpu / count,
            'latency_p99_ms': percentile(latency, 99),
            'min_rate': min(len(s) for s in stamps) / wall}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--counts', type=int, nargs='+', default=None)
    parser.add_argument('--seconds', type=float, default=15.0)
    parser.add_argument('--per-servo', action='store_true',
                        help='one simulator and one controller process per servo (the old '
                             'layout)')
    args = parser.parse_args()
    counts = args.counts or ([1, 2, 4] if args.per_servo else [1, 2, 4, 8, 12, 16])
    rclpy.init()
    print(f'{os.cpu_count()} cores; ' + (
        'one simulator and one controller process per servo' if args.per_servo else
        'one simulator and one controller process for all joints; in brackets: one process '
        'pair per servo (README)'))
    print(f'{"servos":>6} {"jitter p99":>11} {"CPU total":>10} {"of 2 cores":>10} '
          f'{"per servo":>10} {"latency p99":>12} {"slowest rate":>12}')
    for count in counts:
        r = (run_per_servo if args.per_servo else run_joints)(count, args.seconds)
        old = PER_SERVO.get(count) if not args.per_servo else None
        was = (lambda k: f' [{old[k]:.2f}]' if k == 0 else f' [{old[k]:.1f}]') if old else \
            (lambda k: '')
        print(f'{r["count"]:>6} {r["jitter_p99_ms"]:>8.3f} ms{was(0)} '
              f'{r["cpu_total"]:>8.1f} % {r["cpu_share"]:>8.1f} %{was(1)} '
              f'{r["cpu_per_servo"]:>8.1f} %{was(2)} {r["latency_p99_ms"]:>9.3f} ms '
              f'{r["min_rate"]:>9.1f} Hz', flush=True)
    rclpy.shutdown()


if __name__ == '__main__':
    main()
