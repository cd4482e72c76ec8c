"""The byte layer of the serial protocol: CRC-16/CCITT-FALSE and COBS framing (ROS-free).

Generic, independent of the frames that `core.link.protocol` defines on top: COBS removes every
0x00 so that 0x00 can delimit frames and a receiver resynchronises at the next one after any
error, and the CRC guards each frame's content.
"""

from bowden_servo_ros.core.errors import ProtocolError


class FramingError(ProtocolError):
    """Bytes between two delimiters are not a valid COBS frame of a plausible size."""

    def __init__(self, reason):
        self.reason = reason
        super().__init__(f'framing error: {reason}')


def _crc_table():
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


_CRC_TABLE = _crc_table()


def crc16(data, crc=0xFFFF):
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no xor-out)."""
    for byte in data:
        crc = ((crc << 8) & 0xFFFF) ^ _CRC_TABLE[((crc >> 8) ^ byte) & 0xFF]
    return crc


def cobs_encode(data):
    """Consistent-overhead byte stuffing: the result has no 0x00 (delimiter not included)."""
    out = bytearray()
    block = bytearray()
    full = False   # the last block closed was a full one (254 bytes, code 255)
    for byte in data:
        full = False
        if byte == 0:
            out.append(len(block) + 1)
            out += block
            block.clear()
        else:
            block.append(byte)
            if len(block) == 254:
                out.append(255)
                out += block
                block.clear()
                full = True
    if not full:   # canonical COBS: no empty block after a full one at the end
        out.append(len(block) + 1)
        out += block
    return bytes(out)


def cobs_decode(data):
    """Invert `cobs_encode`; raise `FramingError` on a malformed block."""
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        code = data[i]
        if code == 0:
            raise FramingError('0x00 inside a frame')
        end = i + code
        if end > n:
            raise FramingError(f'block of {code - 1} bytes runs past the end of the frame')
        block = data[i + 1:end]
        if 0 in block:
            raise FramingError('0x00 inside a frame')
        out += block
        i = end
        # A 255 code is a full block without an implied zero; the last block has none either.
        if code != 255 and i < n:
            out.append(0)
    return bytes(out)
