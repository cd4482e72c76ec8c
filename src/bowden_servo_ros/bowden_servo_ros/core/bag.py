"""Bags in the rosbag2 MCAP layout, written and read as raw CDR bytes, without ROS.

The writer produces what ``ros2 bag`` (Jazzy), rosbags and Foxglove read: an MCAP file with
profile ``ros2``, one ``ros2msg`` schema per type (the ``.msg`` text, then each dependency
after a line of ``=`` and ``MSG: pkg/Type``), ``cdr`` channels whose metadata holds the offered
QoS profiles (rosbag2 v9 YAML) and the type hash, chunks, a statistics record, and a
``metadata.yaml`` (version 9) beside the files of the bag directory.

Crash safety: every chunk is committed to the file in one ``pwrite`` together with a valid
provisional end (DataEnd, a Footer without summary, the magic), which the next commit
overwrites. After a SIGKILL the file therefore ends like a complete, unindexed MCAP and any
reader gets every committed chunk; a chunk is committed when it reaches ``chunk_size`` or
when its first message is ``chunk_interval`` old, so a crash loses at most that much.
``metadata.yaml`` is rewritten (atomically) when a topic or a file is added and after commits,
so rosbags can open the directory of a killed recorder too.

Times are integer nanoseconds (log time = receive time) unless a name says otherwise.
"""

from dataclasses import dataclass, field, replace
import heapq
import math
import os
import pathlib
import re
import struct
import time
from typing import NamedTuple
import zlib

from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, DataEnd, Footer, Schema
from mcap.writer import CompressionType, MCAP0_MAGIC, Writer
import yaml

from bowden_servo_ros.core.errors import BagError, ParameterError

PROFILE = 'ros2'
SCHEMA_ENCODING = 'ros2msg'
MESSAGE_ENCODING = 'cdr'
ROSBAG2_VERSION = 9
ROS_DISTRO = 'jazzy'
DEFINITION_SEPARATOR = '=' * 80
COMPRESSIONS = {'none': CompressionType.NONE, 'zstd': CompressionType.ZSTD,
                'lz4': CompressionType.LZ4}
LIBRARY = 'bowden_servo bag writer (mcap-python)'
NS_PER_S = 1_000_000_000
# Shortest time between two rewrites of metadata.yaml for new counts, s.
METADATA_PERIOD = 1.0
# RMW_DURATION_INFINITE, as the graph reports "no deadline" and rosbag2 writes it: (s, ns).
DURATION_INFINITE = (9223372036, 854775807)
# Message record overhead inside a chunk: opcode, length, channel, sequence, two times (bytes).
_MESSAGE_OVERHEAD = 1 + 8 + 2 + 4 + 8 + 8
_MESSAGE_FIELDS = struct.Struct('<HIQQ')
_RECORD_HEAD = struct.Struct('<BQ')
_CHUNK_HEAD = struct.Struct('<QQQI')


def _os_error(action, path, error):
    reason = error.strerror or str(error)
    return BagError(f'cannot {action} {path}: {reason}')


# -- QoS ------------------------------------------------------------------------------------

# rosbag2 v9 writes the policies as rmw's strings; v8 and older wrote rmw's integers.
_POLICIES = {
    'history': ('system_default', 'keep_last', 'keep_all', 'unknown'),
    'reliability': ('system_default', 'reliable', 'best_effort', 'unknown', 'best_available'),
    'durability': ('system_default', 'transient_local', 'volatile', 'unknown',
                   'best_available'),
    'liveliness': ('system_default', 'automatic', 'manual_by_node', 'manual_by_topic',
                   'unknown', 'best_available'),
}
_DURATIONS = ('deadline', 'lifespan', 'liveliness_lease_duration')


