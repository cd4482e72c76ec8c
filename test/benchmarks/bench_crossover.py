"""Study (issue 11): can ONE physical parameter set give Fig. 10's 8-10 V crossover, Fig. 9's
tracking frequencies and the tube's motion at 5 V together?

Prints numbers; not collected by pytest. Run from the workspace top, on one core::

    PYTHONPATH=src/bowden_servo_ros nice -n 19 python3 test/benchmarks/bench_crossover.py \
        [--quick] [--candidates 6]

``--quick`` is a coarse grid (about 5 min of one core); the default full grid takes about
20 min (5760 sets, ~15 000 step-cycle runs, then 12 tracking runs per set given Fig. 9). The
run time is printed at the end, with the load average.

What it shows, in order:

1. The physical box (`box`), each bound with its reason, the numbers computed here: the
   wire-tube conductance G_wt from a concentric air gap to the PTFE wall's conductance from its
   bore to its mass-centroid radius (the most a wire lying on the wall can have to the tube
   node); the bare wire's h from natural convection and radiation, and the bare step cycle's
   cooling time at each h beside Dynalloy's still-air cooling time; tube h 121 W/(m^2 K)
   [paper] (60 and 200 run too, marked as beyond the facts); C_sigma 6 / 9.5 / 13 MPa/K; the
   "70 degC" and "90 degC" alloys; ambient 20 and 25 degC; the step-cycle protocol rise/fall
   0.9/0.1 and 0.8/0.2, timed on the second cycle (characterisation's) or once periodic
   (cycles until the cycle time changes by < 1 %).
2. The cheap screen, every set of the grid: Fig. 10's crossover (step cycles on a 0.5 V grid
   from 5 to 15 V, crossover interpolated linearly in t_tube - t_bare, the way
   `cycle_time_sweep` does after its bisection; checked against `cycle_time_sweep` itself on
   the default set and on the best sets) and whether the tube completes its step cycle
   (0.9/0.1, the whole stroke) at 5 V.
3. Fig. 9 (`tracking_frequency`, `characterisation.QUICK`'s settings, 10 V supply) for every
   set with a crossover >= 8 V and motion at 5 V, else for the ``--candidates`` sets nearest
   to the goals, with the drive ``amplitude`` (itself a stated calibration) scanned 0.5-1.0.
4. Outside the box, at the default other values: the smallest G_wt and the smallest bare h
   that give a crossover >= 8 V, and whether the tube then still moves at 5 V.
5. A summary line: the best physical set (nearest to all goals, by the score printed with it)
   and the goals it misses, by how much.
"""

import argparse
import itertools
import math
import os
import sys
import time

from bowden_servo_ros.core.errors import ParameterError
from bowden_servo_ros.core.model.characterisation import (
    QUICK, configurations, cycle_time_sweep, plant_of, step_cycle, stroke_angles,
    tracking_frequency)
from bowden_servo_ros.core.model.plant import PlantParameters
from bowden_servo_ros.core.model.truth import TRUTH_BOUNDS, TruthParameters

# --- Device facts: [paper] the seed paper, [datasheet] Dynalloy Flexinol and PTFE tables, [lit] ---
WIRE_DIAMETER = 0.25e-3        # m [paper]
WIRE_LENGTH = 0.200            # m [paper]
TUBE_ID, TUBE_OD = 0.794e-3, 1.5875e-3   # m [paper]
K_PTFE = (0.23, 0.25)          # W/(m K) [datasheet]
K_AIR_25C = 0.026              # W/(m K) near 25 degC [lit] (0.028 at 50 degC)
STEFAN_BOLTZMANN = 5.670e-8    # W/(m^2 K^4)
EMISSIVITY = (0.1, 0.7)        # NiTi wire, bright to oxidised [lit]
DYNALLOY_COOLING = {'70': 5.5, '90': 4.5}   # s, still-air cooling of a 0.25 mm wire [datasheet]
ALLOYS = {'70': (73.0, 47.0), '90': (93.0, 67.0)}   # C_A, C_M degC: (As+Af)/2, (Ms+Mf)/2 [lit]

# --- Goals (issue 11) -------------------------------------------------------------------------
GOAL_TUBE_HZ, GOAL_BARE_HZ, GOAL_FREQ_TOL = 0.10, 0.08, 0.15   # Fig. 9, within 15 %
GOAL_LEAD = (0.15, 0.35)         # Fig. 9: f_tube / f_bare - 1
GOAL_CROSSOVER = (8.0, 10.0)     # V, Fig. 10
MOTION_VOLTAGE = 5.0             # V: the tube completes its 0.9/0.1 step cycle
PERIODIC_TOL, MAX_CYCLES = 0.01, 40


