"""Bag recorder, writer and player: load, loss, CPU, throughput and timing.

    .ci/ros python test/benchmarks/bench_bags.py [--seconds 60]
        [--only writer,recorder,joints,player]

Prints:
- writer: msgs/s of the core writer against rosbags' (zstd and uncompressed) and mcap_ros2's
  writers on the same messages, interleaved repeats in one run, medians;
- recorder: 10 topics at 500 Hz (5 kHz) for --seconds from another process: messages lost
  (counted against the publishers) and the recorder's CPU share (goal: 0 lost, < 30 %);
- joints: the recorder (default topics, in /set) on a 12-joint set's five array topics at
  200 Hz and /diagnostics, for min(--seconds, 20): messages lost per topic (goal 0), its CPU,
  whether rosbags decodes the bag and what analyse_bag makes of it;
- player: inter-message timing error at rate 1.0 as received in another process, median and
  p99 (goal p99 < 1 ms), and the rates at which a 5 kHz bag still plays on time.
"""

import argparse
import json
import os
import pathlib
import pickle
import re
import shutil
import sys
import tempfile
import time

from _common import conftest, cpu_seconds, percentile

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

TOPICS = 10
RATE = 500.0  # Hz per topic


def stack_messages(n):
    """``n`` messages of the stack's types (topic index, message), round robin."""
    from test_bag_core import sample_messages
    return [(i % TOPICS, m) for i, (_, _, m) in enumerate(sample_messages(n))]


# -- writer throughput ----------------------------------------------------------------------

def bench_writers(n=100_000, repeats=5):
    """Each writer ``repeats`` times on the same ``n`` messages, interleaved; the medians."""
    import statistics
    from mcap_ros2.writer import Writer as McapRos2Writer
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin
    from rosbags.rosbag2 import Writer as RosbagsWriter
    from rosbags.typesys import get_types_from_msg, get_typestore, Stores
    from test_bag_core import _Fields, cdr, READ_MSG, type_name
    from bowden_servo_ros.core.bags import bag

    messages = stack_messages(n)
    data = [cdr(m) for _, m in messages]
    names = [type_name(m) for _, m in messages]
    t0 = 1_700_000_000_000_000_000
    times = [t0 + i * 200_000 for i in range(n)]
    top = pathlib.Path(tempfile.mkdtemp(prefix='bench_writers_'))
    store = get_typestore(Stores.ROS2_JAZZY)
    for name in set(names):
        if name.startswith('bowden_servo_msgs'):
            store.register(get_types_from_msg(READ_MSG(name), name))

    # Both write raw CDR into zstd chunks of 1 MiB (rosbags' fixed size, the core's default)
    # and finish with the summary and metadata.yaml; the core also CRCs each chunk.
    def core(path, compression):
        writer = bag.BagWriter(path, bag.BagWriterConfig(compression=compression))
        index = {}
        for (k, msg), raw, name, t in zip(messages, data, names, times):
            if k not in index:
                index[k] = writer.add_topic(bag.TopicInfo(
                    f'/t{k}', name, (bag.QosProfile(),), '',
                    bag.message_definition(name, READ_MSG)))
            writer.write(index[k], t, raw)
        writer.close()

    def rosbags(path, compression):
        writer = RosbagsWriter(path, version=9, storage_plugin=StoragePlugin.MCAP)
        if compression == 'zstd':
            writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        with writer:
            conns = {}
            for (k, msg), raw, name, t in zip(messages, data, names, times):
                if k not in conns:
                    conns[k] = writer.add_connection(f'/t{k}', name, typestore=store)
                writer.write(conns[k], t, raw)

    runs = {('core writer', 'zstd'): core, ('rosbags Writer', 'zstd'): rosbags,
            ('core writer', 'none'): core, ('rosbags Writer', 'none'): rosbags}
    rates = {key: [] for key in runs}
    try:
        for r in range(repeats):
            for (name, compression), fn in runs.items():
                path = top / f'{name.split()[0]}_{compression}_{r}'
                start = time.perf_counter()
                fn(path, compression)
                rates[(name, compression)].append(n / (time.perf_counter() - start))
                shutil.rmtree(path)

        # mcap_ros2 encodes message objects (30x slower): once, on a tenth of the messages.
        m = n // 10
        plain = [_Fields(msg) for _, msg in messages[:m]]
        start = time.perf_counter()
        with open(top / 'mcap_ros2.mcap', 'wb') as f:
            writer = McapRos2Writer(f)
            schemas = {}
            for (k, _), msg, name, t in zip(messages, plain, names, times):
                if name not in schemas:
                    schemas[name] = writer.register_msgdef(
                        name, bag.message_definition(name, READ_MSG))
                writer.write_message(f'/t{k}', schemas[name], msg, log_time=t)
            writer.finish()
        mcap_ros2 = m / (time.perf_counter() - start)
    finally:
        shutil.rmtree(top, ignore_errors=True)
    mean_size = sum(map(len, data)) / n
    print(f'writer throughput, {n} stack messages ({mean_size:.0f} B of CDR on average), '
          f'{repeats} interleaved repeats in this run: median [min-max]')
    for (name, compression), values in rates.items():
        label = f'{name}, {compression}, raw CDR'
        print(f'  {label:32s} {statistics.median(values) / 1e3:7.1f} k msgs/s  '
              f'[{min(values) / 1e3:.0f}-{max(values) / 1e3:.0f}]')
    for compression in ('zstd', 'none'):
        ratio = statistics.median(rates[('core writer', compression)]) / statistics.median(
            rates[('rosbags Writer', compression)])
        print(f'  core / rosbags, {compression}: {ratio:.2f}x')
    print(f'  mcap_ros2 Writer, zstd, encodes objects {mcap_ros2 / 1e3:7.1f} k msgs/s '
          f'(once, {m} messages)')


