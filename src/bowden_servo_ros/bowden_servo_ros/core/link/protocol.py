"""The serial protocol between the host and the servo's microcontroller (firmware/PROTOCOL.md).

A ROS-free codec in the style of mcap's records: each frame is a frozen dataclass with symmetric
`encode` / `decode`, opcodes are an `IntEnum`, and the CRC is computed on encode and checked on
decode (the byte layer, CRC and COBS, is `core.link.framing`). It works on bytes, so the tests
need no port; `core.link.mcu_link.McuLink` puts it on a byte stream (a pyserial port or anything
with ``read``/``write``/``in_waiting``).

On the wire a frame is ``COBS(opcode u8 | seq u16 | body | crc16 u16) 0x00``: all integers are
little-endian, the CRC is CRC-16/CCITT-FALSE over opcode, seq and body, and COBS guarantees that
0x00 appears only as the delimiter, so a receiver resynchronises at the next 0x00 after any error.
Each direction numbers its frames with its own wrapping 16-bit sequence number. Since version 2
the MCU sends each FEEDBACK frame `FEEDBACK_COPIES` times back to back under one sequence
number, and the host keeps the first copy that arrives whole: with 1 % of the bytes corrupted
a 24-byte frame arrives whole 79 % of the time, three copies 99 %.

Units on the wire are integers: duty in 1/10000 of full on (`DUTY_FULL_SCALE`), ADC readings in
12-bit counts (`ADC_FULL_SCALE`), times in ms or us as the field names say.

Version 3 makes the MCU's protection a last line the host cannot loosen: compiled ceilings
(`WATCHDOG_CEILING_MS`, `THERMAL_LIMIT_CEILING_DK`, `POWER_CEILING_MW`) that a SET_CONFIG
asking for more is refused against (`AckResult.ABOVE_CEILING`), a thermal budget that counts
heating energy (duty x V^2 / R from the measured supply) against what the device sheds, and
SET_DUTY frames that must be newer than the last one taken.

Version 4 drives up to `MAX_CHANNELS` heater channels from one microcontroller (issue 13 calls
it "version 3"; that number was taken). A one-channel board speaks version 3's frames byte for
byte (HELLO_ACK gains only its ``channels`` field). A board with N = 2..6 channels uses
SET_DUTY_N (every channel's duty in one frame, sent `SET_DUTY_COPIES` times under one seq),
FEEDBACK_N (every channel's record in one frame, sent once with `PARITY_BYTES` of
Reed-Solomon parity, `core.link.fec`, that corrects up to 3 corrupted bytes), SET_CONFIG_N
and CLEAR_FAULT_N (one channel or all).
"""

from dataclasses import astuple, dataclass, fields
import enum
import math
import struct
from typing import ClassVar

from bowden_servo_ros.core.errors import CommandError, LinkError, ParameterError, ProtocolError
from bowden_servo_ros.core.link.fec import PARITY_BYTES, rs_correct, rs_parity, UncorrectableError
from bowden_servo_ros.core.link.framing import cobs_decode, cobs_encode, crc16, FramingError

PROTOCOL_VERSION = 4
BAUD_RATE = 250000                # bit/s, 8N1; exact on a 16 MHz AVR (UBRR 7 with U2X)
FEEDBACK_COPIES = 3               # each FEEDBACK frame is sent this many times (version 2)
BITS_PER_BYTE = 10                # 8N1: start + 8 data + stop
FRAME_DELIMITER = 0x00
DUTY_FULL_SCALE = 10000           # duty counts at 100 % on
THERMAL_FULL_SCALE = 10000        # thermal_load counts with the wire's rise at its limit
ADC_FULL_SCALE = 4095             # 10-bit ADC oversampled 16x, decimated to 12 bits
DEFAULT_FEEDBACK_RATE_HZ = 200
FEEDBACK_RATE_MIN_HZ = 10
FEEDBACK_RATE_MAX_HZ = 200        # three FEEDBACK copies at 200 Hz: 59 % of 250000 baud
MAX_LINK_UTILISATION = 0.6        # of the baud rate, per direction, at the largest rates allowed
HEADER_SIZE = 3                   # opcode u8 + seq u16
CRC_SIZE = 2
MAX_CHANNELS = 6                  # heater channels on one ATmega328P (six PWM outputs)
ALL_CHANNELS = 0xFF               # SET_CONFIG_N / CLEAR_FAULT_N: every channel
DUTY_KEEP = 0xFFFF                # SET_DUTY_N: no new duty for this channel (no watchdog feed)
SET_DUTY_COPIES = 3               # each SET_DUTY_N is sent this many times under one seq (v4)
THERMAL_LOAD_N_FULL_SCALE = 250   # FEEDBACK_N thermal_load counts with the wire at its limit
FEC_PARITY_WIRE = PARITY_BYTES + 1   # COBS of the 6 parity bytes
MAX_RAW_FRAME = 51                # bytes before COBS: FEEDBACK_N of 6 channels, the largest
# The longest run between delimiters: FEEDBACK_N of 6 channels, COBS + its COBS-coded parity.
MAX_ENCODED_FRAME = MAX_RAW_FRAME + 1 + FEC_PARITY_WIRE

# Compiled ceilings of the firmware (firmware/src/device.h): no SET_CONFIG can raise them.
WATCHDOG_CEILING_MS = 250         # longest link watchdog
THERMAL_LIMIT_CEILING_DK = 1000   # the wire's modelled rise above ambient, 0.1 K (100 K)
POWER_CEILING_MW = 41480          # heating power: full duty up to 13 V on R_A
POT_RAIL_MARGIN = 4               # counts a pot fault threshold keeps inside the ADC's rails
# The device the firmware budgets (device.h; firmware/PROTOCOL.md, "Thermal budget").
# Two thermal nodes, wire and tube, as the truth plant (core/model/truth.py).
DEVICE_WIRE_HEAT_CAPACITY_UJ_PER_K = 53000       # C_w = m_wire c_wire
DEVICE_TUBE_HEAT_CAPACITY_UJ_PER_K = 647000      # C_t = m_tube c_tube
DEVICE_WIRE_TUBE_CONDUCTANCE_UW_PER_K = 300000   # G_wt, calibrated (README, "Calibration")
DEVICE_AMBIENT_CONDUCTANCE_UW_PER_K = 121000     # G_ta = h A_s on the tube
DEVICE_RESISTANCE_MOHM = 4074                    # R_A: the hot wire's resistance


