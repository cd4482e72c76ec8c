"""The bag reader, the repair of a killed recorder's file, the playback timeline (`bags.bag`).

The reader takes a bag directory or one .mcap file, its own or another writer's, with or
without a summary (a file that was never closed is indexed by a scan of its chunks).
"""

from dataclasses import dataclass, field
import heapq
import math
import os
import pathlib
import re
import struct
from typing import NamedTuple
import zlib

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Schema
from mcap.writer import MCAP0_MAGIC
import yaml

from bowden_servo_ros.core.bags.bag_format import (
    bag_os_error, CHUNK_HEAD, FOOTER_HEAD, FOOTER_SIZE, MESSAGE_FIELDS, NS_PER_S,
    PROVISIONAL_END, qos_profiles_from_yaml, RECORD_HEAD,
)
from bowden_servo_ros.core.errors import BagError, ParameterError


class BagTopic(NamedTuple):
    """A topic of a bag: name, type, offered QoS (QosProfile list), hash, definition."""

    name: str
    type: str
    offered_qos_profiles: tuple
    type_hash: str
    definition: str
    message_count: int


class BagMessage(NamedTuple):
    """One message: topic name, receive (log) and publish times (ns), CDR bytes."""

    topic: str
    log_time: int
    publish_time: int
    data: bytes


@dataclass
class _FileIndex:
    path: pathlib.Path
    schemas: dict = field(default_factory=dict)
    channels: dict = field(default_factory=dict)
    # (start_ns, end_ns, offset of the chunk record, offset and length of its message
    # index records) per chunk.
    chunks: list = field(default_factory=list)
    # Messages outside chunks (unchunked files): (log, publish, channel id, data).
    loose: list = field(default_factory=list)
    counts: dict = field(default_factory=dict)
    complete: bool = True
    good_end: int = 0


def _decompress(compression, data, size):
    if compression == '':
        return data
    if compression == 'zstd':
        import zstandard
        return zstandard.decompress(data, max_output_size=size)
    if compression == 'lz4':
        import lz4.frame
        return lz4.frame.decompress(data)
    raise BagError(f'unsupported chunk compression {compression!r}')


def _chunk_records(buf):
    """(opcode, start, end) of each record in a chunk's records, stopping at a torn one."""
    pos = 0
    size = len(buf)
    while pos + 9 <= size:
        opcode, length = RECORD_HEAD.unpack_from(buf, pos)
        start = pos + 9
        if start + length > size:
            return
        yield opcode, start, start + length
        pos = start + length


def _read_chunk(f, offset, validate=False):
    """(start_ns, end_ns, decompressed records) of the chunk record at ``offset`` of ``f``."""
    f.seek(offset)
    head = f.read(9)
    if len(head) != 9:
        raise BagError(f'{f.name}: no chunk at offset {offset}')
    opcode, length = RECORD_HEAD.unpack(head)
    body = f.read(length)
    if opcode != Opcode.CHUNK or len(body) != length or length < 40:
        raise BagError(f'{f.name}: no whole chunk at offset {offset}')
    start, end, size, crc = CHUNK_HEAD.unpack_from(body, 0)
    (n,) = struct.unpack_from('<I', body, 28)
    compression = body[32:32 + n].decode()
    (data_length,) = struct.unpack_from('<Q', body, 32 + n)
    data = body[40 + n:40 + n + data_length]
    raw = _decompress(compression, data, size)
    if validate and (len(raw) != size or (crc and zlib.crc32(raw) != crc)):
        raise BagError(f'{f.name}: chunk at offset {offset} fails its size or CRC check')
    return start, end, raw


class _Bytes:
    """A minimal readable stream over bytes, for mcap's record readers."""

    def __init__(self, data):
        self._data = data
        self._pos = 0

    def read(self, n=-1):
        end = len(self._data) if n < 0 else self._pos + n
        out = self._data[self._pos:end]
        self._pos = end
        return bytes(out)


def _parse_records(buf, index, on_message):
    """Feed a buffer of records to ``index`` (schemas, channels) and ``on_message``."""
    for opcode, start, end in _chunk_records(buf):
        if opcode == Opcode.MESSAGE:
            on_message(buf, start, end)
        elif opcode == Opcode.SCHEMA:
            s = Schema.read(ReadDataStream(_Bytes(buf[start:end])))
            index.schemas[s.id] = s
        elif opcode == Opcode.CHANNEL:
            c = Channel.read(ReadDataStream(_Bytes(buf[start:end])))
            index.channels[c.id] = c


