"""Tests of the serial codec (core/link/protocol.py): no port needed."""

import json
import math
from pathlib import Path
import random
import re
import struct
import subprocess
import sys

from bowden_servo_ros.core.errors import CommandError, LinkError, ParameterError, ProtocolError
from bowden_servo_ros.core.link.mcu_link import FeedbackClock, McuLink
from bowden_servo_ros.core.link import fec
from bowden_servo_ros.core.link.protocol import (
    Ack, AckResult, ALL_CHANNELS, BAUD_RATE, ChannelFeedback, ClearFault, ClearFaultN,
    cobs_decode, cobs_encode, CommandRefusedError, CONFIG_LIMITS, config_problem, crc16,
    CrcError, decode_payload, decode_run, DEFAULT_CONFIG, DUTY_FULL_SCALE, DUTY_KEEP,
    FaultFlags, fec_run_channels, Feedback, FEEDBACK_COPIES, FEEDBACK_RATE_MAX_HZ, FeedbackN,
    Frame, FrameDecoder, FrameFormatError, FramingError, Hello, HelloAck, HOST_TO_MCU,
    iter_frames, LATCHED_FAULTS, link_budget, LinkDownError, LinkTimeoutError, MAX_CHANNELS,
    MAX_ENCODED_FRAME, MAX_LINK_UTILISATION, MAX_RAW_FRAME, MCU_TO_HOST, McuConfig, Opcode,
    PROTOCOL_VERSION, SET_DUTY_COPIES, SetConfig, SetConfigN, SetDuty, SetDutyN, SetEnable,
    StatusFlags, THERMAL_LIMIT_CEILING_DK, VersionMismatchError, WATCHDOG_CEILING_MS,
)
from helpers.serial_proxy import corrupt_bytes
from hypothesis import given, settings, strategies as st
import pytest

REPO = Path(__file__).resolve().parents[1]
VECTORS = json.loads((REPO / 'firmware' / 'test' / 'vectors.json').read_text())
FRAME_TYPES = {cls.__name__: cls for cls in (Hello, SetDuty, SetConfig, SetEnable, ClearFault,
                                             HelloAck, Feedback, Ack, SetDutyN, SetConfigN,
                                             ClearFaultN, FeedbackN)}

u8 = st.integers(0, 0xFF)
u16 = st.integers(0, 0xFFFF)
u32 = st.integers(0, 0xFFFFFFFF)
names = st.text(st.characters(min_codepoint=1, max_codepoint=127), max_size=8)


channel_counts = st.integers(2, MAX_CHANNELS)
duty_entries = st.one_of(st.integers(0, DUTY_FULL_SCALE), st.just(DUTY_KEEP))


def feedback_n(count=channel_counts):
    records = st.builds(ChannelFeedback, u16, u16, u8, u8)
    return st.builds(FeedbackN, u16, u32, u16, u8, u8, u16,
                     count.flatmap(lambda n: st.lists(records, min_size=n, max_size=n)))


def single_channel_frames():
    """The frames of a one-channel board (version 3's, HELLO_ACK with channels)."""
    return st.one_of(
        st.builds(Hello, u16, u8),
        st.builds(SetDuty, u16, st.integers(0, DUTY_FULL_SCALE)),
        st.builds(SetConfig, u16, u16, u16, u16, u16, u16, u16),
        st.builds(SetEnable, u16, u8),
        st.builds(ClearFault, u16, u8),
        st.builds(HelloAck, u16, u8, u16, names, u8, u16, u16, st.integers(1, MAX_CHANNELS)),
        st.builds(Feedback, u16, u32, u16, u16, u16, u8, u8, u16, u16, u8),
        st.builds(Ack, u16, u8, u16, u8),
    )


def plain_frames():
    """Every frame sent without FEC: all but FEEDBACK_N."""
    return st.one_of(
        single_channel_frames(),
        st.builds(SetDutyN, u16, channel_counts.flatmap(
            lambda n: st.lists(duty_entries, min_size=n, max_size=n))),
        st.builds(SetConfigN, u16, u8, u16, u16, u16, u16, u16, u16),
        st.builds(ClearFaultN, u16, u8, u8),
    )


def frames():
    """Every frame type with any field values the wire can carry."""
    return st.one_of(plain_frames(), feedback_n())


