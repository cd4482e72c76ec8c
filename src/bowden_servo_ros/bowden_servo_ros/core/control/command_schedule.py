"""Joint commands stamped ahead of the feedback take effect at their stamp.

A command normally takes effect when it arrives. One whose header stamp lies ahead of the
latest feedback (a sender that schedules, such as `servo_demo` or the bag player replaying
a run on sim time) is held until the first feedback stamped at or after it, so the tick it
takes effect on does not depend on how fast the message travelled. That makes a lockstep run
on sim time the same run every time. Stamps more than ``horizon_ns`` ahead are taken as
unscheduled (a skewed clock), and take effect at once.

What a newer command does to the held ones (the replace-from-start rule of
joint_trajectory_controller, with arrival order as the authority):

* a command held for stamp ``s`` discards every held command stamped after ``s``: the new
  schedule replaces the old one from its start; those before ``s`` still run until ``s``, and
  copies stamped ``s`` itself are kept in the order they came (the last wins at that tick);
* a command that takes effect at once (unstamped, stamped at or behind the feedback, or beyond
  the horizon) discards every held command: the ones stamped before its arrival have not come
  due only because the feedback lags, the later ones belong to the schedule it replaces, and
  any of them coming due would override the newer command.

So the held stamps always rise in the order the commands came. At most ``capacity`` are held;
a command arriving at a full schedule is dropped (it is the latest in time) and counted in
``dropped``. A stamp must be a time: negative is refused (`CommandError`).

Times are int nanoseconds of the node's clock.
"""

import bisect

from bowden_servo_ros.core.errors import CommandError

HORIZON_NS = 10_000_000_000
# 10 s of horizon at 1 kHz, five times the feedback rate: a scheduled trajectory at any rate the
# servo can follow fits; a flood beyond it is bounded to about 0.5 MB.
CAPACITY = 10_000


class CommandSchedule:
    """Held commands, in stamp order (which is also the order they came in)."""

    def __init__(self, horizon_ns=HORIZON_NS, capacity=CAPACITY):
        if not capacity >= 1:
            raise CommandError('command schedule', f'capacity {capacity!r} must be >= 1')
        self.horizon_ns = horizon_ns
        self.capacity = int(capacity)
        self.dropped = 0       # commands refused because the schedule was full
        self.replaced = 0      # held commands discarded by a newer command
        self._stamps = []
        self._positions = []

    def __len__(self):
        return len(self._stamps)

    def hold(self, stamp_ns, position, feedback_ns):
        """Hold ``position`` until feedback of ``stamp_ns``; False if it takes effect now.

        Applies the rules of the module docstring to the held commands either way. Raises
        `CommandError` for a negative stamp, and when the schedule is full (the command is
        dropped and counted; the held ones are kept).
        """
        if not stamp_ns >= 0:
            raise CommandError('joint_command', f'header.stamp {stamp_ns} ns is negative')
        if feedback_ns is None or not feedback_ns < stamp_ns <= feedback_ns + self.horizon_ns:
            self.replaced += len(self._stamps)
            self.clear()
            return False
        i = bisect.bisect_right(self._stamps, stamp_ns)
        if i < len(self._stamps):
            self.replaced += len(self._stamps) - i
            del self._stamps[i:], self._positions[i:]
        if len(self._stamps) >= self.capacity:
            self.dropped += 1
            raise CommandError('joint_command', f'the schedule holds {self.capacity} commands '
                                                'already: this one is dropped')
        self._stamps.append(stamp_ns)
        self._positions.append(position)
        return True

    def due(self, feedback_ns):
        """The held positions due at feedback of ``feedback_ns``, oldest first (removed)."""
        if not self._stamps:
            return []   # the common case, each step of each joint
        n = bisect.bisect_right(self._stamps, feedback_ns)
        due = self._positions[:n]
        del self._stamps[:n], self._positions[:n]
        return due

    def clear(self):
        self._stamps.clear()
        self._positions.clear()