def _summary_start(f):
    """The footer's summary offset, 0 if there is no summary, None if the end is torn."""
    size = f.seek(0, os.SEEK_END)
    if size < len(MCAP0_MAGIC) * 2 + FOOTER_SIZE:
        return None
    f.seek(size - FOOTER_SIZE - len(MCAP0_MAGIC))
    tail = f.read()
    if tail[-len(MCAP0_MAGIC):] != MCAP0_MAGIC or tail[:9] != FOOTER_HEAD:
        return None
    return struct.unpack_from('<Q', tail, 9)[0]


def _index_from_summary(path, f):
    """The index of a finished file, from its summary; None to scan the file instead."""
    if not _summary_start(f):
        return None
    try:
        f.seek(0)
        summary = SeekingReader(f).get_summary()
    except (McapError, ValueError, struct.error, EOFError):
        return None
    if summary is None or (summary.statistics is not None
                           and summary.statistics.message_count
                           and not summary.chunk_indexes):
        return None  # unchunked: scan it
    index = _FileIndex(path, schemas=dict(summary.schemas), channels=dict(summary.channels))
    index.chunks = [(c.message_start_time, c.message_end_time, c.chunk_start_offset,
                     c.chunk_start_offset + c.chunk_length, c.message_index_length)
                    for c in summary.chunk_indexes]
    if summary.statistics is not None:
        index.counts = dict(summary.statistics.channel_message_counts)
    return index


def _index_by_scan(path, f):
    """Index a file record by record, as a killed recorder leaves it.

    Takes every whole record up to the first torn one (``good_end`` is where that starts).
    """
    index = _FileIndex(path, complete=False)
    f.seek(0)
    if f.read(len(MCAP0_MAGIC)) != MCAP0_MAGIC:
        raise BagError(f'{path} is not an MCAP file')
    size = f.seek(0, os.SEEK_END)
    counts = index.counts

    def count(buf, start, end):
        (channel,) = struct.unpack_from('<H', buf, start)
        counts[channel] = counts.get(channel, 0) + 1

    def loose(buf, start, end):
        channel, _, log, publish = MESSAGE_FIELDS.unpack_from(buf, start)
        index.loose.append((log, publish, channel, bytes(buf[start + 22:end])))
        counts[channel] = counts.get(channel, 0) + 1

    pos = len(MCAP0_MAGIC)
    chunk = None  # the last chunk while its message index records follow it
    while pos + 9 <= size:
        f.seek(pos)
        opcode, length = RECORD_HEAD.unpack(f.read(9))
        end = pos + 9 + length
        if end > size or opcode in (Opcode.DATA_END, Opcode.FOOTER):
            break
        if opcode == Opcode.MESSAGE_INDEX and chunk is not None:
            chunk[4] += end - pos
            pos = end
            continue
        if chunk is not None:
            index.chunks.append(tuple(chunk))
            chunk = None
        if opcode == Opcode.CHUNK:
            try:
                start_ns, end_ns, raw = _read_chunk(f, pos, validate=True)
                _parse_records(raw, index, count)
            except (BagError, McapError, ValueError, struct.error, EOFError, MemoryError):
                break  # a torn or corrupt chunk: everything before it counts
            chunk = [start_ns, end_ns, pos, end, 0]
        elif opcode in (Opcode.MESSAGE, Opcode.SCHEMA, Opcode.CHANNEL):
            f.seek(pos)
            _parse_records(f.read(9 + length), index, loose)
        pos = end
    if chunk is not None:
        index.chunks.append(tuple(chunk))
    index.good_end = pos
    return index


def bag_files(path, metadata=True):
    """The .mcap files of a bag: those metadata.yaml lists (unless ``metadata`` is False or it
    lists none on disk), else every .mcap file of the directory in split order."""
    path = pathlib.Path(path)
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise BagError(f'no bag at {path}: not a directory or an .mcap file')
    files = []
    meta = path / 'metadata.yaml'
    if metadata and meta.is_file():
        try:
            info = yaml.safe_load(meta.read_text())['rosbag2_bagfile_information']
            files = [path / pathlib.PurePath(p).name for p in info['relative_file_paths']]
        except (OSError, yaml.YAMLError, KeyError, TypeError) as error:
            raise BagError(f'cannot read {meta}: {error}') from None
        files = [f for f in files if f.is_file()]
    if not files:
        def order(p):
            m = re.search(r'_(\d+)\.mcap$', p.name)
            return (int(m.group(1)) if m else -1, p.name)
        files = sorted(path.glob('*.mcap'), key=order)
    if not files:
        raise BagError(f'no .mcap file in {path}')
    return files


