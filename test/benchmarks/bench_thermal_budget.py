"""Benchmark (prints numbers, not a test): the MCU's thermal budget against real use and abuse.

    .ci/ros python test/benchmarks/bench_thermal_budget.py [--quick] [--json FILE]

The firmware's budget (firmware/PROTOCOL.md, "Thermal budget") stores heat from the duty it
applies and the supply it measures, P = d V^2 / R_M, and sheds it with the device's time
constant; it cuts the heater once the stored heat reaches C x 115 K. Its twin
`FirmwareSafety` (the same integer arithmetic as firmware/src/safety.c) integrates here, one
1 ms tick at a time, the duty that the controller benchmark's moves apply
(core.control.moves.standard_moves run closed loop by core.control.closed_loop.simulate, SMC
and PID, on the nominal device) at 7, 10 and 12 V. Printed per supply: the highest share of the budget used
(goal: under 70 %); then, for full power held from cold at 5, 7, 10 and 12 V, the time to the
trip with the device's modelled temperature then (goal: it trips at every supply it can harm
the device at), against the first-order figure -tau ln(1 - dT_max G / P).
"""

import argparse
import json
import math
import pathlib
import sys

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1] / 'src/bowden_servo_ros'))

from bowden_servo_ros.core.control.closed_loop import simulate  # noqa: E402
from bowden_servo_ros.core.control.laws import ControllerConfig, make_controller  # noqa: E402
from bowden_servo_ros.core.link.mcu_emulator import (  # noqa: E402
    FirmwareSafety, SUPPLY_FULL_SCALE_MV)
from bowden_servo_ros.core.control.moves import standard_moves  # noqa: E402
from bowden_servo_ros.core.model.plant import PlantParameters, SmaServoPlant  # noqa: E402
from bowden_servo_ros.core.link.protocol import (  # noqa: E402
    ADC_FULL_SCALE, DEVICE_HEAT_CAPACITY_UJ_PER_K, DEVICE_RESISTANCE_MOHM, DEVICE_TAU_MS,
    DUTY_FULL_SCALE, FaultFlags, THERMAL_FULL_SCALE, THERMAL_LIMIT_CEILING_DK)

MOVE_SUPPLIES = (7.0, 10.0, 12.0)      # V: today's plant cannot move at 5 V (printed below)
HOLD_SUPPLIES = (5.0, 7.0, 10.0, 12.0)
USE_GOAL = 0.70
TRIPPED = int(FaultFlags.THERMAL_BUDGET_SPENT)


def supply_counts(volts):
    """What the MCU's supply ADC reads at ``volts`` (47k/10k divider, 12-bit counts)."""
    return min(ADC_FULL_SCALE, int(round(volts * 1000.0 / SUPPLY_FULL_SCALE_MV * ADC_FULL_SCALE)))


def budget_for(volts):
    """A `FirmwareSafety` at its boot values, enabled, with ``volts`` measured."""
    safety = FirmwareSafety(after_reset=False)
    safety.supply_sample(supply_counts(volts))
    safety.set_enabled(True, 0)
    return safety


def move_use(move, name, volts, seed):
    """Run ``move`` closed loop; return (highest budget use, trips) as the MCU counts them."""
    params = PlantParameters().with_values(supply_voltage=volts)
    trace = simulate(move, make_controller(name, ControllerConfig()), params=params, seed=seed)
    safety = budget_for(volts)
    per = int(round((trace.times[1] - trace.times[0]) * 1000.0))
    now, peak, trips = 0, 0, 0
    for duty in trace.duty:
        counts = int(round(duty * DUTY_FULL_SCALE))
        for _ in range(per):
            now += 1
            safety.command(counts, now)     # the host's SET_DUTY stream: fresh every tick
            safety.tick(now)
            peak = max(peak, safety.heat_uj)
            if safety.faults & TRIPPED:
                trips += 1
                safety.clear(TRIPPED, now)
    return peak / safety.heat_limit_uj, trips


def held_full_power(volts, limit_s=120.0):
    """Full duty from cold: (s to the trip or None, device temperature then degC, peak use)."""
    safety = budget_for(volts)
    plant = SmaServoPlant(PlantParameters().with_values(supply_voltage=volts))
    peak = 0
    for now in range(1, int(limit_s * 1000.0) + 1):
        safety.command(DUTY_FULL_SCALE, now)
        safety.tick(now)
        plant.step(safety.output() / DUTY_FULL_SCALE, 1e-3)
        peak = max(peak, safety.thermal_load())
        if safety.faults & TRIPPED:
            return now / 1000.0, plant.state.temperature, peak / THERMAL_FULL_SCALE
    return None, plant.state.temperature, peak / THERMAL_FULL_SCALE


