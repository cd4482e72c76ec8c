"""The host's end of the serial link to the servo's microcontroller (firmware/PROTOCOL.md).

`McuLink` puts the codec of `protocol` on a byte stream (a pyserial port or anything with
``read``/``write``/``in_waiting``): handshake, ACKed requests, the duty stream, and feedback
with its statistics (lost and duplicate frames, MCU resets, round-trip latency).

It speaks to boards of one channel (SET_DUTY, FEEDBACK: version 3's frames) and of 2-6
(SET_DUTY_N in `SET_DUTY_COPIES` copies, FEEDBACK_N with its parity, SET_CONFIG_N,
CLEAR_FAULT_N) alike, by the channel count of the HELLO_ACK: `send_duties`, `configure` and
`clear_fault` pick the frame, and `channel_readings` gives any FEEDBACK's per-channel part.

Freshness: a frame whose sequence number is not newer than the last one taken (a replay, or
one reordered) is dropped and counted, unless it shows the MCU rebooted; and, given
``max_feedback_age``, a FEEDBACK frame older than that by the MCU's own clock (`FeedbackClock`)
is dropped and counted, so that samples which waited in a buffer (a host that stalled) are
never taken as current.
"""

from collections import deque
from dataclasses import dataclass, field, fields
import math
import select
import time

from bowden_servo_ros.core.errors import CommandError
from bowden_servo_ros.core.link.protocol import (
    Ack, BAUD_RATE, ClearFault, ClearFaultN, CommandRefusedError, DecoderStats, duty_to_counts,
    FaultFlags, Feedback, FeedbackN, FrameDecoder, Hello, HelloAck, LATCHED_FAULTS,
    LinkDownError, LinkTimeoutError, MCU_TO_HOST, McuConfig, PROTOCOL_VERSION, SET_DUTY_COPIES,
    SetConfig, SetConfigN, SetDuty, SetDutyN, SetEnable, StatusFlags, VersionMismatchError,
)

FEEDBACK_FRAMES = (Feedback, FeedbackN)


def is_feedback(frame):
    """Whether ``frame`` is a FEEDBACK of either form (one channel, or N)."""
    return isinstance(frame, FEEDBACK_FRAMES)


def channel_readings(frame):
    """The per-channel part of a FEEDBACK frame, channel 0 first.

    Each item has ``pot_counts``, ``duty_counts``, ``duty``, ``faults`` and
    ``thermal_fraction``: a one-channel `Feedback` is its own single reading, a `FeedbackN`
    has its `ChannelFeedback` records.
    """
    if isinstance(frame, FeedbackN):
        return frame.channels
    return (frame,)


def board_faults(frame):
    """The FaultFlags of every channel of a FEEDBACK frame, OR-ed."""
    if isinstance(frame, FeedbackN):
        faults = 0
        for reading in frame.channels:
            faults |= reading.faults
        return faults
    return frame.faults


def duty_frame_sizes(channels):
    """Wire bytes of one FEEDBACK and of one copy of SET_DUTY on a board of ``channels``."""
    if channels <= 1:
        return Feedback.wire_size(), SetDuty.wire_size()
    return FeedbackN.wire_size(channels), SetDutyN.wire_size(channels)


@dataclass
class LinkStats:
    """Counters of a `McuLink`; ``decoder`` holds the framing and CRC counters."""

    decoder: DecoderStats = field(default_factory=DecoderStats)
    frames_tx: int = 0
    bytes_tx: int = 0
    feedback_frames: int = 0
    lost_frames: int = 0           # gaps in the MCU's sequence numbers
    duplicate_frames: int = 0      # further copies of a FEEDBACK frame, dropped
    mcu_resets: int = 0            # MCU clock or RESET_BROWN_OUT showed a reboot
    latency_last: float = math.nan  # s, SET_DUTY sent -> first FEEDBACK echoing its seq
    latency_max: float = 0.0       # s
    latency_sum: float = 0.0       # s
    latency_samples: int = 0
    stale_frames: int = 0          # sequence number not newer than the last taken: dropped
    stale_feedback: int = 0        # FEEDBACK older than max_feedback_age by the MCU clock

    @property
    def latency_mean(self):
        """Mean round-trip latency in s (NaN before the first sample)."""
        return self.latency_sum / self.latency_samples if self.latency_samples else math.nan


