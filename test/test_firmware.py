"""Tests of the firmware: build and size, its C codec and safety against Python, simavr.

Three layers, each skipped with its reason when its tools are missing (set
BOWDEN_REQUIRE_FIRMWARE_TESTS=1, as CI does, to make a missing tool a failure):

* avr-gcc: build the firmware into a temp dir and check flash / RAM use;
* gcc: compile bsp_protocol.c and safety.c for the host and drive them through ctypes
  against core/link/protocol.py and FirmwareSafety (shared vectors, hypothesis);
* simavr + libsimavr-dev: run the firmware ELF in real time with its UART on a pty and talk
  to it with McuLink, exactly as the hardware_interface node will.
"""

import ctypes
from ctypes import c_char, c_uint16, c_uint32, c_uint8
from dataclasses import asdict
import json
import os
from pathlib import Path
import re
import shutil
import struct
import subprocess
import time

from bowden_servo_ros.core.link.mcu_emulator import FirmwareSafety
from bowden_servo_ros.core.link.mcu_link import McuLink
from bowden_servo_ros.core.link import protocol
from bowden_servo_ros.core.link.protocol import (
    Ack, AckResult, ADC_FULL_SCALE, ChannelFeedback, ClearFault, ClearFaultN, cobs_encode, crc16,
    FaultFlags, Feedback, FeedbackN, Frame, FrameDecoder, Hello, HelloAck, McuConfig,
    POT_RAIL_MARGIN, ResetCause, SetConfig, SetConfigN, SetDuty, SetDutyN, SetEnable,
    StatusFlags, THERMAL_LIMIT_CEILING_DK, WATCHDOG_CEILING_MS,
)
from hypothesis import given, settings, strategies as st
import pytest

REPO = Path(__file__).resolve().parents[1]
FIRMWARE = REPO / 'firmware'
VECTORS = json.loads((FIRMWARE / 'test' / 'vectors.json').read_text())
REQUIRE = os.environ.get('BOWDEN_REQUIRE_FIRMWARE_TESTS') == '1'
FLASH_LIMIT = 16384   # bytes; the ATmega328P has 32768, Optiboot takes 512
RAM_LIMIT = 1024      # bytes of .data + .bss; the ATmega328P has 2048
WAIT = 2.0            # s
u8, u16, u32 = st.integers(0, 0xFF), st.integers(0, 0xFFFF), st.integers(0, 0xFFFFFFFF)


def need(condition, reason):
    if not condition:
        if REQUIRE:
            pytest.fail(f'{reason} (BOWDEN_REQUIRE_FIRMWARE_TESTS=1)')
        pytest.skip(reason)


def make(build, *targets):
    return subprocess.run(['make', '-C', str(FIRMWARE), f'BUILD={build}', *targets],
                          capture_output=True, text=True, check=True)


@pytest.fixture(scope='module')
def build_dir(tmp_path_factory):
    return tmp_path_factory.mktemp('firmware')


# ---- the AVR build


@pytest.fixture(scope='module')
def avr_build(build_dir):
    need(shutil.which('avr-gcc') and shutil.which('avr-size'),
         'avr-gcc not installed (apt-get install gcc-avr avr-libc)')
    return make(build_dir, 'all')


def test_firmware_builds_and_fits(avr_build, build_dir):
    flash = int(re.search(r'^flash: (\d+) bytes', avr_build.stdout, re.MULTILINE).group(1))
    ram = int(re.search(r'^ram: (\d+) bytes', avr_build.stdout, re.MULTILINE).group(1))
    print(f'flash {flash} B, RAM {ram} B')
    assert 1000 < flash <= FLASH_LIMIT
    assert 100 < ram <= RAM_LIMIT
    assert (build_dir / 'bowden_servo.hex').read_text().startswith(':')
    # avr-size agrees with what make printed
    size = subprocess.run(['avr-size', '-B', str(build_dir / 'bowden_servo.elf')],
                          capture_output=True, text=True, check=True).stdout.split('\n')[1]
    text, data, bss = (int(v) for v in size.split()[:3])
    assert (text + data, data + bss) == (flash, ram)


# ---- the C codec and safety on the host


class CFrame(ctypes.Structure):
    _fields_ = [('opcode', c_uint8), ('seq', c_uint16), ('body_len', c_uint8),
                ('body', c_uint8 * 27)]


class CDecoder(ctypes.Structure):
    _fields_ = [('buf', c_uint8 * 33), ('len', c_uint8), ('overflow', c_uint8),
                ('in_error', c_uint8), ('frames', c_uint16), ('crc_errors', c_uint16),
                ('framing_errors', c_uint16), ('format_errors', c_uint16),
                ('resyncs', c_uint16)]


