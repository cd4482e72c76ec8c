"""Grey-box identification of the truth plant from recorded experiments.

A `Record` is what a bag of `excite` (or of any run) holds for one servo: the applied duty and
the measured supply at the feedback samples, and the measured angle. `fit` finds the
`TruthParameters` whose simulation of the records' duties best matches their angles, by
bounded nonlinear least squares (scipy.optimize.least_squares, trust-region reflective: it
takes bounds natively, and the residuals are smooth enough in the parameters for a Gauss-Newton
method; a global method would cost hundreds of simulations for the 13 parameters).

* **The simulation** is the truth plant (`TruthPlant`) at ``dt`` (50 ms by default, against
  the feedback's 5 ms: the thermal nodes are solved exactly over a step and the mechanics are
  L-stable, so the step costs accuracy only, and little: on a 5-minute excitation the true
  parameters give an RMS error of 0.048 deg at 5 ms, 0.048 deg at 20 ms and 0.055 deg at 50 ms
  against the measured angle, whose noise is 0.04 deg). The duty of a step is the mean of the
  applied duty times (V / V_max)^2 over it, the plant's supply set to the record's highest
  V_max: the same heat as the measured supply gave. The Jacobian's columns (one forward
  difference per parameter) are simulated in parallel on ``workers`` processes. They are
  not simulated as one numpy batch (`TruthBatch`): at 14 parameter sets a batch step costs
  ~200 numpy calls of ~1-2 us each, 0.3-0.4 ms, against 14 x 10 us for the scalar plant.
* **The parameters** (`FIT_PARAMETERS`) are the ones the issue names: the heat capacities (as
  the wire's and the tube's specific heats), the wire-tube and tube-air conductances (bare
  wire: its h), the transformation centres and steepness, the latent heat, the stroke mapping
  (the rest angle, which the potentiometer's offset cannot be told from, and the stroke angle),
  the band's preload and rate, and the Coulomb friction. Positive ones are fitted in log (a
  relative step, a factor as the interval), temperatures and angles as they are.
* **The uncertainty**: the covariance s^2 (J^T J)^-1 at the solution, with s^2 the residual
  variance and the count of residuals cut to the independent ones (the residuals of a slow
  model error are correlated: N (1 - rho) / (1 + rho) with rho their lag-one autocorrelation),
  95 % intervals at 1.96 sigma. Pairs whose correlation passes `CORRELATION_WARNING` are
  reported: the data cannot separate them.

Times in s, angles in rad, temperatures in degC.
"""

from dataclasses import dataclass, field
import math
import multiprocessing
import os
import time

import numpy as np

from bowden_servo_ros.core.errors import ExperimentError, ParameterError
from bowden_servo_ros.core.model.truth import TruthParameters, TruthPlant

CORRELATION_WARNING = 0.95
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


def _independent_count(residuals):
    """Residual count cut by their lag-one autocorrelation (at least the parameter count)."""
    r = residuals - residuals.mean()
    denominator = float(r @ r)
    if denominator == 0.0:
        return len(r)
    rho = float(r[1:] @ r[:-1]) / denominator
    rho = min(max(rho, 0.0), 0.999)
    return len(r) * (1.0 - rho) / (1.0 + rho)


def errors(params, records, dt=0.05):
    """{record name: (RMS, max |error|)} of ``params`` simulated on ``records`` (rad)."""
    out = {}
    for record in records:
        grid = Grid.of(record, dt)
        e = simulate_one(params, grid) - grid.angle
        out[record.name] = (float(np.sqrt(np.mean(e * e))), float(np.max(np.abs(e))))
    return out


_worker = {}


def _worker_init(initial, specs, grids, measured):
    _worker.update(initial=initial, specs=specs, grids=grids, measured=measured)


def _residuals_of(z):
    w = _worker
    params = _params_of(w['initial'], w['specs'], z)
    return np.concatenate([simulate_one(params, g) for g in w['grids']]) - w['measured']