def air_gap_conductance(k_air=K_AIR_25C):
    """W/K, wire centred in the bore: 2 pi k l / ln(r_in / r_w)."""
    return 2 * math.pi * k_air * WIRE_LENGTH / math.log(TUBE_ID / WIRE_DIAMETER)


def centroid_radius():
    """m, the PTFE wall's mass-centroid radius, 2/3 (r_o^3 - r_i^3) / (r_o^2 - r_i^2)."""
    r_i, r_o = TUBE_ID / 2, TUBE_OD / 2
    return 2.0 / 3.0 * (r_o ** 3 - r_i ** 3) / (r_o ** 2 - r_i ** 2)


def wall_conductance(k_ptfe):
    """W/K, PTFE from the bore to the centroid radius, over the whole bore (an upper bound for
    a wire touching it along one line)."""
    return 2 * math.pi * k_ptfe * WIRE_LENGTH / math.log(centroid_radius() / (TUBE_ID / 2))


def air_properties(film_k):
    """k W/(m K), nu m^2/s, Pr of air at 1 atm and ``film_k`` K (Sutherland, power-law k)."""
    k = 0.0241 * (film_k / 273.15) ** 0.81
    mu = 1.716e-5 * (film_k / 273.15) ** 1.5 * (273.15 + 110.4) / (film_k + 110.4)
    return k, mu / (101325.0 / (287.05 * film_k)), 0.71


def natural_convection_h(ambient, excess):
    """h W/(m^2 K) of a horizontal 0.25 mm cylinder ``excess`` K above ``ambient`` degC: the
    smaller and the larger of Morgan's (Nu = 0.675 Ra^0.058, Ra < 1e-2; 1.02 Ra^0.148 above)
    and Churchill-Chu's correlations."""
    film = ambient + 0.5 * excess + 273.15
    k, nu, pr = air_properties(film)
    ra = 9.81 / film * excess * WIRE_DIAMETER ** 3 / nu ** 2 * pr
    morgan = 0.675 * ra ** 0.058 if ra < 1e-2 else 1.02 * ra ** 0.148
    churchill = (0.60 + 0.387 * ra ** (1 / 6) / (1 + (0.559 / pr) ** (9 / 16)) ** (8 / 27)) ** 2
    return tuple(n * k / WIRE_DIAMETER for n in sorted((morgan, churchill))), ra


def radiation_h(ambient, excess, emissivity):
    t_w, t_a = ambient + excess + 273.15, ambient + 273.15
    return emissivity * STEFAN_BOLTZMANN * (t_w ** 2 + t_a ** 2) * (t_w + t_a)


G_WT_LOW = air_gap_conductance()
G_WT_HIGH = wall_conductance(K_PTFE[1])
# The bare wire's h: natural convection + radiation over the cooling's excess (the wire
# cools from Af + shift, ~85-110 degC, to Mf, ~45-65 degC: 20-80 K above 20-25 degC), widened
# to what Dynalloy's still-air cooling time implies (printed by `print_box`): 45 to 100.
H_BARE_BOX = (45.0, 100.0)


def box(quick):
    """The grid inside the physical box (plus tube h 60 and 200, beyond the facts)."""
    if quick:
        return {'g_wt': (G_WT_LOW, 0.1, 0.3, G_WT_HIGH), 'h_bare': (45.0, 75.0, 100.0),
                'h_tube': (121.0, 60.0), 'c_sigma': (6e6, 13e6), 'alloy': ('70', '90'),
                'ambient': (22.0,), 'threshold': ((0.9, 0.1), (0.8, 0.2)),
                'mode': ('second', 'periodic'), 'step': 0.5}
    return {'g_wt': (G_WT_LOW, 0.05, 0.1, 0.2, 0.3, 0.45, 0.6, G_WT_HIGH),
            'h_bare': (45.0, 60.0, 75.0, 90.0, 100.0), 'h_tube': (121.0, 60.0, 200.0),
            'c_sigma': (6e6, 9.5e6, 13e6), 'alloy': ('70', '90'), 'ambient': (20.0, 25.0),
            'threshold': ((0.9, 0.1), (0.8, 0.2)), 'mode': ('second', 'periodic'),
            'step': 0.5}


class StudyParameters(TruthParameters):
    """`TruthParameters` with the plant's bounds but G_wt up to 20 W/K: ONLY for the
    beyond-the-box scans of part 4 (TRUTH_BOUNDS stops at 1 W/K; its other entries are not
    checked here, and part 4 leaves them at their defaults)."""

    def __post_init__(self):
        PlantParameters.__post_init__(self)
        if not 0.001 <= self.wire_tube_conductance <= 20.0:
            raise ParameterError('wire_tube_conductance', self.wire_tube_conductance,
                                 'study range 0.001-20 W/K')


