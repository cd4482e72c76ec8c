"""The bag recorder and player as processes: round trip, other readers, kills, disk errors."""

import random
import signal
import statistics
import subprocess
import time

from mcap.reader import make_reader
from mcap_ros2.reader import read_ros2_messages
import pytest
from rcl_interfaces.msg import Parameter as ParameterMsg, ParameterValue
from rcl_interfaces.srv import SetParameters
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, qos_profile_sensor_data, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState

from bowden_servo_msgs.msg import ServoState
from bowden_servo_ros.core.bags import bag
from bowden_servo_ros.ros.endpoints import JOINT_STATES_QOS
from bowden_servo_ros.tools import analyse_bag
from conftest import executable, Process, RosHarness, TOP, trigger
from helpers.ros_params import set_parameters
from test_bag_core import (_Fields, cdr, decode, joint_set_diagnostics, joint_set_messages,
                           JOINT_SET_TOPICS, metadata_counts, READ_MSG, rosbags_read,
                           sample_messages, T0, type_name, write_bag)

RECORDER_PARAMS = TOP / 'config/bag_recorder.yaml'
PLAYER_PARAMS = TOP / 'config/bag_player.yaml'
# Time for the publisher's side of a new match to complete after the subscriber sees it, s.
MATCH_TIME = 1.0
STACK = ['/rt/joint_command', '/rt/joint_states', '/rt/servo/heater_command', '/rt/servo/state',
         '/rt/controller/state', '/rt/simulator/truth', '/diagnostics']


def recorder(start, output, *args, ns='/rt', prefix=()):
    return start([*prefix, executable('bag_recorder'), '--ros-args', '--params-file',
                  RECORDER_PARAMS, '-r', f'__ns:={ns}', '-p', f'output:={output}', *args])


def player(start, path, *args):
    return start([executable('bag_player'), '--ros-args', '--params-file', PLAYER_PARAMS,
                  '-p', f'bag:={path}', *args])


def wait_recording(proc, topics, timeout=30):
    for topic in topics:
        assert proc.wait_for_line(lambda line: f'recording {topic} (' in line, timeout), \
            proc.output()


def read_all(path):
    with bag.BagReader(path) as reader:
        types = {t.name: t.type for t in reader.topics}
        return reader, [(m.topic, m.log_time, decode(m.data, types[m.topic]))
                        for m in reader.messages()]


def publish_samples(ros, samples, period, qos=None):
    """Publish ``samples`` (topic, _, msg) ``period`` s apart once all are subscribed.

    ``qos``: {topic: profile}, where not the default (joint_states sensor data, others 10).
    """
    node = ros.node('bag_test_publisher')
    pubs = {}
    for topic, _, msg in samples:
        if topic not in pubs:
            qos_ = (qos or {}).get(topic) or (
                qos_profile_sensor_data if topic.endswith('joint_states') else 10)
            pubs[topic] = node.create_publisher(type(msg), topic, qos_)
    assert ros.spin_until(lambda: all(p.get_subscription_count() for p in pubs.values()), 30)
    time.sleep(MATCH_TIME)
    start = time.monotonic()
    for i, (topic, _, msg) in enumerate(samples):
        delay = start + i * period - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        pubs[topic].publish(msg)
    time.sleep(0.3)


@pytest.fixture(scope='module')
def stack_bag(tmp_path_factory):
    """A bag the recorder made of the stack's topics (the default set, in namespace /rt)."""
    path = tmp_path_factory.mktemp('stack') / 'a'
    samples = []
    for i, (t, s, m) in enumerate(sample_messages(280, prefix='/rt')):
        if t.endswith('/diagnostics'):
            t = '/diagnostics'
        elif t.endswith('/joint_states') and i % 12 == 6:
            t = '/rt/joint_command'
        samples.append((t, s, m))
    context = rclpy.Context()
    rclpy.init(context=context)
    ros = RosHarness(context, SingleThreadedExecutor(context=context))
    started = []
    try:
        proc = recorder(lambda argv: started.append(Process(argv)) or started[-1], path)
        publish_samples(ros, samples, 0.007)
        assert proc.stop() == 0, proc.output()
    finally:
        for p in started:
            p.stop()
        for node in ros.nodes:
            node.destroy_node()
        rclpy.shutdown(context=context)
    return path, samples, proc.output()


def test_the_recorder_records_the_stack_topics_in_its_namespace(stack_bag):
    path, samples, output = stack_bag
    reader, got = read_all(path)
    assert reader.complete
    assert sorted(t.name for t in reader.topics) == sorted(STACK)
    assert [(t, m) for t, _, m in got] == [(t, m) for t, _, m in samples]
    qos = {t.name: t.offered_qos_profiles for t in reader.topics}
    assert qos['/rt/joint_states'][0].reliability == 'best_effort'
    assert qos['/rt/servo/state'][0].reliability == 'reliable'
    hashes = {t.name: t.type_hash for t in reader.topics}
    assert hashes['/rt/servo/state'].startswith('RIHS01_')


