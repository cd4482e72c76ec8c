"""CPU use of the simulator node at 200 Hz, driven by heater commands at 200 Hz.

    .ci/ros python test/benchmarks/bench_simulator_node.py [--seconds 20]
    .ci/ros python test/benchmarks/bench_simulator_node.py --joints 12 [--seconds 20]
    .ci/ros python test/benchmarks/bench_simulator_node.py --breakdown [--ticks 400]

The first two print the CPU share of the simulator process (one joint, or ``--joints N`` in
one process, each answered by a HeaterCommandArray at 200 Hz) and the feedback rate a
subscriber sees. ``--breakdown`` times one tick of a simulator node in this process at 1, 4,
12 and 16 joints, and its parts: the plants stepped one by one (TruthPlant with its heater
guard, as the node does) against a TruthBatch, the three messages built afresh per tick and
serialised (what rclpy's publish converts) against the node's way (conversions.*Out: the
JointState refilled, the two arrays kept as serialised bytes and packed in place), and the
node's whole tick (the plants, the potentiometers, the messages and three publishes to a
matched subscriber). Microseconds per tick,
best of ``--repeats`` (the machine is shared; its load average is printed).
"""

import argparse
import math
import os
import time

import numpy as np
import rclpy
from rclpy.qos import qos_profile_sensor_data
from rclpy.serialization import serialize_message
from sensor_msgs.msg import JointState

from _common import conftest, cpu_seconds, percentile
from bowden_servo_msgs.msg import HeaterCommand, HeaterCommandArray, PlantTruth, \
    PlantTruthArray, ServoState, ServoStateArray

SIZES = (1, 4, 12, 16)
STEPS = 5          # physics steps per tick: 1000 Hz / 200 Hz
DT = 1e-3


def joint_names(n):
    return [f'j{i}' for i in range(n)]


def measure_process(args):
    argv = [conftest.executable('simulator'), '--ros-args', '--params-file',
            conftest.TOP / 'config/simulator.yaml']
    names = joint_names(args.joints) if args.joints else None
    if names:
        argv += ['-p', f'joints:=[{", ".join(names)}]']
    sim = conftest.Process(argv)
    rclpy.init()
    node = rclpy.create_node('bench_driver')
    stamps = []
    node.create_subscription(JointState, 'joint_states',
                             lambda m: stamps.append(time.monotonic()), qos_profile_sensor_data)
    if names:
        pub = node.create_publisher(HeaterCommandArray, 'servo/heater_command', 10)
        command = HeaterCommandArray(joint_names=names, duty=[0.3] * len(names))
        node.create_timer(0.005, lambda: pub.publish(command))
    else:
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
    what = f'{args.joints} joints in one process' if names else 'one joint'
    print(f'simulator node, {what}, {args.seconds:.0f} s at 200 Hz with heater commands at '
          f'200 Hz (load average {os.getloadavg()[0]:.1f})')
    print(f'  CPU: {share:.1f} % of one core'
          + (f', {share / args.joints:.2f} % per joint' if names else ' (goal < 10 %)'))
    print(f'  joint_states received: {len(stamps) / (wall1 - wall0):.1f} Hz, period median '
          f'{1e3 * percentile(periods, 50):.2f} ms, p99 {1e3 * percentile(periods, 99):.2f} ms')
    node.destroy_node()
    rclpy.shutdown()


def best_us(run, ticks, repeats):
    """Best of ``repeats`` runs of ``run(ticks)``: microseconds per tick."""
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        run(ticks)
        best = min(best, time.perf_counter() - t0)
    return 1e6 * best / ticks


