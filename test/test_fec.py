"""Reed-Solomon FEC (core/link/fec.py) and FEEDBACK_N's FEC wire form in the frame decoder."""

import random

from bowden_servo_ros.core.link import fec
from bowden_servo_ros.core.link.fec import (
    EXP, gf_div, gf_mul, gf_pow, LOG, MAX_ERRORS, PARITY_BYTES, rs_correct, rs_encode,
    rs_parity, syndromes, UncorrectableError,
)
from bowden_servo_ros.core.link.framing import cobs_decode, FramingError
from bowden_servo_ros.core.link.protocol import (
    ChannelFeedback, FeedbackN, FrameDecoder, MAX_CHANNELS, MCU_TO_HOST,
)
from hypothesis import given, settings, strategies as st
import pytest

u8, u16, u32 = st.integers(0, 0xFF), st.integers(0, 0xFFFF), st.integers(0, 0xFFFFFFFF)
messages = st.binary(min_size=1, max_size=fec.MAX_CODEWORD - PARITY_BYTES)


def feedback_n():
    records = st.builds(ChannelFeedback, u16, u16, u8, u8)
    return st.builds(FeedbackN, u16, u32, u16, u8, u8, u16, st.integers(2, MAX_CHANNELS).flatmap(
        lambda n: st.lists(records, min_size=n, max_size=n)))


@st.composite
def errors(draw, length, low, high, avoid_zero_in=None):
    """{position: xor value != 0} for ``low``..``high`` distinct positions below ``length``."""
    count = draw(st.integers(low, high))
    positions = draw(st.lists(st.integers(0, length - 1), min_size=count, max_size=count,
                              unique=True))
    return {p: draw(st.integers(1, 255)) for p in positions}


def apply(word, pattern):
    out = bytearray(word)
    for position, value in pattern.items():
        out[position] ^= value
    return bytes(out)


# ---- the field and the code


def test_the_field_is_gf256_with_0x11d():
    assert EXP[0] == 1 and EXP[8] == 0x1D   # x^8 = x^4 + x^3 + x^2 + 1
    assert len(set(EXP[:255])) == 255      # alpha = 2 is primitive: it generates every unit
    for a in range(1, 256):
        assert gf_mul(a, gf_div(1, a)) == 1
        assert EXP[LOG[a]] == a
        assert gf_pow(a, 255) == 1
    assert gf_mul(0x53, 0xCA) == gf_mul(0xCA, 0x53)
    with pytest.raises(ZeroDivisionError):
        gf_div(1, 0)


def test_generator_has_roots_alpha_0_to_5():
    g = fec.GENERATOR
    assert len(g) == PARITY_BYTES + 1 and g[0] == 1
    for j in range(PARITY_BYTES):
        y = 0
        for c in g:             # highest degree first
            y = gf_mul(y, EXP[j]) ^ c
        assert y == 0
    assert g == (0x01, 0x3F, 0x01, 0xDA, 0x20, 0xE3, 0x26)


@settings(derandomize=True, max_examples=300)
@given(messages)
def test_a_codeword_is_systematic_and_has_zero_syndromes(message):
    codeword = rs_encode(message)
    assert codeword[:len(message)] == message
    assert codeword[len(message):] == rs_parity(message)
    assert syndromes(codeword) == [0] * PARITY_BYTES
    assert rs_correct(codeword) == (codeword, 0)


@settings(derandomize=True, max_examples=300)
@given(messages, st.data())
def test_up_to_three_errors_anywhere_are_corrected(message, data):
    codeword = rs_encode(message)
    pattern = data.draw(errors(len(codeword), 1, MAX_ERRORS), label='errors')
    assert rs_correct(apply(codeword, pattern)) == (codeword, len(pattern))


@settings(derandomize=True, max_examples=400)
@given(st.binary(min_size=30, max_size=60), st.data())
def test_more_errors_are_reported_or_land_on_another_codeword(message, data):
    # Beyond the code's reach the decoder cannot always tell; when it claims success the
    # result must be a real codeword (so only the frame's CRC can still catch it).
    codeword = rs_encode(message)
    pattern = data.draw(errors(len(codeword), MAX_ERRORS + 1, 8), label='errors')
    try:
        corrected, count = rs_correct(apply(codeword, pattern))
    except UncorrectableError:
        return
    assert corrected != codeword and count <= MAX_ERRORS
    assert syndromes(corrected) == [0] * PARITY_BYTES


def test_four_errors_are_mostly_detected():
    # Shortened to 59 bytes, a 4-error word lies within 3 of another codeword rarely.
    rng = random.Random(4)
    detected = 0
    for _ in range(2000):
        codeword = rs_encode(bytes(rng.randrange(256) for _ in range(52)))
        pattern = {p: rng.randrange(1, 256) for p in rng.sample(range(len(codeword)), 4)}
        try:
            rs_correct(apply(codeword, pattern))
        except UncorrectableError:
            detected += 1
    assert detected >= 0.99 * 2000


def test_bad_lengths():
    with pytest.raises(UncorrectableError):
        rs_correct(b'\x01' * PARITY_BYTES)
    with pytest.raises(UncorrectableError):
        rs_correct(b'\x01' * 256)
    with pytest.raises(ValueError):
        rs_parity(bytes(250))