def truth(g_wt=0.3, h_bare=110.0, h_tube=121.0, c_sigma=6e6, alloy='70', ambient=22.0,
          cls=TruthParameters):
    c_a, c_m = ALLOYS[alloy]
    return cls(wire_tube_conductance=g_wt, bare_wire_heat_transfer_coefficient=h_bare,
               heat_transfer_coefficient=h_tube, stress_coefficient=c_sigma,
               austenite_centre_temperature=c_a, martensite_centre_temperature=c_m,
               ambient_temperature=ambient)


# --- Step cycles ------------------------------------------------------------------------------

def cycle_times(params, voltage, rise, fall, dt=1e-3, heat_timeout=60.0, cool_timeout=120.0):
    """(second, periodic, heating, cooling, cycles) in s: `step_cycle`'s loop (same thresholds,
    timeouts, start cold) run on until the cycle time changes by < 1 %. ``second`` is
    `step_cycle(cycles=2)`'s cycle time; ``periodic`` the first cycle k >= 2 within 1 % of
    cycle k-1 (inf if a cycle fails; the last one if MAX_CYCLES pass), with its parts."""
    params = params.with_values(supply_voltage=voltage)
    rest, full = stroke_angles(params)
    up, down = rest + rise * (full - rest), rest + fall * (full - rest)
    plant = plant_of(params)
    step = plant.step
    heat_steps, cool_steps = int(round(heat_timeout / dt)), int(round(cool_timeout / dt))
    times = []
    for k in range(MAX_CYCLES):
        for n in range(1, heat_steps + 1):
            step(1.0, dt)
            if plant.angle >= up:
                break
        else:
            times.append((math.inf, math.inf))
            break
        heating = n * dt
        for n in range(1, cool_steps + 1):
            step(0.0, dt)
            if plant.angle <= down:
                break
        else:
            times.append((heating, math.inf))
            break
        times.append((heating, n * dt))
        if k >= 1 and abs(sum(times[-1]) - sum(times[-2])) <= PERIODIC_TOL * sum(times[-2]):
            break
    second = sum(times[1]) if len(times) >= 2 else math.inf
    return second, sum(times[-1]), times[-1][0], times[-1][1], len(times)


class Sweeps:
    """Step-cycle sweeps over the voltage grid, cached by what each configuration depends on
    (the tube not on the bare h, the bare wire not on G_wt or the tube's h)."""

    def __init__(self, voltages):
        self.voltages = voltages
        self.cache = {}
        self.runs = 0

    def sweep(self, config, params, rise, fall):
        # the values the configuration does not use set to fixed ones: one key per physics
        unused = ({'bare_wire_heat_transfer_coefficient': 110.0} if config == 'tube' else
                  {'wire_tube_conductance': 0.3, 'heat_transfer_coefficient': 121.0})
        params = params.with_values(**unused)
        key = (config, params, rise, fall)
        if key not in self.cache:
            p = configurations(params)[config]
            self.cache[key] = [cycle_times(p, v, rise, fall) for v in self.voltages]
            self.runs += len(self.voltages)
        return self.cache[key]


def crossover(voltages, tube, bare):
    """V where t_tube - t_bare goes from > 0 to <= 0 (first such pair), linear between grid
    points (`cycle_time_sweep`'s rule); 5.0 - 1e-9 flags 'already faster at 5 V'; nan: none."""
    lead = [t - b for t, b in zip(tube, bare)]
    if lead[0] <= 0.0:
        return voltages[0] - 1e-9
    for i in range(len(lead) - 1):
        if lead[i] > 0.0 >= lead[i + 1]:
            lo, hi = voltages[i], voltages[i + 1]
            if math.isinf(lead[i]):
                return hi
            if math.isinf(lead[i + 1]):
                return lo
            return lo + (hi - lo) * lead[i] / (lead[i] - lead[i + 1])
    return math.nan


def fmt_x(x):
    if math.isnan(x):
        return '>15'
    return '<=5' if x < 5.0 else f'{x:.2f}'


# --- Fig. 9 -----------------------------------------------------------------------------------

_TRACK = {}


def track(params, config, amplitude):
    """Fig. 9's 70 % frequency (Hz), QUICK settings at 10 V; a wider bracket if QUICK's does
    not hold it; nan if none does."""
    p = configurations(params.with_values(supply_voltage=10.0))[config]
    key = (p, amplitude)
    if key not in _TRACK:
        value = math.nan
        for bracket in (QUICK.bracket, (0.021, 1.0)):
            try:
                value = tracking_frequency(
                    p, reference_frequency=QUICK.reference_frequency, bracket=bracket,
                    iterations=QUICK.iterations, dt=QUICK.dt, settle_time=QUICK.settle_time,
                    amplitude=amplitude).frequency
                break
            except ParameterError:
                continue
        _TRACK[key] = value
    return _TRACK[key]