def test_recorded_bags_decode_in_rosbags_and_mcap_ros2_with_the_msg_files(stack_bag):
    path, samples, _ = stack_bag
    by_rosbags = rosbags_read(path)
    assert [t for t, _, _ in by_rosbags] == [t for t, _, _ in samples]
    servo = [m for t, _, m in by_rosbags if t == '/rt/servo/state']
    want = [m for t, _, m in samples if t == '/rt/servo/state']
    assert [m.potentiometer_counts for m in servo] == [m.potentiometer_counts for m in want]
    assert servo[0].fault_flags == ServoState.FAULT_DUTY_CAPPED
    file = next(path.glob('*.mcap'))
    by_mcap_ros2 = list(read_ros2_messages(str(file)))
    assert [m.channel.topic for m in by_mcap_ros2] == [t for t, _, _ in samples]
    truth = [m.ros_msg for m in by_mcap_ros2 if m.channel.topic == '/rt/simulator/truth']
    assert truth[0].branch == 1 and truth[0].wire_temperature == 26.0
    with open(file, 'rb') as f:
        schemas = make_reader(f).get_summary().schemas.values()
    for schema in schemas:
        pkg, _, name = schema.name.split('/')
        own = (TOP / f'src/bowden_servo_msgs/msg/{name}.msg').read_text() \
            if pkg == 'bowden_servo_msgs' else READ_MSG(schema.name)
        assert schema.data.decode().split(bag.DEFINITION_SEPARATOR)[0] == own
        assert schema.data.decode() == bag.message_definition(schema.name, READ_MSG)


def shift_errors(times_a, times_b):
    """|shift - median shift| (ms) of each message between two recordings of one stream, ns."""
    shifts = [b - a for a, b in zip(times_a, times_b)]
    shift = statistics.median(shifts)
    return [abs(s - shift) / 1e6 for s in shifts]


def clock_offset():
    """System (receive times) minus monotonic (the player's timeline) clock, s."""
    return time.clock_gettime(time.CLOCK_REALTIME) - time.clock_gettime(time.CLOCK_MONOTONIC)


def late_side(first, second_path):
    """Where a replay's timing error arose: the player's sends, or the delivery after them."""
    def q(values, p):
        return values[int(p * (len(values) - 1))]
    with bag.BagReader(second_path) as reader:
        sent = [(m.publish_time, m.log_time) for m in reader.messages()]
    send = sorted(shift_errors([a[1] for a in first], [p for p, _ in sent]))
    delivery = sorted((log - p) / 1e6 for p, log in sent)
    return (f'player send error p50 {q(send, 0.5):.3f} p95 {q(send, 0.95):.3f} max '
            f'{send[-1]:.3f} ms, delivery p50 {q(delivery, 0.5):.3f} p95 '
            f'{q(delivery, 0.95):.3f} max {delivery[-1]:.3f} ms')


