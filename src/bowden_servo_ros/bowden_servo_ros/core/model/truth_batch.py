"""Many truth plants stepped together: `truth.TruthPlant`'s physics, numpy across plants.

Issue 12 (identification from bags) simulates the parameter sets of a Jacobian together, and
issue 13 runs the plants of many joints in one process; both step N independent truth plants
on one clock. `TruthBatch` holds N of them as arrays of shape (N,) and advances all of them
with one `step`: the equations of `TruthPlant.step` (the `truth` module docstring states them),
in the same sequence (a few expressions regrouped, see below):

* the wire stress from the start of the step (band and load torque), its shift of the
  transformation temperatures;
* the midpoint placed by one backward-Euler step of the wire node (predictor), then the
  thermal nodes solved exactly over the step with P and C_w frozen there (corrector); the
  two-node network for a plant with a tube, the wire alone in air for a bare one (each plant
  may be either);
* the hysteresis moved to the input at the end of the step;
* the mechanics by TR-BDF2, the Coulomb friction implicit in each stage.

The return-point memory is `ReturnPointBatch`: per plant a fixed-capacity stack of reversal
points, arrays (N, MAX_REVERSAL_POINTS + 3) of u and xi (the major loop's two ends, up to
MAX_REVERSAL_POINTS kept points, and the one a reversal pushes before the capacity rule drops
the innermost closed pair) and a depth; the push, wipe-out and capacity rules are those of
`ReturnPointHysteresis.update`.

The results equal N scalar `TruthPlant` runs to rounding: test/test_truth_batch.py holds the
angle, the temperatures and xi to 1e-9 over 10-24 s of mixed drives (seen: 7e-14 rad,
1.4e-12 K, 4e-14 in xi).

Speed (test/benchmarks/bench_truth_batch.py): a step is some 170 numpy calls, and at N <= 64 a
call costs its fixed ~0.6-1 us whatever N, so a step costs ~120-180 us at any N up to 64 on a
quiet core (more when many plants reverse in the same step), where the scalar
`TruthPlant.step` costs ~3.5 us a plant. The batch is therefore slower than N scalar plants
below N ~ 40-50: 0.4-0.6x at N = 21, 1.2-1.9x faster at N = 64 (2 shared cores at load 3-4.5).
It is the tool for many plants (a wide Jacobian, many bag segments, many joints), not a few.
"""

import math
import sys

import numpy as np

from bowden_servo_ros.core.errors import CommandError, ParameterError
from bowden_servo_ros.core.model.plant import _TRBDF2_C0, _TRBDF2_C1, _TRBDF2_D, _TRBDF2_GAMMA
from bowden_servo_ros.core.model.truth import (
    MAX_REVERSAL_POINTS, TruthConstants, TruthParameters)

# plant.py's limits, restated: the largest |z| the logistic is evaluated at (exp(-700) is still
# a normal double) and the largest finite double (`0 <= dt <= _FLOAT_MAX`: finite, >= 0, no NaN)
_LOGISTIC_ARGUMENT_LIMIT = 700.0
_FLOAT_MAX = sys.float_info.max

# Points a stack holds at most: the two ends, MAX_REVERSAL_POINTS, and one pushed by a reversal
# before the capacity rule drops a pair.
STACK_CAPACITY = MAX_REVERSAL_POINTS + 3

# How the step is written (for speed: at N <= 64 numpy's cost is per call, not per element): no
# Python floats as operands (each converts, ~1 us), no np.where or .any() on the hot path
# (np.copyto(where=) and np.count_nonzero are cheaper), constants as (N,) arrays, quantities of
# the same formula stacked as rows of (2, N) arrays (the two poles, the two thermal nodes, the
# two TR-BDF2 stages). Some expressions are regrouped against the scalar code to save calls,
# the same algebra: 1 / (1 + exp(z)) for the logistic (the scalar takes exp(-z) / (1 + exp(-z))
# above 0), products with a stored reciprocal instead of a division, R(xi) = R_a + xi (R_m -
# R_a), the two-node exponential from the half trace and discriminant, the mechanics' f(xi)
# and k(xi) multiplied out as polynomials. They change results by a few ulp per step.


