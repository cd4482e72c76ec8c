"""Grey-box identification of the truth plant from recorded experiments.

A `Record` is what a bag of `excite` (or of any run) holds for one servo: the applied duty and
the measured supply at the feedback samples, and the measured angle. `fit` finds the
`TruthParameters` whose simulation of the records' duties best matches their angles, by
bounded nonlinear least squares (scipy.optimize.least_squares, trust-region reflective: it
takes bounds natively, and the residuals are smooth enough in the parameters for a Gauss-Newton
method; a global method would cost hundreds of simulations for the 13 parameters).

* **The simulation** is the truth plant (`TruthPlant`) at ``dt`` (50 ms by default, against
  the feedback's 5 ms: the thermal nodes are solved exactly over a step and the mechanics are
  L-stable). The duty of a step is the mean of the applied duty times (V / V_max)^2 over it,
  the plant's supply set to the record's highest V_max: the same heat as the measured supply
  gave. The Jacobian's columns (one forward difference per parameter) are simulated in
  parallel on ``workers`` processes. They are not simulated as one numpy batch (`TruthBatch`):
  at 14 parameter sets a batch step costs ~200 numpy calls of ~1-2 us each, 0.3-0.4 ms,
  against 14 x 10 us for the scalar plant.
* **The step's error is corrected, not ignored.** On a noise-free record the true parameters
  leave 0.049 deg RMS at 50 ms against 0.024 deg (the quantisation) at 10 ms, an error as
  large as the potentiometer's noise and slow, so a fit at 50 ms alone lands several of its
  own standard errors from the truth (the friction 9 % off from a start at the truth). The
  fit therefore refines on the 50 ms step plus a defect, the difference between a 5 ms
  (`EXACT_DT`) and a 50 ms simulation at the current point, renewed each round
  (``refine_rounds``): one 5 ms simulation a round instead of 5 ms Jacobians.
* **Local minima.** From the defaults with every parameter free, the wire's specific heat
  (its heat capacity sets the 0.18 s time constant, and the conductances, the centres and the
  band can trade against it) runs into a wrong valley (a hidden device of seed 1: +93 %,
  the tube-air conductance 63 standard errors off, at a cost 1.6 times the minimum near the
  truth). So the search holds it (`HELD_FIRST`) at its start, and the refinement frees it
  from there and restarts from the refined point with it scaled by `RESTART_FACTORS`; the
  lowest cost wins (its message says which).
* **The parameters** (`FIT_PARAMETERS`) are the ones the issue names: the heat capacities (as
  the wire's and the tube's specific heats), the wire-tube and tube-air conductances (bare
  wire: its h), the transformation centres and steepness, the latent heat, the stroke mapping
  (the rest angle, which the potentiometer's offset cannot be told from, and the stroke angle),
  the band's preload and rate, and the Coulomb friction. Positive ones are fitted in log (a
  relative step, a factor as the interval), temperatures and angles as they are.
* **The uncertainty**: the sandwich covariance (`hac_covariance`) of the scores J_t r_t with
  Bartlett weights over `HAC_WINDOW` (10 s, about twice the tube's time constant, over which
  a model error stays correlated), 95 % intervals at 1.96 sigma. The residuals are far from
  white (lag-one autocorrelation ~0.4, still ~0.1 at 5 s), so s^2 (J^T J)^-1 with a count cut
  by the lag-one autocorrelation gave intervals that held the truth in 50 of 130 cases on
  bench_identify's hidden devices. Pairwise correlations miss groups of three or more
  parameters, so collinearity is judged on the scaled information matrix J^T J
  (`collinearity`, `inseparable_groups`): a group whose direction's variance inflation passes
  `INFLATION_LIMIT` is reported as one the data cannot separate.
* **The temperature scale** (`temperature_scaled`, `TEMPERATURE_SCALE_GROUP`): the angle sees
  the wire's temperature only through the phase, so a device whose temperatures above the
  ambient are all a times as high, with the heat capacities, conductances and steepness over
  a, moves nearly the same (the stress shift of the centres breaks it; the band's rate takes
  that up). On bench_identify's hidden devices the fits lay up to 18 % along it (seed 1:
  3 %, the truth's cost within chi^2 1.1 of the fit's, yet 11-12 standard errors out by the
  linearisation, which sees the break, not the curved valley that compensates it). No member of that group is called well determined
  unless one is fixed (a known value sets the scale).
* A parameter is **well determined** (`Estimate.determined`) when its half-interval is under
  `DETERMINED_WIDTH`, its inflation under `INFLATION_LIMIT`, it is in no inseparable group
  and not on an unset temperature scale. Pairs whose correlation passes
  `CORRELATION_WARNING` are still listed (`FitResult.correlated`).

Times in s, angles in rad, temperatures in degC.
"""

