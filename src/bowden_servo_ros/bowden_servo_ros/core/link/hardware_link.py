"""The host's side of one servo's serial link: connect, keep the session up, gate the heater.

`HardwareLink` is what the ``hardware_interface`` node drives, without ROS. `open` opens the
port and shakes hands (firmware/PROTOCOL.md, session steps 1-3); a reader thread then turns
each FEEDBACK frame into a `ServoSample`, forwards heater commands as SET_DUTY and keeps the
session alive by itself: a port that fails is reopened with exponential backoff, and a session
that stops answering (no feedback within ``feedback_timeout``) or that the MCU lost (a reset)
starts again with a new handshake. Nothing needs a restart.

The heater rules, on top of the MCU's own:

- heater off first: `disable` and `close` send SET_DUTY 0 and SET_ENABLE 0 before anything
  else, and so does the reader thread the moment feedback stops;
- never heat before fresh feedback: after every start of a session, every enable and every
  latched fault the duty stays 0 until a FEEDBACK frame sent after the enable shows the heater
  enabled and free of latched faults, and until a heater command arrives after that frame;
- a heater command older than ``command_timeout`` becomes duty 0 (host side); SET_DUTY keeps
  flowing all the same (keepalive), so the MCU's watchdog trips only if the host goes silent;
- stale feedback is never published: a FEEDBACK frame older than ``feedback_age`` by the MCU's
  own clock (one that waited in a buffer while the host stalled) or whose sequence number is
  not newer is dropped and counted (`McuLink`), and does not count as the MCU being heard, so
  a stalled host loses the session (heater off) and heats again only after fresh feedback and
  a command that arrived after it;
- no heat above ``position_max``: heating drives the rocker towards +45 deg, and heating
  beyond the limit only strains the wire against the stop;
- latched faults that heal by themselves (WATCHDOG_TRIPPED, THERMAL_BUDGET_SPENT) are cleared
  once a second while the MCU finds their cause gone; a potentiometer fault stays until the
  heater is enabled again (`enable`, the node's activate). An MCU watchdog trip during a link
  outage, which the reconnect's CLEAR_FAULT clears, is counted and said first.

The safety settings are bounded by the firmware's ceilings (protocol.WATCHDOG_CEILING_MS,
THERMAL_LIMIT_CEILING_DK): no value here can make the MCU looser than its compiled limits.

Times are float seconds of ``clock`` (time.monotonic by default); duties are fractions.
"""

import collections
import contextlib
from dataclasses import dataclass
import math
import os
import select
import threading
import time

from bowden_servo_ros.core.link.calibration import Calibration, NotCalibratedError
from bowden_servo_ros.core.errors import LinkError, ParameterError, ProtocolError
from bowden_servo_ros.core.link.link_health import fault_names, LinkHealth, LinkState
from bowden_servo_ros.core.link.mcu_link import McuLink, seq_newer
from bowden_servo_ros.core.link.protocol import (
    ADC_FULL_SCALE, AckResult, BAUD_RATE, BITS_PER_BYTE, DEFAULT_FEEDBACK_RATE_HZ,
    duty_to_counts, FaultFlags, Feedback, FEEDBACK_RATE_MAX_HZ, FEEDBACK_RATE_MIN_HZ,
    LATCHED_FAULTS, LinkDownError, LinkTimeoutError, McuConfig, SetDuty, SetEnable, StatusFlags,
    THERMAL_LIMIT_CEILING_DK, WATCHDOG_CEILING_MS,
)

HANDSHAKE_SLICE = 0.3       # s: one reconnect attempt holds the port this long at most
HELLO_INTERVAL = 0.1        # s between HELLOs (PROTOCOL.md, session step 1)
RETRY_INTERVAL = 1.0        # s between attempts to clear a fault or to enable again
ACK_TRIES = 3               # an ACKed command is sent this many times before giving up
LOCK_TIMEOUT = 3.0          # s a lifecycle call waits for the reader thread to let go
LATENCY_WINDOW = 2000       # round-trip samples kept for the median and p99
RATE_WINDOW = 1.0           # s over which the feedback rate is counted
VELOCITY_GAP = 0.1          # s: a longer gap between frames restarts the velocity estimate
OUTAGE_LOOK = 0.1           # s a reconnect waits for the MCU's first FEEDBACK, at most
WATCHDOG_CEILING = WATCHDOG_CEILING_MS / 1000.0        # s, the firmware's longest watchdog
THERMAL_LIMIT_CEILING = THERMAL_LIMIT_CEILING_DK / 10.0  # K, the firmware's largest heat limit
# Host-side timeouts are no longer than the MCU's watchdog ceiling: a host that waits longer
# before cutting the heater than the MCU would is no protection.
HOST_TIMEOUT_CEILING = WATCHDOG_CEILING

