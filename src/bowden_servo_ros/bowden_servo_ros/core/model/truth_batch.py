"""Many truth plants stepped together: `truth.TruthPlant`'s physics, numpy across plants.

Issue 12 (identification from bags) simulates the parameter sets of a Jacobian together, and
issue 13 runs the plants of many joints in one process; both step N independent truth plants
on one clock. `TruthBatch` holds N of them as arrays of shape (N,) and advances all of them
with one `step`: the equations of `TruthPlant.step` (the `truth` module docstring states them),
in the same order of operations:

* the wire stress from the start of the step (band and load torque), its shift of the
  transformation temperatures;
* the thermal nodes solved exactly over the step with P and C_w frozen, at the start
  (predictor), then at the predicted midpoint (corrector); the two-node network for a plant
  with a tube, the wire alone in air for a bare one (each plant may be either);
* the hysteresis moved to the input at the end of the step;
* the mechanics by TR-BDF2, the Coulomb friction implicit in each stage.

The return-point memory is `ReturnPointBatch`: per plant a fixed-capacity stack of reversal
points, arrays (N, MAX_REVERSAL_POINTS + 3) of u and xi (the major loop's two ends, up to
MAX_REVERSAL_POINTS kept points, and the one a reversal pushes before the capacity rule drops
the innermost closed pair) and a depth; the push, wipe-out and capacity rules are those of
`ReturnPointHysteresis.update`.

The results equal N scalar `TruthPlant` runs to rounding (test/test_truth_batch.py holds them
to 1e-9). Speed: numpy costs a fixed ~0.5-2 us per operation at small N and a step is some 200
operations, so the batch pays off against N scalar plants only from N ~ 20 on
(test/benchmarks/bench_truth_batch.py prints the figures).
"""

import math

import numpy as np

from bowden_servo_ros.core.errors import CommandError, ParameterError
from bowden_servo_ros.core.model.plant import (
    _FLOAT_MAX, _LOGISTIC_ARGUMENT_LIMIT, _TRBDF2_C0, _TRBDF2_C1, _TRBDF2_D, _TRBDF2_GAMMA)
from bowden_servo_ros.core.model.truth import (
    MAX_REVERSAL_POINTS, TruthConstants, TruthParameters)

# Points a stack holds at most: the two ends, MAX_REVERSAL_POINTS, and one pushed by a reversal
# before the capacity rule drops a pair.
STACK_CAPACITY = MAX_REVERSAL_POINTS + 3


def _logistic(z):
    """`plant._logistic` over an array: 1 / (1 + exp(z)), z clamped to +-700, the same two
    forms (exp(-z) / (1 + exp(-z)) above 0) so the results are the scalar's."""
    e = np.exp(-np.abs(np.clip(z, -_LOGISTIC_ARGUMENT_LIMIT, _LOGISTIC_ARGUMENT_LIMIT)))
    return np.where(z > 0.0, e, 1.0) / (1.0 + e)


def _unit_clip(ratio):
    """ratio clipped to [0, 1]; NaN stays NaN (as the scalar's chained comparison)."""
    return np.minimum(np.maximum(ratio, 0.0), 1.0)


