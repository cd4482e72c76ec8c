"""Future-stamped joint commands: held until their stamp, bounded, replaced from their start."""

import sys

import pytest

from bowden_servo_ros.core.control.command_schedule import CAPACITY, CommandSchedule
from bowden_servo_ros.core.errors import CommandError

MS = 1_000_000   # ns


def test_a_command_stamped_ahead_is_held_until_feedback_of_its_stamp():
    s = CommandSchedule()
    assert s.hold(20 * MS, 0.3, feedback_ns=10 * MS)
    assert s.due(15 * MS) == []
    assert s.due(20 * MS) == [0.3]
    assert len(s) == 0


@pytest.mark.parametrize('stamp_ns, feedback_ns', [
    (0, 10 * MS),                    # unstamped
    (10 * MS, 10 * MS),              # at the feedback
    (5 * MS, 10 * MS),               # behind it
    (10 * MS + 11_000 * MS, 10 * MS),  # beyond the 10 s horizon: a skewed clock
    (20 * MS, None),                 # no feedback yet
])
def test_a_command_not_ahead_of_the_feedback_takes_effect_at_once(stamp_ns, feedback_ns):
    assert not CommandSchedule().hold(stamp_ns, 0.3, feedback_ns)


def test_a_command_taking_effect_at_once_discards_every_held_one():
    s = CommandSchedule()
    s.hold(30 * MS, 0.1, 10 * MS)    # before the newer command's arrival on a lagging feedback
    s.hold(500 * MS, 0.2, 10 * MS)   # after it
    assert not s.hold(0, 0.4, 10 * MS)
    assert len(s) == 0 and s.replaced == 2
    # So no held command overrides the newer one when its stamp comes.
    assert s.due(1000 * MS) == []


def test_a_newer_stamped_command_replaces_the_held_ones_from_its_stamp_on():
    s = CommandSchedule()
    for k, position in enumerate([0.1, 0.2, 0.3, 0.4]):
        s.hold((20 + 10 * k) * MS, position, 10 * MS)          # stamps 20, 30, 40, 50 ms
    assert s.hold(25 * MS, -0.2, 10 * MS)                      # replaces 30, 40, 50
    assert s.replaced == 3
    assert s.due(22 * MS) == [0.1]      # the one before its stamp still runs until it
    assert s.due(100 * MS) == [-0.2]    # then the newer one, and nothing after it
    # Copies with one stamp (servo_demo re-sends its first command) come due together, in
    # the order they came: the last one wins at that tick.
    for position in (0.5, 0.5, 0.7):
        s.hold(200 * MS, position, 100 * MS)
    assert s.due(200 * MS) == [0.5, 0.5, 0.7]


def test_a_negative_stamp_is_refused():
    with pytest.raises(CommandError, match='negative'):
        CommandSchedule().hold(-1, 0.1, 10 * MS)


def test_a_full_schedule_drops_the_latest_command_and_counts_it():
    s = CommandSchedule(capacity=3)
    for k in range(3):
        assert s.hold((20 + k) * MS, 0.1 * k, 10 * MS)
    with pytest.raises(CommandError, match='holds 3 commands'):
        s.hold(30 * MS, 0.9, 10 * MS)
    assert s.dropped == 1 and len(s) == 3
    # An earlier stamp still gets in: it replaces the later ones first.
    assert s.hold(20 * MS, 0.5, 10 * MS) and len(s) == 2
    assert s.due(100 * MS) == [0.0, 0.5]


def test_a_flood_of_100k_stamped_commands_stays_bounded_and_responsive():
    s = CommandSchedule()
    feedback = 1_000 * MS
    dropped = 0
    for k in range(100_000):
        try:
            s.hold(feedback + 1 + k * 50_000, 0.001 * (k % 100), feedback)  # 50 us apart
        except CommandError:
            dropped += 1
    assert len(s) == CAPACITY and s.dropped == dropped == 100_000 - CAPACITY
    # Memory: the two lists hold at most CAPACITY entries (ints and floats are shared or small).
    held = sys.getsizeof(s._stamps) + sys.getsizeof(s._positions)
    assert held < 2 * 8 * 1.2 * CAPACITY + 1000, held
    # Still responsive: the feedback of one tick takes only what is due, in order.
    due = s.due(feedback + 5 * MS)
    assert len(due) == 100 and due[:3] == [0.0, 0.001, 0.002]
    # And an immediate command ends the flood's schedule.
    assert not s.hold(0, 0.2, feedback)
    assert len(s) == 0
