"""Write firmware/test/vectors.json, the shared test vectors, from the host codec.

Run from the repository root: ``.ci/ros python firmware/test/make_vectors.py`` (``--check``
only compares). test/test_protocol.py checks that the file is what this prints, and both test
files check the vectors against their codec (Python and C).
"""

import argparse
from dataclasses import asdict, fields
import json
from pathlib import Path
import random
import sys

from bowden_servo_ros.core.errors import ProtocolError
from bowden_servo_ros.core.link import fec
from bowden_servo_ros.core.link.framing import cobs_encode, crc16
from bowden_servo_ros.core.link.protocol import (
    Ack, ALL_CHANNELS, ClearFault, ClearFaultN, DUTY_KEEP, FeedbackN, Hello, HelloAck,
    Frame, PROTOCOL_VERSION, SetConfig, SetConfigN, SetDuty, SetDutyN, SetEnable, Feedback,
)

PATH = Path(__file__).resolve().with_name('vectors.json')
DESCRIPTION = (
    f'Bowden servo protocol v{PROTOCOL_VERSION} test vectors (firmware/PROTOCOL.md), written '
    'by firmware/test/make_vectors.py from core/link/protocol.py. Checked by '
    'test/test_protocol.py against the Python codec and by test/test_firmware.py against '
    'firmware/src. Hex strings; wire includes the 0x00. "frames": plain COBS frames. '
    '"fec_frames": FEEDBACK_N in its FEC wire form (code = COBS(payload), parity = RS parity '
    'of code, parity_wire = COBS(parity)), each with corrupted wires that decode to it after '
    'correction ("corrected") or must be rejected ("rejected"). "reed_solomon": message and '
    'parity, and codewords with errors with their corrected form.')

FRAMES = [
    Hello(0, 1), Hello(0xFFFF, 1), Hello(9, PROTOCOL_VERSION),
    SetDuty(1, 0), SetDuty(2, 3000), SetDuty(0xFFFE, 10000),
    SetConfig(3, 100, 10000, 1150, 200, 16, 4079),
    SetConfig(256, 10, 0, 10, 10, 0, 4095),
    SetConfig(257, 5000, 10000, 0xFFFF, 200, 16, 4079),
    SetEnable(4, 1), SetEnable(5, 0),
    ClearFault(6, 0x3D), ClearFault(0, 0),
    HelloAck(0, 1, 0x0100, 'bsv-fw', 1, 8000, 28488),
    HelloAck(0x1234, 1, 0xFFFF, 'abcdefgh', 8, 0, 0xFFFF),
    HelloAck(3, PROTOCOL_VERSION, 0x0400, 'bsv-fw', 2, 8000, 28488, 6),
    Feedback(7, 123456, 2048, 1437, 3000, 7, 0, 42, 1234, 0),
    Feedback(0),
    Feedback(0xFFFF, 0xFFFFFFFF, 4095, 4095, 10000, 0xFF, 0x3F, 0xFFFF, 10000, 0xFF),
    Ack(8, 3, 1, 0), Ack(9, 5, 0xFFFF, 4), Ack(10, 3, 257, 5),
    # version 4, N channels
    SetDutyN(11, (0, 10000)),
    SetDutyN(12, (2500, DUTY_KEEP, 0, 10000, 1, DUTY_KEEP)),
    SetDutyN(0xFFFF, (DUTY_KEEP,) * 3),
    SetDutyN(0, (0,) * 6),
    SetConfigN(13, 2, 100, 6000, 900, 200, 16, 4079),
    SetConfigN(14, ALL_CHANNELS, 250, 10000, 1000, 100, 4, 4091),
    ClearFaultN(15, 5, 0x3D), ClearFaultN(16, ALL_CHANNELS, 0x08),
    Ack(17, 7, 13, 1),
]

FEC_FRAMES = [
    FeedbackN(20, 123456, 1437, 7, 0, 42,
              [(2048, 3000, 0, 12), (1000, 0, 8, 0)]),
    FeedbackN(0, 0, 0, 0, 0, 0, [(0, 0, 0, 0)] * 6),
    FeedbackN(0xFFFF, 0xFFFFFFFF, 4095, 0xFF, 0xFF, 0xFFFF,
              [(4095, 10000, 0x3F, 250)] * 6),
    FeedbackN(21, 5000, 1500, 3, 1, 20,
              [(1900 + 50 * i, 1000 * i, 32, i) for i in range(6)]),
    FeedbackN(22, 98765, 1600, 7, 2, 300,
              [(3000, 5000, 0, 100), (3100, 5100, 0, 101), (3200, 5200, 2, 102),
               (3300, 5300, 16, 103)]),
]