_LATCHED = int(LATCHED_FAULTS)
_SELF_HEALING = int(FaultFlags.WATCHDOG_TRIPPED | FaultFlags.THERMAL_BUDGET_SPENT)
_RESET = int(FaultFlags.RESET_BROWN_OUT)
_WATCHDOG = int(FaultFlags.WATCHDOG_TRIPPED)
_LINK_LOST = int(FaultFlags.LINK_LOST)


class LinkNotReadyError(LinkError):
    """A call needs a session with the MCU and there is none (the link is reconnecting)."""

    def __init__(self, port, state):
        self.port = port
        self.state = state
        super().__init__(f'serial link {port} has no session with the MCU (state '
                         f'{state.value}): the heater cannot be enabled now')


@dataclass(frozen=True)
class HardwareLinkConfig:
    """Everything `HardwareLink` needs; times in s, duty as a fraction, angles in rad."""

    port: str = '/dev/ttyACM0'
    baud: int = BAUD_RATE                # bit/s
    feedback_rate: float = float(DEFAULT_FEEDBACK_RATE_HZ)  # Hz, a whole number
    handshake_timeout: float = 3.0       # s of HELLOs before giving up (or reopening)
    feedback_timeout: float = 0.05       # s without fresh FEEDBACK: link lost, heater off
    feedback_age: float = 0.025          # s: an older FEEDBACK (MCU clock) is dropped, stale
    command_timeout: float = 0.1         # s: an older heater command becomes duty 0
    backoff_min: float = 0.05            # s, first wait before reopening a failed port
    backoff_max: float = 0.5             # s, the wait doubles up to this
    watchdog_timeout: float = 0.1        # s, MCU: longest gap between SET_DUTY frames
    duty_max: float = 1.0                # MCU: largest duty applied
    thermal_limit: float = THERMAL_LIMIT_CEILING  # K, MCU: limit of the wire's modelled rise
    pot_open_below: int = 16             # MCU: counts, POT_OPEN below
    pot_shorted_above: int = 4079        # MCU: counts, POT_SHORTED above
    position_min: float = -0.87          # rad, plausible range (diagnostics) ...
    position_max: float = 0.87           # rad, ... and no heating above it
    velocity_filter: float = 0.02        # s, low-pass time constant of the velocity estimate
    calibration: Calibration = Calibration()

    def __post_init__(self):
        if not (isinstance(self.port, str) and self.port):
            raise ParameterError('port', self.port, 'must be a device path')
        rate = self.feedback_rate
        if not (FEEDBACK_RATE_MIN_HZ <= rate <= FEEDBACK_RATE_MAX_HZ and rate == round(rate)):
            raise ParameterError('feedback_rate', rate, f'must be a whole number of Hz in '
                                 f'[{FEEDBACK_RATE_MIN_HZ}, {FEEDBACK_RATE_MAX_HZ}]')
        positive = ('handshake_timeout', 'command_timeout', 'backoff_min', 'watchdog_timeout')
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ParameterError(name, value, 'must be > 0 s')
        for name in ('command_timeout', 'feedback_timeout', 'watchdog_timeout'):
            value = getattr(self, name)
            if not value <= HOST_TIMEOUT_CEILING:
                raise ParameterError(name, value, f'must be at most {HOST_TIMEOUT_CEILING:g} s, '
                                     "the firmware's watchdog ceiling: a longer wait is no "
                                     'protection')
        if not self.watchdog_timeout >= 0.01:
            raise ParameterError('watchdog_timeout', self.watchdog_timeout, 'must be >= 0.01 s')
        if not self.feedback_timeout >= 2.0 / rate:
            raise ParameterError('feedback_timeout', self.feedback_timeout,
                                 f'must be at least two feedback periods ({2.0 / rate:g} s)')
        if not 2.0 / rate <= self.feedback_age <= self.feedback_timeout:
            raise ParameterError('feedback_age', self.feedback_age,
                                 f'must be at least two feedback periods ({2.0 / rate:g} s) '
                                 'and at most the feedback timeout')
        if not (math.isfinite(self.duty_max) and 0.0 <= self.duty_max <= 1.0):
            raise ParameterError('duty_max', self.duty_max, 'must be in [0, 1]')
        if not 1.0 <= self.thermal_limit <= THERMAL_LIMIT_CEILING:
            raise ParameterError('thermal_limit', self.thermal_limit,
                                 f'must be in [1, {THERMAL_LIMIT_CEILING:g}] K: the firmware '
                                 'ceiling, which the host can only make stricter')
        if not (math.isfinite(self.backoff_max) and self.backoff_max >= self.backoff_min):
            raise ParameterError('backoff_max', self.backoff_max, 'must be >= backoff_min')
        if not (math.isfinite(self.position_min) and math.isfinite(self.position_max)
                and self.position_min < self.position_max):
            raise ParameterError('position_max', self.position_max, 'must exceed position_min')
        if not (math.isfinite(self.velocity_filter) and self.velocity_filter >= 0.0):
            raise ParameterError('velocity_filter', self.velocity_filter, 'must be >= 0 s')
        if not isinstance(self.calibration, Calibration):
            raise ParameterError('calibration', self.calibration, 'must be a Calibration')
        self.mcu   # noqa: B018  (validates the MCU's share, with the firmware's ranges)

    @property
    def mcu(self):
        """The `McuConfig` that SET_CONFIG sends."""
        return McuConfig.from_si(
            watchdog_timeout=self.watchdog_timeout, duty_cap=self.duty_max,
            thermal_limit=self.thermal_limit, feedback_rate=self.feedback_rate,
            pot_open_below=self.pot_open_below,
            pot_shorted_above=self.pot_shorted_above)