class ReturnPointBatch:
    """N `ReturnPointHysteresis` operators (each with its own k, C_A, C_M) as arrays.

    ``points_u`` and ``points_xi`` (N, STACK_CAPACITY) hold each stack bottom first, ``depth``
    (N,) how many points it has (>= 2: the major loop's ends ``(-inf, 1)`` and ``(+inf, 0)``
    are never popped); ``heating``, ``u`` and ``xi`` as the scalar operator's, and ``slope``,
    dxi/du at ``u`` on the present branch. The present branch of plant i runs from point
    ``depth[i] - 1`` to point ``depth[i] - 2``; its constants (the logistic at both ends) are
    cached by `refresh`, which `update` calls when a reversal or a wipe-out changes a branch.
    For tests and studies, the totals ``reversals``, ``wipe_outs`` (pairs popped) and
    ``capacity_drops`` (pairs dropped by the capacity rule).
    """

    def __init__(self, k, c_a, c_m, u, heating):
        """Operators on the major loop at input ``u`` (degC): its heating curve (from cold)
        where ``heating``, else its cooling curve (`ReturnPointHysteresis` with xi=None)."""
        u = np.array(u, dtype=float, ndmin=1)
        n = u.shape[0]
        self.k, self.c_a, self.c_m = (np.broadcast_to(np.asarray(a, dtype=float), (n,)).copy()
                                      for a in (k, c_a, c_m))
        heating = np.broadcast_to(np.asarray(heating, dtype=bool), (n,)).copy()
        self._zero = np.zeros(n)
        self._one = np.ones(n)
        self._minus_one = -self._one
        self._neg_k = -self.k
        self._limit = np.full(n, _LOGISTIC_ARGUMENT_LIMIT)
        self.points_u = np.zeros((n, STACK_CAPACITY))
        self.points_xi = np.zeros((n, STACK_CAPACITY))
        # heating: [(+inf, 0), (-inf, 1)] (the branch from -inf to +inf); cooling: the reverse
        self.points_u[:, 0] = np.where(heating, math.inf, -math.inf)
        self.points_u[:, 1] = -self.points_u[:, 0]
        self.points_xi[:, 0] = np.where(heating, 0.0, 1.0)
        self.points_xi[:, 1] = 1.0 - self.points_xi[:, 0]
        self.depth = np.full(n, 2, dtype=np.intp)
        self.reversals = self.wipe_outs = self.capacity_drops = 0
        self.heating = heating
        self._base = np.arange(n) * STACK_CAPACITY
        self._base_top, self._base_aim = self._base - 1, self._base - 2
        self._flat_u, self._flat_xi = self.points_u.reshape(-1), self.points_xi.reshape(-1)
        self._most = np.full(n, MAX_REVERSAL_POINTS + 2, dtype=np.intp)
        self.refresh()
        self._commit(u)

    def _logistic(self, z):
        """`plant._logistic`: 1 / (1 + exp(z)), z clamped to 700 above (below -700 it is 1
        either way)."""
        one = self._one
        return one / (one + np.exp(np.minimum(z, self._limit)))

    def refresh(self):
        """Cache every plant's present branch (as `ReturnPointHysteresis._refresh_branch`) and
        what a reversal's branch needs of the top point."""
        top = self._base_top + self.depth     # flat indices into the (N, capacity) stacks
        points_u, points_xi = self._flat_u, self._flat_xi
        o_u, o_xi = points_u.take(top), points_xi.take(top)
        top = self._base_aim + self.depth
        a_u, a_xi = points_u.take(top), points_xi.take(top)
        k, heating = self.k, self.heating
        self.centre = np.where(heating, self.c_a, self.c_m)
        self.s_a, self.inv_span, self.dxi, self.x_a, self.slope_span = self._branch(
            self._logistic(k * (o_u - self.centre)), self._logistic(k * (a_u - self.centre)),
            o_xi, a_xi)
        self.u_aim = a_u
        self.aim_sign = np.where(heating, self._one, self._minus_one)   # (u - aim) sign >= 0:
        # u has passed the aim. A reversal's branch starts at (u, xi), aims at the top point.
        self.top_xi = o_xi
        self.reverse_centre = np.where(heating, self.c_m, self.c_a)
        self.reverse_s_a = self._logistic(k * (o_u - self.reverse_centre))

    def _branch(self, s_o, s_a, o_xi, a_xi):
        """(s_a, 1 / span, dxi, aim xi, slope factor / span) of branches from (., o_xi) to
        (., a_xi) with the logistic s_o and s_a at their ends.

        A branch of zero span (both ends' logistics equal) stays at its origin's xi with zero
        slope (as `ReturnPointHysteresis._on`): stored as 1 / span = 1, dxi 0 and aim xi =
        origin xi, so the same formulas give that.
        """
        span = s_o - s_a
        dxi = o_xi - a_xi
        flat = span == self._zero
        if np.count_nonzero(flat):
            span = np.where(flat, 1.0, span)
            dxi = np.where(flat, 0.0, dxi)
            a_xi = np.where(flat, o_xi, a_xi)
        inv_span = self._one / span
        return s_a, inv_span, dxi, a_xi, dxi * self._neg_k * inv_span

    def _xi(self, g, s_a, inv_span, dxi, x_a):
        """xi on a branch where the logistic is ``g``: the ratio clipped to [0, 1]."""
        ratio = np.minimum(np.maximum((g - s_a) * inv_span, self._zero), self._one)
        return x_a + dxi * ratio

    def _commit(self, u):
        """Set the input to ``u`` on the present branch: xi, the logistic and the slope."""
        g = self._logistic(self.k * (u - self.centre))
        self.u = u
        self.xi = self._xi(g, self.s_a, self.inv_span, self.dxi, self.x_a)
        self.slope = self.slope_span * g * (self._one - g)
        self._reverse_cache = None

    def _reverse(self):
        """(s_o, `_branch`) of each plant's reversal branch, from (u, xi) to the top point,
        s_o its logistic at u; computed once per input."""
        if self._reverse_cache is None:
            s_o = self._logistic(self.k * (self.u - self.reverse_centre))
            self._reverse_cache = (s_o,) + self._branch(s_o, self.reverse_s_a, self.xi,
                                                        self.top_xi)
        return self._reverse_cache

    def input_slope(self, heating):
        """dxi/du (1/K) at the present input on the branch taken in direction ``heating``
        (array of bool): `ReturnPointHysteresis.slope(heating)`."""
        reverse = heating != self.heating
        if not np.count_nonzero(reverse):
            return self.slope
        g, _, _, _, _, slope_span = self._reverse()
        slope = self.slope.copy()
        np.copyto(slope, slope_span * g * (self._one - g), where=reverse)
        return slope

    def prospective(self, u):
        """(xi, dxi/du) if the input moved to ``u`` now, reversal included, not committed:
        `ReturnPointHysteresis.fraction(u)` and ``slope(u > self.u, u)``."""
        one = self._one
        g = self._logistic(self.k * (u - self.centre))
        xi = self._xi(g, self.s_a, self.inv_span, self.dxi, self.x_a)
        slope = self.slope_span * g * (one - g)
        reverse = (u > self.u) != self.heating
        if np.count_nonzero(reverse):
            _, s_a, inv_span, dxi, x_a, slope_span = self._reverse()
            g = self._logistic(self.k * (u - self.reverse_centre))
            np.copyto(xi, self._xi(g, s_a, inv_span, dxi, x_a), where=reverse)
            np.copyto(slope, slope_span * g * (one - g), where=reverse)
            np.copyto(xi, self.xi, where=u == self.u)
        return xi, slope

    def update(self, u):
        """Move every input to ``u`` (N,): reversal, capacity rule, wiping out, then xi on the
        branch (`ReturnPointHysteresis.update`); return xi."""
        # sign: +1 on a heating branch, -1 cooling. A move against it reverses (a plant that
        # stays still does not); one that reaches the aim wipes out (no plant rests beyond it).
        sign, zero = self.aim_sign, self._zero
        if np.count_nonzero(((u - self.u) * sign < zero) | ((u - self.u_aim) * sign >= zero)):
            self._reverse_and_wipe_out(u)
        self._commit(u)
        return self.xi

    def _reverse_and_wipe_out(self, u):
        heating = u > self.u
        moved = u != self.u
        reverse = moved & (heating != self.heating)
        count = np.count_nonzero(reverse)
        changed = bool(count)
        if changed:
            # push (u, xi) where the direction reversed: every plant writes the free slot above
            # its top (at most index MAX_REVERSAL_POINTS + 2, so there is one), the reversed
            # ones take it onto the stack
            top = self._base + self.depth
            self._flat_u[top] = self.u
            self._flat_xi[top] = self.xi
            self.depth += reverse
            np.copyto(self.heating, heating, where=reverse)
            self.reversals += count
            if np.count_nonzero(self.depth > self._most):
                # drop the innermost closed pair below the present branch
                full = np.flatnonzero(self.depth > self._most)
                self.capacity_drops += full.size
                top = self.depth[full] - 1
                self.points_u[full, top - 2] = self.points_u[full, top]
                self.points_xi[full, top - 2] = self.points_xi[full, top]
                self.depth[full] = top - 1
            aim = self._flat_u.take(self._base_aim + self.depth)
            sign = np.where(self.heating, self._one, self._minus_one)
        else:
            aim, sign = self.u_aim, self.aim_sign
        # Wiping out: pop pairs while u has passed the present branch's aim. The ends of the
        # major loop (+-inf) stop it; a step usually pops none, at most a few.
        pop = moved & ((u - aim) * sign >= self._zero)
        count = np.count_nonzero(pop)
        while count:
            changed = True
            self.wipe_outs += count
            self.depth -= pop
            self.depth -= pop
            aim = self._flat_u.take(self._base_aim + self.depth)
            pop &= (u - aim) * sign >= self._zero
            count = np.count_nonzero(pop)
        if changed:
            self.refresh()


