"""Lockstep of a simulation with its controller: step only once the last feedback is answered.

On sim time a simulator that steps at wall-clock deadlines applies whatever duty has arrived
by then, so a loaded machine changes the run. In lockstep the simulator publishes feedback of
sim time t and steps again only when the heater command answering it (its ``source_stamp`` is
t) has come back: the run is the same on any machine, only its wall duration changes.

When no answer comes within ``timeout_s`` (the controller stopped, or it has not yet matched
the feedback it should answer), the simulation runs free at its pace until the next answer, so
it never hangs on a controller that is not there.
Times: ``now`` in wall seconds (monotonic), stamps in int nanoseconds of sim time.
"""

from bowden_servo_ros.core.errors import ParameterError


class Lockstep:
    """Whether the next simulation step may go; the caller paces the steps (its ticks)."""

    def __init__(self, timeout_s):
        if not timeout_s > 0.0:
            raise ParameterError('lockstep_timeout', timeout_s, 'must be positive')
        self.timeout_s = timeout_s
        self.expecting = True         # answers are waited for (until one fails to come)
        self.awaited_ns = None        # stamp of the feedback not yet answered
        self.published_at = None      # wall time of that feedback
        self.timeouts = 0             # times the answer did not come: ran free again

    def published(self, stamp_ns, now):
        """The feedback of sim time ``stamp_ns`` went out at wall time ``now``."""
        self.awaited_ns = stamp_ns
        self.published_at = now

    def answered(self, source_ns):
        """A heater command answering feedback ``source_ns`` came; True if it was awaited."""
        if source_ns == 0 or source_ns != self.awaited_ns:
            return False
        self.awaited_ns = None
        self.expecting = True
        return True

    def may_step(self, now):
        """True if the next step may go at wall time ``now``."""
        if not self.expecting or self.awaited_ns is None:
            return True
        if now - self.published_at >= self.timeout_s:
            self.expecting = False
            self.timeouts += 1
            return True
        return False