def fig9_misses(f_tube, f_bare):
    """(tube, bare, lead) misses beyond the goals' tolerances, as fractions; nan -> 1."""
    if math.isnan(f_tube) or math.isnan(f_bare):
        return 1.0, 1.0, 1.0
    lead = f_tube / f_bare - 1.0
    return (max(0.0, abs(f_tube / GOAL_TUBE_HZ - 1.0) - GOAL_FREQ_TOL),
            max(0.0, abs(f_bare / GOAL_BARE_HZ - 1.0) - GOAL_FREQ_TOL),
            max(0.0, GOAL_LEAD[0] - lead, lead - GOAL_LEAD[1]))


def crossover_miss(x):
    if math.isnan(x):
        return 5.0   # no crossover up to 15 V: at least 5 V beyond the goal
    return max(0.0, GOAL_CROSSOVER[0] - x, x - GOAL_CROSSOVER[1])


def score(x, moves, misses=(0.0, 0.0, 0.0)):
    """Distance to all goals: crossover miss / 1 V + (1 if no 5 V motion) + each Fig. 9 miss
    over its tolerance (0.15 for the frequencies, 0.10 for the lead)."""
    return (crossover_miss(x) + (0.0 if moves else 1.0) + misses[0] / GOAL_FREQ_TOL
            + misses[1] / GOAL_FREQ_TOL + misses[2] / 0.10)


# --- Parts ------------------------------------------------------------------------------------

def print_box(grid):
    print('1. The physical box')
    print(f'  G_wt low  {G_WT_LOW:.4f} W/K: wire centred in the bore, air gap 2 pi k_air l / '
          f'ln(r_in/r_w), k_air {K_AIR_25C} W/(m K) [lit], ln = '
          f'{math.log(TUBE_ID / WIRE_DIAMETER):.3f} (0.030 W/K at k_air 0.028, 50 degC)')
    lo, hi = (wall_conductance(k) for k in K_PTFE)
    print(f'  G_wt high {G_WT_HIGH:.4f} W/K: PTFE from the bore r_i {TUBE_ID / 2 * 1e3:.4f} mm '
          f'to the mass-centroid radius {centroid_radius() * 1e3:.4f} mm, 2 pi k l / '
          f'ln(r_c/r_i), k {K_PTFE[0]}-{K_PTFE[1]} W/(m K) [datasheet] -> {lo:.3f}-{hi:.3f} '
          'W/K; the whole wall (to r_o) is '
          f'{2 * math.pi * K_PTFE[1] * WIRE_LENGTH / math.log(TUBE_OD / TUBE_ID):.3f} W/K. '
          'A wire touching the bore along a line has less.')
    print(f'  TRUTH_BOUNDS (the code): G_wt {TRUTH_BOUNDS["wire_tube_conductance"][:2]} W/K')
    print('  bare-wire h, horizontal 0.25 mm wire in still air: natural convection (Morgan / '
          'Churchill-Chu) + radiation, eps 0.1-0.7:')
    for ambient in (20.0, 25.0):
        for excess in (20.0, 40.0, 60.0, 80.0):
            (h_lo, h_hi), ra = natural_convection_h(ambient, excess)
            r_lo, r_hi = (radiation_h(ambient, excess, e) for e in EMISSIVITY)
            print(f'    ambient {ambient:4.1f} degC, wire +{excess:4.1f} K: Ra {ra:.1e}, '
                  f'h_conv {h_lo:5.1f}-{h_hi:5.1f}, h_rad {r_lo:4.1f}-{r_hi:4.1f}, total '
                  f'{h_lo + r_lo:5.1f}-{h_hi + r_hi:5.1f} W/(m^2 K)')
    print("  bare step cycle's cooling (0.9 -> 0.1 of the stroke, 2nd cycle, 5 V, 22 degC) "
          f'against Dynalloy still air {DYNALLOY_COOLING} s:')
    hs = (45.0, 60.0, 75.0, 90.0, 100.0, 110.0, 130.0)
    print('    alloy C_sigma  ' + ' '.join(f'h={h:<5g}' for h in hs))
    for alloy in ALLOYS:
        for c_sigma in (6e6, 13e6):
            row = [step_cycle(configurations(truth(h_bare=h, c_sigma=c_sigma, alloy=alloy))
                              ['bare'], MOTION_VOLTAGE).cooling_time for h in hs]
            print(f'    {alloy:5} {c_sigma / 1e6:5.1f}    ' + ' '.join(f'{c:7.2f}' for c in row))
    print(f'  -> h_bare box {H_BARE_BOX} W/(m^2 K): the correlations give ~64-85; Nu 0.45 '
          "(the plant docstring's) ~47; Dynalloy's 5.5 s (70 degC alloy) needs ~90-100, its "
          '4.5 s (90 degC) ~60-65')
    print('  tube h 121 W/(m^2 K) [paper]; 60 and 200 run as BEYOND the facts (marked *)')
    print('  C_sigma 6 / 9.5 / 13 MPa/K [lit]; alloys "70" C_A/C_M 73/47, "90" 93/67 degC [lit]; '
          'ambient 20-25 degC; protocol rise/fall 0.9/0.1, 0.8/0.2, 2nd cycle or periodic')
    def show(values):
        return '(' + ', '.join(f'{v:.4g}' if isinstance(v, float) else str(v)
                               for v in values) + ')'

    print('  grid: ' + ', '.join(f'{k} {show(v)}' for k, v in grid.items() if k != 'step')
          + f', voltages 5-15 V every {grid["step"]} V')
    print()


