"""Benchmark of TruthBatch (issues 12 and 13): microseconds per step of N truth plants stepped
together against N scalar TruthPlant steps.

Prints numbers; not collected by pytest; exit 0 unless it fails to run. Run from the workspace
top::

    .ci/ros python test/benchmarks/bench_truth_batch.py [--steps 2000] [--repeats 5]

Best of ``--repeats`` (the machine is shared; its load average is printed beside the timings).
The plants differ (tube and bare wire, C_A, h, supply, load torque, ambient) and every plant has
its own seeded duty program (sines and steps with reversals), as a Jacobian's parameter sets or
many joints would.
"""

import argparse
import math
import os
import random
import time

import numpy as np

from bowden_servo_ros.core.model.truth import TruthParameters, TruthPlant
from bowden_servo_ros.core.model.truth_batch import TruthBatch

SIZES = (1, 8, 21, 64)
DT = 1e-3


def parameter_sets(n):
    """N different truth plants, one in four a bare wire."""
    rng = random.Random(n)
    sets = []
    for i in range(n):
        bare = i % 4 == 3
        sets.append(TruthParameters(
            has_tube=not bare,
            austenite_centre_temperature=rng.uniform(70.0, 76.0),
            heat_transfer_coefficient=rng.uniform(100.0, 140.0),
            supply_voltage=rng.uniform(3.0, 4.0) if bare else rng.uniform(6.0, 10.0),
            load_torque=rng.uniform(0.0, 0.02), ambient_temperature=rng.uniform(18.0, 28.0)))
    return sets


def duties(n, steps, dt=DT):
    """(steps, n): per plant a sine (0.2-2 Hz) with a square wave on top, seeded."""
    rng = random.Random(1000 + n)
    out = np.empty((steps, n))
    t = np.arange(steps) * dt
    for j in range(n):
        f, mean, amp = rng.uniform(0.2, 2.0), rng.uniform(0.25, 0.45), rng.uniform(0.1, 0.3)
        square = np.where((t * rng.uniform(0.5, 3.0)) % 1.0 < 0.5, 0.1, -0.1)
        out[:, j] = mean + amp * np.sin(2 * math.pi * f * t) + square
    return out


def time_batch(params, program, repeats):
    """Best wall time (s) per step of one TruthBatch over the program."""
    best = math.inf
    for _ in range(repeats):
        batch = TruthBatch(params)
        step = batch.step
        start = time.perf_counter()
        for row in program:
            step(row, DT)
        best = min(best, (time.perf_counter() - start) / len(program))
    return best


def time_scalar(params, program, repeats):
    """Best wall time (s) per step of all N scalar TruthPlants (one step each)."""
    best = math.inf
    columns = [list(map(float, program[:, j])) for j in range(program.shape[1])]
    for _ in range(repeats):
        plants = [TruthPlant(p) for p in params]
        start = time.perf_counter()
        for plant, column in zip(plants, columns):
            step = plant.step
            for d in column:
                step(d, DT)
        best = min(best, (time.perf_counter() - start) / len(program))
    return best


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--steps', type=int, default=2000, help='steps per timing (1 ms each)')
    parser.add_argument('--repeats', type=int, default=5, help='timings, best taken')
    args = parser.parse_args()
    print(f'load average before: {os.getloadavg()[0]:.2f}, {os.cpu_count()} CPUs; '
          f'{args.steps} steps of {DT * 1e3:g} ms, best of {args.repeats}')
    print(f'{"N":>4} {"batch us/step":>14} {"N scalar us/step":>17} {"scalar us/plant":>16} '
          f'{"speedup":>8} {"batch real-time x":>18}')
    for n in SIZES:
        params = parameter_sets(n)
        program = duties(n, args.steps)
        batch = time_batch(params, program, args.repeats)
        scalar = time_scalar(params, program, args.repeats)
        print(f'{n:>4} {batch * 1e6:>14.1f} {scalar * 1e6:>17.1f} {scalar / n * 1e6:>16.1f} '
              f'{scalar / batch:>8.2f} {DT / batch:>18.1f}')
    print(f'load average after: {os.getloadavg()[0]:.2f}')


if __name__ == '__main__':
    main()
