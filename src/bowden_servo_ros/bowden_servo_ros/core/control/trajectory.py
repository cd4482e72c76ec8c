"""Joint trajectories for the controller: validation, interpolation and the follower.

Free of ROS: times are float seconds on the controller's clock, angles rad, rates rad/s,
accelerations rad/s^2. The node converts a ``trajectory_msgs/JointTrajectory`` into
`TrajectoryPoint` s and a start time (the header stamp; a zero stamp means "now", passed here as
``start_time_s=None``)::

    limits = {'j1': (-0.78, 0.78), 'j2': (-0.78, 0.78)}        # rad, per joint served
    traj = Trajectory(['j1', 'j2'],
                      [TrajectoryPoint(1.0, (0.1, 0.2)),
                       TrajectoryPoint(2.0, (0.3, 0.0), velocities=(0.0, 0.0))],
                      start_time_s=None, limits=limits)         # raises TrajectoryError
    follower = TrajectoryFollower()                               # one per controller
    follower.submit(traj, now_s, references={'j1': 0.0, 'j2': 0.05})   # may raise too
    follower.sample(t_s)     # {'j1': (position_rad, velocity_rad_s), ...}
    follower.end('j1')       # a set-point took over j1

Validation (`Trajectory`): every refusal is a `TrajectoryError` (a `CommandError`) whose
``point`` and ``joint`` say where, with a reason naming them: no joint names, an empty or
duplicated name, a name not in ``limits`` (unless ``ignore_unknown_joints``: its column is
dropped), no points, positions (velocities, accelerations: when not empty) whose length is not
the number of names, accelerations without velocities, a non-finite value, a negative
time_from_start or one not strictly after the previous point's (the first may be 0), a position
outside the joint's ``[min, max]``, and a spline between two points (or from the start state to
the first point, checked on `TrajectoryFollower.submit`) that leaves ``[min, max]`` (cubic and
quintic segments can overshoot; checked on 16 samples per segment).

Interpolation, per segment between two points, as ros2_control's joint_trajectory_controller
does it with its ``splines`` method: linear when either point has positions only (the velocity
is the segment's slope), cubic Hermite when both have velocities, quintic when both also have
accelerations. When the first point's time is after the trajectory's beginning, a first segment
runs from the state at the beginning to it, of the degree the first point's fields allow (the
state has position, velocity and acceleration). After the last point: its position, velocity 0.
Sampling exactly at a point gives that point (segments are closed on the left).

The follower and the replacement rule (`TrajectoryFollower`). A trajectory begins at its start
time, or now (``now_s`` of `submit`) when that is earlier or None. Points before its beginning
are dropped (a stamp in the past: the first point still ahead is reached from the state now) and
a trajectory whose points are all in the past is refused, as the JTC's trajectory replacement
does it. Per joint, the follower keeps a plan: the trajectory that began last owns the joint. A
new trajectory takes over the joints it names from its beginning,
discarding for them every trajectory that would begin at or after it; the old one runs until
then, and the new one starts from the old one's state (position, velocity, acceleration) at that
instant, so the reference is continuous. A joint not under any trajectory starts from
``references[joint]`` (its present set-point reference, velocity 0). Joints the new trajectory
does not name keep following whatever they followed. A joint whose trajectory has ended holds the
last position (and stays in `sample`'s answer) until `end`. `end(joint)` (a set-point takes over,
a fault) drops the joint from its trajectory and every pending one: the latest command wins.
`sample` expects non-decreasing times (it forgets trajectories that have been replaced). The
follower is not thread-safe: call it from one thread (or under the caller's lock).

Cost (`bench_trajectory.py`): one numpy product per trajectory in use (all its joints at once),
then one dict entry per joint: 5-6 us a sample for 1-4 joints, 9 us for 12, 12 us for 16 (best
of 7 repeats on a quiet machine; 0.2 % of a core for 12 joints at 200 Hz). Validating 12 joints
x 100 quintic points takes 2.4-3 ms, submitting it 0.2 ms.

`TrajectoryMove` runs one joint of a trajectory through `closed_loop.simulate` (tests and
benchmarks).
"""

from dataclasses import dataclass
import bisect
import math

import numpy as np

from bowden_servo_ros.core.errors import TrajectoryError

LINEAR, CUBIC, QUINTIC = 1, 3, 5
LIMIT_CHECK_SAMPLES = 16   # samples per segment on which a spline is checked against the limits
LIMIT_TOLERANCE_RAD = 1e-9


