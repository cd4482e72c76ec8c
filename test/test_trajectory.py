"""Trajectories (core/control/trajectory.py): interpolation, refusals, the replacement rule,
and one closed-loop check on the truth plant."""

import math

import numpy as np
import pytest

from bowden_servo_ros.core.control.closed_loop import simulate
from bowden_servo_ros.core.control.laws import ControllerConfig, make_controller
from bowden_servo_ros.core.control.trajectory import (
    CUBIC, LINEAR, QUINTIC, Trajectory, TrajectoryFollower, TrajectoryMove, TrajectoryPoint)
from bowden_servo_ros.core.errors import CommandError, TrajectoryError
from bowden_servo_ros.core.model.bangbang import BangBangRunner, plan_move
from bowden_servo_ros.core.model.truth import TruthParameters, TruthPlant, design_parameters

LIMITS = {'a': (-0.8, 0.8), 'b': (-0.8, 0.8), 'c': (-0.8, 0.8)}
P = TrajectoryPoint


def points(kind):
    """Three points for joints a, b with positions only, velocities, or accelerations too."""
    pos = [(0.1, -0.2), (0.4, 0.1), (0.2, 0.3)]
    vel = [(0.2, 0.0), (-0.1, 0.3), (0.0, 0.0)]
    acc = [(0.0, 0.5), (0.3, -0.2), (0.0, 0.0)]
    out = []
    for k, t in enumerate((1.0, 2.5, 4.0)):
        out.append(P(t, pos[k], vel[k] if kind != 'linear' else (),
                     acc[k] if kind == 'quintic' else ()))
    return out


def follow(traj, now=0.0, references=None):
    f = TrajectoryFollower()
    f.submit(traj, now, references or {n: 0.0 for n in traj.joint_names})
    return f


def state(f, t, joint):
    return f.sample(t)[joint]


@pytest.mark.parametrize('kind,degree', [('linear', LINEAR), ('cubic', CUBIC),
                                         ('quintic', QUINTIC)])
def test_degree_follows_the_fields_given(kind, degree):
    traj = Trajectory(['a', 'b'], points(kind), 5.0, LIMITS)
    assert traj.degrees == [degree, degree]
    assert traj.degree(-1, 0) == degree


@pytest.mark.parametrize('kind', ['linear', 'cubic', 'quintic'])
def test_exact_at_points_continuous_and_velocity_is_the_derivative(kind):
    pts = points(kind)
    start = 5.0
    f = follow(Trajectory(['a', 'b'], pts, start, LIMITS), now=start,
               references={'a': 0.0, 'b': 0.0})
    for pt in pts:
        t = start + pt.time_from_start_s
        for j, name in enumerate('ab'):
            pos, vel = state(f, t, name)
            assert pos == pytest.approx(pt.positions[j], abs=1e-12)
            if kind != 'linear' and pt is not pts[-1]:
                assert vel == pytest.approx(pt.velocities[j], abs=1e-12)
    # continuity across the points and the derivative, on a fine grid
    h = 1e-6
    ts = np.linspace(start + 1e-3, start + 4.0 - 1e-3, 397)
    for t in ts:
        for name in 'ab':
            before, mid, after = (state(f, t - h, name), state(f, t, name),
                                  state(f, t + h, name))
            assert abs(after[0] - before[0]) < 1e-4         # no jump in position
            if kind != 'linear':
                assert abs(after[1] - before[1]) < 1e-3     # nor in velocity
                assert (after[0] - before[0]) / (2 * h) == pytest.approx(mid[1], abs=1e-5)
    # a linear segment's velocity is its slope
    if kind == 'linear':
        assert state(f, start + 1.7, 'a')[1] == pytest.approx((0.4 - 0.1) / 1.5)
        assert state(f, start + 1.7, 'a')[0] == pytest.approx(0.1 + 0.7 * 0.3 / 1.5)