def wire_size(frame):
    return type(frame).wire_size(getattr(frame, 'channel_count', None))


# ---- CRC, COBS and the shared vectors


def test_crc16_check_value():
    assert crc16(b'123456789') == 0x29B1   # CRC-16/CCITT-FALSE catalogue check value
    assert crc16(b'') == 0xFFFF


def test_shared_vectors_match_python():
    assert VECTORS['protocol_version'] == PROTOCOL_VERSION
    for case in VECTORS['crc16']:
        assert crc16(bytes.fromhex(case['data'])) == case['crc']
    for case in VECTORS['cobs']:
        data = bytes.fromhex(case['data'])
        assert cobs_encode(data).hex() == case['encoded']
        assert cobs_decode(bytes.fromhex(case['encoded'])) == data
    for case in VECTORS['frames'] + VECTORS['fec_frames']:
        frame = FRAME_TYPES[case['type']](**case['fields'])
        assert frame.encode().hex() == case['wire']
        assert int(frame.OPCODE) == case['opcode']
        assert Frame.decode(bytes.fromhex(case['wire'])) == frame
        assert frame.to_payload()[3:-2].hex() == case['body']
    for case in VECTORS['fec_frames']:
        frame = FeedbackN(**case['fields'])
        code = bytes.fromhex(case['code'])
        assert code == cobs_encode(bytes.fromhex(case['payload']))
        assert fec.rs_parity(code).hex() == case['parity']
        assert case['wire'] == case['code'] + case['parity_wire'] + '00'
        for wire in case['corrected']:
            decoder = FrameDecoder(channels=case['channels'])
            assert decoder.feed(bytes.fromhex(wire)) == [frame]
        for wire in case['rejected']:
            decoder = FrameDecoder(channels=case['channels'])
            assert decoder.feed(bytes.fromhex(wire)) == [] and decoder.stats.errors == 1
    rs = VECTORS['reed_solomon']
    assert (rs['primitive_polynomial'], rs['parity_bytes']) == (0x11D, 6)
    assert tuple(rs['generator']) == fec.GENERATOR
    for case in rs['cases']:
        message = bytes.fromhex(case['message'])
        assert fec.rs_parity(message).hex() == case['parity']
        for bad in case['with_errors']:
            assert fec.rs_correct(bytes.fromhex(bad['received'])) == (
                message + bytes.fromhex(case['parity']), bad['errors'])


def test_the_vectors_file_is_what_its_generator_writes():
    result = subprocess.run([sys.executable, str(REPO / 'firmware' / 'test' / 'make_vectors.py'),
                             '--check'], capture_output=True, text=True, cwd=REPO)
    assert result.returncode == 0, result.stdout + result.stderr


@settings(derandomize=True, max_examples=300)
@given(st.binary(max_size=600))
def test_cobs_round_trip_and_no_zero(data):
    encoded = cobs_encode(data)
    assert 0 not in encoded
    assert cobs_decode(encoded) == data
    assert len(encoded) <= len(data) + 1 + len(data) // 254


@pytest.mark.parametrize('bad', [b'\x00', b'\x05\x01\x02', b'\x02\x00', b'\x03\x01\x00'])
def test_cobs_rejects_malformed(bad):
    with pytest.raises(FramingError):
        cobs_decode(bad)


# ---- frames


@settings(derandomize=True, max_examples=400)
@given(frames())
def test_round_trip(frame):
    wire = frame.encode()
    assert wire.endswith(b'\x00') and 0 not in wire[:-1]
    assert len(wire) == wire_size(frame)
    assert len(frame.to_payload()) <= MAX_RAW_FRAME and len(wire) - 1 <= MAX_ENCODED_FRAME
    assert Frame.decode(wire) == frame
    assert type(frame).decode(wire) == frame
    assert decode_payload(frame.to_payload()) == frame


def _corruptions(wire):
    """Every single-byte substitution of a wire frame (delimiter included)."""
    for i in range(len(wire)):
        for value in range(256):
            if value != wire[i]:
                yield wire[:i] + bytes([value]) + wire[i + 1:]


