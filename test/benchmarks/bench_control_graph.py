"""The control loop in the ROS graph: simulator and controller in separate processes.

    .ci/ros python test/benchmarks/bench_control_graph.py [--seconds 30]
    .ci/ros python test/benchmarks/bench_control_graph.py --step [--joints 1 4 12 16]

Prints the controller's period jitter (from the stamps of its heater commands: goal p99 under
1 ms at 200 Hz) and the latency from a joint_states message to the heater command it causes
(command stamp minus the source stamp it carries: goal p99 under 2 ms), while the servo tracks
a 0.1 Hz sine of +/-20 deg.

``--step``: the controller's step for N joints in this process (no graph), what one
joint_states message costs and where: the laws, the supervisors and schedules, the messages
(HeaterCommandArray built, ControllerStateArray packed, both published to no subscriber); and
whether numpy across the joints would pay, on the observers' update (the laws' commonest
arithmetic): a loop of scalar updates against one vectorised update of N joints.
"""

import argparse
import math
import time

import rclpy
from sensor_msgs.msg import JointState

from _common import cpu_seconds, percentile, start_servo
from bowden_servo_msgs.msg import HeaterCommand
from bowden_servo_ros.ros.conversions import time_to_ns


def _timed(fn, repeat, batches=5):
    """Seconds per call: the least mean of ``batches`` batches (the others shared the cores)."""
    best = float('inf')
    for _ in range(batches):
        t0 = time.perf_counter()
        for _ in range(repeat // batches):
            fn()
        best = min(best, (time.perf_counter() - t0) / (repeat // batches))
    return best


def step_breakdown(counts, repeat=1000):
    """The in-process cost of one joint_states message for each joint count."""
    import numpy as np
    from rclpy.serialization import serialize_message
    from bowden_servo_msgs.msg import ServoState, ServoStateArray
    from bowden_servo_ros.core.control.laws import RateObserver
    from bowden_servo_ros.nodes.controller_node import ControllerNode
    print('controller step per joint_states message, in process (us, the least of 5 batches; '
          '% of one core at 200 Hz)')
    print(f'{"joints":>6} {"total":>14} {"laws":>8} {"supervisor":>10} {"messages":>9} '
          f'{"observer x N":>13} {"numpy N":>8}')
    for n in counts:
        names = [f'joint_{i}' for i in range(n)]
        rclpy.init(args=['--ros-args', '-p', f'joints:=[{", ".join(names)}]',
                         '-p', 'command_timeout:=0.0'])
        node = ControllerNode()
        node._on_joint_command(JointState(name=names, position=[0.1] * n))
        node._on_servo_state(serialize_message(ServoStateArray(servos=[ServoState(
            joint_name=name, supply_voltage=10.0, command_latency=0.001) for name in names])))
        k = [0]
        messages = []   # built beforehand: the cost measured is the node's
        for i in range(repeat + 101):
            msg = JointState(name=names, position=[-0.3 + 1e-4 * i] * n)
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(
                1_000_000_000 + 5_000_000 * i, 10 ** 9)
            messages.append(msg)

        def feedback():
            k[0] += 1
            node._on_joint_states(messages[k[0]])

        for _ in range(100):
            feedback()
        total = _timed(feedback, repeat)
        joints = node.joints
        t = [5.0]

        def laws():
            t[0] += 0.005
            for j in joints:
                j.controller.update(t[0], -0.3, 0.1, 10.0)

        def supervisors():
            for j in joints:
                j.schedule.due(k[0])
                j.supervisor.feedback(t[0])
                d = j.supervisor.step(t[0])
                j.supervisor.observe(t[0], 0.01, 0.5, 1.0)
            return d

        law = _timed(laws, repeat)
        supervisor = _timed(supervisors, repeat)
        answered = list(joints)
        publishing = _timed(lambda: node._publish(answered, 1), repeat)
        observers = [RateObserver(100.0) for _ in range(n)]
        scalar = _timed(lambda: [o.update(0.1, 0.005) for o in observers], repeat * 5)
        angle, rate, bw = np.zeros(n), np.zeros(n), np.full(n, 100.0)

        def vectorised():
            p = np.exp(-bw * 0.005)
            innovation = 0.1 - (angle + 0.005 * rate)
            angle[:] += 0.005 * rate + (1.0 - p * p) * innovation
            rate[:] += (1.0 - p) ** 2 / 0.005 * innovation

        vector = _timed(vectorised, repeat * 5)
        print(f'{n:>6} {total * 1e6:>7.0f} ({total * 200 * 100:>4.1f} %) {law * 1e6:>8.0f} '
              f'{supervisor * 1e6:>10.0f} {publishing * 1e6:>9.0f} {scalar * 1e6:>13.1f} '
              f'{vector * 1e6:>8.1f}', flush=True)
        node.destroy_node()
        rclpy.shutdown()


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--seconds', type=float, default=30.0)
    parser.add_argument('--step', action='store_true', help='the controller step in process')
    parser.add_argument('--joints', type=int, nargs='+', default=[1, 4, 12, 16])
    args = parser.parse_args()
    if args.step:
        step_breakdown(args.joints)
        return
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