class CConfig(ctypes.Structure):
    _fields_ = [(name, c_uint16) for name in (
        'watchdog_timeout_ms', 'duty_cap_counts', 'thermal_limit_dk', 'feedback_rate_hz',
        'pot_open_below', 'pot_shorted_above')]


class CFeedback(ctypes.Structure):
    _fields_ = [('mcu_time_us', c_uint32), ('pot_counts', c_uint16), ('supply_counts', c_uint16),
                ('duty_counts', c_uint16), ('status', c_uint8), ('faults', c_uint8),
                ('last_duty_seq', c_uint16), ('thermal_load', c_uint16), ('rx_errors', c_uint8)]


class CHelloAck(ctypes.Structure):
    _fields_ = [('protocol_version', c_uint8), ('firmware_version', c_uint16),
                ('firmware_name', c_char * 8), ('reset_cause', c_uint8),
                ('pwm_frequency_hz', c_uint16), ('supply_full_scale_mv', c_uint16),
                ('channels', c_uint8)]


class CSafety(ctypes.Structure):
    _fields_ = [('cfg', CConfig), ('enabled', c_uint8), ('faults', c_uint8),
                ('duty_cmd', c_uint16), ('duty_ceiling', c_uint16), ('power_full', c_uint32),
                ('last_cmd_ms', c_uint32), ('heat_wire_uj', c_uint32),
                ('heat_tube_uj', c_uint32), ('wire_rise_mk', c_uint32),
                ('rise_limit_mk', c_uint32), ('pot_low', c_uint8), ('pot_high', c_uint8)]


class CChannelFeedback(ctypes.Structure):
    _fields_ = [('pot_counts', c_uint16), ('duty_counts', c_uint16), ('faults', c_uint8),
                ('thermal_load', c_uint8)]


def c_feedback_n(channels):
    """struct bsp_feedback_n of a build with ``channels`` channels."""
    class CFeedbackN(ctypes.Structure):
        _fields_ = [('mcu_time_us', c_uint32), ('supply_counts', c_uint16), ('status', c_uint8),
                    ('rx_errors', c_uint8), ('last_duty_seq', c_uint16),
                    ('ch', CChannelFeedback * channels)]
    return CFeedbackN


def load_host_lib(path):
    """The host build of bsp_protocol.c and safety.c, with its prototypes."""
    lib = ctypes.CDLL(str(path))
    lib.bsp_crc16.restype = c_uint16
    lib.bsp_crc16.argtypes = [ctypes.c_char_p, c_uint8, c_uint16]
    lib.bsp_cobs_encode.restype = c_uint8
    lib.bsp_cobs_encode.argtypes = [ctypes.c_char_p, c_uint8, ctypes.c_void_p]
    lib.bsp_frame_encode.restype = c_uint8
    lib.bsp_frame_encode.argtypes = [c_uint8, c_uint16, ctypes.c_char_p, c_uint8,
                                     ctypes.c_void_p]
    lib.bsp_decoder_push.restype = c_uint8
    lib.bsp_decoder_push.argtypes = [ctypes.POINTER(CDecoder), c_uint8, ctypes.POINTER(CFrame)]
    for name in ('bsp_pack_feedback', 'bsp_pack_hello_ack', 'bsp_pack_config', 'bsp_pack_ack'):
        getattr(lib, name).restype = c_uint8
    lib.bsp_pack_ack.argtypes = [c_uint8, c_uint16, c_uint8, ctypes.c_void_p]
    for name in ('safety_configure', 'safety_set_enabled', 'safety_command', 'safety_clear'):
        getattr(lib, name).restype = c_uint8
    lib.safety_set_enabled.argtypes = [ctypes.POINTER(CSafety), c_uint8, c_uint32]
    lib.safety_command.argtypes = [ctypes.POINTER(CSafety), c_uint16, c_uint32]
    lib.safety_clear.argtypes = [ctypes.POINTER(CSafety), c_uint8, c_uint32]
    lib.safety_pot_sample.argtypes = [ctypes.POINTER(CSafety), c_uint16]
    lib.safety_supply_sample.argtypes = [ctypes.POINTER(CSafety), c_uint16]
    lib.safety_tick.argtypes = [ctypes.POINTER(CSafety), c_uint32]
    lib.safety_output.restype = c_uint16
    lib.safety_thermal_load.restype = c_uint16
    lib.safety_thermal_load_n.restype = c_uint8
    lib.bsp_pack_feedback_n.restype = c_uint8
    lib.bsp_rs_parity.argtypes = [ctypes.c_char_p, c_uint8, ctypes.c_void_p]
    lib.bsp_frame_encode_fec.restype = c_uint8
    lib.bsp_frame_encode_fec.argtypes = [c_uint8, c_uint16, ctypes.c_char_p, c_uint8,
                                         ctypes.c_void_p]
    return lib