@settings(derandomize=True, max_examples=300)
@given(plain_frames(), st.data())
def test_any_single_byte_corruption_is_rejected(frame, data):
    wire = frame.encode()
    i = data.draw(st.integers(0, len(wire) - 1), label='position')
    value = data.draw(st.integers(0, 255).filter(lambda v: v != wire[i]), label='value')
    corrupted = wire[:i] + bytes([value]) + wire[i + 1:]
    decoder = FrameDecoder()
    # A corrupted delimiter merges the frame with whatever follows: flush with a 0x00.
    assert decoder.feed(corrupted + b'\x00') == []
    assert decoder.stats.errors >= 1


@pytest.mark.parametrize('frame', [
    Feedback(7, 123456, 2048, 1437, 3000, 7, 0, 42, 1234, 0),
    SetDuty(0, 0), Ack(0, 0, 0, 0), HelloAck(1, 1, 0x0100, 'bsv-fw', 1, 8000, 28488),
    SetConfig(3),
])
def test_every_single_byte_corruption_is_rejected_exhaustively(frame):
    for corrupted in _corruptions(frame.encode()):
        decoder = FrameDecoder()
        assert decoder.feed(corrupted + b'\x00') == [], corrupted.hex()


@pytest.mark.parametrize('channels, step', [(2, 1), (6, 7)])
def test_every_single_byte_corruption_of_feedback_n_is_corrected_or_rejected(channels, step):
    # Every substitution at N = 2; every 7th value (and 0x00) at every position at N = 6.
    frame = FeedbackN(77, 0x01020304, 1437, 7, 3, 500,
                      [(2000 + i, 100 * i, i, 25 * i) for i in range(channels)])
    wire = frame.encode()
    code = len(wire) - 1 - 7           # COBS(raw); the parity's COBS and the delimiter follow
    for i in range(len(wire)):
        for value in sorted({0, *range(i % step, 256, step)} - {wire[i]}):
            corrupted = wire[:i] + bytes([value]) + wire[i + 1:]
            decoder = FrameDecoder(MCU_TO_HOST)
            got = decoder.feed(corrupted + b'\x00')
            if value == 0 or i == len(wire) - 1:
                # The run is cut or merged: never a different frame, and no correction of
                # pieces of the wrong length.
                assert got in ([], [frame]) and decoder.stats.fec_corrected == 0, (i, value)
            else:
                # Anywhere in C or in the parity: delivered, corrected if it was in C.
                assert got == [frame], (i, value)
                assert decoder.stats.fec_corrected == (1 if i < code else 0), (i, value)


def test_decode_errors_are_typed():
    good = Feedback(1).to_payload()
    with pytest.raises(CrcError):
        decode_payload(good[:-1] + bytes([good[-1] ^ 1]))
    with pytest.raises(FramingError):
        decode_payload(b'\x82\x00')
    unknown = b'\x42\x00\x00'
    with pytest.raises(FrameFormatError, match='unknown'):
        decode_payload(unknown + struct.pack('<H', crc16(unknown)))
    short = b'\x82\x00\x00\x01\x02'
    with pytest.raises(FrameFormatError, match='body of 2 bytes'):
        decode_payload(short + struct.pack('<H', crc16(short)))
    with pytest.raises(FrameFormatError, match='got a Feedback'):
        Ack.decode(Feedback(1).encode())
    # All of them are ProtocolErrors, so a caller can catch one type.
    assert issubclass(CrcError, ProtocolError) and issubclass(FramingError, ProtocolError)


def test_field_validation():
    with pytest.raises(FrameFormatError):
        SetDuty(0, DUTY_FULL_SCALE + 1)
    with pytest.raises(FrameFormatError):
        Feedback(0x10000)
    with pytest.raises(FrameFormatError):
        HelloAck(0, firmware_name='too-long-name')
    with pytest.raises(FrameFormatError):
        Ack(0, 256).encode()
    assert SetDuty.from_fraction(3, 0.25).duty_counts == 2500
    for bad in (math.nan, math.inf, -0.01, 1.01, '0.5'):
        with pytest.raises(CommandError):
            SetDuty.from_fraction(0, bad)


