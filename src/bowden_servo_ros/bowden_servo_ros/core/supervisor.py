"""Safety and command logic around the position controller (ROS-free, float seconds).

The controller node feeds the `Supervisor` with commands (`command`), feedback times
(`feedback`) and enable/disable requests, and asks it at each control step (`step`) what to
do. The supervisor never computes a duty itself: when the controller must not run, the answer
says so and the node sends duty 0.

Modes:

* ``DISABLED``: switched off (duty 0); commands are still checked;
* ``IDLE``: enabled, no command since enabling (duty 0);
* ``TRACKING``: following a fresh command;
* ``HOLDING``: the command timed out with action ``'hold'``: the last reference is kept;
* ``RELAXED``: the command timed out with action ``'relax'``: duty 0 until a new command;
* ``FAULT``: feedback timed out (cleared by fresh feedback, then ``IDLE``) or `fault` was
  called (latched until `clear_fault`): duty 0.

A reference that is not finite or lies outside the position limits raises `CommandError` and
changes nothing. A time earlier than the last one seen (a bag replayed in a loop) restarts the
supervisor's clock: command and feedback are forgotten and an enabled supervisor is ``IDLE``.
"""

from dataclasses import dataclass
import enum
import math

from bowden_servo_ros.core.errors import CommandError, ParameterError

TIMEOUT_ACTIONS = ('relax', 'hold')


class Mode(enum.Enum):
    """What the servo is doing."""

    DISABLED = 0
    IDLE = 1
    TRACKING = 2
    HOLDING = 3
    RELAXED = 4
    FAULT = 5


_RUNNING = (Mode.TRACKING, Mode.HOLDING)


@dataclass(frozen=True)
class SupervisorConfig:
    """Limits (rad) and timeouts (s); ``command_timeout_s = 0`` disables the command timeout."""

    position_min_rad: float = -math.pi / 4
    position_max_rad: float = math.pi / 4
    command_timeout_s: float = 1.0
    command_timeout_action: str = 'relax'
    feedback_timeout_s: float = 0.1
    start_enabled: bool = True

    def __post_init__(self):
        for name in ('position_min_rad', 'position_max_rad', 'command_timeout_s',
                     'feedback_timeout_s'):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value)):
                raise ParameterError(name, value, 'must be a finite number')
        if not self.position_min_rad < self.position_max_rad:
            raise ParameterError('position_max_rad', self.position_max_rad,
                                 'must be above position_min_rad')
        if self.command_timeout_s < 0.0:
            raise ParameterError('command_timeout_s', self.command_timeout_s,
                                 'must be >= 0 s (0: no timeout)')
        if not self.feedback_timeout_s > 0.0:
            raise ParameterError('feedback_timeout_s', self.feedback_timeout_s, 'must be > 0 s')
        if self.command_timeout_action not in TIMEOUT_ACTIONS:
            raise ParameterError('command_timeout_action', self.command_timeout_action,
                                 f'must be one of {", ".join(TIMEOUT_ACTIONS)}')
        if not isinstance(self.start_enabled, bool):
            raise ParameterError('start_enabled', self.start_enabled, 'must be a bool')


@dataclass(frozen=True)
class Decision:
    """The supervisor's answer for one control step.

    ``run_controller``: call the controller's update with ``reference`` (rad); otherwise send
    duty 0. ``reset_controller``: call its reset (measured position, time) first: the loop
    (re)starts here, so it starts bumpless.
    """

    mode: Mode
    reference: float          # rad, NaN when the controller does not run
    run_controller: bool
    reset_controller: bool
    reason: str