@dataclass(frozen=True)
class QosProfile:
    """One QoS profile as rosbag2 stores it: policies as rmw's strings, durations (s, ns)."""

    history: str = 'keep_last'
    depth: int = 10
    reliability: str = 'reliable'
    durability: str = 'volatile'
    deadline: tuple = (0, 0)
    lifespan: tuple = (0, 0)
    liveliness: str = 'system_default'
    liveliness_lease_duration: tuple = (0, 0)
    avoid_ros_namespace_conventions: bool = False

    def to_dict(self):
        """The rosbag2 v9 mapping of this profile (all nine keys)."""
        out = {}
        for name in ('history', 'depth', 'reliability', 'durability', 'deadline', 'lifespan',
                     'liveliness', 'liveliness_lease_duration',
                     'avoid_ros_namespace_conventions'):
            value = getattr(self, name)
            if name in _DURATIONS:
                value = {'sec': int(value[0]), 'nsec': int(value[1])}
            out[name] = value
        return out

    @classmethod
    def from_dict(cls, item):
        """A profile from a rosbag2 mapping, v9 strings or the integers of older versions."""
        values = {}
        for name, names in _POLICIES.items():
            value = item.get(name, 'unknown')
            if isinstance(value, int):
                value = names[value] if 0 <= value < len(names) else 'unknown'
            values[name] = str(value).lower() if str(value).lower() in names else 'unknown'
        for name in _DURATIONS:
            d = item.get(name) or {}
            values[name] = (int(d.get('sec', 0)), int(d.get('nsec', 0)))
        values['depth'] = int(item.get('depth', 0))
        values['avoid_ros_namespace_conventions'] = bool(
            item.get('avoid_ros_namespace_conventions', False))
        return cls(**values)


def qos_profiles_to_yaml(profiles):
    """The channel metadata text of ``offered_qos_profiles`` ('' for none)."""
    if not profiles:
        return ''
    return yaml.safe_dump([p.to_dict() for p in profiles], sort_keys=False,
                          default_flow_style=False).strip()


def qos_profiles_from_yaml(text):
    """Profiles from rosbag2's YAML (a text or an already loaded list); [] if none."""
    if not text:
        return []
    try:
        items = yaml.safe_load(text) if isinstance(text, str) else text
    except yaml.YAMLError as error:
        raise BagError(f'offered_qos_profiles is not YAML: {error}') from None
    if not isinstance(items, list):
        return []
    return [QosProfile.from_dict(item) for item in items if isinstance(item, dict)]


def recording_qos(offered):
    """Reliability and durability to request so as to match every publisher (rosbag2's rule).

    Reliable only if every publisher is reliable, transient local only if every one is.
    """
    if not offered:
        return 'reliable', 'volatile'
    reliable = all(p.reliability == 'reliable' for p in offered)
    latched = all(p.durability == 'transient_local' for p in offered)
    return ('reliable' if reliable else 'best_effort',
            'transient_local' if latched else 'volatile')


def playback_qos(offered, depth=10):
    """The profile to offer when replaying a topic recorded with ``offered`` profiles.

    As rosbag2: the recorded reliability and durability when all publishers agreed, else the
    default (reliable, volatile); history keep_last ``depth``. Unknown or system-default
    policies become the defaults.
    """
    base = QosProfile(depth=depth)
    if not offered:
        return base
    first = offered[0]
    same = all((p.reliability, p.durability) == (first.reliability, first.durability)
               for p in offered)
    if not same:
        return base
    reliability = first.reliability if first.reliability in ('reliable', 'best_effort') \
        else base.reliability
    durability = first.durability if first.durability in ('volatile', 'transient_local') \
        else base.durability
    return replace(base, reliability=reliability, durability=durability)


def parse_qos_overrides(entries):
    """``{topic: {policy: value}}`` from entries 'TOPIC:reliability=R,durability=D,depth=N'.

    Raises ParameterError with the reason for a malformed entry.
    """
    allowed = {'reliability': ('reliable', 'best_effort'),
               'durability': ('volatile', 'transient_local')}
    out = {}
    for entry in entries or ():
        topic, sep, rest = entry.rpartition(':')
        if not sep or not topic or not rest:
            raise ParameterError('qos_overrides', entry,
                                 "expected 'TOPIC:policy=value[,policy=value]'")
        policies = {}
        for item in rest.split(','):
            key, eq, value = (s.strip() for s in item.partition('='))
            if not eq:
                raise ParameterError('qos_overrides', entry, f'{item!r} is not policy=value')
            if key == 'depth':
                if not value.isdigit() or int(value) < 1:
                    raise ParameterError('qos_overrides', entry,
                                         'depth must be a positive integer')
                policies[key] = int(value)
            elif key in allowed and value in allowed[key]:
                policies[key] = value
            else:
                raise ParameterError('qos_overrides', entry,
                                     f'{key}={value} is not one of reliability='
                                     f'{"|".join(allowed["reliability"])}, durability='
                                     f'{"|".join(allowed["durability"])}, depth=N')
        out[topic] = policies
    return out


