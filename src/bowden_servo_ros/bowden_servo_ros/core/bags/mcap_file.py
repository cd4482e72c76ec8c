"""An MCAP file written record by record, for the bag writer (`bag_writer`).

The records are framed here from the MCAP specification (https://mcap.dev/spec) rather than
through mcap-python's Writer, whose per-message cost (a Message object, a dozen small stream
writes and counter updates) made the bag writer a third slower than rosbags'. The writer
appends each message record to ``chunk`` and its (log time, offset) to ``index[channel]``
itself; everything per chunk (times, counts, message indexes, compression, CRC) is done once,
in `close_chunk`, mostly by C code.

Schemas and channels go into the open chunk, as mcap-python and rosbags do, so that a chunk
committed to disk carries the channels of its messages. The summary repeats them, with the
statistics, the chunk indexes and the metadata index; the data section CRC is 0 (not
computed), the summary CRC is.
"""

import struct
import zlib

import zstandard

from bowden_servo_ros.core.bags.bag_format import RECORD_HEAD

try:
    import lz4.frame as _lz4
except ImportError:  # optional, as in mcap-python
    _lz4 = None

MAGIC = b'\x89MCAP0\r\n'

# Opcodes (MCAP spec, "Records").
HEADER, FOOTER, SCHEMA, CHANNEL, MESSAGE, CHUNK, MESSAGE_INDEX, CHUNK_INDEX = range(1, 9)
STATISTICS, METADATA, METADATA_INDEX, SUMMARY_OFFSET, DATA_END = 0x0B, 0x0C, 0x0D, 0x0E, 0x0F

# A message record's head: opcode, length, channel id, sequence, log time, publish time.
MESSAGE_HEAD = struct.Struct('<BQHIQQ')
# Its length field counts what follows it: channel, sequence and the two times, then the data.
MESSAGE_FIELDS_SIZE = 2 + 4 + 8 + 8
_U16 = struct.Struct('<H')
_U32 = struct.Struct('<I')
_U64 = struct.Struct('<Q')


def _string(text):
    data = text.encode()
    return _U32.pack(len(data)) + data


def _string_map(mapping):
    body = b''.join(_string(k) + _string(v) for k, v in mapping.items())
    return _U32.pack(len(body)) + body


def _id_map(mapping):
    """map<uint16, uint64>, in key order."""
    body = b''.join(struct.pack('<HQ', k, v) for k, v in sorted(mapping.items()))
    return _U32.pack(len(body)) + body


def _record(opcode, body):
    return RECORD_HEAD.pack(opcode, len(body)) + body


def compressor(name):
    """(MCAP compression name, function bytes -> bytes) for 'zstd', 'lz4' or 'none'."""
    if name == 'zstd':
        return 'zstd', zstandard.ZstdCompressor().compress
    if name == 'lz4':
        if _lz4 is None:
            raise ImportError('lz4 compression needs the lz4 package')
        return 'lz4', _lz4.compress
    return '', None