def test_quintic_meets_the_accelerations_at_points():
    pts = points('quintic')
    f = follow(Trajectory(['a', 'b'], pts, 0.0, LIMITS))
    h = 1e-5
    for pt in pts[:-1]:
        t = pt.time_from_start_s
        for j, name in enumerate('ab'):
            acc = (state(f, t + 2 * h, name)[1] - state(f, t, name)[1]) / (2 * h)
            assert acc == pytest.approx(pt.accelerations[j], abs=1e-3)


def test_from_the_reference_to_the_first_point_then_hold():
    f = follow(Trajectory(['a'], [P(2.0, (0.4,)), P(3.0, (0.2,))], None, LIMITS), now=10.0,
               references={'a': -0.2})
    assert f.sample(9.9) == {}                           # not yet begun
    assert state(f, 10.0, 'a') == pytest.approx((-0.2, 0.3))
    assert state(f, 11.0, 'a') == pytest.approx((0.1, 0.3))
    assert state(f, 12.0, 'a') == pytest.approx((0.4, -0.2))
    assert state(f, 13.0, 'a') == (0.2, 0.0)             # the end: last position, at rest
    assert state(f, 20.0, 'a') == (0.2, 0.0)
    assert f.end_time('a') == 13.0


def test_cubic_start_segment_starts_at_rest_from_the_reference():
    f = follow(Trajectory(['a'], [P(1.0, (0.4,), (0.0,))], 0.0, LIMITS),
               references={'a': 0.0})
    assert state(f, 0.0, 'a') == pytest.approx((0.0, 0.0))
    assert state(f, 0.5, 'a') == pytest.approx((0.2, 0.6))   # the Hermite midpoint
    assert state(f, 1.0, 'a') == pytest.approx((0.4, 0.0))


def test_first_point_at_zero_has_no_start_segment():
    f = follow(Trajectory(['a'], [P(0.0, (0.3,)), P(1.0, (0.5,))], None, LIMITS),
               references={'a': -0.5})
    assert state(f, 0.0, 'a') == pytest.approx((0.3, 0.2))


def good(**changes):
    args = dict(joint_names=['a', 'b'], points=[P(0.0, (0.0, 0.0)), P(1.0, (0.1, 0.2))],
                start_time_s=None, limits=LIMITS)
    args.update(changes)
    return args


REFUSALS = [
    ('no names', good(joint_names=[]), 'no joint names', None, None),
    ('empty name', good(joint_names=['a', '']), "joint name ''", None, ''),
    ('duplicate', good(joint_names=['a', 'a']), "joint 'a' is named twice", None, 'a'),
    ('unknown joint', good(joint_names=['a', 'x']), "joint 'x' is not one of", None, 'x'),
    ('no points', good(points=[]), 'no points', None, None),
    ('short positions', good(points=[P(0.0, (0.0, 0.0)), P(1.0, (0.1,))]),
     'point 1: 1 positions for 2 joint names', 1, None),
    ('long velocities', good(points=[P(0.0, (0.0, 0.0), (0.0, 0.0, 0.0))]),
     'point 0: 3 velocities for 2', 0, None),
    ('short accelerations', good(points=[P(0.0, (0.0, 0.0), (0.0, 0.0), (1.0,))]),
     'point 0: 1 accelerations for 2', 0, None),
    ('accelerations alone', good(points=[P(0.0, (0.0, 0.0), (), (0.0, 0.0))]),
     'point 0: accelerations without velocities', 0, None),
    ('nan position', good(points=[P(0.0, (0.0, 0.0)), P(1.0, (0.1, math.nan))]),
     "point 1: position of joint 'b' is nan", 1, 'b'),
    ('inf velocity', good(points=[P(0.0, (0.0, 0.0), (math.inf, 0.0))]),
     "point 0: velocity of joint 'a' is inf", 0, 'a'),
    ('nan acceleration', good(points=[P(0.0, (0.0, 0.0), (0.0, 0.0), (0.0, math.nan))]),
     "point 0: acceleration of joint 'b' is nan", 0, 'b'),
    ('nan time', good(points=[P(math.nan, (0.0, 0.0))]), 'point 0: time_from_start nan',
     0, None),
    ('negative time', good(points=[P(-1.0, (0.0, 0.0))]), 'point 0: time_from_start -1.0 s is'
     ' negative', 0, None),
    ('same time', good(points=[P(1.0, (0.0, 0.0)), P(1.0, (0.1, 0.1))]),
     "point 1: time_from_start 1.0 s is not after point 0's", 1, None),
    ('time backwards', good(points=[P(1.0, (0.0, 0.0)), P(2.0, (0.1, 0.1)), P(1.5, (0, 0))]),
     "point 2: time_from_start 1.5 s is not after point 1's", 2, None),
    ('beyond max', good(points=[P(0.0, (0.0, 0.0)), P(1.0, (0.1, 0.9))]),
     "point 1: position 0.9000 rad of joint 'b' is outside its limits [-0.8000, 0.8000]",
     1, 'b'),
    ('below min', good(points=[P(0.0, (-0.81, 0.0))]), "point 0: position -0.8100 rad of "
     "joint 'a'", 0, 'a'),
    ('spline overshoot', good(points=[P(0.0, (0.7, 0.0), (2.0, 0.0)), P(1.0, (0.7, 0.0),
                                                                         (0.0, 0.0))]),
     "the spline between points 0 and 1 leaves the limits of joint 'a'", 1, 'a'),
    ('start time', good(start_time_s=math.inf), 'start time inf is not a finite number',
     None, None),
]


