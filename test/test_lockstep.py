"""Lockstep and scheduled commands: what makes a run on sim time the same run every time."""

import pytest

from bowden_servo_ros.core.control.command_schedule import CommandSchedule
from bowden_servo_ros.core.errors import ParameterError
from bowden_servo_ros.core.control.lockstep import Lockstep

MS = 1_000_000


def test_a_step_waits_for_the_answer_to_the_last_feedback():
    lock = Lockstep(timeout_s=0.5)
    assert lock.may_step(0.0), 'nothing published yet'
    lock.published(5 * MS, now=0.0)
    assert not lock.may_step(0.01)
    assert not lock.answered(0), 'a command answering no feedback'
    assert not lock.answered(4 * MS), 'the answer to an older feedback'
    assert not lock.may_step(0.02)
    assert lock.answered(5 * MS)
    assert lock.may_step(0.02)
    assert lock.timeouts == 0


def test_without_an_answer_the_simulation_runs_free_until_the_next_one():
    lock = Lockstep(timeout_s=0.5)
    lock.published(5 * MS, now=0.0)
    assert not lock.may_step(0.49)
    assert lock.may_step(0.5), 'the controller is gone: step anyway'
    assert lock.timeouts == 1
    lock.published(10 * MS, now=0.5)
    assert lock.may_step(0.5), 'runs free: no waiting on every step'
    lock.published(15 * MS, now=0.505)
    assert lock.answered(15 * MS)
    lock.published(20 * MS, now=0.51)
    assert not lock.may_step(0.52), 'answering again: waited for again'
    assert lock.timeouts == 1


def test_a_bad_timeout_is_refused():
    with pytest.raises(ParameterError, match='lockstep_timeout'):
        Lockstep(timeout_s=0.0)


def test_a_command_stamped_ahead_takes_effect_at_its_stamp():
    schedule = CommandSchedule()
    assert schedule.hold(20 * MS, 0.1, feedback_ns=10 * MS)
    assert schedule.hold(30 * MS, 0.2, feedback_ns=10 * MS)
    assert schedule.due(15 * MS) == []
    assert schedule.due(20 * MS) == [0.1], 'at the feedback of its stamp'
    assert schedule.due(35 * MS) == [0.2]
    assert len(schedule) == 0


def test_a_newer_command_stamped_earlier_replaces_the_held_ones_after_it():
    # The newer command replaces what was held from its own stamp on (README, joint_command).
    schedule = CommandSchedule()
    assert schedule.hold(30 * MS, 0.2, feedback_ns=10 * MS)
    assert schedule.hold(20 * MS, 0.1, feedback_ns=10 * MS)
    assert schedule.due(35 * MS) == [0.1], 'the older +30 ms command must not override it'
    assert len(schedule) == 0


def test_copies_of_one_command_take_effect_together_in_order():
    schedule = CommandSchedule()
    for position in (0.1, 0.1, 0.3):
        assert schedule.hold(50 * MS, position, feedback_ns=0 * MS + 1)
    assert schedule.due(50 * MS) == [0.1, 0.1, 0.3]


def test_unscheduled_commands_take_effect_at_once():
    schedule = CommandSchedule(horizon_ns=1000 * MS)
    assert not schedule.hold(0, 0.1, feedback_ns=10 * MS), 'unstamped'
    assert not schedule.hold(10 * MS, 0.1, feedback_ns=10 * MS), 'stamped now'
    assert not schedule.hold(5 * MS, 0.1, feedback_ns=10 * MS), 'stamped in the past'
    assert not schedule.hold(20 * MS, 0.1, feedback_ns=None), 'no feedback yet'
    assert not schedule.hold(1011 * MS, 0.1, feedback_ns=10 * MS), 'beyond the horizon'
    assert schedule.hold(1010 * MS, 0.1, feedback_ns=10 * MS), 'at the horizon'
    schedule.clear()
    assert schedule.due(2000 * MS) == []