# -- recorder under load --------------------------------------------------------------------

def run_publisher(seconds):
    """Child process: 10 topics at 500 Hz; prints 'start', then the counts as JSON."""
    import rclpy
    from rclpy.qos import QoSProfile
    from sensor_msgs.msg import JointState
    rclpy.init()
    node = rclpy.create_node('bench_publisher')
    pubs = [node.create_publisher(JointState, f'/bench/t{k}', QoSProfile(depth=100))
            for k in range(TOPICS)]
    deadline = time.monotonic() + 60
    while not all(p.get_subscription_count() for p in pubs):
        if time.monotonic() > deadline:
            raise SystemExit('no recorder subscribed')
        time.sleep(0.05)
    time.sleep(0.5)
    counts = [0] * TOPICS
    msg = JointState(name=['servo_joint'], position=[0.0], velocity=[0.0])
    print('start', flush=True)
    start = time.monotonic()
    ticks = int(seconds * RATE)
    for i in range(ticks):
        wait = start + i / RATE - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        msg.position[0] = i * 1e-3
        for k, pub in enumerate(pubs):
            pub.publish(msg)
            counts[k] += 1
    elapsed = time.monotonic() - start
    print('done ' + json.dumps({'counts': counts, 'seconds': elapsed}), flush=True)
    time.sleep(1.0)
    node.destroy_node()
    rclpy.shutdown()


def bench_recorder(seconds):
    from bowden_servo_ros.core.bags import bag
    top = pathlib.Path(tempfile.mkdtemp(prefix='bench_recorder_'))
    try:
        rec = conftest.Process([conftest.executable('bag_recorder'), '--ros-args',
                                '--params-file', conftest.TOP / 'config/bag_recorder.yaml',
                                '-p', f'output:={top / "bag"}', '-p', "topics:=['/bench/.*']"])
        pub = conftest.Process([sys.executable, __file__, '--publish', str(seconds)])
        try:
            if not pub.wait_for_line(lambda line: line == 'start', 90):
                raise SystemExit('publisher did not start:\n' + pub.output() + rec.output())
            cpu0, wall0 = cpu_seconds(rec.popen.pid), time.monotonic()
            done = pub.wait_for_line(lambda line: line.startswith('done '), seconds + 60)
            cpu1, wall1 = cpu_seconds(rec.popen.pid), time.monotonic()
            if not done:
                raise SystemExit('publisher did not finish:\n' + pub.output())
            sent = json.loads(done[5:])
            time.sleep(1.0)
        finally:
            rec.stop()
            pub.stop()
        with bag.BagReader(top / 'bag') as reader:
            got = {t.name: t.message_count for t in reader.topics}
        lost = sum(sent['counts'][k] - got.get(f'/bench/t{k}', 0) for k in range(TOPICS))
        total = sum(sent['counts'])
        share = 100.0 * (cpu1 - cpu0) / (wall1 - wall0)
        print(f'recorder, {TOPICS} topics at {RATE:.0f} Hz for {seconds:.0f} s '
              f'(published {total} at {total / sent["seconds"]:.0f} msgs/s)')
        print(f'  messages lost: {lost} of {total} (goal 0)')
        print(f'  CPU: {share:.1f} % of one core (goal < 30 %)')
        print(f'  bag: {sum(f.stat().st_size for f in (top / "bag").glob("*.mcap")) / 1e6:.1f}'
              ' MB, zstd')
    finally:
        shutil.rmtree(top, ignore_errors=True)