@pytest.fixture(scope='module')
def host_libs(build_dir):
    """host_libs(n): the host library built with CHANNELS=n (each built once)."""
    need(shutil.which('gcc'), 'gcc not installed: the C codec cannot be tested on the host')
    built = {}

    def get(channels):
        if channels not in built:
            out = build_dir / f'host{channels}'
            make(out, 'host', f'CHANNELS={channels}')
            built[channels] = load_host_lib(out / 'libbsp_host.so')
        return built[channels]
    return get


@pytest.fixture(scope='module')
def lib(host_libs):
    return host_libs(1)


def c_encode(lib, opcode, seq, body):
    out = ctypes.create_string_buffer(40)
    n = lib.bsp_frame_encode(opcode, seq, body, len(body), out)
    return out.raw[:n]


def c_decode(lib, data, decoder=None):
    decoder = decoder or CDecoder()
    frame = CFrame()
    got = []
    for byte in data:
        if lib.bsp_decoder_push(ctypes.byref(decoder), byte, ctypes.byref(frame)):
            got.append((frame.opcode, frame.seq, bytes(frame.body[:frame.body_len])))
    return got, decoder


def c_pack(lib, frame):
    """Pack the body of a frame as the firmware does (for the frames the firmware sends)."""
    body = ctypes.create_string_buffer(32)
    if isinstance(frame, Feedback):
        values = CFeedback(*(getattr(frame, name) for name, _ in CFeedback._fields_))
        n = lib.bsp_pack_feedback(ctypes.byref(values), body)
    elif isinstance(frame, HelloAck):
        values = CHelloAck(frame.protocol_version, frame.firmware_version,
                           frame.firmware_name.encode('ascii'), frame.reset_cause,
                           frame.pwm_frequency_hz, frame.supply_full_scale_mv, frame.channels)
        n = lib.bsp_pack_hello_ack(ctypes.byref(values), body)
    elif isinstance(frame, SetConfig):
        values = CConfig(*(getattr(frame, name) for name, _ in CConfig._fields_))
        n = lib.bsp_pack_config(ctypes.byref(values), body)
    elif isinstance(frame, Ack):
        n = lib.bsp_pack_ack(frame.acked_opcode, frame.acked_seq, frame.result, body)
    else:
        return None
    return body.raw[:n]


def vector_channels(case):
    """The channel count a vector frame needs of the C build (1 for the single-channel ones)."""
    if case['type'] == 'SetDutyN':
        return len(bytes.fromhex(case['body'])) // 2
    return 6 if case['type'].endswith('N') else 1


def c_pack_feedback_n(lib, frame):
    values = c_feedback_n(frame.channel_count)(
        frame.mcu_time_us, frame.supply_counts, frame.status, frame.rx_errors,
        frame.last_duty_seq, (CChannelFeedback * frame.channel_count)(
            *(CChannelFeedback(c.pot_counts, c.duty_counts, c.faults, c.thermal_load)
              for c in frame.channels)))
    body = ctypes.create_string_buffer(64)
    n = lib.bsp_pack_feedback_n(ctypes.byref(values), body)
    return body.raw[:n]


def c_encode_fec(lib, seq, body):
    out = ctypes.create_string_buffer(64)
    n = lib.bsp_frame_encode_fec(protocol.Opcode.FEEDBACK_N, seq, body, len(body), out)
    return out.raw[:n]


def c_rs_parity(lib, data):
    parity = ctypes.create_string_buffer(6)
    lib.bsp_rs_parity(data, len(data), parity)
    return parity.raw


def test_c_matches_shared_vectors(host_libs):
    lib = host_libs(1)
    for case in VECTORS['crc16']:
        data = bytes.fromhex(case['data'])
        assert lib.bsp_crc16(data, len(data), 0xFFFF) == case['crc']
    for case in VECTORS['cobs']:
        data, encoded = bytes.fromhex(case['data']), bytes.fromhex(case['encoded'])
        if len(encoded) > 255:
            continue   # the C API takes uint8_t lengths; frames are at most 60 bytes
        out = ctypes.create_string_buffer(300)
        n = lib.bsp_cobs_encode(data, len(data), out)
        assert out.raw[:n] == encoded
    for case in VECTORS['frames']:
        lib = host_libs(vector_channels(case))
        body, wire = bytes.fromhex(case['body']), bytes.fromhex(case['wire'])
        seq = case['fields']['seq']
        assert c_encode(lib, case['opcode'], seq, body) == wire
        assert c_decode(lib, wire)[0] == [(case['opcode'], seq, body)], case['type']
        frame = Frame.decode(wire)
        packed = c_pack(lib, frame)
        if packed is not None:
            assert packed == body, case['type']
    for case in VECTORS['fec_frames']:
        lib = host_libs(case['channels'])
        frame = Frame.decode(bytes.fromhex(case['wire']))
        body = c_pack_feedback_n(lib, frame)
        assert body.hex() == case['body']
        assert c_encode_fec(lib, case['fields']['seq'], body).hex() == case['wire']
        assert c_rs_parity(lib, bytes.fromhex(case['code'])).hex() == case['parity']
    rs = VECTORS['reed_solomon']
    assert (rs['primitive_polynomial'], rs['parity_bytes']) == (0x11D, 6)
    for case in rs['cases']:
        assert c_rs_parity(lib, bytes.fromhex(case['message'])).hex() == case['parity']