import dataclasses
from dataclasses import dataclass, field
import math
import multiprocessing
import os
import resource
import time

import numpy as np

from bowden_servo_ros.core.errors import ExperimentError, ParameterError
from bowden_servo_ros.core.model.truth import TruthParameters, TruthPlant

CORRELATION_WARNING = 0.95
FINE_DT = 0.05         # s, the refinement's step (at most the search's ``dt``)
EXACT_DT = 0.005       # s, the step of the refinement's defect correction (the feedback's)
HELD_FIRST = ('wire_specific_heat',)   # held at the start in the search (docstring: why)
RESTART_FACTORS = (0.8, 1.25)          # the held ones' restarts, times the refined value
HAC_WINDOW = 10.0      # s, the Bartlett window of the residuals' long-run covariance
# The temperature scale: the angle sees the wire's temperature only through xi(T), so a device
# whose temperatures above the ambient are all a times as high (heat capacities and conductances
# over a, the steepness over a, the centres a times as far above the ambient; the latent heat's
# capacity follows through dxi/dT) moves the same, but for the stress's shift of the centres.
TEMPERATURE_SCALED = ('wire_specific_heat', 'tube_specific_heat', 'wire_tube_conductance',
                      'heat_transfer_coefficient', 'bare_wire_heat_transfer_coefficient',
                      'transformation_steepness')
TEMPERATURE_CENTRES = ('austenite_centre_temperature', 'martensite_centre_temperature')
# The fits move along it with the band's rate (the stress shift that breaks the symmetry
# grows along the stroke at that rate): none of these is well determined unless one of them
# is fixed (a user's known value sets the scale).
TEMPERATURE_SCALE_GROUP = TEMPERATURE_SCALED + TEMPERATURE_CENTRES + ('antagonist_stiffness',)
INFLATION_LIMIT = 1000.0   # variance inflation past which parameters are called inseparable
DETERMINED_WIDTH = 0.10    # a 95 % half-interval below this fraction: well determined
MIN_SAMPLES = 200            # a record shorter than this (1 s at 200 Hz) cannot be fitted
MIN_SWING = math.radians(2.0)   # a record whose angle never moves more is no experiment


@dataclass(frozen=True)
class FitParameter:
    """One fitted field of `TruthParameters`: ``log`` ones fitted as ln(value)."""

    name: str
    log: bool
    low: float           # bounds, in the field's own units
    high: float
    step: float          # forward-difference step in the fitted coordinate (ln or units)
    tube_only: bool = False
    bare_only: bool = False


# The bounds lie inside the plant's own (PLANT_BOUNDS, TRUTH_BOUNDS): every trial point is a
# valid device.
FIT_PARAMETERS = (
    FitParameter('wire_specific_heat', True, 400.0, 1700.0, 0.01),
    FitParameter('tube_specific_heat', True, 500.0, 2500.0, 0.01, tube_only=True),
    FitParameter('wire_tube_conductance', True, 0.01, 1.0, 0.01, tube_only=True),
    FitParameter('heat_transfer_coefficient', True, 20.0, 500.0, 0.01, tube_only=True),
    FitParameter('bare_wire_heat_transfer_coefficient', True, 20.0, 500.0, 0.01,
                 bare_only=True),
    FitParameter('latent_heat', True, 2000.0, 50000.0, 0.01),
    FitParameter('austenite_centre_temperature', False, 30.0, 130.0, 0.05),
    FitParameter('martensite_centre_temperature', False, 10.0, 110.0, 0.05),
    FitParameter('transformation_steepness', True, 0.1, 3.0, 0.01),
    FitParameter('angle_at_rest', False, -math.pi, math.pi, 1e-4),
    FitParameter('stroke_angle', True, 0.2, 2.0 * math.pi, 0.005),
    FitParameter('antagonist_preload', True, 0.1, 8.0, 0.01),
    FitParameter('antagonist_stiffness', False, -500.0, 500.0, 1.0),
    FitParameter('coulomb_friction', False, 0.0, 2.0, 0.005),
)