class McapFile:
    """The records of one MCAP file, written to ``stream`` (``write`` and ``tell``).

    Messages are added by the caller: ``MESSAGE_HEAD`` and the data appended to ``chunk``, and
    the log time and the record's offset in the chunk appended to ``index[channel_id - 1]``.
    `close_chunk` then writes the chunk with its message indexes.
    """

    def __init__(self, stream, compression, profile, library):
        self.stream = stream
        self.compression, self._compress = compressor(compression)
        self.chunk = bytearray()
        self.index = []              # per channel (id - 1): [log time, offset, ...] in chunk
        self.channel_counts = []     # per channel: messages in closed chunks
        self.message_count = 0       # in closed chunks
        self.start_ns = None         # log time span of closed chunks
        self.end_ns = None
        self._schemas = []           # records, for the summary
        self._channels = []
        self._chunk_indexes = []
        self._metadata_indexes = []
        stream.write(MAGIC + _record(HEADER, _string(profile) + _string(library)))

    def add_schema(self, name, encoding, data):
        """Register a schema; returns its id (from 1)."""
        schema_id = len(self._schemas) + 1
        record = _record(SCHEMA, _U16.pack(schema_id) + _string(name) + _string(encoding)
                         + _U32.pack(len(data)) + data)
        self._schemas.append(record)
        self.chunk += record
        return schema_id

    def add_channel(self, topic, message_encoding, schema_id, metadata):
        """Register a channel; returns its id (from 1), whose messages index ``index[id - 1]``."""
        channel_id = len(self._channels) + 1
        record = _record(CHANNEL, struct.pack('<HH', channel_id, schema_id) + _string(topic)
                         + _string(message_encoding) + _string_map(metadata))
        self._channels.append(record)
        self.index.append([])
        self.channel_counts.append(0)
        self.chunk += record
        return channel_id

    def pending_messages(self):
        """Messages in the open chunk."""
        return sum(len(ix) for ix in self.index) // 2

    def close_chunk(self):
        """Write the open chunk and its message indexes; False if it holds no message.

        A chunk of only schema and channel records stays open: the summary has them anyway.
        """
        used = [(k, ix) for k, ix in enumerate(self.index) if ix]
        if not used:
            return False
        start = min(min(ix[0::2]) for _, ix in used)
        end = max(max(ix[0::2]) for _, ix in used)
        raw = bytes(self.chunk)
        data = self._compress(raw) if self._compress else raw
        compression = _string(self.compression)
        body_head = struct.pack('<QQQI', start, end, len(raw), zlib.crc32(raw))
        chunk_offset = self.stream.tell()
        head = RECORD_HEAD.pack(CHUNK, len(body_head) + len(compression) + 8 + len(data)) \
            + body_head + compression + _U64.pack(len(data))
        self.stream.write(head)
        self.stream.write(data)
        chunk_length = len(head) + len(data)
        index_offset = chunk_offset + chunk_length
        offsets = {}
        indexes = bytearray()
        for k, ix in used:
            offsets[k + 1] = index_offset + len(indexes)
            n = len(ix)
            indexes += RECORD_HEAD.pack(MESSAGE_INDEX, 2 + 4 + 8 * n)
            indexes += _U16.pack(k + 1) + _U32.pack(8 * n)
            indexes += struct.pack(f'<{n}Q', *ix)
            self.channel_counts[k] += n // 2
            self.message_count += n // 2
            self.index[k] = []
        self.stream.write(indexes)
        self._chunk_indexes.append(_record(CHUNK_INDEX, struct.pack(
            '<QQQQ', start, end, chunk_offset, chunk_length) + _id_map(offsets)
            + _U64.pack(len(indexes)) + compression + struct.pack('<QQ', len(data), len(raw))))
        self.start_ns = start if self.start_ns is None else min(self.start_ns, start)
        self.end_ns = end if self.end_ns is None else max(self.end_ns, end)
        self.chunk.clear()   # in place: the writer holds this bytearray
        return True

    def add_metadata(self, name, mapping):
        """A Metadata record in the data section (indexed in the summary)."""
        offset = self.stream.tell()
        record = _record(METADATA, _string(name) + _string_map(mapping))
        self.stream.write(record)
        self._metadata_indexes.append(_record(METADATA_INDEX, struct.pack(
            '<QQ', offset, len(record)) + _string(name)))

    def finish(self):
        """Close the chunk and write DataEnd, the summary, the Footer and the magic."""
        self.close_chunk()
        self.stream.write(_record(DATA_END, _U32.pack(0)))
        summary_start = self.stream.tell()
        counts = {k + 1: n for k, n in enumerate(self.channel_counts)}
        statistics = _record(STATISTICS, struct.pack(
            '<QHIIIIQQ', self.message_count, len(self._schemas), len(self._channels), 0,
            len(self._metadata_indexes), len(self._chunk_indexes), self.start_ns or 0,
            self.end_ns or 0) + _id_map(counts))
        summary = bytearray()
        offsets = bytearray()
        for opcode, records in ((SCHEMA, self._schemas), (CHANNEL, self._channels),
                                (STATISTICS, [statistics]), (CHUNK_INDEX, self._chunk_indexes),
                                (METADATA_INDEX, self._metadata_indexes)):
            if records:
                group = b''.join(records)
                offsets += _record(SUMMARY_OFFSET, struct.pack(
                    '<BQQ', opcode, summary_start + len(summary), len(group)))
                summary += group
        offset_start = summary_start + len(summary)
        summary += offsets
        footer_head = RECORD_HEAD.pack(FOOTER, 8 + 8 + 4) + struct.pack(
            '<QQ', summary_start, offset_start)
        crc = zlib.crc32(footer_head, zlib.crc32(summary))
        self.stream.write(bytes(summary) + footer_head + _U32.pack(crc) + MAGIC)