# -- Message definitions --------------------------------------------------------------------

_PRIMITIVES = {'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16',
               'uint16', 'int32', 'uint32', 'int64', 'uint64', 'string', 'wstring',
               'time', 'duration'}


def normalize_type_name(name):
    """'pkg/Type' or 'pkg/msg/Type' -> 'pkg/msg/Type'; BagError if it is neither."""
    parts = name.split('/')
    if len(parts) == 2:
        parts = [parts[0], 'msg', parts[1]]
    if len(parts) != 3 or not all(parts):
        raise BagError(f'{name!r} is not a message type name (pkg/msg/Type)')
    return '/'.join(parts)


_CONSTANT = re.compile(r'^\S+\s+[A-Za-z_][A-Za-z0-9_]*\s*=')


def msg_dependencies(text, package):
    """The complex field types of a .msg text, as 'pkg/msg/Type', in order of first use."""
    found = []
    for line in text.splitlines():
        line = line.split('#', 1)[0].strip()
        if not line or _CONSTANT.match(line):
            continue  # blank, comment or constant (constants are primitives)
        base = re.sub(r'\[[^\]]*\]$', '', line.split()[0])
        base = re.sub(r'<=\d+$', '', base)
        if base in _PRIMITIVES:
            continue
        name = normalize_type_name(base if '/' in base else f'{package}/{base}')
        if name not in found:
            found.append(name)
    return found


def message_definition(type_name, read_msg):
    """The rosbag2 ``ros2msg`` schema text of a type: its .msg text and its dependencies'.

    ``read_msg('pkg/msg/Type')`` returns that type's .msg text (for instance from the ament
    index, share/pkg/msg/Type.msg) or raises BagError. Dependencies follow depth-first, each
    once, after a line of 80 '=' and 'MSG: pkg/Type'.
    """
    root = normalize_type_name(type_name)
    blocks = []
    seen = set()

    def visit(name):
        seen.add(name)
        text = read_msg(name)
        if not text.endswith('\n'):
            text += '\n'
        blocks.append((name, text))
        for dep in msg_dependencies(text, name.split('/')[0]):
            if dep not in seen:
                visit(dep)

    visit(root)
    out = [blocks[0][1]]
    for name, text in blocks[1:]:
        pkg, _, typ = name.split('/')
        out.append(f'{DEFINITION_SEPARATOR}\nMSG: {pkg}/{typ}\n{text}')
    return ''.join(out)


def msg_file_reader(share_directory):
    """A ``read_msg`` for `message_definition` that reads share/<pkg>/msg/<Type>.msg.

    ``share_directory(pkg)`` gives the package's share directory (the ament index's answer).
    """
    def read(name):
        pkg, _, typ = normalize_type_name(name).split('/')
        try:
            return (pathlib.Path(share_directory(pkg)) / 'msg' / f'{typ}.msg').read_text()
        except (OSError, LookupError, ValueError) as error:
            raise BagError(f'no message definition for {name}: {error}') from None
    return read


# -- Topic selection ------------------------------------------------------------------------

_NAME_CHARS = re.compile(r'[A-Za-z0-9_/~{}]+')


class TopicSelection:
    """Which topics to take: names and regular expressions, to include and to exclude.

    An entry made only of topic-name characters (letters, digits, '_', '/', '~', '{}') is a
    name, resolved by ``resolve`` (relative names in the node's namespace); any other entry is
    a regular expression that must match the whole fully qualified name ('.*' = all). An
    empty include list takes every topic.
    """

    def __init__(self, include=(), exclude=(), resolve=None, name='topics'):
        resolve = resolve or (lambda n: n if n.startswith('/') else '/' + n)
        self.include_names, self.include_patterns = self._split(include, resolve, name)
        self.exclude_names, self.exclude_patterns = self._split(exclude, resolve,
                                                                'exclude_topics')
        self.everything = not include

    @staticmethod
    def _split(entries, resolve, name):
        names, patterns = set(), []
        for entry in entries or ():
            if _NAME_CHARS.fullmatch(entry):
                names.add(resolve(entry))
                continue
            try:
                patterns.append(re.compile(entry))
            except re.error as error:
                raise ParameterError(name, entry, f'not a valid regular expression: {error}')
        return names, patterns

    def matches(self, topic):
        """Whether the fully qualified ``topic`` is selected."""
        if topic in self.exclude_names or any(p.fullmatch(topic)
                                              for p in self.exclude_patterns):
            return False
        return (self.everything or topic in self.include_names
                or any(p.fullmatch(topic) for p in self.include_patterns))


