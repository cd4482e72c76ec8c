"""The bag writer: rosbag2 MCAP files of raw CDR messages, safe against a crash (`core.bags.bag`).

Crash safety: every chunk is committed to the file in one ``pwrite`` together with a valid
provisional end (DataEnd, a Footer without summary, the magic), which the next commit
overwrites. After a SIGKILL the file therefore ends like a complete, unindexed MCAP and any
reader gets every committed chunk; a chunk is committed when it reaches ``chunk_size`` or
when its first message is ``chunk_interval`` old, so a crash loses at most that much.
``metadata.yaml`` is rewritten (atomically) when a topic or a file is added and after commits,
so rosbags can open the directory of a killed recorder too; it counts only what has been
committed to the file (`_Committed`), never the open chunk, so after a SIGKILL it claims no
more messages than a reader finds.
"""

from dataclasses import dataclass
import math
import os
import pathlib
import shutil
import time

from bowden_servo_ros.core.bags.bag_format import (
    bag_os_error, COMPRESSIONS, dump_yaml, LIBRARY, MESSAGE_ENCODING, METADATA_PERIOD, NS_PER_S,
    PROFILE, PROVISIONAL_END, qos_profiles_to_yaml, ROS_DISTRO, ROSBAG2_VERSION, SCHEMA_ENCODING,
)
from bowden_servo_ros.core.bags.mcap_file import (
    MESSAGE, MESSAGE_FIELDS_SIZE, MESSAGE_HEAD, McapFile,
)
from bowden_servo_ros.core.errors import BagError, ParameterError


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
            raise bag_os_error('create', path, error) from None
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
        data = self._buffer + (b'' if final else PROVISIONAL_END)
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
            torn = self._restore()
            failure = bag_os_error('write', self.path, error)
            if torn:
                failure.args = (f'{failure}; restoring the last good end failed too '
                                f'({torn}): run bag_reindex on the bag',)
            raise failure from None
        self.committed += len(self._buffer)
        self._buffer = bytearray()

    def _restore(self):
        """Put back the last good end a failed (or partial) write may have torn; the error
        if that failed too (the caller's report says so), else None."""
        try:
            os.ftruncate(self._fd, self.committed)
            os.pwrite(self._fd, PROVISIONAL_END, self.committed)
        except OSError as error:
            return error
        return None

    def close(self):
        try:
            os.close(self._fd)
        except OSError:
            pass


class _Committed:
    """Counts and time span of the messages committed to a file (or a bag), as on disk."""

    def __init__(self):
        self.message_count = 0
        self.start_ns = None
        self.end_ns = None

    def take(self, count, start_ns, end_ns):
        self.message_count, self.start_ns, self.end_ns = count, start_ns, end_ns


class _BagFile:
    """One MCAP file of a bag with its schemas, channels and counts.

    Channel ids are the bag's topic indexes + 1: every file registers every topic, in order.
    """

    def __init__(self, path, config):
        self.path = path
        self.stream = _CommittedFile(path)
        self.mcap = McapFile(self.stream, config.compression, PROFILE, LIBRARY)
        self.schemas = {}
        self.committed = _Committed()
        self.stream.commit()

    def add_topic(self, index, topic):
        schema = self.schemas.get(topic.type)
        if schema is None:
            encoding = SCHEMA_ENCODING if topic.definition else ''
            schema = self.mcap.add_schema(topic.type, encoding, topic.definition.encode())
            self.schemas[topic.type] = schema
        metadata = {'offered_qos_profiles': qos_profiles_to_yaml(topic.offered_qos_profiles)}
        if topic.type_hash:
            metadata['topic_type_hash'] = topic.type_hash
        self.mcap.add_channel(topic.name, MESSAGE_ENCODING, schema, metadata)  # id index + 1