def screen(grid, sweeps):
    """Every grid set: (set dict, crossover V, moves at 5 V, t_tube(5 V) s)."""
    rows = []
    keys = ('g_wt', 'h_bare', 'h_tube', 'c_sigma', 'alloy', 'ambient', 'threshold', 'mode')
    v = sweeps.voltages
    i5 = v.index(MOTION_VOLTAGE)
    for values in itertools.product(*(grid[k] for k in keys)):
        s = dict(zip(keys, values))
        p = truth(s['g_wt'], s['h_bare'], s['h_tube'], s['c_sigma'], s['alloy'], s['ambient'])
        rise, fall = s['threshold']
        col = 0 if s['mode'] == 'second' else 1
        tube = sweeps.sweep('tube', p, rise, fall)
        bare = sweeps.sweep('bare', p, rise, fall)
        whole = sweeps.sweep('tube', p, 0.9, 0.1)[i5]   # the whole stroke at 5 V
        x = crossover(v, [r[col] for r in tube], [r[col] for r in bare])
        rows.append((s, x, math.isfinite(whole[col]), whole[col],
                     (tube[i5][col], bare[i5][col])))
    return rows


def set_label(s):
    star = '' if s['h_tube'] == 121.0 else '*'
    return (f'G_wt {s["g_wt"]:.3f} h_bare {s["h_bare"]:5.1f} h_tube {s["h_tube"]:5.1f}{star:1} '
            f'C_s {s["c_sigma"] / 1e6:4.1f} alloy {s["alloy"]} amb {s["ambient"]:4.1f} '
            f'{s["threshold"][0]}/{s["threshold"][1]} {s["mode"]:8}')


