"""The bag core: rosbag2 MCAP that rosbags and mcap_ros2 read, crash safety, errors, timing."""

import errno
import math
import os
import pathlib
import subprocess
import sys

from ament_index_python.packages import get_package_share_directory
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from mcap.reader import make_reader
from mcap_ros2._dynamic import serialize_dynamic  # the encoder mcap_ros2's Writer uses
from mcap_ros2.reader import read_ros2_messages
import pytest
from rclpy.serialization import deserialize_message
from rosbags.interfaces import QosDurability, QosReliability
from rosbags.rosbag2 import Reader as RosbagsReader
from rosbags.typesys import get_types_from_msg, get_typestore, Stores
from sensor_msgs.msg import JointState
import yaml

from bowden_servo_msgs.msg import (ControllerState, ControllerStateArray, HeaterCommand,
                                   HeaterCommandArray, PlantTruth, PlantTruthArray, ServoState,
                                   ServoStateArray)
from bowden_servo_ros.core.bags import bag
from bowden_servo_ros.core.errors import BagError, ParameterError
from conftest import TOP

READ_MSG = bag.msg_file_reader(get_package_share_directory)
CUSTOM = ('ControllerState', 'HeaterCommand', 'PlantTruth', 'ServoState')
T0 = 1_700_000_000_000_000_000  # ns since the epoch


def type_name(msg):
    """'pkg/msg/Type' of a message object or class."""
    cls = msg if isinstance(msg, type) else type(msg)
    return f'{cls.__module__.split(".")[0]}/msg/{cls.__name__}'


_ENCODERS = {}


class _Fields:
    """A message seen by mcap_ros2's encoder: rclpy's one-byte ``byte`` values as ints."""

    def __init__(self, msg):
        self._msg = msg

    def __getattr__(self, name):
        value = getattr(self._msg, name)
        if isinstance(value, bytes) and len(value) == 1:
            return value[0]
        if hasattr(value, 'get_fields_and_field_types'):
            return _Fields(value)
        if isinstance(value, list) and value and hasattr(value[0], 'get_fields_and_field_types'):
            return [_Fields(v) for v in value]
        return value


def cdr(msg):
    """CDR bytes of a message as on the wire (rclpy's serialize_message pads differently)."""
    name = type_name(msg)
    if name not in _ENCODERS:
        _ENCODERS[name] = serialize_dynamic(name, bag.message_definition(name, READ_MSG))[name]
    return _ENCODERS[name](_Fields(msg))


def message_class(name):
    pkg, _, cls = name.split('/')
    return getattr(__import__(f'{pkg}.msg', fromlist=[cls]), cls)


def decode(data, name):
    return deserialize_message(data, message_class(name))


def sample_messages(n, period_ns=1_000_000, prefix=''):
    """(topic, log time, message) of the stack's types, round robin, ``period_ns`` apart."""
    out = []
    for i in range(n):
        t = T0 + i * period_ns
        kind = i % 6
        if kind == 0:
            msg, topic = JointState(name=['servo_joint'], position=[i * 1e-3],
                                    velocity=[-i * 1e-3]), 'joint_states'
        elif kind == 1:
            msg, topic = ServoState(joint_name='servo_joint', potentiometer_counts=i,
                                    position=0.5, fault_flags=ServoState.FAULT_DUTY_CAPPED,
                                    heater_enabled=True), 'servo/state'
        elif kind == 2:
            msg, topic = HeaterCommand(duty=(i % 100) / 100.0), 'servo/heater_command'
        elif kind == 3:
            msg, topic = ControllerState(joint_name='servo_joint', algorithm='smc',
                                         mode=ControllerState.MODE_TRACKING, error=0.1 * i,
                                         saturated=bool(i % 2)), 'controller/state'
        elif kind == 4:
            msg, topic = PlantTruth(joint_name='servo_joint', wire_temperature=22.0 + i,
                                    branch=PlantTruth.BRANCH_HEATING), 'simulator/truth'
        else:
            msg = DiagnosticArray(status=[DiagnosticStatus(
                name='servo', message='ok', values=[KeyValue(key='i', value=str(i))])])
            topic = 'diagnostics'
        msg_header = getattr(msg, 'header', None)
        if msg_header is not None:
            msg_header.stamp.sec, msg_header.stamp.nanosec = divmod(t, 1_000_000_000)
        out.append((f'{prefix}/{topic}', t, msg))
    return out


# The topics a simulator and a controller serving several joints publish at the feedback rate
# (bowden_servo_msgs 0.4.0 arrays), and /diagnostics.
JOINT_SET_TOPICS = ('joint_states', 'servo/state', 'simulator/truth', 'servo/heater_command',
                    'controller/state')