def fit(records, initial=None, dt=0.05, workers=None, fixed=(), max_evaluations=40,
        tolerance=1e-6):
    """Fit `FIT_PARAMETERS` to ``records``, starting from ``initial`` (`TruthParameters`).

    ``workers``: processes for the Jacobian's columns (default: one per core); ``fixed``:
    names held at ``initial``'s values."""
    from scipy.optimize import least_squares   # the fit's one extra dependency

    initial = initial if initial is not None else TruthParameters()
    if not isinstance(initial, TruthParameters):
        raise ParameterError('initial', type(initial).__name__, 'must be TruthParameters')
    if not records:
        raise ExperimentError('no record to fit: give at least one bag')
    if not 1e-4 <= dt <= 0.1:
        raise ParameterError('dt', dt, 'must be in [0.0001, 0.1] s')
    workers = workers or os.cpu_count() or 1
    specs = fitted_parameters(initial, fixed)
    if not specs:
        raise ParameterError('fixed', list(fixed), 'leaves nothing to fit')
    grids = [Grid.of(r, dt) for r in records]
    measured = np.concatenate([g.angle for g in grids])
    z0 = np.array([_to_z(s, getattr(initial, s.name)) for s in specs])
    low = np.array([_to_z(s, s.low) if not (s.log and s.low <= 0) else -np.inf for s in specs])
    high = np.array([_to_z(s, s.high) for s in specs])
    z0 = np.clip(z0, low + 1e-9, high - 1e-9)
    steps = np.array([s.step for s in specs])
    evaluations = [0]
    cache = {}
    _worker_init(initial, specs, grids, measured)
    pool = (multiprocessing.get_context('fork').Pool(
        workers, _worker_init, (initial, specs, grids, measured)) if workers > 1 else None)

    def run(zs):
        evaluations[0] += len(zs)
        if pool is None or len(zs) == 1:
            return np.array([_residuals_of(z) for z in zs])
        return np.array(pool.map(_residuals_of, zs, chunksize=1))

    def residuals(z):
        key = z.tobytes()
        if key not in cache:
            cache.clear()
            cache[key] = run([z])[0]
        return cache[key]

    def jacobian(z):
        # One forward difference per parameter (backward at an upper bound).
        h = np.where(z + steps <= high, steps, -steps)
        r0 = residuals(z)
        r = run([z + np.eye(len(z))[i] * h[i] for i in range(len(z))])
        return ((r - r0) / h[:, None]).T

    start = time.perf_counter()
    try:
        initial_errors = errors(initial, records, dt)
        solution = least_squares(residuals, z0, jac=jacobian, bounds=(low, high),
                                 method='trf', x_scale=steps * 10.0, max_nfev=max_evaluations,
                                 xtol=tolerance, ftol=tolerance, gtol=tolerance)
    finally:
        if pool is not None:
            pool.terminate()
    seconds = time.perf_counter() - start
    z = solution.x
    r = residuals(z)
    jac = solution.jac
    n_eff = max(_independent_count(r), len(z) + 1.0)
    sigma2 = float(r @ r) / max(n_eff - len(z), 1.0)
    covariance = np.linalg.pinv(jac.T @ jac) * sigma2 * len(r) / n_eff
    sd = np.sqrt(np.maximum(np.diag(covariance), 0.0))
    estimates = tuple(Estimate(s.name, _from_z(s, zi), _from_z(s, zi - 1.96 * si),
                               _from_z(s, zi + 1.96 * si), _from_z(s, z_init))
                      for s, zi, si, z_init in zip(specs, z, sd, z0))
    with np.errstate(invalid='ignore', divide='ignore'):
        correlation = covariance / np.outer(sd, sd)
    correlated = tuple((specs[i].name, specs[j].name, float(correlation[i, j]))
                       for i in range(len(z)) for j in range(i + 1, len(z))
                       if abs(correlation[i, j]) >= CORRELATION_WARNING)
    params = _params_of(initial, specs, z)
    per_record = errors(params, records, dt)
    return FitResult(params=params, estimates=estimates, correlated=correlated,
                     rms={k: v[0] for k, v in per_record.items()},
                     max_error={k: v[1] for k, v in per_record.items()}, seconds=seconds,
                     evaluations=evaluations[0], dt=dt, message=solution.message,
                     initial_rms={k: v[0] for k, v in initial_errors.items()})