def first_order_trip(volts):
    """-tau ln(1 - C dT_max / (tau P)) s with P = V^2 / R_M, or None if P never gets there."""
    power = volts ** 2 / (DEVICE_RESISTANCE_MOHM / 1000.0)
    tau = DEVICE_TAU_MS / 1000.0
    stored = DEVICE_HEAT_CAPACITY_UJ_PER_K * 1e-6 * THERMAL_LIMIT_CEILING_DK / 10.0
    ratio = stored / (tau * power)
    return -tau * math.log(1.0 - ratio) if ratio < 1.0 else None


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--quick', action='store_true', help='SMC only, first three moves')
    parser.add_argument('--json', help='also write the figures to this file')
    parser.add_argument('--seed', type=int, default=0)
    args = parser.parse_args()
    names = ('smc',) if args.quick else ('smc', 'pid')
    moves = standard_moves()[:3] if args.quick else standard_moves()
    conductance = DEVICE_HEAT_CAPACITY_UJ_PER_K * 1e-6 / (DEVICE_TAU_MS / 1000.0)
    limit_k = THERMAL_LIMIT_CEILING_DK / 10.0
    print(f'budget: C = {DEVICE_HEAT_CAPACITY_UJ_PER_K * 1e-6:.3f} J/K, tau = '
          f'{DEVICE_TAU_MS / 1000.0:.2f} s (G = {conductance:.4f} W/K), R_M = '
          f'{DEVICE_RESISTANCE_MOHM / 1000.0:.2f} ohm, limit {limit_k:g} K of stored rise')
    out = {'moves': {}, 'use_per_supply': {}, 'full_power': {}}
    print('== the controller benchmark\'s moves: highest budget use (goal < 70 %) ==')
    for volts in MOVE_SUPPLIES:
        worst, worst_at, trips = 0.0, '', 0
        for move in moves:
            for name in names:
                use, tripped = move_use(move, name, volts, args.seed)
                trips += tripped
                out['moves'][f'{volts:g} V {move.name} {name}'] = use
                print(f'  {volts:4.1f} V  {move.name:24} {name:4} {100 * use:5.1f} %'
                      + (f'  TRIPPED {tripped}x' if tripped else ''), flush=True)
                if use > worst:
                    worst, worst_at = use, f'{move.name} ({name})'
        out['use_per_supply'][f'{volts:g}'] = worst
        print(f'{volts:4.1f} V: highest use {100 * worst:.1f} % in {worst_at}; trips {trips} '
              f'-> {"met" if worst < USE_GOAL and not trips else "NOT met"}', flush=True)
    print('== full power held from cold: time to the trip ==')
    for volts in HOLD_SUPPLIES:
        trip_s, temperature, peak = held_full_power(volts)
        expected = first_order_trip(volts)
        power = volts ** 2 / (DEVICE_RESISTANCE_MOHM / 1000.0)
        out['full_power'][f'{volts:g}'] = {'trip_s': trip_s, 'temperature_c': temperature,
                                           'peak_use': peak, 'first_order_s': expected}
        if trip_s is None:
            print(f'  {volts:4.1f} V: {power:5.1f} W on R_M, sheds it at '
                  f'{power / conductance:.0f} K of rise (< {limit_k:g} K): no trip in 120 s, '
                  f'peak use {100 * peak:.0f} %; device {temperature:.0f} degC')
        else:
            print(f'  {volts:4.1f} V: {power:5.1f} W on R_M: trips after {trip_s:.2f} s '
                  f'(first order {expected:.2f} s); device then {temperature:.0f} degC')
    # Why the moves are not run at 5 V: full power held there settles short of the stroke.
    plant = SmaServoPlant(PlantParameters().with_values(supply_voltage=5.0))
    for _ in range(60000):
        plant.step(1.0, 1e-3)
    print(f'5 V: today\'s lumped plant at full duty settles at {plant.state.temperature:.0f} degC '
          f'and {math.degrees(plant.angle):.1f} deg after 60 s: the moves cannot be run there '
          '(the goal\'s 5 V figure waits for the plant of the next issue)')
    out['five_volts'] = {'temperature_c': plant.state.temperature,
                         'angle_deg': math.degrees(plant.angle)}
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(out, indent=1) + '\n')


if __name__ == '__main__':
    main()