def parse_remaps(entries, resolve=None):
    """``{from: to}`` from 'from:=to' entries; ParameterError for a malformed one.

    ``resolve`` makes a relative 'from' fully qualified (default: under '/').
    """
    resolve = resolve or (lambda n: n if n.startswith('/') else '/' + n)
    out = {}
    for entry in entries or ():
        src, sep, dst = (s.strip() for s in entry.partition(':='))
        if not sep or not src or not dst:
            raise ParameterError('remap', entry, "expected 'from:=to'")
        out[resolve(src)] = dst
    return out


# -- Writing --------------------------------------------------------------------------------

@dataclass(frozen=True)
class BagWriterConfig:
    """How a bag is written.

    chunk_size: uncompressed bytes that close a chunk; chunk_interval: the longest time (s) a
    chunk stays in memory, the most a crash can lose; compression: 'none', 'zstd' or 'lz4'
    (per chunk, inside the MCAP, as rosbag2's storage presets do); max_file_size (bytes) and
    max_file_duration (s of log time): start a new file past either, 0 = never.
    """

    chunk_size: int = 1024 * 1024
    chunk_interval: float = 1.0
    compression: str = 'zstd'
    max_file_size: int = 0
    max_file_duration: float = 0.0

    def __post_init__(self):
        if self.compression not in COMPRESSIONS:
            raise ParameterError('compression', self.compression,
                                 f'must be one of {sorted(COMPRESSIONS)}')
        if not 1024 <= self.chunk_size <= 2 ** 30:
            raise ParameterError('chunk_size', self.chunk_size, 'must be in [1 KiB, 1 GiB]')
        if not (math.isfinite(self.chunk_interval) and 0.01 <= self.chunk_interval <= 3600):
            raise ParameterError('chunk_interval', self.chunk_interval,
                                 'must be in [0.01, 3600] s')
        if self.max_file_size and self.max_file_size < 4096:
            raise ParameterError('max_file_size', self.max_file_size,
                                 'must be 0 (no split) or at least 4096 bytes')
        if self.max_file_size < 0:
            raise ParameterError('max_file_size', self.max_file_size, 'must not be negative')
        if not (math.isfinite(self.max_file_duration) and self.max_file_duration >= 0):
            raise ParameterError('max_file_duration', self.max_file_duration,
                                 'must be 0 (no split) or positive')


@dataclass(frozen=True)
class TopicInfo:
    """A topic to record.

    name: fully qualified; type: 'pkg/msg/Type'; offered_qos_profiles: QosProfile of each
    publisher; type_hash: RIHS01 ('' if unknown); definition: ros2msg text ('' if unknown).
    """

    name: str
    type: str
    offered_qos_profiles: tuple = ()
    type_hash: str = ''
    definition: str = ''


def _provisional_end():
    """DataEnd, a Footer that points at no summary, and the closing magic."""
    builder = RecordBuilder()
    DataEnd(data_section_crc=0).write(builder)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(builder)
    return builder.end() + MCAP0_MAGIC


_PROVISIONAL_END = _provisional_end()
_FOOTER_SIZE = 1 + 8 + 20
_FOOTER_HEAD = _RECORD_HEAD.pack(Opcode.FOOTER, 20)