CLOCK_DRIFT = 0.005   # host-MCU clock rate difference allowed: a ceramic-resonator Uno, 0.5 %


def seq_newer(seq, reference):
    """Whether 16-bit sequence number ``seq`` comes after ``reference`` (modular)."""
    return 0 < ((seq - reference) & 0xFFFF) < 0x8000


class FeedbackClock:
    """The age of a FEEDBACK sample judged by the MCU's clock, not by when the host read it.

    Each sample gives an offset o = host receive time - MCU time; its smallest value is the
    sample that waited least (transit only). The estimate is the running minimum of o, which
    may relax upward by at most ``drift`` s per s of host time, so that an MCU clock running
    slow (o growing) is followed. A sample's age is then o minus the estimate: 0 for one as
    fresh as the freshest seen, its wait in some buffer otherwise. Times in s; `reset` at
    every handshake and MCU reboot.
    """

    def __init__(self, drift=CLOCK_DRIFT):
        self.drift = drift
        self.reset()

    def reset(self):
        self.offset = None      # s, host time - MCU time of the freshest sample
        self._at = None         # host time of the latest sample

    def floor(self, host_time, observed):
        """Lower the estimate to ``observed`` (s) if smaller, relaxing it to ``host_time`` first.

        A batch of samples read at once is judged against the freshest of them: call this
        with their smallest offset before asking `age` of each.
        """
        if self.offset is None:
            self.offset = observed
        else:
            relaxed = self.offset + self.drift * max(0.0, host_time - self._at)
            self.offset = min(observed, relaxed)
        self._at = host_time

    def age(self, host_time, mcu_time):
        """Take one sample (host receive time, MCU time, s); return its age in s (>= 0)."""
        observed = host_time - mcu_time
        self.floor(host_time, observed)
        return observed - self.offset


def _clock_wrapped(before_us, after_us):
    """Tell whether the MCU's 32-bit us clock wrapped between two frames (< 60 s apart)."""
    return after_us < before_us and (after_us + (1 << 32) - before_us) < 60_000_000