class BagWriter:
    """Writes a rosbag2 bag directory of MCAP files from raw CDR messages.

    ``add_topic`` returns the topic's index for ``write``; call ``poll`` at least every few
    tens of ms (``flush_deadline`` says by when) so chunks are committed on time; ``close``
    finishes the file (summary, indexes) and metadata.yaml. Every failure to create or write a
    file raises BagError with the path and the reason; the writer then refuses more messages.

    `write` is the recorder's hot path (tens of thousands of calls a second), so it does as
    little as it can per message: one range check of the log time routes every rare case (a
    closed or failed writer, a new file's first message, a file split due, a time before the
    file's start) to `_out_of_range`; counts and time spans are taken per chunk.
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
            raise bag_os_error('create bag', self.directory, error) from None
        if occupied:
            raise BagError(f'cannot create bag {self.directory}: it exists and is not empty')
        self.topics = []
        self.committed_counts = []   # per topic, of the committed chunks
        self._finished_counts = []   # per topic, of the files finished before this one
        self.committed = _Committed()
        self.files = []
        self._file = None
        self._failed = None
        self._chunk_size = self.config.chunk_size
        self._duration_ns = round(self.config.max_file_duration * NS_PER_S)
        # write() takes log times in [_low, _split_at) without a second look: _low is the
        # file's earliest log time (inf before its first message), _split_at where a
        # max_file_duration split is due (-inf: the writer must look, see _out_of_range).
        self._low = math.inf
        self._split_at = -math.inf
        self._chunk = None           # the open file's McapFile.chunk and .index
        self._index = None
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

    @property
    def counts(self):
        """Messages written per topic index, committed or not."""
        if self._file is None:
            return list(self.committed_counts)
        return [c + len(ix) // 2 for c, ix in zip(self.committed_counts, self._index)]

    @property
    def message_count(self):
        """Messages written, committed or not."""
        pending = self._file.mcap.pending_messages() if self._file else 0
        return self.committed.message_count + pending

    def add_topic(self, topic):
        """Register a topic (TopicInfo); returns its index for `write`."""
        self._check()
        index = len(self.topics)
        self.topics.append(topic)
        self.committed_counts.append(0)
        self._finished_counts.append(0)
        self._guard(self._file.add_topic, index, topic)
        self._write_metadata()
        return index

    def write(self, topic, log_time_ns, data, publish_time_ns=None):
        """Add one message of topic index ``topic``: CDR bytes received at ``log_time_ns``.

        ``data`` is bytes-like; the times are integer ns (publish time: the log time if None).
        """
        if not self._low <= log_time_ns < self._split_at:
            self._out_of_range(log_time_ns)
        index = self._index[topic]
        chunk = self._chunk
        # Packed first: a bad argument raises before the chunk or its index is touched.
        head = MESSAGE_HEAD.pack(MESSAGE, MESSAGE_FIELDS_SIZE + len(data), topic + 1, 0,
                                 log_time_ns,
                                 log_time_ns if publish_time_ns is None else publish_time_ns)
        index.append(log_time_ns)
        index.append(len(chunk))
        chunk += head
        chunk += data
        if self._chunk_started is None:
            self._chunk_started = self._clock()
        if len(chunk) >= self._chunk_size:
            self._commit_chunk()

    def _out_of_range(self, log_time_ns):
        """The rare cases of `write`: refuse, split, or take a new earliest time."""
        self._check()
        if self._split_due or log_time_ns >= self._split_at > self._low:
            self.split()
        if log_time_ns < self._low:
            self._low = log_time_ns
        self._split_at = self._low + self._duration_ns if self._duration_ns else math.inf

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
                self._file = self._chunk = self._index = None
                self._split_at = -math.inf

    def _check(self):
        if self._failed:
            raise self._failed
        if self._file is None:
            raise BagError(f'bag {self.directory} is closed')

    def _fail(self, error):
        """Stop the writer with ``error`` (a BagError); returns it."""
        self._failed = error
        self._split_at = -math.inf   # write() then looks, and raises it
        return error

    def _guard(self, fn, *args):
        try:
            return fn(*args)
        except BagError as error:
            raise self._fail(error)
        except OSError as error:
            raise self._fail(bag_os_error('write', self.path, error)) from None

    def _commit_chunk(self):
        f = self._file
        self._guard(f.mcap.close_chunk)
        self._guard(f.stream.commit)
        self._take_committed(f)
        self._chunk_started = None
        self._metadata_due = True
        if self.config.max_file_size and f.stream.committed >= self.config.max_file_size:
            self._split_due = True
            self._split_at = -math.inf

    def _open_file(self):
        name = f'{self.directory.name}_{len(self.files)}.mcap'
        try:
            f = _BagFile(self.directory / name, self.config)
        except BagError as error:
            raise self._fail(error)
        except OSError as error:
            raise self._fail(bag_os_error('write', self.directory / name, error)) from None
        self._file = f
        self.files.append(f)
        self._chunk, self._index = f.mcap.chunk, f.mcap.index
        self._split_due = False
        self._low, self._split_at = math.inf, -math.inf
        self._finished_counts = list(self.committed_counts)
        for index, topic in enumerate(self.topics):
            self._guard(f.add_topic, index, topic)
        self._write_metadata()

    def _finish_file(self):
        f = self._file
        if self._chunk_started is not None:
            self._commit_chunk()   # so the summary's metadata record counts the last chunk
        self._guard(f.mcap.add_metadata, 'rosbag2',
                    {'serialized_metadata': dump_yaml(
                        self._metadata()['rosbag2_bagfile_information'])})
        self._guard(f.mcap.finish)
        self._guard(f.stream.commit, True)
        self._take_committed(f)
        f.stream.close()
        f.mcap = None  # its records (the summary's) are written
        self._file = self._chunk = self._index = None
        self._low, self._split_at = math.inf, -math.inf
        self._chunk_started = None
        self._write_metadata()

    def _take_committed(self, f):
        # Everything closed into chunks so far is in the file now.
        m = f.mcap
        f.committed.take(m.message_count, m.start_ns, m.end_ns)
        done = [g.committed for g in self.files if g.committed.start_ns is not None]
        self.committed.take(sum(c.message_count for c in done),
                            min((c.start_ns for c in done), default=None),
                            max((c.end_ns for c in done), default=None))
        counts = list(self._finished_counts)
        for k, n in enumerate(m.channel_counts):
            counts[k] += n
        self.committed_counts = counts

    def _metadata(self):
        def span(start, end):
            if start is None:
                return {'nanoseconds_since_epoch': 0}, {'nanoseconds': 0}
            return {'nanoseconds_since_epoch': start}, {'nanoseconds': end - start}

        # Only what is committed: the open chunk is in memory and a crash would lose it.
        start, duration = span(self.committed.start_ns, self.committed.end_ns)
        files = []
        for f in self.files:
            c = f.committed
            f_start, f_duration = span(c.start_ns, c.end_ns)
            files.append({'path': f.path.name, 'starting_time': f_start,
                          'duration': f_duration, 'message_count': c.message_count})
        topics = [{'topic_metadata': {
            'name': t.name, 'type': t.type, 'serialization_format': MESSAGE_ENCODING,
            'offered_qos_profiles': [p.to_dict() for p in t.offered_qos_profiles],
            'type_description_hash': t.type_hash}, 'message_count': count}
            for t, count in zip(self.topics, self.committed_counts)]
        return {'rosbag2_bagfile_information': {
            'version': ROSBAG2_VERSION,
            'storage_identifier': 'mcap',
            'duration': duration,
            'starting_time': start,
            'message_count': self.committed.message_count,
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
            temporary.write_text(dump_yaml(self._metadata()))
            os.replace(temporary, path)
        except OSError as error:
            raise self._fail(bag_os_error('write', path, error)) from None
        self._metadata_due = False
        self._metadata_time = self._clock()


# -- Reindexing a bag torn by a crash ---------------------------------------------------------

@dataclass(frozen=True)
class ReindexedFile:
    """What `reindex` did to one file: its name, the messages kept, whether it was indexed."""

    name: str
    message_count: int
    was_indexed: bool


def reindex(path, config=None):
    """Rewrite a bag (a directory or one .mcap file) as indexed files and a true metadata.yaml.

    The counterpart of ``ros2 bag reindex`` for a file a crash left without its summary (or
    with a torn end): every whole chunk is read (`BagReader`, by a scan where there is no
    index), written anew by a `BagWriter` beside the bag, and the new files then replace the
    old ones, split as they were, with metadata.yaml written from what the new files hold.
    The directory's .mcap files are taken as they are on disk, whatever the old metadata.yaml
    lists. Returns a `ReindexedFile` per file; raises `BagError` (nothing changed) if a file
    cannot be read at all, e.g. one that is not MCAP.
    """
    # Imported here: the reader does not need the writer, and this keeps the import one way.
    from bowden_servo_ros.core.bags.bag_reader import bag_files, BagReader, metadata_qos

    path = pathlib.Path(path)
    sources = bag_files(path, metadata=False)
    fallback_qos = metadata_qos(path) if path.is_dir() else {}
    work = (path if path.is_dir() else path.parent) / f'.{path.name}.reindex'
    if work.exists():
        raise BagError(f'cannot reindex {path}: {work} is left from an earlier run; remove it')
    done = []
    readers = []
    try:
        try:
            for p in sources:
                readers.append(BagReader(p))
            writer = BagWriter(work / (path.name if path.is_dir() else path.stem), config)
            index = {}
            for reader in readers:
                for t in reader.topics:
                    if t.name not in index:
                        index[t.name] = writer.add_topic(TopicInfo(
                            t.name, t.type, tuple(t.offered_qos_profiles)
                            or tuple(fallback_qos.get(t.name, ())), t.type_hash,
                            t.definition))
            for k, (source, reader) in enumerate(zip(sources, readers)):
                if k:
                    writer.split()
                before = writer.message_count
                for m in reader.messages():
                    writer.write(index[m.topic], m.log_time, m.data, m.publish_time)
                done.append(ReindexedFile(source.name, writer.message_count - before,
                                          reader.complete))
            writer.close()
        finally:
            for reader in readers:
                reader.close()
        _swap_in(path, sources, writer)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return done


def _swap_in(path, sources, writer):
    """Put the rewritten files in place of ``sources``, then metadata.yaml (os.replace)."""
    try:
        if path.is_file():
            os.replace(writer.files[0].path, path)
            return
        new = [f.path for f in writer.files]
        for f in new:
            os.replace(f, path / f.name)
        names = {f.name for f in new}
        for old in sources:
            if old.name not in names:
                old.unlink()
        os.replace(writer.directory / 'metadata.yaml', path / 'metadata.yaml')
    except OSError as error:
        raise bag_os_error('reindex', path, error) from None