class _CommittedFile:
    """The stream under an mcap Writer: writes gather in memory and reach the file in commits.

    Each commit is one pwrite of the gathered bytes followed by the provisional end, at the
    offset where the previous provisional end began, so the file on disk always ends like a
    valid MCAP.
    """

    def __init__(self, path):
        self.path = path
        try:
            self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except OSError as error:
            raise _os_error('create', path, error) from None
        self.committed = 0
        self._buffer = bytearray()

    # The stream interface mcap's Writer uses.
    def write(self, data):
        self._buffer += data
        return len(data)

    def tell(self):
        return self.committed + len(self._buffer)

    def flush(self):
        pass

    def commit(self, final=False):
        """Write what has gathered (and, unless ``final``, the provisional end)."""
        data = self._buffer + (b'' if final else _PROVISIONAL_END)
        try:
            view = memoryview(data)
            offset = self.committed
            while view:
                n = os.pwrite(self._fd, view, offset)
                view = view[n:]
                offset += n
            if final:
                os.ftruncate(self._fd, self.committed + len(self._buffer))
                os.fsync(self._fd)
        except OSError as error:
            self._restore()
            raise _os_error('write', self.path, error) from None
        self.committed += len(self._buffer)
        self._buffer = bytearray()

    def _restore(self):
        # A failed (or partial) write may have torn the end: put back the last good one.
        try:
            os.ftruncate(self._fd, self.committed)
            os.pwrite(self._fd, _PROVISIONAL_END, self.committed)
        except OSError:
            pass

    def close(self):
        try:
            os.close(self._fd)
        except OSError:
            pass


class _BagFile:
    """One MCAP file of a bag with its schemas, channels and counts."""

    def __init__(self, path, config):
        self.path = path
        self.stream = _CommittedFile(path)
        # The writer never closes a chunk itself: BagWriter decides, so that every closed
        # chunk is committed at once.
        self.writer = Writer(self.stream, chunk_size=2 ** 62,
                             compression=COMPRESSIONS[config.compression])
        self.writer.start(profile=PROFILE, library=LIBRARY)
        self.schemas = {}
        self.channels = {}
        self.message_count = 0
        self.start_ns = None
        self.end_ns = None
        self.stream.commit()

    def add_topic(self, index, topic):
        schema = self.schemas.get(topic.type)
        if schema is None:
            encoding = SCHEMA_ENCODING if topic.definition else ''
            schema = self.writer.register_schema(topic.type, encoding,
                                                 topic.definition.encode())
            self.schemas[topic.type] = schema
        metadata = {'offered_qos_profiles': qos_profiles_to_yaml(topic.offered_qos_profiles)}
        if topic.type_hash:
            metadata['topic_type_hash'] = topic.type_hash
        self.channels[index] = self.writer.register_channel(topic.name, MESSAGE_ENCODING,
                                                            schema, metadata)