def print_screen(rows, grid):
    print('2. Screen: Fig. 10 crossover and the tube\'s whole-stroke cycle at 5 V')
    phys = [r for r in rows if r[0]['h_tube'] == 121.0]
    for name, subset in (('physical (tube h 121)', phys), ('all (tube h 60/121/200)', rows)):
        moving = [r for r in subset if r[2]]
        hit = [r for r in subset if not math.isnan(r[1]) and r[1] >= GOAL_CROSSOVER[0]]
        both = [r for r in hit if r[2]]
        best = max((r[1] for r in moving if not math.isnan(r[1])), default=math.nan)
        top = max((r for r in subset if not math.isnan(r[1])), key=lambda r: r[1])
        print(f'  {name}: {len(subset)} sets, {len(moving)} move at 5 V, {len(hit)} cross at '
              f'>= 8 V, {len(both)} both; highest crossover with 5 V motion {fmt_x(best)} V, '
              f'with or without {fmt_x(top[1])} V ({set_label(top[0])}, moves: {top[2]})')
    print('  highest crossover with 5 V motion, per alloy / protocol (physical box):')
    for alloy in grid['alloy']:
        for threshold in grid['threshold']:
            for mode in grid['mode']:
                sub = [r for r in phys if r[0]['alloy'] == alloy and r[2]
                       and r[0]['threshold'] == threshold and r[0]['mode'] == mode
                       and not math.isnan(r[1])]
                if not sub:
                    print(f'    alloy {alloy} {threshold} {mode}: no moving set')
                    continue
                r = max(sub, key=lambda r: r[1])
                print(f'    {set_label(r[0])}: crossover {fmt_x(r[1])} V, t_tube(5 V) '
                      f'{r[3]:.2f} s')
    print('  lowest G_wt in the grid that crosses at >= 8 V, per alloy (physical box; motion?):')
    for alloy in grid['alloy']:
        sub = [r for r in phys if r[0]['alloy'] == alloy and not math.isnan(r[1])
               and r[1] >= GOAL_CROSSOVER[0]]
        if sub:
            r = min(sub, key=lambda r: (r[0]['g_wt'], -r[1]))
            print(f'    {set_label(r[0])}: crossover {fmt_x(r[1])} V, moves at 5 V: {r[2]}')
        else:
            print(f'    alloy {alloy}: none')
    # The key tables: crossover (V) by G_wt and h_bare, 0.9/0.1, 2nd cycle, lowest ambient.
    amb = grid['ambient'][0]
    cases = [(alloy, c_sigma, 121.0) for alloy in grid['alloy']
             for c_sigma in (grid['c_sigma'][0], grid['c_sigma'][-1])]
    cases += [(alloy, grid['c_sigma'][-1], h) for h in grid['h_tube'] if h != 121.0
              for alloy in grid['alloy']]
    for alloy, c_sigma, h_tube in cases:
        print(f'  crossover V (m: tube moves at 5 V), alloy {alloy}, C_s {c_sigma / 1e6:g} '
              f'MPa/K, tube h {h_tube:g}{"" if h_tube == 121.0 else " (BEYOND the facts)"}, '
              f'amb {amb:g}, 0.9/0.1 2nd cycle:')
        print('    G_wt \\ h_bare ' + ' '.join(f'{h:>7g}' for h in grid['h_bare']))
        for g in grid['g_wt']:
            cells = []
            for h in grid['h_bare']:
                r = next(r for r in rows if r[0]['g_wt'] == g and r[0]['h_bare'] == h
                         and r[0]['alloy'] == alloy and r[0]['c_sigma'] == c_sigma
                         and r[0]['h_tube'] == h_tube and r[0]['ambient'] == amb
                         and r[0]['threshold'] == (0.9, 0.1) and r[0]['mode'] == 'second')
                cells.append(f'{fmt_x(r[1]):>6}{"m" if r[2] else " "}')
            print(f'    {g:13.3f} ' + ' '.join(cells))
    print()


def verify(s, voltages=tuple(5.0 + 0.5 * i for i in range(21))):
    """The crossover of set ``s`` by `cycle_time_sweep` itself (2nd-cycle protocol only)."""
    if s['mode'] != 'second':
        return math.nan
    p = truth(s['g_wt'], s['h_bare'], s['h_tube'], s['c_sigma'], s['alloy'], s['ambient'])
    rise, fall = s['threshold']
    return cycle_time_sweep(p, voltages, rise=rise, fall=fall).crossover_voltage