def metadata_qos(path):
    """Offered QoS per topic from a directory's metadata.yaml, for channels without any."""
    meta = pathlib.Path(path) / 'metadata.yaml'
    if not meta.is_file():
        return {}
    try:
        info = yaml.safe_load(meta.read_text())['rosbag2_bagfile_information']
        return {t['topic_metadata']['name']: qos_profiles_from_yaml(
            t['topic_metadata'].get('offered_qos_profiles'))
            for t in info.get('topics_with_message_count') or ()}
    except (OSError, yaml.YAMLError, KeyError, TypeError, BagError):
        return {}


class BagReader:
    """Reads a rosbag2 MCAP bag (a directory or one .mcap file) in log-time order.

    Bags of other writers (ros2 bag, rosbags, mcap_ros2) read as well as this stack's; a file
    cut short by a crash reads up to its last whole chunk (``complete`` is then False).
    """

    def __init__(self, path):
        self.path = pathlib.Path(path)
        self._files = []
        self._indexes = []
        try:
            for p in bag_files(self.path):
                f = open(p, 'rb')
                self._files.append(f)
                self._indexes.append(_index_from_summary(p, f) or _index_by_scan(p, f))
        except BagError:
            self.close()
            raise
        except OSError as error:
            self.close()
            raise bag_os_error('read', self.path, error) from None
        fallback = metadata_qos(self.path) if self.path.is_dir() else {}
        topics = {}
        for index in self._indexes:
            for c in index.channels.values():
                schema = index.schemas.get(c.schema_id)
                type_name = schema.name if schema else ''
                qos = qos_profiles_from_yaml(c.metadata.get('offered_qos_profiles', '')) \
                    or fallback.get(c.topic, [])
                key = (c.topic, type_name)
                old = topics.get(key)
                count = index.counts.get(c.id, 0) + (old.message_count if old else 0)
                definition = schema.data.decode() if schema else ''
                topics[key] = BagTopic(c.topic, type_name, tuple(qos),
                                       c.metadata.get('topic_type_hash', ''), definition,
                                       count)
        self.topics = list(topics.values())
        self.complete = all(i.complete for i in self._indexes)
        self.message_count = sum(t.message_count for t in self.topics)
        starts = [c[0] for i in self._indexes for c in i.chunks] + \
            [m[0] for i in self._indexes for m in i.loose]
        ends = [c[1] for i in self._indexes for c in i.chunks] + \
            [m[0] for i in self._indexes for m in i.loose]
        self.start_time = min(starts) if starts else 0
        self.end_time = max(ends) if ends else 0

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self):
        for f in self._files:
            f.close()
        self._files = []

    def messages(self, topics=None, start_ns=None, stop_ns=None):
        """Yield BagMessage in log-time order.

        Only those in [start_ns, stop_ns) and of ``topics`` (names; None = all). Messages of
        equal time keep their file order.
        """
        wanted = None if topics is None else set(topics)
        heap = []
        serial = 0
        for f, index in zip(self._files, self._indexes):
            names = {cid: c.topic for cid, c in index.channels.items()}
            for chunk in index.chunks:
                start, end = chunk[:2]
                if (stop_ns is not None and start >= stop_ns) or \
                        (start_ns is not None and end < start_ns):
                    continue
                heap.append((start, serial, None, (f, chunk, names, index)))
                serial += 1
            if index.loose:
                batch = sorted((m for m in index.loose
                                if wanted is None or names.get(m[2]) in wanted),
                               key=lambda m: m[0])
                batch = [BagMessage(names.get(m[2], ''), m[0], m[1], m[3]) for m in batch]
                if batch:
                    it = iter(batch)
                    heap.append((batch[0].log_time, serial, it, next(it)))
                    serial += 1
        heapq.heapify(heap)
        while heap:
            key, order, it, item = heapq.heappop(heap)
            if it is None:
                it = self._load(*item, wanted)
                first = next(it, None)
                if first is not None:
                    heapq.heappush(heap, (first.log_time, order, it, first))
                continue
            # Yield from this chunk while it stays ahead of everything else.
            msg = item
            while True:
                if (start_ns is None or msg.log_time >= start_ns) and \
                        (stop_ns is None or msg.log_time < stop_ns):
                    yield msg
                nxt = next(it, None)
                if nxt is None:
                    break
                if heap and (nxt.log_time > heap[0][0]
                             or (nxt.log_time == heap[0][0] and order > heap[0][1])):
                    heapq.heappush(heap, (nxt.log_time, order, it, nxt))
                    break
                msg = nxt

    def _load(self, f, chunk, names, index, wanted):
        """An iterator over a chunk's messages in log-time order.

        With the chunk's message index (written by every common writer) messages are parsed
        one at a time as they are taken, so that a player does not stall on a big chunk;
        without one the whole chunk is parsed and sorted at once.
        """
        _, _, offset, index_offset, index_length = chunk
        try:
            _, _, raw = _read_chunk(f, offset)
            block = b''
            if index_length:
                f.seek(index_offset)
                block = f.read(index_length)
        except OSError as error:
            raise bag_os_error('read', f.name, error) from None
        for channel in index.channels.values():
            names.setdefault(channel.id, channel.topic)
        lists = []
        for opcode, start, end in _chunk_records(block):
            if opcode != Opcode.MESSAGE_INDEX:
                continue
            channel, size = struct.unpack_from('<HI', block, start)
            if wanted is not None and names.get(channel) not in wanted:
                continue
            entries = list(struct.iter_unpack('<QQ', block[start + 6:start + 6 + size]))
            entries.sort()  # (log time, offset): the spec wants them sorted; most are
            lists.append(entries)
        if block:
            return self._indexed(raw, lists, names)
        out = []

        def take(buf, start, end):
            channel, _, log, publish = MESSAGE_FIELDS.unpack_from(buf, start)
            topic = names.get(channel, '')
            if wanted is None or topic in wanted:
                out.append(BagMessage(topic, log, publish, bytes(buf[start + 22:end])))

        _parse_records(raw, index, take)
        out.sort(key=lambda m: m.log_time)
        return iter(out)

    @staticmethod
    def _indexed(raw, lists, names):
        head = RECORD_HEAD.unpack_from
        fields = MESSAGE_FIELDS.unpack_from
        entries = lists[0] if len(lists) == 1 else heapq.merge(*lists)
        for _, offset in entries:
            _, length = head(raw, offset)
            channel, _, log, publish = fields(raw, offset + 9)
            yield BagMessage(names.get(channel, ''), log, publish,
                             raw[offset + 31:offset + 9 + length])