@pytest.mark.parametrize('case,args,reason,point,joint', REFUSALS, ids=[r[0] for r in REFUSALS])
def test_refusals_name_the_point_and_joint(case, args, reason, point, joint):
    with pytest.raises(TrajectoryError) as info:
        Trajectory(**args)
    assert isinstance(info.value, CommandError)
    assert reason in str(info.value)
    assert info.value.point == point
    assert info.value.joint == joint


def test_without_limits_any_name_and_position_is_taken():
    traj = Trajectory(['x'], [P(1.0, (5.0,), (1.0,))], None, None)
    assert traj.joint_names == ('x',) and traj.low[0] == -math.inf
    assert state(follow(traj, references={'x': 4.0}), 1.0, 'x') == pytest.approx((5.0, 0.0))


def test_unknown_joints_can_be_ignored():
    traj = Trajectory(['x', 'b'], [P(1.0, (5.0, 0.2))], None, LIMITS, ignore_unknown_joints=True)
    assert traj.joint_names == ('b',)
    assert traj.positions.tolist() == [[0.2]]
    with pytest.raises(TrajectoryError, match="names none of this controller's joints"):
        Trajectory(['x'], [P(1.0, (0.0,))], None, LIMITS, ignore_unknown_joints=True)


def test_submit_refusals_change_nothing():
    f = follow(Trajectory(['a'], [P(1.0, (0.2,))], 0.0, LIMITS))
    before = f.sample(0.5)
    with pytest.raises(TrajectoryError, match=r'ends in the past: start 1\.000 s \+ 1\.000 s'):
        f.submit(Trajectory(['a'], [P(1.0, (0.3,))], 1.0, LIMITS), 2.5, {'a': 0.0})
    with pytest.raises(TrajectoryError, match="no present reference for joint 'b'"):
        f.submit(Trajectory(['b'], [P(1.0, (0.3,))], None, LIMITS), 0.5, {})
    assert f.sample(0.5) == before and f.joints() == {'a'}


def test_start_state_overshoot_is_refused_on_submit():
    # at 0.05 s the old one is at about 0.69 rad, moving up at 1.7 rad/s: a cubic to 0.78 rad
    # at rest in 0.5 s overshoots to about 0.84 rad
    f = TrajectoryFollower()
    f.submit(Trajectory(['a'], [P(0.0, (0.6,), (2.0,)), P(0.1, (0.78,), (2.0,))], 0.0, LIMITS),
             0.0, {'a': 0.0})
    assert 0.68 < state(f, 0.05, 'a')[0] < 0.70
    with pytest.raises(TrajectoryError, match="from the start state to point 0 leaves the "
                                              "limits of joint 'a'") as info:
        f.submit(Trajectory(['a'], [P(0.5, (0.78,), (0.0,))], 0.05, LIMITS), 0.05, {})
    assert info.value.point == 0


