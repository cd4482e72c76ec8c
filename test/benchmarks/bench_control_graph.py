"""The control loop in the ROS graph: simulator and controller in separate processes.

    .ci/ros python test/benchmarks/bench_control_graph.py [--seconds 30]

Prints the controller's period jitter (from the stamps of its heater commands: goal p99 under
1 ms at 200 Hz) and the latency from a joint_states message to the heater command it causes
(command stamp minus the source stamp it carries: goal p99 under 2 ms), while the servo tracks
a 0.1 Hz sine of +/-20 deg.
"""

import argparse
import math
import time

import rclpy
from sensor_msgs.msg import JointState

from _common import cpu_seconds, percentile, start_servo
from bowden_servo_msgs.msg import HeaterCommand
from bowden_servo_ros.ros.conversions import time_to_ns


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--seconds', type=float, default=30.0)
    args = parser.parse_args()
    sim, ctl = start_servo()
    rclpy.init()
    node = rclpy.create_node('bench_graph')
    commands = []
    node.create_subscription(HeaterCommand, 'servo/heater_command', commands.append, 100)
    pub = node.create_publisher(JointState, 'joint_command', 10)
    start = time.monotonic()
    node.create_timer(0.05, lambda: pub.publish(JointState(
        name=['servo_joint'],
        position=[math.radians(20) * math.sin(2 * math.pi * 0.1 * (time.monotonic() - start))])))
    deadline = time.monotonic() + 30
    while len(commands) < 100 and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.05)
    if len(commands) < 100:
        raise SystemExit('no heater commands:\n' + sim.output() + ctl.output())
    commands.clear()
    cpu0 = (cpu_seconds(sim.popen.pid), cpu_seconds(ctl.popen.pid))
    wall0 = time.monotonic()
    while time.monotonic() - wall0 < args.seconds:
        rclpy.spin_once(node, timeout_sec=0.05)
    wall = time.monotonic() - wall0
    cpu1 = (cpu_seconds(sim.popen.pid), cpu_seconds(ctl.popen.pid))
    ctl.stop()
    sim.stop()
    stamps = [time_to_ns(c.header.stamp) for c in commands]
    periods = [(b - a) * 1e-6 for a, b in zip(stamps, stamps[1:])]
    jitter = [abs(p - 5.0) for p in periods]
    latency = [(time_to_ns(c.header.stamp) - time_to_ns(c.source_stamp)) * 1e-6
               for c in commands if time_to_ns(c.source_stamp)]
    print(f'control loop in the graph, {wall:.0f} s real time, 0.1 Hz +/-20 deg sine')
    print(f'  heater commands: {len(commands) / wall:.1f} Hz')
    print(f'  period jitter |T - 5 ms|: median {percentile(jitter, 50):.3f} ms, '
          f'p99 {percentile(jitter, 99):.3f} ms, max {max(jitter):.3f} ms (goal p99 < 1 ms)')
    print(f'  latency joint_states -> heater_command: median {percentile(latency, 50):.3f} ms, '
          f'p99 {percentile(latency, 99):.3f} ms, max {max(latency):.3f} ms (goal p99 < 2 ms)')
    print(f'  CPU: simulator {100 * (cpu1[0] - cpu0[0]) / wall:.1f} %, controller '
          f'{100 * (cpu1[1] - cpu0[1]) / wall:.1f} % of one core')
    node.destroy_node()
    rclpy.shutdown()


if __name__ == '__main__':
    main()
