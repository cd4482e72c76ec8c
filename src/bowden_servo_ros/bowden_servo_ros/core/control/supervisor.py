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
* ``FAULT``: feedback timed out (cleared by fresh feedback, then ``IDLE``), `fault` was
  called (latched until `clear_fault`), or the servo stalled (below; cleared by a new
  command): duty 0.

A reference that is not finite or lies outside the position limits raises `CommandError` and
changes nothing; so does a measurement (`check_feedback`) outside what the sensor can read. A
time earlier than the last one seen (a bag replayed in a loop) restarts the supervisor's clock:
command and feedback are forgotten and an enabled supervisor is ``IDLE``.

Stall guard (`StallGuard`): the node reports each step the law ran (`observe`). Full duty
(``FULL_DUTY`` of the law's ceiling or more, in the mean) with the error not shrinking by
``stall_progress_rad`` for ``stall_timeout_s`` means the target is out of reach (a load, a low
supply, a stroke shorter than the model's): the heater would stay at full power for good. The
guard then backs off to duty 0, not to a hold power: a stall says the model does not describe
the device, so its hold power cannot be trusted to hold without overheating, and heater off is
the state every other guard of the stack falls back to. It re-arms on a new command (a
reference moved by more than ``stall_progress_rad``) or on enabling.
"""

from dataclasses import dataclass
import enum
import math

from bowden_servo_ros.core.errors import CommandError, ParameterError
from bowden_servo_ros.core.model.plant import PotentiometerParameters

TIMEOUT_ACTIONS = ('relax', 'hold')
FULL_DUTY = 0.9   # of the law's duty ceiling: at or above it the law is asking for all it has
# What the default potentiometer can read at all, rad (beyond it a reading is not a reading).
_SENSOR_MIN, _SENSOR_MAX = PotentiometerParameters().angle_range


class Mode(enum.Enum):
    """What the servo is doing."""

    DISABLED = 0
    IDLE = 1
    TRACKING = 2
    HOLDING = 3
    RELAXED = 4
    FAULT = 5


_RUNNING = (Mode.TRACKING, Mode.HOLDING)
_NAMES = {mode: mode.name.lower() for mode in Mode}   # an enum's name is a property: slow


@dataclass(frozen=True)
class SupervisorConfig:
    """Limits (rad) and timeouts (s); ``command_timeout_s = 0`` disables the command timeout.

    ``position_*_rad``: accepted references; ``feedback_*_rad``: accepted measurements (what
    the sensor can read); ``stall_timeout_s`` and ``stall_progress_rad``: the stall guard.
    """

    position_min_rad: float = math.radians(-45.0)
    position_max_rad: float = math.radians(40.0)
    command_timeout_s: float = 1.0
    command_timeout_action: str = 'relax'
    feedback_timeout_s: float = 0.1
    start_enabled: bool = True
    feedback_min_rad: float = _SENSOR_MIN
    feedback_max_rad: float = _SENSOR_MAX
    stall_timeout_s: float = 10.0
    stall_progress_rad: float = math.radians(0.5)

    def __post_init__(self):
        for name in ('position_min_rad', 'position_max_rad', 'command_timeout_s',
                     'feedback_timeout_s', 'feedback_min_rad', 'feedback_max_rad',
                     'stall_timeout_s', 'stall_progress_rad'):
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
        if not self.feedback_min_rad < self.feedback_max_rad:
            raise ParameterError('feedback_max_rad', self.feedback_max_rad,
                                 'must be above feedback_min_rad')
        if not self.stall_timeout_s > 0.0:
            raise ParameterError('stall_timeout_s', self.stall_timeout_s, 'must be > 0 s')
        if not self.stall_progress_rad > 0.0:
            raise ParameterError('stall_progress_rad', self.stall_progress_rad,
                                 'must be > 0 rad')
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


class StallGuard:
    """Full duty without progress towards the target for a set time: a stall (see module doc).

    Times in s, errors in rad, duties as fractions of the law's ceiling. A stretch starts at a
    step at full duty; progress (the error below its smallest of the stretch by
    ``progress_rad``) starts it afresh. After ``timeout_s`` the stretch is a stall if the mean
    duty over it was full too: brief dips (a heater cut by a temperature guard, the law
    restarting its equivalent control as the angle sags and recovers) do not hide a stall, and
    a law that eased off on the whole (tracking a sine, holding) ends the stretch. `update`
    once per step the law ran; `stalled` latches until `rearm`; ``count`` counts the stalls.
    """

    def __init__(self, timeout_s, progress_rad):
        self.timeout_s = timeout_s
        self.progress_rad = progress_rad
        self.count = 0
        self.rearm()

    def rearm(self):
        self.stalled = False
        self.reference = None     # rad: the reference it stalled on
        self._since = None        # s: start of the stretch
        self._last = None         # s: the stretch's latest step
        self._heat = 0.0          # s: duty fraction integrated over the stretch
        self._best = math.inf     # rad: the smallest |error| of the stretch

    def _start(self, time_s, size):
        self._since = self._last = time_s
        self._heat = 0.0
        self._best = size

    def update(self, time_s, reference_rad, error_rad, duty_fraction):
        """Fold in one step; True once stalled (send duty 0)."""
        if self.stalled:
            return True
        size = abs(error_rad)
        full = duty_fraction >= FULL_DUTY
        if not math.isfinite(size) or (self._since is not None and time_s < self._last):
            self._since = None
            return False
        if self._since is None or size < self._best - self.progress_rad:
            if full:
                self._start(time_s, size)
            else:
                self._since = None
            return False
        self._heat += min(1.0, max(0.0, duty_fraction)) * (time_s - self._last)
        self._last = time_s
        elapsed = time_s - self._since
        if elapsed >= self.timeout_s:
            if self._heat >= FULL_DUTY * elapsed:
                self.stalled = True
                self.reference = reference_rad
                self.count += 1
            elif full:
                self._start(time_s, size)
            else:
                self._since = None
        return self.stalled

    def reason(self):
        return (f'stalled: full duty for {self.timeout_s:g} s without '
                f'{math.degrees(self.progress_rad):.2g} deg of progress towards '
                f'{self.reference:.4f} rad; heater off until a new command')


class Supervisor:
    """Turns commands, feedback and enable requests into a `Decision` per control step."""

    def __init__(self, config=None):
        self._config = config or SupervisorConfig()
        self.stall = StallGuard(self._config.stall_timeout_s, self._config.stall_progress_rad)
        self._enabled = self._config.start_enabled
        self._latched_fault = None
        self._forget()
        self._mode = Mode.IDLE if self._enabled else Mode.DISABLED
        self._reason = self._mode.name.lower()
        self._was_running = False
        self._waits_for_command = False   # back from a fault that needs a new command
        self._decision = None             # the last step's, returned again while it holds

    @property
    def config(self):
        return self._config

    @config.setter
    def config(self, config):
        self._config = config
        self.stall.timeout_s = config.stall_timeout_s
        self.stall.progress_rad = config.stall_progress_rad

    def _forget(self):
        self._reference = None
        self._command_time = None
        self._feedback_time = None
        self._enable_time = None
        self._last_time = None
        self.stall.rearm()

    @property
    def mode(self):
        return self._mode

    @property
    def reason(self):
        """Why the last step's mode (e.g. 'feedback timeout', a stall's reason)."""
        return self._reason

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

    def check_feedback(self, position_rad):
        """Raise `CommandError` unless a measured position (rad) is one the sensor can read."""
        c = self.config
        value = float(position_rad)
        if not (math.isfinite(value) and c.feedback_min_rad <= value <= c.feedback_max_rad):
            raise CommandError('joint_states', f'position {value:.6g} rad is outside what the '
                                               f'sensor reads, [{c.feedback_min_rad:.4f}, '
                                               f'{c.feedback_max_rad:.4f}] rad')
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
        stall = self.stall
        if stall.stalled and abs(value - stall.reference) > stall.progress_rad:
            stall.rearm()

    def observe(self, time_s, error_rad, duty, duty_max):
        """Report a step the law ran: its error (rad) and duty; True if it stalls (duty 0)."""
        return self.stall.update(float(time_s), self._reference, error_rad, duty / duty_max)

    def feedback(self, time_s):
        """Note that a position measurement arrived at ``time_s``."""
        self._feedback_time = self._clock(time_s)

    def enable(self, time_s):
        """Switch on; the servo stays IDLE until the next command."""
        t = self._clock(time_s)
        if not self._enabled:
            self._enabled = True
            self._enable_time = t
            self.stall.rearm()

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
        """Decide the mode at ``time_s``; returns a `Decision` (the same object as the last
        step's while nothing in it changes: it is frozen)."""
        t = self._clock(time_s)
        c = self._config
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
        elif self.stall.stalled:
            mode, reason = Mode.FAULT, self.stall.reason()
        else:
            mode = self._command_mode(t)
        if self._waits_for_command and mode not in (Mode.FAULT, Mode.DISABLED):
            # back from a feedback loss or a latched fault: wait for a new command
            self._enable_time = t
            mode = self._command_mode(t)
        # A stall is cleared by the new command itself, so it is not waited out again.
        self._waits_for_command = mode == Mode.FAULT and not self.stall.stalled
        running = mode in _RUNNING
        reset = running and not self._was_running
        self._mode = mode
        self._reason = reason = reason or _NAMES[mode]
        self._was_running = running
        last = self._decision
        if last is None or last.mode is not mode or last.reset_controller != reset \
                or last.reason != reason or (running and last.reference != self._reference):
            last = self._decision = Decision(
                mode=mode, reference=self._reference if running else math.nan,
                run_controller=running, reset_controller=reset, reason=reason)
        return last

    def _command_mode(self, t):
        c = self._config
        fresh_since = self._enable_time
        if self._command_time is None or (fresh_since is not None
                                          and self._command_time < fresh_since):
            return Mode.IDLE
        if c.command_timeout_s > 0.0 and t - self._command_time > c.command_timeout_s:
            return Mode.HOLDING if c.command_timeout_action == 'hold' else Mode.RELAXED
        return Mode.TRACKING