class Opcode(enum.IntEnum):
    """Frame types. The high bit is set on frames from the microcontroller to the host."""

    HELLO = 0x01         # host -> MCU: start a session, offer the protocol version
    SET_DUTY = 0x02      # host -> MCU: heater duty; feeds the link watchdog
    SET_CONFIG = 0x03    # host -> MCU: safety limits and feedback rate (answered by ACK)
    SET_ENABLE = 0x04    # host -> MCU: enable or disable the heater (answered by ACK)
    CLEAR_FAULT = 0x05   # host -> MCU: clear latched faults whose cause is gone (ACK)
    SET_DUTY_N = 0x06    # host -> MCU: every channel's duty (version 4, N >= 2 channels)
    SET_CONFIG_N = 0x07  # host -> MCU: one channel's (or all) limits (ACK)
    CLEAR_FAULT_N = 0x08  # host -> MCU: clear one channel's (or all) latched faults (ACK)
    HELLO_ACK = 0x81     # MCU -> host: protocol version and firmware identity
    FEEDBACK = 0x82      # MCU -> host: the periodic measurement and status frame
    ACK = 0x83           # MCU -> host: result of SET_CONFIG, SET_ENABLE or CLEAR_FAULT
    FEEDBACK_N = 0x84    # MCU -> host: every channel's feedback, with Reed-Solomon parity


HOST_TO_MCU = frozenset(op for op in Opcode if not op & 0x80)
MCU_TO_HOST = frozenset(op for op in Opcode if op & 0x80)


class FaultFlags(enum.IntFlag):
    """Fault bits of `Feedback.faults`. Bits 0-5 come from the MCU; 6-7 are the host's."""

    NONE = 0
    WATCHDOG_TRIPPED = 1       # no valid SET_DUTY within the watchdog timeout (latched)
    DUTY_CAPPED = 2            # the commanded duty exceeds the cap (not latched, not a cut)
    THERMAL_BUDGET_SPENT = 4   # the leaky duty-time integral reached the budget (latched)
    POT_OPEN = 8               # potentiometer reads near 0 V: open wiper or track (latched)
    POT_SHORTED = 16           # potentiometer reads near the rail: short (latched)
    RESET_BROWN_OUT = 32       # the MCU was reset (any cause) since the last clear (latched)
    OVER_TEMPERATURE = 64      # host / simulator only: modelled wire temperature too high
    LINK_LOST = 128            # host / simulator only: feedback stopped arriving


# Latched faults hold the heater off until CLEAR_FAULT finds their cause gone.
LATCHED_FAULTS = (FaultFlags.WATCHDOG_TRIPPED | FaultFlags.THERMAL_BUDGET_SPENT
                  | FaultFlags.POT_OPEN | FaultFlags.POT_SHORTED | FaultFlags.RESET_BROWN_OUT)
MCU_FAULTS = LATCHED_FAULTS | FaultFlags.DUTY_CAPPED
HOST_FAULTS = FaultFlags.OVER_TEMPERATURE | FaultFlags.LINK_LOST


class StatusFlags(enum.IntFlag):
    """Status bits of `Feedback.status`."""

    NONE = 0
    CONNECTED = 1    # a HELLO with this protocol version arrived since the MCU booted
    ENABLED = 2      # the heater is enabled (SET_ENABLE)
    HEATER_ON = 4    # the PWM output is switching (applied duty > 0)


class ResetCause(enum.IntFlag):
    """`HelloAck.reset_cause`: the AVR's MCUSR bits at boot (0 if a bootloader cleared them)."""

    UNKNOWN = 0
    POWER_ON = 0x01
    EXTERNAL = 0x02      # reset pin: an Arduino's DTR auto-reset when the port opens
    BROWN_OUT = 0x04
    WATCHDOG = 0x08      # the AVR hardware watchdog: the main loop hung


class AckResult(enum.IntEnum):
    """`Ack.result`: what the MCU did with a command."""

    OK = 0
    INVALID_VALUE = 1    # a field is out of range; nothing changed
    NOT_CONNECTED = 2    # no HELLO with a matching version since boot; nothing changed
    FAULT_ACTIVE = 3     # SET_ENABLE refused: a latched fault is present
    FAULT_PERSISTS = 4   # CLEAR_FAULT: some requested faults still have their cause
    ABOVE_CEILING = 5    # SET_CONFIG asks for more than a compiled ceiling; nothing changed


# --------------------------------------------------------------------------------------------
# Errors (each builds its own message)


class CrcError(ProtocolError):
    """The CRC of a frame does not match its content."""

    def __init__(self, received, computed):
        self.received = received
        self.computed = computed
        super().__init__(f'CRC mismatch: frame says 0x{received:04x}, content gives '
                         f'0x{computed:04x}')


class FrameFormatError(ProtocolError):
    """A frame has an unknown opcode, the wrong length or a field out of range."""

    def __init__(self, what, reason):
        self.what = what
        self.reason = reason
        super().__init__(f'{what}: {reason}')


class VersionMismatchError(ProtocolError):
    """The microcontroller speaks another protocol version."""

    def __init__(self, ours, theirs, firmware):
        self.ours = ours
        self.theirs = theirs
        super().__init__(f'protocol version mismatch: host speaks {ours}, firmware {firmware!r} '
                         f'speaks {theirs}')