def joint_set_messages(i, t, joints=12):
    """(relative topic, message) of tick ``i`` at ``t`` ns of a ``joints``-joint set.

    Every field moves with the tick and the joint, as the nodes' would (so compression and
    equality checks see real variety); the stamps are ``t``.
    """
    def stamped(msg):
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(t, 1_000_000_000)
        return msg

    names = [f'joint_{k}' for k in range(joints)]
    angle = [0.8 + 0.5 * math.sin(1e-2 * i + 0.3 * k) for k in range(joints)]
    duty = [0.5 + 0.5 * math.cos(2e-2 * i + k) for k in range(joints)]
    return [
        ('joint_states', stamped(JointState(
            name=names, position=angle, velocity=[1e-3 * (i % 50 - k) for k in range(joints)]))),
        ('servo/state', stamped(ServoStateArray(servos=[stamped(ServoState(
            joint_name=n, potentiometer_counts=int(a * 300) + k, potentiometer_full_scale=1023,
            position=a, duty_applied=d, duty_commanded=d, supply_voltage=12.0 - 1e-4 * i,
            heater_enabled=True, fault_flags=ServoState.FAULT_DUTY_CAPPED if d > 0.9 else 0,
            command_latency=1e-4 * (k + 1)))
            for k, (n, a, d) in enumerate(zip(names, angle, duty))]))),
        ('simulator/truth', stamped(PlantTruthArray(joints=[stamped(PlantTruth(
            joint_name=n, wire_temperature=40.0 + 30 * d, tube_temperature=25.0 + k,
            wire_stress=1e8 * a, martensite_fraction=1 - d, branch=1 if i % 2 else -1,
            position=a, velocity=1e-3 * k, heating_power=d * 3.0, wire_resistance=8.0 - a,
            load_torque=1e-3)) for k, (n, a, d) in enumerate(zip(names, angle, duty))]))),
        ('servo/heater_command', stamped(HeaterCommandArray(joint_names=names, duty=duty))),
        ('controller/state', stamped(ControllerStateArray(joints=[stamped(ControllerState(
            joint_name=n, algorithm='smc', mode=ControllerState.MODE_TRACKING, reference=a + 0.01,
            position=a, error=0.01, error_rate=1e-3 * k, error_acceleration=-1e-3 * i % 7,
            sliding_variable=0.02 * d, duty=d, saturated=d > 0.95))
            for k, (n, a, d) in enumerate(zip(names, angle, duty))],
            reference_velocity=[0.1 * k for k in range(joints)]))),
    ]


def joint_set_diagnostics(i, joints=12):
    """A /diagnostics message with one status per joint, as the nodes send once a second."""
    return DiagnosticArray(status=[DiagnosticStatus(
        name=f'simulator: joint_{k}', message='ok', hardware_id=f'joint_{k}',
        values=[KeyValue(key='tick', value=str(i)), KeyValue(key='duty', value='0.5')])
        for k in range(joints)])


def write_bag(path, samples, config=None, qos=None):
    """A bag of ``samples`` written with the core writer; returns the writer (closed)."""
    writer = bag.BagWriter(path, config)
    topics = {}
    for topic, t, msg in samples:
        if topic not in topics:
            name = type_name(msg)
            topics[topic] = writer.add_topic(bag.TopicInfo(
                topic, name, tuple((qos or {}).get(topic, (bag.QosProfile(),))), '',
                bag.message_definition(name, READ_MSG)))
        writer.write(topics[topic], t, cdr(msg))
    writer.close()
    return writer


def rosbags_read(path):
    """(topic, time, decoded) of every message, read and decoded by rosbags."""
    store = get_typestore(Stores.ROS2_JAZZY)
    out = []
    with RosbagsReader(path) as reader:
        for c in reader.connections:
            store.register(get_types_from_msg(c.msgdef.data, c.msgtype))
        for c, t, data in reader.messages():
            out.append((c.topic, t, store.deserialize_cdr(data, c.msgtype)))
    return out


# -- message definitions --------------------------------------------------------------------

@pytest.mark.parametrize('name', CUSTOM)
def test_schema_text_is_the_msg_file_then_its_dependencies(name):
    text = bag.message_definition(f'bowden_servo_msgs/msg/{name}', READ_MSG)
    own = (TOP / f'src/bowden_servo_msgs/msg/{name}.msg').read_text()
    blocks = text.split(bag.DEFINITION_SEPARATOR + '\n')
    assert blocks[0] == own
    deps = [b.split('\n', 1) for b in blocks[1:]]
    assert [d[0] for d in deps][:1] == ['MSG: std_msgs/Header']
    assert 'MSG: builtin_interfaces/Time' in [d[0] for d in deps]
    for header, body in deps:
        pkg, typ = header[len('MSG: '):].split('/')
        assert body == (pathlib.Path(get_package_share_directory(pkg)) / 'msg'
                        / f'{typ}.msg').read_text()
    assert len({d[0] for d in deps}) == len(deps), 'each dependency once'