class McuLink:
    """The host's end of the link: handshake, commands, feedback and statistics.

    ``stream`` needs ``write(bytes)``, ``read(n)`` and ``in_waiting`` (a ``serial.Serial``);
    with a ``fileno()`` the link waits with select(). Every method that touches the stream
    raises `LinkDownError` if the port fails; the link is then dead and must be reopened.
    """

    def __init__(self, stream, port='stream', clock=time.monotonic, max_feedback_age=None):
        """``max_feedback_age`` (s): drop FEEDBACK older than this by the MCU clock (None: keep).
        """
        self.stream = stream
        self.port = port
        self.clock = clock
        self.decoder = FrameDecoder(MCU_TO_HOST)
        self.stats = LinkStats(decoder=self.decoder.stats)
        self.hello = None             # HelloAck of the last handshake
        self.latest_feedback = None   # last Feedback frame received
        self.feedback_time = math.nan  # host clock (s) when it arrived
        self._seq = 0
        self._inbox = deque()
        self._rx_seq = None
        self._duty_sent = {}          # seq -> host clock at send, for the latency
        self._last_echo = None
        self._mcu_time_last = None
        self._mcu_time_base = 0       # us added to unwrap the MCU's 32-bit clock
        self.mcu_time = math.nan      # s since the MCU booted, of the latest feedback
        self.max_feedback_age = max_feedback_age
        self.feedback_clock = FeedbackClock()
        self.feedback_age = math.nan  # s, age of the latest feedback taken
        self._handshaking = False
        try:
            self._fd = stream.fileno()
        except (AttributeError, OSError, ValueError):
            self._fd = None

    @classmethod
    def open(cls, port, baudrate=BAUD_RATE, read_timeout=0.01, clock=time.monotonic):
        """Open a serial port (pyserial), flush stale input and return the link."""
        import serial   # only the real link needs pyserial

        try:
            stream = serial.Serial(port, baudrate=baudrate, timeout=read_timeout,
                                   write_timeout=0.5)
            stream.reset_input_buffer()
        except (serial.SerialException, OSError, ValueError) as exc:
            raise LinkDownError(port, str(exc)) from exc
        return cls(stream, port=port, clock=clock)

    def close(self):
        """Close the stream (errors ignored: the port may already be gone)."""
        try:
            self.stream.close()
        except OSError:
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # Sending

    @property
    def channels(self):
        """Heater channels of the board (its HELLO_ACK; 1 before the handshake)."""
        return self.hello.channels if self.hello is not None else 1

    def _next_seq(self):
        seq = self._seq
        self._seq = (self._seq + 1) & 0xFFFF
        return seq

    def send(self, frame_type, copies=1, **values):
        """Send a host frame of ``frame_type`` with the next sequence number; return it.

        ``copies``: the frame goes out this many times back to back under its one seq.
        """
        frame = frame_type(self._next_seq(), **values)
        data = frame.encode() * copies
        try:
            self.stream.write(data)
        except OSError as exc:   # serial.SerialException is an OSError
            raise LinkDownError(self.port, str(exc)) from exc
        self.stats.frames_tx += 1
        self.stats.bytes_tx += len(data)
        return frame

    def send_duty(self, duty):
        """Send heater duty (fraction in [0, 1]) to channel 0; return its sequence number."""
        return self.send_duties((duty,))

    def send_duties(self, duties):
        """Send the heater duties (fractions in [0, 1]) of channels 0, 1, ...; return the seq.

        A one-channel board gets SET_DUTY; one of N channels SET_DUTY_N in `SET_DUTY_COPIES`
        copies, with duty 0 for the channels beyond ``duties`` (the host drives none there).
        """
        counts = [duty_to_counts(d) for d in duties]
        channels = self.channels
        if channels == 1:
            if len(counts) != 1:
                raise CommandError('duties', f'{len(counts)} of them for a one-channel board')
            frame = self.send(SetDuty, duty_counts=counts[0])
        else:
            if len(counts) > channels:
                raise CommandError('duties', f'{len(counts)} of them for {channels} channels')
            counts += [0] * (channels - len(counts))
            frame = self.send(SetDutyN, copies=SET_DUTY_COPIES, duty_counts=tuple(counts))
        self._duty_sent[frame.seq] = self.clock()
        if len(self._duty_sent) > 256:
            for seq in list(self._duty_sent)[:128]:
                del self._duty_sent[seq]
        return frame.seq

    def handshake(self, timeout=2.0, retry_interval=0.1):
        """Send HELLO until a HELLO_ACK comes; check the version; return the `HelloAck`.

        A session starts with the heater disabled. An Arduino resets when its port opens, so
        allow for its bootloader (about 1-2 s) in ``timeout``.
        """
        deadline = self.clock() + timeout
        # An answer to an earlier HELLO may predate a reset of the MCU: only fresh ones count.
        self._inbox = deque(f for f in self._inbox if not isinstance(f, HelloAck))
        self._handshaking = True      # a rebooted MCU numbers its frames from 0 again
        self.decoder.channels = None  # until the HELLO_ACK says: inferred from the run length
        try:
            while True:
                sent = self.send(Hello, protocol_version=PROTOCOL_VERSION)
                ack = self._take(lambda f: isinstance(f, HelloAck),
                                 min(deadline, self.clock() + retry_interval))
                if ack is not None:
                    break
                if self.clock() >= deadline:
                    raise LinkTimeoutError(self.port, f'HELLO_ACK to HELLO seq {sent.seq}',
                                           timeout)
        finally:
            self._handshaking = False
        if ack.protocol_version != PROTOCOL_VERSION:
            raise VersionMismatchError(PROTOCOL_VERSION, ack.protocol_version, ack.firmware)
        self.hello = ack
        self.decoder.channels = ack.channels   # the length of its FEEDBACK_N runs
        return ack

    def request(self, frame_type, timeout=0.25, retries=2, check=True, **values):
        """Send a frame that the MCU answers with ACK; retry on silence; return the `Ack`.

        Raises `CommandRefusedError` if ``check`` and the result is not OK, and
        `LinkTimeoutError` if no ACK came after ``retries`` repetitions.
        """
        for _ in range(retries + 1):
            sent = self.send(frame_type, **values)
            ack = self._take(lambda f, s=sent.seq: isinstance(f, Ack) and f.acked_seq == s,
                             self.clock() + timeout)
            if ack is not None:
                if check and not ack.ok:
                    raise CommandRefusedError(ack.acked_opcode, ack.result)
                return ack
        raise LinkTimeoutError(self.port, f'ACK to {frame_type.OPCODE.name}',
                               timeout * (retries + 1))

    def configure(self, config, timeout=0.25, retries=2, check=True, channel=None):
        """Send a `McuConfig`; return the `Ack` (`CommandRefusedError` if refused).

        ``channel`` None: SET_CONFIG, which every channel takes; an index: SET_CONFIG_N.
        """
        values = {f.name: getattr(config, f.name) for f in fields(McuConfig)}
        if channel is None:
            return self.request(SetConfig, timeout, retries, check, **values)
        return self.request(SetConfigN, timeout, retries, check, channel=channel, **values)

    def set_enabled(self, enabled, timeout=0.25, retries=2, check=True):
        """Enable or disable the heater; return the `Ack`."""
        return self.request(SetEnable, timeout, retries, check, enable=1 if enabled else 0)

    def clear_fault(self, mask=LATCHED_FAULTS, timeout=0.25, retries=2, check=True,
                    channel=None):
        """Clear latched faults whose cause is gone; return the `Ack`.

        ``channel`` None: CLEAR_FAULT, on every channel; an index: CLEAR_FAULT_N, that one.
        """
        if channel is None:
            return self.request(ClearFault, timeout, retries, check, mask=int(mask) & 0xFF)
        return self.request(ClearFaultN, timeout, retries, check, channel=channel,
                            mask=int(mask) & 0xFF)

    # Receiving

    def poll(self, timeout=0.0):
        """Return the frames received so far, waiting up to ``timeout`` s for at least one."""
        deadline = self.clock() + timeout
        while not self._inbox:
            self._receive(deadline)
            if self.clock() >= deadline:
                break
        frames = list(self._inbox)
        self._inbox.clear()
        return frames

    def read_feedback(self, timeout=0.1):
        """Return the next `Feedback` within ``timeout`` s, or None; other frames are dropped."""
        return self._take(is_feedback, self.clock() + timeout)

    def _take(self, match, deadline):
        """Remove and return the first frame that matches, waiting until ``deadline``."""
        while True:
            for frame in self._inbox:
                if match(frame):
                    self._inbox.remove(frame)
                    return frame
            if self.clock() >= deadline:
                return None
            self._receive(deadline)

    def _receive(self, deadline):
        """Read what the stream has (waiting until ``deadline`` if nothing) and decode it."""
        try:
            waiting = self.stream.in_waiting
            if not waiting:
                remaining = deadline - self.clock()
                if remaining <= 0.0:
                    return
                if self._fd is not None:
                    ready, _, _ = select.select([self._fd], [], [], remaining)
                    if not ready:
                        return
                    waiting = max(1, self.stream.in_waiting)
                else:
                    waiting = 1   # blocks for the stream's own timeout
            data = self.stream.read(waiting)
        except OSError as exc:   # includes serial.SerialException and EIO on a vanished pty
            raise LinkDownError(self.port, str(exc)) from exc
        except (TypeError, ValueError) as exc:  # pyserial on a port closed under it
            raise LinkDownError(self.port, str(exc)) from exc
        if data:
            now = self.clock()
            frames = self.decoder.feed(data)
            self._floor_feedback_clock(frames, now)
            for frame in frames:
                if self._account(frame, now):
                    self._inbox.append(frame)
            # Bound the inbox: a caller that never polls must not grow memory without limit.
            while len(self._inbox) > 1024:
                self._inbox.popleft()

    def _account(self, frame, now):
        """Count ``frame``; False for a copy, a stale frame or a stale sample (all dropped)."""
        feedback = is_feedback(frame)
        if frame.seq == self._rx_seq and feedback:
            self.stats.duplicate_frames += 1
            return False
        prev = self.latest_feedback
        reset = int(FaultFlags.RESET_BROWN_OUT)
        faults = board_faults(frame) if feedback else 0
        rebooted = feedback and prev is not None and (
            (faults & reset and not board_faults(prev) & reset)
            or (frame.mcu_time_us < prev.mcu_time_us
                and not _clock_wrapped(prev.mcu_time_us, frame.mcu_time_us)))
        restarted = rebooted and frame.mcu_time_us < prev.mcu_time_us and (
            faults & reset or not frame.status & StatusFlags.CONNECTED)
        if (self._rx_seq is not None and not seq_newer(frame.seq, self._rx_seq)
                and not restarted
                and not (self._handshaking and isinstance(frame, HelloAck))):
            # A replay, or a frame overtaken by a newer one. A reboot numbers from 0 again and
            # its clock restarts; a replay of such a frame ends the session all the same.
            self.stats.stale_frames += 1
            return False
        if self._rx_seq is not None and frame.seq != (self._rx_seq + 1) & 0xFFFF:
            gap = (frame.seq - self._rx_seq - 1) & 0xFFFF
            if gap < 0x8000:
                self.stats.lost_frames += gap
        self._rx_seq = frame.seq
        if isinstance(frame, HelloAck):
            self.feedback_clock.reset()    # a new session: judge ages afresh
        if not feedback:
            return True
        self.stats.feedback_frames += 1
        if rebooted:
            self.stats.mcu_resets += 1
            self._mcu_time_base = 0
            self._mcu_time_last = None
            self.feedback_clock.reset()
        self._unwrap(frame.mcu_time_us)
        age = self.feedback_clock.age(now, self.mcu_time)
        if self.max_feedback_age is not None and age > self.max_feedback_age:
            self.stats.stale_feedback += 1
            return False
        self.feedback_age = age
        if frame.last_duty_seq != self._last_echo:
            self._last_echo = frame.last_duty_seq
            sent = self._duty_sent.pop(frame.last_duty_seq, None)
            if sent is not None:
                latency = now - sent
                self.stats.latency_last = latency
                self.stats.latency_max = max(self.stats.latency_max, latency)
                self.stats.latency_sum += latency
                self.stats.latency_samples += 1
        self.latest_feedback = frame
        self.feedback_time = now
        return True

    def _floor_feedback_clock(self, frames, now):
        """Judge the FEEDBACK frames of one read against the freshest among them.

        Read one by one, the old samples of a burst (a host that stalled) would be judged
        before the fresh one behind them, against an estimate relaxed over the whole gap.
        """
        base, last, freshest = self._mcu_time_base, self._mcu_time_last, None
        for frame in frames:
            if not is_feedback(frame):
                continue
            if last is not None and _clock_wrapped(last, frame.mcu_time_us):
                base += 1 << 32
            elif last is not None and frame.mcu_time_us < last:
                continue      # older, or a reboot: not the freshest
            last = frame.mcu_time_us
            freshest = (base + last) * 1e-6
        if freshest is not None and self.feedback_clock.offset is not None:
            self.feedback_clock.floor(now, now - freshest)

    def _unwrap(self, mcu_time_us):
        if self._mcu_time_last is not None and _clock_wrapped(self._mcu_time_last, mcu_time_us):
            self._mcu_time_base += 1 << 32
        self._mcu_time_last = mcu_time_us
        self.mcu_time = (self._mcu_time_base + mcu_time_us) * 1e-6

    def supply_volts(self, feedback=None):
        """Heater supply voltage (V) of a feedback frame (default the latest); needs hello."""
        feedback = feedback or self.latest_feedback
        if feedback is None or self.hello is None:
            return math.nan
        return self.hello.supply_volts(feedback.supply_counts)