# -- recorder on a 12-joint set --------------------------------------------------------------

SET_JOINTS = 12
SET_RATE = 200.0      # Hz, the feedback rate
SET_NAMESPACE = '/set'


def run_set_publisher(seconds):
    """Child process: a 12-joint set's five array topics at 200 Hz and /diagnostics at 1 Hz.

    Publishes with the stack's QoS (joint_states reliable keep-last 10, the others depth 10)
    once the recorder has subscribed to all six; prints 'start', then the counts as JSON.
    """
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from test_bag_core import joint_set_diagnostics, joint_set_messages
    from bowden_servo_ros.ros.endpoints import JOINT_STATES_QOS, publisher
    rclpy.init()
    node = rclpy.create_node('set_publisher', namespace=SET_NAMESPACE)
    # Built beforehand (a second's worth, cycled; the outer stamps are set when sent): built
    # on the fly, the 48 entries of a tick took this loaded machine up to a period.
    ticks = [joint_set_messages(i, 0, SET_JOINTS) for i in range(int(SET_RATE))]
    pubs = {topic: publisher(node, type(msg), topic,
                             JOINT_STATES_QOS if topic == 'joint_states' else 10)
            for topic, msg in ticks[0]}
    pubs['/diagnostics'] = publisher(node, DiagnosticArray, '/diagnostics', 10)
    deadline = time.monotonic() + 60
    while not all(p.get_subscription_count() for p in pubs.values()):
        if time.monotonic() > deadline:
            raise SystemExit('no recorder subscribed')
        time.sleep(0.05)
    time.sleep(0.5)
    counts = dict.fromkeys(pubs, 0)
    late = []
    print('start', flush=True)
    start = time.monotonic()
    for i in range(int(seconds * SET_RATE)):
        due = start + i / SET_RATE
        wait = due - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        late.append(time.monotonic() - due)
        stamp = divmod(time.time_ns(), 1_000_000_000)
        for topic, msg in ticks[i % len(ticks)]:
            msg.header.stamp.sec, msg.header.stamp.nanosec = stamp
            pubs[topic].publish(msg)
            counts[topic] += 1
        if i % int(SET_RATE) == 0:
            pubs['/diagnostics'].publish(joint_set_diagnostics(i, SET_JOINTS))
            counts['/diagnostics'] += 1
    elapsed = time.monotonic() - start
    print('done ' + json.dumps({'counts': counts, 'seconds': elapsed,
                                'late_p99': percentile(late, 99)}), flush=True)
    time.sleep(1.0)
    node.destroy_node()
    rclpy.shutdown()


