"""Online estimate of the hidden state: wire temperature, tube temperature, martensite fraction.

Per feedback sample a controller (or the estimator node) calls::

    est = StateEstimator(EstimatorConfig(plant=design_params))
    e = est.update(time_s, angle_rad, duty, supply_voltage_v)   # -> Estimate

``duty`` is the duty applied over the interval that ends at this sample (ServoState's
``duty_applied`` of the previous sample: the heater ran at it since then).

The filter: an extended Kalman filter on ``(T_w, T_t, xi, b)``, the DESIGN model's physics
(`PlantParameters`, what the controller uses) split into two thermal nodes, with ``b`` (W) a
bias of the heat balance.

* Why two nodes: the lumped model has one heat capacity, ``C_w + C_t`` = 0.70 J/K, so its
  temperature moves at the tube's pace (~6 s). The wire alone, 0.053 J/K, runs ahead of the tube
  by ``P / G_wt`` (16 K at a 5 W hold); the hysteresis and the angle follow the wire. The split
  keeps the design model's steady state (the series of ``G_wt`` and ``G_ta`` is the design's
  ``h A_s``, the capacities sum to its ``heat_capacity_sensible``) and adds the one number the
  lumped model merges, ``wire_tube_conductance`` (default 0.3 W/K: the truth plant's CALIBRATED
  value, inside the physical 0.028-0.43 W/K of an air gap to a wire on the PTFE wall,
  `truth.TRUTH_BOUNDS`). Latent heat sits on the wire node (``m_w dH |dxi/dT|``). With one
  node (``wire_tube_conductance`` 0) the same filter is 8.6 K RMS off on the 30 deg steps with
  a NEES of 12 (two nodes: 0.6 K).
* Why an EKF and not a UKF: the thermal part is linear for a frozen power and capacity (solved
  exactly over each sample, as the plant does), and the measurement is a smooth monotone map of
  xi; the one strong nonlinearity is the hysteresis, which neither a first- nor a second-order
  expansion handles: it is treated by its memory (below) and by linearising its inverse at the
  measured xi, not at the predicted temperature, so that a start 20 K off is not a far-off
  linearisation point. A UKF would cost ~9x the propagations (2n + 1 sigma points) for no gain.
  The structure is the brief's second option in one filter: xi is measured almost directly
  by the angle, and T is told by the branch only where it is steep.
* The kinetics: the design model's `PhaseKinetics` (eqs. 2-3) along the branch the filter
  predicts from the sign of the wire's temperature change. Predict: ``xi += xi_b(T_w') -
  xi_b(T_w)`` on the active branch ``b``. A reversal counts (re-anchors the branch's scale at the
  extreme reached, as the design model does at every one) only once the wire has come back
  ``reversal_band_k`` (2 K) from that extreme; inside that band xi is held (the gap) and past the
  extreme again it goes on along the same branch. Reason: the SMC's power changes every sample,
  the wire's temperature reverses by hundredths of a K many times a second, and re-anchoring at
  each put the branch through the estimate itself: the branch then "confirmed" a temperature
  5 K off with a 0.4 K sd (the staircase down, the sines). The truth's return-point memory
  closes such loops; the band is the design model's stand-in for it.
* The heat bias ``b`` (W, into the tube node; the wire's for the bare wire): what the design
  model's loss and ambient get wrong (h x2 costs 3.6 W at 30 K over ambient, ambient +23 K
  2.8 W), a random walk of ``heat_bias_rate_w`` from ``heat_bias_std_w``. It is learned while
  the branch tells T and carries that through the gap: on 'h x2' and 'ambient 45 degC' it cut
  the RMS error from 12.5 and 14.1 K to 2.2 and 3.7 K. Its price: a shift of the transformation
  temperatures is taken for a bias (+8 K: 3.5 -> 6.3 K RMS), the two being told apart only by
  the gap's dynamics.
* Measurements, per sample:
  1. the angle: ``angle = angle_at_rest + x_eq(xi) / r`` (the static map,
     `SmaServoPlant.equilibrium_contraction`: the mechanics, ~2000 rad/s, is quasi-static at the
     thermal pace), noise the potentiometer's (noise and quantisation) plus ``mechanics_std_rad``
     for what the static map leaves out (Coulomb friction's dead band, the damping lag);
  2. the branch, as a pseudo-measurement ``0 = T_w - T_b(xi)`` with ``T_b`` the inverse of the
     active branch, linearised at the updated xi (``H = [1, 0, -1/slope, 0]``), noise
     ``hysteresis_std_k`` (3 K, CALIBRATED: the NEES against the truth plant on the benchmark's
     moves, ``bench_estimator.py``): what the design kinetics leaves out (the stress's shift of
     the transformation with the position, return-point memory inside minor loops), plus the
     anchor's own temperature variance times ``dT_b/dT_anchor`` (an error of the anchor moves
     the whole branch). That error is a bias, not white, so it is spread over its correlation
     time ``hysteresis_correlation_s``: 100 samples tell what one does. Used only where the
     branch is steep (``|dxi/dT| >= min_branch_slope``): there the angle measures T; in the
     hysteresis gap and on the saturated ends T is carried by the thermal model alone and its
     variance grows by the process noise.
* xi's row of the Jacobian has no temperature columns: the rate at which xi follows T is the
  least sure part of the model, and at 200 Hz it told T to 0.05 K (and wrongly).
* Process noise (stated as bias sizes): an error of the heating power of ``power_error``
  (relative) and of the loss to ambient of ``loss_error`` (relative) and ``ambient_std_k`` (K),
  each turned into the white noise whose stationary spread through the node's own relaxation
  is the steady offset that bias would cause (``sigma / G``); xi gets ``kinetics_error`` of its
  predicted increment and a floor ``xi_rate_std`` (1/sqrt(s)).

Measured (``bench_estimator.py``, SMC in closed loop on the truth plant, after the lead-in):
RMS error 0.4-1.8 K and 0.001 in xi on the standard moves, NEES of T 0.01-0.3 (the variances
are conservative on the nominal plant, sized for the perturbed ones); recovery from a start
20 K off within 3 K in ~7 s at rest; 26 us of CPU per update (0.5 % of a core at 200 Hz; 53 us
with the covariance products as loops over lists).

`Estimate` carries the variances; ``test/test_estimator.py`` checks their consistency (NEES)
against the truth plant and ``test/benchmarks/bench_estimator.py`` prints the errors.
"""