def test_c_single_channel_build_knows_no_n_frames(host_libs):
    """CHANNELS=1 keeps version 3's frames: the _N opcodes are unknown to its decoder."""
    for frame in (SetDutyN(1, (0, 0)), SetConfigN(2, 0), ClearFaultN(3, 0)):
        got, decoder = c_decode(host_libs(1), frame.encode())
        assert got == [] and decoder.format_errors == 1


# ---- Reed-Solomon, checked against the spec's own definition (no codec shared)


def _gf_tables():
    exp, log, x = [0] * 255, [0] * 256, 1
    for i in range(255):
        exp[i], log[x] = x, i
        x = (x << 1) ^ (0x11D if x & 0x80 else 0)
    return exp, log


GF_EXP, GF_LOG = _gf_tables()


def gf_syndrome(word, root_power):
    """The word as a polynomial (first byte highest degree) evaluated at alpha^root_power."""
    value = 0
    for byte in word:
        if value:
            value = GF_EXP[(GF_LOG[value] + root_power) % 255]
        value ^= byte
    return value


def test_c_rs_codewords_have_zero_syndromes_for_every_single_byte(lib):
    # Every feedback byte value and every table entry it reaches, at every parity position.
    for byte in range(256):
        word = bytes([byte]) + c_rs_parity(lib, bytes([byte]))
        assert [gf_syndrome(word, j) for j in range(6)] == [0] * 6, byte
        assert c_rs_parity(lib, bytes([byte, 0, 0])) == c_rs_parity(lib, bytes([byte]) + b'\0\0')


@settings(derandomize=True, max_examples=300)
@given(st.binary(min_size=1, max_size=249))
def test_c_rs_codewords_have_zero_syndromes(lib, data):
    word = data + c_rs_parity(lib, data)
    assert [gf_syndrome(word, j) for j in range(6)] == [0] * 6
    # and a single changed byte is seen by every syndrome
    bad = bytes([word[0] ^ 0x5A]) + word[1:]
    assert all(gf_syndrome(bad, j) for j in range(6))


channel_records = st.builds(ChannelFeedback, u16, u16, u8, u8)


@st.composite
def feedback_n_frames(draw):
    n = draw(st.integers(2, 6))
    return FeedbackN(draw(u16), draw(u32), draw(u16), draw(u8), draw(u8), draw(u16),
                     tuple(draw(channel_records) for _ in range(n)))


@settings(derandomize=True, max_examples=300, deadline=None)
@given(feedback_n_frames(), st.data())
def test_c_feedback_n_is_the_codecs_and_survives_three_byte_errors(host_libs, frame, data):
    lib = host_libs(frame.channel_count)
    body = c_pack_feedback_n(lib, frame)
    wire = c_encode_fec(lib, frame.seq, body)
    assert wire == frame.encode() and len(wire) == FeedbackN.wire_size(frame.channel_count)
    # Up to 3 bytes of the run replaced by other non-zero values (a 0x00 would split it):
    # the host's decoder corrects them back to the frame. Not the code bytes of the parity's
    # COBS: without them the parity is unreadable and only the uncorrected try counts.
    run = bytearray(wire[:-1])
    codes, i = set(), len(run) - 7
    while i < len(run):
        codes.add(i)
        i += run[i]
    positions = [i for i in range(len(run)) if i not in codes]
    for i in data.draw(st.sets(st.sampled_from(positions), min_size=1, max_size=3)):
        run[i] = data.draw(st.integers(1, 255).filter(lambda v, old=run[i]: v != old))
    decoder = FrameDecoder(channels=frame.channel_count)
    assert decoder.feed(bytes(run) + b'\0') == [frame]
    assert decoder.stats.frames == 1


mcu_frames = st.one_of(
    st.builds(Feedback, u16, u32, u16, u16, u16, u8, u8, u16, u16, u8),
    st.builds(HelloAck, u16, u8, u16,
              st.text(st.characters(min_codepoint=1, max_codepoint=127), max_size=8),
              u8, u16, u16, st.integers(1, 6)),
    st.builds(Ack, u16, u8, u16, u8),
    st.builds(SetConfig, u16, u16, u16, u16, u16, u16, u16),
)
host_frames = st.one_of(
    st.builds(Hello, u16, u8), st.builds(SetDuty, u16, st.integers(0, 10000)),
    st.builds(SetEnable, u16, u8), st.builds(ClearFault, u16, u8), mcu_frames)