def bench_joint_set(seconds):
    """The recorder (default topics, types from the graph) on a 12-joint set: loss and CPU."""
    import subprocess
    from rosbags.rosbag2 import Reader as RosbagsReader
    from rosbags.typesys import get_types_from_msg, get_typestore, Stores
    from bowden_servo_ros.core.bags import bag
    top = pathlib.Path(tempfile.mkdtemp(prefix='bench_set_'))
    path = top / 'bag'
    try:
        rec = conftest.Process([conftest.executable('bag_recorder'), '--ros-args',
                                '--params-file', conftest.TOP / 'config/bag_recorder.yaml',
                                '-r', f'__ns:={SET_NAMESPACE}', '-p', f'output:={path}'])
        pub = conftest.Process([sys.executable, __file__, '--publish-set', str(seconds)])
        try:
            if not pub.wait_for_line(lambda line: line == 'start', 90):
                raise SystemExit('publisher did not start:\n' + pub.output() + rec.output())
            cpu0, wall0 = cpu_seconds(rec.popen.pid), time.monotonic()
            done = pub.wait_for_line(lambda line: line.startswith('done '), seconds + 60)
            cpu1, wall1 = cpu_seconds(rec.popen.pid), time.monotonic()
            if not done:
                raise SystemExit('publisher did not finish:\n' + pub.output())
            sent = json.loads(done[5:])
            time.sleep(1.0)
        finally:
            status = rec.stop()
            pub.stop()
        with bag.BagReader(path) as reader:
            got = {t.name: (t.type, t.message_count) for t in reader.topics}
            complete = reader.complete
        total = sum(sent['counts'].values())
        print(f'recorder on a {SET_JOINTS}-joint set: 5 array topics at {SET_RATE:.0f} Hz and '
              f'/diagnostics at 1 Hz for {sent["seconds"]:.1f} s (published {total}, '
              f'{total / sent["seconds"]:.0f} msgs/s; publisher late p99 '
              f'{sent["late_p99"] * 1e3:.1f} ms); recorder exit status {status}, bag '
              f'{"indexed" if complete else "NOT indexed"}')
        lost = 0
        for topic, count in sent['counts'].items():
            name = topic if topic.startswith('/') else f'{SET_NAMESPACE}/{topic}'
            kind, recorded = got.get(name, ('not recorded', 0))
            lost += count - recorded
            print(f'  {name:26s} {kind:43s} published {count:6d} recorded {recorded:6d}')
        print(f'  messages lost: {lost} of {total} (goal 0)')
        print(f'  recorder CPU: {100.0 * (cpu1 - cpu0) / (wall1 - wall0):.1f} % of one core')
        size = sum(f.stat().st_size for f in path.glob('*.mcap'))
        print(f'  bag: {size / 1e6:.1f} MB zstd, {size / sent["seconds"] / 1e3:.0f} kB/s')

        # Other readers: rosbags decodes every message with the schemas of the bag.
        store = get_typestore(Stores.ROS2_JAZZY)
        decoded = 0
        with RosbagsReader(path) as reader:
            for c in reader.connections:
                store.register(get_types_from_msg(c.msgdef.data, c.msgtype))
            for c, _, data in reader.messages():
                msg = store.deserialize_cdr(data, c.msgtype)
                decoded += 1
                if c.msgtype.endswith('ServoStateArray'):
                    assert len(msg.servos) == SET_JOINTS
        print(f'  rosbags: {decoded} messages decoded')
        # analyse_bag reads <ns>/controller/state, simulator/truth and servo/state.
        result = subprocess.run([conftest.executable('analyse_bag'), str(path), '--namespace',
                                 SET_NAMESPACE, '--output', str(top), '--no-progress'],
                                capture_output=True, text=True, timeout=300)
        tail = (result.stdout + result.stderr).strip().splitlines()[-3:]
        print(f'  analyse_bag: exit status {result.returncode}; ' + ' | '.join(tail))
    finally:
        shutil.rmtree(top, ignore_errors=True)


# -- player timing --------------------------------------------------------------------------

def run_listener(topics, out, seconds):
    """Child process: raw subscriptions; writes (topic, received ns, bytes) to ``out``."""
    import rclpy
    from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
    from rclpy.qos import QoSProfile
    from rclpy.signals import SignalHandlerGuardCondition
    from sensor_msgs.msg import JointState
    rclpy.init()
    node = rclpy.create_node('bench_listener')
    subs = [node.create_subscription(JointState, t, lambda m: None, QoSProfile(depth=1000),
                                     raw=True) for t in topics]
    deadline = time.monotonic() + 60
    while not all(s.get_publisher_count() for s in subs):
        if time.monotonic() > deadline or not node.context.ok():
            raise SystemExit('no player')
        time.sleep(0.02)
    print('matched', flush=True)
    got = []
    wait_set = _rclpy.WaitSet(len(subs), 1, 0, 0, 0, 0, node.context.handle)
    guard = SignalHandlerGuardCondition(node.context)
    end = time.monotonic() + seconds
    last = None
    while time.monotonic() < end and node.context.ok():
        if last is not None and time.monotonic() - last > 2.0:
            break
        wait_set.clear_entities()
        for s in subs:
            wait_set.add_subscription(s.handle)
        wait_set.add_guard_condition(guard.handle)
        wait_set.wait(100_000_000)
        ready = wait_set.get_ready_entities('subscription')
        for k, s in enumerate(subs):
            if s.handle.pointer in ready:
                while True:
                    taken = s.handle.take_message(s.msg_type, True)
                    if taken is None:
                        break
                    got.append((k, taken[1]['received_timestamp'], taken[0]))
                    last = time.monotonic()
    with open(out, 'wb') as f:
        pickle.dump(got, f)
    print('written', flush=True)