@dataclass(frozen=True)
class Record:
    """One experiment: samples at times ``t`` (s) of the applied duty, the supply (V) and the
    measured angle (rad); numpy arrays of one length, ``t`` increasing."""

    name: str
    t: np.ndarray
    duty: np.ndarray
    supply: np.ndarray
    angle: np.ndarray

    def __post_init__(self):
        n = len(self.t)
        if not all(len(a) == n for a in (self.duty, self.supply, self.angle)):
            raise ExperimentError(f'{self.name}: the duty, supply and angle series differ in '
                                  'length')
        if n < MIN_SAMPLES:
            raise ExperimentError(f'{self.name}: {n} samples, need at least {MIN_SAMPLES}')
        if not np.all(np.diff(self.t) > 0.0):
            raise ExperimentError(f'{self.name}: sample times do not increase')
        if not np.any(self.duty > 0.0):
            raise ExperimentError(f'{self.name}: the heater was never on (no applied duty > 0): '
                                  'record an excitation (`excite`) or a run with heating')
        if np.ptp(self.angle) < MIN_SWING:
            raise ExperimentError(
                f'{self.name}: the angle never left its stop (it moved '
                f'{math.degrees(np.ptp(self.angle)):.2f} deg, need '
                f'{math.degrees(MIN_SWING):.0f}): more heat, or a higher supply')
        if not (np.all(np.isfinite(self.supply)) and np.all(self.supply > 0.0)):
            raise ExperimentError(f'{self.name}: a supply voltage that is not finite and > 0')

    @property
    def duration(self):
        return float(self.t[-1] - self.t[0])