class CommandRefusedError(ProtocolError):
    """The microcontroller answered a command with a result other than OK."""

    def __init__(self, opcode, result):
        self.opcode = opcode
        self.result = result
        super().__init__(f'MCU refused {Opcode(opcode).name}: {AckResult(result).name}')


class LinkDownError(LinkError):
    """The serial port failed (unplugged, closed, or the device vanished)."""

    def __init__(self, port, reason):
        self.port = port
        self.reason = reason
        super().__init__(f'serial link {port} is down: {reason}')


class LinkTimeoutError(LinkError):
    """The microcontroller did not answer in time."""

    def __init__(self, port, what, timeout):
        self.port = port
        self.what = what
        self.timeout = timeout
        super().__init__(f'serial link {port}: no {what} within {timeout:.3g} s')


# --------------------------------------------------------------------------------------------
# Frames


_FRAME_TYPES = {}


@dataclass(frozen=True)
class Frame:
    """Base of every frame: ``seq`` is the sender's wrapping 16-bit frame number."""

    OPCODE: ClassVar[Opcode]
    BODY: ClassVar[struct.Struct]

    seq: int

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        _FRAME_TYPES[cls.OPCODE] = cls

    def __post_init__(self):
        _check_uint('seq', self.seq, 16)

    def _body_values(self):
        return astuple(self)[1:]

    @classmethod
    def _from_body_values(cls, seq, values):
        return cls(seq, *values)

    def _pack_body(self):
        return self.BODY.pack(*self._body_values())

    @classmethod
    def _unpack_body(cls, seq, body):
        if len(body) != cls.BODY.size:
            raise FrameFormatError(cls.__name__, f'body of {len(body)} bytes, expected '
                                   f'{cls.BODY.size}')
        return cls._from_body_values(seq, cls.BODY.unpack(body))

    def to_payload(self):
        """Return the frame before COBS: opcode, seq, body and CRC (bytes)."""
        try:
            body = self._pack_body()
        except struct.error as exc:
            raise FrameFormatError(type(self).__name__, str(exc)) from exc
        head = struct.pack('<BH', self.OPCODE, self.seq) + body
        return head + struct.pack('<H', crc16(head))

    def encode(self):
        """Return the frame as sent on the wire: COBS-encoded payload and the 0x00 delimiter."""
        return cobs_encode(self.to_payload()) + b'\x00'

    @classmethod
    def decode(cls, data, channels=None):
        """Decode one wire frame (with or without its delimiters) of this class or any.

        A FEEDBACK_N run is corrected by its parity if need be (`decode_run`); ``channels``
        as there.
        """
        frame, _ = decode_run(bytes(data).strip(b'\x00'), channels)
        if cls is not Frame and not isinstance(frame, cls):
            raise FrameFormatError(cls.__name__, f'got a {type(frame).__name__} frame')
        return frame

    @classmethod
    def body_size(cls, channels=None):
        """Body bytes (``channels`` only matters for the frames of version 4's N channels)."""
        return cls.BODY.size

    @classmethod
    def raw_size(cls, channels=None):
        """Bytes before COBS: opcode, seq, body and CRC."""
        return HEADER_SIZE + cls.body_size(channels) + CRC_SIZE

    @classmethod
    def wire_size(cls, channels=None):
        """Bytes on the wire: COBS overhead (one byte up to 254) and the delimiter included."""
        raw = cls.raw_size(channels)
        return raw + (raw + 253) // 254 + 1


def _check_uint(name, value, bits):
    if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value < (1 << bits):
        raise FrameFormatError(name, f'{value!r} is not an unsigned {bits}-bit integer')


def fec_run_channels(length, channels=None):
    """N if a run of ``length`` bytes between delimiters is FEEDBACK_N's FEC form, else None.

    With ``channels`` known (HELLO_ACK) only that N's length counts (none for one channel);
    before the handshake (None) N is inferred from the length, 23 + 6 N for N of 2 to 6.
    """
    fixed = HEADER_SIZE + FeedbackN.BODY.size + CRC_SIZE + 1 + FEC_PARITY_WIRE   # 23
    count, rest = divmod(length - fixed, ChannelFeedback.RECORD.size)
    if rest or not 2 <= count <= MAX_CHANNELS:
        return None
    if channels is not None and count != channels:
        return None
    return count


def decode_run(run, channels=None):
    """Decode the bytes between two delimiters; return ``(frame, corrected)``.

    A run of FEEDBACK_N's FEC length (`fec_run_channels`) is first decoded as it is; if that
    fails, its parity corrects up to 3 byte errors and the CRC is checked again, so a
    mis-correction is rejected like any corrupted frame. ``corrected`` says the parity was
    needed. Raises the `ProtocolError` of the uncorrected try when correction is impossible.
    """
    if fec_run_channels(len(run), channels) is None:
        return decode_payload(cobs_decode(run)), False
    split = len(run) - FEC_PARITY_WIRE
    code = run[:split]
    try:
        return decode_payload(cobs_decode(code)), False
    except ProtocolError as exc:
        uncorrected = exc
    try:
        parity = cobs_decode(run[split:])
        if len(parity) != PARITY_BYTES:
            raise FramingError(f'{len(parity)} parity bytes, expected {PARITY_BYTES}')
        corrected, _ = rs_correct(code + parity)
    except (FramingError, UncorrectableError):
        raise uncorrected from None
    frame = decode_payload(cobs_decode(corrected[:split]))
    if not isinstance(frame, FeedbackN):
        raise FrameFormatError('opcode', f'{frame.OPCODE.name} in the FEC form of FEEDBACK_N')
    return frame, True


def decode_payload(payload):
    """Decode a frame after COBS: check length and CRC, then the opcode's body."""
    if len(payload) < HEADER_SIZE + CRC_SIZE:
        raise FramingError(f'{len(payload)} bytes is shorter than any frame')
    head, (received,) = payload[:-CRC_SIZE], struct.unpack('<H', payload[-CRC_SIZE:])
    computed = crc16(head)
    if received != computed:
        raise CrcError(received, computed)
    opcode, seq = struct.unpack_from('<BH', head)
    cls = _FRAME_TYPES.get(opcode)
    if cls is None:
        raise FrameFormatError('opcode', f'0x{opcode:02x} is unknown')
    return cls._unpack_body(seq, head[HEADER_SIZE:])