@settings(derandomize=True, max_examples=300)
@given(mcu_frames)
def test_c_encoder_matches_python_byte_for_byte(lib, frame):
    assert c_encode(lib, frame.OPCODE, frame.seq, c_pack(lib, frame)) == frame.encode()


@settings(derandomize=True, max_examples=300)
@given(host_frames)
def test_c_decoder_reads_python_frames(lib, frame):
    payload = frame.to_payload()
    assert c_decode(lib, frame.encode())[0] == [(frame.OPCODE, frame.seq, payload[3:-2])]


@settings(derandomize=True, max_examples=300)
@given(host_frames, st.data())
def test_c_decoder_rejects_single_byte_corruption(lib, frame, data):
    wire = frame.encode()
    i = data.draw(st.integers(0, len(wire) - 1))
    value = data.draw(st.integers(0, 255).filter(lambda v: v != wire[i]))
    got, decoder = c_decode(lib, wire[:i] + bytes([value]) + wire[i + 1:] + b'\x00')
    assert got == []
    assert decoder.crc_errors + decoder.framing_errors + decoder.format_errors >= 1


@settings(derandomize=True, max_examples=200)
@given(st.lists(st.one_of(st.binary(max_size=40), host_frames.map(lambda f: f.encode())),
                max_size=12))
def test_c_and_python_decoders_agree_on_any_stream(lib, pieces):
    stream = b''.join(pieces)
    got, c = c_decode(lib, stream)
    python = FrameDecoder()
    frames = python.feed(stream)
    # Python also range-checks fields (e.g. SetDuty above 10000); the firmware does that in
    # its handler, so compare only frames that Python accepts.
    assert [(f.OPCODE, f.seq, f.to_payload()[3:-2]) for f in frames] == [
        g for g in got if g in [(f.OPCODE, f.seq, f.to_payload()[3:-2]) for f in frames]]
    p = python.stats
    assert (c.crc_errors, c.framing_errors) == (p.crc_errors, p.framing_errors)
    assert c.frames + c.format_errors == p.frames + p.format_errors


safety_ops = st.lists(st.one_of(
    st.tuples(st.just('command'), st.integers(0, 10001)),
    st.tuples(st.just('tick'), st.integers(1, 400)),
    st.tuples(st.just('tick'), st.integers(2000, 6000)),
    st.tuples(st.just('pot'), st.sampled_from([0, 15, 16, 2048, 4079, 4080, 4095])),
    # Supply counts: 0 V, 4.2, 7, 10, 12, 13, 17.4 V and the ADC's full scale (28.5 V).
    st.tuples(st.just('supply'), st.sampled_from([0, 600, 1006, 1437, 1725, 1869, 2500,
                                                   4095])),
    st.tuples(st.just('enable'), st.integers(0, 1)),
    st.tuples(st.just('clear'), u8),
    st.tuples(st.just('configure'), st.tuples(
        st.sampled_from([5, 10, 50, 100, 250, 251, 5000]),
        st.sampled_from([0, 3000, 10000, 10001]),
        st.sampled_from([0, 9, 10, 20, 500, 1150, 1151, 65535]),
        st.sampled_from([9, 10, 200, 201, 250]), st.sampled_from([0, 16, 4000]),
        st.sampled_from([16, 4079, 4095, 4096]))),
), max_size=50)


class _Values:
    def __init__(self, values):
        for (name, _), value in zip(CConfig._fields_, values):
            setattr(self, name, value)


@settings(derandomize=True, max_examples=300, deadline=None)
@given(st.booleans(), st.integers(0, 0xFFFFFFFF), safety_ops)
def test_c_safety_matches_firmware_safety(lib, after_reset, start_ms, ops):
    c = CSafety()
    lib.safety_init(ctypes.byref(c), int(after_reset))
    py = FirmwareSafety(after_reset=after_reset)
    now = start_ms

    def same(where):
        assert (c.enabled, c.faults, c.duty_cmd, c.duty_ceiling, c.power_full, c.heat_wire_uj,
                c.heat_tube_uj, c.wire_rise_mk, c.rise_limit_mk, c.pot_low, c.pot_high) == (
            int(py.enabled), py.faults, py.duty_cmd, py.duty_ceiling, py.power_full,
            py.heat_wire_uj, py.heat_tube_uj, py.wire_rise_mk, py.rise_limit_mk, py.pot_low,
            py.pot_high), where
        assert lib.safety_output(ctypes.byref(c)) == py.output(), where
        assert lib.safety_thermal_load(ctypes.byref(c)) == py.thermal_load(), where

    same('init')
    for op, value in ops:
        if op == 'command':
            assert lib.safety_command(ctypes.byref(c), value, now) == int(py.command(value, now))
        elif op == 'tick':
            for _ in range(value):
                now = (now + 1) & 0xFFFFFFFF
                lib.safety_tick(ctypes.byref(c), now)
                py.tick(now)
        elif op == 'pot':
            lib.safety_pot_sample(ctypes.byref(c), value)
            py.pot_sample(value)
        elif op == 'supply':
            lib.safety_supply_sample(ctypes.byref(c), value)
            py.supply_sample(value)
        elif op == 'enable':
            assert lib.safety_set_enabled(ctypes.byref(c), value, now) == py.set_enabled(value,
                                                                                         now)
        elif op == 'clear':
            assert lib.safety_clear(ctypes.byref(c), value, now) == py.clear(value, now)
        else:
            config = CConfig(*value)
            assert lib.safety_configure(ctypes.byref(c), ctypes.byref(config)) == py.configure(
                _Values(value))
        same((op, value))