@dataclass(frozen=True)
class Grid:
    """A record resampled to the simulation step: duty per step (at supply ``v_max``) and the
    measured angle at each step's end."""

    dt: float
    v_max: float
    duty: np.ndarray
    angle: np.ndarray

    @classmethod
    def of(cls, record, dt):
        t = record.t - record.t[0]
        steps = int(t[-1] // dt)
        v_max = float(np.max(record.supply))
        heat = record.duty * (record.supply / v_max) ** 2
        # Each sample's duty holds until the next sample (zero-order hold, as applied): the
        # step's duty is the time-weighted mean of the holds over it.
        edges = np.arange(steps + 1) * dt
        held = np.concatenate([[0.0], np.cumsum(heat[:-1] * np.diff(t))])
        energy = np.interp(edges, t, held)
        duty = np.diff(energy) / dt
        angle = np.interp(edges[1:], t, record.angle)
        return cls(dt, v_max, duty, angle)


@dataclass(frozen=True)
class Estimate:
    name: str
    value: float
    low: float      # 95 % interval
    high: float
    initial: float
    inflation: float = math.nan   # variance inflation factor, [R^-1]_ii of the correlation
    determined: bool = False      # half-interval < DETERMINED_WIDTH, inflation < INFLATION_LIMIT

    @property
    def relative_width(self):
        """Half the interval over the value (inf where the value is 0)."""
        return abs(self.high - self.low) / 2.0 / abs(self.value) if self.value else math.inf


@dataclass(frozen=True)
class FitResult:
    params: TruthParameters
    estimates: tuple            # Estimate per fitted parameter
    correlated: tuple           # (name, name, rho) with |rho| >= CORRELATION_WARNING
    rms: dict                   # record name -> RMS angle error, rad
    max_error: dict             # record name -> max |angle error|, rad
    seconds: float              # wall time of the fit
    evaluations: int            # simulations of all records
    dt: float
    message: str = ''
    initial_rms: dict = field(default_factory=dict)
    status: int = 0               # least_squares' status (0: stopped at max_evaluations)
    cost: float = math.nan        # 0.5 r.r at the solution, rad^2
    jacobian: np.ndarray = None   # d residual / d z at the solution (z: fitted coordinates)
    residuals: np.ndarray = None  # rad, at the refinement's step
    fine_dt: float = FINE_DT
    fine_evaluations: int = 0     # of the evaluations, those at the refinement's step
    exact_evaluations: int = 0    # simulations at EXACT_DT (the defect correction)
    inseparable: tuple = ()       # ((names...), inflation): what the data cannot separate
    covariance: np.ndarray = None
    cpu_seconds: float = math.nan  # CPU time of the fit, its worker processes included
    temperature_scale: tuple = ()   # names that move with the unset temperature scale


def fitted_parameters(initial, fixed=()):
    """The `FIT_PARAMETERS` that apply to ``initial``'s configuration (tube or bare), less the
    ``fixed`` ones (names a user knows, held at ``initial``'s values)."""
    names = {p.name for p in FIT_PARAMETERS}
    for name in fixed:
        if name not in names:
            raise ParameterError('fixed', name, 'is not a fitted parameter (one of '
                                 f'{", ".join(sorted(names))})')
    return tuple(p for p in FIT_PARAMETERS
                 if not (p.tube_only and not initial.has_tube)
                 and not (p.bare_only and initial.has_tube) and p.name not in fixed)


def _to_z(spec, value):
    return math.log(value) if spec.log else value


def _from_z(spec, z):
    value = math.exp(z) if spec.log else float(z)
    return min(spec.high, max(spec.low, value))   # exp(ln(x)) may round past a bound


MIN_HYSTERESIS = 1.0   # K: C_M is held at least this far below C_A (a plant needs C_A > C_M)


def _params_of(initial, specs, z):
    values = {s.name: _from_z(s, v) for s, v in zip(specs, z)}
    c_a = values.get('austenite_centre_temperature', initial.austenite_centre_temperature)
    c_m = values.get('martensite_centre_temperature', initial.martensite_centre_temperature)
    if c_m > c_a - MIN_HYSTERESIS:   # a trial point projected onto the valid side
        if 'martensite_centre_temperature' in values:
            values['martensite_centre_temperature'] = c_a - MIN_HYSTERESIS
        else:
            values['austenite_centre_temperature'] = c_m + MIN_HYSTERESIS
    return initial.with_values(**values)


def simulate_one(params, grid):
    """Angles (rad) of one parameter set on ``grid``, by the scalar plant (faster for one)."""
    plant = TruthPlant(params.with_values(supply_voltage=grid.v_max))
    step = plant.step
    dt = grid.dt
    angles = np.empty(len(grid.duty))
    r = plant.constants.rocker_arm_radius
    rest = plant.params.angle_at_rest
    state = plant.state
    for k, d in enumerate(grid.duty):
        step(d, dt)
        angles[k] = rest + state.contraction / r
    return angles


def errors(params, records, dt=EXACT_DT):
    """{record name: (RMS, max |error|)} of ``params`` simulated on ``records`` (rad)."""
    out = {}
    for record in records:
        grid = Grid.of(record, dt)
        e = simulate_one(params, grid) - grid.angle
        out[record.name] = (float(np.sqrt(np.mean(e * e))), float(np.max(np.abs(e))))
    return out


def temperature_scaled(specs, z, a, ambient):
    """The fitted coordinates ``z`` of the device whose temperatures above ``ambient`` (degC)
    are ``a`` times as high (`TEMPERATURE_SCALED`, `TEMPERATURE_CENTRES`)."""
    out = np.array(z, dtype=float)
    for i, s in enumerate(specs):
        if s.name in TEMPERATURE_SCALED:
            out[i] = z[i] - math.log(a)
        elif s.name in TEMPERATURE_CENTRES:
            out[i] = ambient + a * (z[i] - ambient)
    return out


def _cpu_seconds():
    own = resource.getrusage(resource.RUSAGE_SELF)
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


_worker = {}


def _worker_init(initial, specs, levels):
    """``levels``: {name: (grids, measured)}, the records on each simulation step."""
    _worker.update(initial=initial, specs=specs, levels=levels)


def _residuals_of(job):
    level, z = job
    w = _worker
    grids, measured = w['levels'][level]
    params = _params_of(w['initial'], w['specs'], z)
    return np.concatenate([simulate_one(params, g) for g in grids]) - measured


def hac_covariance(jac, residuals, lengths, bandwidth):
    """Covariance of a least-squares estimate whose residuals are correlated in time: the
    sandwich A^-1 S A^-1 with A = J^T J and S the long-run covariance of the scores
    g_t = J_t r_t by Bartlett weights over ``bandwidth`` samples (Newey-West), computed as
    overlapping batch means (the same estimator: the sum over every window of L + 1
    consecutive scores, their outer products over L + 1). ``lengths``: samples of each record
    (no window spans two records). Unlike s^2 (J^T J)^-1 it does not assume the residuals white,
    so a slow model error (the step's, an unmodelled effect) widens the intervals it biases."""
    g = jac * residuals[:, None]
    p = jac.shape[1]
    s = np.zeros((p, p))
    count = 0
    begin = 0
    for n in lengths:
        block = g[begin:begin + n]
        begin += n
        width = int(min(bandwidth, max(n // 4, 1))) + 1
        c = np.vstack([np.zeros((1, p)), np.cumsum(block, axis=0)])
        sums = c[width:] - c[:-width]
        s += sums.T @ sums / width * (n / len(sums))
        count += n
    a_inv = np.linalg.pinv(jac.T @ jac)
    dof = count / max(count - p, 1)
    return a_inv @ s @ a_inv * dof


def collinearity(information):
    """(variance inflation factors, eigenvalues, eigenvectors) of the information matrix
    J^T J scaled to unit diagonal (R): a parameter's inflation [R^-1]_ii is how much the
    other parameters' freedom widens its interval, 1 / (1 - R^2) of its column regressed
    on the others'; an eigenvalue lambda of R is a direction whose combination of
    parameters the data determine 1 / sqrt(lambda) times worse than one alone."""
    d = 1.0 / np.sqrt(np.maximum(np.diag(information), 1e-300))
    r = information * np.outer(d, d)
    values, vectors = np.linalg.eigh(r)
    return np.diag(np.linalg.pinv(r)), values, vectors


def inseparable_groups(information, names, limit):
    """Groups of parameters the data cannot separate, from the information matrix J^T J:
    for each direction of its scaled form (`collinearity`) whose eigenvalue is below
    1 / ``limit``, the parameters that carry most of it (squared share >= 0.1) and whose own
    inflation passes ``limit``. Returns ((names...), 1 / eigenvalue) tuples, the worst first.
    Pairwise correlations miss a group of three or more (a + b against their sum)."""
    inflation, values, vectors = collinearity(information)
    groups, seen = [], set()
    for value, vector in zip(values, vectors.T):
        if value * limit >= 1.0:
            break
        members = tuple(names[i] for i in np.argsort(-np.abs(vector))
                        if vector[i] ** 2 >= 0.1 and inflation[i] >= limit)
        if len(members) >= 2 and frozenset(members) not in seen:
            seen.add(frozenset(members))
            groups.append((members, float(1.0 / max(value, 1e-300))))
    return tuple(groups)


def uncertainty(specs, z, z0, jac, residuals, lengths, dt, scale_pinned):
    """(covariance, inseparable groups, `Estimate`s) at the solution ``z`` (start ``z0``)
    from the Jacobian and residuals at the step ``dt`` (``lengths``: samples per record);
    ``scale_pinned``: a member of `TEMPERATURE_SCALE_GROUP` is fixed."""
    names = [s.name for s in specs]
    covariance = hac_covariance(jac, residuals, lengths, HAC_WINDOW / dt)
    sd = np.sqrt(np.maximum(np.diag(covariance), 0.0))
    groups = inseparable_groups(jac.T @ jac, names, INFLATION_LIMIT)
    inflation = collinearity(jac.T @ jac)[0]
    grouped = {n for members, _ in groups for n in members}
    estimates = []
    for s, zi, si, z_init, vif in zip(specs, z, sd, z0, inflation):
        e = Estimate(s.name, _from_z(s, zi), _from_z(s, zi - 1.96 * si),
                     _from_z(s, zi + 1.96 * si), _from_z(s, z_init), float(vif))
        estimates.append(dataclasses.replace(e, determined=(
            e.relative_width < DETERMINED_WIDTH and vif < INFLATION_LIMIT
            and s.name not in grouped
            and (scale_pinned or s.name not in TEMPERATURE_SCALE_GROUP))))
    return covariance, groups, tuple(estimates)


def fit(records, initial=None, dt=0.05, workers=None, fixed=(), max_evaluations=40,
        tolerance=1e-6, fine_dt=FINE_DT, exact_dt=EXACT_DT, refine_rounds=3,
        refine_evaluations=15, refine_tolerance=1e-4, restart_evaluations=10,
        polish_evaluations=6):
    """Fit `FIT_PARAMETERS` to ``records``, starting from ``initial`` (`TruthParameters`).

    Stages (the module docstring says why): the search at the step ``dt`` with `HELD_FIRST`
    at ``initial``'s values (``max_evaluations``); every parameter on the step ``fine_dt``
    (at most ``dt``) plus the defect of ``exact_dt``, ``refine_rounds`` rounds of at most
    ``refine_evaluations`` evaluations, after the first a restart per `RESTART_FACTORS`
    (``restart_evaluations``); trust-region steps on the central-difference Jacobian at
    ``exact_dt`` (``polish_evaluations``), which gives the covariance. ``workers``: processes
    for the Jacobian's columns (default: one per core); ``fixed``: names held at
    ``initial``'s values."""
    from scipy.optimize import least_squares   # the fit's one extra dependency

    initial = initial if initial is not None else TruthParameters()
    if not isinstance(initial, TruthParameters):
        raise ParameterError('initial', type(initial).__name__, 'must be TruthParameters')
    if not records:
        raise ExperimentError('no record to fit: give at least one bag')
    if not 1e-4 <= dt <= 0.1:
        raise ParameterError('dt', dt, 'must be in [0.0001, 0.1] s')
    fine_dt = min(fine_dt, dt)
    if fine_dt < 1e-4:
        raise ParameterError('fine_dt', fine_dt, 'must be at least 0.0001 s')
    if not (1e-4 <= exact_dt <= fine_dt
            and abs(fine_dt / exact_dt - round(fine_dt / exact_dt)) < 1e-9):
        raise ParameterError('exact_dt', exact_dt, f'must divide fine_dt = {fine_dt:g} s')
    workers = workers or os.cpu_count() or 1
    specs = fitted_parameters(initial, fixed)
    if not specs:
        raise ParameterError('fixed', list(fixed), 'leaves nothing to fit')
    levels = {}
    for level, step in (('coarse', dt), ('fine', fine_dt), ('exact', exact_dt)):
        grids = [Grid.of(r, step) for r in records]
        levels[level] = (grids, np.concatenate([g.angle for g in grids]))
    exact_lengths = [len(g.angle) for g in levels['exact'][0]]
    z0 = np.array([_to_z(s, getattr(initial, s.name)) for s in specs])
    low = np.array([_to_z(s, s.low) if not (s.log and s.low <= 0) else -np.inf for s in specs])
    high = np.array([_to_z(s, s.high) for s in specs])
    z0 = np.clip(z0, low + 1e-9, high - 1e-9)
    steps = np.array([s.step for s in specs])
    first = np.array([s.name not in HELD_FIRST for s in specs])
    if not first.any():
        first[:] = True
    evaluations = {'coarse': 0, 'fine': 0, 'exact': 0}
    exact_grids = levels['exact'][0]
    _worker_init(initial, specs, levels)
    pool = (multiprocessing.get_context('fork').Pool(
        workers, _worker_init, (initial, specs, levels)) if workers > 1 else None)

    def _defect_of(z):
        # Per record: the angles at `exact_dt` at the fine step's sample times, less the fine
        # step's own (whole multiples: the fine step is a multiple of the exact one).
        params = _params_of(initial, specs, z)
        jobs = [(params, g) for g in exact_grids] + [(params, g) for g in levels['fine'][0]]
        angles = (pool.starmap(simulate_one, jobs) if pool is not None
                  else [simulate_one(*j) for j in jobs])
        ratio = int(round(fine_dt / exact_dt))
        out = []
        for exact, coarse_angles in zip(angles[:len(records)], angles[len(records):]):
            sampled = exact[ratio - 1::ratio][:len(coarse_angles)]
            d = np.zeros(len(coarse_angles))
            d[:len(sampled)] = sampled - coarse_angles[:len(sampled)]
            out.append(d)
        return np.concatenate(out)

    def run(level, zs):
        evaluations[level] += len(zs)
        jobs = [(level, z) for z in zs]
        if pool is None or len(zs) == 1:
            return np.array([_residuals_of(j) for j in jobs])
        return np.array(pool.map(_residuals_of, jobs, chunksize=1))

    def cached(level, defect=0.0):
        cache = {}

        def residuals(z):
            key = z.tobytes()
            if key not in cache:
                cache.clear()
                cache[key] = run(level, [z])[0] + defect
            return cache[key]
        return residuals

    def jacobian_of(level, residuals, z, columns, defect=0.0):
        # One forward difference per column (backward at an upper bound); a defect cancels.
        h = np.where(z + steps <= high, steps, -steps)
        r0 = residuals(z) - defect
        r = run(level, [z + np.eye(len(z))[i] * h[i] for i in columns])
        return ((r - r0) / h[columns, None]).T

    def central_jacobian(level, z):
        # Central differences: a forward difference errs by O(h) (3 % of the h column at
        # 0.01), and those errors do not cancel in a direction the columns nearly cancel in,
        # so they would invent information along it. One-sided only at a bound.
        up = np.minimum(z + steps, high)
        down = np.maximum(z - steps, low)
        n = len(z)
        r = run(level, [np.where(np.arange(n) == i, up[i], z) for i in range(n)]
                + [np.where(np.arange(n) == i, down[i], z) for i in range(n)])
        return ((r[:n] - r[n:]) / (up - down)[:, None]).T

    coarse = cached('coarse')
    columns = np.flatnonzero(first)

    def whole(sub):
        z = z0.copy()
        z[columns] = sub
        return z

    start = time.perf_counter()
    cpu = _cpu_seconds()
    try:
        initial_errors = errors(initial, records, exact_dt)
        search = least_squares(lambda sub: coarse(whole(sub)), z0[columns],
                               jac=lambda sub: jacobian_of('coarse', coarse, whole(sub),
                                                           columns),
                               bounds=(low[columns], high[columns]), method='trf',
                               x_scale=steps[columns] * 10.0, max_nfev=max_evaluations,
                               xtol=tolerance, ftol=tolerance, gtol=tolerance)
        z = whole(search.x)
        messages = [f'search: {search.message}']
        status = int(search.status)
        everything = np.arange(len(z))
        held = [i for i, s in enumerate(specs) if s.name in HELD_FIRST and s.log]
        restarts = [] if first.all() else list(RESTART_FACTORS)
        for _ in range(max(refine_rounds, 1)):
            # The step's own error, simulated at `EXACT_DT` once per round: a function of the
            # parameters so slow that it may be held over a round (defect correction).
            defect = _defect_of(z) if exact_dt < fine_dt else 0.0
            evaluations['exact'] += 1
            corrected = cached('fine', defect)

            def refine(z0, evaluations, corrected=corrected, defect=defect):
                return least_squares(
                    corrected, z0,
                    jac=lambda z: jacobian_of('fine', corrected, z, everything, defect),
                    bounds=(low, high), method='trf', x_scale=steps * 10.0,
                    max_nfev=evaluations, xtol=refine_tolerance, ftol=refine_tolerance,
                    gtol=refine_tolerance)
            refined = refine(z, refine_evaluations)
            messages.append(f'refinement: {refined.message}')
            # Restarts: the held parameters' valley has more than one minimum (the wire's heat
            # capacity against its conductances and the centres); from the first refinement,
            # each held value scaled, the others kept. The lowest cost wins.
            while restarts:
                factor = restarts.pop(0)
                z1 = refined.x.copy()
                z1[held] = np.clip(z1[held] + math.log(factor), low[held] + 1e-9,
                                   high[held] - 1e-9)
                other = refine(z1, restart_evaluations)
                better = other.cost < refined.cost
                messages.append(f'restart x{factor:g}: cost {other.cost / refined.cost:.3f} '
                                f'of the refinement\'s{", taken" if better else ""}')
                refined = other if better else refined
            moved = np.max(np.abs(refined.x - z) / steps)
            z = refined.x
            if moved < 1.0:   # less than a difference step: the defect is as good as fresh
                break
        # The refinement's fixed point zeroes the coarse Jacobian's gradient of the exact
        # residuals, not the exact one's: along a weak direction that difference shifts the
        # estimate by standard errors. Gauss-Newton steps with the Jacobian at `exact_dt`
        # removes it (trust-region steps on that Jacobian, held: ``polish_evaluations``
        # simulations), and that Jacobian is the one the covariance needs.
        exact = cached('exact')
        jac = central_jacobian('exact', z)
        cost = float(exact(z) @ exact(z))
        polished = least_squares(exact, z, jac=lambda _z: jac, bounds=(low, high), method='trf',
                                 x_scale=steps * 10.0, max_nfev=polish_evaluations,
                                 xtol=refine_tolerance, ftol=refine_tolerance,
                                 gtol=refine_tolerance)
        if 2.0 * polished.cost < cost:
            messages.append(f'exact steps: cost {2.0 * polished.cost / cost:.4f} of the '
                            f'refinement\'s, moved {np.max(np.abs(polished.x - z) / steps):.2g} '
                            'difference steps')
            z = polished.x
        else:
            messages.append('exact steps: no lower cost')
        r = exact(z)
    finally:
        if pool is not None:
            pool.terminate()
            pool.join()   # reaped, so their CPU time counts in RUSAGE_CHILDREN
    seconds = time.perf_counter() - start
    cpu = _cpu_seconds() - cpu
    names = [s.name for s in specs]
    applicable = {s.name for s in fitted_parameters(initial)} & set(TEMPERATURE_SCALE_GROUP)
    scale_free = tuple(s.name for s in specs if s.name in applicable)
    covariance, groups, estimates = uncertainty(
        specs, z, z0, jac, r, exact_lengths, exact_dt,
        scale_pinned=len(scale_free) < len(applicable))
    sd = np.sqrt(np.maximum(np.diag(covariance), 0.0))
    with np.errstate(invalid='ignore', divide='ignore'):
        correlation = covariance / np.outer(sd, sd)
    correlated = tuple((names[i], names[j], float(correlation[i, j]))
                       for i in range(len(z)) for j in range(i + 1, len(z))
                       if abs(correlation[i, j]) >= CORRELATION_WARNING)
    params = _params_of(initial, specs, z)
    per_record = errors(params, records, exact_dt)
    return FitResult(params=params, estimates=estimates, correlated=correlated,
                     rms={k: v[0] for k, v in per_record.items()},
                     max_error={k: v[1] for k, v in per_record.items()}, seconds=seconds,
                     evaluations=evaluations['coarse'] + evaluations['fine'], dt=dt,
                     message='; '.join(messages),
                     initial_rms={k: v[0] for k, v in initial_errors.items()},
                     status=status, cost=float(0.5 * r @ r), jacobian=jac, residuals=r,
                     fine_dt=fine_dt, fine_evaluations=evaluations['fine'],
                     exact_evaluations=evaluations['exact'],
                     inseparable=groups, covariance=covariance, cpu_seconds=cpu,
                     temperature_scale=scale_free if len(scale_free) == len(applicable) else ())