from dataclasses import dataclass, field
import math

from bowden_servo_ros.core.errors import CommandError, ParameterError
from bowden_servo_ros.core.model.plant import (
    COOLING, HEATING, DerivedConstants, PhaseKinetics, PlantParameters, PotentiometerParameters,
    _logistic)


@dataclass(frozen=True)
class EstimatorConfig:
    """The estimator's model and noise sizes (units in the names; see the module docstring).

    * ``plant``: the design model (the controller's ``model.*``);
    * ``potentiometer``: the angle sensor (count size and noise);
    * ``wire_tube_conductance``: G_wt, W/K; 0 = one lumped node (the design model as it is);
    * ``power_error``, ``loss_error``: relative 1-sigma errors of heating power and loss;
    * ``ambient_std_k``: 1-sigma error of the ambient temperature, K;
    * ``kinetics_error``: relative 1-sigma error of the predicted xi increment;
    * ``xi_rate_std``: xi random walk, 1/sqrt(s);
    * ``mechanics_std_rad``: angle error the static map leaves out, rad;
    * ``hysteresis_std_k``: error of the temperature read off the branch, K;
    * ``min_branch_slope``: the branch pseudo-measurement is used where |dxi/dT| >= it, 1/K;
    * ``reversal_band_k``: a reversal of the wire temperature counts past this many K, K;
    * ``hysteresis_correlation_s``: the branch error's correlation time, s;
    * ``heat_bias_std_w``, ``heat_bias_rate_w``: the heat balance's bias (a state, W, on the
      tube node; the wire alone without a tube): its prior spread, W, and drift, W/sqrt(s);
    * ``initial_temperature_std_k``: prior spread of the temperatures at a reset, K;
    * ``max_gap_s``: a longer gap between samples re-initialises from the measurement, s.
    """

    plant: PlantParameters = field(default_factory=PlantParameters)
    potentiometer: PotentiometerParameters = field(default_factory=PotentiometerParameters)
    wire_tube_conductance: float = 0.3
    power_error: float = 0.05
    loss_error: float = 0.05
    ambient_std_k: float = 1.0
    kinetics_error: float = 0.3
    xi_rate_std: float = 0.01
    mechanics_std_rad: float = math.radians(0.1)
    hysteresis_std_k: float = 3.0
    min_branch_slope: float = 0.01
    reversal_band_k: float = 2.0
    hysteresis_correlation_s: float = 0.5
    heat_bias_std_w: float = 2.0
    heat_bias_rate_w: float = 0.05
    initial_temperature_std_k: float = 10.0
    max_gap_s: float = 1.0

    def __post_init__(self):
        if not isinstance(self.plant, PlantParameters):
            raise ParameterError('plant', self.plant, 'must be a PlantParameters')
        if not isinstance(self.potentiometer, PotentiometerParameters):
            raise ParameterError('potentiometer', self.potentiometer,
                                 'must be a PotentiometerParameters')
        for name in ('wire_tube_conductance', 'power_error', 'loss_error', 'ambient_std_k',
                     'kinetics_error', 'xi_rate_std', 'mechanics_std_rad', 'hysteresis_std_k',
                     'min_branch_slope', 'reversal_band_k', 'hysteresis_correlation_s',
                     'heat_bias_std_w', 'heat_bias_rate_w', 'initial_temperature_std_k',
                     'max_gap_s'):
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, (int, float))
                                               and math.isfinite(value) and value >= 0.0):
                raise ParameterError(name, value, 'must be a finite number >= 0')
        for name in ('hysteresis_std_k', 'initial_temperature_std_k', 'max_gap_s'):
            if not getattr(self, name) > 0.0:
                raise ParameterError(name, getattr(self, name), 'must be > 0')
        g_wt = self.wire_tube_conductance
        if g_wt and self.plant.has_tube:
            series = DerivedConstants.of(self.plant).conductance
            if not g_wt > series * 1.01:
                raise ParameterError('wire_tube_conductance', g_wt,
                                     f'must exceed the design model\'s conductance {series:.4g} '
                                     'W/K (it is the series of wire-tube and tube-ambient)')