def test_dependencies_skip_primitives_constants_and_resolve_the_package():
    text = ('uint8 A = 1  # constant\nstring<=8 s\nint32[] a\nfloat64[3] b\n'
            'Other[<=2] o  # same package\nstd_msgs/Header h\nstring S="a#b"\n'
            'geometry_msgs/Point[] points\n')
    assert bag.msg_dependencies(text, 'pkg') == ['pkg/msg/Other', 'std_msgs/msg/Header',
                                                 'geometry_msgs/msg/Point']
    with pytest.raises(BagError, match='no message definition'):
        bag.message_definition('bowden_servo_msgs/msg/Missing', READ_MSG)


# -- QoS, selection ------------------------------------------------------------------------

def test_qos_round_trips_through_rosbag2_yaml_and_reads_older_integers():
    profiles = [bag.QosProfile(history='unknown', depth=0, reliability='best_effort',
                               durability='transient_local', deadline=bag.DURATION_INFINITE,
                               liveliness='automatic')]
    text = bag.qos_profiles_to_yaml(profiles)
    assert set(yaml.safe_load(text)[0]) == {
        'history', 'depth', 'reliability', 'durability', 'deadline', 'lifespan',
        'liveliness', 'liveliness_lease_duration', 'avoid_ros_namespace_conventions'}
    assert bag.qos_profiles_from_yaml(text) == profiles
    old = [{'history': 1, 'depth': 5, 'reliability': 2, 'durability': 1,
            'deadline': {'sec': 0, 'nsec': 0}, 'lifespan': {'sec': 0, 'nsec': 0},
            'liveliness': 1, 'liveliness_lease_duration': {'sec': 0, 'nsec': 0},
            'avoid_ros_namespace_conventions': False}]
    parsed = bag.qos_profiles_from_yaml(yaml.safe_dump(old))[0]
    assert (parsed.history, parsed.reliability, parsed.durability) == \
        ('keep_last', 'best_effort', 'transient_local')
    assert bag.qos_profiles_from_yaml('') == []


def test_recording_and_playback_qos_follow_rosbag2():
    reliable = bag.QosProfile()
    best_effort = bag.QosProfile(reliability='best_effort')
    latched = bag.QosProfile(durability='transient_local')
    assert bag.recording_qos([reliable, latched]) == ('reliable', 'volatile')
    assert bag.recording_qos([best_effort, reliable]) == ('best_effort', 'volatile')
    assert bag.recording_qos([latched]) == ('reliable', 'transient_local')
    assert bag.playback_qos([best_effort, best_effort]).reliability == 'best_effort'
    assert bag.playback_qos([latched]).durability == 'transient_local'
    assert bag.playback_qos([best_effort, latched]) == bag.QosProfile()
    assert bag.playback_qos([bag.QosProfile(reliability='unknown')]).reliability == 'reliable'
    assert bag.parse_qos_overrides(['/a:reliability=best_effort,depth=5']) == {
        '/a': {'reliability': 'best_effort', 'depth': 5}}
    for bad in ['/a', '/a:reliability', '/a:reliability=sometimes', '/a:depth=0']:
        with pytest.raises(ParameterError):
            bag.parse_qos_overrides([bad])


def test_topic_selection_by_name_and_regular_expression():
    resolve = {'joint_states': '/ns/joint_states'}.get
    s = bag.TopicSelection(['joint_states', '/diagnostics', '/ns/servo/.*'],
                           ['/ns/servo/heater_command'],
                           resolve=lambda n: resolve(n) or n)
    assert s.matches('/ns/joint_states') and s.matches('/diagnostics')
    assert s.matches('/ns/servo/state') and not s.matches('/ns/servo/heater_command')
    assert not s.matches('/joint_states') and not s.matches('/ns/servo')
    assert bag.TopicSelection([], ['/rosout']).matches('/anything')
    with pytest.raises(ParameterError, match='regular expression'):
        bag.TopicSelection(['/a/(b'])
    assert bag.parse_remaps(['/a:=/b', 'c:=d']) == {'/a': '/b', '/c': 'd'}
    with pytest.raises(ParameterError):
        bag.parse_remaps(['/a=/b'])


# -- writing and reading -------------------------------------------------------------------

