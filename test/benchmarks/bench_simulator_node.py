"""CPU use of the simulator node at 200 Hz, driven by heater commands at 200 Hz.

    .ci/ros python test/benchmarks/bench_simulator_node.py [--seconds 20]

Prints the CPU share of the simulator process (goal: under 10% of one core) and the feedback
rate a subscriber sees.
"""

import argparse
import time

import rclpy
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import JointState

from _common import conftest, cpu_seconds, percentile
from bowden_servo_msgs.msg import HeaterCommand


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--seconds', type=float, default=20.0)
    args = parser.parse_args()
    sim = conftest.Process([conftest.executable('simulator'), '--ros-args', '--params-file',
                            conftest.TOP / 'config/simulator.yaml'])
    rclpy.init()
    node = rclpy.create_node('bench_driver')
    stamps = []
    node.create_subscription(JointState, 'joint_states',
                             lambda m: stamps.append(time.monotonic()), qos_profile_sensor_data)
    pub = node.create_publisher(HeaterCommand, 'servo/heater_command', 10)
    node.create_timer(0.005, lambda: pub.publish(HeaterCommand(duty=0.3)))
    deadline = time.monotonic() + 30
    while len(stamps) < 50 and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.05)
    if len(stamps) < 50:
        raise SystemExit('simulator did not start:\n' + sim.output())
    stamps.clear()
    cpu0, wall0 = cpu_seconds(sim.popen.pid), time.monotonic()
    while time.monotonic() - wall0 < args.seconds:
        rclpy.spin_once(node, timeout_sec=0.05)
    cpu1, wall1 = cpu_seconds(sim.popen.pid), time.monotonic()
    sim.stop()
    periods = [b - a for a, b in zip(stamps, stamps[1:])]
    share = 100.0 * (cpu1 - cpu0) / (wall1 - wall0)
    print(f'simulator node, {args.seconds:.0f} s at 200 Hz with heater commands at 200 Hz')
    print(f'  CPU: {share:.1f} % of one core (goal < 10 %)')
    print(f'  joint_states received: {len(stamps) / (wall1 - wall0):.1f} Hz, period median '
          f'{1e3 * percentile(periods, 50):.2f} ms, p99 {1e3 * percentile(periods, 99):.2f} ms')
    node.destroy_node()
    rclpy.shutdown()


if __name__ == '__main__':
    main()
