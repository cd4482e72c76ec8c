"""Benchmark of the plant model: speed at the 1 kHz physics step and integrator error.

Prints numbers; not collected by pytest. Run from the workspace top::

    PYTHONPATH=src/bowden_servo_ros .venv/bin/python test/benchmarks/bench_plant.py

Exit status 1 if 60 s of device time take more than the 0.5 s budget (>= 120x real time).
"""

import argparse
import math
import sys
import time

from bowden_servo_ros.core.model.characterisation import configurations, integrator_error, \
    representative_runs
from bowden_servo_ros.core.model.plant import SmaServoPlant

BUDGET = 0.5  # s of wall time for 60 s of device time on one core


def time_plant(params, duty, device_seconds=60.0, dt=1e-3, repeats=5):
    """Best wall time (s) of ``device_seconds`` at step ``dt`` with the duty program."""
    steps = int(round(device_seconds / dt))
    duties = [duty(k * dt) for k in range(steps)]  # precomputed: time the plant only
    best = math.inf
    for _ in range(repeats):
        plant = SmaServoPlant(params)
        step = plant.step
        start = time.perf_counter()
        for d in duties:
            step(d, dt)
        best = min(best, time.perf_counter() - start)
    return best


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--repeats', type=int, default=5, help='timing repeats (best kept)')
    args = parser.parse_args(argv)
    configs = configurations()
    print('Speed: 60 s of device time at a 1 ms step (best of %d)' % args.repeats)
    print(f'  {"config":6} {"run":10} {"wall, s":>8} {"real-time x":>12} {"us/step":>8}')
    worst = 0.0
    for name, params in configs.items():
        for run in ('sine duty', 'full pulse'):
            duty, _ = representative_runs(params)[run]
            wall = time_plant(params, duty, repeats=args.repeats)
            worst = max(worst, wall)
            print(f'  {name:6} {run:10} {wall:8.3f} {60.0 / wall:12.0f} {wall / 60e3 * 1e6:8.2f}')
    verdict = 'OK' if worst <= BUDGET else 'OVER BUDGET'
    print(f'  slowest {worst:.3f} s, budget {BUDGET} s (>= {60.0 / BUDGET:.0f}x): {verdict}')
    print()
    print('Integrator error: 1 ms step against 0.1 ms, same zero-order-held duty')
    print(f'  {"config":6} {"run":10} {"angle, deg":>11} {"temp, K":>10} {"xi":>10}')
    for name, params in configs.items():
        for run, (duty, duration) in representative_runs(params).items():
            error = integrator_error(params, duty, duration, dt=1e-3, refinement=10)
            print(f'  {name:6} {run:10} {math.degrees(error.angle):11.2e} '
                  f'{error.temperature:10.2e} {error.fraction:10.2e}')
    return 0 if worst <= BUDGET else 1


if __name__ == '__main__':
    sys.exit(main())