@dataclass(frozen=True)
class Estimate:
    """One estimate: temperatures degC, variances K^2 (NaN tube values: one lumped node)."""

    time: float
    temperature: float              # wire, degC
    temperature_variance: float     # K^2
    tube_temperature: float         # degC, NaN without a tube node
    tube_temperature_variance: float
    martensite_fraction: float      # xi, 1 = cold
    martensite_fraction_variance: float
    branch: int                     # HEATING (+1) or COOLING (-1)
    branch_slope: float             # dxi/dT on the active branch at the estimate, 1/K
    heating_power: float            # W, over the last interval (model)


class StateEstimator:
    """EKF on (wire temperature, tube temperature, xi); see the module docstring."""

    def __init__(self, config=None):
        self.config = config or EstimatorConfig()
        self._setup()
        self.reset()

    def _setup(self):
        cfg = self.config
        p = cfg.plant
        c = DerivedConstants.of(p)
        self._c = c
        wire_mass = c.wire_area * p.wire_length * p.wire_density
        self._two_node = bool(cfg.wire_tube_conductance) and p.has_tube
        if self._two_node:
            self._c_w = wire_mass * p.wire_specific_heat
            self._c_t = c.heat_capacity_sensible - self._c_w
            self._g_wt = cfg.wire_tube_conductance
            self._g_ta = 1.0 / (1.0 / c.conductance - 1.0 / self._g_wt)
        else:
            self._c_w = c.heat_capacity_sensible
            self._c_t = self._g_wt = 0.0
            self._g_ta = c.conductance
        pot = cfg.potentiometer
        counts_sd = math.hypot(pot.noise_counts, 1.0 / math.sqrt(12.0))
        self._r_angle = (counts_sd / pot.nominal_counts_per_radian) ** 2 \
            + cfg.mechanics_std_rad ** 2
        self._q_bias = cfg.heat_bias_rate_w ** 2   # W^2/s
        self._q_xi = cfg.xi_rate_std ** 2          # 1/s
        # The step's constants, looked up once (attribute lookups were a third of its cost).
        self._t_inf = p.ambient_temperature
        self._r_m, self._r_a = c.resistance_martensite, c.resistance_austenite
        self._c_latent = c.latent_heat_capacity
        if self._two_node:
            self._a21 = self._g_wt / self._c_t
            self._a22 = -(self._g_wt + self._g_ta) / self._c_t
            self._rt = 1.0 / self._g_ta
            self._rw = 1.0 / self._g_ta + 1.0 / self._g_wt

    # -- the static angle map and its inverse -------------------------------------------------
    def angle_of(self, xi):
        """Static rocker angle (rad) at phase fraction ``xi`` under the design model's loads."""
        p, c = self.config.plant, self._c
        k = xi * c.stiffness_martensite + (1.0 - xi) * c.stiffness_austenite
        x = (k * c.stroke * (1.0 - xi) - p.antagonist_preload
             - p.load_torque / c.rocker_arm_radius) / (k + p.antagonist_stiffness)
        return p.angle_at_rest + x / c.rocker_arm_radius

    def _angle_slope(self, xi):
        """d angle / d xi (rad), analytic."""
        p, c = self.config.plant, self._c
        dk = c.stiffness_martensite - c.stiffness_austenite
        k = c.stiffness_austenite + xi * dk
        num = k * c.stroke * (1.0 - xi) - p.antagonist_preload - p.load_torque / c.rocker_arm_radius
        den = k + p.antagonist_stiffness
        dnum = dk * c.stroke * (1.0 - xi) - k * c.stroke
        return (dnum * den - num * dk) / (den * den) / c.rocker_arm_radius

    def xi_of(self, angle):
        """xi whose static angle is ``angle`` (rad), clamped to [0, 1] (bisection)."""
        lo, hi = 0.0, 1.0   # the angle falls as xi rises
        if angle >= self.angle_of(0.0):
            return 0.0
        if angle <= self.angle_of(1.0):
            return 1.0
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            if self.angle_of(mid) > angle:
                lo = mid
            else:
                hi = mid
        return 0.5 * (lo + hi)

    # -- state -----------------------------------------------------------------------------
    def reset(self, temperature=None, tube_temperature=None, temperature_std=None,
              martensite_fraction=None, branch=None):
        """Forget the past; the next `update` starts from these (degC, K; None: ambient and
        the configured spread, xi from the first angle)."""
        cfg = self.config
        t_amb = cfg.plant.ambient_temperature
        self._tw = t_amb if temperature is None else float(temperature)
        if tube_temperature is None:
            tube_temperature = t_amb if temperature is None else self._tw
        self._tt = float(tube_temperature)
        sd = cfg.initial_temperature_std_k if temperature_std is None else float(temperature_std)
        if not (math.isfinite(self._tw) and math.isfinite(self._tt) and sd > 0.0):
            raise ParameterError('temperature', (self._tw, self._tt, sd),
                                 'must be finite (and the spread > 0 K)')
        self._init_sd = sd
        self._xi_init = martensite_fraction
        self._branch_init = branch
        self._t = None
        self._last = None

    def _start(self, t, angle):
        xi = self.xi_of(angle) if self._xi_init is None else float(self._xi_init)
        self._xi = xi
        branch = self._branch_init or (HEATING if xi > 0.5 else COOLING)
        self._kin = PhaseKinetics(self.config.plant, self._tw, xi=xi, branch=branch)
        self._extreme = self._tw    # the wire's furthest temperature along the branch
        self._anchor(self._tw, self._init_sd ** 2)
        v = self._init_sd ** 2
        r = self._r_angle / max(self._angle_slope(xi) ** 2, 1e-12)
        # The tube's error is the wire's (the same wrong belief about the past heat), mostly.
        vb = self.config.heat_bias_std_w ** 2
        if self._two_node:
            self._P = (v, 0.9 * v, 0.0, 0.0, v, 0.0, 0.0, min(r, 0.25), 0.0, vb)
        else:
            self._P = (v, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, min(r, 0.25), 0.0, vb)
        self._bias = 0.0
        self._t = t
        self._power = 0.0
        self._on_branch = True
        self._slope = 0.0   # dxi/dT at the estimate (set by `_estimate`)
        self._dt = 0.0

    def update(self, time_s, angle_rad, duty, supply_voltage_v):
        """One sample: time (s), measured angle (rad), duty applied since the last sample
        (clamped to [0, 1]), supply (V). Returns the `Estimate`."""
        if not (math.isfinite(time_s) and math.isfinite(angle_rad)):
            raise CommandError('estimator input', f'time {time_s!r} s and angle {angle_rad!r} '
                               'rad must be finite')
        duty = 0.0 if not duty > 0.0 else (1.0 if duty > 1.0 else float(duty))
        volt = supply_voltage_v if supply_voltage_v > 0.0 else 0.0   # NaN: no heat
        if self._t is None or time_s < self._t or time_s - self._t > self.config.max_gap_s:
            if self._t is not None:   # time ran back or a long gap: start again from the
                self._xi_init = None     # present temperatures, xi from the angle
                self._init_sd = max(self._init_sd, math.sqrt(self._P[0]))
            self._start(time_s, angle_rad)
        else:
            dt = time_s - self._t
            self._dt = dt
            if dt > 0.0:
                self._predict(dt, duty * volt * volt)
            self._t = time_s
        self._correct_angle(angle_rad)
        self._correct_branch()
        return self._estimate()

    def _predict(self, dt, drive):
        cfg = self.config
        kin = self._kin
        tw, tt, xi = self._tw, self._tt, self._xi
        t_inf = self._t_inf
        r_m, r_a = self._r_m, self._r_a
        r = xi * r_m + (1.0 - xi) * r_a
        power = drive / r
        dp_dxi = -power * (r_m - r_a) / r
        slope0 = self._slope   # at tw, 0 off a branch: latent heat only on a branch
        c_w = self._c_w + self._c_latent * abs(slope0)
        g_ta = self._g_ta
        if self._two_node:
            g_wt = self._g_wt
            a11, a12 = -g_wt / c_w, g_wt / c_w
            a21, a22 = self._a21, self._a22
            half = 0.5 * (a11 + a22)
            disc = math.sqrt(0.25 * (a11 - a22) ** 2 + a12 * a21)
            l1, l2 = half + disc, half - disc
            x1, x2 = math.exp(l1 * dt), math.exp(l2 * dt)
            inv = 1.0 / (l1 - l2)
            p_ = (x1 - x2) * inv
            q_ = (l1 * x2 - l2 * x1) * inv
            f11, f12, f21, f22 = p_ * a11 + q_, p_ * a12, p_ * a21, p_ * a22 + q_
            rt, rw = self._rt, self._rw   # K/W: equilibrium per watt
            # the heat bias b (W) enters the tube (its loss and ambient are what is unsure)
            tt_eq = t_inf + power * rt + self._bias * rt
            tw_eq = t_inf + power * rw + self._bias * rt
            tw1 = tw_eq + f11 * (tw - tw_eq) + f12 * (tt - tt_eq)
            tt1 = tt_eq + f21 * (tw - tw_eq) + f22 * (tt - tt_eq)
            dtw_dp = rw * (1.0 - f11) - f12 * rt
            dtt_dp = rt * (1.0 - f22) - f21 * rw
            dtw_db = rt * (1.0 - f11 - f12)
            dtt_db = rt * (1.0 - f22 - f21)
        else:
            f11 = math.exp(-g_ta * dt / c_w)
            f12 = f21 = f22 = 0.0
            tw_eq = t_inf + (power + self._bias) / g_ta
            tw1 = tw_eq + f11 * (tw - tw_eq)
            tt1 = tt
            dtw_dp = dtw_db = (1.0 - f11) / g_ta
            dtt_dp = dtt_db = 0.0
        # The branch, with a memory of reversals smaller than `reversal_band_k` (module doc):
        # while the wire is back from its extreme by less, xi stays (inside the gap); past the
        # extreme again it goes on along the same branch; past the band it reverses, anchored
        # at the extreme.
        heating = kin.branch == HEATING
        ext = self._extreme
        ahead = tw1 > ext if heating else tw1 < ext
        if ahead:
            start = ext if (tw < ext if heating else tw > ext) else tw
            d_xi = kin.fraction(tw1) - kin.fraction(start)
            self._extreme = tw1
            on_branch = True
        elif abs(tw1 - ext) > cfg.reversal_band_k:
            kin.reinitialise(ext, xi, COOLING if heating else HEATING)
            self._anchor(ext, self._P[0])
            d_xi = kin.fraction(tw1) - kin.fraction(ext)
            self._extreme = tw1
            on_branch = True
        else:
            d_xi = 0.0
            on_branch = False
        self._on_branch = on_branch
        xi1 = min(1.0, max(0.0, xi + d_xi))
        slope1 = kin.slope(tw1) if on_branch else 0.0
        # Jacobian of (tw1, tt1, xi1) in (tw, tt, xi)
        # xi's row has no temperature columns: the rate at which xi follows T is the least sure
        # part of the model, so it must not tell T (it would, at 200 Hz, to 0.05 K and
        # wrongly); T is told by the branch pseudo-measurement, with its error stated.
        # P' = F P F^T, written out: F's last two rows are (0, 0, f33, 0) and (0, 0, 0, 1), and
        # P is kept as its upper triangle (p00 p01 p02 p03 p11 p12 p13 p22 p23 p33): a tenth of
        # the multiplications of the full products, in scalars (a loop over lists cost 3x).
        g1, g2 = dtw_dp * dp_dxi, dtt_dp * dp_dxi
        f33 = 1.0 + slope1 * g1
        p00, p01, p02, p03, p11, p12, p13, p22, p23, p33 = self._P
        a00 = f11 * p00 + f12 * p01 + g1 * p02 + dtw_db * p03
        a01 = f11 * p01 + f12 * p11 + g1 * p12 + dtw_db * p13
        a02 = f11 * p02 + f12 * p12 + g1 * p22 + dtw_db * p23
        a03 = f11 * p03 + f12 * p13 + g1 * p23 + dtw_db * p33
        a11 = f21 * p01 + f22 * p11 + g2 * p12 + dtt_db * p13
        a12 = f21 * p02 + f22 * p12 + g2 * p22 + dtt_db * p23
        a13 = f21 * p03 + f22 * p13 + g2 * p23 + dtt_db * p33
        n00 = a00 * f11 + a01 * f12 + a02 * g1 + a03 * dtw_db
        n01 = a00 * f21 + a01 * f22 + a02 * g2 + a03 * dtt_db
        n11 = (f21 * p00 + f22 * p01 + g2 * p02 + dtt_db * p03) * f21 + a11 * f22 + a12 * g2 \
            + a13 * dtt_db
        n33 = p33 + self._q_bias * dt
        # Process noise: a bias of sigma (W) offsets a node by sigma / G in the steady state;
        # the white noise 2 sigma^2 / (G C) per second has that stationary spread.
        sig_p = cfg.power_error * power
        if self._two_node:
            sig_l = cfg.loss_error * g_ta * abs(tt - t_inf) + g_ta * cfg.ambient_std_k
            n00 += 2.0 * sig_p * sig_p / (self._g_wt * c_w) * dt
            n11 += 2.0 * (sig_p * sig_p + sig_l * sig_l) / (g_ta * self._c_t) * dt
        else:
            sig_l = cfg.loss_error * g_ta * abs(tw - t_inf) + g_ta * cfg.ambient_std_k
            n00 += 2.0 * (sig_p * sig_p + sig_l * sig_l) / (g_ta * c_w) * dt
        n22 = f33 * f33 * p22 + (cfg.kinetics_error * d_xi) ** 2 + self._q_xi * dt
        self._P = (n00, n01, a02 * f33, a03, n11, a12 * f33, a13, n22, f33 * p23, n33)
        self._tw, self._tt, self._xi = tw1, tt1, xi1
        self._power = power

    def _scalar_update(self, h0, h2, innovation, R):
        """Kalman update with the scalar measurement row ``H = (h0, 0, h2, 0)`` (both of the
        filter's measurements have that form), symmetric by construction."""
        p00, p01, p02, p03, p11, p12, p13, p22, p23, p33 = self._P
        b0 = p00 * h0 + p02 * h2   # P H^T
        b1 = p01 * h0 + p12 * h2
        b2 = p02 * h0 + p22 * h2
        b3 = p03 * h0 + p23 * h2
        S = h0 * b0 + h2 * b2 + R
        if not S > 0.0:
            return
        k0, k1, k2, k3 = b0 / S, b1 / S, b2 / S, b3 / S
        self._tw += k0 * innovation
        self._tt += k1 * innovation
        self._xi = min(1.0, max(0.0, self._xi + k2 * innovation))
        self._bias += k3 * innovation
        # P - K H P; the diagonal kept positive against round-off
        self._P = (max(p00 - k0 * b0, 1e-12), p01 - k0 * b1, p02 - k0 * b2, p03 - k0 * b3,
                   max(p11 - k1 * b1, 1e-12), p12 - k1 * b2, p13 - k1 * b3,
                   max(p22 - k2 * b2, 1e-12), p23 - k2 * b3, max(p33 - k3 * b3, 1e-12))

    def _anchor(self, temperature, variance):
        """Remember the reversal the branch is anchored at: the logistic there, the variance
        of its temperature (an error of it moves the branch: `_correct_branch`)."""
        kin = self._kin
        z = kin.k * (temperature - kin.c_a) if kin.branch == HEATING else \
            -kin.k * (temperature - kin.c_m)
        self._anchor_g = _logistic(z)
        self._anchor_var = variance

    def _correct_angle(self, angle):
        # angle_of and _angle_slope in one (the update's hot path)
        xi = self._xi
        p, c = self.config.plant, self._c
        dk = c.stiffness_martensite - c.stiffness_austenite
        k = c.stiffness_austenite + xi * dk
        num = k * c.stroke * (1.0 - xi) - p.antagonist_preload - p.load_torque / c.rocker_arm_radius
        den = k + p.antagonist_stiffness
        h = (dk * c.stroke * (1.0 - xi) - k * c.stroke) * den - num * dk
        h = h / (den * den) / c.rocker_arm_radius
        predicted = p.angle_at_rest + num / den / c.rocker_arm_radius
        self._scalar_update(0.0, h, angle - predicted, self._r_angle)

    def _correct_branch(self):
        if not self._on_branch:
            return
        kin = self._kin
        xi = self._xi
        t_b = self._branch_temperature(xi)
        if t_b is None:
            return
        slope = kin.slope(t_b)
        if abs(slope) < self.config.min_branch_slope:
            return
        # The branch moves with its anchor's error by dT_b/dT_anchor = (1 - g_a) / (1 - g_b)
        # (g the branch's logistic; 1 in its exponential tail, 0 anchored on a saturated end).
        g_b = (xi if kin.branch == HEATING else 1.0 - xi) / kin.scale
        w = (1.0 - self._anchor_g) / (1.0 - g_b) if g_b < 1.0 else 1.0
        w = min(1.0, max(0.0, w))
        # The branch's error is a bias, not white: over its correlation time the samples tell
        # what one does (the update is spread over them).
        spread = max(1.0, self.config.hysteresis_correlation_s / self._dt) if self._dt else 1.0
        r = (self.config.hysteresis_std_k ** 2 + w * w * self._anchor_var) * spread
        # 0 = T_w - T_b(xi), linearised at the updated xi: H = [1, 0, -dT_b/dxi].
        self._scalar_update(1.0, -1.0 / slope, t_b - self._tw, r)

    def _branch_temperature(self, xi):
        """T (degC) at which the active branch has ``xi``; None where it has not."""
        kin = self._kin
        s = kin.scale
        if kin.branch == HEATING:
            # xi = s / (1 + exp(k (T - C_A)))
            if not 0.0 < xi < s:
                return None
            return kin.c_a + math.log(s / xi - 1.0) / kin.k
        # xi = 1 - s / (1 + exp(-k (T - C_M)))
        if not 0.0 < 1.0 - xi < s:
            return None
        return kin.c_m - math.log(s / (1.0 - xi) - 1.0) / kin.k

    def _estimate(self):
        P = self._P
        two = self._two_node
        self._slope = slope = self._kin.slope(self._tw) if self._on_branch else 0.0
        return Estimate(
            time=self._t, temperature=self._tw, temperature_variance=P[0],
            tube_temperature=self._tt if two else math.nan,
            tube_temperature_variance=P[4] if two else math.nan,
            martensite_fraction=self._xi, martensite_fraction_variance=P[7],
            branch=self._kin.branch, branch_slope=slope, heating_power=self._power)