def make_bag(path, topics, rate, seconds):
    """A bag of JointState messages: ``topics`` topics at ``rate`` Hz, stamped in order."""
    from test_bag_core import cdr
    from sensor_msgs.msg import JointState
    from bowden_servo_ros.core.bags import bag
    writer = bag.BagWriter(path)
    ids = [writer.add_topic(bag.TopicInfo(f'/play/t{k}', 'sensor_msgs/msg/JointState',
                                          (bag.QosProfile(),)))
           for k in range(topics)]
    t0 = 1_700_000_000_000_000_000
    period = int(1e9 / rate)
    n = 0
    for i in range(int(seconds * rate)):
        for k in range(topics):
            t = t0 + i * period + k * period // topics  # spread, as independent sources
            msg = JointState(name=['j'], position=[float(n)])
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(t, 1_000_000_000)
            writer.write(ids[k], t, cdr(msg))
            n += 1
    writer.close()
    return n


def play_once(path, topics, rate, expected, seconds):
    """Play ``path`` at ``rate`` to a listener in another process; (errors ns, stats)."""
    import rclpy
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState
    from std_srvs.srv import Trigger
    out = path.parent / f'listened_{rate}.pkl'
    names = [f'/play/t{k}' for k in range(topics)]
    # BENCH_PREFIX: a command to run the player under, e.g. 'chrt -f 20' (real-time).
    prefix = os.environ.get('BENCH_PREFIX', '').split()
    player = conftest.Process([*prefix, conftest.executable('bag_player'), '--ros-args', '-p',
                               f'bag:={path}', '-p', f'rate:={rate}', '-p',
                               'start_paused:=true'])
    listener = conftest.Process([sys.executable, __file__, '--listen', str(out),
                                 str(seconds / rate + 30), *names])
    node = rclpy.create_node('bench_player_client')
    try:
        if not listener.wait_for_line(lambda line: line == 'matched', 60):
            raise SystemExit('listener did not match:\n' + listener.output() + player.output())
        time.sleep(0.5)
        client = node.create_client(Trigger, '/bag_player/resume')
        while not client.service_is_ready():
            rclpy.spin_once(node, timeout_sec=0.05)
        future = client.call_async(Trigger.Request())
        rclpy.spin_until_future_complete(node, future, timeout_sec=10)
        wall0 = time.monotonic()
        player.popen.wait(seconds / rate + 60)
        wall1 = time.monotonic()
        summary = player.wait_for_line(lambda line: 'played ' in line, 1) or ''
        listener.wait_for_line(lambda line: line == 'written', 30)
    finally:
        node.destroy_node()
        player.stop()
        listener.stop()
    with open(out, 'rb') as f:
        got = pickle.load(f)
    got.sort(key=lambda g: g[1])
    stamps = []
    for _, received, raw in got:
        h = deserialize_message(raw, JointState).header.stamp
        stamps.append((received, h.sec * 1_000_000_000 + h.nanosec))
    # Inter-message error: received interval minus the recorded interval over the rate.
    errors = [abs((b[0] - a[0]) - (b[1] - a[1]) / rate) for a, b in zip(stamps, stamps[1:])]
    summary = summary.split(']: ')[-1]
    m = re.search(r'played (\d+) messages in ([\d.]+) s; lateness p50 <= ([\d.]+) ms, '
                  r'p99 <= ([\d.]+) ms, worst ([\d.]+) ms; CPU ([\d.]+) s', summary)
    played = dict(zip(('count', 'seconds', 'p50', 'p99', 'worst', 'cpu'),
                      map(float, m.groups()))) if m else {}
    return errors, {'received': len(got), 'expected': expected, 'wall': wall1 - wall0,
                    'summary': summary, 'played': played}