def test_a_new_trajectory_replaces_the_old_from_its_start_and_starts_from_its_state():
    old = Trajectory(['a', 'b'], [P(4.0, (0.4, -0.4))], 0.0, LIMITS)
    f = follow(old, references={'a': 0.0, 'b': 0.0})
    new = Trajectory(['a'], [P(1.0, (-0.3,))], 2.0, LIMITS)
    assert f.submit(new, 1.0, {}) == 2.0
    assert state(f, 1.5, 'a') == pytest.approx((0.15, 0.1))   # the old one runs until 2 s
    assert state(f, 2.0, 'a') == pytest.approx((0.2, -0.5))   # from where the old one was
    assert state(f, 2.5, 'a') == pytest.approx((-0.05, -0.5))
    assert state(f, 3.0, 'a') == (-0.3, 0.0)
    for t in (2.0, 3.0, 4.0, 5.0):                           # b keeps following the old one
        assert state(f, t, 'b') == pytest.approx((-0.1 * t, -0.1) if t < 4.0 else (-0.4, 0.0))


def test_velocity_and_acceleration_carry_over_on_replacement():
    old = Trajectory(['a'], [P(0.0, (0.0,), (0.2,), (0.0,)), P(2.0, (0.4,), (0.2,), (0.0,))],
                     0.0, LIMITS)
    f = follow(old)
    f.submit(Trajectory(['a'], [P(1.0, (0.5,), (0.0,), (0.0,))], 1.0, LIMITS), 0.5, {})
    h = 1e-6
    before, after = state(f, 1.0 - h, 'a'), state(f, 1.0 + h, 'a')
    assert after[0] == pytest.approx(before[0], abs=1e-5)
    assert after[1] == pytest.approx(before[1], abs=1e-4)


def test_a_trajectory_beginning_earlier_discards_later_pending_ones():
    f = TrajectoryFollower()
    f.submit(Trajectory(['a'], [P(1.0, (0.5,))], 5.0, LIMITS), 0.0, {'a': 0.0})
    f.submit(Trajectory(['a'], [P(1.0, (-0.5,))], 2.0, LIMITS), 0.0, {'a': 0.1})
    assert f.sample(1.0) == {}
    assert state(f, 2.0, 'a') == pytest.approx((0.1, -0.6))
    assert state(f, 6.0, 'a') == (-0.5, 0.0)                  # the 5 s one is gone
    f.submit(Trajectory(['a'], [P(1.0, (0.3,))], 7.0, LIMITS), 6.5, {})
    assert state(f, 7.0, 'a') == pytest.approx((-0.5, 0.8))   # from the held last point


def test_a_stamp_in_the_past_drops_the_points_before_now():
    traj = Trajectory(['a'], [P(0.0, (0.0,)), P(2.0, (0.4,)), P(3.0, (0.2,))], 9.0, LIMITS)
    f = follow(traj, now=10.0, references={'a': -0.1})
    assert f.sample(9.5) == {}
    assert state(f, 10.0, 'a') == pytest.approx((-0.1, 0.5))   # from the reference now
    assert state(f, 11.0, 'a') == pytest.approx((0.4, -0.2))
    f = follow(traj, now=11.0, references={'a': -0.1})          # a point now: no first segment
    assert state(f, 11.0, 'a') == pytest.approx((0.4, -0.2))