class BagWriter:
    """Writes a rosbag2 bag directory of MCAP files from raw CDR messages.

    ``add_topic`` returns the topic's index for ``write``; call ``poll`` at least every few
    tens of ms (``flush_deadline`` says by when) so chunks are committed on time; ``close``
    finishes the file (summary, indexes) and metadata.yaml. Every failure to create or write a
    file raises BagError with the path and the reason; the writer then refuses more messages.
    """

    def __init__(self, directory, config=None, clock=time.monotonic):
        self.config = config or BagWriterConfig()
        self.directory = pathlib.Path(directory)
        self._clock = clock
        try:
            occupied = self.directory.exists() and any(self.directory.iterdir())
            if not occupied:
                self.directory.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise _os_error('create bag', self.directory, error) from None
        if occupied:
            raise BagError(f'cannot create bag {self.directory}: it exists and is not empty')
        self.topics = []
        self.counts = []
        self.files = []
        self.message_count = 0
        self.start_ns = None
        self.end_ns = None
        self._file = None
        self._failed = None
        self._pending_bytes = 0
        self._chunk_started = None
        self._split_due = False
        self._metadata_due = False
        self._metadata_time = -math.inf
        self._open_file()

    @property
    def path(self):
        """The file being written."""
        return self._file.path if self._file else None

    @property
    def closed(self):
        return self._file is None

    @property
    def failed(self):
        """The BagError that stopped the writer, or None."""
        return self._failed

    def add_topic(self, topic):
        """Register a topic (TopicInfo); returns its index for `write`."""
        self._check()
        index = len(self.topics)
        self.topics.append(topic)
        self.counts.append(0)
        self._guard(self._file.add_topic, index, topic)
        self._write_metadata()
        return index

    def write(self, topic, log_time_ns, data, publish_time_ns=None):
        """Add one message of topic index ``topic``: CDR bytes received at ``log_time_ns``."""
        self._check()
        f = self._file
        cfg = self.config
        if self._split_due or (cfg.max_file_duration and f.start_ns is not None
                               and log_time_ns - f.start_ns
                               >= cfg.max_file_duration * NS_PER_S):
            self.split()
            f = self._file
        self._guard(f.writer.add_message, f.channels[topic], log_time_ns, data,
                    log_time_ns if publish_time_ns is None else publish_time_ns)
        self.counts[topic] += 1
        self.message_count += 1
        f.message_count += 1
        if f.start_ns is None or log_time_ns < f.start_ns:
            f.start_ns = log_time_ns
        if f.end_ns is None or log_time_ns > f.end_ns:
            f.end_ns = log_time_ns
        if self.start_ns is None or log_time_ns < self.start_ns:
            self.start_ns = log_time_ns
        if self.end_ns is None or log_time_ns > self.end_ns:
            self.end_ns = log_time_ns
        self._pending_bytes += len(data) + _MESSAGE_OVERHEAD
        if self._chunk_started is None:
            self._chunk_started = self._clock()
        if self._pending_bytes >= cfg.chunk_size:
            self._commit_chunk()

    def flush_deadline(self):
        """Clock time by which `poll` must run to keep the chunk_interval promise, or None."""
        if self._chunk_started is None:
            return None
        return self._chunk_started + self.config.chunk_interval

    def poll(self, now=None):
        """Commit the open chunk if it is chunk_interval old; refresh metadata.yaml."""
        if self._file is None or self._failed:
            return
        now = self._clock() if now is None else now
        if self._chunk_started is not None and now >= self.flush_deadline():
            self._commit_chunk()
        # Counts only: topics and files reach metadata.yaml as soon as they are added.
        if self._metadata_due and now - self._metadata_time >= METADATA_PERIOD:
            self._write_metadata()

    def flush(self):
        """Commit the open chunk now."""
        self._check()
        if self._chunk_started is not None:
            self._commit_chunk()

    def split(self):
        """Finish the current file and continue in a new one."""
        self._check()
        self._finish_file()
        self._open_file()

    def close(self):
        """Finish the file and metadata.yaml.

        Raises BagError if that fails; the data committed so far stays readable.
        """
        if self._file is None:
            return
        try:
            if self._failed:
                raise self._failed
            self._finish_file()
        finally:
            if self._file is not None:
                self._file.stream.close()
                self._file = None

    def _check(self):
        if self._failed:
            raise self._failed
        if self._file is None:
            raise BagError(f'bag {self.directory} is closed')

    def _guard(self, fn, *args):
        try:
            return fn(*args)
        except BagError as error:
            self._failed = error
            raise
        except (OSError, McapError) as error:
            self._failed = _os_error('write', self.path, error)
            raise self._failed from None

    def _commit_chunk(self):
        f = self._file
        self._guard(f.writer.flush)
        self._guard(f.stream.commit)
        self._pending_bytes = 0
        self._chunk_started = None
        self._metadata_due = True
        if self.config.max_file_size and f.stream.committed >= self.config.max_file_size:
            self._split_due = True

    def _open_file(self):
        name = f'{self.directory.name}_{len(self.files)}.mcap'
        try:
            f = _BagFile(self.directory / name, self.config)
        except BagError as error:
            self._failed = error
            raise
        except (OSError, McapError) as error:
            self._failed = _os_error('write', self.directory / name, error)
            raise self._failed from None
        self._file = f
        self.files.append(f)
        self._split_due = False
        for index, topic in enumerate(self.topics):
            self._guard(f.add_topic, index, topic)
        self._write_metadata()

    def _finish_file(self):
        f = self._file
        self._guard(f.writer.add_metadata, 'rosbag2',
                    {'serialized_metadata': yaml.safe_dump(
                        self._metadata()['rosbag2_bagfile_information'], sort_keys=False)})
        self._guard(f.writer.finish)
        self._guard(f.stream.commit, True)
        f.stream.close()
        self._file = None
        self._pending_bytes = 0
        self._chunk_started = None
        self._write_metadata()

    def _metadata(self):
        def span(start, end):
            if start is None:
                return {'nanoseconds_since_epoch': 0}, {'nanoseconds': 0}
            return {'nanoseconds_since_epoch': start}, {'nanoseconds': end - start}

        start, duration = span(self.start_ns, self.end_ns)
        files = []
        for f in self.files:
            f_start, f_duration = span(f.start_ns, f.end_ns)
            files.append({'path': f.path.name, 'starting_time': f_start,
                          'duration': f_duration, 'message_count': f.message_count})
        topics = [{'topic_metadata': {
            'name': t.name, 'type': t.type, 'serialization_format': MESSAGE_ENCODING,
            'offered_qos_profiles': [p.to_dict() for p in t.offered_qos_profiles],
            'type_description_hash': t.type_hash}, 'message_count': count}
            for t, count in zip(self.topics, self.counts)]
        return {'rosbag2_bagfile_information': {
            'version': ROSBAG2_VERSION,
            'storage_identifier': 'mcap',
            'duration': duration,
            'starting_time': start,
            'message_count': self.message_count,
            'topics_with_message_count': topics,
            'compression_format': '',
            'compression_mode': '',
            'relative_file_paths': [f.path.name for f in self.files],
            'files': files,
            'custom_data': {},
            'ros_distro': ROS_DISTRO,
        }}

    def _write_metadata(self):
        path = self.directory / 'metadata.yaml'
        temporary = self.directory / '.metadata.yaml.tmp'
        try:
            temporary.write_text(yaml.safe_dump(self._metadata(), sort_keys=False))
            os.replace(temporary, path)
        except OSError as error:
            self._failed = _os_error('write', path, error)
            raise self._failed from None
        self._metadata_due = False
        self._metadata_time = self._clock()