def test_fault_flag_values():
    assert FaultFlags.WATCHDOG_TRIPPED == 1
    assert FaultFlags.DUTY_CAPPED == 2
    assert FaultFlags.THERMAL_BUDGET_SPENT == 4
    assert FaultFlags.POT_OPEN == 8
    assert FaultFlags.POT_SHORTED == 16
    assert FaultFlags.RESET_BROWN_OUT == 32
    assert FaultFlags.OVER_TEMPERATURE == 64
    assert FaultFlags.LINK_LOST == 128
    assert LATCHED_FAULTS == 0x3D
    assert all(not op & 0x80 for op in HOST_TO_MCU) and all(op & 0x80 for op in MCU_TO_HOST)


def test_config_validation_and_si():
    assert DEFAULT_CONFIG == SetConfig(0).config
    config = McuConfig.from_si(watchdog_timeout=0.05, duty_cap=0.6, thermal_limit=90.0,
                               feedback_rate=100)
    assert config == McuConfig(50, 6000, 900, 100, 16, 4079)
    assert SetConfig.from_config(4, config).config == config
    for name, (low, high) in CONFIG_LIMITS.items():
        with pytest.raises(ParameterError, match=name):
            McuConfig(**{name: high + 1})
        if low > 0:
            with pytest.raises(ParameterError, match=name):
                McuConfig(**{name: low - 1})
    with pytest.raises(ParameterError, match='pot_open_below'):
        McuConfig(pot_open_below=2000, pot_shorted_above=2000)
    with pytest.raises(ParameterError):
        McuConfig(watchdog_timeout_ms=100.0)


def test_the_ceilings_are_refused_with_their_own_result():
    # The firmware's boot values sit at the heat ceilings; no field may go past them.
    assert DEFAULT_CONFIG.thermal_limit_dk == THERMAL_LIMIT_CEILING_DK
    assert DEFAULT_CONFIG.watchdog_timeout_ms <= WATCHDOG_CEILING_MS
    for name, ceiling in (('watchdog_timeout_ms', WATCHDOG_CEILING_MS),
                          ('thermal_limit_dk', THERMAL_LIMIT_CEILING_DK)):
        loose = SetConfig(0, **{name: ceiling + 1})
        assert config_problem(loose)[0] == name
        assert config_problem(loose)[3] == AckResult.ABOVE_CEILING
        with pytest.raises(ParameterError, match='ceiling'):
            McuConfig(**{name: ceiling + 1})
        assert config_problem(SetConfig(0, **{name: ceiling})) is None
    # Above a ceiling wins over a malformed field elsewhere, as in safety_config_valid.
    assert config_problem(SetConfig(0, watchdog_timeout_ms=5000,
                                    feedback_rate_hz=0))[3] == AckResult.ABOVE_CEILING
    assert config_problem(SetConfig(0, feedback_rate_hz=0))[3] == AckResult.INVALID_VALUE


# ---- the stream decoder


@settings(derandomize=True, max_examples=200, deadline=None)
@given(st.lists(frames(), min_size=1, max_size=8), st.binary(max_size=64), st.data())
def test_resynchronises_after_garbage(frame_list, garbage, data):
    stream = garbage + b''.join(f.encode() for f in frame_list)
    # Chop the stream into random chunks: the result must not depend on the chunking.
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=10), label='cuts'))
    chunks = [stream[a:b] for a, b in zip([0] + cuts, cuts + [len(stream)])]
    decoder = FrameDecoder()
    got = [f for chunk in chunks for f in decoder.feed(chunk)]
    if not garbage or garbage.endswith(b'\x00'):
        # Garbage that ends on a delimiter cannot touch the frames (it may itself, with odds
        # of 2^-16, contain a valid frame: only a suffix is asserted).
        assert got[len(got) - len(frame_list):] == frame_list
    else:
        # The first frame may merge with the garbage; every later one comes through.
        assert got[len(got) - len(frame_list) + 1:] == frame_list[1:]
    if decoder.stats.errors and got:
        assert decoder.stats.resyncs >= 1
    assert decoder.stats.bytes == len(stream)


def test_decoder_counts_each_error_kind():
    decoder = FrameDecoder(MCU_TO_HOST)
    good = Feedback(1).encode()
    payload = Feedback(1).to_payload()
    bad_crc = cobs_encode(payload[:-1] + bytes([payload[-1] ^ 0x40])) + b'\x00'
    stream = (b'\x00\x00' + bad_crc + b'\x05\x01\x00' + b'\x01' * (MAX_ENCODED_FRAME + 5)
              + b'\x00' + SetDuty(1).encode() + good)
    assert decoder.feed(stream) == [Feedback(1)]
    s = decoder.stats
    assert (s.crc_errors, s.framing_errors, s.format_errors) == (1, 2, 1)
    assert s.frames == 1 and s.resyncs == 1
    assert list(iter_frames([good[:3], good[3:], good])) == [Feedback(1), Feedback(1)]


