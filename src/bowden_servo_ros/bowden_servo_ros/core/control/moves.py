"""Reference moves for benchmarks, tests and bag analysis (angles in rad, times in s).

A `Move` starts with a lead-in: the servo is brought to ``start`` and held there for
``lead_in`` seconds (not scored); then either a list of constant-reference segments (steps) or a
sine ``start + amplitude sin(2 pi f t)``.
"""

from dataclasses import dataclass
import math

from bowden_servo_ros.core.errors import ParameterError


@dataclass(frozen=True)
class Move:
    """A scored reference trajectory after a lead-in."""

    name: str
    start: float                 # rad, reference during the lead-in
    segments: tuple = ()         # ((duration s, reference rad), ...) for step moves
    amplitude: float = 0.0       # rad, for a sine
    frequency: float = 0.0       # Hz, for a sine
    cycles: float = 0.0          # sine length in periods
    lead_in: float = 10.0        # s

    def __post_init__(self):
        if bool(self.segments) == (self.frequency > 0.0):
            raise ParameterError('segments', self.segments,
                                 'give either step segments or a sine frequency')
        if self.lead_in < 0.0:
            raise ParameterError('lead_in', self.lead_in, 'must be >= 0 s')
        for duration, reference in self.segments:
            if not (duration > 0.0 and math.isfinite(reference)):
                raise ParameterError('segments', (duration, reference),
                                     'need duration > 0 s and a finite reference')

    @property
    def is_sine(self):
        return self.frequency > 0.0

    @property
    def scored_duration(self):
        """Seconds after the lead-in."""
        if self.is_sine:
            return self.cycles / self.frequency
        return sum(d for d, _ in self.segments)

    @property
    def duration(self):
        return self.lead_in + self.scored_duration

    def reference(self, t):
        """Reference (rad) at time ``t`` s from the start of the lead-in."""
        if t < self.lead_in:
            return self.start
        tau = t - self.lead_in
        if self.is_sine:
            return self.start + self.amplitude * math.sin(2.0 * math.pi * self.frequency * tau)
        for duration, reference in self.segments:
            if tau < duration:
                return reference
            tau -= duration
        return self.segments[-1][1]

    def segment_bounds(self):
        """``(t_start, t_end, previous_reference, reference)`` per step segment, s and rad."""
        bounds = []
        t, previous = self.lead_in, self.start
        for duration, reference in self.segments:
            bounds.append((t, t + duration, previous, reference))
            t += duration
            previous = reference
        return bounds


def _deg(value):
    return math.radians(value)


def standard_moves():
    """The benchmark's moves on the paper's device (issue 3)."""
    return (
        Move('step 10 deg up/down', _deg(0.0), ((6.0, _deg(10.0)), (8.0, _deg(0.0)))),
        Move('step 30 deg up/down', _deg(-15.0), ((6.0, _deg(15.0)), (8.0, _deg(-15.0)))),
        Move('0 -> 40 deg', _deg(0.0), ((8.0, _deg(40.0)),)),
        Move('staircase', _deg(-30.0), tuple(
            (5.0 if i < 4 else 6.0, _deg(r))
            for i, r in enumerate((-15.0, 0.0, 15.0, 30.0, 15.0, 0.0, -15.0, -30.0)))),
        Move('sine 0.05 Hz +/-20 deg', 0.0, amplitude=_deg(20.0), frequency=0.05, cycles=2.0),
        Move('sine 0.1 Hz +/-20 deg', 0.0, amplitude=_deg(20.0), frequency=0.1, cycles=3.0),
    )


def sine_move(frequency, amplitude=_deg(20.0), cycles=3.0, lead_in=10.0):
    """A sine about 0 for the bandwidth sweep."""
    return Move(f'sine {frequency:.3g} Hz', 0.0, amplitude=amplitude, frequency=frequency,
                cycles=cycles, lead_in=lead_in)


class CommandStream:
    """A `Move` as stamped joint commands, for a robot-like sender (times in s).

    Command ``k`` carries ``move.reference(k * period)`` and the stamp ``t0 + k * period``, and
    is due ``lead`` s before its stamp: the controller applies a command at its stamp, so the
    run does not depend on how fast the messages travel. Command 0 is also due once per
    ``period`` from ``start`` until then: a receiver that matches a moment after the sender
    gets it in time for ``t0`` whichever copy it sees first.
    """

    def __init__(self, move, start, t0, period, lead):
        if not (period > 0.0 and lead >= 0.0 and t0 >= start):
            raise ParameterError('period', period, 'needs period > 0, lead >= 0, t0 >= start')
        self.move, self.start, self.t0, self.period, self.lead = move, start, t0, period, lead
        self.count = int(math.floor(move.duration / period)) + 1
        self._sent = 0        # commands sent at their due time
        self._repeats = 0     # early copies of command 0

    def due(self, now):
        """The ``(stamp s, reference rad)`` to send at ``now``, or None; call until None."""
        k = self._sent
        if k < self.count and now >= self.t0 + k * self.period - self.lead:
            self._sent += 1
        elif k == 0 and now >= self.start + self._repeats * self.period:
            self._repeats += 1
        else:
            return None
        return self.t0 + k * self.period, self.move.reference(k * self.period + 1e-9)

    def finished(self, now):
        """Every command sent and the last one's stamp reached."""
        return self._sent == self.count and now >= self.t0 + (self.count - 1) * self.period