@dataclass(frozen=True)
class Hello(Frame):
    """Host -> MCU: open a session. The MCU disables the heater and answers `HelloAck`."""

    OPCODE: ClassVar[Opcode] = Opcode.HELLO
    BODY: ClassVar[struct.Struct] = struct.Struct('<B')

    protocol_version: int = PROTOCOL_VERSION


@dataclass(frozen=True)
class HelloAck(Frame):
    """MCU -> host: the answer to `Hello`."""

    OPCODE: ClassVar[Opcode] = Opcode.HELLO_ACK
    BODY: ClassVar[struct.Struct] = struct.Struct('<BH8sBHHB')

    protocol_version: int = PROTOCOL_VERSION
    firmware_version: int = 0        # major << 8 | minor
    firmware_name: str = ''          # up to 8 ASCII characters
    reset_cause: int = 0             # ResetCause: MCUSR at boot
    pwm_frequency_hz: int = 0        # heater PWM carrier
    supply_full_scale_mv: int = 0    # supply voltage (mV) at ADC_FULL_SCALE supply counts
    channels: int = 1                # heater channels, 1..MAX_CHANNELS (version 4)

    def __post_init__(self):
        super().__post_init__()
        name = self.firmware_name
        if (not isinstance(name, str) or len(name) > 8 or not name.isascii()
                or name.endswith('\x00')):
            raise FrameFormatError('firmware_name', f'{name!r} is not up to 8 ASCII characters')
        if (not isinstance(self.channels, int) or isinstance(self.channels, bool)
                or not 1 <= self.channels <= MAX_CHANNELS):
            raise FrameFormatError('channels', f'{self.channels!r} outside [1, {MAX_CHANNELS}]')

    def _body_values(self):
        return (self.protocol_version, self.firmware_version, self.firmware_name.encode('ascii'),
                self.reset_cause, self.pwm_frequency_hz, self.supply_full_scale_mv,
                self.channels)

    @classmethod
    def _from_body_values(cls, seq, values):
        version, fw_version, name, cause, pwm, full_scale, channels = values
        try:
            text = name.rstrip(b'\x00').decode('ascii')
        except UnicodeDecodeError as exc:
            raise FrameFormatError('firmware_name', 'not ASCII') from exc
        return cls(seq, version, fw_version, text, cause, pwm, full_scale, channels)

    @property
    def reset_cause_flags(self):
        return ResetCause(self.reset_cause)

    def supply_volts(self, counts):
        """Supply voltage in V for ``counts`` of the supply ADC."""
        return counts * self.supply_full_scale_mv / (1000.0 * ADC_FULL_SCALE)

    @property
    def firmware(self):
        """Readable firmware identity, e.g. ``'bsv-fw 2.0'``."""
        return f'{self.firmware_name} {self.firmware_version >> 8}.{self.firmware_version & 0xFF}'


@dataclass(frozen=True)
class SetDuty(Frame):
    """Host -> MCU: heater duty. Every valid one restarts the MCU's link watchdog."""

    OPCODE: ClassVar[Opcode] = Opcode.SET_DUTY
    BODY: ClassVar[struct.Struct] = struct.Struct('<H')

    duty_counts: int = 0   # 1/10000 of full on, 0..DUTY_FULL_SCALE

    def __post_init__(self):
        super().__post_init__()
        if not isinstance(self.duty_counts, int) or not 0 <= self.duty_counts <= DUTY_FULL_SCALE:
            raise FrameFormatError('duty_counts', f'{self.duty_counts!r} outside '
                                   f'[0, {DUTY_FULL_SCALE}]')

    @classmethod
    def from_fraction(cls, seq, duty):
        """Build from a duty fraction in [0, 1]; `CommandError` if not finite or outside."""
        return cls(seq, duty_to_counts(duty))

    @property
    def duty(self):
        """Duty as a fraction of full on."""
        return self.duty_counts / DUTY_FULL_SCALE


@dataclass(frozen=True)
class SetConfig(Frame):
    """Host -> MCU: safety limits and feedback rate; the MCU answers with `Ack`."""

    OPCODE: ClassVar[Opcode] = Opcode.SET_CONFIG
    BODY: ClassVar[struct.Struct] = struct.Struct('<6H')

    watchdog_timeout_ms: int = 100    # longest gap between SET_DUTY frames while enabled
    duty_cap_counts: int = DUTY_FULL_SCALE  # largest duty applied, 1/10000
    thermal_limit_dk: int = THERMAL_LIMIT_CEILING_DK  # the wire's modelled rise, 0.1 K
    feedback_rate_hz: int = DEFAULT_FEEDBACK_RATE_HZ
    pot_open_below: int = 16          # pot counts below this read as POT_OPEN
    pot_shorted_above: int = 4079     # pot counts above this read as POT_SHORTED

    @property
    def config(self):
        """The values as a `McuConfig`."""
        return McuConfig(*astuple(self)[1:])

    @classmethod
    def from_config(cls, seq, config):
        """Build from a `McuConfig`."""
        return cls(seq, *astuple(config))


@dataclass(frozen=True)
class SetEnable(Frame):
    """Host -> MCU: enable (1) or disable (0) the heater; `Ack` says whether it was done."""

    OPCODE: ClassVar[Opcode] = Opcode.SET_ENABLE
    BODY: ClassVar[struct.Struct] = struct.Struct('<B')

    enable: int = 0


@dataclass(frozen=True)
class ClearFault(Frame):
    """Host -> MCU: clear the latched faults in ``mask`` whose cause is gone; `Ack` answers."""

    OPCODE: ClassVar[Opcode] = Opcode.CLEAR_FAULT
    BODY: ClassVar[struct.Struct] = struct.Struct('<B')

    mask: int = int(LATCHED_FAULTS)