class ReturnPointBatch:
    """N `ReturnPointHysteresis` operators (each with its own k, C_A, C_M) as arrays.

    ``points_u`` and ``points_xi`` (N, STACK_CAPACITY) hold each stack bottom first, ``depth``
    (N,) how many points it has (>= 2: the major loop's ends ``(-inf, 1)`` and ``(+inf, 0)``
    are never popped); ``heating``, ``u`` and ``xi`` as the scalar operator's. The present
    branch of plant i runs from point ``depth[i] - 1`` to point ``depth[i] - 2``; its
    constants (the logistic at both ends) are cached by `refresh`, which `update` calls when a
    reversal or a wipe-out changes a branch. For tests and studies: ``max_depth``, the deepest
    stack any plant has had (MAX_REVERSAL_POINTS + 3 when the capacity rule was taken), and the
    totals ``reversals``, ``wipe_outs`` (pairs popped) and ``capacity_drops``.
    """

    def __init__(self, k, c_a, c_m, u, heating):
        """Operators on the major loop at input ``u`` (degC): its heating curve (from cold)
        where ``heating``, else its cooling curve (`ReturnPointHysteresis` with xi=None)."""
        u = np.array(u, dtype=float, ndmin=1)
        n = u.shape[0]
        self.k, self.c_a, self.c_m = (np.broadcast_to(np.asarray(a, dtype=float), (n,)).copy()
                                      for a in (k, c_a, c_m))
        heating = np.broadcast_to(np.asarray(heating, dtype=bool), (n,)).copy()
        self.points_u = np.zeros((n, STACK_CAPACITY))
        self.points_xi = np.zeros((n, STACK_CAPACITY))
        # heating: [(+inf, 0), (-inf, 1)] (the branch from -inf to +inf); cooling: the reverse
        self.points_u[:, 0] = np.where(heating, math.inf, -math.inf)
        self.points_u[:, 1] = -self.points_u[:, 0]
        self.points_xi[:, 0] = np.where(heating, 0.0, 1.0)
        self.points_xi[:, 1] = 1.0 - self.points_xi[:, 0]
        self.depth = np.full(n, 2, dtype=np.intp)
        self.max_depth = 2
        self.reversals = self.wipe_outs = self.capacity_drops = 0
        self.heating = heating
        self.u = u
        self._rows = np.arange(n)
        self.refresh()
        self.g = _logistic(self.k * (u - self.centre))
        self.xi = self._on_present(self.g)

    def refresh(self):
        """Cache every plant's present branch (as `ReturnPointHysteresis._refresh_branch`) and
        what a reversal's branch needs of the top point.

        A branch of zero span (both ends' logistics equal) stays at its origin's xi with zero
        slope: stored as span 1, dxi 0 and aim xi = origin xi, so the same formulas give that.
        """
        rows, top = self._rows, self.depth - 1
        k, heating = self.k, self.heating
        o_u = self.points_u[rows, top]
        o_xi = self.points_xi[rows, top]
        a_u = self.points_u[rows, top - 1]
        a_xi = self.points_xi[rows, top - 1]
        self.centre = np.where(heating, self.c_a, self.c_m)
        s_o = _logistic(k * (o_u - self.centre))
        s_a = _logistic(k * (a_u - self.centre))
        span = s_o - s_a
        flat = span == 0.0
        dxi = o_xi - a_xi
        self.s_a = s_a
        self.span = np.where(flat, 1.0, span)
        self.dxi = np.where(flat, 0.0, dxi)
        self.x_a = np.where(flat, o_xi, a_xi)
        self.slope_factor = np.where(flat, 0.0, -dxi * k)
        self.u_aim = a_u
        # a reversal's branch starts at (u, xi) and aims at the top point, the other way
        self.top_u = o_u
        self.top_xi = o_xi
        self.reverse_centre = np.where(heating, self.c_m, self.c_a)
        self.reverse_s_a = _logistic(k * (o_u - self.reverse_centre))

    def _on_present(self, g):
        """xi on the present branch where the logistic is ``g``."""
        return self.x_a + self.dxi * _unit_clip((g - self.s_a) / self.span)

    def _reverse_branch(self):
        """(s_a, span, dxi, x_a, slope_factor, s_o) of each plant's reversal branch from
        (u, xi) to the top point, zero span handled as in `refresh`."""
        s_o = _logistic(self.k * (self.u - self.reverse_centre))
        span = s_o - self.reverse_s_a
        flat = span == 0.0
        dxi = self.xi - self.top_xi
        return (self.reverse_s_a, np.where(flat, 1.0, span), np.where(flat, 0.0, dxi),
                np.where(flat, self.xi, self.top_xi), np.where(flat, 0.0, -dxi * self.k), s_o)

    def input_slope(self, heating):
        """dxi/du (1/K) at the present input on the branch taken in direction ``heating``
        (array of bool): `ReturnPointHysteresis.slope(heating)`."""
        g = self.g
        slope = self.slope_factor * g * (1.0 - g) / self.span
        reverse = heating != self.heating
        if reverse.any():
            _, span, _, _, factor, g = self._reverse_branch()
            slope = np.where(reverse, factor * g * (1.0 - g) / span, slope)
        return slope

    def prospective(self, u):
        """(xi, dxi/du) if the input moved to ``u`` now, reversal included, not committed:
        `ReturnPointHysteresis.fraction(u)` and ``slope(u > self.u, u)``."""
        reverse = (u > self.u) != self.heating
        if reverse.any():
            s_a_r, span_r, dxi_r, x_a_r, factor_r, _ = self._reverse_branch()
            centre = np.where(reverse, self.reverse_centre, self.centre)
            s_a = np.where(reverse, s_a_r, self.s_a)
            span = np.where(reverse, span_r, self.span)
            dxi = np.where(reverse, dxi_r, self.dxi)
            x_a = np.where(reverse, x_a_r, self.x_a)
            factor = np.where(reverse, factor_r, self.slope_factor)
        else:
            centre, s_a, span, dxi, x_a, factor = (self.centre, self.s_a, self.span, self.dxi,
                                                   self.x_a, self.slope_factor)
        g = _logistic(self.k * (u - centre))
        xi = x_a + dxi * _unit_clip((g - s_a) / span)
        xi = np.where(u == self.u, self.xi, xi)
        return xi, factor * g * (1.0 - g) / span

    def update(self, u):
        """Move every input to ``u`` (N,): reversal, capacity rule, wiping out, then xi on the
        branch (`ReturnPointHysteresis.update`); return xi (the array, not a copy)."""
        moved = u != self.u
        heating = u > self.u
        reverse = moved & (heating != self.heating)
        changed = reverse.any()
        rows = self._rows
        if changed:
            r = rows[reverse]
            top = self.depth[r]
            self.points_u[r, top] = self.u[r]
            self.points_xi[r, top] = self.xi[r]
            self.depth[r] = top + 1
            self.heating[r] = heating[r]
            self.max_depth = max(self.max_depth, int(self.depth.max()))
            self.reversals += r.size
            full = r[self.depth[r] > MAX_REVERSAL_POINTS + 2]
            if full.size:   # drop the innermost closed pair below the present branch
                self.capacity_drops += full.size
                top = self.depth[full] - 1
                self.points_u[full, top - 2] = self.points_u[full, top]
                self.points_xi[full, top - 2] = self.points_xi[full, top]
                self.depth[full] = top - 1
        # Wiping out: pop pairs while u has passed the present branch's aim. The ends of the
        # major loop (+-inf) stop it; a step usually pops none, at most a few.
        aim = self.u_aim if not changed else self.points_u[rows, self.depth - 2]
        pop = moved & np.where(self.heating, u >= aim, u <= aim)
        while pop.any():
            changed = True
            r = rows[pop]
            self.wipe_outs += r.size
            self.depth[r] -= 2
            aim = self.points_u[r, self.depth[r] - 2]
            pop[r] = np.where(self.heating[r], u[r] >= aim, u[r] <= aim)
        if changed:
            self.refresh()
        g = _logistic(self.k * (u - self.centre))
        self.xi = np.where(moved, self._on_present(g), self.xi)
        self.g = np.where(moved, g, self.g)
        self.u = np.array(u, dtype=float)
        return self.xi