def test_record_play_record_gives_the_same_messages_at_the_same_times(stack_bag, process,
                                                                      ros, tmp_path):
    path, samples, _ = stack_bag
    offset_before = clock_offset()
    # On a busy machine an ordinary process woke up to 195 ms late from its sleeps (the
    # player's messages went out that late: p95 152 ms once, 170 ms in an earlier session);
    # under SCHED_FIFO the player's sends and the recorder's receive times keep to the ms.
    second = recorder(process, tmp_path / 'b', '-p', 'realtime_priority:=20')
    play = player(process, path, '-p', 'start_paused:=true', '-p', 'realtime_priority:=20')
    assert play.wait_for_line(lambda line: 'playing ' in line and 'topic(s)' in line, 30), \
        play.output()
    wait_recording(second, STACK)
    node = ros.node('round_trip')
    time.sleep(1.0)  # the player's publishers match the recorder's new subscriptions
    assert trigger(ros, node, '/bag_player/resume').success
    assert play.popen.wait(30) == 0, play.output()
    time.sleep(0.3)
    assert second.stop() == 0, second.output()

    _, first = read_all(path)
    reader, again = read_all(tmp_path / 'b')
    assert [(t, m) for t, _, m in again] == [(t, m) for t, _, m in first]
    # The second recording is the first shifted in time: compare each message's shift with
    # the median shift, ms.
    errors = sorted(shift_errors([a[1] for a in first], [b[1] for b in again]))
    p95 = errors[int(0.95 * (len(errors) - 1))]
    # On a shared 2-core machine a busy moment now and then delays the player's (or the
    # recorder's) wake-up by a few ms, and the messages due meanwhile with it: bound the bulk
    # tightly and those outliers loosely (bench_bags.py measures the distribution). A failure
    # says which side was late: the player's sends (the publish times the recorder keeps) or
    # the delivery to the recorder (receive - send), and whether the system clock that the
    # receive times are taken on moved against the monotonic one the player runs on.
    assert errors[len(errors) // 2] < 1.0 and p95 < 3.0 and errors[-1] < 30.0, \
        f'timing error median {errors[len(errors) // 2]:.3f} ms, p95 {p95:.3f} ms, max ' \
        f'{errors[-1]:.3f} ms; {late_side(first, tmp_path / "b")}; system clock moved ' \
        f'{(clock_offset() - offset_before) * 1e3:+.3f} ms against the monotonic one\n' \
        f'{play.output()}'
    qos = {t.name: t.offered_qos_profiles[0] for t in reader.topics}
    assert qos['/rt/joint_states'].reliability == 'best_effort', 'the player kept the QoS'
    assert qos['/rt/servo/state'].reliability == 'reliable'


def start_simulator(process, ns):
    return process([executable('simulator'), '--ros-args', '--params-file',
                    TOP / 'config/simulator.yaml', '-r', f'__ns:={ns}'])


SIM_TOPICS = ['/k/joint_states', '/k/servo/state', '/k/simulator/truth', '/diagnostics']


def check_contiguous(messages, topic, period_ns=5_000_000):
    times = [t for name, t, _ in messages if name == topic]
    gaps = [b - a for a, b in zip(times, times[1:])]
    assert len(times) > 100 and max(gaps) < 10 * period_ns, f'{topic}: gap {max(gaps)} ns'
    return times


def test_sigterm_finishes_an_indexed_bag(process, tmp_path):
    start_simulator(process, '/k')
    rec = recorder(process, tmp_path / 'bag', ns='/k')
    wait_recording(rec, SIM_TOPICS)
    time.sleep(2.0)
    stopped = time.time_ns()
    assert rec.stop(signal.SIGTERM) == 0, rec.output()
    reader, got = read_all(tmp_path / 'bag')
    assert reader.complete
    times = check_contiguous(got, '/k/joint_states')
    assert times[-1] > stopped - 200_000_000
    by_rosbags = rosbags_read(tmp_path / 'bag')
    assert [(t, s) for t, s, _ in by_rosbags] == [(t, s) for t, s, _ in got]
    assert by_rosbags[-1][2] is not None


def test_sigkill_loses_at_most_the_last_second(process, tmp_path):
    start_simulator(process, '/k')
    rec = recorder(process, tmp_path / 'bag', ns='/k')
    wait_recording(rec, SIM_TOPICS)
    time.sleep(2.5)
    killed = time.time_ns()
    assert rec.stop(signal.SIGKILL) == -signal.SIGKILL
    reader, got = read_all(tmp_path / 'bag')
    assert not reader.complete
    times = check_contiguous(got, '/k/joint_states')
    assert times[-1] > killed - 1_200_000_000, f'lost {(killed - times[-1]) / 1e9:.2f} s'
    by_rosbags = rosbags_read(tmp_path / 'bag')
    assert [(t, s) for t, s, _ in by_rosbags] == [(t, s) for t, s, _ in got]
    truth = [m for t, _, m in by_rosbags if t == '/k/simulator/truth']
    assert truth and all(20.0 < m.wire_temperature < 30.0 for m in truth)
    file = next((tmp_path / 'bag').glob('*.mcap'))
    assert len(list(read_ros2_messages(str(file)))) == len(got)


def test_after_sigkill_metadata_never_claims_more_than_the_file_holds(process, tmp_path):
    """Killed at seeded random moments with chunk_interval 0.7 s (1039 claimed, 739 held, once);
    then bag_reindex makes the last of them indexed, read by rosbags and mcap alike."""
    start_simulator(process, '/k')
    moments = random.Random(20261216)
    claims = []
    for run in range(4):
        path = tmp_path / f'bag{run}'
        rec = recorder(process, path, '-p', 'chunk_interval:=0.7', ns='/k')
        wait_recording(rec, SIM_TOPICS)
        time.sleep(moments.uniform(1.0, 3.5))
        assert rec.stop(signal.SIGKILL) == -signal.SIGKILL
        claimed, by_topic, per_file = metadata_counts(path)
        with bag.BagReader(path) as reader:
            held = {t.name: t.message_count for t in reader.topics}
            assert not reader.complete
        assert claimed <= sum(held.values()) and per_file[0] == claimed, (run, claimed, held)
        assert all(n <= held.get(t, 0) for t, n in by_topic.items()), (run, by_topic, held)
        claims.append((claimed, sum(held.values())))
    assert sum(c > 0 for c, _ in claims) >= 2, f'too few commits before the kills: {claims}'
    reindex = subprocess.run([executable('bag_reindex'), path], capture_output=True, text=True,
                             timeout=120)
    assert reindex.returncode == 0, reindex.stderr
    assert 'had no index (a crash): rewritten' in reindex.stdout, reindex.stdout
    with bag.BagReader(path) as reader:
        assert reader.complete
        got = [(m.topic, m.log_time) for m in reader.messages()]
    assert len(got) == sum(held.values())
    assert metadata_counts(path)[:2] == (len(got), held)
    assert [(t, s) for t, s, _ in rosbags_read(path)] == got
    file = next(path.glob('*.mcap'))
    with open(file, 'rb') as f:
        indexed = make_reader(f)
        assert indexed.get_summary().statistics.message_count == len(got)
        assert [(c.topic, m.log_time) for _, c, m in indexed.iter_messages(log_time_order=True)] \
            == got


def test_bag_reindex_says_why_it_cannot_repair_a_bag(tmp_path):
    (tmp_path / 'bad').mkdir()
    (tmp_path / 'bad' / 'bad_0.mcap').write_bytes(b'torn beyond repair')
    result = subprocess.run([executable('bag_reindex'), tmp_path / 'bad', tmp_path / 'none'],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 1
    assert result.stderr.splitlines() == [
        f'bag_reindex: {tmp_path}/bad/bad_0.mcap is not an MCAP file',
        f'bag_reindex: no bag at {tmp_path}/none: not a directory or an .mcap file'], \
        result.stderr


def test_on_sim_time_messages_are_stamped_with_the_clock(process, tmp_path):
    process([executable('simulator'), '--ros-args', '--params-file',
             TOP / 'config/simulator.yaml', '-r', '__ns:=/k', '-p', 'time_scale:=5.0'])
    rec = recorder(process, tmp_path / 'bag', '-p', "topics:=['joint_states']",
                   '-p', 'use_sim_time:=true', ns='/k')
    wait_recording(rec, ['/k/joint_states'])
    time.sleep(2.0)
    assert rec.stop() == 0, rec.output()
    _, got = read_all(tmp_path / 'bag')
    assert len(got) > 100
    for _, log_time, msg in got:
        stamp = msg.header.stamp.sec * 10 ** 9 + msg.header.stamp.nanosec
        assert abs(log_time - stamp) <= 20_000_000, 'within a few /clock periods of sim time'
    span = (got[-1][1] - got[0][1]) / 1e9
    assert abs(span - 0.005 * (len(got) - 1)) < 0.05 * span, 'at 200 Hz of sim time'


def test_a_full_disk_stops_the_recorder_only(process, ros, tmp_path):
    start_simulator(process, '/k')
    # A file size limit makes the kernel refuse writes past 60 kB, as a full disk would.
    rec = recorder(process, tmp_path / 'bag', '-p', 'chunk_interval:=0.2', ns='/k',
                   prefix=('prlimit', '--fsize=60000'))
    assert rec.popen.wait(60) == 1, rec.output()
    assert 'File too large; bag_recorder stopped' in rec.output()
    node = ros.node('still_running')
    seen = []
    node.create_subscription(JointState, '/k/joint_states', seen.append,
                             qos_profile_sensor_data)
    assert ros.spin_until(lambda: len(seen) > 20, 20), 'the simulator carries on'
    reader, got = read_all(tmp_path / 'bag')
    assert len(got) > 100
    assert len(rosbags_read(tmp_path / 'bag')) == len(got)


def test_an_unwritable_output_is_refused_with_the_reason(process):
    rec = recorder(process, '/proc/no_bag_here')
    assert rec.popen.wait(30) == 1
    assert 'cannot create bag /proc/no_bag_here' in rec.output(), rec.output()
    rec = recorder(process, '/tmp/x', '-p', 'compression:=gzip')
    assert rec.popen.wait(30) == 1
    assert "parameter compression='gzip' refused: must be one of" in rec.output(), rec.output()


def test_the_player_refuses_a_rate_or_delay_it_cannot_keep_on_the_clock(process, tmp_path):
    for name, value in (('rate', '2.0'), ('delay', '1.0'), ('clock', '100.0')):
        play = player(process, tmp_path / 'any_bag', '-p', 'follow_clock:=true', '-p',
                      f'{name}:={value}')
        assert play.popen.wait(30) == 1
        assert f'parameter {name}={value} refused' in play.output(), play.output()
        assert 'with follow_clock' in play.output(), play.output()


def test_pause_resume_and_split_services(process, ros, tmp_path):
    start_simulator(process, '/k')
    rec = recorder(process, tmp_path / 'bag', '-p', "topics:=['joint_states']", ns='/k')
    wait_recording(rec, ['/k/joint_states'])
    node = ros.node('bag_client')
    time.sleep(0.5)
    assert trigger(ros, node, '/k/bag_recorder/split').message == 'now writing bag_1.mcap'
    time.sleep(0.5)
    assert trigger(ros, node, '/k/bag_recorder/pause').success
    time.sleep(1.0)
    assert trigger(ros, node, '/k/bag_recorder/resume').success
    time.sleep(0.5)
    assert rec.stop() == 0, rec.output()
    reader, got = read_all(tmp_path / 'bag')
    files = sorted(p.name for p in (tmp_path / 'bag').glob('*.mcap'))
    assert files == ['bag_0.mcap', 'bag_1.mcap']
    assert {t.name for t in reader.topics} == {'/k/joint_states'}
    times = [t for _, t, _ in got]
    assert max(b - a for a, b in zip(times, times[1:])) > 800_000_000, 'the pause'
    assert len(rosbags_read(tmp_path / 'bag')) == len(got)


def test_no_request_on_a_service_ends_the_bag_nodes(process, ros, tmp_path):
    start_simulator(process, '/k')
    rec = recorder(process, tmp_path / 'bag', '-p', "topics:=['joint_states']", ns='/k')
    wait_recording(rec, ['/k/joint_states'])
    simple_bag(tmp_path / 'loop', ['/p/x'], n=20)
    play = player(process, tmp_path / 'loop', '-p', 'loop:=true', '-r', '__ns:=/p')
    assert play.wait_for_line(lambda line: 'playing ' in line and 'topic(s)' in line, 30)
    node = ros.node('service_client')
    for service in ('pause', 'pause', 'resume', 'resume', 'split', 'split', 'split'):
        assert trigger(ros, node, f'/k/bag_recorder/{service}').success, service
    for service in ('pause', 'pause', 'resume', 'resume'):
        assert trigger(ros, node, f'/p/bag_player/{service}').success, service
    bad = [{'chunk_size': 'big'}, {'output': '/elsewhere'}, {'nope': 1.0},
           {'use_sim_time': 'yes'}, {'queue_depth': -5}, {'topics': [1, 2]}]
    for values in bad:
        result = set_parameters(ros, node, '/k/bag_recorder', **values)[0]
        assert not result.successful, values
    bad = [{'rate': 0.0}, {'rate': 'fast'}, {'rate': 20}, {'loop': 1}, {'bag': '/other'},
           {'start_offset': -1.0}, {'remap': ['x:=y']}]
    for values in bad:
        result = set_parameters(ros, node, '/p/bag_player', **values)[0]
        assert not result.successful, values
    # A value of no known type: rclpy's own parameter service raised out of the spin.
    for name in ('/k/bag_recorder', '/p/bag_player'):
        client = node.create_client(SetParameters, f'{name}/set_parameters')
        assert ros.spin_until(client.service_is_ready, 20)
        future = client.call_async(SetParameters.Request(parameters=[ParameterMsg(
            name='rate', value=ParameterValue(type=99))]))
        assert ros.spin_until(future.done, 10), name
        assert not future.result().results[0].successful
    assert set_parameters(ros, node, '/p/bag_player', rate=2)[0].successful
    assert play.wait_for_line(lambda line: 'played 20 messages' in line, 30), play.output()
    assert rec.popen.poll() is None and play.popen.poll() is None
    assert play.stop() == 0, play.output()
    assert rec.stop() == 0, rec.output()
    reader, got = read_all(tmp_path / 'bag')
    assert reader.complete and len(list((tmp_path / 'bag').glob('*.mcap'))) == 4
    assert got, 'recording went on after the requests'


# -- the player -----------------------------------------------------------------------------

def simple_bag(path, topics, n=10, period_ns=50_000_000, qos=None):
    """``n`` JointState messages on each of ``topics``, ``period_ns`` apart."""
    samples = []
    for i in range(n):
        for k, topic in enumerate(topics):
            samples.append((topic, T0 + i * period_ns + k, JointState(
                name=[topic], position=[float(i)])))
    write_bag(path, samples, qos=qos)
    return samples


class Listener:
    """Receive times (monotonic s) and messages of some topics, in the test's process."""

    def __init__(self, node, topics, msg_type=JointState, qos=10):
        self.got = {t: [] for t in topics}
        self.subs = [node.create_subscription(
            msg_type, t, lambda m, t=t: self.got[t].append((time.monotonic(), m)), qos)
            for t in topics]

    def connected(self):
        return all(s.get_publisher_count() for s in self.subs)


def test_the_player_offers_the_recorded_qos_unless_overridden(process, ros, tmp_path):
    qos = {'/q/best': (bag.QosProfile(reliability='best_effort'),),
           '/q/latched': (bag.QosProfile(durability='transient_local'),),
           '/q/plain': (bag.QosProfile(),)}
    simple_bag(tmp_path / 'bag', list(qos), qos=qos)
    play = player(process, tmp_path / 'bag', '-p', 'start_paused:=true', '-p',
                  "qos_overrides:=['/q/plain:reliability=best_effort,durability="
                  "transient_local']")
    node = ros.node('qos_check')

    def offered():
        out = {}
        for topic in qos:
            infos = [i for i in node.get_publishers_info_by_topic(topic)
                     if i.node_name == 'bag_player']
            if infos:
                out[topic] = (infos[0].qos_profile.reliability,
                              infos[0].qos_profile.durability)
        return out

    assert ros.spin_until(lambda: len(offered()) == 3, 30), play.output()
    assert offered() == {
        '/q/best': (ReliabilityPolicy.BEST_EFFORT, DurabilityPolicy.VOLATILE),
        '/q/latched': (ReliabilityPolicy.RELIABLE, DurabilityPolicy.TRANSIENT_LOCAL),
        '/q/plain': (ReliabilityPolicy.BEST_EFFORT, DurabilityPolicy.TRANSIENT_LOCAL)}
    assert play.stop() == 0


def test_the_player_selects_excludes_and_remaps_topics(process, ros, tmp_path):
    simple_bag(tmp_path / 'bag', ['/f/a', '/f/b', '/f/c', '/f/d'])
    play = player(process, tmp_path / 'bag', '-p', 'start_paused:=true',
                  '-p', "topics:=['/f/(a|b|c)']", '-p', "exclude_topics:=['/f/b']",
                  '-p', "remap:=['/f/a:=/f/renamed']")
    node = ros.node('select_check')
    listener = Listener(node, ['/f/renamed', '/f/c', '/f/a', '/f/b', '/f/d'])
    assert ros.spin_until(lambda: all(listener.subs[i].get_publisher_count()
                                      for i in (0, 1)), 30), play.output()
    time.sleep(MATCH_TIME)
    assert trigger(ros, node, '/bag_player/resume').success
    assert ros.spin_until(lambda: play.popen.poll() is not None, 20)
    ros.spin_until(lambda: False, 0.3)
    assert play.popen.returncode == 0, play.output()
    counts = [len(listener.got[t]) for t in ('/f/renamed', '/f/c', '/f/a', '/f/b', '/f/d')]
    # (A message sent before the player's side of a match completes may miss: >= 8 of 10.)
    assert counts[0] >= 8 and counts[1] >= 8 and counts[2:] == [0, 0, 0], counts
    assert all(m.name == ['/f/a'] for _, m in listener.got['/f/renamed'])


def test_relative_names_of_the_player_are_in_its_namespace(process, ros, tmp_path):
    # As replay.launch.xml does: topics [joint_command] in the servo's namespace.
    simple_bag(tmp_path / 'bag', ['/f/a', '/f/c', '/c'])
    play = player(process, tmp_path / 'bag', '-r', '__ns:=/f', '-p', 'start_paused:=true',
                  '-p', "topics:=['c', 'a']", '-p', "remap:=['a:=renamed']")
    assert play.wait_for_line(lambda line: 'topic(s)' in line, 30), play.output()
    out = play.output()
    assert 'playing /f/a as /f/renamed' in out and 'playing /f/c (' in out
    assert 'playing /c (' not in out and '2 topic(s)' in out
    assert play.stop() == 0


def test_a_player_with_nothing_in_its_namespace_names_the_bags_namespaces(process, tmp_path):
    simple_bag(tmp_path / 'two', ['/right/joint_command', '/right/joint_states',
                                  '/up/joint_command', '/diagnostics'])
    play = player(process, tmp_path / 'two', '-r', '__ns:=/left', '-p',
                  'topics:=[joint_command]')
    assert play.popen.wait(30) == 0, play.output()
    assert ('no topic of {} selected in namespace /left; the bag holds joint_command in '
            'namespace(s) /right, /up'.format(tmp_path / 'two')) in play.output(), play.output()


def test_the_bag_nodes_log_under_their_namespace(process, tmp_path):
    simple_bag(tmp_path / 'one', ['/left/x'])
    play = player(process, tmp_path / 'one', '-r', '__ns:=/left')
    assert play.popen.wait(30) == 0, play.output()
    assert '[left.bag_player.bag]: played 10 messages' in play.output(), play.output()
    rec = recorder(process, tmp_path / 'rec', ns='/left')
    assert rec.wait_for_line(lambda line: 'recording to' in line, 30), rec.output()
    assert rec.stop() == 0
    assert '[left.bag_recorder.bag]: wrote 0 messages' in rec.output(), rec.output()


def test_the_player_keeps_the_timing_at_a_rate_and_pauses(process, ros, tmp_path):
    simple_bag(tmp_path / 'bag', ['/r/a'], n=21, period_ns=50_000_000)
    play = player(process, tmp_path / 'bag', '-p', 'start_paused:=true', '-p', 'rate:=2.0')
    node = ros.node('rate_check')
    listener = Listener(node, ['/r/a'])
    assert ros.spin_until(listener.connected, 30), play.output()
    time.sleep(MATCH_TIME)
    ros.spin_until(lambda: False, 0.5)
    assert listener.got['/r/a'] == [], 'paused'
    assert trigger(ros, node, '/bag_player/resume').success
    got = listener.got['/r/a']
    assert ros.spin_until(lambda: got and got[-1][1].position[0] == 20.0, 10), play.output()
    # Discovery on this shared machine can still drop the first message or two of a fresh
    # match (as in the selection test); what arrives must be the bag's tail, on time.
    positions = [m.position[0] for _, m in got]
    assert len(got) >= 18 and positions == [float(i) for i in range(21 - len(got), 21)]
    times = [t for t, _ in got]
    intervals = [b - a for a, b in zip(times, times[1:])]
    assert abs(statistics.median(intervals) - 0.025) < 0.003
    assert abs((times[-1] - times[0]) - 0.025 * (len(got) - 1)) < 0.03
    assert play.popen.wait(10) == 0


def test_the_player_loops_and_its_clock_jumps_back(process, ros, tmp_path):
    simple_bag(tmp_path / 'bag', ['/l/a'], n=10, period_ns=50_000_000)
    node = ros.node('loop_check')
    listener = Listener(node, ['/l/a'])
    clocks = Listener(node, ['/clock'], Clock)
    play = player(process, tmp_path / 'bag', '-p', 'loop:=true', '-p', 'clock:=100.0',
                  '-p', 'start_paused:=true')
    assert ros.spin_until(lambda: listener.connected() and clocks.connected(), 30), \
        play.output()
    time.sleep(MATCH_TIME)
    assert trigger(ros, node, '/bag_player/resume').success
    assert ros.spin_until(lambda: len(listener.got['/l/a']) >= 30, 30), play.output()
    assert play.stop() == 0, play.output()
    stamps = [c.clock.sec * 10 ** 9 + c.clock.nanosec for _, c in clocks.got['/clock']]
    backs = [a - b for a, b in zip(stamps, stamps[1:]) if b < a]
    assert len(backs) >= 2 and min(backs) > 300_000_000, 'the bag time restarts each pass'
    assert all(T0 <= s <= T0 + 460_000_000 for s in stamps)
    positions = [m.position[0] for _, m in listener.got['/l/a']]
    assert positions[:20] == [float(i % 10) for i in range(20)]


def test_the_player_plays_bags_of_other_writers(process, ros, tmp_path):
    from mcap_ros2.writer import Writer as McapRos2Writer
    from rosbags.rosbag2 import StoragePlugin, Writer as RosbagsWriter
    from rosbags.typesys import get_types_from_msg, get_typestore, Stores
    samples = [(f'/o/t{i % 2}', T0 + i * 20_000_000, ServoState(potentiometer_counts=i))
               for i in range(20)]
    store = get_typestore(Stores.ROS2_JAZZY)
    store.register(get_types_from_msg(READ_MSG('bowden_servo_msgs/msg/ServoState'),
                                      'bowden_servo_msgs/msg/ServoState'))
    with RosbagsWriter(tmp_path / 'rosbags', version=9,
                       storage_plugin=StoragePlugin.MCAP) as writer:
        conns = {}
        for topic, t, msg in samples:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, type_name(msg), typestore=store)
            writer.write(conns[topic], t, cdr(msg))
    with open(tmp_path / 'plain.mcap', 'wb') as f:
        writer = McapRos2Writer(f)
        schema = writer.register_msgdef('bowden_servo_msgs/msg/ServoState', bag.message_definition(
            'bowden_servo_msgs/msg/ServoState', READ_MSG))
        for topic, t, msg in samples:
            writer.write_message(topic, schema, _Fields(msg), log_time=t)
        writer.finish()
    for k, path in enumerate((tmp_path / 'rosbags', tmp_path / 'plain.mcap')):
        node = ros.node(f'others_check_{k}')
        listener = Listener(node, ['/o/t0', '/o/t1'], ServoState)
        play = player(process, path, '-p', 'start_paused:=true')
        assert ros.spin_until(listener.connected, 30), play.output()
        time.sleep(MATCH_TIME)
        assert trigger(ros, node, '/bag_player/resume').success
        assert ros.spin_until(lambda: sum(map(len, listener.got.values())) == 20, 15), \
            f'{path.name}: {[len(g) for g in listener.got.values()]}\n{play.output()}'
        want = [m for t, _, m in samples if t == '/o/t0']
        assert [m for _, m in listener.got['/o/t0']] == want
        assert play.popen.wait(10) == 0
        # The next player must not be confused with this one's services and publishers.
        assert ros.spin_until(lambda: not node.get_publishers_info_by_topic('/o/t0'), 20)


# -- a many-joint set's array messages ---------------------------------------------------------

def test_a_joint_sets_array_topics_are_recorded_as_they_are_and_played_back(process, ros,
                                                                           tmp_path):
    # What a simulator and a controller with `joints` publish (bowden_servo_msgs 0.4.0
    # arrays, 12 entries): the recorder takes the types from the graph, with its default
    # topics; rosbags decodes them from the bag's schemas; the player plays them back.
    samples = []
    for i in range(60):
        t = T0 + i * 5_000_000
        samples += [(f'/js/{topic}', t, msg) for topic, msg in joint_set_messages(i, t)]
    samples.append(('/diagnostics', samples[-1][1], joint_set_diagnostics(60)))
    types = {topic: type_name(msg) for topic, _, msg in samples}
    assert types['/js/servo/state'] == 'bowden_servo_msgs/msg/ServoStateArray'
    rec = recorder(process, tmp_path / 'bag', ns='/js')
    # The stack's QoS: joint_states reliable, keep-last 10, as the nodes offer it.
    publish_samples(ros, samples, 0.001, {'/js/joint_states': JOINT_STATES_QOS})
    assert rec.stop() == 0, rec.output()

    reader, got = read_all(tmp_path / 'bag')
    assert reader.complete
    assert {t.name: t.type for t in reader.topics} == types
    qos = {t.name: t.offered_qos_profiles[0].reliability for t in reader.topics}
    assert qos['/js/joint_states'] == qos['/js/servo/state'] == 'reliable'
    assert [(t, m) for t, _, m in got] == [(t, m) for t, _, m in samples], 'none lost'
    by_rosbags = rosbags_read(tmp_path / 'bag')
    assert len(by_rosbags) == len(samples)
    servo = [m for t, _, m in by_rosbags if t == '/js/servo/state']
    want = [m for t, _, m in samples if t == '/js/servo/state']
    assert [[s.position for s in m.servos] for m in servo] == \
        [[s.position for s in m.servos] for m in want]
    assert len(servo[0].servos) == 12

    node = ros.node('joint_set_listener')
    listeners = {topic: Listener(node, [f'/js/{topic}'], type(msg), 100)
                 for topic, msg in joint_set_messages(0, T0)}
    play = player(process, tmp_path / 'bag', '-p', 'start_paused:=true')
    assert ros.spin_until(lambda: all(ls.connected() for ls in listeners.values()), 30), \
        play.output()
    time.sleep(MATCH_TIME)
    assert trigger(ros, node, '/bag_player/resume').success
    assert ros.spin_until(lambda: all(len(ls.got[f'/js/{topic}']) == 60
                                      for topic, ls in listeners.items()), 20), \
        f'{[len(next(iter(ls.got.values()))) for ls in listeners.values()]}\n{play.output()}'
    assert play.popen.wait(10) == 0, play.output()
    for topic in JOINT_SET_TOPICS:
        played = [m for _, m in listeners[topic].got[f'/js/{topic}']]
        assert played == [m for t, _, m in samples if t == f'/js/{topic}'], topic

    # analyse_bag takes one joint's entries of the array types (the first joint by default).
    control, truth, servo = analyse_bag.read_run(tmp_path / 'bag', '/js', joint='joint_3')
    want = [m for t, _, m in samples if t == '/js/controller/state']
    assert [c.reference for c in control] == [m.joints[3].reference for m in want]
    assert {c.joint_name for c in control} == {t.joint_name for t in truth} == \
        {s.joint_name for s in servo} == {'joint_3'}
    assert len(truth) == len(servo) == 60
    first, _, _ = analyse_bag.read_run(tmp_path / 'bag', '/js')
    assert {c.joint_name for c in first} == {'joint_0'}
