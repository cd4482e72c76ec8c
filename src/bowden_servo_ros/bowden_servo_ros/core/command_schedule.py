"""Joint commands stamped ahead of the feedback take effect at their stamp.

A command normally takes effect when it arrives. One whose header stamp lies ahead of the
latest feedback (a sender that schedules, such as `servo_demo` or the bag player replaying
a run on sim time) is held until the first feedback stamped at or after it, so the tick it
takes effect on does not depend on how fast the message travelled. That makes a lockstep run
on sim time the same run every time. Stamps more than ``horizon_ns`` ahead are taken as
unscheduled (a skewed clock), and take effect at once.

Times are int nanoseconds of the node's clock.
"""

import bisect


class CommandSchedule:
    """Held commands, in stamp order."""

    def __init__(self, horizon_ns=10_000_000_000):
        self.horizon_ns = horizon_ns
        self._stamps = []
        self._positions = []

    def __len__(self):
        return len(self._stamps)

    def hold(self, stamp_ns, position, feedback_ns):
        """Hold ``position`` until feedback of ``stamp_ns``; False if it takes effect now."""
        if feedback_ns is None or not feedback_ns < stamp_ns <= feedback_ns + self.horizon_ns:
            return False
        i = bisect.bisect_right(self._stamps, stamp_ns)
        self._stamps.insert(i, stamp_ns)
        self._positions.insert(i, position)
        return True

    def due(self, feedback_ns):
        """The held positions due at feedback of ``feedback_ns``, oldest first (removed)."""
        n = bisect.bisect_right(self._stamps, feedback_ns)
        due = self._positions[:n]
        del self._stamps[:n], self._positions[:n]
        return due

    def clear(self):
        self._stamps.clear()
        self._positions.clear()