class TruthBatch:
    """N `TruthPlant`s stepped together (module docstring); arrays of shape (N,).

    State (arrays, SI, degC): ``temperature`` (the wire's), ``tube_temperature`` (NaN for a
    bare wire), ``martensite_fraction``, ``contraction``, ``contraction_rate``,
    ``heating_power``, ``wire_stress``, ``temperature_shift``, ``duty``; ``angle`` and
    ``angular_velocity`` (rad, rad/s) from them; ``time`` (s, one clock). ``kinetics`` is the
    `ReturnPointBatch`. The arrays are replaced by each step, not written in place.
    """

    def __init__(self, params, temperatures=None):
        """``params``: a sequence of N `TruthParameters` (any may differ, ``has_tube``
        included). ``temperatures``: None (every plant cold at its ambient: martensite on the
        major heating curve) or N initial temperatures (degC; None for a cold plant): the
        initial state of ``TruthPlant(params[i], temperatures[i])``."""
        self.params = tuple(params)
        if not self.params:
            raise ParameterError('params', 0, 'need at least one TruthParameters')
        for p in self.params:
            if not isinstance(p, TruthParameters):
                raise ParameterError('params', type(p).__name__,
                                     'must be TruthParameters (truth_parameters() converts)')
        n = self.size = len(self.params)
        if temperatures is None:
            temperatures = [None] * n
        temperatures = list(temperatures)
        if len(temperatures) != n:
            raise ParameterError('temperatures', len(temperatures), f'need {n}, one per plant')
        self.constants = tuple(TruthConstants.of(p) for p in self.params)
        self._columns()
        cold = np.array([t is None for t in temperatures])
        t0 = np.array([p.ambient_temperature if t is None else float(t)
                       for p, t in zip(self.params, temperatures)])
        # As TruthPlant.__init__: the shift depends on the static stress, which depends on xi.
        xi = np.where(cold, 1.0, 0.5)
        for _ in range(4):
            x = self.equilibrium_contraction(xi)
            stress = np.maximum(0.0, self._preload + self._k_ant * x + self._load_force) \
                / self._area
            shift = (stress - self._ref_stress) / self._stress_coefficient
            kin = ReturnPointBatch(self._k, self._c_a, self._c_m, t0 - shift, cold)
            xi = kin.xi
        self.kinetics = kin
        # (wire, tube) temperatures, degC; `temperature` and `tube_temperature` are the rows
        self._temperatures = np.array([t0, np.where(self._has_tube, t0, math.nan)])
        self.temperature, self.tube_temperature = self._temperatures
        self.martensite_fraction = xi.copy()
        self.contraction = self.equilibrium_contraction(xi)
        self.contraction_rate = np.zeros(n)
        force = self._preload + self._k_ant * self.contraction + self._load_force
        self.wire_stress = np.where(force > 0.0, force / self._area, 0.0)
        self.temperature_shift = shift
        self.heating_power = np.zeros(n)
        self.duty = np.zeros(n)
        self.time = 0.0
        # the mechanics' f(xi) and k(xi) at the present xi (the next step's start)
        self._f_end, self._k_end = self._stiffness(xi)
        self._dt = None   # `_prepare` on the first step

    def _columns(self):
        """The per-plant parameters and constants as arrays (N,)."""
        ps, cs = self.params, self.constants
        n = len(ps)

        def col(get):
            return np.array([get(p, c) for p, c in zip(ps, cs)], dtype=float)

        self._has_tube = np.array([p.has_tube for p in ps])
        self._bare_mask = ~self._has_tube
        self._all_tube = bool(self._has_tube.all())
        self._any_tube = bool(self._has_tube.any())
        self._zero, self._one, self._half = np.zeros(n), np.ones(n), np.full(n, 0.5)
        self._gamma = np.full(n, _TRBDF2_GAMMA)
        self._c1, self._c0 = np.full(n, _TRBDF2_C1), np.full(n, _TRBDF2_C0)
        volt = col(lambda p, c: p.supply_voltage)
        self._vv = volt * volt
        self._r_a = col(lambda p, c: c.resistance_austenite)
        self._dr = col(lambda p, c: c.resistance_martensite) - self._r_a
        self._t_inf = col(lambda p, c: p.ambient_temperature)
        self._preload = col(lambda p, c: p.antagonist_preload)
        self._k_ant = col(lambda p, c: p.antagonist_stiffness)
        self._load_force = col(lambda p, c: p.load_torque / c.rocker_arm_radius)
        self._offset = self._preload + self._load_force
        self._area = col(lambda p, c: c.wire_area)
        self._inv_area = 1.0 / self._area
        self._ref_stress = col(lambda p, c: p.reference_stress)
        self._stress_coefficient = col(lambda p, c: p.stress_coefficient)
        self._inv_csig = 1.0 / self._stress_coefficient
        self._ref_csig = self._ref_stress / self._stress_coefficient
        self._c_ws = col(lambda p, c: c.wire_heat_capacity)
        self._latent = col(lambda p, c: c.latent_heat_capacity)
        self._g_ta = col(lambda p, c: c.ambient_conductance)
        # two nodes; a bare wire gets stand-ins that keep its unused tube path finite (a21 > 0:
        # distinct poles)
        self._g_wt = col(lambda p, c: c.wire_tube_conductance if p.has_tube else 1.0)
        self._r_wa = 1.0 / self._g_ta + 1.0 / self._g_wt
        self._a21 = col(lambda p, c: c.wire_tube_conductance / c.tube_heat_capacity
                        if p.has_tube else 1.0)
        self._a22 = col(lambda p, c: -(c.wire_tube_conductance + c.ambient_conductance)
                        / c.tube_heat_capacity if p.has_tube else -1.0)
        self._inv_m = col(lambda p, c: 1.0 / p.effective_mass)
        self._b = col(lambda p, c: p.damping * (1.0 / p.effective_mass))
        self._fc = col(lambda p, c: p.coulomb_friction * (1.0 / p.effective_mass))
        self._friction = bool(np.count_nonzero(self._fc))
        self._k_a = col(lambda p, c: c.stiffness_austenite)
        self._k_m = col(lambda p, c: c.stiffness_martensite)
        self._dk = self._k_m - self._k_a
        self._stroke = col(lambda p, c: c.stroke)
        self._arm = col(lambda p, c: c.rocker_arm_radius)
        self._angle_at_rest = col(lambda p, c: p.angle_at_rest)
        self._k = col(lambda p, c: p.transformation_steepness)
        self._c_a = col(lambda p, c: p.austenite_centre_temperature)
        self._c_m = col(lambda p, c: p.martensite_centre_temperature)
        self._two = np.empty((2, n))   # scratch: the poles, then (xi_gamma, xi)
        # the two-node network's matrix by rows: (a11, a22) with a11 = -a set per solve, and
        # (a12, a21) with a12 = a; the equilibria T_inf + P (1 / G_ta + 1 / G_wt, 1 / G_ta)
        self._own = np.array([np.zeros(n), self._a22])
        self._cross = np.array([np.zeros(n), self._a21])
        self._r_eq = np.array([self._r_wa, 1.0 / self._g_ta])
        self._nan = np.full(n, math.nan)
        # the mechanics per unit mass, f(xi) = f0 + xi (f1 + xi f2), k(xi) = k0 + xi k1
        # (`_stiffness` multiplied out)
        s_m = self._stroke * self._inv_m
        self._f0 = (self._k_a * self._stroke - self._offset) * self._inv_m
        self._f1 = (self._dk - self._k_a) * s_m
        self._f2 = -self._dk * s_m
        self._k0 = (self._k_a + self._k_ant) * self._inv_m
        self._k1 = self._dk * self._inv_m

    def _prepare(self, dt):
        """The constants of `step` that depend on ``dt`` (s), as `TruthPlant._prepare`."""
        n = self.size
        d = _TRBDF2_D * dt
        self._dt2 = np.full((2, n), dt)
        self._decay = -self._g_ta * dt
        self._d = np.full(n, d)
        self._den_b = 1.0 + d * self._b
        self._dd = np.full(n, d * d)
        self._slips = np.array([2.0 * d * self._fc, d * self._fc])   # the two stages' slips
        self._dt = dt

    def equilibrium_contraction(self, xi):
        """The static contraction (m) of each plant at phase fraction ``xi``, present loads."""
        k_wire = xi * self._k_m + (1.0 - xi) * self._k_a
        return ((k_wire * self._stroke * (1.0 - xi) - self._preload - self._load_force)
                / (k_wire + self._k_ant))

    def _stiffness(self, xi):
        """(f, k) of the mechanics x'' = f - k x - b x' per unit mass at ``xi`` ((N,) or
        (2, N)): f = (K(xi) stroke (1 - xi) - offset) / m, k = (K(xi) + k_ant) / m with
        K(xi) = K_a + xi (K_m - K_a), as polynomials in xi."""
        return (self._f0 + xi * (self._f1 + xi * self._f2), self._k0 + xi * self._k1)

    @property
    def angle(self):
        """True rocker angles (rad), (N,)."""
        return self._angle_at_rest + self.contraction / self._arm

    @property
    def angular_velocity(self):
        """True rocker angular velocities (rad/s), (N,)."""
        return self.contraction_rate / self._arm

    def _exponential(self, c_w):
        """exp(A dt) = p A + q I of the wire-tube network (`truth._two_nodes`) with the wire's
        heat capacity ``c_w``: (a = G_wt / c_w, p, q)."""
        half = self._half
        a = self._g_wt / c_w                          # a11 = -a, a12 = a
        w = half * (a + self._a22)
        disc = np.sqrt(w * w + a * self._a21)         # > 0: distinct real poles
        mean = w - a                                  # (a11 + a22) / 2
        poles = self._two
        np.add(mean, disc, out=poles[0])
        np.subtract(mean, disc, out=poles[1])
        x = np.exp(poles * self._dt2)
        inv = half / disc                             # 1 / (l1 - l2)
        cross = poles * x[::-1]                       # l1 x2, l2 x1
        return a, (x[0] - x[1]) * inv, (cross[0] - cross[1]) * inv

    def _bare(self, t_w0, power, c_w):
        """The bare wire's exact step: the wire temperature after the step."""
        target = self._t_inf + power / self._g_ta
        return target + (t_w0 - target) * np.exp(self._decay / c_w)

    def step(self, duty, dt):
        """Advance every plant by ``dt`` s (>= 0, one for all) with heater duties ``duty``
        ((N,) or a scalar for all), each clamped to [0, 1] as `TruthPlant.step`: NaN and
        values below 0 heat nothing, values above 1 (and +inf) heat fully."""
        if not 0.0 <= dt <= _FLOAT_MAX:
            raise CommandError('time step', f'dt={dt!r} s must be finite and >= 0')
        if dt == 0.0:
            return
        duty = np.asarray(duty, dtype=float)
        if duty.shape != (self.size,):
            if duty.ndim != 0:
                raise CommandError('duty', f'shape {duty.shape}: need ({self.size},) or a '
                                   'scalar')
            duty = np.full(self.size, duty)
        if dt != self._dt:
            self._prepare(dt)
        kin = self.kinetics
        zero, one, half = self._zero, self._one, self._half
        tube, bare = self._any_tube, not self._all_tube
        duty = np.minimum(np.fmax(duty, zero), one)   # fmax: NaN -> 0
        drive = duty * self._vv
        xi0 = self.martensite_fraction
        temperatures = self._temperatures
        t_w0, t_t0 = temperatures
        x0 = self.contraction
        v0 = self.contraction_rate
        # Stress: the load the wire carries at the start of the step (as TruthPlant.step).
        stress = np.maximum(self._k_ant * x0 + self._offset, zero) * self._inv_area
        shift = stress * self._inv_csig - self._ref_csig
        power = drive / (self._r_a + xi0 * self._dr)
        if tube:
            rise = t_w0 - t_t0
            heating = power > self._g_wt * rise
        if bare:
            target = self._t_inf + power / self._g_ta
            if tube:
                np.copyto(heating, target > t_w0, where=self._bare_mask)
            else:
                heating = target > t_w0
        # Predictor: dxi/du at the start, on the branch u takes in direction `heating`.
        c_w = self._c_ws - self._latent * kin.input_slope(heating)
        # The midpoint's place only: one backward-Euler step of the wire node towards its
        # equilibrium with the tube (bare: the air) held, as TruthPlant.step.
        if tube:
            a = self._g_wt * dt / c_w
            t_w1 = t_w0 + (power / self._g_wt - rise) * a / (one + a)
        if bare:
            a = -self._decay / c_w
            t_w1_bare = t_w0 + (target - t_w0) * a / (one + a)
            if tube:
                np.copyto(t_w1, t_w1_bare, where=self._bare_mask)
            else:
                t_w1 = t_w1_bare
        # Corrector: xi, P and c_w at the predicted midpoint.
        xi_mid, slope = kin.prospective(half * (t_w0 + t_w1) - shift)
        power = drive / (self._r_a + xi_mid * self._dr)
        c_w = self._c_ws - self._latent * slope
        if tube:
            # both nodes by rows: T_eq + (p A + q I) (T - T_eq), the tube's NaN for a bare wire
            a, p, q = self._exponential(c_w)
            own, cross = self._own, self._cross
            np.negative(a, out=own[0])
            cross[0] = a
            equilibria = self._t_inf + power * self._r_eq
            error = temperatures - equilibria
            temperatures = equilibria + (p * own + q) * error + (p * cross) * error[::-1]
        if bare:
            t_w_bare = self._bare(t_w0, power, c_w)
            if tube:
                np.copyto(temperatures[0], t_w_bare, where=self._bare_mask)
            else:
                temperatures = np.array([t_w_bare, self._nan])
        t_w = temperatures[0]
        # Phase: the hysteresis moved to u at the end.
        xi = kin.update(t_w - shift)
        # Mechanics: TR-BDF2 with xi linear in time, Coulomb friction implicit in each stage
        # (as TruthPlant.step); f and k of the trapezoidal stage's end and the step's end at once.
        d, den_b, dd = self._d, self._den_b, self._dd
        a0 = self._f_end - self._k_end * x0 - self._b * v0
        both = self._two
        np.subtract(xi, xi0, out=both[0])
        np.multiply(both[0], self._gamma, out=both[0])
        np.add(both[0], xi0, out=both[0])
        both[1] = xi
        f_both, k_both = self._stiffness(both)
        den_both = den_b + dd * k_both
        if self._friction:   # the slip velocity, or 0 while the net force is within F_c
            slip_g, slip = self._slips / den_both
        f, k, den = f_both[0], k_both[0], den_both[0]
        dv0 = d * v0
        v_g = (v0 + d * (a0 + f - k * (x0 + dv0))) / den
        if self._friction:
            v_g = np.copysign(np.maximum(np.abs(v_g) - slip_g, zero), v_g)
        x_g = x0 + dv0 + d * v_g
        f, k, den = f_both[1], k_both[1], den_both[1]
        rx = self._c1 * x_g - self._c0 * x0
        v = (self._c1 * v_g - self._c0 * v0 + d * (f - k * rx)) / den
        if self._friction:
            v = np.copysign(np.maximum(np.abs(v) - slip, zero), v)
        self._f_end, self._k_end = f, k
        self.contraction = rx + d * v
        self.contraction_rate = v
        self._temperatures = temperatures
        self.temperature, self.tube_temperature = temperatures
        self.martensite_fraction = xi
        self.heating_power = power
        self.duty = duty
        self.time += dt
        self.wire_stress = stress
        self.temperature_shift = shift

    def run(self, duties, dt):
        """Step through duties (T, N) (or (T,): one duty for all plants each step); return the
        angles (rad) after each step, (T, N)."""
        duties = np.asarray(duties, dtype=float)
        if duties.ndim == 1:
            duties = np.repeat(duties[:, None], self.size, axis=1)
        if duties.ndim != 2 or duties.shape[1] != self.size:
            raise CommandError('duties', f'shape {duties.shape}: need (T, {self.size}) or (T,)')
        angles = np.empty(duties.shape)
        for i, row in enumerate(duties):
            self.step(row, dt)
            angles[i] = self.angle
        return angles