def fig9(rows, count, amplitudes):
    """Fig. 9 on the sets that pass the screen, else on the ``count`` nearest ones."""
    print('3. Fig. 9 (QUICK settings, 10 V), amplitude scanned', amplitudes)
    def thermal(r):
        return tuple(r[0][x] for x in ('g_wt', 'h_bare', 'h_tube', 'c_sigma', 'alloy',
                                       'ambient'))

    def physical(r):
        return r[0]['h_tube'] == 121.0

    passed = sorted((r for r in rows if r[2] and not math.isnan(r[1])
                     and r[1] >= GOAL_CROSSOVER[0]), key=lambda r: abs(r[1] - 9.0))
    chosen = [r for r in passed if physical(r)][:12] + [r for r in passed
                                                        if not physical(r)][:2]
    print(f'  {len(passed)} sets pass the screen (crossover >= 8 V and 5 V motion), '
          f'{sum(map(physical, passed))} of them physical (tube h 121)')
    if not any(map(physical, passed)):
        print('  NO physical set passes: Fig. 9 on the nearest physical ones (distinct thermal '
              'parameters): per G_wt the moving one with the highest crossover (Fig. 9 '
              'trades against the crossover along G_wt), the moving ones with the highest '
              'crossover, then the non-moving ones with the highest crossover')
        phys = [r for r in rows if physical(r) and not math.isnan(r[1])]
        moving = sorted((r for r in phys if r[2]), key=lambda r: -r[1])
        for g in sorted({r[0]['g_wt'] for r in moving}):
            chosen.append(next(r for r in moving if r[0]['g_wt'] == g))
        still = sorted((r for r in phys if not r[2]), key=lambda r: -min(r[1], 9.0))
        for group, n in ((moving, count - count // 3), (still, count // 3)):
            picked = []
            for r in group:
                if thermal(r) not in {thermal(c) for c in chosen + picked}:
                    picked.append(r)
                if len(picked) == n:
                    break
            chosen += picked
    if not any(not physical(r) for r in passed):
        beyond = [r for r in rows if not physical(r) and r[2] and not math.isnan(r[1])]
        if beyond:
            chosen.append(max(beyond, key=lambda r: r[1]))
            print('  and on the moving beyond-the-facts set (tube h 60/200) with the highest '
                  'crossover')
    results = []
    for s, x, moves, t5, _ in chosen:
        p = truth(s['g_wt'], s['h_bare'], s['h_tube'], s['c_sigma'], s['alloy'], s['ambient'])
        best = None
        cells = []
        for a in amplitudes:
            ft, fb = track(p, 'tube', a), track(p, 'bare', a)
            m = fig9_misses(ft, fb)
            cells.append(f'{a:g}:{ft:.3f}/{fb:.3f}')
            sc = score(x, moves, m)
            if best is None or sc < best[0]:
                best = (sc, a, ft, fb, m)
        check = verify(s)
        results.append((best[0], s, x, moves, t5, best, check))
        print(f'  {set_label(s)}: crossover {fmt_x(x)} V (cycle_time_sweep '
              f'{fmt_x(check) if not math.isnan(check) else "-"}), 5 V motion {moves}; '
              f'f_tube/f_bare Hz by amplitude ' + ' '.join(cells))
        sys.stdout.flush()
    print()
    return results


def outside(step):
    print('4. Outside the box, the default other values (70 degC alloy, C_s 6, tube h 121, '
          'h_bare 110, 22 degC, 0.9/0.1, 2nd cycle); "no crossover up to 15 V" counts as '
          '>= 8 V')
    voltages = [5.0 + step * i for i in range(int(round(10.0 / step)) + 1)]
    sweeps = Sweeps(voltages)
    i5 = voltages.index(MOTION_VOLTAGE)

    def at(**values):
        params = truth(cls=StudyParameters, **values)
        tube = sweeps.sweep('tube', params, 0.9, 0.1)
        bare = sweeps.sweep('bare', params, 0.9, 0.1)
        x = crossover(voltages, [r[0] for r in tube], [r[0] for r in bare])
        return (math.inf if math.isnan(x) else x), tube[i5][0], bare[i5][0]

    corner = {'g_wt': G_WT_HIGH, 'c_sigma': 13e6}
    scans = (
        ('G_wt', 'g_wt', {}, (0.01, 0.015, 0.02, 0.028, 0.1, 0.3, 0.5, G_WT_HIGH, 1.0, 1.5,
                              2.0, 3.0, 5.0, 10.0, 20.0), 'W/K'),
        ('h_bare', 'h_bare', {}, (45.0, 75.0, 110.0, 150.0, 200.0, 300.0, 400.0, 500.0, 700.0,
                                  1000.0), 'W/(m^2 K)'),
        ('h_bare at the moving physical corner (G_wt %.3f, C_s 13)' % G_WT_HIGH, 'h_bare',
         corner, (45.0, 75.0, 100.0, 110.0, 130.0, 150.0, 200.0, 300.0), 'W/(m^2 K)'))
    for name, key, fixed, values, unit in scans:
        scan = [(v, at(**fixed, **{key: v})) for v in values]
        print(f'  {name} scan (V, t_tube / t_bare s at 5 V): ' + ', '.join(
            f'{v:.3g} -> {fmt_x(math.nan if math.isinf(x) else x)} V ({t5:.2f} / {b5:.2f})'
            for v, (x, t5, b5) in scan))
        # each boundary of "crossover >= 8 V", bisected in log between the scan's neighbours
        for (a, (xa, _, _)), (b, (xb, _, _)) in zip(scan, scan[1:]):
            if (xa >= GOAL_CROSSOVER[0]) == (xb >= GOAL_CROSSOVER[0]):
                continue
            hit, miss = (a, b) if xa >= GOAL_CROSSOVER[0] else (b, a)
            for _ in range(8):
                mid = math.sqrt(hit * miss)
                if at(**fixed, **{key: mid})[0] >= GOAL_CROSSOVER[0]:
                    hit = mid
                else:
                    miss = mid
            x, t5, b5 = at(**fixed, **{key: hit})
            side = 'largest' if hit < miss else 'smallest'
            print(f'  -> {side} {key} of a branch with a crossover >= 8 V: {hit:.3g} {unit} '
                  f'(crossover {fmt_x(math.nan if math.isinf(x) else x)} V); the tube at 5 V: '
                  f'{"moves, cycle %.2f s" % t5 if math.isfinite(t5) else "does NOT move"}'
                  + ('' if math.isfinite(b5) else '; the bare wire completes no cycle at '
                     '5 V, so the "crossover" there is the bare wire starting to move'))
    print()


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--quick', action='store_true', help='coarse grid (a few minutes)')
    parser.add_argument('--candidates', type=int, default=6,
                        help='sets given Fig. 9 when none passes the screen')
    args = parser.parse_args(argv)
    start_wall, start_cpu = time.perf_counter(), time.process_time()
    print(f'bench_crossover ({"quick" if args.quick else "full"}), load average '
          f'{os.getloadavg()[0]:.2f}')
    grid = box(args.quick)
    print_box(grid)
    step = grid['step']
    voltages = [5.0 + step * i for i in range(int(round(10.0 / step)) + 1)]
    sweeps = Sweeps(voltages)
    # The grid interpolation against cycle_time_sweep on the default set (README: 5.57 V).
    default = {'g_wt': 0.3, 'h_bare': 110.0, 'h_tube': 121.0, 'c_sigma': 6e6, 'alloy': '70',
               'ambient': 22.0, 'threshold': (0.9, 0.1), 'mode': 'second'}
    one = {k: (v,) for k, v in default.items()}
    grid_x = screen(one, sweeps)[0][1]
    periodic_x = screen(dict(one, mode=('periodic',)), sweeps)[0][1]
    tube = configurations(truth())['tube']
    same = cycle_times(tube, 6.0, 0.9, 0.1)[0] == step_cycle(tube, 6.0).cycle_time
    print(f'  check, default set (h_bare 110, G_wt 0.3, 70 degC, C_s 6): grid crossover '
          f'{fmt_x(grid_x)} V, cycle_time_sweep {fmt_x(verify(default))} V; periodic '
          f'{fmt_x(periodic_x)} V; cycle_times 2nd == step_cycle(cycles=2) at 6 V: {same}')
    print()
    rows = screen(grid, sweeps)
    print(f'  ({sweeps.runs} step-cycle runs, {time.process_time() - start_cpu:.0f} s CPU so '
          f'far, load average {os.getloadavg()[0]:.2f})')
    print_screen(rows, grid)
    amplitudes = (0.5, 0.6, 0.7, 0.8, 0.9, 1.0) if not args.quick else (0.5, 0.75, 1.0)
    results = fig9(rows, args.candidates, amplitudes)
    outside(step)
    phys = [r for r in results if r[1]['h_tube'] == 121.0]
    print('5. Summary')
    n_phys = sum(1 for r in rows if r[0]['h_tube'] == 121.0 and r[2] and not math.isnan(r[1])
                 and r[1] >= GOAL_CROSSOVER[0])
    print(f'  physical sets (tube h 121) with a crossover >= 8 V AND 5 V motion: {n_phys}'
          + ('' if n_phys else ' -> no physical set of this grid can meet all goals'))
    for name, pool in (('physical', phys),
                       ('physical with 5 V motion', [r for r in phys if r[3]]),
                       ('incl. tube h 60/200', results)):
        if not pool:
            continue
        sc, s, x, moves, t5, (_, a, ft, fb, m), check = min(pool, key=lambda r: r[0])
        misses = []
        if math.isnan(x) or crossover_miss(x) > 0:
            misses.append(f'crossover {fmt_x(x)} V (goal 8-10 V, by '
                          f'{crossover_miss(x):.2f} V)')
        if not moves:
            misses.append('no 5 V motion')
        if m[0] > 0:
            misses.append(f'f_tube {ft:.3f} Hz (goal 0.10 +-15 %, by {m[0] * 100:.0f} %)')
        if m[1] > 0:
            misses.append(f'f_bare {fb:.3f} Hz (goal 0.08 +-15 %, by {m[1] * 100:.0f} %)')
        if m[2] > 0:
            misses.append(f'tube ahead {(ft / fb - 1) * 100:.0f} % (goal 15-35 %)')
        verdict = ('*** MEETS ALL GOALS ***' if not misses else 'misses ' + '; '.join(misses))
        print(f'  best {name} set (score {sc:.2f}): {set_label(s)} amplitude {a:g}: '
              f'crossover {fmt_x(x)} V, f_tube {ft:.3f} / f_bare {fb:.3f} Hz, 5 V motion '
              f'{moves}: {verdict}')
    print('  score = crossover miss / 1 V + (1 without 5 V motion) + Fig. 9 misses beyond '
          'tolerance / 0.15 (frequencies), / 0.10 (lead)')
    wall, cpu = time.perf_counter() - start_wall, time.process_time() - start_cpu
    print(f'  run {wall:.0f} s wall, {cpu:.0f} s CPU, load average {os.getloadavg()[0]:.2f}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