# -- Reading --------------------------------------------------------------------------------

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
        opcode, length = _RECORD_HEAD.unpack_from(buf, pos)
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
    opcode, length = _RECORD_HEAD.unpack(head)
    body = f.read(length)
    if opcode != Opcode.CHUNK or len(body) != length or length < 40:
        raise BagError(f'{f.name}: no whole chunk at offset {offset}')
    start, end, size, crc = _CHUNK_HEAD.unpack_from(body, 0)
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
    if size < len(MCAP0_MAGIC) * 2 + _FOOTER_SIZE:
        return None
    f.seek(size - _FOOTER_SIZE - len(MCAP0_MAGIC))
    tail = f.read()
    if tail[-len(MCAP0_MAGIC):] != MCAP0_MAGIC or tail[:9] != _FOOTER_HEAD:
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
        channel, _, log, publish = _MESSAGE_FIELDS.unpack_from(buf, start)
        index.loose.append((log, publish, channel, bytes(buf[start + 22:end])))
        counts[channel] = counts.get(channel, 0) + 1

    pos = len(MCAP0_MAGIC)
    chunk = None  # the last chunk while its message index records follow it
    while pos + 9 <= size:
        f.seek(pos)
        opcode, length = _RECORD_HEAD.unpack(f.read(9))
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


def _bag_files(path):
    path = pathlib.Path(path)
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise BagError(f'no bag at {path}: not a directory or an .mcap file')
    files = []
    meta = path / 'metadata.yaml'
    if meta.is_file():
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


def _metadata_qos(path):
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
            for p in _bag_files(self.path):
                f = open(p, 'rb')
                self._files.append(f)
                self._indexes.append(_index_from_summary(p, f) or _index_by_scan(p, f))
        except BagError:
            self.close()
            raise
        except OSError as error:
            self.close()
            raise _os_error('read', self.path, error) from None
        fallback = _metadata_qos(self.path) if self.path.is_dir() else {}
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
            raise _os_error('read', f.name, error) from None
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
            channel, _, log, publish = _MESSAGE_FIELDS.unpack_from(buf, start)
            topic = names.get(channel, '')
            if wanted is None or topic in wanted:
                out.append(BagMessage(topic, log, publish, bytes(buf[start + 22:end])))

        _parse_records(raw, index, take)
        out.sort(key=lambda m: m.log_time)
        return iter(out)

    @staticmethod
    def _indexed(raw, lists, names):
        head = _RECORD_HEAD.unpack_from
        fields = _MESSAGE_FIELDS.unpack_from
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
            f.write(_PROVISIONAL_END)
    except BagError:
        raise
    except OSError as error:
        raise _os_error('repair', path, error) from None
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


__all__ = ['BagMessage', 'BagReader', 'BagTopic', 'BagWriter', 'BagWriterConfig',
           'PlaybackTimeline', 'QosProfile', 'TopicInfo', 'TopicSelection',
           'message_definition', 'msg_file_reader', 'normalize_type_name',
           'parse_qos_overrides', 'parse_remaps', 'playback_qos', 'qos_profiles_from_yaml',
           'qos_profiles_to_yaml', 'recording_qos', 'repair']