@pytest.mark.parametrize('compression', ['none', 'zstd', 'lz4'])
def test_written_bags_read_back_in_log_time_order_by_every_reader(tmp_path, compression):
    samples = sample_messages(600)
    # Received slightly out of order, as a recorder taking several subscriptions sees them.
    samples[10], samples[11] = samples[11], samples[10]
    path = tmp_path / 'bag'
    write_bag(path, samples, bag.BagWriterConfig(chunk_size=4096, compression=compression))
    expected = sorted(samples, key=lambda s: s[1])

    with bag.BagReader(path) as reader:
        assert reader.complete and reader.message_count == 600
        got = list(reader.messages())
        names = {t.name: t.type for t in reader.topics}
    assert [(m.topic, m.log_time) for m in got] == [(s[0], s[1]) for s in expected]
    assert all(decode(m.data, names[m.topic]) == s[2] for m, s in zip(got, expected))

    by_rosbags = rosbags_read(path)
    assert [(t, ts) for t, ts, _ in by_rosbags] == [(s[0], s[1]) for s in expected]
    assert by_rosbags[1][2].potentiometer_counts == 1

    files = sorted(path.glob('*.mcap'))
    by_mcap_ros2 = [m for f in files for m in read_ros2_messages(str(f))]
    assert [(m.channel.topic, m.log_time_ns) for m in by_mcap_ros2] == \
        [(s[0], s[1]) for s in expected]
    with open(files[0], 'rb') as f:
        reader = make_reader(f)
        assert reader.get_header().profile == 'ros2'
        summary = reader.get_summary()
        assert summary.statistics.message_count == 600
        assert len(summary.chunk_indexes) > 5
        for schema in summary.schemas.values():
            assert schema.encoding == 'ros2msg'
            assert schema.data.decode() == bag.message_definition(schema.name, READ_MSG)
        for channel in summary.channels.values():
            assert channel.message_encoding == 'cdr'
            assert bag.qos_profiles_from_yaml(channel.metadata['offered_qos_profiles']) == \
                [bag.QosProfile()]


@pytest.mark.parametrize('compression', ['none', 'zstd'])
def test_the_records_check_out_crcs_message_indexes_and_statistics(tmp_path, compression):
    # What no reader above checks on its own: every chunk's CRC, that each message index
    # entry points at a message of its channel with its log time, the statistics, the
    # chunk indexes' offsets and sizes, and the summary CRC.
    import struct
    import zlib
    from mcap.records import Chunk, ChunkIndex, Footer, MessageIndex, Statistics
    from mcap.stream_reader import get_chunk_data_stream, StreamReader
    samples = sample_messages(900)
    path = tmp_path / 'bag'
    writer = bag.BagWriter(path, bag.BagWriterConfig(chunk_size=4096, compression=compression))
    topics = {}
    for k, (topic, t, msg) in enumerate(samples):
        if topic not in topics:
            topics[topic] = writer.add_topic(bag.TopicInfo(
                topic, type_name(msg), (bag.QosProfile(),), '',
                bag.message_definition(type_name(msg), READ_MSG)))
        writer.write(topics[topic], t, cdr(msg), t - 1000 * k)
        if k == 450:   # a topic that appears later, into the open chunk
            late = writer.add_topic(bag.TopicInfo('/late', 'sensor_msgs/msg/JointState'))
    writer.write(late, samples[-1][1], cdr(JointState()))
    writer.close()
    file = path / 'bag_0.mcap'
    raw = file.read_bytes()
    chunks, indexes, chunk_indexes, stats, footer = {}, [], [], None, None
    with open(file, 'rb') as f:
        for record in StreamReader(f, emit_chunks=True, validate_crcs=True).records:
            if isinstance(record, Chunk):
                stream, size = get_chunk_data_stream(record, validate_crc=True)
                chunks[len(chunks)] = (record, stream.read(size))
            elif isinstance(record, MessageIndex):
                indexes.append((len(chunks) - 1, record))
            elif isinstance(record, ChunkIndex):
                chunk_indexes.append(record)
            elif isinstance(record, Statistics):
                stats = record
            elif isinstance(record, Footer):
                footer = record
    entries = 0
    for k, index in indexes:
        chunk, data = chunks[k]
        for log_time, offset in index.records:
            opcode, _, channel, _, logged, published = struct.unpack_from('<BQHIQQ', data,
                                                                          offset)
            assert (opcode, channel, logged) == (5, index.channel_id, log_time)
            assert chunk.message_start_time <= log_time <= chunk.message_end_time
            entries += 1
    assert entries == stats.message_count == 901 and stats.chunk_count == len(chunks) > 20
    assert stats.channel_message_counts[late + 1] == 1, 'channel ids are topic index + 1'
    assert (stats.message_start_time, stats.message_end_time) == (T0, samples[-1][1])
    for index in chunk_indexes:
        assert raw[index.chunk_start_offset] == 6
        assert raw[index.chunk_start_offset + index.chunk_length] == 7, 'its message indexes'
    crc = zlib.crc32(raw[footer.summary_start:len(raw) - 8 - 4])
    assert crc == footer.summary_crc
    with bag.BagReader(path) as reader:
        got = list(reader.messages())
    assert [(m.log_time, m.publish_time) for m in got[:901]] == \
        [(t, t - 1000 * k) for k, (_, t, _) in enumerate(samples)] + [(samples[-1][1],) * 2]