# ---- the link budget and PROTOCOL.md


def test_baud_budget():
    budget = link_budget()   # 200 Hz each way, 10/s of other frames
    assert budget.baud_rate == BAUD_RATE == 250000
    assert budget.mcu_to_host_bps == (200 * FEEDBACK_COPIES * 24 + 10 * 24) * 10
    assert budget.host_to_mcu_bps == (200 * 9 + 10 * 19) * 10
    assert link_budget(FEEDBACK_RATE_MAX_HZ).worst_utilisation < MAX_LINK_UTILISATION
    # Three copies do not fit 115200 baud, which is why versions 2 and 3 run 250000.
    assert link_budget(baud_rate=115200).mcu_to_host_utilisation > 1.0
    # At the default rate the FEEDBACK copies fit their period with room for an ACK.
    assert (FEEDBACK_COPIES * Feedback.wire_size() + Ack.wire_size()) * 10 / BAUD_RATE \
        < 0.7 * (1 / 200)


def test_the_six_channel_budget_at_250000_baud():
    budget = link_budget(channels=6)
    assert (FeedbackN.wire_size(6), SetDutyN.wire_size(6)) == (60, 19)
    assert budget.mcu_to_host_bps == 200 * 60 * 10 + 10 * 24 * 10 == 122400
    assert budget.host_to_mcu_bps == 200 * SET_DUTY_COPIES * 19 * 10 + 10 * 20 * 10 == 116000
    assert round(100 * budget.mcu_to_host_utilisation, 1) == 49.0
    assert round(100 * budget.host_to_mcu_utilisation, 1) == 46.4
    for channels in range(2, MAX_CHANNELS + 1):
        assert link_budget(FEEDBACK_RATE_MAX_HZ, channels=channels).worst_utilisation \
            < MAX_LINK_UTILISATION
    # The FEEDBACK_N of 6 channels and an ACK fit a 5 ms period with room to spare.
    assert (60 + Ack.wire_size()) * 10 / BAUD_RATE < 0.6 * (1 / 200)


def test_protocol_md_size_table():
    text = (REPO / 'firmware' / 'PROTOCOL.md').read_text()
    rows = re.findall(r'^\| ([A-Z_]+) \| 0x([0-9A-F]{2}) \| [^|]+ \| (\d+) \| (\d+) \| (\d+) \|$',
                      text, re.MULTILINE)
    assert len(rows) == len(Opcode)
    by_opcode = {cls.OPCODE: cls for cls in FRAME_TYPES.values()}
    for name, opcode, body, raw, wire in rows:
        cls = by_opcode[Opcode[name]]
        assert int(opcode, 16) == cls.OPCODE
        channels = MAX_CHANNELS if name.endswith('_N') else None   # the table's N frames: 6
        assert (int(body), int(raw), int(wire)) == (
            cls.body_size(channels), cls.body_size(channels) + 5, cls.wire_size(channels))
    # The table by channel count: SET_DUTY_N wire, FEEDBACK_N raw, wire and run length.
    by_n = re.findall(r'^\| ([2-6]) \| (\d+) \| (\d+) \| (\d+) \| (\d+) \| (\d+) \|$', text,
                      re.MULTILINE)
    assert [int(row[0]) for row in by_n] == list(range(2, MAX_CHANNELS + 1))
    for n, duty_wire, body, raw, wire, run in (map(int, row) for row in by_n):
        assert (duty_wire, body, raw, wire, run) == (
            SetDutyN.wire_size(n), FeedbackN.body_size(n), FeedbackN.raw_size(n),
            FeedbackN.wire_size(n), FeedbackN.wire_size(n) - 1)
        assert fec_run_channels(run) == n
    six = link_budget(channels=6)
    assert f'{six.mcu_to_host_bps:,.0f}'.replace(',', ' ') in text
    assert f'{six.host_to_mcu_bps:,.0f}'.replace(',', ' ') in text
    assert f'{100 * six.mcu_to_host_utilisation:.1f} %' in text
    assert f'{100 * six.host_to_mcu_utilisation:.1f} %' in text
    assert 'version 4' in text and '"version 3"' in text
    budget = link_budget()
    assert f'{budget.mcu_to_host_bps:,.0f}'.replace(',', ' ') in text
    assert f'{100 * budget.mcu_to_host_utilisation:.1f} %' in text
    assert f'{100 * budget.host_to_mcu_utilisation:.1f} %' in text
    assert f'{100 * link_budget(FEEDBACK_RATE_MAX_HZ).mcu_to_host_utilisation:.1f} %' in text