def test_end_hands_one_joint_to_its_set_point():
    f = follow(Trajectory(['a', 'b'], [P(2.0, (0.4, 0.4))], 0.0, LIMITS))
    f.submit(Trajectory(['a'], [P(1.0, (0.0,))], 5.0, LIMITS), 0.0, {})
    assert f.end('a') is True and f.end('a') is False
    assert set(f.sample(1.0)) == {'b'} and set(f.sample(6.0)) == {'b'}   # pending one too
    f.submit(Trajectory(['a'], [P(1.0, (0.2,))], None, LIMITS), 7.0, {'a': -0.1})
    assert state(f, 7.0, 'a') == pytest.approx((-0.1, 0.3))   # from the set-point's reference
    assert len(f) == 2 and f
    f.clear()
    assert f.sample(8.0) == {} and f.joints() == set() and not f


# -- closed loop -----------------------------------------------------------------------------

def dead_time_after_rise(truth, low, high, dt=1e-3):
    """Seconds the truth plant's angle stays within 1 % of a bang-bang move from ``high`` down
    to ``low`` after rising to ``high``: the hysteresis gap it crosses before it turns."""
    plant = TruthPlant(truth)
    for target, seconds in ((low, 5.0), (high, 5.0)):
        runner = BangBangRunner(plan_move(plant, target, 1.0, dt))
        for _ in range(int(seconds / dt)):
            plant.step(runner.duty(plant), dt)
    start = plant.angle
    for n in range(1, int(5.0 / dt)):
        plant.step(0.0, dt)
        if start - plant.angle > 0.01 * (start - low):
            return n * dt
    return math.inf


@pytest.mark.parametrize('seed', [1, 2, 3])
def test_a_feasible_trajectory_is_tracked_in_closed_loop(seed):
    """The node's default design (SMC, 0.1 s heating-lag budget) on the truth plant follows
    0 -> +15 deg (3 s) -> -10 deg (5 s), at rest at both, peak 9.4 deg/s, a third of the
    plant's cooling rate (bench_trajectory.py). Bounds:

    * RMS error below the RMS lag v(t) / alpha of the same surface without the reference
      feed-forward (sigma = -y' + alpha e = 0 on a ramp gives e = v / alpha): the trajectory's
      velocity must buy something;
    * max error below v_peak (d + 1 / alpha): at the turn the angle stays for the plant's
      dead time d while the wire crosses its hysteresis gap, and the reference moves on at
      most v_peak meanwhile, on top of that lag;
    * after the end, the steady-error (0.5 deg) and overshoot (1.5 deg) goals of issue 11.
    """
    truth = TruthParameters()
    traj = Trajectory(['j'], [P(3.0, (math.radians(15.0),), (0.0,), (0.0,)),
                              P(8.0, (math.radians(-10.0),), (0.0,), (0.0,))], None,
                      {'j': (-0.785, 0.698)})
    # the lead-in brings the cold rocker (-45 deg) to the start at the approach-rate cap
    # (~8.7 deg/s, 5.2 s) and lets it settle there, so the window judges the trajectory only
    move = TrajectoryMove(traj, 'j', 0.0, lead_in_s=10.0, tail_s=3.0)
    ctl = make_controller('smc', ControllerConfig(plant=design_parameters(truth),
                                                  heating_lag_s=0.1))
    trace = simulate(move, ctl, params=truth, plant_factory=TruthPlant, seed=seed)
    during = trace.window(move.begin_s, move.end_s)
    velocity = np.array([move.rate(t) for t in trace.times[during]])
    error = trace.reference - trace.angle
    v_peak = float(np.max(np.abs(velocity)))
    assert math.radians(9.0) < v_peak < math.radians(10.0)
    d = dead_time_after_rise(truth, 0.0, math.radians(15.0))
    assert 0.05 < d < 2.0
    rms = float(np.sqrt(np.mean(error[during] ** 2)))
    assert rms < float(np.sqrt(np.mean(velocity ** 2))) / ctl.alpha
    assert float(np.max(np.abs(error[during]))) < v_peak * (d + 1.0 / ctl.alpha)
    last = trace.window(move.duration - 1.0, move.duration)
    assert abs(float(np.mean(error[last]))) < math.radians(0.5)
    after = trace.window(move.end_s, move.duration)
    assert math.radians(-10.0) - float(np.min(trace.angle[after])) < math.radians(1.5)