class _ChannelReadings:
    """What a channel's feedback record tells, from its duty_counts, faults and thermal_load
    (FEEDBACK's one, FEEDBACK_N's each): the same fractions at each record's own scale."""

    THERMAL_SCALE: ClassVar[int] = THERMAL_FULL_SCALE

    @property
    def duty(self):
        """Applied duty as a fraction of full on."""
        return self.duty_counts / DUTY_FULL_SCALE

    @property
    def fault_flags(self):
        return FaultFlags(self.faults)

    @property
    def thermal_fraction(self):
        """Thermal budget used (the wire's modelled rise over its limit), 1 = spent."""
        return self.thermal_load / self.THERMAL_SCALE


@dataclass(frozen=True)
class Feedback(_ChannelReadings, Frame):
    """MCU -> host at the feedback rate: measurements, applied duty, status and faults."""

    OPCODE: ClassVar[Opcode] = Opcode.FEEDBACK
    BODY: ClassVar[struct.Struct] = struct.Struct('<IHHHBBHHB')

    mcu_time_us: int = 0      # MCU clock at the sample, us since boot, wraps at 2^32
    pot_counts: int = 0       # potentiometer, 12-bit oversampled counts (ratiometric to AVCC)
    supply_counts: int = 0    # heater supply through the divider, 12-bit counts
    duty_counts: int = 0      # duty applied to the heater now, 1/10000
    status: int = 0           # StatusFlags
    faults: int = 0           # FaultFlags (bits 0-5)
    last_duty_seq: int = 0    # seq of the newest SET_DUTY taken, or of the session's HELLO
    thermal_load: int = 0     # the wire's modelled rise, 1/10000 of the limit in force
    rx_errors: int = 0        # bad frames the MCU received, wraps at 256

    @property
    def status_flags(self):
        return StatusFlags(self.status)


@dataclass(frozen=True)
class Ack(Frame):
    """MCU -> host: the result of the command with sequence number ``acked_seq``."""

    OPCODE: ClassVar[Opcode] = Opcode.ACK
    BODY: ClassVar[struct.Struct] = struct.Struct('<BHB')

    acked_opcode: int = 0
    acked_seq: int = 0
    result: int = AckResult.OK

    @property
    def ok(self):
        return self.result == AckResult.OK


# ---- version 4: frames of a board with N = 2..MAX_CHANNELS channels


def _check_channel_count(what, count):
    if not 2 <= count <= MAX_CHANNELS:
        raise FrameFormatError(what, f'{count} channels, expected 2 to {MAX_CHANNELS} (a '
                               f'one-channel board uses the frames of version 3)')


def _needs_channels(cls, channels):
    if channels is None:
        raise FrameFormatError(cls.__name__, 'its size depends on the channel count: give '
                               'channels')
    _check_channel_count(cls.__name__, channels)
    return channels


def fec_encode_payload(payload):
    """The FEC wire form of a raw frame: ``COBS(raw) | COBS(parity) 0x00`` (FEEDBACK_N).

    The parity is Reed-Solomon over the COBS bytes, so a corrupted COBS code byte is one
    byte error like any other.
    """
    code = cobs_encode(payload)
    return code + cobs_encode(rs_parity(code)) + b'\x00'


@dataclass(frozen=True)
class SetDutyN(Frame):
    """Host -> MCU: every channel's duty in one frame, sent `SET_DUTY_COPIES` times.

    An entry of `DUTY_KEEP` leaves that channel's duty as it is and does not feed its
    watchdog. The MCU takes the first whole copy and counts the second as a duplicate.
    """

    OPCODE: ClassVar[Opcode] = Opcode.SET_DUTY_N
    BODY: ClassVar[struct.Struct] = struct.Struct('<H')   # one entry; N of them

    duty_counts: tuple = ()   # per channel: 1/10000 of full on (0..10000) or DUTY_KEEP

    def __post_init__(self):
        super().__post_init__()
        counts = tuple(self.duty_counts)
        object.__setattr__(self, 'duty_counts', counts)
        _check_channel_count(type(self).__name__, len(counts))
        for i, value in enumerate(counts):
            if (not isinstance(value, int) or isinstance(value, bool)
                    or not (0 <= value <= DUTY_FULL_SCALE or value == DUTY_KEEP)):
                raise FrameFormatError(f'duty_counts[{i}]', f'{value!r} outside '
                                       f'[0, {DUTY_FULL_SCALE}] and not DUTY_KEEP')

    def _pack_body(self):
        return struct.pack(f'<{len(self.duty_counts)}H', *self.duty_counts)

    @classmethod
    def _unpack_body(cls, seq, body):
        count, odd = divmod(len(body), 2)
        if odd or not 2 <= count <= MAX_CHANNELS:
            raise FrameFormatError(cls.__name__, f'body of {len(body)} bytes is not 2 N bytes '
                                   f'for N of 2 to {MAX_CHANNELS}')
        return cls(seq, struct.unpack(f'<{count}H', body))

    @classmethod
    def body_size(cls, channels=None):
        return 2 * _needs_channels(cls, channels)

    @property
    def channel_count(self):
        return len(self.duty_counts)

    @classmethod
    def from_fractions(cls, seq, duties):
        """Build from duty fractions in [0, 1] (None: keep); `CommandError` if out of range."""
        return cls(seq, tuple(DUTY_KEEP if d is None else duty_to_counts(d) for d in duties))

    @property
    def duties(self):
        """Duty fractions per channel, None where the entry keeps the channel's duty."""
        return tuple(None if c == DUTY_KEEP else c / DUTY_FULL_SCALE for c in self.duty_counts)