# ---- McuLink on an in-memory stream


class FakeMcu:
    """A stream that answers like the firmware, scripted by the test."""

    def __init__(self, version=PROTOCOL_VERSION, answer=True):
        self.version = version
        self.answer = answer
        self.decoder = FrameDecoder(HOST_TO_MCU)
        self.out = bytearray()
        self.seq = 0
        self.received = []
        self.closed = False

    def emit(self, frame_type, **values):
        self.out += frame_type(self.seq, **values).encode()
        self.seq = (self.seq + 1) & 0xFFFF

    def write(self, data):
        if self.closed:
            raise OSError(5, 'Input/output error')
        for frame in self.decoder.feed(data):
            self.received.append(frame)
            if not self.answer:
                continue
            if isinstance(frame, Hello):
                self.emit(HelloAck, protocol_version=self.version, firmware_name='fake')
            elif not isinstance(frame, SetDuty):
                result = AckResult.INVALID_VALUE if isinstance(frame, SetEnable) else 0
                self.emit(Ack, acked_opcode=frame.OPCODE, acked_seq=frame.seq, result=result)
        return len(data)

    @property
    def in_waiting(self):
        if self.closed:
            raise OSError(5, 'Input/output error')
        return len(self.out)

    def read(self, n):
        data, self.out = bytes(self.out[:n]), self.out[n:]
        return data

    def close(self):
        self.closed = True


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        self.t += 0.001   # every look at the clock costs a millisecond
        return self.t


def test_link_handshake_commands_and_stats():
    mcu = FakeMcu()
    link = McuLink(mcu, port='fake', clock=FakeClock())
    hello = link.handshake(timeout=1.0)
    assert hello.firmware_name == 'fake' and link.hello is hello
    assert link.configure(DEFAULT_CONFIG).ok
    with pytest.raises(CommandRefusedError, match='SET_ENABLE: INVALID_VALUE'):
        link.set_enabled(True)
    assert link.set_enabled(True, check=False).result == AckResult.INVALID_VALUE
    seq = link.send_duty(0.5)
    assert mcu.received[-1] == SetDuty(seq, 5000)
    mcu.emit(Feedback, mcu_time_us=1000, last_duty_seq=seq, duty_counts=5000)
    mcu.seq += 3   # three frames lost on the way
    mcu.emit(Feedback, mcu_time_us=6000, last_duty_seq=seq, duty_counts=5000)
    first = link.read_feedback(timeout=0.1)
    assert first.duty == 0.5
    assert link.read_feedback(timeout=0.1).mcu_time_us == 6000
    assert link.stats.lost_frames == 3
    assert link.stats.latency_samples == 1 and link.stats.latency_last > 0.0
    assert link.mcu_time == pytest.approx(0.006)
    # A reboot: the clock restarts and RESET_BROWN_OUT appears.
    mcu.emit(Feedback, mcu_time_us=500, faults=int(FaultFlags.RESET_BROWN_OUT))
    assert link.poll(timeout=0.1)[0].mcu_time_us == 500
    assert link.stats.mcu_resets == 1
    assert link.read_feedback(timeout=0.01) is None


def test_the_copies_of_a_feedback_frame_are_taken_once():
    mcu = FakeMcu()
    link = McuLink(mcu, port='fake', clock=FakeClock())
    wire = Feedback(7, mcu_time_us=1000).encode()
    mcu.out += wire * FEEDBACK_COPIES
    broken = bytearray(Feedback(8, mcu_time_us=6000).encode())
    broken[3] ^= 0x40                 # the first copy of the next one arrives corrupted
    mcu.out += broken + Feedback(8, mcu_time_us=6000).encode() * (FEEDBACK_COPIES - 1)
    assert [f.mcu_time_us for f in link.poll(timeout=0.1)] == [1000, 6000]
    assert link.stats.duplicate_frames == 2 * FEEDBACK_COPIES - 3
    assert link.stats.lost_frames == 0 and link.stats.decoder.errors == 1