def bench_player(seconds):
    import rclpy
    top = pathlib.Path(tempfile.mkdtemp(prefix='bench_player_'))
    rclpy.init()
    try:
        # The stack's load: 4 topics at 200 Hz (800 msgs/s).
        n = make_bag(top / 'stack', 4, 200.0, seconds)
        errors, info = play_once(top / 'stack', 4, 1.0, n, seconds)
        print(f'player, {seconds:.0f} s bag of 4 topics at 200 Hz, rate 1.0, received '
              f'{info["received"]} of {n}')
        print(f'  inter-message timing error: median {percentile(errors, 50) / 1e3:.0f} us, '
              f'p99 {percentile(errors, 99) / 1e3:.0f} us, max {max(errors) / 1e6:.2f} ms '
              '(goal p99 < 1 ms)')
        played = info['played']
        share = 100 * played.get('cpu', 0) / max(played.get('seconds', 1), 1e-9)
        print(f'  player: lateness p50 <= {played.get("p50", 0):.1f} ms, p99 <= '
              f'{played.get("p99", 0):.1f} ms, worst {played.get("worst", 0):.2f} ms; CPU '
              f'{share:.0f} % of a core')
        # The recorder benchmark's load: 10 topics at 500 Hz (5 kHz), at rising rates.
        short = max(5.0, seconds / 6)
        n = make_bag(top / 'load', TOPICS, RATE, short)
        print(f'player, {short:.0f} s bag of {TOPICS} topics at {RATE:.0f} Hz '
              f'({TOPICS * RATE:.0f} msgs/s)')
        sustained = None
        for rate in (1.0, 2.0, 3.0, 5.0, 7.0, 10.0):
            errors, info = play_once(top / 'load', TOPICS, rate, n, short)
            played = info['played']
            ok = (info['received'] == n and played.get('p99', 99) <= 1.0
                  and played.get('seconds', 99) <= 1.02 * short / rate)
            if ok:
                sustained = rate
            print(f'  rate {rate:4.1f} ({TOPICS * RATE * rate / 1000:4.0f} k msgs/s): received '
                  f'{info["received"]}/{n}; player: {played.get("seconds", 0):.3f} s for '
                  f'{short / rate:.3f} s of bag, late p99 <= {played.get("p99", 0):.1f} ms, '
                  f'worst {played.get("worst", 0):.1f} ms, CPU '
                  f'{100 * played.get("cpu", 0) / max(played.get("seconds", 1), 1e-9):.0f} %; '
                  'receiver: interval error p99 '
                  f'{percentile(errors, 99) / 1e3:.0f} us {"(sustained)" if ok else ""}')
        print(f'  highest rate sustained in this run (all received, player p99 late <= 1 ms, '
              'on time): '
              f'{sustained} ({(sustained or 0) * TOPICS * RATE / 1000:.0f} k msgs/s)')
    finally:
        rclpy.shutdown()
        shutil.rmtree(top, ignore_errors=True)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--seconds', type=float, default=60.0)
    parser.add_argument('--only', default='writer,recorder,joints,player')
    parser.add_argument('--publish', type=float, help=argparse.SUPPRESS)
    parser.add_argument('--publish-set', type=float, help=argparse.SUPPRESS)
    parser.add_argument('--listen', nargs='+', help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.publish:
        return run_publisher(args.publish)
    if args.publish_set:
        return run_set_publisher(args.publish_set)
    if args.listen:
        return run_listener(args.listen[2:], args.listen[0], float(args.listen[1]))
    only = args.only.split(',')
    print(f'{os.cpu_count()} cores, load {os.getloadavg()[0]:.1f} at the start')
    if 'writer' in only:
        bench_writers()
    if 'recorder' in only:
        bench_recorder(args.seconds)
    if 'joints' in only:
        bench_joint_set(min(args.seconds, 20.0))
    if 'player' in only:
        bench_player(min(args.seconds, 30.0))


if __name__ == '__main__':
    main()