@dataclass(frozen=True)
class ChannelFeedback(_ChannelReadings):
    """One channel's record in `FeedbackN`."""

    RECORD: ClassVar[struct.Struct] = struct.Struct('<HHBB')
    THERMAL_SCALE: ClassVar[int] = THERMAL_LOAD_N_FULL_SCALE

    pot_counts: int = 0       # potentiometer, 12-bit oversampled counts
    duty_counts: int = 0      # duty applied now, 1/10000
    faults: int = 0           # FaultFlags of this channel (bits 0-5)
    thermal_load: int = 0     # the wire's modelled rise, 1/250 of its limit (250 = spent)

    def __post_init__(self):
        p, d, f, t = self.pot_counts, self.duty_counts, self.faults, self.thermal_load
        # The common case (plain ints, as decoded) in one test: 6 of these per FEEDBACK_N.
        if not (type(p) is int and type(d) is int and type(f) is int and type(t) is int
                and 0 <= p <= 0xFFFF and 0 <= d <= 0xFFFF and 0 <= f <= 0xFF
                and 0 <= t <= 0xFF):
            for name, bits in (('pot_counts', 16), ('duty_counts', 16), ('faults', 8),
                               ('thermal_load', 8)):
                _check_uint(name, getattr(self, name), bits)


def _channel_record(value):
    if isinstance(value, ChannelFeedback):
        return value
    if isinstance(value, dict):
        return ChannelFeedback(**value)
    return ChannelFeedback(*value)


@dataclass(frozen=True)
class FeedbackN(Frame):
    """MCU -> host at the feedback rate: the board's status and one record per channel.

    Sent once, in the FEC wire form (`fec_encode_payload`): the receiver corrects up to 3
    corrupted bytes (`decode_run`).
    """

    OPCODE: ClassVar[Opcode] = Opcode.FEEDBACK_N
    BODY: ClassVar[struct.Struct] = struct.Struct('<IHBBH')   # the board's part; records follow

    mcu_time_us: int = 0      # MCU clock at the sample, us since boot, wraps at 2^32
    supply_counts: int = 0    # heater supply through the divider, 12-bit counts (once)
    status: int = 0           # StatusFlags (board-wide; HEATER_ON: any channel heating)
    rx_errors: int = 0        # bad frames the MCU received, wraps at 256
    last_duty_seq: int = 0    # seq of the newest SET_DUTY_N taken, or of the session's HELLO
    channels: tuple = ()      # ChannelFeedback per channel (tuples or dicts are converted)

    def __post_init__(self):
        super().__post_init__()
        records = tuple(_channel_record(c) for c in self.channels)
        object.__setattr__(self, 'channels', records)
        _check_channel_count(type(self).__name__, len(records))

    def _pack_body(self):
        record = ChannelFeedback.RECORD
        return self.BODY.pack(self.mcu_time_us, self.supply_counts, self.status,
                              self.rx_errors, self.last_duty_seq) + b''.join(
            record.pack(*astuple(c)) for c in self.channels)

    @classmethod
    def _unpack_body(cls, seq, body):
        record = ChannelFeedback.RECORD
        count, rest = divmod(len(body) - cls.BODY.size, record.size)
        if rest or not 2 <= count <= MAX_CHANNELS:
            raise FrameFormatError(cls.__name__, f'body of {len(body)} bytes is not '
                                   f'{cls.BODY.size} + {record.size} N for N of 2 to '
                                   f'{MAX_CHANNELS}')
        head = cls.BODY.unpack_from(body)
        records = tuple(ChannelFeedback(*record.unpack_from(body, cls.BODY.size + i * record.size))
                        for i in range(count))
        return cls(seq, *head, records)

    def encode(self):
        """The FEC wire form: COBS(raw) | COBS(parity) | 0x00."""
        return fec_encode_payload(self.to_payload())

    @classmethod
    def body_size(cls, channels=None):
        return cls.BODY.size + ChannelFeedback.RECORD.size * _needs_channels(cls, channels)

    @classmethod
    def wire_size(cls, channels=None):
        """COBS(raw) (raw + 1), COBS(parity) (7) and the delimiter."""
        return cls.raw_size(channels) + 1 + FEC_PARITY_WIRE + 1

    @property
    def channel_count(self):
        return len(self.channels)

    @property
    def status_flags(self):
        return StatusFlags(self.status)


@dataclass(frozen=True)
class SetConfigN(Frame):
    """Host -> MCU: one channel's limits (or every channel's, `ALL_CHANNELS`); `Ack` answers.

    The fields after ``channel`` are SET_CONFIG's. feedback_rate_hz is board-wide: the last
    one set wins.
    """

    OPCODE: ClassVar[Opcode] = Opcode.SET_CONFIG_N
    BODY: ClassVar[struct.Struct] = struct.Struct('<B6H')

    channel: int = ALL_CHANNELS
    watchdog_timeout_ms: int = 100
    duty_cap_counts: int = DUTY_FULL_SCALE
    thermal_limit_dk: int = THERMAL_LIMIT_CEILING_DK
    feedback_rate_hz: int = DEFAULT_FEEDBACK_RATE_HZ
    pot_open_below: int = 16
    pot_shorted_above: int = 4079

    @property
    def config(self):
        """The values as a `McuConfig`."""
        return McuConfig(*astuple(self)[2:])

    @classmethod
    def from_config(cls, seq, channel, config):
        """Build from a channel index (or `ALL_CHANNELS`) and a `McuConfig`."""
        return cls(seq, channel, *astuple(config))


@dataclass(frozen=True)
class ClearFaultN(Frame):
    """Host -> MCU: clear one channel's (or all, `ALL_CHANNELS`) latched faults in ``mask``."""

    OPCODE: ClassVar[Opcode] = Opcode.CLEAR_FAULT_N
    BODY: ClassVar[struct.Struct] = struct.Struct('<BB')

    channel: int = ALL_CHANNELS
    mask: int = int(LATCHED_FAULTS)


def duty_to_counts(duty):
    """Duty fraction in [0, 1] to wire counts, rounded; `CommandError` if not finite/outside."""
    if not isinstance(duty, (int, float)) or not math.isfinite(duty):
        raise CommandError('duty', f'{duty!r} is not a finite number')
    if not 0.0 <= duty <= 1.0:
        raise CommandError('duty', f'{duty!r} outside [0, 1]')
    return int(round(duty * DUTY_FULL_SCALE))


