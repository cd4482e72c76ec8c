"""The host's side of one microcontroller's serial link: connect, keep the session up, gate
the heaters.

`HardwareLink` is what the ``hardware_interface`` node drives, without ROS. `open` opens the
port and shakes hands (firmware/PROTOCOL.md, session steps 1-3); a reader thread then turns
each FEEDBACK frame into `ServoSample`s, forwards heater commands as SET_DUTY and keeps the
session alive by itself: a port that fails is reopened with exponential backoff, and a session
that stops answering (no feedback within ``feedback_timeout``) or that the MCU lost (a reset)
starts again with a new handshake. Nothing needs a restart.

One board, one or more heater channels (protocol version 4). Without ``joints`` the link
drives channel 0 with the config's own per-channel fields (the single-joint form); with
``joints`` (one `ChannelConfig` each) joint i is channel i, and the MCU's HELLO_ACK must count
at least that many channels. A board of one channel speaks SET_DUTY / FEEDBACK, one of 2-6
SET_DUTY_N / FEEDBACK_N (`McuLink` picks the frames); channels the host does not use get duty
0 and their faults are ignored. The session, the enable and the feedback timeout are the
board's: a lost link turns every heater off at once. Everything else is per channel: the
calibration, the limits, the command timeout, the MCU's watchdog, duty cap, thermal budget and
pot thresholds (SET_CONFIG_N), and the latched faults, which cut their own channel only.

The heater rules, on top of the MCU's own, for each channel:

- heater off first: `disable` and `close` send duty 0 and SET_ENABLE 0 before anything
  else, and so does the reader thread the moment feedback stops;
- never heat before fresh feedback: after every start of a session, every enable and every
  latched fault the duty stays 0 until a FEEDBACK frame sent after the enable shows the heater
  enabled and the channel free of latched faults, and until a heater command arrives after
  that frame;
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
from dataclasses import dataclass, fields
import math
import os
import select
import threading
import time

from bowden_servo_ros.core.link.calibration import Calibration, NotCalibratedError
from bowden_servo_ros.core.errors import LinkError, ParameterError, ProtocolError
from bowden_servo_ros.core.link.link_health import (
    ChannelHealth, fault_names, LinkHealth, LinkState)
from bowden_servo_ros.core.link.mcu_link import (
    channel_readings, duty_frame_sizes, is_feedback, McuLink, seq_newer)
from bowden_servo_ros.core.link.protocol import (
    ADC_FULL_SCALE, AckResult, BAUD_RATE, BITS_PER_BYTE, DEFAULT_FEEDBACK_RATE_HZ,
    duty_to_counts, FaultFlags, FEEDBACK_RATE_MAX_HZ, FEEDBACK_RATE_MIN_HZ,
    LATCHED_FAULTS, LinkDownError, LinkTimeoutError, McuConfig, SetEnable, StatusFlags,
    THERMAL_LIMIT_CEILING_DK, WATCHDOG_CEILING_MS,
)

HANDSHAKE_SLICE = 0.3       # s: one reconnect attempt holds the port this long at most
HELLO_INTERVAL = 0.1        # s between HELLOs (PROTOCOL.md, session step 1)
RETRY_INTERVAL = 1.0        # s between attempts to clear a fault or to enable again
ACK_TRIES = 3               # an ACKed command is sent this many times before giving up
ACK_PATIENCE = 0.25         # s an ACK is waited for at most (less while the heater is enabled)
LOCK_TIMEOUT = 3.0          # s a lifecycle call waits for the reader thread to let go
LATENCY_WINDOW = 2000       # round-trip samples kept for the median and p99
RATE_WINDOW = 1.0           # s over which the feedback rate is counted
VELOCITY_GAP = 0.1          # s: a longer gap between frames restarts the velocity estimate
OUTAGE_LOOK = 0.1           # s a reconnect waits for the MCU's first FEEDBACK, at most
MAX_CHANNELS = 6            # heater channels one ATmega328P drives (protocol version 4)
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


class ChannelCountError(ProtocolError):
    """The MCU drives fewer heater channels than the host has joints for."""

    def __init__(self, port, joints, channels, firmware):
        self.joints = joints
        self.channels = channels
        super().__init__(f'{firmware!r} on {port} drives {channels} heater channel(s), but '
                         f'{len(joints)} joints are configured ({", ".join(joints)}): give the '
                         f'board at most {channels} joints, or flash firmware with more '
                         'channels')


@dataclass(frozen=True)
class ChannelConfig:
    """One heater channel (one joint); times in s, duty as a fraction, angles in rad."""

    joint: str = ''                      # the joint's name ('' in the single-joint form)
    command_timeout: float = 0.1         # s: an older heater command becomes duty 0
    watchdog_timeout: float = 0.1        # s, MCU: longest gap between duties for the channel
    duty_max: float = 1.0                # MCU: largest duty applied
    thermal_limit: float = THERMAL_LIMIT_CEILING  # K, MCU: limit of the wire's modelled rise
    pot_open_below: int = 16             # MCU: counts, POT_OPEN below
    pot_shorted_above: int = 4079        # MCU: counts, POT_SHORTED above
    position_min: float = -0.87          # rad, plausible range (diagnostics) ...
    position_max: float = 0.87           # rad, ... and no heating above it
    velocity_filter: float = 0.02        # s, low-pass time constant of the velocity estimate
    calibration: Calibration = Calibration()

    def __post_init__(self):
        if not isinstance(self.joint, str):
            raise ParameterError('joint', self.joint, 'must be a name')
        for name in ('command_timeout', 'watchdog_timeout'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ParameterError(name, value, 'must be > 0 s')
            if not value <= HOST_TIMEOUT_CEILING:
                raise ParameterError(name, value, f'must be at most {HOST_TIMEOUT_CEILING:g} s, '
                                     "the firmware's watchdog ceiling: a longer wait is no "
                                     'protection')
        if not self.watchdog_timeout >= 0.01:
            raise ParameterError('watchdog_timeout', self.watchdog_timeout, 'must be >= 0.01 s')
        if not (math.isfinite(self.duty_max) and 0.0 <= self.duty_max <= 1.0):
            raise ParameterError('duty_max', self.duty_max, 'must be in [0, 1]')
        if not 1.0 <= self.thermal_limit <= THERMAL_LIMIT_CEILING:
            raise ParameterError('thermal_limit', self.thermal_limit,
                                 f'must be in [1, {THERMAL_LIMIT_CEILING:g}] K: the firmware '
                                 'ceiling, which the host can only make stricter')
        if not (math.isfinite(self.position_min) and math.isfinite(self.position_max)
                and self.position_min < self.position_max):
            raise ParameterError('position_max', self.position_max, 'must exceed position_min')
        if not (math.isfinite(self.velocity_filter) and self.velocity_filter >= 0.0):
            raise ParameterError('velocity_filter', self.velocity_filter, 'must be >= 0 s')
        if not isinstance(self.calibration, Calibration):
            raise ParameterError('calibration', self.calibration, 'must be a Calibration')
        self.mcu(DEFAULT_FEEDBACK_RATE_HZ)   # the MCU's share, with the firmware's ranges

    def mcu(self, feedback_rate):
        """The channel's `McuConfig` (SET_CONFIG / SET_CONFIG_N) at the board's rate (Hz)."""
        return McuConfig.from_si(
            watchdog_timeout=self.watchdog_timeout, duty_cap=self.duty_max,
            thermal_limit=self.thermal_limit, feedback_rate=feedback_rate,
            pot_open_below=self.pot_open_below,
            pot_shorted_above=self.pot_shorted_above)


_CHANNEL_FIELDS = tuple(f.name for f in fields(ChannelConfig) if f.name != 'joint')


@dataclass(frozen=True)
class HardwareLinkConfig:
    """Everything `HardwareLink` needs; times in s, duty as a fraction, angles in rad.

    The per-channel fields (command_timeout ... calibration, as `ChannelConfig`) are the one
    channel's when ``joints`` is empty; with ``joints`` (a tuple of `ChannelConfig`, joint i
    on channel i) each joint has its own and these are only the shared defaults they came
    from.
    """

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
    joints: tuple = ()                   # ChannelConfig per joint; () = the single channel

    def __post_init__(self):
        if not (isinstance(self.port, str) and self.port):
            raise ParameterError('port', self.port, 'must be a device path')
        rate = self.feedback_rate
        if not (FEEDBACK_RATE_MIN_HZ <= rate <= FEEDBACK_RATE_MAX_HZ and rate == round(rate)):
            raise ParameterError('feedback_rate', rate, f'must be a whole number of Hz in '
                                 f'[{FEEDBACK_RATE_MIN_HZ}, {FEEDBACK_RATE_MAX_HZ}]')
        for name in ('handshake_timeout', 'backoff_min'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ParameterError(name, value, 'must be > 0 s')
        if not self.feedback_timeout <= HOST_TIMEOUT_CEILING:
            raise ParameterError('feedback_timeout', self.feedback_timeout,
                                 f'must be at most {HOST_TIMEOUT_CEILING:g} s, the firmware\'s '
                                 'watchdog ceiling: a longer wait is no protection')
        shared = ChannelConfig(**{name: getattr(self, name) for name in _CHANNEL_FIELDS})
        if not self.feedback_timeout >= 2.0 / rate:
            raise ParameterError('feedback_timeout', self.feedback_timeout,
                                 f'must be at least two feedback periods ({2.0 / rate:g} s)')
        if not 2.0 / rate <= self.feedback_age <= self.feedback_timeout:
            raise ParameterError('feedback_age', self.feedback_age,
                                 f'must be at least two feedback periods ({2.0 / rate:g} s) '
                                 'and at most the feedback timeout')
        if not (math.isfinite(self.backoff_max) and self.backoff_max >= self.backoff_min):
            raise ParameterError('backoff_max', self.backoff_max, 'must be >= backoff_min')
        joints = self.joints
        if not (isinstance(joints, tuple)
                and all(isinstance(j, ChannelConfig) for j in joints)):
            raise ParameterError('joints', joints, 'must be a tuple of ChannelConfig')
        names = [j.joint for j in joints]
        if len(joints) > MAX_CHANNELS:
            raise ParameterError('joints', names, f'one MCU drives at most {MAX_CHANNELS} '
                                 'channels: split the joints over several boards')
        if len(set(names)) != len(names) or not all(names):
            raise ParameterError('joints', names, 'each joint needs a name of its own')
        # Cached: the reader thread asks for these at every frame.
        object.__setattr__(self, '_channels', joints or (shared,))
        object.__setattr__(self, '_mcu', tuple(c.mcu(rate) for c in self._channels))

    @property
    def channels(self):
        """The `ChannelConfig` of each channel the host drives, channel 0 first."""
        return self._channels

    @property
    def mcu(self):
        """The `McuConfig` that SET_CONFIG sends (channel 0's)."""
        return self._mcu[0]

    @property
    def channel_mcu(self):
        """The `McuConfig` of each channel, in channel order."""
        return self._mcu

    @property
    def watchdog_shortest(self):
        """s, the shortest MCU watchdog of the channels: the keepalive follows it."""
        return min(c.watchdog_timeout for c in self._channels)


@dataclass(frozen=True)
class ServoSample:
    """One channel of one FEEDBACK frame as the node publishes it (or the loss of the link)."""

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
    feedback: object = None  # the frame (Feedback or FeedbackN); None for the LINK_LOST sample
    pot_full_scale: int = ADC_FULL_SCALE
    channel: int = 0         # the heater channel on the MCU (joint i is channel i)


def _percentile(values, q):
    if not values:
        return math.nan
    values = sorted(values)
    return values[min(len(values) - 1, max(0, int(round(q / 100.0 * (len(values) - 1)))))]


def _after(seq, reference):
    """Tell whether 16-bit sequence number ``seq`` comes after ``reference``."""
    return 0 < ((seq - reference) & 0xFFFF) < 0x8000


class _Channel:
    """The host's state of one heater channel."""

    def __init__(self, index):
        self.index = index
        self.command = (0.0, None)     # (duty, host time received)
        self.commands = 0
        self.command_stale = False
        self.command_timeouts = 0
        self.watchdog_trips = 0
        self.last = None               # the channel's latest reading (ChannelReading)
        self.reset()

    def reset(self):
        """A new session: no fresh feedback, no faults known, velocity from scratch."""
        self.fresh_since = None    # host time of the first fresh frame since enabling
        self.prev_angle = None
        self.velocity = 0.0
        self.faults = 0
        self.position = math.nan
        self.next_clear = 0.0


class HardwareLink:
    """The connection state machine of one MCU (see the module docstring).

    ``on_sample`` is called from the reader thread for every FEEDBACK frame and once when the
    link is lost: with a `ServoSample` in the single-joint form (no ``joints``), with a tuple
    of them, one per joint in order, otherwise. ``on_event(level, text)`` (level 'info',
    'warn' or 'error') tells what happened. Every public method is thread-safe.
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
        self._channels = [_Channel(i) for i in range(len(config.channels))]
        self._commands = 0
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
        self._gate_seq = None      # MCU seq of the last ACK: older frames are old news
        self._last_rx = self._last_tx = -math.inf
        self._duty_sent = None     # tuple of the duties last sent, per channel
        self._next_retry = 0.0
        self._refusal = None
        for channel in self._channels:
            channel.reset()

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

    @property
    def joint_form(self):
        """True with ``joints`` (samples come as tuples), False in the single-joint form."""
        return bool(self.config.joints)

    def open(self):
        """Open the port, shake hands and configure the MCU; start the reader thread.

        Returns the `HelloAck`. Raises `LinkDownError` (no port), `LinkTimeoutError` (no
        answer within ``handshake_timeout``), `VersionMismatchError`, `ChannelCountError` (the
        board has fewer channels than joints) or `CommandRefusedError`.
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
        """Allow heating: clear the faults whose cause is gone and enable the heaters.

        Raises `NotCalibratedError` (any channel), `LinkNotReadyError` (no session now) or
        `CommandRefusedError` (a latched fault persists; with several channels only a reset
        not yet cleared refuses, a channel's own fault keeps that channel cut). Heating then
        waits for fresh feedback; after a reconnection the link enables them again by itself.
        """
        for channel in self.config.channels:
            if not channel.calibration.is_calibrated:
                raise NotCalibratedError(channel.calibration)
        with self._locked():
            if not self._session:
                raise LinkNotReadyError(self.config.port, self.state)
            self._ask(self._link, self._link.clear_fault)
            self._enable(self._link, self.clock(), check=True)
            self._allowed = True
        self._wake()

    def disable(self):
        """Heater off first: stop heating, send duty 0, then SET_ENABLE 0 (ACKed).

        Returns True if the MCU confirmed, False if it could not be told (no port, no answer:
        then its watchdog cuts the heaters within ``watchdog_timeout``).
        """
        self._allowed = False   # before the lock: the reader thread sends no more heat
        for channel in self._channels:
            channel.command = (0.0, None)
        try:
            with self._locked():
                self._enabled = False
                for channel in self._channels:
                    channel.fresh_since = None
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

    def command(self, duty, now=None, channel=0):
        """Take a heater command for ``channel``, a duty in [0, 1]; `CommandError` if not
        finite or outside."""
        duty_to_counts(duty)
        self._channels[channel].command = (float(duty), self.clock() if now is None else now)
        self._channels[channel].commands += 1
        self._commands += 1
        self._wake()

    def command_channels(self, duties, now=None):
        """Take heater commands for several channels at once: {channel: duty}.

        Every duty is checked first (`CommandError`), so that none is taken if one is bad.
        """
        for duty in duties.values():
            duty_to_counts(duty)
        now = self.clock() if now is None else now
        for index, duty in duties.items():
            channel = self._channels[index]
            channel.command = (float(duty), now)
            channel.commands += 1
        self._commands += 1
        self._wake()

    @property
    def serial_latency(self):
        """s the serial link adds between a measurement and the heater, at most.

        A FEEDBACK frame's transit, the wait for SET_DUTY's spacing, and SET_DUTY's transit
        (its first copy); the host's share (the ROS graph) is the node's to add.
        """
        hello = self._hello
        channels = getattr(hello, 'channels', 1) if hello is not None else len(
            self._channels)
        feedback, duty = duty_frame_sizes(channels)
        byte_time = BITS_PER_BYTE / self.config.baud
        return (feedback + duty) * byte_time + self._min_spacing()

    def set_config(self, config):
        """Take a new `HardwareLinkConfig` now; MCU settings are sent again if they changed.

        The joints cannot change (the node's ``joints`` is read-only).
        """
        if len(config.channels) != len(self._channels):
            raise ParameterError('joints', [c.joint for c in config.channels],
                                 'cannot change while the link is open')
        self.config = config
        self._wake()

    # ---- statistics

    def health(self):
        """Return a `LinkHealth` snapshot (channel 0 in its single fields, and every channel
        in ``channels``)."""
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
        supply = (hello.supply_volts(last.supply_counts)
                  if last is not None and hello is not None else math.nan)
        channels = tuple(self._channel_health(c, cfg, now)
                         for c, cfg in zip(self._channels, self.config.channels))
        first = channels[0]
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
            command_timeouts=first.command_timeouts, commands=self._commands,
            command_age=first.command_age,
            latency_last=latencies[-1] if latencies else math.nan,
            latency_median=_percentile(latencies, 50), latency_p99=_percentile(latencies, 99),
            latency_max=max(latencies) if latencies else math.nan,
            latency_samples=len(latencies),
            thermal_load=first.thermal_load, fault_flags=first.fault_flags,
            duty_applied=first.duty_applied, duty_commanded=first.duty_commanded,
            supply_voltage=supply, position=first.position, heating_allowed=self._allowed,
            heater_enabled=first.heater_enabled, last_error=self._last_error,
            fec_corrected=counts['fec_corrected'],
            mcu_channels=getattr(hello, 'channels', 1) if hello is not None else 0,
            channels=channels)

    def _channel_health(self, channel, cfg, now):
        duty, t = channel.command
        last = channel.last
        return ChannelHealth(
            index=channel.index, joint=cfg.joint,
            fault_flags=last.faults if last is not None else 0,
            thermal_load=last.thermal_fraction if last is not None else math.nan,
            duty_applied=last.duty if last is not None else 0.0, duty_commanded=duty,
            pot_counts=last.pot_counts if last is not None else 0,
            position=channel.position, heater_enabled=self._heating_ok(channel),
            commands=channel.commands, command_timeouts=channel.command_timeouts,
            command_age=now - t if t is not None else math.inf,
            watchdog_trips=channel.watchdog_trips)

    @staticmethod
    def _link_counts(link):
        d = link.stats.decoder
        return {'feedback_frames': link.stats.feedback_frames,
                'lost_frames': link.stats.lost_frames, 'stale_frames': link.stats.stale_frames,
                'stale_feedback': link.stats.stale_feedback, 'crc_errors': d.crc_errors,
                'framing_errors': d.framing_errors, 'format_errors': d.format_errors,
                'fec_corrected': getattr(d, 'fec_corrected', 0)}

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
            except ProtocolError as error:   # another version, too few channels, a refusal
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
                if is_feedback(frame):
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
            sent = self._duty_sent or ()
            for channel, ch_cfg, duty in zip(self._channels, cfg.channels, sent):
                _, t = channel.command
                if duty and t is not None:
                    deadline = min(deadline, t + ch_cfg.command_timeout + 1e-4)
            if self._duty_sent is not None and self._effective_duties(now) != self._duty_sent:
                deadline = min(deadline, self._last_tx + self._min_spacing())
        return deadline

    def _keepalive(self):
        return self.config.watchdog_shortest / 4.0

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
        board = getattr(hello, 'channels', 1)
        if board < len(config.channels):
            raise ChannelCountError(config.port, [c.joint for c in config.channels], board,
                                    hello.firmware)
        self._configure(link, config)
        self._note_outage_trip(link, hello)
        ack = self._ask(link, link.clear_fault)
        self._reset_session()
        self._hello = hello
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

    def _configure(self, link, config, sent=None):
        """SET_CONFIG with channel 0's settings (every channel of the board takes them), then
        SET_CONFIG_N for each channel whose settings differ from those already there."""
        wanted = config.channel_mcu
        if sent is None or sent[0] != wanted[0]:
            self._ask(link, link.configure, wanted[0], check=True)
            sent = (wanted[0],) * len(wanted)
        for index, mcu in enumerate(wanted):
            if mcu != sent[index]:
                self._ask(link, link.configure, mcu, check=True, channel=index)
        self._mcu_sent = wanted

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
        if frame is None:
            return
        tripped = [c for c, reading in zip(self._channels, channel_readings(frame))
                   if reading.faults & _WATCHDOG and not c.faults & _WATCHDOG]
        if tripped:
            self._counts['watchdog_trips'] += 1
            self._counts['outage_watchdog_trips'] += 1
            for channel in tripped:
                channel.watchdog_trips += 1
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
        for channel in self._channels:
            channel.fresh_since = None
        self._gate_seq = ack.seq
        self._last_tx = now        # the MCU's watchdog starts now
        self._duty_sent = None

    def _name(self, channel):
        joint = self.config.channels[channel.index].joint
        return f'joint {joint!r} (channel {channel.index}): ' if joint else ''

    def _take_feedback(self, link, frame, now):
        self._last_rx = now            # any valid frame shows the MCU alive
        if self._gate_seq is not None:
            if not _after(frame.seq, self._gate_seq):
                return                 # sent before our last command took effect
            self._gate_seq = None
        readings = channel_readings(frame)
        reset = any(r.faults & _RESET for r in readings)
        if not frame.status & StatusFlags.CONNECTED or reset:
            self._lose_session('MCU reset' if reset else 'MCU dropped the session',
                               mcu_reset=reset)
            return
        board_enabled = bool(frame.status & StatusFlags.ENABLED)
        if self._enabled and not board_enabled:
            self._enabled = False      # the MCU disabled it: enable again (_maintain)
            for channel in self._channels:
                channel.fresh_since = None
        supply = link.hello.supply_volts(frame.supply_counts)
        with self._stats_lock:
            self._frame_times.append(now)
            self._last_feedback = frame
        samples = []
        for channel, cfg, reading in zip(self._channels, self.config.channels, readings):
            samples.append(self._take_channel(channel, cfg, reading, frame, now, supply))
        self._outbox.append(samples)

    def _take_channel(self, channel, cfg, reading, frame, now, supply):
        latched = reading.faults & _LATCHED
        new = latched & ~channel.faults
        if new:
            if new & _WATCHDOG:
                self._counts['watchdog_trips'] += 1
                channel.watchdog_trips += 1
            lasting = new & ~_SELF_HEALING
            self._event('warn', self._name(channel) + 'MCU fault: '
                        + ', '.join(fault_names(new)) + '; heater cut'
                        + ('; activate again once its cause is gone' if lasting else ''))
        channel.faults = reading.faults
        channel.last = reading
        if self._enabled:
            if latched:
                channel.fresh_since = None
            elif channel.fresh_since is None:
                channel.fresh_since = now
        position = cfg.calibration.angle(reading.pot_counts)
        channel.position = position
        velocity = self._differentiate(channel, cfg, frame.mcu_time_us, position)
        duty, t = channel.command
        flags = reading.faults
        if self._allowed and t is not None and now - t > cfg.command_timeout:
            flags |= _WATCHDOG
        return ServoSample(
            time=now, pot_counts=reading.pot_counts, position=position, velocity=velocity,
            duty_applied=reading.duty, duty_commanded=duty, supply_voltage=supply,
            heater_enabled=self._heating_ok(channel), fault_flags=flags,
            thermal_load=reading.thermal_fraction, feedback=frame, channel=channel.index)

    @staticmethod
    def _differentiate(channel, cfg, mcu_time_us, position):
        prev, channel.prev_angle = channel.prev_angle, (mcu_time_us, position)
        if not math.isfinite(position):
            return math.nan
        if prev is None:
            channel.velocity = 0.0
            return 0.0
        dt = ((mcu_time_us - prev[0]) & 0xFFFFFFFF) * 1e-6
        if not 0.0 < dt <= VELOCITY_GAP:
            channel.velocity = 0.0
            return 0.0
        raw = (position - prev[1]) / dt
        channel.velocity += (raw - channel.velocity) * dt / (cfg.velocity_filter + dt)
        return channel.velocity

    def _maintain(self, link, now):
        """MCU settings changed, faults to clear, an enable to retry."""
        config = self.config
        if config is not self._config_seen:
            self._config_seen = config
            link.max_feedback_age = config.feedback_age
            if config.channel_mcu != self._mcu_sent:
                self._configure(link, config, self._mcu_sent)
                self._event('info', f'MCU configuration updated: {config.mcu}'
                            if not config.joints else 'MCU configuration updated: '
                            + '; '.join(f'{c.joint}: {m}' for c, m in
                                        zip(config.channels, config.channel_mcu)))
        if now < self._next_retry:
            return
        if self._allowed and not self._enabled:
            self._ask(link, link.clear_fault)
            self._enable(link, now, check=False)
            return
        if not self._enabled:
            return
        several = link.channels > 1
        healing = [c for c in self._channels if c.faults & _SELF_HEALING and now >= c.next_clear]
        if not several and healing:
            self._ask(link, link.clear_fault, healing[0].faults & _SELF_HEALING)
            self._next_retry = now + RETRY_INTERVAL
            return
        for channel in healing:
            # CLEAR_FAULT_N: the other channels' latched faults stay as they are.
            self._ask(link, link.clear_fault, channel.faults & _SELF_HEALING,
                      channel=channel.index)
            channel.next_clear = now + RETRY_INTERVAL

    def _heating_ok(self, channel):
        return (self._allowed and self._enabled and channel.fresh_since is not None
                and not channel.faults & _LATCHED)

    def _effective_duties(self, now):
        """Return the duty to send now per channel: its command if every rule allows it,
        else 0."""
        feedback_fresh = now - self._last_rx <= self.config.feedback_timeout
        duties = []
        for channel, cfg in zip(self._channels, self.config.channels):
            duty, t = channel.command
            stale = t is not None and now - t > cfg.command_timeout
            if stale and not channel.command_stale and self._allowed:
                channel.command_timeouts += 1
                self._counts['command_timeouts'] += 1
                self._event('warn', f'{self._name(channel)}no heater command for '
                                    f'{cfg.command_timeout:g} s: heater off')
            channel.command_stale = stale
            if (not self._heating_ok(channel) or t is None or stale
                    or t < channel.fresh_since or not feedback_fresh
                    or not channel.position <= cfg.position_max):
                duty = 0.0
            duties.append(duty)
        return tuple(duties)

    def _drive(self, link, now):
        """Send the duties when one changes (a cut at once) and as the watchdog's keepalive."""
        if not self._enabled:
            return
        duties = self._effective_duties(now)
        sent = self._duty_sent
        since = now - self._last_tx
        urgent = sent is None or any(d == 0.0 and d != s for d, s in zip(duties, sent))
        if ((duties != sent and (urgent or since >= self._min_spacing()))
                or since >= self._keepalive()):
            link.send_duties(duties)
            self._last_tx = now
            self._duty_sent = duties

    def _heater_off(self, link, wait):
        """Duty 0, then SET_ENABLE 0 (ACKed if ``wait``); False if the MCU was not told."""
        try:
            off = (0.0,) * len(self._channels)
            link.send_duties(off)
            self._duty_sent = off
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
                now = self.clock()
                supply = self._hello.supply_volts(last.supply_counts)
                samples = []
                for channel, cfg, reading in zip(self._channels, self.config.channels,
                                                 channel_readings(last)):
                    duty, _ = channel.command
                    # duty_applied 0: the MCU took the duty 0 just sent, or its watchdog cuts
                    # within watchdog_timeout.
                    samples.append(ServoSample(
                        time=now, pot_counts=reading.pot_counts,
                        position=cfg.calibration.angle(reading.pot_counts),
                        velocity=math.nan, duty_applied=0.0, duty_commanded=duty,
                        supply_voltage=supply, heater_enabled=False,
                        fault_flags=reading.faults | _LINK_LOST,
                        thermal_load=reading.thermal_fraction, channel=channel.index))
                self._outbox.append(samples)
        self._session = False
        self._enabled = False
        for channel in self._channels:
            channel.fresh_since = None
            channel.prev_angle = None

    # ---- helpers

    def _ask(self, link, request, *args, check=False, **kwargs):
        """Send an ACKed request (McuLink.configure, set_enabled, clear_fault); return the ACK.

        Each try waits less than half the watchdog timeout and the duties go out again between
        tries, so that a lost ACK cannot trip the watchdog of an enabled MCU; with the heater
        disabled no watchdog runs, and a slow answer (a loaded host) gets ACK_PATIENCE.
        """
        timeout = (min(ACK_PATIENCE, max(0.005, self.config.watchdog_shortest / 2.0))
                   if self._enabled else ACK_PATIENCE)
        for attempt in range(ACK_TRIES):
            try:
                return request(*args, timeout=timeout, retries=0, check=check, **kwargs)
            except LinkTimeoutError:
                if attempt == ACK_TRIES - 1:
                    raise
                if self._enabled:
                    link.send_duties(self._duty_sent or (0.0,) * len(self._channels))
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
        batches, self._outbox = self._outbox, []
        if self._on_sample is None:
            return
        joint_form = self.joint_form
        for samples in batches:
            first = samples[0]
            # Judged fresh when it arrived; a host that stalled since (between the read and
            # here) would hand it over old: look again.
            if (first.feedback is not None
                    and self.clock() - first.time > self.config.feedback_age):
                self._counts['stale_feedback'] += 1
                continue
            self._on_sample(tuple(samples) if joint_form else first)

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