class TruthBatch:
    """N `TruthPlant`s stepped together (module docstring); arrays of shape (N,).

    State (arrays, SI, degC): ``temperature`` (the wire's), ``tube_temperature`` (NaN for a
    bare wire), ``martensite_fraction``, ``contraction``, ``contraction_rate``,
    ``heating_power``, ``wire_stress``, ``temperature_shift``, ``duty``; ``angle`` and
    ``angular_velocity`` (rad, rad/s) from them; ``time`` (s, one clock). ``kinetics`` is the
    `ReturnPointBatch`.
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
            shift = (self._static_stress(xi) - self._ref_stress) / self._stress_coefficient
            kin = ReturnPointBatch(self._k, self._c_a, self._c_m, t0 - shift, cold)
            xi = kin.xi
        self.kinetics = kin
        self.temperature = t0.copy()
        self.tube_temperature = np.where(self._has_tube, t0, math.nan)
        self.martensite_fraction = xi.copy()
        self.contraction = self.equilibrium_contraction(xi)
        self.contraction_rate = np.zeros(n)
        force = self._preload + self._k_ant * self.contraction + self._load_force
        self.wire_stress = np.where(force > 0.0, force / self._area, 0.0)
        self.temperature_shift = shift
        self.heating_power = np.zeros(n)
        self.duty = np.zeros(n)
        self.time = 0.0
        self._dt = None   # `_prepare` on the first step

    def _columns(self):
        """The per-plant parameters and constants as arrays (N,)."""
        ps, cs = self.params, self.constants

        def col(get):
            return np.array([get(p, c) for p, c in zip(ps, cs)], dtype=float)

        self._has_tube = np.array([p.has_tube for p in ps])
        self._all_tube = bool(self._has_tube.all())
        self._any_tube = bool(self._has_tube.any())
        self._volt = col(lambda p, c: p.supply_voltage)
        self._r_m = col(lambda p, c: c.resistance_martensite)
        self._r_a = col(lambda p, c: c.resistance_austenite)
        self._t_inf = col(lambda p, c: p.ambient_temperature)
        self._preload = col(lambda p, c: p.antagonist_preload)
        self._k_ant = col(lambda p, c: p.antagonist_stiffness)
        self._load_force = col(lambda p, c: p.load_torque / c.rocker_arm_radius)
        self._area = col(lambda p, c: c.wire_area)
        self._ref_stress = col(lambda p, c: p.reference_stress)
        self._stress_coefficient = col(lambda p, c: p.stress_coefficient)
        self._c_ws = col(lambda p, c: c.wire_heat_capacity)
        self._latent = col(lambda p, c: c.latent_heat_capacity)
        self._g_ta = col(lambda p, c: c.ambient_conductance)
        # two nodes; a bare wire gets stand-ins that keep its unused tube path finite (a21 > 0:
        # distinct poles)
        self._g_wt = col(lambda p, c: c.wire_tube_conductance if p.has_tube else 1.0)
        self._a21 = col(lambda p, c: c.wire_tube_conductance / c.tube_heat_capacity
                        if p.has_tube else 1.0)
        self._a22 = col(lambda p, c: -(c.wire_tube_conductance + c.ambient_conductance)
                        / c.tube_heat_capacity if p.has_tube else -1.0)
        self._inv_m = col(lambda p, c: 1.0 / p.effective_mass)
        self._b = col(lambda p, c: p.damping * (1.0 / p.effective_mass))
        self._fc = col(lambda p, c: p.coulomb_friction * (1.0 / p.effective_mass))
        self._k_m = col(lambda p, c: c.stiffness_martensite)
        self._k_a = col(lambda p, c: c.stiffness_austenite)
        self._stroke = col(lambda p, c: c.stroke)
        self._offset = col(lambda p, c: p.antagonist_preload
                           + p.load_torque / c.rocker_arm_radius)
        self._arm = col(lambda p, c: c.rocker_arm_radius)
        self._angle_at_rest = col(lambda p, c: p.angle_at_rest)
        self._k = col(lambda p, c: p.transformation_steepness)
        self._c_a = col(lambda p, c: p.austenite_centre_temperature)
        self._c_m = col(lambda p, c: p.martensite_centre_temperature)

    def _prepare(self, dt):
        """The constants of `step` that depend on ``dt`` (s), as `TruthPlant._prepare`."""
        d = _TRBDF2_D * dt
        self._decay = -self._g_ta * dt
        self._d = d
        self._den_b = 1.0 + d * self._b
        self._dd = d * d
        self._slip_g = 2.0 * d * self._fc
        self._slip_2 = d * self._fc
        self._dt = dt

    def _static_stress(self, xi):
        force = self._preload + self._k_ant * self.equilibrium_contraction(xi) \
            + self._load_force
        return np.maximum(0.0, force) / self._area

    def equilibrium_contraction(self, xi):
        """The static contraction (m) of each plant at phase fraction ``xi``, present loads."""
        k_wire = xi * self._k_m + (1.0 - xi) * self._k_a
        return ((k_wire * self._stroke * (1.0 - xi) - self._preload - self._load_force)
                / (k_wire + self._k_ant))

    @property
    def angle(self):
        """True rocker angles (rad), (N,)."""
        return self._angle_at_rest + self.contraction / self._arm

    @property
    def angular_velocity(self):
        """True rocker angular velocities (rad/s), (N,)."""
        return self.contraction_rate / self._arm

    def _two_nodes(self, t_w0, t_t0, power, c_w, dt):
        """`truth._two_nodes` for every plant: (wire, tube) temperatures after ``dt``."""
        a22, a21 = self._a22, self._a21
        tt_eq = self._t_inf + power / self._g_ta
        tw_eq = tt_eq + power / self._g_wt
        e_w = t_w0 - tw_eq
        e_t = t_t0 - tt_eq
        a11 = -self._g_wt / c_w
        a12 = self._g_wt / c_w
        half = 0.5 * (a11 + a22)
        disc = np.sqrt(0.25 * (a11 - a22) ** 2 + a12 * a21)
        l1 = half + disc
        l2 = half - disc
        x1 = np.exp(l1 * dt)
        x2 = np.exp(l2 * dt)
        inv = 1.0 / (l1 - l2)
        p = (x1 - x2) * inv
        q = (l1 * x2 - l2 * x1) * inv
        return (tw_eq + (p * a11 + q) * e_w + p * a12 * e_t,
                tt_eq + p * a21 * e_w + (p * a22 + q) * e_t)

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
        n = self.size
        duty = np.asarray(duty, dtype=float)
        if duty.shape != (n,):
            if duty.ndim != 0:
                raise CommandError('duty', f'shape {duty.shape}: need ({n},) or a scalar')
            duty = np.full(n, duty)
        if dt != self._dt:
            self._prepare(dt)
        kin = self.kinetics
        duty = np.where(duty > 0.0, np.minimum(duty, 1.0), 0.0)
        drive = duty * self._volt * self._volt
        xi0 = self.martensite_fraction
        t_w0 = self.temperature
        x0 = self.contraction
        v0 = self.contraction_rate
        k_m, k_a, inv_m, b = self._k_m, self._k_a, self._inv_m, self._b
        stroke, offset, k_ant = self._stroke, self._offset, self._k_ant
        r_m, r_a, c_ws, latent = self._r_m, self._r_a, self._c_ws, self._latent
        # Stress: the load the wire carries at the start of the step (as TruthPlant.step).
        k_wire = xi0 * k_m + (1.0 - xi0) * k_a
        force = self._preload + k_ant * x0 + self._load_force
        stress = np.where(force > 0.0, force / self._area, 0.0)
        shift = (stress - self._ref_stress) / self._stress_coefficient
        power = drive / (xi0 * r_m + (1.0 - xi0) * r_a)
        u0 = kin.u
        t_t0 = self.tube_temperature
        tube, bare = self._any_tube, not self._all_tube
        if tube:
            heating = power > self._g_wt * (t_w0 - t_t0)
        if bare:
            heating_bare = self._t_inf + power / self._g_ta > t_w0
            heating = np.where(self._has_tube, heating, heating_bare) if tube else heating_bare
        # Predictor: dxi/du at the start, on the branch u takes in direction `heating`.
        c_w = c_ws - latent * kin.input_slope(heating)
        if tube:
            t_w1 = self._two_nodes(t_w0, t_t0, power, c_w, dt)[0]
        if bare:
            t_w1_bare = self._bare(t_w0, power, c_w)
            t_w1 = np.where(self._has_tube, t_w1, t_w1_bare) if tube else t_w1_bare
        # Corrector: xi, P and c_w at the predicted midpoint.
        xi_mid, slope = kin.prospective(0.5 * (t_w0 + t_w1) - shift)
        power = drive / (xi_mid * r_m + (1.0 - xi_mid) * r_a)
        c_w = c_ws - latent * slope
        if tube:
            t_w, t_t = self._two_nodes(t_w0, t_t0, power, c_w, dt)
        if bare:
            t_w_bare = self._bare(t_w0, power, c_w)
            if tube:
                t_w = np.where(self._has_tube, t_w, t_w_bare)
                t_t = np.where(self._has_tube, t_t, math.nan)
            else:
                t_w, t_t = t_w_bare, t_t0
        # Phase: the hysteresis moved to u at the end.
        xi = kin.update(t_w - shift).copy()
        # Mechanics: TR-BDF2, Coulomb friction implicit in each stage (as TruthPlant.step).
        d, den_b, dd = self._d, self._den_b, self._dd
        a0 = (k_wire * stroke * (1.0 - xi0) - offset - (k_wire + k_ant) * x0) * inv_m - b * v0
        xi_g = xi0 + _TRBDF2_GAMMA * (xi - xi0)
        k_wire = xi_g * k_m + (1.0 - xi_g) * k_a
        k = (k_wire + k_ant) * inv_m
        f = (k_wire * stroke * (1.0 - xi_g) - offset) * inv_m
        den = den_b + dd * k
        v_free = (v0 + d * (a0 + f - k * (x0 + d * v0))) / den
        slip = self._slip_g / den
        v_g = np.where(v_free > slip, v_free - slip, np.where(v_free < -slip, v_free + slip, 0.0))
        x_g = x0 + d * (v0 + v_g)
        k_wire = xi * k_m + (1.0 - xi) * k_a
        k = (k_wire + k_ant) * inv_m
        f = (k_wire * stroke * (1.0 - xi) - offset) * inv_m
        rx = _TRBDF2_C1 * x_g - _TRBDF2_C0 * x0
        den = den_b + dd * k
        v_free = (_TRBDF2_C1 * v_g - _TRBDF2_C0 * v0 + d * (f - k * rx)) / den
        slip = self._slip_2 / den
        v = np.where(v_free > slip, v_free - slip, np.where(v_free < -slip, v_free + slip, 0.0))
        self.contraction = rx + d * v
        self.contraction_rate = v
        self.temperature = t_w
        self.tube_temperature = t_t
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
