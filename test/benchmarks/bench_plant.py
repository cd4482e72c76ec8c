"""Benchmark of the plant models (the truth plant and the lumped design model): speed at the
1 kHz physics step and integrator error.

Prints numbers; not collected by pytest. Run from the workspace top::

    PYTHONPATH=src/bowden_servo_ros .venv/bin/python test/benchmarks/bench_plant.py

Exit status 1 if 60 s of device time take more than the 0.5 s budget (>= 120x real time).
Issue 11 asks >= 300x (0.2 s); the verdict against it is printed too. The verdicts are on the
wall time; the CPU time of the same best run is printed beside it, with the machine's load
average: on a shared machine the wall time also counts the time other processes held the core.
"""

import argparse
import math
import sys
import time

import os

from bowden_servo_ros.core.model.characterisation import configurations, integrator_error, \
    plant_of, representative_runs
from bowden_servo_ros.core.model.plant import PlantParameters
from bowden_servo_ros.core.model.truth import TruthParameters

BUDGET = 0.5  # s of wall time for 60 s of device time on one core
GOAL = 0.2    # s: issue 11's 300x real time


def time_plant(params, duty, device_seconds=60.0, dt=1e-3, repeats=5):
    """Best wall time (s) of ``device_seconds`` at step ``dt`` with the duty program, and the
    CPU time (s, this process) of that run."""
    steps = int(round(device_seconds / dt))
    duties = [duty(k * dt) for k in range(steps)]  # precomputed: time the plant only
    best = (math.inf, math.inf)
    for _ in range(repeats):
        plant = plant_of(params)
        step = plant.step
        start, start_cpu = time.perf_counter(), time.process_time()
        for d in duties:
            step(d, dt)
        best = min(best, (time.perf_counter() - start, time.process_time() - start_cpu))
    return best


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--repeats', type=int, default=5, help='timing repeats (best kept)')
    parser.add_argument('--speed-only', action='store_true',
                        help='skip the integrator error (the slow part)')
    args = parser.parse_args(argv)
    models = {'truth': configurations(TruthParameters()),
              'lumped': configurations(PlantParameters())}
    print('Speed: 60 s of device time at a 1 ms step (best of %d), load average %.2f'
          % (args.repeats, os.getloadavg()[0]))
    print(f'  {"model":6} {"config":6} {"run":10} {"wall, s":>8} {"real-time x":>12} '
          f'{"us/step":>8} {"CPU us/step":>12}')
    worst = {}
    for model, configs in models.items():
        for name, params in configs.items():
            for run in ('sine duty', 'full pulse'):
                duty, _ = representative_runs(params)[run]
                wall, cpu = time_plant(params, duty, repeats=args.repeats)
                worst[model] = max(worst.get(model, 0.0), wall)
                print(f'  {model:6} {name:6} {run:10} {wall:8.3f} {60.0 / wall:12.0f} '
                      f'{wall / 60e3 * 1e6:8.2f} {cpu / 60e3 * 1e6:12.2f}')
    for model, wall in worst.items():
        verdict = 'OK' if wall <= BUDGET else 'OVER BUDGET'
        goal = 'met' if wall <= GOAL else 'NOT met'
        print(f'  {model}: slowest {wall:.3f} s, budget {BUDGET} s (>= {60.0 / BUDGET:.0f}x): '
              f'{verdict}; 300x goal {goal}')
    print(f'  load average after the timing: {os.getloadavg()[0]:.2f}')
    if args.speed_only:
        return 0 if max(worst.values()) <= BUDGET else 1
    print()
    print('Integrator error: 1 ms step against 0.1 ms, same zero-order-held duty')
    print(f'  {"model":6} {"config":6} {"run":10} {"angle, deg":>11} {"temp, K":>10} {"xi":>10}')
    for model, configs in models.items():
        for name, params in configs.items():
            for run, (duty, duration) in representative_runs(params).items():
                error = integrator_error(params, duty, duration, dt=1e-3, refinement=10)
                print(f'  {model:6} {name:6} {run:10} {math.degrees(error.angle):11.2e} '
                      f'{error.temperature:10.2e} {error.fraction:10.2e}')
    return 0 if max(worst.values()) <= BUDGET else 1


if __name__ == '__main__':
    sys.exit(main())