class Supervisor:
    """Turns commands, feedback and enable requests into a `Decision` per control step."""

    def __init__(self, config=None):
        self.config = config or SupervisorConfig()
        self._enabled = self.config.start_enabled
        self._latched_fault = None
        self._forget()
        self._mode = Mode.IDLE if self._enabled else Mode.DISABLED
        self._was_running = False

    def _forget(self):
        self._reference = None
        self._command_time = None
        self._feedback_time = None
        self._enable_time = None
        self._last_time = None

    @property
    def mode(self):
        return self._mode

    @property
    def reference(self):
        """Last accepted reference (rad) or None."""
        return self._reference

    def validate(self, reference_rad):
        """Raise `CommandError` unless ``reference_rad`` is finite and within the limits."""
        c = self.config
        try:
            value = float(reference_rad)
        except (TypeError, ValueError):
            raise CommandError('reference', f'{reference_rad!r} is not a number') from None
        if not math.isfinite(value):
            raise CommandError('reference', f'{value!r} rad is not finite')
        if not c.position_min_rad <= value <= c.position_max_rad:
            raise CommandError('reference', f'{value:.4f} rad is outside '
                                            f'[{c.position_min_rad:.4f}, '
                                            f'{c.position_max_rad:.4f}] rad')
        return value

    def _clock(self, time_s):
        t = float(time_s)
        if not math.isfinite(t):
            raise CommandError('time', f'{time_s!r} s is not finite')
        if self._last_time is not None and t < self._last_time:
            self._forget()
            if self._enabled:
                self._enable_time = t
        self._last_time = t
        return t

    def command(self, reference_rad, time_s):
        """Accept a new reference (rad) at ``time_s``; raises `CommandError` if it is bad."""
        value = self.validate(reference_rad)
        t = self._clock(time_s)
        self._reference = value
        self._command_time = t

    def feedback(self, time_s):
        """Note that a position measurement arrived at ``time_s``."""
        self._feedback_time = self._clock(time_s)

    def enable(self, time_s):
        """Switch on; the servo stays IDLE until the next command."""
        t = self._clock(time_s)
        if not self._enabled:
            self._enabled = True
            self._enable_time = t

    def disable(self, time_s):
        """Switch off: duty 0 until enabled again."""
        self._clock(time_s)
        self._enabled = False

    def fault(self, reason):
        """Latch a fault (duty 0) until `clear_fault`."""
        self._latched_fault = str(reason)

    def clear_fault(self):
        self._latched_fault = None

    def step(self, time_s):
        """Decide the mode at ``time_s``; returns a `Decision`."""
        t = self._clock(time_s)
        c = self.config
        reason = ''
        if not self._enabled:
            mode, reason = Mode.DISABLED, 'disabled'
        elif self._latched_fault is not None:
            mode, reason = Mode.FAULT, self._latched_fault
        elif self._feedback_time is None or t - self._feedback_time > c.feedback_timeout_s:
            if self._mode in _RUNNING or self._mode == Mode.FAULT:
                mode, reason = Mode.FAULT, 'feedback timeout'
            else:
                mode, reason = (self._mode if self._mode != Mode.DISABLED else Mode.IDLE,
                                'no feedback')
        else:
            mode = self._command_mode(t)
        if self._mode == Mode.FAULT and mode not in (Mode.FAULT, Mode.DISABLED) \
                and self._latched_fault is None:
            # back from a feedback loss: wait for a new command
            self._enable_time = t
            mode = self._command_mode(t)
        running = mode in _RUNNING
        reset = running and not self._was_running
        self._mode = mode
        self._was_running = running
        return Decision(mode=mode, reference=self._reference if running else math.nan,
                        run_controller=running, reset_controller=reset,
                        reason=reason or mode.name.lower())

    def _command_mode(self, t):
        c = self.config
        fresh_since = self._enable_time
        if self._command_time is None or (fresh_since is not None
                                          and self._command_time < fresh_since):
            return Mode.IDLE
        if c.command_timeout_s > 0.0 and t - self._command_time > c.command_timeout_s:
            return Mode.HOLDING if c.command_timeout_action == 'hold' else Mode.RELAXED
        return Mode.TRACKING