def repair(path):
    """Make a file cut short by a crash end validly after its last whole record.

    Files this writer commits always end validly, but a SIGKILL that lands inside a commit's
    pwrite can tear the end, and tools that demand a footer (rosbags) then refuse the file;
    this cuts the torn bytes and writes the provisional end. Returns the bytes cut (0 if the
    file already ended validly).
    """
    path = pathlib.Path(path)
    try:
        with open(path, 'r+b') as f:
            if _summary_start(f) is not None:
                return 0
            size = f.seek(0, os.SEEK_END)
            keep = _index_by_scan(path, f).good_end
            f.truncate(keep)
            f.seek(keep)
            f.write(PROVISIONAL_END)
    except BagError:
        raise
    except OSError as error:
        raise bag_os_error('repair', path, error) from None
    return size - keep


# -- Playback timing ------------------------------------------------------------------------

class PlaybackTimeline:
    """Maps bag time (ns) to the monotonic clock (s) at a rate, with pause and restart.

    ``due(t)`` is when the message of bag time ``t`` must go out (inf while paused);
    ``bag_time(now)`` is the bag time being played, for /clock.
    """

    def __init__(self, bag_start_ns, rate, now, paused=False):
        self._check_rate(rate)
        self.rate = rate
        self._bag_anchor = bag_start_ns
        self._wall_anchor = now
        self.paused_at = now if paused else None

    @staticmethod
    def _check_rate(rate):
        if not (math.isfinite(rate) and rate > 0):
            raise ParameterError('rate', rate, 'must be positive')

    @property
    def paused(self):
        return self.paused_at is not None

    def due(self, bag_time_ns):
        if self.paused_at is not None:
            return math.inf
        return self._wall_anchor + (bag_time_ns - self._bag_anchor) / (self.rate * NS_PER_S)

    def bag_time(self, now):
        """Bag time (ns) played at ``now``; before the start (a delay) the start time."""
        now = self.paused_at if self.paused_at is not None else now
        elapsed = max(0.0, now - self._wall_anchor)
        return self._bag_anchor + int(round(elapsed * self.rate * NS_PER_S))

    def pause(self, now):
        if self.paused_at is None:
            self.paused_at = now

    def resume(self, now):
        if self.paused_at is not None:
            self._wall_anchor += now - self.paused_at
            self.paused_at = None

    def set_rate(self, rate, now):
        """Change the rate from the bag time reached now on (no jump)."""
        self._check_rate(rate)
        reached = self.bag_time(now)
        self._bag_anchor = reached
        self._wall_anchor = self.paused_at if self.paused_at is not None else now
        self.rate = rate

    def restart(self, bag_start_ns, now):
        """Play again from ``bag_start_ns`` (a loop): bag time jumps back."""
        self._bag_anchor = bag_start_ns
        self._wall_anchor = now
        if self.paused_at is not None:
            self.paused_at = now