# --------------------------------------------------------------------------------------------
# Configuration


@dataclass(frozen=True)
class McuConfig:
    """The MCU's configuration in wire units; the defaults are the firmware's boot values."""

    watchdog_timeout_ms: int = 100
    duty_cap_counts: int = DUTY_FULL_SCALE
    thermal_limit_dk: int = THERMAL_LIMIT_CEILING_DK
    feedback_rate_hz: int = DEFAULT_FEEDBACK_RATE_HZ
    pot_open_below: int = 16
    pot_shorted_above: int = 4079

    def __post_init__(self):
        for name, value in zip(self._names(), astuple(self)):
            if not isinstance(value, int) or isinstance(value, bool):
                raise ParameterError(name, value, 'must be an integer')
        problem = config_problem(self)
        if problem is not None:
            raise ParameterError(*problem[:3])

    @classmethod
    def _names(cls):
        return tuple(f.name for f in fields(cls))

    @classmethod
    def from_si(cls, watchdog_timeout=0.1, duty_cap=1.0,
                thermal_limit=THERMAL_LIMIT_CEILING_DK / 10.0,
                feedback_rate=DEFAULT_FEEDBACK_RATE_HZ, pot_open_below=16, pot_shorted_above=4079):
        """Build from seconds, a duty fraction, kelvin and Hz (rounded to the wire's units).

        ``thermal_limit`` (K) is the wire's rise above ambient at which the MCU cuts the
        heater, on its model of two thermal nodes, wire and tube, heated by d V^2 / R_A
        (firmware/PROTOCOL.md, "Thermal budget").
        """
        return cls(watchdog_timeout_ms=int(round(watchdog_timeout * 1000.0)),
                   duty_cap_counts=duty_to_counts(duty_cap),
                   thermal_limit_dk=int(round(thermal_limit * 10.0)),
                   feedback_rate_hz=int(round(feedback_rate)),
                   pot_open_below=int(pot_open_below),
                   pot_shorted_above=int(pot_shorted_above))


# Ranges shared with the firmware (firmware/src/safety.c: safety_config_valid); the upper
# ends of the first and the third are the compiled ceilings.
CONFIG_LIMITS = {
    'watchdog_timeout_ms': (10, WATCHDOG_CEILING_MS),
    'duty_cap_counts': (0, DUTY_FULL_SCALE),
    'thermal_limit_dk': (10, THERMAL_LIMIT_CEILING_DK),
    'feedback_rate_hz': (FEEDBACK_RATE_MIN_HZ, FEEDBACK_RATE_MAX_HZ),
    'pot_open_below': (0, ADC_FULL_SCALE),
    'pot_shorted_above': (0, ADC_FULL_SCALE),
}
CEILINGS = {'watchdog_timeout_ms': WATCHDOG_CEILING_MS,
            'thermal_limit_dk': THERMAL_LIMIT_CEILING_DK}
# A pot threshold at its rail never trips: the compiled margin is a ceiling too (a floor for
# pot_open_below). Name -> (lowest, highest) the firmware takes.
RAIL_LIMITS = {'pot_open_below': (POT_RAIL_MARGIN, ADC_FULL_SCALE),
               'pot_shorted_above': (0, ADC_FULL_SCALE - POT_RAIL_MARGIN)}


def config_problem(config):
    """Return ``(name, value, reason, AckResult)`` for a config the MCU refuses, or None.

    As the firmware: a field above its compiled ceiling is ``ABOVE_CEILING`` whatever the
    others hold; otherwise the first field out of range is ``INVALID_VALUE``.
    """
    for name, ceiling in CEILINGS.items():
        value = getattr(config, name)
        if value > ceiling:
            return (name, value, f'must not exceed the firmware ceiling {ceiling}',
                    AckResult.ABOVE_CEILING)
    for name, (low, high) in RAIL_LIMITS.items():
        value = getattr(config, name)
        if not low <= value <= high:
            return (name, value, f'must be in [{low}, {high}]: the firmware keeps a pot '
                    f'threshold {POT_RAIL_MARGIN} counts inside the rails',
                    AckResult.ABOVE_CEILING)
    for name in McuConfig._names():
        value = getattr(config, name)
        low, high = CONFIG_LIMITS[name]
        if not low <= value <= high:
            return name, value, f'must be in [{low}, {high}]', AckResult.INVALID_VALUE
    if config.pot_open_below >= config.pot_shorted_above:
        return ('pot_open_below', config.pot_open_below, 'must be below pot_shorted_above',
                AckResult.INVALID_VALUE)
    return None


DEFAULT_CONFIG = McuConfig()


# --------------------------------------------------------------------------------------------
# Stream decoding


@dataclass
class DecoderStats:
    """Counters of a `FrameDecoder`."""

    bytes: int = 0
    frames: int = 0            # valid frames delivered
    crc_errors: int = 0
    framing_errors: int = 0    # bad COBS, frame too short or too long
    format_errors: int = 0     # unknown or unexpected opcode, wrong body length, bad field
    resyncs: int = 0           # valid frames that followed one or more errors
    fec_corrected: int = 0     # FEEDBACK_N frames delivered after Reed-Solomon correction
    tail_recovered: int = 0    # FEEDBACK_N frames taken from the end of a merged run

    @property
    def errors(self):
        return self.crc_errors + self.framing_errors + self.format_errors