# ---- FEEDBACK_N through the frame decoder


@settings(derandomize=True, max_examples=300)
@given(feedback_n(), st.data())
def test_feedback_n_with_up_to_three_byte_errors_is_delivered(frame, data):
    wire = frame.encode()
    run = len(wire) - 1
    pattern = data.draw(errors(run, 1, MAX_ERRORS), label='errors')
    corrupted = apply(wire, pattern)
    decoder = FrameDecoder(MCU_TO_HOST, channels=data.draw(st.sampled_from(
        [None, frame.channel_count]), label='channels'))
    got = decoder.feed(corrupted)
    code = run - 7
    in_code = any(p < code for p in pattern)
    if 0 in corrupted[:-1]:
        # A byte turned into the delimiter cuts the run: lost, never a wrong frame.
        assert got in ([], [frame])
        return
    # The parity as the receiver reads it: a hit on a COBS code byte of Q can move its zeros
    # (more symbol errors) or break it (then only the uncorrected try counts, as specified).
    try:
        parity = cobs_decode(corrupted[code:run])
    except FramingError:
        parity = None
    if parity is None or len(parity) != PARITY_BYTES:
        assert got == ([] if in_code else [frame])
        return
    symbol_errors = sum(a != b for a, b in zip(corrupted[:code] + parity,
                                                wire[:code] + rs_parity(wire[:code])))
    if not in_code:
        assert got == [frame] and decoder.stats.fec_corrected == 0
    elif symbol_errors <= MAX_ERRORS:
        assert got == [frame] and decoder.stats.fec_corrected == 1
    else:
        assert got in ([], [frame])   # beyond the code: the CRC decides


@settings(derandomize=True, max_examples=400)
@given(feedback_n(), st.data())
def test_feedback_n_with_four_or_more_errors_is_never_silently_accepted(frame, data):
    wire = frame.encode()
    code = len(wire) - 1 - 7
    # 4+ errors in C, none making a 0x00 (a split run is rejected anyway): beyond the code.
    pattern = data.draw(errors(code, MAX_ERRORS + 1, 10), label='errors')
    corrupted = bytearray(wire)
    for position, value in pattern.items():
        corrupted[position] = value if value != wire[position] else value ^ 0xFF or 1
    decoder = FrameDecoder(MCU_TO_HOST)
    got = decoder.feed(bytes(corrupted))
    assert got == [] and decoder.stats.errors == 1
    assert decoder.stats.fec_corrected == 0


def test_a_malformed_parity_leaves_only_the_uncorrected_try():
    frame = FeedbackN(5, 1, 2, 3, 4, 6, [(1, 2, 3, 4)] * 3)
    wire = bytearray(frame.encode())
    code = len(wire) - 1 - 7
    wire[2] ^= 0x10              # one error in C: correctable ...
    wire[code] = 0x09            # ... but the parity's COBS code byte now runs past its end
    decoder = FrameDecoder()
    assert decoder.feed(bytes(wire)) == [] and decoder.stats.crc_errors == 1
    wire[code] = frame.encode()[code]   # intact parity: the same error is corrected
    assert decoder.feed(bytes(wire)) == [frame] and decoder.stats.fec_corrected == 1


def test_a_known_channel_count_ignores_runs_of_other_lengths():
    frame = FeedbackN(5, 1, 2, 3, 4, 6, [(1, 2, 3, 4)] * 2)
    wire = bytearray(frame.encode())
    wire[4] ^= 0x22
    assert FrameDecoder(channels=2).feed(bytes(wire)) == [frame]
    assert FrameDecoder(channels=3).feed(bytes(wire)) == []
    assert FrameDecoder(channels=1).feed(bytes(wire)) == []
    assert FrameDecoder(channels=3).feed(frame.encode()) == []   # not this board's N


@pytest.mark.parametrize('channels, known', [(2, True), (6, True), (6, False), (4, False)])
def test_the_frame_after_a_corrupted_delimiter_is_taken_from_the_run_s_end(channels, known):
    frames = [FeedbackN(seq, 1000 * seq, 1437, 7, 0, seq, [(seq, i, 0, i) for i in range(
        channels)]) for seq in range(3)]
    wires = [bytearray(f.encode()) for f in frames]
    wires[0][-1] = 0x55                    # the first frame's delimiter is hit
    wires[1][5] ^= 0x0F                    # and the second has a byte error as well
    decoder = FrameDecoder(MCU_TO_HOST, channels=channels if known else None)
    assert decoder.feed(b''.join(wires)) == frames[1:]
    s = decoder.stats
    assert (s.tail_recovered, s.fec_corrected, s.errors, s.frames) == (1, 1, 1, 2)
    # A one-channel board's decoder knows no FEC form and tries no tails; garbage before a
    # frame is no frame.
    one = FrameDecoder(MCU_TO_HOST, channels=1)
    assert one.feed(b''.join(wires)) == [] and one.stats.tail_recovered == 0
    noise = FrameDecoder(MCU_TO_HOST)
    assert noise.feed(bytes(range(1, 200)) + b'\x00' + bytes(wires[2])) == [frames[2]]
    assert noise.stats.tail_recovered == 0