@dataclass(frozen=True)
class ServoSample:
    """One FEEDBACK frame as the node publishes it (or the loss of the link)."""

    time: float              # host clock (s) when the frame arrived
    pot_counts: int          # raw potentiometer counts, 0..pot_full_scale
    position: float          # rad, calibrated (NaN if not calibrated)
    velocity: float          # rad/s, low-passed difference of the angle (NaN likewise)
    duty_applied: float      # duty the MCU applies now, [0, 1]
    duty_commanded: float    # last duty given to `command`, [0, 1]
    supply_voltage: float    # V
    heater_enabled: bool     # heating allowed now: enabled, fresh feedback, no latched fault
    # FaultFlags: the MCU's, with WATCHDOG_TRIPPED for a stale command, LINK_LOST for a loss.
    fault_flags: int
    thermal_load: float      # fraction of the MCU's thermal budget used, 1 = spent
    feedback: Feedback = None  # the frame; None for the LINK_LOST sample
    pot_full_scale: int = ADC_FULL_SCALE


def _percentile(values, q):
    if not values:
        return math.nan
    values = sorted(values)
    return values[min(len(values) - 1, max(0, int(round(q / 100.0 * (len(values) - 1)))))]


def _after(seq, reference):
    """Tell whether 16-bit sequence number ``seq`` comes after ``reference``."""
    return 0 < ((seq - reference) & 0xFFFF) < 0x8000


