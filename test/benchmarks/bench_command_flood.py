"""The controller under a flood of future-stamped joint_commands, in the ROS graph.

    .ci/ros python test/benchmarks/bench_command_flood.py [--count 100000] [--seconds 10]

Simulator and controller on wall time; the servo holds 0 deg. For ``--seconds`` before the
flood, then while another process publishes ``--count`` joint_commands stamped 9 s ahead
(rising, as fast as it can, queue depth 10), it prints the latency from a joint_states message
to the heater command answering it (command stamp minus source stamp), the share of
joint_states answered, the most commands the controller held at once and how many it dropped
(its schedule holds 10 000), and how long an unstamped command then takes to take effect.
"""

import argparse
import sys
import time

from diagnostic_msgs.msg import DiagnosticArray
import rclpy
from sensor_msgs.msg import JointState

from _common import conftest, percentile, start_servo
from bowden_servo_msgs.msg import ControllerState, HeaterCommand
from bowden_servo_ros.ros.conversions import time_to_ns

FLOOD = '''
import sys, rclpy
from sensor_msgs.msg import JointState
rclpy.init()
node = rclpy.create_node('flood')
pub = node.create_publisher(JointState, 'joint_command', 10)
while pub.get_subscription_count() == 0:
    rclpy.spin_once(node, timeout_sec=0.05)
stamp = 0
for k in range(int(sys.argv[1])):
    stamp = max(stamp + 1, node.get_clock().now().nanoseconds + 9 * 10 ** 9)
    msg = JointState(name=['servo_joint'], position=[0.0])
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 10 ** 9)
    pub.publish(msg)
print('sent', flush=True)
'''


def figures(commands, states_seen):
    latency = [(time_to_ns(c.header.stamp) - time_to_ns(c.source_stamp)) * 1e-6
               for c in commands if time_to_ns(c.source_stamp)]
    answered = len({time_to_ns(c.source_stamp) for c in commands}) / max(1, states_seen)
    return (f'latency p50 {percentile(latency, 50):.2f} ms, p99 {percentile(latency, 99):.2f} '
            f'ms, max {max(latency, default=float("nan")):.2f} ms; {len(commands)} heater '
            f'commands, {100 * answered:.0f} % of {states_seen} joint_states answered')


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--count', type=int, default=100_000)
    parser.add_argument('--seconds', type=float, default=10.0)
    args = parser.parse_args()
    sim, ctl = start_servo()
    rclpy.init()
    node = rclpy.create_node('bench_flood')
    commands, joint, held, dropped, state = [], [0], [0], [0], []
    node.create_subscription(HeaterCommand, 'servo/heater_command', commands.append, 100)
    node.create_subscription(JointState, 'joint_states',
                             lambda m: joint.__setitem__(0, joint[0] + 1), 100)
    node.create_subscription(ControllerState, 'controller/state',
                             lambda m: state.__setitem__(slice(None), [m]), 10)

    def diagnostics(array):
        for status in array.status:
            values = {kv.key: kv.value for kv in status.values}
            if 'commands held' in values:
                held[0] = max(held[0], int(values['commands held']))
                dropped[0] = int(values['commands dropped (schedule full)'])
    node.create_subscription(DiagnosticArray, '/diagnostics', diagnostics, 10)
    pub = node.create_publisher(JointState, 'joint_command', 10)
    deadline = time.monotonic() + 30
    while (len(commands) < 100 or not pub.get_subscription_count()) \
            and time.monotonic() < deadline:
        pub.publish(JointState(name=['servo_joint'], position=[0.0]))
        rclpy.spin_once(node, timeout_sec=0.05)
    if len(commands) < 100:
        raise SystemExit('no heater commands:\n' + sim.output() + ctl.output())

    def measure(until):
        commands.clear()
        joint[0] = 0
        start = time.monotonic()
        while not until(time.monotonic() - start):
            rclpy.spin_once(node, timeout_sec=0.01)
        return time.monotonic() - start, list(commands), joint[0]

    wall, before, seen = measure(lambda t: t > args.seconds)
    print(f'before the flood, {wall:.0f} s: {figures(before, seen)}')
    flood = conftest.Process([sys.executable, '-c', FLOOD, str(args.count)])
    wall, during, seen = measure(lambda t: flood.popen.poll() is not None)
    print(f'during the flood of {args.count} stamped commands, {wall:.1f} s: '
          f'{figures(during, seen)}')
    time.sleep(1.5)   # two diagnostics periods
    measure(lambda t: t > 1.5)
    print(f'held at most {held[0]} commands at once, dropped {dropped[0]} (schedule full)')
    target = 0.1
    sent = time.monotonic()
    pub.publish(JointState(name=['servo_joint'], position=[target]))
    measure(lambda t: (state and abs(state[-1].reference - target) < 1e-9) or t > 10.0)
    print(f'an unstamped command after it took effect in {1e3 * (time.monotonic() - sent):.0f}'
          f' ms')
    ctl.stop()
    sim.stop()
    flood.stop()
    node.destroy_node()
    rclpy.shutdown()


if __name__ == '__main__':
    main()
