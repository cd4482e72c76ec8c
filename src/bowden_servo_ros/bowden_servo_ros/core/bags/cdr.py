"""Reading the fields of a CDR message as a bag holds it, without the message classes.

rclpy's deserialize_message builds every field's Python object (a ServoState took 0.1-0.2 ms
here), so reading the 120 k messages of a 5-minute experiment took half a minute. `CdrReader`
reads only the primitives asked for, in order, with CDR's alignment (each primitive aligned to
its size, counted from the end of the 4-byte encapsulation header; little- or big-endian as the
header says). The caller reads the fields in the order of the .msg definition.
"""

import struct

from bowden_servo_ros.core.errors import BagError

_LITTLE = {'i': struct.Struct('<i'), 'I': struct.Struct('<I'), 'd': struct.Struct('<d')}
_BIG = {'i': struct.Struct('>i'), 'I': struct.Struct('>I'), 'd': struct.Struct('>d')}


class CdrReader:
    """Sequential reader of one CDR-encoded message (``data``: the serialized bytes)."""

    __slots__ = ('data', 'offset', '_s')

    def __init__(self, data):
        if len(data) < 4 or data[0] != 0 or data[1] not in (0, 1):
            raise BagError(f'not a CDR message (encapsulation {bytes(data[:4])!r})')
        self.data = data
        self.offset = 4
        self._s = _LITTLE if data[1] == 1 else _BIG

    def _read(self, code, size):
        pad = (self.offset - 4) % size
        if pad:
            self.offset += size - pad
        try:
            (value,) = self._s[code].unpack_from(self.data, self.offset)
        except struct.error:
            raise BagError(f'CDR message ends at byte {len(self.data)}, a field was expected '
                           f'at {self.offset}') from None
        self.offset += size
        return value

    def int32(self):
        return self._read('i', 4)

    def uint32(self):
        return self._read('I', 4)

    def float64(self):
        return self._read('d', 8)

    def string(self):
        n = self.uint32()
        end = self.offset + n
        if n < 1 or end > len(self.data):
            raise BagError(f'CDR string of {n} bytes at {self.offset} does not fit the message')
        text = bytes(self.data[self.offset:end - 1]).decode('utf-8', 'replace')
        self.offset = end
        return text

    def strings(self):
        return [self.string() for _ in range(self.uint32())]

    def float64s(self):
        n = self.uint32()
        if n == 0:
            return ()
        pad = (self.offset - 4) % 8
        if pad:
            self.offset += 8 - pad
        end = self.offset + 8 * n
        if end > len(self.data):
            raise BagError(f'CDR sequence of {n} doubles at {self.offset} does not fit')
        values = struct.unpack_from(('<' if self._s is _LITTLE else '>') + 'd' * n, self.data,
                                    self.offset)
        self.offset = end
        return values

    def stamp_ns(self):
        """A builtin_interfaces/Time as int ns."""
        sec = self.int32()
        return sec * 1_000_000_000 + self.uint32()

    def header(self):
        """A std_msgs/Header: (stamp ns, frame_id)."""
        return self.stamp_ns(), self.string()