class HardwareLink:
    """The connection state machine of one servo (see the module docstring).

    ``on_sample(ServoSample)`` is called from the reader thread for every FEEDBACK frame and
    once when the link is lost; ``on_event(level, text)`` (level 'info', 'warn' or 'error')
    tells what happened. Every public method is thread-safe.
    """

    def __init__(self, config, on_sample=None, on_event=None, clock=time.monotonic,
                 open_link=None):
        self.config = config
        self.clock = clock
        self._on_sample = on_sample
        self._on_event = on_event
        self._open_link = open_link or (
            lambda port, baud: McuLink.open(port, baudrate=baud, clock=clock))
        self._lock = threading.RLock()      # guards the McuLink and the session state
        self._stats_lock = threading.Lock()
        self._stop = threading.Event()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._thread = None
        self._failed = None
        self._link = None
        self._fd = None
        self._outbox = []                   # samples to hand over once the lock is free
        self._hello = None
        self._allowed = False               # enable() called and not undone
        self._command = (0.0, None)         # (duty, host time received)
        self._commands = 0
        self._command_stale = False
        self._reset_session()
        self._sessions = 0
        self._lost_at = None
        self._retry_at = 0.0
        self._backoff = config.backoff_min
        self._port_waiting_noted = False
        self._counts = collections.Counter()
        self._retired = collections.Counter()
        self._latencies = collections.deque(maxlen=LATENCY_WINDOW)
        self._latency_seen = 0
        self._frame_times = collections.deque(maxlen=4 * FEEDBACK_RATE_MAX_HZ)
        self._last_feedback = None
        self._last_error = ''
        self._opened_at = -math.inf

    def _reset_session(self):
        self._session = False
        self._enabled = False
        self._fresh_since = None   # host time of the first fresh frame since enabling
        self._gate_seq = None      # MCU seq of the last ACK: older frames are old news
        self._last_rx = self._last_tx = -math.inf
        self._duty_sent = None
        self._next_retry = 0.0
        self._refusal = None
        self._prev_angle = None
        self._velocity = 0.0
        self._faults = 0
        self._position = math.nan

    # ---- the lifecycle calls

    @property
    def state(self):
        if self._failed is not None:
            return LinkState.FAILED
        if self._link is None:
            return LinkState.CLOSED if self._thread is None else LinkState.WAITING_FOR_PORT
        if not self._session:
            return LinkState.HANDSHAKING
        return LinkState.ENABLED if self._enabled else LinkState.CONNECTED

    @property
    def hello(self):
        """The `HelloAck` of the latest handshake (None before the first)."""
        return self._hello

    @property
    def heating_allowed(self):
        return self._allowed

    def open(self):
        """Open the port, shake hands and configure the MCU; start the reader thread.

        Returns the `HelloAck`. Raises `LinkDownError` (no port), `LinkTimeoutError` (no
        answer within ``handshake_timeout``), `VersionMismatchError` or `CommandRefusedError`.
        """
        if self._thread is not None:
            raise LinkError(f'serial link {self.config.port} is already open')
        link = self._open_link(self.config.port, self.config.baud)
        try:
            with self._lock:
                self._attach(link)
                hello = self._start_session(link, self.config.handshake_timeout)
        except BaseException:
            with self._lock:
                self._detach()
            raise
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name='serial-link', daemon=True)
        self._thread.start()
        return hello

    def enable(self):
        """Allow heating: clear the faults whose cause is gone and enable the heater.

        Raises `NotCalibratedError`, `LinkNotReadyError` (no session now) or
        `CommandRefusedError` (a latched fault persists). Heating then waits for fresh
        feedback; after a reconnection the link enables the heater again by itself.
        """
        if not self.config.calibration.is_calibrated:
            raise NotCalibratedError(self.config.calibration)
        with self._locked():
            if not self._session:
                raise LinkNotReadyError(self.config.port, self.state)
            self._ask(self._link, self._link.clear_fault)
            self._enable(self._link, self.clock(), check=True)
            self._allowed = True
        self._wake()

    def disable(self):
        """Heater off first: stop heating, send SET_DUTY 0, then SET_ENABLE 0 (ACKed).

        Returns True if the MCU confirmed, False if it could not be told (no port, no answer:
        then its watchdog cuts the heater within ``watchdog_timeout``).
        """
        self._allowed = False   # before the lock: the reader thread sends no more heat
        self._command = (0.0, None)
        try:
            with self._locked():
                self._enabled = False
                self._fresh_since = None
                if self._link is None:
                    return False
                return self._heater_off(self._link, wait=True)
        except LinkError as error:
            self._note_error(error)
            return False

    def close(self):
        """Heater off first (`disable`), then stop the reader thread and close the port."""
        confirmed = self.disable()
        self._stop.set()
        self._wake()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(LOCK_TIMEOUT)
        self._thread = None
        with self._lock:
            self._detach()
        fds, self._wake_r, self._wake_w = (self._wake_r, self._wake_w), None, None
        for fd in fds:
            if fd is not None:
                os.close(fd)
        return confirmed

    def command(self, duty, now=None):
        """Take a heater command, a duty in [0, 1]; `CommandError` if not finite or outside."""
        duty_to_counts(duty)
        self._command = (float(duty), self.clock() if now is None else now)
        self._commands += 1
        self._wake()

    @property
    def serial_latency(self):
        """s the serial link adds between a measurement and the heater, at most.

        A FEEDBACK frame's transit (its first copy), the wait for SET_DUTY's spacing, and
        SET_DUTY's transit; the host's share (the ROS graph) is the node's to add.
        """
        byte_time = BITS_PER_BYTE / self.config.baud
        return (Feedback.wire_size() + SetDuty.wire_size()) * byte_time + self._min_spacing()

    def set_config(self, config):
        """Take a new `HardwareLinkConfig` now; MCU settings are sent again if they changed."""
        self.config = config
        self._wake()

    # ---- statistics

    def health(self):
        """Return a `LinkHealth` snapshot."""
        now = self.clock()
        link = self._link
        counts = collections.Counter(self._retired)
        if link is not None:
            counts.update(self._link_counts(link))
        with self._stats_lock:
            latencies = list(self._latencies)
            times = list(self._frame_times)
            last = self._last_feedback
        # Over the last second, or since the port opened if that is more recent.
        start = max(now - RATE_WINDOW, self._opened_at)
        frames_in_window = sum(1 for t in times if t > start)
        rate = frames_in_window / (now - start) if now > start else 0.0
        hello = self._hello
        duty, t = self._command
        return LinkHealth(
            state=self.state, port=self.config.port,
            firmware=hello.firmware if hello is not None else '',
            frame_rate=rate,
            feedback_frames=counts['feedback_frames'], lost_frames=counts['lost_frames'],
            crc_errors=counts['crc_errors'], framing_errors=counts['framing_errors'],
            format_errors=counts['format_errors'],
            mcu_rx_errors=last.rx_errors if last is not None else 0,
            sessions=self._sessions, reconnects=max(0, self._sessions - 1),
            link_losses=self._counts['link_losses'], port_failures=self._counts['port_failures'],
            mcu_resets=self._counts['mcu_resets'], watchdog_trips=self._counts['watchdog_trips'],
            outage_watchdog_trips=self._counts['outage_watchdog_trips'],
            stale_frames=counts['stale_frames'],
            stale_feedback=counts['stale_feedback'] + self._counts['stale_feedback'],
            feedback_age=link.feedback_age if link is not None else math.nan,
            command_timeouts=self._counts['command_timeouts'], commands=self._commands,
            command_age=now - t if t is not None else math.inf,
            latency_last=latencies[-1] if latencies else math.nan,
            latency_median=_percentile(latencies, 50), latency_p99=_percentile(latencies, 99),
            latency_max=max(latencies) if latencies else math.nan,
            latency_samples=len(latencies),
            thermal_load=last.thermal_fraction if last is not None else math.nan,
            fault_flags=last.faults if last is not None else 0,
            duty_applied=last.duty if last is not None else 0.0, duty_commanded=duty,
            supply_voltage=(hello.supply_volts(last.supply_counts)
                            if last is not None and hello is not None else math.nan),
            position=self._position, heating_allowed=self._allowed,
            heater_enabled=self._heating_ok(), last_error=self._last_error)

    @staticmethod
    def _link_counts(link):
        d = link.stats.decoder
        return {'feedback_frames': link.stats.feedback_frames,
                'lost_frames': link.stats.lost_frames, 'stale_frames': link.stats.stale_frames,
                'stale_feedback': link.stats.stale_feedback, 'crc_errors': d.crc_errors,
                'framing_errors': d.framing_errors, 'format_errors': d.format_errors}

    # ---- the reader thread

    def _run(self):
        try:
            while not self._stop.is_set():
                try:
                    if self._link is None:
                        self._reopen_step()
                    elif not self._session:
                        self._session_step()
                    else:
                        self._serve_step()
                except LinkDownError as error:
                    self._drop_port(error)
                except (LinkError, ProtocolError) as error:   # an ACK timed out, a refusal
                    with self._lock:
                        self._lose_session(str(error))
                self._flush()
        except Exception as error:
            # A bug, not a link fault: heater off (the MCU's watchdog backs this up), then say.
            self._failed = error
            self._allowed = False
            with self._lock:
                if self._link is not None:
                    self._heater_off(self._link, wait=False)
            self._event('error', f'serial link thread stopped: {error!r}; heater off')
            raise

    def _reopen_step(self):
        now = self.clock()
        if now < self._retry_at:
            self._stop.wait(self._retry_at - now)
            return
        try:
            link = self._open_link(self.config.port, self.config.baud)
        except LinkDownError as error:
            self._retry_at = now + self._backoff
            self._backoff = min(2.0 * self._backoff, self.config.backoff_max)
            if not self._port_waiting_noted:
                self._port_waiting_noted = True
                self._event('warn', f'{error}; retrying every {self.config.backoff_max:g} s '
                                    'at most')
            return
        with self._lock:
            self._attach(link)

    def _session_step(self):
        with self._lock:
            link = self._link
            remaining = self._handshake_deadline - self.clock()
            if remaining <= 0.0:
                raise LinkDownError(self.config.port, 'no HELLO_ACK within '
                                    f'{self.config.handshake_timeout:g} s; reopening the port')
            try:
                self._start_session(link, min(HANDSHAKE_SLICE, remaining))
            except LinkTimeoutError:
                return
            except ProtocolError as error:   # another version, or SET_CONFIG refused
                if str(error) != self._last_error:   # say it once, not at every retry
                    self._event('error', f'{error}; retrying every '
                                         f'{self.config.backoff_max:g} s')
                self._drop_port(error)
                self._retry_at = self.clock() + self.config.backoff_max

    def _serve_step(self):
        now = self.clock()
        readable = self._wait(self._deadline(now) - now)
        with self._lock:
            link = self._link
            if link is None or not self._session:
                return
            before = link.stats.decoder.bytes
            frames = link.poll(0.0)
            if readable and not frames and link.stats.decoder.bytes == before:
                # A readable port with nothing to read: a vanished device (EIO) shows here.
                frames = link.poll(0.001)
            now = self.clock()
            self._note_latency(link)
            for frame in frames:
                if isinstance(frame, Feedback):
                    self._take_feedback(link, frame, now)
                    if not self._session:
                        return
            if now - self._last_rx > self.config.feedback_timeout:
                self._lose_session(f'no feedback for {1e3 * (now - self._last_rx):.0f} ms')
                return
            self._maintain(link, now)
            self._drive(link, now)

    def _wait(self, timeout):
        """Sleep until the port has data, a wake-up comes or ``timeout`` s pass."""
        if timeout <= 0.0:
            return False
        fds = [self._wake_r] if self._fd is None else [self._wake_r, self._fd]
        ready, _, _ = select.select(fds, [], [], timeout)
        if self._wake_r in ready:
            try:
                os.read(self._wake_r, 4096)
            except BlockingIOError:
                pass
        return self._fd is not None and self._fd in ready

    def _deadline(self, now):
        cfg = self.config
        deadline = min(now + 0.1, self._last_rx + cfg.feedback_timeout + 1e-4)
        if self._enabled:
            deadline = min(deadline, self._last_tx + self._keepalive())
            if self._duty_sent:
                _, t = self._command
                if t is not None:
                    deadline = min(deadline, t + cfg.command_timeout + 1e-4)
            if self._fresh_since is not None and self._effective_duty(now) != self._duty_sent:
                deadline = min(deadline, self._last_tx + self._min_spacing())
        return deadline

    def _keepalive(self):
        return self.config.watchdog_timeout / 4.0

    def _min_spacing(self):
        return 0.5 / self.config.feedback_rate

    # ---- session steps (the caller holds the lock)

    def _attach(self, link):
        self._link = link
        link.max_feedback_age = self.config.feedback_age
        try:
            self._fd = link.stream.fileno()
        except (AttributeError, OSError, ValueError):
            self._fd = None
        self._latency_seen = 0
        self._opened_at = self.clock()
        self._handshake_deadline = self._opened_at + self.config.handshake_timeout
        self._backoff = self.config.backoff_min
        self._port_waiting_noted = False

    def _detach(self):
        link, self._link, self._fd = self._link, None, None
        self._reset_session()
        if link is not None:
            self._retired.update(self._link_counts(link))
            link.close()

    def _start_session(self, link, handshake_timeout):
        hello = link.handshake(timeout=handshake_timeout, retry_interval=HELLO_INTERVAL)
        config = self.config
        self._ask(link, link.configure, config.mcu, check=True)
        self._note_outage_trip(link, hello)
        ack = self._ask(link, link.clear_fault)
        self._reset_session()
        self._hello = hello
        self._mcu_sent = config.mcu
        self._config_seen = config
        self._session = True
        self._gate_seq = ack.seq
        now = self.clock()
        self._last_rx = self._last_tx = now
        self._sessions += 1
        if self._sessions > 1:
            since = '' if self._lost_at is None else f' {now - self._lost_at:.2f} s after the loss'
            self._event('info', f'link back{since}: {hello.firmware} on {config.port}, reset '
                                f'cause {hello.reset_cause_flags.name}')
        self._lost_at = None
        if self._allowed:
            self._enable(link, now, check=False)
        return hello

    def _note_outage_trip(self, link, hello):
        """Count and say a watchdog trip that the MCU latched while the link was down.

        The CLEAR_FAULT that follows clears it, so this is the one look at it: the MCU's first
        FEEDBACK after the HELLO_ACK (waiting up to OUTAGE_LOOK s for it). Not at the first
        session: there was no outage of ours before it.
        """
        if self._sessions == 0:
            return
        frame = link.latest_feedback
        if frame is None or not seq_newer(frame.seq, hello.seq):
            frame = link.read_feedback(timeout=OUTAGE_LOOK)
        if frame is not None and frame.faults & _WATCHDOG and not self._faults & _WATCHDOG:
            self._counts['watchdog_trips'] += 1
            self._counts['outage_watchdog_trips'] += 1
            self._event('warn', 'MCU watchdog tripped during the link outage (heater cut by the '
                                'MCU); cleared at the reconnect')

    def _enable(self, link, now, check):
        ack = self._ask(link, link.set_enabled, True, check=check)
        if not ack.ok:
            if self._refusal != ack.result:
                self._event('warn', f'MCU refused to enable the heater: '
                                    f'{AckResult(ack.result).name}; retrying every '
                                    f'{RETRY_INTERVAL:g} s')
            self._refusal = ack.result
            self._next_retry = now + RETRY_INTERVAL
            return
        self._refusal = None
        self._enabled = True
        self._fresh_since = None
        self._gate_seq = ack.seq
        self._last_tx = now        # the MCU's watchdog starts now
        self._duty_sent = None

    def _take_feedback(self, link, frame, now):
        self._last_rx = now            # any valid frame shows the MCU alive
        if self._gate_seq is not None:
            if not _after(frame.seq, self._gate_seq):
                return                 # sent before our last command took effect
            self._gate_seq = None
        if not frame.status & StatusFlags.CONNECTED or frame.faults & _RESET:
            reset = bool(frame.faults & _RESET)
            self._lose_session('MCU reset' if reset else 'MCU dropped the session',
                               mcu_reset=reset)
            return
        latched = frame.faults & _LATCHED
        new = latched & ~self._faults
        if new:
            if new & _WATCHDOG:
                self._counts['watchdog_trips'] += 1
            lasting = new & ~_SELF_HEALING
            self._event('warn', 'MCU fault: ' + ', '.join(fault_names(new)) + '; heater cut'
                        + ('; activate again once its cause is gone' if lasting else ''))
        self._faults = frame.faults
        if self._enabled:
            if not frame.status & StatusFlags.ENABLED:
                self._enabled = False   # the MCU disabled it: enable again (_maintain)
                self._fresh_since = None
            elif latched:
                self._fresh_since = None
            elif self._fresh_since is None:
                self._fresh_since = now
        cfg = self.config
        position = cfg.calibration.angle(frame.pot_counts)
        self._position = position
        velocity = self._differentiate(frame.mcu_time_us, position)
        duty, t = self._command
        flags = frame.faults
        if self._allowed and t is not None and now - t > cfg.command_timeout:
            flags |= _WATCHDOG
        with self._stats_lock:
            self._frame_times.append(now)
            self._last_feedback = frame
        self._outbox.append(ServoSample(
            time=now, pot_counts=frame.pot_counts, position=position, velocity=velocity,
            duty_applied=frame.duty, duty_commanded=duty,
            supply_voltage=link.hello.supply_volts(frame.supply_counts),
            heater_enabled=self._heating_ok(), fault_flags=flags,
            thermal_load=frame.thermal_fraction, feedback=frame))

    def _differentiate(self, mcu_time_us, position):
        prev, self._prev_angle = self._prev_angle, (mcu_time_us, position)
        if not math.isfinite(position):
            return math.nan
        if prev is None:
            self._velocity = 0.0
            return 0.0
        dt = ((mcu_time_us - prev[0]) & 0xFFFFFFFF) * 1e-6
        if not 0.0 < dt <= VELOCITY_GAP:
            self._velocity = 0.0
            return 0.0
        raw = (position - prev[1]) / dt
        self._velocity += (raw - self._velocity) * dt / (self.config.velocity_filter + dt)
        return self._velocity

    def _maintain(self, link, now):
        """MCU settings changed, faults to clear, an enable to retry."""
        config = self.config
        if config is not self._config_seen:
            self._config_seen = config
            link.max_feedback_age = config.feedback_age
            if config.mcu != self._mcu_sent:
                self._ask(link, link.configure, config.mcu, check=True)
                self._mcu_sent = config.mcu
                self._event('info', f'MCU configuration updated: {config.mcu}')
        if now < self._next_retry:
            return
        if self._allowed and not self._enabled:
            self._ask(link, link.clear_fault)
            self._enable(link, now, check=False)
        elif self._enabled and self._faults & _SELF_HEALING:
            self._ask(link, link.clear_fault, self._faults & _SELF_HEALING)
            self._next_retry = now + RETRY_INTERVAL

    def _heating_ok(self):
        return (self._allowed and self._enabled and self._fresh_since is not None
                and not self._faults & _LATCHED)

    def _effective_duty(self, now):
        """Return the duty to send now: the command if every rule allows it, else 0."""
        cfg = self.config
        duty, t = self._command
        stale = t is not None and now - t > cfg.command_timeout
        if stale and not self._command_stale and self._allowed:
            self._counts['command_timeouts'] += 1
            self._event('warn', f'no heater command for {cfg.command_timeout:g} s: heater off')
        self._command_stale = stale
        if (not self._heating_ok() or t is None or stale or t < self._fresh_since
                or now - self._last_rx > cfg.feedback_timeout
                or not self._position <= cfg.position_max):
            return 0.0
        return duty

    def _drive(self, link, now):
        """Send SET_DUTY when the duty changes (0 at once) and as the watchdog's keepalive."""
        if not self._enabled:
            return
        duty = self._effective_duty(now)
        since = now - self._last_tx
        if ((duty != self._duty_sent and (duty == 0.0 or since >= self._min_spacing()))
                or since >= self._keepalive()):
            link.send_duty(duty)
            self._last_tx = now
            self._duty_sent = duty

    def _heater_off(self, link, wait):
        """SET_DUTY 0, then SET_ENABLE 0 (ACKed if ``wait``); False if the MCU was not told."""
        try:
            link.send_duty(0.0)
            self._duty_sent = 0.0
            if wait:
                # NOT_CONNECTED: the MCU lost the session (reset), so it is disabled already.
                result = self._ask(link, link.set_enabled, False).result
                return result in (AckResult.OK, AckResult.NOT_CONNECTED)
            link.send(SetEnable, enable=0)
            return True
        except LinkError as error:
            self._note_error(error)
            return False

    def _lose_session(self, reason, mcu_reset=False):
        """Feedback stopped or the MCU lost the session: heater off, then a new handshake."""
        was_up = self._session
        if self._link is not None:
            self._heater_off(self._link, wait=False)
        self._end_session(reason, was_up, 'mcu_resets' if mcu_reset else 'link_losses',
                          'reconnecting')
        self._handshake_deadline = self.clock() + self.config.handshake_timeout

    def _drop_port(self, error):
        with self._lock:
            was_up = self._session
            self._detach()
            self._note_error(error)
            self._retry_at = self.clock() + self.config.backoff_min
            self._backoff = self.config.backoff_min
            self._end_session(str(error), was_up, 'port_failures', 'reopening the port')

    def _end_session(self, reason, was_up, counter, then):
        last = self._last_feedback
        if was_up:
            self._counts[counter] += 1
            self._lost_at = self.clock()
            self._event('warn', f'{reason}: heater off, {then}')
            if last is not None:
                duty, _ = self._command
                # duty_applied 0: the MCU took the SET_DUTY 0 just sent, or its watchdog cuts
                # within watchdog_timeout.
                self._outbox.append(ServoSample(
                    time=self.clock(), pot_counts=last.pot_counts,
                    position=self.config.calibration.angle(last.pot_counts),
                    velocity=math.nan, duty_applied=0.0, duty_commanded=duty,
                    supply_voltage=self._hello.supply_volts(last.supply_counts),
                    heater_enabled=False,
                    fault_flags=last.faults | _LINK_LOST, thermal_load=last.thermal_fraction))
        self._session = False
        self._enabled = False
        self._fresh_since = None
        self._prev_angle = None

    # ---- helpers

    def _ask(self, link, request, *args, check=False):
        """Send an ACKed request (McuLink.configure, set_enabled, clear_fault); return the ACK.

        Each try waits less than half the watchdog timeout and SET_DUTY goes out again between
        tries, so that a lost ACK cannot trip the watchdog of an enabled MCU.
        """
        timeout = min(0.25, max(0.005, self.config.watchdog_timeout / 2.0))
        for attempt in range(ACK_TRIES):
            try:
                return request(*args, timeout=timeout, retries=0, check=check)
            except LinkTimeoutError:
                if attempt == ACK_TRIES - 1:
                    raise
                if self._enabled:
                    link.send_duty(self._duty_sent or 0.0)
                    self._last_tx = self.clock()

    @contextlib.contextmanager
    def _locked(self):
        """Hold the port lock for a lifecycle call; `LinkError` if the reader keeps it."""
        if not self._lock.acquire(timeout=LOCK_TIMEOUT):
            raise LinkError(f'serial link {self.config.port} is busy')
        try:
            yield
        finally:
            self._lock.release()

    def _note_latency(self, link):
        n = link.stats.latency_samples
        if n != self._latency_seen:
            self._latency_seen = n
            with self._stats_lock:
                self._latencies.append(link.stats.latency_last)

    def _note_error(self, error):
        self._last_error = str(error)

    def _flush(self):
        samples, self._outbox = self._outbox, []
        if self._on_sample is None:
            return
        for sample in samples:
            # Judged fresh when it arrived; a host that stalled since (between the read and
            # here) would hand it over old: look again.
            if (sample.feedback is not None
                    and self.clock() - sample.time > self.config.feedback_age):
                self._counts['stale_feedback'] += 1
                continue
            self._on_sample(sample)

    def _event(self, level, text):
        if self._on_event is not None:
            self._on_event(level, text)

    def _wake(self):
        if self._wake_w is None:
            return
        try:
            os.write(self._wake_w, b'\x00')
        except (BlockingIOError, OSError):
            pass