def test_link_unwraps_the_mcu_clock():
    mcu = FakeMcu()
    link = McuLink(mcu, clock=FakeClock())
    mcu.emit(Feedback, mcu_time_us=0xFFFFFFFF - 2000)
    mcu.emit(Feedback, mcu_time_us=3000)
    link.poll(timeout=0.1)
    assert link.mcu_time == pytest.approx((2 ** 32 + 3000) * 1e-6)
    assert link.stats.mcu_resets == 0


def test_a_frame_not_newer_than_the_last_is_dropped_and_counted():
    mcu = FakeMcu()
    link = McuLink(mcu, clock=FakeClock())
    mcu.seq = 10
    mcu.emit(Feedback, mcu_time_us=50_000)
    connected = int(StatusFlags.CONNECTED)
    mcu.out += Feedback(5, mcu_time_us=20_000, status=connected).encode()  # replayed
    mcu.out += Ack(9, acked_opcode=3, acked_seq=1).encode()     # overtaken
    mcu.out += Feedback(10 + 0x8000, mcu_time_us=60_000).encode()  # half a turn on: not newer
    assert [f.seq for f in link.poll(timeout=0.1)] == [10]
    assert link.stats.stale_frames == 3 and link.latest_feedback.seq == 10
    # A reboot numbers from 0 again, with its clock restarted and RESET_BROWN_OUT: taken.
    mcu.out += Feedback(0, mcu_time_us=900, faults=int(FaultFlags.RESET_BROWN_OUT)).encode()
    assert [f.seq for f in link.poll(timeout=0.1)] == [0]
    assert link.stats.mcu_resets == 1 and link.stats.stale_frames == 3


def test_feedback_age_is_judged_by_the_mcu_clock():
    clock = FeedbackClock(drift=0.005)
    # 200 Hz with 1-3 ms of transit: ages stay within the jitter.
    ages = [clock.age(5e-3 * k + 1e-3 * (1 + k % 3), 5e-3 * k) for k in range(200)]
    assert max(ages) == pytest.approx(2e-3, abs=1e-4)
    # An MCU clock 0.4 % slow (within the drift) is followed: no sample looks stale.
    slow = FeedbackClock(drift=0.005)
    ages = [slow.age(5e-3 * k + 1e-3, 5e-3 * k * 0.996) for k in range(20000)]
    assert max(ages) < 1e-3
    # A host that stalled 3 s reads the samples buffered meanwhile all at once: their age is
    # the time they waited, less the drift allowed over the gap (15 ms).
    t = 1.0 + 3.0
    ages = [clock.age(t, 1.0 + 5e-3 * k) for k in range(601)]
    assert ages[0] == pytest.approx(3.0 - 1e-3 - 0.015, abs=1e-3)
    assert sum(a > 0.025 for a in ages) == 592 and ages[-1] == 0.0
    clock.reset()
    assert clock.age(10.0, 2.0) == 0.0


def test_the_link_drops_feedback_older_than_its_bound():
    mcu = FakeMcu()
    now = [0.0]
    link = McuLink(mcu, clock=lambda: now[0], max_feedback_age=0.025)
    for k in range(10):                  # fresh, 1 ms of transit
        mcu.emit(Feedback, mcu_time_us=5000 * k)
        now[0] = 5e-3 * k + 1e-3
        assert len(link.poll()) == 1
    now[0] += 3.0                        # the host stalls; 600 samples wait in the buffer
    for k in range(10, 610):
        mcu.emit(Feedback, mcu_time_us=5000 * k)
    taken = link.poll()
    # Judged against the freshest of the burst: those that waited 0-25 ms are taken.
    assert [now[0] - 1e-3 - f.mcu_time_us * 1e-6 for f in taken] == pytest.approx(
        [0.025, 0.02, 0.015, 0.01, 0.005, 0.0], abs=1e-6)
    assert link.stats.stale_feedback == 594 and link.feedback_age == pytest.approx(0.0)