def test_metadata_yaml_is_rosbag2_version_9(tmp_path):
    path = tmp_path / 'bag'
    write_bag(path, sample_messages(60), qos={'/joint_states': (
        bag.QosProfile(reliability='best_effort'),)})
    info = yaml.safe_load((path / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert info['version'] == 9 and info['storage_identifier'] == 'mcap'
    assert info['message_count'] == 60
    assert info['relative_file_paths'] == ['bag_0.mcap']
    assert info['starting_time']['nanoseconds_since_epoch'] == T0
    assert info['duration']['nanoseconds'] == 59 * 1_000_000
    topics = {t['topic_metadata']['name']: t for t in info['topics_with_message_count']}
    assert topics['/joint_states']['message_count'] == 10
    assert topics['/joint_states']['topic_metadata']['offered_qos_profiles'][0][
        'reliability'] == 'best_effort'
    with RosbagsReader(path) as reader:
        qos = {c.topic: c.ext.offered_qos_profiles for c in reader.connections}
    assert qos['/joint_states'][0].reliability == QosReliability.BEST_EFFORT
    assert qos['/servo/state'][0].durability == QosDurability.VOLATILE


def test_files_split_by_size_and_by_duration_read_as_one_bag(tmp_path):
    samples = sample_messages(3000)
    sized = write_bag(tmp_path / 'sized', samples,
                      bag.BagWriterConfig(chunk_size=4096, max_file_size=20000))
    timed = write_bag(tmp_path / 'timed', samples,
                      bag.BagWriterConfig(max_file_duration=1.0))
    assert len(sized.files) > 3
    assert len(timed.files) == 3, '3 s of messages, 1 s per file'
    for path in (tmp_path / 'sized', tmp_path / 'timed'):
        info = yaml.safe_load((path / 'metadata.yaml').read_text())
        assert info['rosbag2_bagfile_information']['relative_file_paths'] == \
            sorted((p.name for p in path.glob('*.mcap')),
                   key=lambda n: int(n.rsplit('_', 1)[1][:-5]))
        with bag.BagReader(path) as reader:
            assert [m.log_time for m in reader.messages()] == [s[1] for s in samples]
        assert len(rosbags_read(path)) == 3000


def test_a_chunk_is_committed_by_size_or_after_chunk_interval(tmp_path):
    now = [0.0]
    path = tmp_path / 'bag'
    writer = bag.BagWriter(path, bag.BagWriterConfig(chunk_interval=1.0), clock=lambda: now[0])
    samples = sample_messages(10)
    index = writer.add_topic(bag.TopicInfo('/joint_states', 'sensor_msgs/msg/JointState'))
    writer.write(index, T0, cdr(samples[0][2]))
    assert writer.flush_deadline() == 1.0
    now[0] = 0.9
    writer.poll()
    with bag.BagReader(path) as reader:
        assert reader.message_count == 0 and not reader.complete
    now[0] = 1.0
    writer.poll()
    assert writer.flush_deadline() is None
    with bag.BagReader(path) as reader:
        assert reader.message_count == 1
        assert [m.log_time for m in reader.messages()] == [T0]
    writer.close()


def test_an_unclosed_bag_reads_to_its_last_chunk_by_every_reader(tmp_path):
    # As a SIGKILL leaves it: the writer is never closed (the kill tests do it for real).
    path = tmp_path / 'bag'
    samples = sample_messages(500)
    writer = bag.BagWriter(path, bag.BagWriterConfig(chunk_size=4096))
    topics = {}
    for topic, t, msg in samples:
        if topic not in topics:
            topics[topic] = writer.add_topic(bag.TopicInfo(
                topic, type_name(msg), (bag.QosProfile(),), '',
                bag.message_definition(type_name(msg), READ_MSG)))
        writer.write(topics[topic], t, cdr(msg))
    writer.poll()  # refreshes metadata.yaml, as the recorder's loop does
    with bag.BagReader(path) as reader:
        assert not reader.complete
        committed = [m.log_time for m in reader.messages()]
    assert 400 < len(committed) < 500
    assert committed == [s[1] for s in samples[:len(committed)]]
    assert [t for _, t, _ in rosbags_read(path)] == committed
    assert [m.log_time_ns for m in read_ros2_messages(str(path / 'bag_0.mcap'))] == committed
    writer.close()


def test_a_torn_end_is_read_to_the_last_whole_chunk_and_repaired(tmp_path):
    path = tmp_path / 'bag'
    write_bag(path, sample_messages(500), bag.BagWriterConfig(chunk_size=4096,
                                                              compression='none'))
    file = path / 'bag_0.mcap'
    data = file.read_bytes()
    with open(file, 'rb') as f:
        chunks = sorted(c.chunk_start_offset for c in make_reader(f).get_summary().chunk_indexes)
    # Cut inside the last chunk but one, then leave junk as a torn pwrite would.
    file.write_bytes(data[:chunks[-2] + 100] + b'\x07junk')
    with bag.BagReader(file) as reader:
        assert not reader.complete
        times = [m.log_time for m in reader.messages()]
    assert times and times == sorted(times)
    assert bag.repair(file) > 0
    assert bag.repair(file) == 0
    store = get_typestore(Stores.ROS2_JAZZY)
    with RosbagsReader(file) as reader:
        for c in reader.connections:
            store.register(get_types_from_msg(c.msgdef.data, c.msgtype))
        assert [t for _, t, _ in reader.messages()] == times


def metadata_counts(path):
    """(total, {topic: count}, [per file]) that a bag's metadata.yaml claims."""
    info = yaml.safe_load((path / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    return (info['message_count'],
            {t['topic_metadata']['name']: t['message_count']
             for t in info['topics_with_message_count']},
            [f['message_count'] for f in info['files']])


def test_metadata_counts_only_what_is_committed_to_the_file(tmp_path):
    path = tmp_path / 'bag'
    writer = bag.BagWriter(path, bag.BagWriterConfig(chunk_interval=10.0))
    a = writer.add_topic(bag.TopicInfo('/a', 'sensor_msgs/msg/JointState'))
    for i in range(10):
        writer.write(a, T0 + i, cdr(JointState()))
    writer.flush()
    for i in range(5):   # in the open chunk: in memory only
        writer.write(a, T0 + 10 + i, cdr(JointState()))
    writer.add_topic(bag.TopicInfo('/b', 'sensor_msgs/msg/JointState'))  # rewrites metadata
    assert metadata_counts(path) == (10, {'/a': 10, '/b': 0}, [10])
    with bag.BagReader(path) as reader:
        assert reader.message_count == 10
    writer.split()
    assert metadata_counts(path) == (15, {'/a': 15, '/b': 0}, [15, 0])
    writer.close()
    with bag.BagReader(path) as reader:
        assert reader.message_count == 15


def tear(file):
    """Cut a finished file inside its last chunk but one, with junk after, as a crash may."""
    data = file.read_bytes()
    with open(file, 'rb') as f:
        chunks = sorted(c.chunk_start_offset for c in make_reader(f).get_summary().chunk_indexes)
    file.write_bytes(data[:chunks[-2] + 100] + b'\x07junk')


def test_reindex_rewrites_torn_files_indexed_with_a_true_metadata(tmp_path):
    path = tmp_path / 'bag'
    writer = bag.BagWriter(path, bag.BagWriterConfig(chunk_size=4096, compression='none'))
    topics = {}
    samples = sample_messages(600)
    for k, (topic, t, msg) in enumerate(samples):
        if k == 300:
            writer.split()
        if topic not in topics:
            topics[topic] = writer.add_topic(bag.TopicInfo(
                topic, type_name(msg), (bag.QosProfile(),), '',
                bag.message_definition(type_name(msg), READ_MSG)))
        writer.write(topics[topic], t, cdr(msg))
    writer.close()
    tear(path / 'bag_1.mcap')
    with bag.BagReader(path) as reader:
        kept = [(m.topic, m.log_time, m.data) for m in reader.messages()]
    assert 300 < len(kept) < 600
    done = bag.reindex(path)
    assert [(f.name, f.was_indexed) for f in done] == [('bag_0.mcap', True),
                                                        ('bag_1.mcap', False)]
    assert sum(f.message_count for f in done) == len(kept)
    assert sorted(p.name for p in path.iterdir()) == ['bag_0.mcap', 'bag_1.mcap',
                                                      'metadata.yaml']
    with bag.BagReader(path) as reader:
        assert reader.complete
        assert [(m.topic, m.log_time, m.data) for m in reader.messages()] == kept
        by_topic = {t.name: t.message_count for t in reader.topics}
    assert metadata_counts(path) == (len(kept), by_topic, [300, len(kept) - 300])
    for file in path.glob('*.mcap'):
        with open(file, 'rb') as f:
            assert make_reader(f).get_summary().chunk_indexes, 'indexed'
    assert [t for _, t, _ in rosbags_read(path)] == [t for _, t, _ in kept]


def test_reindex_refuses_what_is_not_a_bag_and_changes_nothing(tmp_path):
    path = tmp_path / 'bag'
    write_bag(path, sample_messages(50))
    (path / 'bag_1.mcap').write_bytes(b'not an mcap file at all')
    before = {p.name: p.read_bytes() for p in path.iterdir()}
    with pytest.raises(BagError, match='bag_1.mcap is not an MCAP file'):
        bag.reindex(path)
    assert {p.name: p.read_bytes() for p in path.iterdir()} == before
    with pytest.raises(BagError, match='no .mcap file'):
        bag.reindex(tmp_path)


def test_bags_of_other_writers_are_read(tmp_path):
    from mcap_ros2.writer import Writer as McapRos2Writer
    from rosbags.interfaces import Qos, QosHistory, QosLiveliness, QosTime
    from rosbags.rosbag2 import StoragePlugin, Writer as RosbagsWriter
    samples = sample_messages(60)
    store = get_typestore(Stores.ROS2_JAZZY)
    for name in CUSTOM:
        store.register(get_types_from_msg(READ_MSG(f'bowden_servo_msgs/msg/{name}'),
                                          f'bowden_servo_msgs/msg/{name}'))
    qos = Qos(QosHistory.KEEP_LAST, 1, QosReliability.BEST_EFFORT,
              QosDurability.TRANSIENT_LOCAL, QosTime(0, 0), QosTime(0, 0),
              QosLiveliness.AUTOMATIC, QosTime(0, 0), False)
    with RosbagsWriter(tmp_path / 'rosbags', version=9,
                       storage_plugin=StoragePlugin.MCAP) as writer:
        connections = {}
        for topic, t, msg in samples:
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, type_name(msg),
                                                           typestore=store,
                                                           offered_qos_profiles=[qos])
            writer.write(connections[topic], t, cdr(msg))
    with open(tmp_path / 'plain.mcap', 'wb') as f:
        writer = McapRos2Writer(f)
        schemas = {}
        for topic, t, msg in samples:
            name = type_name(msg)
            if name not in schemas:
                schemas[name] = writer.register_msgdef(
                    name, bag.message_definition(name, READ_MSG))
            writer.write_message(topic, schemas[name], _Fields(msg), log_time=t)
        writer.finish()
    for path in (tmp_path / 'rosbags', tmp_path / 'plain.mcap'):
        with bag.BagReader(path) as reader:
            assert reader.complete and reader.message_count == 60
            got = list(reader.messages())
            names = {t.name: t for t in reader.topics}
        assert [m.log_time for m in got] == [s[1] for s in samples]
        assert all(decode(m.data, names[m.topic].type) == s[2] for m, s in zip(got, samples))
    with bag.BagReader(tmp_path / 'rosbags') as reader:
        profile = reader.topics[0].offered_qos_profiles[0]
    assert (profile.reliability, profile.durability) == ('best_effort', 'transient_local')


def test_chunks_without_message_indexes_or_in_disorder_read_in_log_time_order(tmp_path):
    from mcap.writer import IndexType, Writer
    import random
    times = [T0 + i * 1000 for i in range(3000)]
    random.Random(1).shuffle(times)
    name = 'sensor_msgs/msg/JointState'
    for index_types in (IndexType.CHUNK, IndexType.ALL):
        path = tmp_path / f'{index_types.name}.mcap'
        with open(path, 'wb') as f:
            writer = Writer(f, chunk_size=8192, index_types=index_types)
            writer.start(profile='ros2')
            schema = writer.register_schema(name, 'ros2msg',
                                            bag.message_definition(name, READ_MSG).encode())
            channel = writer.register_channel('/j', 'cdr', schema)
            for t in times:
                writer.add_message(channel, t, cdr(JointState(position=[float(t - T0)])), t)
            writer.finish()
        with bag.BagReader(path) as reader:
            got = list(reader.messages())
        assert [m.log_time for m in got] == sorted(times)
        assert decode(got[5].data, name).position[0] == 5000.0


def test_reading_a_time_range_and_some_topics(tmp_path):
    samples = sample_messages(600)
    write_bag(tmp_path / 'bag', samples, bag.BagWriterConfig(chunk_size=4096))
    with bag.BagReader(tmp_path / 'bag') as reader:
        got = list(reader.messages(topics=['/servo/state'], start_ns=T0 + 100_000_000,
                                   stop_ns=T0 + 200_000_000))
    want = [s[1] for s in samples
            if s[0] == '/servo/state' and T0 + 1e8 <= s[1] < T0 + 2e8]
    assert [m.log_time for m in got] == want and len(want) > 10


# -- errors --------------------------------------------------------------------------------

def test_unwritable_paths_raise_a_bag_error_with_the_reason(tmp_path):
    (tmp_path / 'file').write_text('x')
    with pytest.raises(BagError, match=r'cannot create bag .*file/bag: Not a directory'):
        bag.BagWriter(tmp_path / 'file' / 'bag')
    (tmp_path / 'full').mkdir()
    (tmp_path / 'full' / 'x').write_text('x')
    with pytest.raises(BagError, match='exists and is not empty'):
        bag.BagWriter(tmp_path / 'full')
    with pytest.raises(BagError, match='no bag at'):
        bag.BagReader(tmp_path / 'nothing')


def test_a_full_disk_raises_a_bag_error_and_keeps_what_was_committed(tmp_path, monkeypatch):
    path = tmp_path / 'bag'
    writer = bag.BagWriter(path, bag.BagWriterConfig(chunk_size=4096))
    index = writer.add_topic(bag.TopicInfo('/joint_states', 'sensor_msgs/msg/JointState',
                                           definition=bag.message_definition(
                                               'sensor_msgs/msg/JointState', READ_MSG)))
    samples = [s for s in sample_messages(600) if s[0] == '/joint_states']
    for _, t, msg in samples[:50]:
        writer.write(index, t, cdr(msg))
    writer.flush()
    real_pwrite = os.pwrite

    def full(fd, data, offset):
        if len(data) <= 64:
            return real_pwrite(fd, data, offset)  # the end record fits in the freed space
        real_pwrite(fd, bytes(data[:len(data) // 2]), offset)  # a partial write, then ENOSPC
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, 'pwrite', full)
    with pytest.raises(BagError, match=r'cannot write .*bag_0.mcap: No space left on device'):
        for _, t, msg in samples[50:]:
            writer.write(index, t, cdr(msg))
    with pytest.raises(BagError, match='No space left'):
        writer.write(index, T0, cdr(samples[0][2]))
    monkeypatch.setattr(os, 'pwrite', real_pwrite)
    with pytest.raises(BagError):
        writer.close()
    with bag.BagReader(path) as reader:
        assert [m.log_time for m in reader.messages()] == [s[1] for s in samples[:50]]
    assert len(rosbags_read(path)) == 50


def test_a_file_size_limit_raises_a_bag_error(tmp_path):
    # A real EFBIG from the kernel, in a child process with RLIMIT_FSIZE (Python ignores
    # SIGXFSZ, so the write fails instead of killing the process).
    code = (
        'import resource, sys\n'
        'from bowden_servo_ros.core.bags import bag\n'
        'from bowden_servo_ros.core.errors import BagError\n'
        'resource.setrlimit(resource.RLIMIT_FSIZE, (20000, 20000))\n'
        f'w = bag.BagWriter({str(tmp_path / "bag")!r}, bag.BagWriterConfig(chunk_size=4096,'
        ' compression="none"))\n'
        'i = w.add_topic(bag.TopicInfo("/a", "std_msgs/msg/String"))\n'
        'try:\n'
        '    for n in range(10000):\n'
        '        w.write(i, n, bytes(100))\n'
        'except BagError as e:\n'
        '    print(e)\n')
    result = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                            timeout=60)
    assert 'bag_0.mcap: File too large' in result.stdout, result.stderr
    with bag.BagReader(tmp_path / 'bag') as reader:
        assert reader.message_count > 50


def test_writer_config_is_validated():
    for kwargs, name in [({'compression': 'gzip'}, 'compression'),
                         ({'chunk_size': 10}, 'chunk_size'),
                         ({'chunk_interval': 0.0}, 'chunk_interval'),
                         ({'max_file_size': 100}, 'max_file_size'),
                         ({'max_file_duration': -1.0}, 'max_file_duration')]:
        with pytest.raises(ParameterError, match=name):
            bag.BagWriterConfig(**kwargs)


# -- playback timing -----------------------------------------------------------------------

def test_playback_timeline_rate_pause_and_restart():
    line = bag.PlaybackTimeline(T0, 2.0, now=100.0)
    assert line.due(T0) == 100.0
    assert line.due(T0 + 1_000_000_000) == 100.5
    assert line.bag_time(100.25) == T0 + 500_000_000
    line.pause(100.25)
    assert line.due(T0 + 1_000_000_000) == float('inf')
    assert line.bag_time(130.0) == T0 + 500_000_000, 'the clock stands still while paused'
    line.resume(101.25)
    assert line.due(T0 + 1_000_000_000) == 101.5
    line.set_rate(1.0, 101.5)
    assert line.bag_time(101.5) == T0 + 1_000_000_000, 'a rate change does not jump'
    assert line.due(T0 + 2_000_000_000) == 102.5
    line = bag.PlaybackTimeline(T0, 1.0, now=10.0)
    assert line.bag_time(9.0) == T0, 'before the start (a delay) the clock shows the start'
    line.restart(T0, 200.0)
    assert line.due(T0) == 200.0 and line.bag_time(200.0) == T0
    with pytest.raises(ParameterError):
        line.set_rate(0.0, 0.0)