def _fields(frame):
    values = {f.name: getattr(frame, f.name) for f in fields(frame)}
    for name, value in values.items():
        if isinstance(value, tuple):
            values[name] = [asdict(v) if hasattr(v, '__dataclass_fields__') else v
                            for v in value]
    return values


def _frame_case(frame):
    payload = frame.to_payload()
    return {'type': type(frame).__name__, 'opcode': int(frame.OPCODE), 'fields': _fields(frame),
            'body': payload[3:-2].hex(), 'wire': frame.encode().hex()}


def _corrupt(wire, rng, count, end=None):
    """``count`` byte errors in the run before ``end`` (default: all but the delimiter), none
    turning a byte into 0x00."""
    data = bytearray(wire)
    for i in rng.sample(range(len(data) - 1 if end is None else end), count):
        data[i] = rng.choice([v for v in range(1, 256) if v != data[i]])
    return bytes(data)


def _fec_case(frame, rng):
    case = _frame_case(frame)
    payload = frame.to_payload()
    code = cobs_encode(payload)
    parity = fec.rs_parity(code)
    case.update(payload=payload.hex(), code=code.hex(), parity=parity.hex(),
                parity_wire=cobs_encode(parity).hex(), channels=frame.channel_count)
    wire = frame.encode()
    # 1-3 errors anywhere in the run: corrected. Positions in code and parity, one COBS
    # code byte (the first) and the parity's COBS byte among them.
    corrected = [_corrupt(wire, rng, k).hex() for k in (1, 2, 3, 3)]
    first = bytearray(wire)
    first[0] ^= 0x40
    corrected.append(bytes(first).hex())
    parity_cobs = bytearray(wire)
    parity_cobs[len(code)] ^= 0x01
    corrected.append(bytes(parity_cobs).hex())
    # 4 or more errors in the COBS part: beyond the code, the CRC rejects what it makes of it.
    rejected = [_corrupt(wire, rng, k, len(code)).hex() for k in (4, 5, 8)]
    for hex_wire in corrected:
        assert Frame.decode(bytes.fromhex(hex_wire)) == frame
    for hex_wire in rejected:
        try:
            Frame.decode(bytes.fromhex(hex_wire))
        except ProtocolError:
            continue
        raise AssertionError(f'a frame with 4+ errors was accepted: {hex_wire}')
    case['corrected'] = corrected
    case['rejected'] = rejected
    return case


def build():
    rng = random.Random(20260413)   # fixed: the file must not change from run to run
    rs_cases = []
    for n in (1, 10, 36, 52, 249):
        message = bytes(rng.randrange(256) for _ in range(n))
        codeword = fec.rs_encode(message)
        errors = []
        for k in range(1, fec.MAX_ERRORS + 1):
            bad = bytearray(codeword)
            for i in rng.sample(range(len(bad)), k):
                bad[i] ^= rng.randrange(1, 256)
            errors.append({'received': bytes(bad).hex(), 'errors': k})
        rs_cases.append({'message': message.hex(), 'parity': fec.rs_parity(message).hex(),
                         'with_errors': errors})
    cobs_inputs = [b'', b'\x00', b'\x00\x00', b'\x11\x22\x00\x33', b'\x11\x22\x33\x44',
                   b'\x11\x00\x00\x00', bytes(range(1, 255)), bytes(range(0, 255)),
                   bytes(range(1, 256))]
    vectors = {
        'description': DESCRIPTION,
        'protocol_version': PROTOCOL_VERSION,
        'crc16': [{'data': d.hex(), 'crc': crc16(d)} for d in (b'123456789', b'')],
        'cobs': [{'data': d.hex(), 'encoded': cobs_encode(d).hex()} for d in cobs_inputs],
        'frames': [_frame_case(f) for f in FRAMES],
        'fec_frames': [_fec_case(f, rng) for f in FEC_FRAMES],
        'reed_solomon': {'primitive_polynomial': fec.PRIMITIVE_POLYNOMIAL,
                         'parity_bytes': fec.PARITY_BYTES,
                         'generator': list(fec.GENERATOR), 'cases': rs_cases},
    }
    return json.dumps(vectors, indent=1) + '\n'


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--check', action='store_true',
                        help='exit 1 if vectors.json differs from what would be written')
    args = parser.parse_args(argv)
    text = build()
    if args.check:
        same = PATH.exists() and PATH.read_text() == text
        print('vectors.json is up to date' if same else 'vectors.json is stale')
        return 0 if same else 1
    PATH.write_text(text)
    print(f'wrote {PATH}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