def test_link_version_mismatch_and_timeouts():
    link = McuLink(FakeMcu(version=1), clock=FakeClock())
    with pytest.raises(VersionMismatchError, match=f'host speaks {PROTOCOL_VERSION}'):
        link.handshake(timeout=1.0)
    silent = McuLink(FakeMcu(answer=False), clock=FakeClock())
    with pytest.raises(LinkTimeoutError, match='HELLO_ACK'):
        silent.handshake(timeout=0.3)
    with pytest.raises(LinkTimeoutError, match='ACK to SET_CONFIG'):
        silent.configure(DEFAULT_CONFIG, timeout=0.05, retries=1)
    # Two retries: three SET_CONFIG frames went out.
    assert len(silent.stream.received) >= 2


def test_link_down_is_a_link_error():
    mcu = FakeMcu()
    link = McuLink(mcu, port='fake', clock=FakeClock())
    mcu.close()
    with pytest.raises(LinkDownError, match='fake'):
        link.send_duty(0.1)
    with pytest.raises(LinkError):
        link.poll(timeout=0.01)
    with pytest.raises(LinkDownError):
        McuLink.open('/nonexistent/tty-bowden')


def test_core_imports_without_rclpy():
    code = ('import sys; sys.modules["rclpy"] = None; '
            'import bowden_servo_ros.core.link.protocol, bowden_servo_ros.core.link.mcu_emulator, '
            'bowden_servo_ros.tools.mcu_emulator')
    subprocess.run([sys.executable, '-c', code], check=True, cwd=REPO,
                   env={'PYTHONPATH': str(REPO / 'src' / 'bowden_servo_ros')})


# ---- delivery at 1 % byte corruption (seeded streams; bench_protocol.py prints the figures)


def _six_channel_feedback(seq):
    return FeedbackN(seq, 5000 * seq, 1437, 7, 0, seq,
                     [((seq * 7 + 300 * i) % 4096, (seq * 13 + 1000 * i) % 10001, 0,
                       (seq + i) % 251) for i in range(6)])


def _delivered(wires, rate, seed, decoder):
    """The frames ``decoder`` delivers from the concatenated ``wires`` with bytes corrupted."""
    stream, changed = corrupt_bytes(b''.join(wires), rate, random.Random(seed))
    got = []
    for start in range(0, len(stream), 64):   # in chunks, as a port delivers them
        got += decoder.feed(stream[start:start + 64])
    return got, changed


def test_feedback_n_delivery_at_one_percent_byte_corruption():
    sent = [_six_channel_feedback(seq) for seq in range(4000)]
    decoder = FrameDecoder(MCU_TO_HOST, channels=6)
    got, changed = _delivered([f.encode() for f in sent], 0.01, 13, decoder)
    assert changed == pytest.approx(0.01 * 4000 * 60, rel=0.05)
    by_seq = {f.seq: f for f in sent}
    assert all(by_seq[f.seq] == f for f in got)   # nothing corrupted gets through
    delivered = len({f.seq for f in got}) / len(sent)
    assert delivered >= 0.95
    # The parity did the work: without it only 0.99^59 = 55 % would arrive whole. Some came
    # from the end of a run merged by a corrupted delimiter.
    assert decoder.stats.fec_corrected > 0.3 * len(sent)
    assert 0 < decoder.stats.tail_recovered < 0.02 * len(sent)


def test_set_duty_n_delivery_at_one_percent_byte_corruption():
    sent = [SetDutyN(seq, [(seq * 17 + 1000 * i) % 10001 for i in range(6)])
            for seq in range(4000)]
    decoder = FrameDecoder(HOST_TO_MCU)
    got, _ = _delivered([f.encode() * SET_DUTY_COPIES for f in sent], 0.01, 14, decoder)
    by_seq = {f.seq: f for f in sent}
    assert all(by_seq[f.seq] == f for f in got)
    delivered = len({f.seq for f in got}) / len(sent)
    assert delivered >= 0.95
    assert len(got) < (SET_DUTY_COPIES - 0.1) * len(sent)   # some copies were hit
    # One copy alone would fall short (0.99^19 = 83 %): the copies are what delivers.
    alone, _ = _delivered([f.encode() for f in sent], 0.01, 14, FrameDecoder(HOST_TO_MCU))
    assert len(alone) < 0.9 * len(sent)