@dataclass(frozen=True)
class TrajectoryPoint:
    """One waypoint: ``time_from_start_s`` s after the trajectory's start, per joint (in the
    trajectory's name order) ``positions`` rad and, optionally (empty: not given),
    ``velocities`` rad/s and ``accelerations`` rad/s^2."""

    time_from_start_s: float
    positions: tuple
    velocities: tuple = ()
    accelerations: tuple = ()


def segment_coefficients(duration_s, degree, p0, v0, a0, p1, v1, a1):
    """Polynomial coefficients ``c[0..5]`` (arrays over joints) of one segment in the time
    ``tau`` since its start: ``p(tau) = sum c[k] tau^k``, from the end states (arrays, rad,
    rad/s, rad/s^2) over ``duration_s`` s (a number, or an array broadcasting with them: many
    segments at once); ``degree`` LINEAR, CUBIC or QUINTIC."""
    T = duration_s
    h = p1 - p0
    c = np.zeros((6,) + np.shape(p0))
    c[0] = p0
    if degree == LINEAR:
        c[1] = h / T
    elif degree == CUBIC:
        c[1] = v0
        c[2] = (3.0 * h - (2.0 * v0 + v1) * T) / T ** 2
        c[3] = (-2.0 * h + (v0 + v1) * T) / T ** 3
    else:
        c[1] = v0
        c[2] = 0.5 * a0
        c[3] = (20.0 * h - (8.0 * v1 + 12.0 * v0) * T - (3.0 * a0 - a1) * T ** 2) / (2.0 * T ** 3)
        c[4] = (-30.0 * h + (14.0 * v1 + 16.0 * v0) * T + (3.0 * a0 - 2.0 * a1) * T ** 2) \
            / (2.0 * T ** 4)
        c[5] = (12.0 * h - 6.0 * (v1 + v0) * T + (a1 - a0) * T ** 2) / (2.0 * T ** 5)
    return c


def evaluate(c, tau):
    """Position, velocity and acceleration (lists over joints) of coefficients ``c`` (6 x
    joints) at ``tau`` s: one product with the power basis (small arrays: numpy's overhead
    per operation, not the arithmetic, is the cost)."""
    t2 = tau * tau
    t3 = t2 * tau
    basis = ((1.0, tau, t2, t3, t3 * tau, t3 * t2),
             (0.0, 1.0, 2.0 * tau, 3.0 * t2, 4.0 * t3, 5.0 * t3 * tau),
             (0.0, 0.0, 2.0, 6.0 * tau, 12.0 * t2, 20.0 * t3))
    return np.dot(basis, c).tolist()


def _positions(c, taus):
    """Positions of segments ``c`` (segments x 6 x joints) at ``taus`` (segments x samples):
    an array segments x samples x joints."""
    powers = taus[:, :, None] ** np.arange(6)            # segments x samples x 6
    return np.einsum('msk,mkj->msj', powers, c)


def _check_spline(c, durations, names, low, high, where, first_point):
    """Refuse segments ``c`` (segments x 6 x joints, ``durations`` s each) whose samples leave
    the limits (arrays over joints); ``where(k)`` names segment ``k`` (its end point
    ``first_point + k``)."""
    curved = np.flatnonzero(np.any(c[:, 2:] != 0.0, axis=(1, 2)))
    if not curved.size:
        return   # linear: its ends are the checked points
    frac = np.linspace(0.0, 1.0, LIMIT_CHECK_SAMPLES + 1)[1:-1]
    taus = np.asarray(durations, dtype=float)[curved, None] * frac
    p = _positions(c[curved], taus)
    bad = (p < low - LIMIT_TOLERANCE_RAD) | (p > high + LIMIT_TOLERANCE_RAD)
    if bad.any():
        m, i, j = (int(x) for x in np.argwhere(bad)[0])
        k = int(curved[m])
        raise TrajectoryError(
            f'the spline {where(k)} leaves the limits of joint {names[j]!r}: '
            f'{p[m, i, j]:.4f} rad at {taus[m, i]:.3f} s into it, outside '
            f'[{low[j]:.4f}, {high[j]:.4f}]', point=first_point + k, joint=names[j])


_SINGULAR = {'positions': 'position', 'velocities': 'velocity', 'accelerations': 'acceleration'}


