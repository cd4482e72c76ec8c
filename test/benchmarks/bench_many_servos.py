"""Many simulated servos with their controllers at 200 Hz, each servo in its own namespace.

    .ci/ros python test/benchmarks/bench_many_servos.py [--counts 1 2 4 8] [--seconds 15]

For each count N it starts N simulators and N controllers (2N processes), commands every
servo with a 0.05 Hz sine, and prints the controllers' period jitter p99 (from the stamps of
their heater commands; goal under 2 ms), the total CPU (goal under 80 % of the 2 cores) and
the CPU per servo, so the growth with N shows.
"""

import argparse
import math
import os
import time

import rclpy
from sensor_msgs.msg import JointState

from _common import conftest, cpu_seconds, percentile
from bowden_servo_msgs.msg import HeaterCommand
from bowden_servo_ros.ros.conversions import time_to_ns


def run(count, seconds):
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
    stamps = {i: [] for i in range(count)}
    pubs = []
    for i in range(count):
        node.create_subscription(HeaterCommand, f'/servo{i}/servo/heater_command',
                                 lambda m, i=i: stamps[i].append(time_to_ns(m.header.stamp)),
                                 100)
        pubs.append(node.create_publisher(JointState, f'/servo{i}/joint_command', 10))
    start = time.monotonic()

    def command():
        angle = math.radians(20) * math.sin(2 * math.pi * 0.05 * (time.monotonic() - start))
        for pub in pubs:
            pub.publish(JointState(name=['servo_joint'], position=[angle]))

    node.create_timer(0.1, command)
    deadline = time.monotonic() + 60
    while min(len(s) for s in stamps.values()) < 50 and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.05)
    for s in stamps.values():
        s.clear()
    pids = [p.popen.pid for p in procs]
    cpu0, wall0 = sum(cpu_seconds(p) for p in pids), time.monotonic()
    while time.monotonic() - wall0 < seconds:
        rclpy.spin_once(node, timeout_sec=0.05)
    cpu1, wall = sum(cpu_seconds(p) for p in pids), time.monotonic() - wall0
    for p in procs:
        p.stop()
    node.destroy_node()
    jitter = []
    rates = []
    for s in stamps.values():
        jitter += [abs((b - a) * 1e-6 - 5.0) for a, b in zip(s, s[1:])]
        rates.append(len(s) / wall)
    cpu = 100.0 * (cpu1 - cpu0) / wall
    return {'count': count, 'jitter_p99_ms': percentile(jitter, 99), 'cpu_total': cpu,
            'cpu_share': cpu / os.cpu_count(), 'cpu_per_servo': cpu / count,
            'min_rate': min(rates)}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--counts', type=int, nargs='+', default=[1, 2, 4, 8])
    parser.add_argument('--seconds', type=float, default=15.0)
    args = parser.parse_args()
    rclpy.init()
    print(f'{"servos":>6} {"jitter p99":>11} {"CPU total":>10} {"of 2 cores":>10} '
          f'{"per servo":>10} {"slowest rate":>12}')
    for count in args.counts:
        r = run(count, args.seconds)
        print(f'{r["count"]:>6} {r["jitter_p99_ms"]:>8.3f} ms {r["cpu_total"]:>8.1f} % '
              f'{r["cpu_share"]:>8.1f} % {r["cpu_per_servo"]:>8.1f} % {r["min_rate"]:>9.1f} Hz',
              flush=True)
    rclpy.shutdown()


if __name__ == '__main__':
    main()
