"""Benchmark of TruthBatch (issues 12 and 13): microseconds per step of N truth plants stepped
together against N scalar TruthPlant steps.

Prints numbers; not collected by pytest; exit 0 unless it fails to run. Run from the workspace
top::

    .ci/ros python test/benchmarks/bench_truth_batch.py [--steps 1000] [--repeats 9]

Best of ``--repeats``, batch and scalar timed in turn (the machine is shared; its load average
is printed beside the timings).
The plants differ (tube and bare wire, C_A, h, supply, load torque, ambient) and every plant has
its own seeded duty program (sines and steps with reversals), as a Jacobian's parameter sets or
many joints would; then the same with per-step noise on the duty (sd 0.05, as a controller's
output on a noisy angle), where some plant reverses in most steps and the batch takes its
reversal paths.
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


def duties(n, steps, dt=DT, noise=0.0):
    """(steps, n): per plant a sine (0.2-2 Hz) with a square wave on top, seeded; plus white
    noise of sd ``noise`` if given."""
    rng = random.Random(1000 + n)
    out = np.empty((steps, n))
    t = np.arange(steps) * dt
    for j in range(n):
        f, mean, amp = rng.uniform(0.2, 2.0), rng.uniform(0.25, 0.45), rng.uniform(0.1, 0.3)
        square = np.where((t * rng.uniform(0.5, 3.0)) % 1.0 < 0.5, 0.1, -0.1)
        out[:, j] = mean + amp * np.sin(2 * math.pi * f * t) + square
    if noise:
        out += np.random.default_rng(n).normal(0.0, noise, out.shape)
    return out


def time_batch(params, program):
    """Wall time (s) per step of one TruthBatch over the program."""
    batch = TruthBatch(params)
    step = batch.step
    start = time.perf_counter()
    for row in program:
        step(row, DT)
    return (time.perf_counter() - start) / len(program)


def time_scalar(params, columns):
    """Wall time (s) per step of all N scalar TruthPlants (one step each)."""
    plants = [TruthPlant(p) for p in params]
    start = time.perf_counter()
    for plant, column in zip(plants, columns):
        step = plant.step
        for d in column:
            step(d, DT)
    return (time.perf_counter() - start) / len(columns[0])


def best_times(params, program, repeats):
    """Best (batch, scalar) s per step; the two timed in turn, so that both see the same load."""
    columns = [list(map(float, program[:, j])) for j in range(program.shape[1])]
    batch = scalar = math.inf
    for _ in range(repeats):
        batch = min(batch, time_batch(params, program))
        scalar = min(scalar, time_scalar(params, columns))
    return batch, scalar


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--steps', type=int, default=1000, help='steps per timing (1 ms each)')
    parser.add_argument('--repeats', type=int, default=9, help='timings, best taken')
    args = parser.parse_args()
    print(f'load average before: {os.getloadavg()[0]:.2f}, {os.cpu_count()} CPUs; '
          f'{args.steps} steps of {DT * 1e3:g} ms, best of {args.repeats}')
    for noise in (0.0, 0.05):
        print(f'duty noise sd {noise:g}')
        print(f'{"N":>4} {"batch us/step":>14} {"N scalar us/step":>17} '
              f'{"scalar us/plant":>16} {"speedup":>8} {"batch real-time x":>18} '
              f'{"reversals/step":>15}')
        for n in SIZES:
            params = parameter_sets(n)
            program = duties(n, args.steps, noise=noise)
            batch, scalar = best_times(params, program, args.repeats)
            probe = TruthBatch(params)
            for row in program:
                probe.step(row, DT)
            print(f'{n:>4} {batch * 1e6:>14.1f} {scalar * 1e6:>17.1f} '
                  f'{scalar / n * 1e6:>16.1f} {scalar / batch:>8.2f} {DT / batch:>18.1f} '
                  f'{probe.kinetics.reversals / len(program):>15.2f}')
    print(f'load average after: {os.getloadavg()[0]:.2f}')


if __name__ == '__main__':
    main()