def _finite_row(values, what, index, names):
    try:
        row = np.asarray(values, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise TrajectoryError(f'point {index}: {what} are not numbers', point=index) from None
    if row.size != len(names):
        raise TrajectoryError(f'point {index}: {row.size} {what} for {len(names)} joint names',
                              point=index)
    bad = np.flatnonzero(~np.isfinite(row))
    if bad.size:
        j = int(bad[0])
        raise TrajectoryError(f'point {index}: {_SINGULAR[what]} of joint {names[j]!r} is {row[j]}',
                              point=index, joint=names[j])
    return row


class Trajectory:
    """A validated trajectory (see the module doc for what is refused).

    ``joint_names`` (sequence of str), ``points`` (sequence of `TrajectoryPoint`),
    ``start_time_s`` (float s on the controller's clock, or None: when submitted), ``limits``
    (mapping joint -> (min_rad, max_rad); None: no limit check and any name accepted).

    Attributes: ``joint_names`` (tuple, unknown joints dropped), ``start_time_s``,
    ``times_s`` (time_from_start per point, array), ``positions`` / ``velocities`` /
    ``accelerations`` (arrays points x joints; zeros where not given), ``has_velocities`` /
    ``has_accelerations`` (bool per point), ``duration_s`` (last time_from_start),
    ``low`` / ``high`` (limits per joint, arrays; +-inf without limits).
    """

    __slots__ = ('joint_names', 'start_time_s', 'times_s', 'positions', 'velocities',
                 'accelerations', 'has_velocities', 'has_accelerations', 'low', 'high',
                 'degrees', 'coefficients', 'duration_s')

    def __init__(self, joint_names, points, start_time_s=None, limits=None, *,
                 ignore_unknown_joints=False):
        names = list(joint_names) if joint_names is not None else []
        if not names:
            raise TrajectoryError('no joint names')
        seen = set()
        for name in names:
            if not isinstance(name, str) or not name:
                raise TrajectoryError(f'joint name {name!r} is not a non-empty string',
                                      joint=name)
            if name in seen:
                raise TrajectoryError(f'joint {name!r} is named twice', joint=name)
            seen.add(name)
        keep = list(range(len(names)))
        if limits is not None:
            unknown = [n for n in names if n not in limits]
            if unknown and not ignore_unknown_joints:
                raise TrajectoryError(f'joint {unknown[0]!r} is not one of this controller\'s '
                                      f'({", ".join(sorted(limits))})', joint=unknown[0])
            keep = [i for i, n in enumerate(names) if n in limits]
            if not keep:
                raise TrajectoryError('names none of this controller\'s joints '
                                      f'({", ".join(sorted(limits))})')
        if start_time_s is not None and not (
                isinstance(start_time_s, (int, float)) and math.isfinite(start_time_s)):
            raise TrajectoryError(f'start time {start_time_s!r} is not a finite number')
        points = list(points) if points is not None else []
        if not points:
            raise TrajectoryError('no points')
        n_points, n_all = len(points), len(names)
        times = np.empty(n_points)
        pos = np.zeros((n_points, n_all))
        vel = np.zeros((n_points, n_all))
        acc = np.zeros((n_points, n_all))
        has_v = np.zeros(n_points, dtype=bool)
        has_a = np.zeros(n_points, dtype=bool)
        for i, pt in enumerate(points):
            t = pt.time_from_start_s
            if not (isinstance(t, (int, float)) and math.isfinite(t)):
                raise TrajectoryError(f'point {i}: time_from_start {t!r} is not finite', point=i)
            if t < 0.0:
                raise TrajectoryError(f'point {i}: time_from_start {t} s is negative', point=i)
            if i and not t > times[i - 1]:
                raise TrajectoryError(f'point {i}: time_from_start {t} s is not after point '
                                      f'{i - 1}\'s {times[i - 1]} s', point=i)
            times[i] = t
            pos[i] = _finite_row(pt.positions, 'positions', i, names)
            if len(pt.velocities):
                vel[i] = _finite_row(pt.velocities, 'velocities', i, names)
                has_v[i] = True
            if len(pt.accelerations):
                if not has_v[i]:
                    raise TrajectoryError(f'point {i}: accelerations without velocities',
                                          point=i)
                acc[i] = _finite_row(pt.accelerations, 'accelerations', i, names)
                has_a[i] = True
        names = [names[i] for i in keep]
        pos, vel, acc = pos[:, keep], vel[:, keep], acc[:, keep]
        if limits is None:
            low = np.full(len(names), -np.inf)
            high = np.full(len(names), np.inf)
        else:
            low = np.array([float(limits[n][0]) for n in names])
            high = np.array([float(limits[n][1]) for n in names])
            for i in range(n_points):
                bad = np.flatnonzero((pos[i] < low) | (pos[i] > high))
                if bad.size:
                    j = int(bad[0])
                    raise TrajectoryError(
                        f'point {i}: position {pos[i, j]:.4f} rad of joint {names[j]!r} is '
                        f'outside its limits [{low[j]:.4f}, {high[j]:.4f}]',
                        point=i, joint=names[j])
        self.joint_names = tuple(names)
        self.start_time_s = None if start_time_s is None else float(start_time_s)
        self.times_s, self.positions, self.velocities, self.accelerations = times, pos, vel, acc
        self.has_velocities, self.has_accelerations = has_v, has_a
        self.low, self.high = low, high
        self.duration_s = float(times[-1])
        self.degrees = [self.degree(i, i + 1) for i in range(n_points - 1)]
        coefficients = np.zeros((max(n_points - 1, 1), 6, len(names)))
        durations = np.diff(times)[:, None]
        for degree in (LINEAR, CUBIC, QUINTIC):
            k = np.flatnonzero(np.asarray(self.degrees, dtype=int) == degree)
            if k.size:   # all the segments of one degree at once
                coefficients[k] = np.moveaxis(segment_coefficients(
                    durations[k], degree, pos[k], vel[k], acc[k],
                    pos[k + 1], vel[k + 1], acc[k + 1]), 0, 1)
        _check_spline(coefficients[:n_points - 1], durations[:, 0], names, low, high,
                      lambda k: f'between points {k} and {k + 1}', 1)
        self.coefficients = coefficients

    def degree(self, a, b):
        """The spline degree between points ``a`` and ``b`` (``a = -1``: the start state,
        which has every field)."""
        both_v = (a < 0 or self.has_velocities[a]) and self.has_velocities[b]
        both_a = (a < 0 or self.has_accelerations[a]) and self.has_accelerations[b]
        return QUINTIC if both_v and both_a else CUBIC if both_v else LINEAR


class _Run:
    """One submitted trajectory on the follower's clock: the trajectory, its beginning (s), the
    segment from the start state (or None) and the joints still following it."""

    __slots__ = ('trajectory', 'begin_s', 'k0', 'knots_s', 'first', 'column', 'owned',
                 'final', '_cache_t', '_cache')

    def __init__(self, trajectory, begin_s, start_pos, start_vel, start_acc):
        tr = self.trajectory = trajectory
        self.begin_s = begin_s
        t0 = begin_s if tr.start_time_s is None else tr.start_time_s
        knots = [t0 + t for t in tr.times_s.tolist()]
        k0 = self.k0 = bisect.bisect_left(knots, begin_s)   # points before the beginning: out
        self.knots_s = knots[k0:]
        self.first = None
        duration = self.knots_s[0] - begin_s
        if duration > 0.0:
            self.first = segment_coefficients(
                duration, tr.degree(-1, k0), start_pos, start_vel, start_acc,
                tr.positions[k0], tr.velocities[k0], tr.accelerations[k0])
            _check_spline(self.first[None], [duration], tr.joint_names, tr.low, tr.high,
                          lambda _: f'from the start state to point {k0}', k0)
        self.column = {name: j for j, name in enumerate(trajectory.joint_names)}
        self.owned = set(trajectory.joint_names)
        zeros = [0.0] * len(trajectory.joint_names)
        self.final = (trajectory.positions[-1].tolist(), zeros, zeros)
        self._cache_t = None
        self._cache = None

    def state(self, t):
        """Position, velocity, acceleration lists over the trajectory's joints at ``t`` s."""
        if t == self._cache_t:
            return self._cache
        knots = self.knots_s
        if t >= knots[-1]:
            out = self.final
        elif t < knots[0]:
            tr, k0 = self.trajectory, self.k0
            out = evaluate(self.first, max(t - self.begin_s, 0.0)) if self.first is not None \
                else (tr.positions[k0].tolist(), tr.velocities[k0].tolist(),
                      tr.accelerations[k0].tolist())
        else:
            k = bisect.bisect_right(knots, t) - 1
            out = evaluate(self.trajectory.coefficients[k + self.k0], t - knots[k])
        self._cache_t, self._cache = t, out
        return out


class TrajectoryFollower:
    """The trajectories a controller follows, per joint (see the module doc for the rules)."""

    def __init__(self):
        self._plan = {}   # joint -> [_Run], by beginning; the first is in use (or pending)

    def submit(self, trajectory, now_s, references):
        """Take ``trajectory`` (a `Trajectory`) at ``now_s`` s; ``references`` maps each joint
        not under a trajectory to its present reference (rad). Returns the beginning (s).
        Raises `TrajectoryError` (and changes nothing) when it ends before ``now_s``, when its
        first segment leaves the limits, or when a joint it names has no reference."""
        now_s = float(now_s)
        start = trajectory.start_time_s
        if start is not None and start + trajectory.duration_s < now_s:
            raise TrajectoryError(
                f'ends in the past: start {start:.3f} s + {trajectory.duration_s:.3f} s is '
                f'before now ({now_s:.3f} s)', point=len(trajectory.times_s) - 1)
        begin = now_s if start is None else max(start, now_s)
        n = len(trajectory.joint_names)
        pos, vel, acc = np.zeros(n), np.zeros(n), np.zeros(n)
        for j, name in enumerate(trajectory.joint_names):
            before = [r for r in self._plan.get(name, ()) if r.begin_s < begin]
            if before:
                run = before[-1]
                col = run.column[name]
                p, v, a = run.state(begin)
                pos[j], vel[j], acc[j] = p[col], v[col], a[col]
            else:
                try:
                    pos[j] = float(references[name])
                except (KeyError, TypeError, ValueError):
                    raise TrajectoryError(f'no present reference for joint {name!r}',
                                          joint=name) from None
                if not math.isfinite(pos[j]):
                    raise TrajectoryError(f'the present reference of joint {name!r} is '
                                          f'{pos[j]}', joint=name)
        run = _Run(trajectory, begin, pos, vel, acc)   # may refuse: nothing changed yet
        for name in trajectory.joint_names:
            runs = self._plan.setdefault(name, [])
            while runs and runs[-1].begin_s >= begin:
                runs.pop().owned.discard(name)
            runs.append(run)
        return begin

    def end(self, joint):
        """Drop ``joint`` from its trajectory and every pending one; True if it had any."""
        runs = self._plan.pop(joint, None)
        for run in runs or ():
            run.owned.discard(joint)
        return bool(runs)

    def clear(self):
        """End every joint."""
        for joint in list(self._plan):
            self.end(joint)

    def joints(self):
        """The joints with a trajectory in use or pending (a set)."""
        return set(self._plan)

    def __len__(self):
        """How many joints have a trajectory in use or pending (``if follower:`` is cheap)."""
        return len(self._plan)

    def end_time(self, joint):
        """When the last trajectory planned for ``joint`` reaches its last point (s), or None."""
        runs = self._plan.get(joint)
        return runs[-1].knots_s[-1] if runs else None

    def sample(self, t_s):
        """``{joint: (position_rad, velocity_rad_s)}`` at ``t_s`` for the joints under a
        trajectory that has begun (a finished one holds its last position, velocity 0)."""
        out = {}
        for name, runs in self._plan.items():
            while len(runs) > 1 and runs[1].begin_s <= t_s:
                runs.pop(0).owned.discard(name)
            run = runs[0]
            if run.begin_s > t_s:
                continue   # pending: the joint keeps its set-point until then
            p, v, _ = run.state(t_s)
            col = run.column[name]
            out[name] = (p[col], v[col])
        return out


class TrajectoryMove:
    """One joint of a trajectory as a reference move for `closed_loop.simulate` (its `Move`
    duck interface): ``start_rad`` for ``lead_in_s`` s, then the trajectory, submitted at the
    end of the lead-in from that reference, then ``tail_s`` s of its hold. ``rate(t)`` is the
    trajectory's desired velocity (rad/s, 0 outside it)."""

    is_sine = True   # no step segments: simulate scores nothing per segment

    def __init__(self, trajectory, joint, start_rad, lead_in_s=10.0, tail_s=5.0, name=None):
        self.name = name or f'trajectory {joint}'
        self.joint = joint
        self.start = float(start_rad)
        self.lead_in = float(lead_in_s)
        self.follower = TrajectoryFollower()
        self.begin_s = self.follower.submit(trajectory, self.lead_in, {joint: self.start})
        self.end_s = self.follower.end_time(joint)
        self.duration = self.end_s + float(tail_s)

    def state(self, t):
        """(position rad, velocity rad/s) at ``t`` s; non-decreasing ``t`` (the follower's)."""
        return self.follower.sample(t).get(self.joint, (self.start, 0.0))

    def reference(self, t):
        return self.state(t)[0]

    def rate(self, t):
        return self.state(t)[1]