def breakdown(args):
    from bowden_servo_ros.core.control.safety import HeaterGuard
    from bowden_servo_ros.core.model.plant import wire_resistance
    from bowden_servo_ros.core.model.truth import TruthParameters, TruthPlant
    from bowden_servo_ros.core.model.truth_batch import TruthBatch
    from bowden_servo_ros.nodes.simulator_node import SimulatorNode
    from bowden_servo_ros.ros import conversions as c

    print(f'simulator tick at 200 Hz (5 physics steps), us per tick, best of {args.repeats} x '
          f'{args.ticks} ticks (load average {os.getloadavg()[0]:.1f})')
    print('| joints | plants: scalar loop | plants: TruthBatch | messages: built afresh and '
          'serialised | messages: refilled, arrays packed | node tick, all | node tick, % of '
          'the 5 ms period |')
    print('|---|---|---|---|---|---|---|')
    for n in SIZES:
        names = joint_names(n)
        params = [TruthParameters(supply_voltage=8.0 + 0.1 * i) for i in range(n)]
        plants = [TruthPlant(p) for p in params]
        guards = [HeaterGuard() for _ in range(n)]
        for g in guards:
            g.command(0.4, 0.0)
            g.config = type(g.config)(command_timeout=0.25)
        batch = TruthBatch(params)
        duty = np.full(n, 0.4)

        def scalar(ticks):
            for _ in range(ticks):
                for plant, guard in zip(plants, guards):
                    state = plant.state
                    for _ in range(STEPS):
                        guard.command_time = state.time
                        plant.step(guard.applied_duty(state.time, state.temperature), DT)

        def batched(ticks):
            for _ in range(ticks):
                for _ in range(STEPS):
                    batch.step(duty, DT)

        def fresh(ticks):
            for k in range(ticks):
                stamp = c.time_from_ns(k * 5_000_000)
                js = JointState(name=list(names), position=[0.1] * n, velocity=[0.2] * n)
                js.header.stamp = stamp
                states, truths = ServoStateArray(), PlantTruthArray()
                for i, plant in enumerate(plants):
                    s = ServoState(joint_name=names[i], potentiometer_counts=2048,
                                   potentiometer_full_scale=4095, position=0.1,
                                   duty_applied=0.4, duty_commanded=0.4, supply_voltage=8.0,
                                   heater_enabled=True, fault_flags=0, command_latency=0.0)
                    s.header.stamp = stamp
                    states.servos.append(s)
                    st = plant.state
                    t = PlantTruth(joint_name=names[i], wire_temperature=st.temperature,
                                   martensite_fraction=st.martensite_fraction,
                                   branch=st.branch, position=plant.angle,
                                   velocity=plant.angular_velocity,
                                   heating_power=st.heating_power,
                                   wire_resistance=wire_resistance(plant.constants, 0.5),
                                   load_torque=0.0, tube_temperature=30.0, wire_stress=4e7)
                    t.header.stamp = stamp
                    truths.joints.append(t)
                states.header.stamp = truths.header.stamp = stamp
                for m in (js, states, truths):   # what publish converts
                    serialize_message(m)

        out_js = c.JointStatesOut(names)
        out_states = c.ServoStatesOut(names, [4095] * n)
        out_truths = c.PlantTruthsOut(names)

        def reused(ticks):
            for k in range(ticks):
                stamp = c.time_from_ns(k * 5_000_000)
                for i, plant in enumerate(plants):
                    out_states.fill(i, stamp, 2048, 0.1, 0.4, 0.4, 8.0, 0, 0.0)
                    st = plant.state
                    out_truths.fill(i, stamp, st.temperature, 30.0, 4e7,
                                    st.martensite_fraction, st.branch, plant.angle,
                                    plant.angular_velocity, st.heating_power,
                                    wire_resistance(plant.constants, 0.5), 0.0)
                serialize_message(out_js.fill(stamp, [0.1] * n, [0.2] * n))
                out_states.publishable(stamp)
                out_truths.publishable(stamp)

        rclpy.init(args=['--ros-args', '-p', f'joints:=[{", ".join(names)}]'])
        node = SimulatorNode()
        sub = rclpy.create_node('bench_listener')   # matched readers, as in a real graph
        for topic, kind in (('joint_states', JointState), ('servo/state', ServoStateArray),
                            ('simulator/truth', PlantTruthArray)):
            sub.create_subscription(kind, topic, lambda m: None, 10)

        def node_ticks(ticks):
            for _ in range(ticks):
                node.tick()

        node_ticks(10)
        row = [best_us(f, args.ticks, args.repeats)
               for f in (scalar, batched, fresh, reused, node_ticks)]
        sub.destroy_node()
        node.destroy_node()
        rclpy.shutdown()
        print(f'| {n} | ' + ' | '.join(f'{v:.0f}' for v in row)
              + f' | {100 * row[-1] / 5000:.1f} % |')


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--seconds', type=float, default=20.0)
    parser.add_argument('--joints', type=int, default=0,
                        help='simulate N joints in one process (0: the single-joint form)')
    parser.add_argument('--breakdown', action='store_true',
                        help='time one tick and its parts in this process')
    parser.add_argument('--ticks', type=int, default=400)
    parser.add_argument('--repeats', type=int, default=5)
    args = parser.parse_args()
    if args.breakdown:
        breakdown(args)
    else:
        measure_process(args)


if __name__ == '__main__':
    main()