@settings(derandomize=True, max_examples=300)
@given(st.integers(0, 110_000), st.integers(10, THERMAL_LIMIT_CEILING_DK))
def test_c_thermal_load_n_is_the_single_channel_load_in_250ths(lib, rise_mk, limit_dk):
    """FEEDBACK_N's 0..250 thermal_load: FEEDBACK's 0..10000 divided by 40, truncated."""
    c = CSafety()
    lib.safety_init(ctypes.byref(c), 0)
    c.wire_rise_mk, c.cfg.thermal_limit_dk = rise_mk, limit_dk
    load = lib.safety_thermal_load(ctypes.byref(c))
    assert lib.safety_thermal_load_n(ctypes.byref(c)) == load // 40
    assert (load // 40 == 250) == (rise_mk >= 100 * limit_dk)


# ---- simavr


@pytest.fixture(scope='module')
def sim_build(build_dir):
    need(shutil.which('avr-gcc'), 'avr-gcc not installed (apt-get install gcc-avr avr-libc)')
    need(Path('/usr/include/simavr/sim_avr.h').exists(),
         'libsimavr-dev not installed (apt-get install simavr libsimavr-dev)')
    make(build_dir, 'sim')
    return build_dir


class Sim:
    """bsv_sim running the test build of the firmware."""

    def __init__(self, build, *args):
        self.proc = subprocess.Popen(
            [str(build / 'bsv_sim'), str(build / 'bowden_servo_sim.elf'), *args],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        self.port = self.proc.stdout.readline().strip()
        assert self.port.startswith('/dev/'), self.port

    def command(self, line):
        self.proc.stdin.write(line + '\n')
        self.proc.stdin.flush()

    def pwm(self):
        self.command('pwm')
        reply = self.proc.stdout.readline()
        return {k: float(v) for k, v in re.findall(r'(\w+)=([\d.]+)', reply)}

    def close(self):
        if self.proc.poll() is None:
            self.command('quit')
            try:
                self.proc.wait(timeout=WAIT)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


@pytest.fixture
def sim(sim_build):
    s = Sim(sim_build)
    yield s
    s.close()


@pytest.fixture
def sim_link(sim):
    with McuLink.open(sim.port) as link:
        yield link


def wait_feedback(link, predicate, timeout=WAIT):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        frame = link.read_feedback(timeout=0.05)
        if frame is not None and predicate(frame):
            return frame
    pytest.fail(f'no matching feedback within {timeout} s (last {link.latest_feedback})')


def session(link, config):
    link.handshake(timeout=WAIT)
    link.configure(config)
    link.clear_fault()
    link.set_enabled(True)


def test_sim_handshake_and_feedback_rate(sim_link):
    hello = sim_link.handshake(timeout=WAIT)
    assert hello.firmware == 'bsv-fw 4.0' and hello.reset_cause == ResetCause.POWER_ON
    assert hello.channels == 1 and hello.protocol_version == 4
    assert hello.pwm_frequency_hz == 8000 and hello.supply_full_scale_mv == 28488
    frames = [wait_feedback(sim_link, lambda f: f.status & StatusFlags.CONNECTED)]
    # Opening the port can catch the MCU mid-frame: that first fragment may fail its CRC.
    # From the first whole frame on, nothing may be lost or rejected.
    lost, errors = sim_link.stats.lost_frames, sim_link.stats.decoder.errors
    while len(frames) < 100:
        frame = sim_link.read_feedback(timeout=0.2)
        assert frame is not None
        frames.append(frame)
    span = (frames[-1].mcu_time_us - frames[0].mcu_time_us) * 1e-6
    assert (len(frames) - 1) / span == pytest.approx(200.0, rel=0.01)
    assert sim_link.stats.lost_frames == lost and sim_link.stats.decoder.errors == errors
    assert frames[-1].fault_flags == FaultFlags.RESET_BROWN_OUT
    assert sim_link.supply_volts() == pytest.approx(10.0, abs=0.1)   # 1754 mV at A1
    assert frames[-1].pot_counts == pytest.approx(2048, abs=8)        # 2500 mV at A0


def test_sim_pwm_duty_cap_and_off(sim, sim_link):
    session(sim_link, McuConfig(duty_cap_counts=8000))
    seq = sim_link.send_duty(0.3)
    wait_feedback(sim_link, lambda f: f.last_duty_seq == seq)
    pwm = sim.pwm()
    assert pwm['frequency'] == 8000.0 and pwm['connected'] == 1
    assert pwm['duty'] == pytest.approx(0.3, abs=1e-3)
    seq = sim_link.send_duty(0.95)
    frame = wait_feedback(sim_link, lambda f: f.last_duty_seq == seq)
    assert frame.duty_counts == 8000 and frame.faults & FaultFlags.DUTY_CAPPED
    assert sim.pwm()['duty'] == pytest.approx(0.8, abs=1e-3)
    seq = sim_link.send_duty(0.0)
    wait_feedback(sim_link, lambda f: f.last_duty_seq == seq)
    pwm = sim.pwm()
    assert pwm['connected'] == 0 and pwm['duty'] == 0.0   # OC1A off, pin driven low


def test_sim_watchdog_latch_and_clear(sim, sim_link):
    session(sim_link, McuConfig(watchdog_timeout_ms=50, duty_cap_counts=8000))
    sim_link.send_duty(0.5)
    wait_feedback(sim_link, lambda f: f.duty_counts == 5000)
    frame = wait_feedback(sim_link, lambda f: f.faults & FaultFlags.WATCHDOG_TRIPPED,
                          timeout=0.5)
    assert frame.duty_counts == 0 and sim.pwm()['duty'] == 0.0
    seq = sim_link.send_duty(0.5)
    assert wait_feedback(sim_link, lambda f: f.last_duty_seq == seq).duty_counts == 0
    assert sim_link.clear_fault().ok
    seq = sim_link.send_duty(0.5)
    assert wait_feedback(sim_link, lambda f: f.last_duty_seq == seq).duty_counts == 5000


def test_sim_thermal_budget(sim_link):
    # A 2 K limit on the wire's rise is 0.106 J in the wire's own 0.053 J/K: at 10 V (24.5 W
    # on R_A) full duty reaches it in about 5 ms.
    session(sim_link, McuConfig(thermal_limit_dk=20))
    deadline = time.monotonic() + WAIT
    frame = None
    while not (frame and frame.faults & FaultFlags.THERMAL_BUDGET_SPENT):
        assert time.monotonic() < deadline
        sim_link.send_duty(1.0)
        frame = sim_link.read_feedback(timeout=0.05)
    assert frame.duty_counts == 0 and frame.thermal_load > 9000   # leaking since the trip


def loosening_configs():
    """SET_CONFIG bodies past a compiled ceiling, each with the others at their boot value."""
    return ({'watchdog_timeout_ms': WATCHDOG_CEILING_MS + 1}, {'watchdog_timeout_ms': 5000},
            {'thermal_limit_dk': THERMAL_LIMIT_CEILING_DK + 1}, {'thermal_limit_dk': 65535},
            # a pot threshold at (or near) its rail never trips
            {'pot_open_below': 0}, {'pot_open_below': POT_RAIL_MARGIN - 1},
            {'pot_shorted_above': ADC_FULL_SCALE}, {'pot_shorted_above': ADC_FULL_SCALE - 3})


def test_the_codec_holds_the_firmwares_own_ceilings():
    """The host's copies of device.h's constants (protocol.py) are the compiled ones."""
    defines = {name: int(value) for name, value in re.findall(
        r'^#define (\w+) (\d+)[uUlL]*\s', (FIRMWARE / 'src/device.h').read_text(), re.M)}
    mirrored = {'WATCHDOG_CEILING_MS': 'WATCHDOG_CEILING_MS',
                'THERMAL_LIMIT_CEILING_DK': 'THERMAL_LIMIT_CEILING_DK',
                'POWER_CEILING_MW': 'POWER_CEILING_MW',
                'POT_RAIL_MARGIN_COUNTS': 'POT_RAIL_MARGIN',
                'DEVICE_WIRE_HEAT_CAPACITY_UJ_PER_K': 'DEVICE_WIRE_HEAT_CAPACITY_UJ_PER_K',
                'DEVICE_TUBE_HEAT_CAPACITY_UJ_PER_K': 'DEVICE_TUBE_HEAT_CAPACITY_UJ_PER_K',
                'DEVICE_WIRE_TUBE_CONDUCTANCE_UW_PER_K': 'DEVICE_WIRE_TUBE_CONDUCTANCE_UW_PER_K',
                'DEVICE_AMBIENT_CONDUCTANCE_UW_PER_K': 'DEVICE_AMBIENT_CONDUCTANCE_UW_PER_K',
                'DEVICE_RESISTANCE_MOHM': 'DEVICE_RESISTANCE_MOHM'}
    for c_name, py_name in mirrored.items():
        assert defines[c_name] == getattr(protocol, py_name), c_name


def test_sim_a_loosening_set_config_is_refused_and_changes_nothing(sim_link):
    session(sim_link, McuConfig(watchdog_timeout_ms=50))
    for change in loosening_configs():
        values = {**asdict(McuConfig(watchdog_timeout_ms=50)), **change}
        ack = sim_link.request(SetConfig, check=False, **values)
        assert ack.result == AckResult.ABOVE_CEILING, change
    # The 50 ms watchdog still holds: a duty that is not renewed trips it.
    sim_link.send_duty(0.5)
    wait_feedback(sim_link, lambda f: f.duty_counts == 5000)
    frame = wait_feedback(sim_link, lambda f: f.faults & FaultFlags.WATCHDOG_TRIPPED,
                          timeout=0.5)
    assert frame.duty_counts == 0
    # Stricter is taken.
    assert sim_link.configure(McuConfig(watchdog_timeout_ms=20, thermal_limit_dk=500)).ok


def test_sim_a_replayed_set_duty_is_dropped_and_does_not_feed_the_watchdog(sim, sim_link):
    session(sim_link, McuConfig(watchdog_timeout_ms=50))
    seq = sim_link.send_duty(0.3)
    frame = wait_feedback(sim_link, lambda f: f.last_duty_seq == seq and f.duty_counts == 3000)
    errors = frame.rx_errors
    # The same frame again, and an older one with another duty: neither is taken.
    deadline = time.monotonic() + 0.3
    while time.monotonic() < deadline:
        sim_link.stream.write(SetDuty(seq, 6000).encode())
        sim_link.stream.write(SetDuty((seq - 5) & 0xFFFF, 6000).encode())
        frame = sim_link.read_feedback(timeout=0.01)
        assert frame is None or frame.duty_counts in (0, 3000)
        if frame is not None and frame.faults & FaultFlags.WATCHDOG_TRIPPED:
            break
    frame = wait_feedback(sim_link, lambda f: f.faults & FaultFlags.WATCHDOG_TRIPPED,
                          timeout=0.2)
    assert frame.duty_counts == 0 and frame.last_duty_seq == seq
    assert (frame.rx_errors - errors) & 0xFF >= 4
    # A newer one is taken again once the trip is cleared.
    assert sim_link.clear_fault().ok
    seq = sim_link.send_duty(0.4)
    wait_feedback(sim_link, lambda f: f.last_duty_seq == seq and f.duty_counts == 4000)


def test_sim_pot_open_cuts_heater(sim, sim_link):
    session(sim_link, McuConfig(duty_cap_counts=8000))
    sim_link.send_duty(0.4)
    wait_feedback(sim_link, lambda f: f.duty_counts == 4000)
    sim.command('pot 0')
    frame = wait_feedback(sim_link, lambda f: f.faults & FaultFlags.POT_OPEN)
    assert frame.duty_counts == 0 and sim.pwm()['duty'] == 0.0
    assert sim_link.clear_fault(check=False).result != 0
    sim.command('pot 2500')
    wait_feedback(sim_link, lambda f: f.pot_counts > 1000)
    assert sim_link.clear_fault().ok


def test_sim_hung_loop_is_reset_by_the_hardware_watchdog(sim, sim_link):
    session(sim_link, McuConfig(duty_cap_counts=8000, watchdog_timeout_ms=WATCHDOG_CEILING_MS))
    sim_link.send_duty(0.6)
    wait_feedback(sim_link, lambda f: f.duty_counts == 6000)
    assert sim.pwm()['duty'] == pytest.approx(0.6, abs=1e-3)
    hang = bytes([0x7E, 0x34, 0x12])        # TEST_HANG, only in the simulator build
    sim_link.stream.write(cobs_encode(hang + struct.pack('<H', crc16(hang))) + b'\x00')
    before = sim_link.latest_feedback.mcu_time_us
    frame = wait_feedback(sim_link, lambda f: f.mcu_time_us < before)   # the clock restarted
    assert frame.seq < 20                   # so did its frame counter: a reboot
    assert frame.faults & FaultFlags.RESET_BROWN_OUT and frame.duty_counts == 0
    assert sim.pwm()['duty'] == 0.0
    assert sim_link.stats.mcu_resets == 1
    assert sim_link.handshake(timeout=WAIT).reset_cause == ResetCause.WATCHDOG
