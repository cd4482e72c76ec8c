"""Print the LPV eigenvalue table (the paper's Table 1) and the controller design drawn from it.

Usage: ``lpv_table [--bare-only | --tube-only] [--supply-voltage V] [--control-rate HZ]``.
"""

import argparse
import math
import sys

from bowden_servo_ros.core.errors import ParameterError
from bowden_servo_ros.core.model.lpv import design_controller, lpv_table
from bowden_servo_ros.core.model.plant import PlantParameters

_HEADER = (f'{"branch":8} {"xi":>5} {"dxi/dT":>8} {"T":>6} {"hold":>6} {"pole_th":>8} '
           f'{"sens":>8} {"c_eff/c":>7} {"pole_d":>8} {"mech poles":>16} {"r":>2} '
           f'{"DC":>7} {"rate b":>7} {"heat":>6} {"cool":>6} {"angle":>6}')
_UNITS = (f'{"":8} {"":>5} {"1/K":>8} {"degC":>6} {"duty":>6} {"1/s":>8} {"1/s":>8} '
          f'{"":>7} {"1/s":>8} {"1/s":>16} {"":>2} {"deg/d":>7} {"deg/s/d":>7} '
          f'{"deg/s":>6} {"deg/s":>6} {"deg":>6}')


def format_table(rows):
    """The table as lines of text (angles in deg, d = unit duty)."""
    lines = [_HEADER, _UNITS]
    for s in rows:
        mech = '/'.join(f'{p.real:.0f}' for p in s.mechanical_poles)
        lines.append(
            f'{s.branch:8} {s.martensite_fraction:5.2f} {s.xi_slope:8.4f} {s.temperature:6.1f} '
            f'{s.hold_duty:6.3f} {s.thermal_pole:8.4f} {s.sensible_pole:8.4f} '
            f'{s.latent_shift:7.2f} {s.duty_pole:8.4f} {mech:>16} {s.relative_degree:2d} '
            f'{math.degrees(s.dc_gain):7.0f} {math.degrees(s.rate_gain):7.1f} '
            f'{math.degrees(s.heating_rate):6.0f} {math.degrees(s.cooling_rate):6.0f} '
            f'{math.degrees(s.angle):6.1f}')
    return lines


def report(params, control_rate_hz, label):
    """Table, summary and design for one plant, as lines of text."""
    rows = lpv_table(params)
    lines = [f'== {label} (supply {params.supply_voltage:g} V, ambient '
             f'{params.ambient_temperature:g} degC) ==']
    lines += format_table(rows)
    moving = [s for s in rows if s.xi_slope != 0.0]
    slowest = max(s.thermal_pole for s in moving)
    shift = max(s.latent_shift for s in moving)
    mech = min(abs(p.real) for s in rows for p in s.mechanical_poles)
    degrees = sorted({s.relative_degree for s in moving})
    lines += [
        f'dominant eigenvalue: heat transfer, {slowest:.4f} 1/s at peak transformation '
        f'(sensible only {rows[0].sensible_pole:.4f} 1/s); latent heat slows it by up to '
        f'{shift:.2f}x',
        f'mechanical poles from {mech:.0f} 1/s: {mech / abs(slowest):.0f}x faster than the '
        f'thermal pole',
        f'relative degree duty -> angle: {degrees} wherever dxi/dT != 0 (0 = the angle does not '
        f'see the duty: outside the transformation and right after a reversal, the hysteresis '
        f'gap): 3rd-order dynamics, so a 2nd-order sliding surface',
        'design (sliding surface s = (d/dt + gamma)(d/dt + alpha) e):']
    design = design_controller(params, control_rate_hz)
    lines += [f'  - {reason}' for reason in design.reasons]
    return lines


def main(argv=None):
    """Command-line entry point; returns the exit status."""
    parser = argparse.ArgumentParser(prog='lpv_table', description=__doc__.splitlines()[0])
    which = parser.add_mutually_exclusive_group()
    which.add_argument('--tube-only', action='store_true', help='only the Bowden tube')
    which.add_argument('--bare-only', action='store_true', help='only the bare wire in air')
    parser.add_argument('--supply-voltage', type=float, default=None, help='V (default: model)')
    parser.add_argument('--control-rate', type=float, default=200.0, help='Hz (default 200)')
    args = parser.parse_args(argv)
    plants = []
    if not args.bare_only:
        plants.append(('Bowden tube', {}))
    if not args.tube_only:
        plants.append(('bare wire in air', {'has_tube': False}))
    try:
        for label, changes in plants:
            if args.supply_voltage is not None:
                changes = dict(changes, supply_voltage=args.supply_voltage)
            params = PlantParameters(**changes)
            print('\n'.join(report(params, args.control_rate, label)))
            print()
    except ParameterError as error:
        print(f'lpv_table: {error}', file=sys.stderr)
        return 2
    return 0


if __name__ == '__main__':
    sys.exit(main())