class FrameDecoder:
    """Turns arbitrary byte chunks into valid frames, resynchronising on 0x00 after errors.

    A corrupted delimiter merges a frame with the next. When the merged run fails, its last
    bytes are tried as a FEEDBACK_N in its FEC form (the length of the board's, or of any N
    before the handshake): the frame after the lost delimiter is whole at the run's end, so
    only the frame that lost its delimiter is lost (`DecoderStats.tail_recovered`).
    """

    def __init__(self, opcodes=None, channels=None):
        """Accept only ``opcodes`` (e.g. `MCU_TO_HOST`) if given; others count as errors.

        ``channels``: the board's channel count once known (`HelloAck.channels`; settable),
        which fixes the length of an FEC-coded FEEDBACK_N run; None infers it from the run.
        """
        self.opcodes = None if opcodes is None else frozenset(opcodes)
        self.channels = channels
        self.stats = DecoderStats()
        self._buffer = bytearray()
        self._overflow = False
        self._in_error = False
        self.last_error = None

    def feed(self, chunk):
        """Consume ``chunk`` (bytes); return the list of valid frames completed by it."""
        frames = []
        self.stats.bytes += len(chunk)
        start = 0
        while True:
            end = chunk.find(b'\x00', start)
            if end < 0:
                self._append(chunk[start:])
                return frames
            self._append(chunk[start:end])
            frame = self._finish()
            if frame is not None:
                frames.append(frame)
            start = end + 1

    def _append(self, data):
        self._buffer += data
        if len(self._buffer) > MAX_ENCODED_FRAME:
            self._overflow = True
            del self._buffer[:-MAX_ENCODED_FRAME]   # the tail: a whole frame may end the run

    def _decode(self, run):
        frame, corrected = decode_run(run, self.channels)
        if self.opcodes is not None and frame.OPCODE not in self.opcodes:
            raise FrameFormatError('opcode', f'{frame.OPCODE.name} not expected here')
        return frame, corrected

    def _tail_lengths(self, length, overflow):
        """FEEDBACK_N run lengths to try at the end of a failed run of ``length`` bytes (all
        of it if the run overflowed: it was longer than what was kept)."""
        if self.channels is None:
            counts = range(2, MAX_CHANNELS + 1)
        elif self.channels >= 2:
            counts = (self.channels,)
        else:
            return ()
        runs = (FeedbackN.wire_size(n) - 1 for n in counts)
        return [run for run in runs if run < length or (overflow and run == length)]

    def _recover_tail(self, run, overflow):
        for length in self._tail_lengths(len(run), overflow):
            try:
                frame, corrected = self._decode(run[-length:])
            except ProtocolError:
                continue
            if isinstance(frame, FeedbackN):
                self.stats.tail_recovered += 1
                return frame, corrected
        return None, False

    def _finish(self):
        run, overflow = bytes(self._buffer), self._overflow
        self._buffer.clear()
        self._overflow = False
        if not run:
            return None   # idle delimiter
        try:
            if overflow:
                raise FramingError(f'more than {MAX_ENCODED_FRAME} bytes without a delimiter')
            frame, corrected = self._decode(run)
        except ProtocolError as exc:
            self._count(exc)
            self.last_error = exc
            self._in_error = True
            frame, corrected = self._recover_tail(run, overflow)
            if frame is None:
                return None
        self.stats.frames += 1
        if corrected:
            self.stats.fec_corrected += 1
        if self._in_error:
            self.stats.resyncs += 1
            self._in_error = False
        return frame

    def _count(self, exc):
        if isinstance(exc, CrcError):
            self.stats.crc_errors += 1
        elif isinstance(exc, FramingError):
            self.stats.framing_errors += 1
        else:
            self.stats.format_errors += 1


def iter_frames(chunks, opcodes=None, channels=None):
    """Yield the valid frames in an iterable of byte chunks."""
    decoder = FrameDecoder(opcodes, channels)
    for chunk in chunks:
        yield from decoder.feed(chunk)


# --------------------------------------------------------------------------------------------
# Link budget


@dataclass(frozen=True)
class LinkBudget:
    """Bit rates each direction needs, as fractions of the baud rate."""

    mcu_to_host_bps: float
    host_to_mcu_bps: float
    baud_rate: int
    channels: int = 1

    @property
    def mcu_to_host_utilisation(self):
        return self.mcu_to_host_bps / self.baud_rate

    @property
    def host_to_mcu_utilisation(self):
        return self.host_to_mcu_bps / self.baud_rate

    @property
    def worst_utilisation(self):
        return max(self.mcu_to_host_utilisation, self.host_to_mcu_utilisation)


def link_budget(feedback_rate_hz=DEFAULT_FEEDBACK_RATE_HZ, command_rate_hz=None,
                baud_rate=BAUD_RATE, other_rate_hz=10.0, channels=1):
    """Bits per second each way at the given frame rates (8N1, COBS and delimiter included).

    ``command_rate_hz`` (SET_DUTY, default: the feedback rate) and ``other_rate_hz`` (an
    allowance for SET_CONFIG / SET_ENABLE / CLEAR_FAULT and their ACKs, counted at the size of
    the largest such frame). ``channels`` = 1 is version 3's traffic (FEEDBACK in
    `FEEDBACK_COPIES`, one SET_DUTY); 2..6 is FEEDBACK_N once with its parity and SET_DUTY_N
    in `SET_DUTY_COPIES`.
    """
    if command_rate_hz is None:
        command_rate_hz = feedback_rate_hz
    other_up = max(Ack.wire_size(), HelloAck.wire_size())
    other_down = max(SetConfig.wire_size(), SetEnable.wire_size(), ClearFault.wire_size(),
                     Hello.wire_size())
    if channels == 1:
        feedback = FEEDBACK_COPIES * Feedback.wire_size()
        command = SetDuty.wire_size()
    else:
        feedback = FeedbackN.wire_size(channels)
        command = SET_DUTY_COPIES * SetDutyN.wire_size(channels)
        other_down = max(other_down, SetConfigN.wire_size(), ClearFaultN.wire_size())
    up = (feedback_rate_hz * feedback + other_rate_hz * other_up) * BITS_PER_BYTE
    down = (command_rate_hz * command + other_rate_hz * other_down) * BITS_PER_BYTE
    return LinkBudget(float(up), float(down), baud_rate, channels)
