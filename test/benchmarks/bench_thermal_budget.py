"""Benchmark (prints numbers, not a test): the MCU's thermal budget against real use and abuse.

    .ci/ros python test/benchmarks/bench_thermal_budget.py [--quick] [--json FILE]

The firmware's budget (firmware/PROTOCOL.md, "Thermal budget") models the device as two
thermal nodes, wire and tube, heated by P = d V^2 / R_A from the duty it applies and the supply
it measures; it cuts the heater once the wire's modelled rise above ambient reaches the limit
(100 K compiled). Its twin `FirmwareSafety` (the same integer arithmetic as
firmware/src/safety.c) integrates here, one 1 ms tick at a time, the duty that the controller
benchmark's moves apply (core.control.moves.standard_moves run closed loop by
core.control.closed_loop.simulate, SMC and PID designed on the design model, on the truth
plant) at 5, 7, 10 and 12 V. Printed per supply: the highest share of the budget used (goal:
under 70 %) beside the truth wire's own peak; then, for full power held from cold, the time to
the trip and the truth wire's temperature then (goal: it trips at every supply that would take
the wire past the limit), against the budget's model in floats.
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
from bowden_servo_ros.core.model.truth import (  # noqa: E402
    design_parameters, TruthParameters, TruthPlant)
from bowden_servo_ros.core.link.protocol import (  # noqa: E402
    ADC_FULL_SCALE, DEVICE_AMBIENT_CONDUCTANCE_UW_PER_K, DEVICE_RESISTANCE_MOHM,
    DEVICE_TUBE_HEAT_CAPACITY_UJ_PER_K, DEVICE_WIRE_HEAT_CAPACITY_UJ_PER_K,
    DEVICE_WIRE_TUBE_CONDUCTANCE_UW_PER_K, DUTY_FULL_SCALE, FaultFlags, THERMAL_FULL_SCALE,
    THERMAL_LIMIT_CEILING_DK)

MOVE_SUPPLIES = (5.0, 7.0, 10.0, 12.0)   # V: the paper's 5 V and the range above it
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
    """Run ``move`` closed loop on the truth plant; return (highest budget use, trips, the
    truth wire's peak temperature degC) as the MCU counts them."""
    params = TruthParameters().with_values(supply_voltage=volts)
    # As the controller node runs it: the design model of the truth plant, and its default
    # heating-lag budget (gains.heating_lag, 0.1 s).
    config = ControllerConfig(plant=design_parameters(params), heating_lag_s=0.1)
    plant = TruthPlant(params)
    trace = simulate(move, make_controller(name, config), plant=plant, seed=seed)
    safety = budget_for(volts)
    replay = TruthPlant(params)   # the same duties again, for the wire's temperature
    per = int(round((trace.times[1] - trace.times[0]) * 1000.0))
    now, peak, trips, wire = 0, 0, 0, -math.inf
    for duty in trace.duty:
        counts = int(round(duty * DUTY_FULL_SCALE))
        for _ in range(per):
            now += 1
            safety.command(counts, now)     # the host's SET_DUTY stream: fresh every tick
            safety.tick(now)
            replay.step(duty, 1e-3)
            wire = max(wire, replay.state.temperature)
            peak = max(peak, safety.thermal_load())
            if safety.faults & TRIPPED:
                trips += 1
                safety.clear(TRIPPED, now)
    return peak / THERMAL_FULL_SCALE, trips, wire


def held_full_power(volts, limit_s=120.0):
    """Full duty from cold: (s to the trip or None, truth wire degC then, peak use)."""
    safety = budget_for(volts)
    plant = TruthPlant(TruthParameters().with_values(supply_voltage=volts))
    peak = 0
    for now in range(1, int(limit_s * 1000.0) + 1):
        safety.command(DUTY_FULL_SCALE, now)
        safety.tick(now)
        plant.step(safety.output() / DUTY_FULL_SCALE, 1e-3)
        peak = max(peak, safety.thermal_load())
        if safety.faults & TRIPPED:
            return now / 1000.0, plant.state.temperature, peak / THERMAL_FULL_SCALE
    return None, plant.state.temperature, peak / THERMAL_FULL_SCALE


def budget_model(volts, limit_s=120.0, dt=1e-4):
    """The budget's two nodes in floats at a tenth of its step: (s to the limit or None,
    steady rise K)."""
    c_w = DEVICE_WIRE_HEAT_CAPACITY_UJ_PER_K * 1e-6
    c_t = DEVICE_TUBE_HEAT_CAPACITY_UJ_PER_K * 1e-6
    g_wt = DEVICE_WIRE_TUBE_CONDUCTANCE_UW_PER_K * 1e-6
    g_ta = DEVICE_AMBIENT_CONDUCTANCE_UW_PER_K * 1e-6
    power = volts ** 2 / (DEVICE_RESISTANCE_MOHM / 1000.0)
    steady = power * (1.0 / g_wt + 1.0 / g_ta)
    wire = tube = 0.0
    for n in range(int(limit_s / dt)):
        flow = g_wt * (wire - tube)
        wire, tube = wire + (power - flow) * dt / c_w, tube + (flow - g_ta * tube) * dt / c_t
        if wire >= THERMAL_LIMIT_CEILING_DK / 10.0:
            return (n + 1) * dt, steady
    return None, steady


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--quick', action='store_true', help='SMC only, first three moves')
    parser.add_argument('--json', help='also write the figures to this file')
    parser.add_argument('--seed', type=int, default=0)
    args = parser.parse_args()
    names = ('smc',) if args.quick else ('smc', 'pid')
    moves = standard_moves()[:3] if args.quick else standard_moves()
    limit_k = THERMAL_LIMIT_CEILING_DK / 10.0
    print(f'budget: wire C_w = {DEVICE_WIRE_HEAT_CAPACITY_UJ_PER_K * 1e-6:.4f} J/K, tube C_t = '
          f'{DEVICE_TUBE_HEAT_CAPACITY_UJ_PER_K * 1e-6:.3f} J/K, G_wt = '
          f'{DEVICE_WIRE_TUBE_CONDUCTANCE_UW_PER_K * 1e-6:.3f} W/K, G_ta = '
          f'{DEVICE_AMBIENT_CONDUCTANCE_UW_PER_K * 1e-6:.3f} W/K, R_A = '
          f'{DEVICE_RESISTANCE_MOHM / 1000.0:.3f} ohm; limit {limit_k:g} K of the wire\'s rise')
    out = {'moves': {}, 'use_per_supply': {}, 'full_power': {}}
    print('== the controller benchmark\'s moves: highest budget use (goal < 70 %) ==')
    for volts in MOVE_SUPPLIES:
        worst, worst_at, trips, hottest = 0.0, '', 0, -math.inf
        for move in moves:
            for name in names:
                use, tripped, wire = move_use(move, name, volts, args.seed)
                trips += tripped
                hottest = max(hottest, wire)
                out['moves'][f'{volts:g} V {move.name} {name}'] = {'use': use,
                                                                   'wire_peak_c': wire}
                print(f'  {volts:4.1f} V  {move.name:24} {name:4} {100 * use:5.1f} %  '
                      f'truth wire peak {wire:5.1f} degC'
                      + (f'  TRIPPED {tripped}x' if tripped else ''), flush=True)
                if use > worst:
                    worst, worst_at = use, f'{move.name} ({name})'
        out['use_per_supply'][f'{volts:g}'] = worst
        print(f'{volts:4.1f} V: highest use {100 * worst:.1f} % in {worst_at}; trips {trips}; '
              f'hottest truth wire {hottest:.1f} degC '
              f'-> {"met" if worst < USE_GOAL and not trips else "NOT met"}', flush=True)
    print('== full power held from cold: time to the trip ==')
    for volts in HOLD_SUPPLIES:
        trip_s, temperature, peak = held_full_power(volts)
        expected, steady = budget_model(volts)
        power = volts ** 2 / (DEVICE_RESISTANCE_MOHM / 1000.0)
        out['full_power'][f'{volts:g}'] = {'trip_s': trip_s, 'wire_temperature_c': temperature,
                                           'peak_use': peak, 'model_s': expected,
                                           'steady_rise_k': steady}
        if trip_s is None:
            print(f'  {volts:4.1f} V: {power:5.1f} W on R_A, the model settles at {steady:.0f} K '
                  f'of rise (< {limit_k:g} K): no trip in 120 s, peak use {100 * peak:.0f} %; '
                  f'truth wire {temperature:.0f} degC')
        else:
            print(f'  {volts:4.1f} V: {power:5.1f} W on R_A: trips after {trip_s:.2f} s '
                  f'(float model {expected:.2f} s); truth wire then {temperature:.0f} degC')
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(out, indent=1) + '\n')


if __name__ == '__main__':
    main()
