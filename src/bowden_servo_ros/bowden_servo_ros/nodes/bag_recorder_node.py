"""The `bag_recorder` node: records topics to a rosbag2 MCAP bag, as the raw CDR bytes.

Records the stack's topics (resolved in the node's namespace) or those named or matched by
``topics``, including topics that appear later (the graph is polled every
``discovery_period``). Each message is stamped with its receive time from the middleware
(system clock, ns since the epoch; the publisher's send time is kept as the MCAP publish time),
as rosbag2 does; with ``use_sim_time`` with the last /clock time received before it, and
nothing is written until the first /clock (as ``ros2 bag record --use-sim-time``). Services
``~/pause``, ``~/resume`` and ``~/split`` (std_srvs/Trigger).

SIGINT or SIGTERM finishes the file (summary, indexes) and ``metadata.yaml``. A SIGKILL loses
at most ``chunk_interval`` of messages: the rest of the file reads as it is. A disk error
(full disk, file size limit, unwritable directory) is logged as FATAL with the path and the
reason, recording stops and the node exits with status 1; the data written until then stays
readable. Other nodes are not affected: they only lose a subscriber.
"""

from dataclasses import dataclass
import math
import pathlib
import time

from ament_index_python.packages import get_package_share_directory
from rclpy.callback_groups import CallbackGroup
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.executors import SingleThreadedExecutor
# The wait set is rclpy's own (rclpy.wait_for_message and ros/spinning.py use it too).
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.topic_or_service_is_hidden import topic_or_service_is_hidden
from rosgraph_msgs.msg import Clock as ClockMsg
from std_srvs.srv import Trigger

from bowden_servo_ros.core.bags import bag
from bowden_servo_ros.core.contract import STACK_TOPICS
from bowden_servo_ros.core.errors import BagError, ParameterError
from bowden_servo_ros.ros import conversions
from bowden_servo_ros.ros.bag_topics import message_class, qos_from_rclpy, type_hash_from_share
from bowden_servo_ros.ros.node_main import run_node, running, use_realtime_scheduling
from bowden_servo_ros.ros.parameters import ParameterSpec, ParameterTable, StringArraySpec
from bowden_servo_ros.ros.spinning import guard_services

# How often the executor serves services and parameters between messages, s.
SERVICE_PERIOD = 0.05
# Shortest time between two takes, s: messages that arrive meanwhile are taken together, so
# at 5 kHz the loop wakes 200 times a second rather than once or twice per message. The
# receive times come from the middleware, so the delay does not show in the bag.
BATCH_PERIOD = 0.005
# Receive times that run back by less than this (a race between two subscriptions) are
# raised to the last one written, so that the file stays in log-time order, ns. Larger jumps
# back (a simulation restarted, a bag replayed in a loop) are kept.
REORDER_TOLERANCE = 10_000_000


def string_list(name, value):
    """A parameter value as a tuple of strings; an empty YAML list arrives as None."""
    if value is None or (isinstance(value, (list, tuple)) and not value):
        return ()
    if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
        raise ParameterError(name, value, 'must be a list of strings')
    return tuple(v for v in value if v)


SPECS = [
    ParameterSpec('output', '', 'Bag directory to create (must not exist or be empty); empty = '
                  'rosbag2_YYYY_MM_DD-HH_MM_SS in the working directory', read_only=True),
    StringArraySpec('topics', [], 'Topics to record: names (relative ones in the node '
                    "namespace) or regular expressions on the full name ('.*' = all); "
                    'empty = the stack topics', read_only=True),
    StringArraySpec('exclude_topics', [], 'Topics not to record: names or regular '
                    'expressions', read_only=True),
    ParameterSpec('compression', 'zstd', 'Chunk compression inside the MCAP file',
                  read_only=True, choices=tuple(bag.COMPRESSIONS)),
    ParameterSpec('chunk_size', 1048576, 'Uncompressed size that closes a chunk', 'bytes',
                  1024, 2 ** 30, read_only=True),
    ParameterSpec('chunk_interval', 1.0, 'Longest time a chunk is held in memory: the most a '
                  'crash (SIGKILL, power loss aside) can lose', 's', 0.01, 3600.0,
                  read_only=True),
    ParameterSpec('max_file_size', 0, 'Start a new file past this size; 0 = never', 'bytes',
                  0, 2 ** 62, read_only=True),
    ParameterSpec('max_file_duration', 0.0, 'Start a new file past this much recorded time; '
                  '0 = never', 's', 0.0, 1e9, read_only=True),
    ParameterSpec('discovery_period', 1.0, 'Period of the search for new topics', 's', 0.05,
                  60.0, read_only=True),
    ParameterSpec('queue_depth', 1000, 'Subscription history depth: messages the middleware '
                  'holds while the recorder is busy', 'messages', 1, 100000, read_only=True),
    ParameterSpec('start_paused', False, 'Start paused (~/resume starts recording)',
                  read_only=True),
    ParameterSpec('realtime_priority', 0, 'SCHED_FIFO priority of the process, for exact '
                  'timing on a busy machine; 0 = normal scheduling (needs root, CAP_SYS_NICE '
                  'or ulimit -r)', '', 0, 99, read_only=True),
]


@dataclass(frozen=True)
class RecorderConfig:
    """The recorder's parameters, validated."""

    output: str
    topics: tuple
    exclude_topics: tuple
    writer: bag.BagWriterConfig
    discovery_period: float
    queue_depth: int
    start_paused: bool
    realtime_priority: int

    @classmethod
    def from_values(cls, values):
        topics = string_list('topics', values['topics'])
        exclude = string_list('exclude_topics', values['exclude_topics'])
        bag.TopicSelection(topics, exclude)  # checks the regular expressions
        return cls(output=values['output'], topics=topics, exclude_topics=exclude,
                   writer=bag.BagWriterConfig(
                       chunk_size=values['chunk_size'],
                       chunk_interval=values['chunk_interval'],
                       compression=values['compression'],
                       max_file_size=values['max_file_size'],
                       max_file_duration=values['max_file_duration']),
                   discovery_period=values['discovery_period'],
                   queue_depth=values['queue_depth'], start_paused=values['start_paused'],
                   realtime_priority=values['realtime_priority'])


def default_output():
    """rosbag2's default bag name, from the local time."""
    return time.strftime('rosbag2_%Y_%m_%d-%H_%M_%S')


class OwnLoopGroup(CallbackGroup):
    """Entities the node's own wait loop takes: the executor must leave them alone."""

    def can_execute(self, entity):
        return False

    def beginning_execution(self, entity):
        return False

    def ending_execution(self, entity):
        pass


class BagRecorderNode(Node):
    """Records selected topics, as they appear, to a rosbag2 MCAP bag."""

    def __init__(self):
        super().__init__('bag_recorder')
        self.parameters = ParameterTable(self, SPECS, RecorderConfig.from_values)
        cfg = self.parameters.config
        use_realtime_scheduling(cfg.realtime_priority)
        self.selection = bag.TopicSelection(cfg.topics or STACK_TOPICS, cfg.exclude_topics,
                                            resolve=self.resolve_topic_name)
        self.read_msg = bag.msg_file_reader(get_package_share_directory)
        self.output = pathlib.Path(cfg.output or default_output()).absolute()
        self.writer = bag.BagWriter(self.output, cfg.writer)
        self.paused = cfg.start_paused
        self.recorded = {}      # topic -> (subscription, index in the writer)
        self.refused = set()    # topics that cannot be recorded, warned about once
        self.dropped_while_paused = 0
        self.last_time = 0      # log time of the last message written, ns
        # On sim time: /clock taken in the loop itself, (received ns, sim ns) not yet applied.
        self.sim_time = self.get_parameter('use_sim_time').value
        self.sim_now = None     # the last /clock time, ns
        self.clock_updates = []
        self.dropped_before_clock = 0
        self.own_loop = OwnLoopGroup()
        self.clock_sub = self.create_subscription(
            ClockMsg, '/clock', _unused,
            QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT),
            callback_group=self.own_loop,
            event_callbacks=SubscriptionEventCallbacks(use_default_callbacks=False)) \
            if self.sim_time else None
        self.create_service(Trigger, '~/pause', self._on_pause)
        self.create_service(Trigger, '~/resume', self._on_resume)
        self.create_service(Trigger, '~/split', self._on_split)
        self.get_logger().info(
            f'recording to {self.output} ({cfg.writer.compression}, chunks of '
            f'{cfg.writer.chunk_size} bytes or {cfg.writer.chunk_interval} s)'
            f'{", paused" if self.paused else ""}')

    # -- services ---------------------------------------------------------------------------
    def _on_pause(self, request, response):
        self.paused = True
        response.success = True
        response.message = 'paused'
        self.get_logger().info('paused')
        return response

    def _on_resume(self, request, response):
        self.paused = False
        response.success = True
        response.message = 'recording'
        self.get_logger().info('recording')
        return response

    def _on_split(self, request, response):
        try:
            self.writer.split()
        except BagError as error:
            response.success = False
            response.message = str(error)
            return response
        response.success = True
        response.message = f'now writing {self.writer.path.name}'
        self.get_logger().info(response.message)
        return response

    # -- discovery --------------------------------------------------------------------------
    def discover(self):
        """Subscribe to the selected topics that have appeared since the last call."""
        for name, types in self.get_topic_names_and_types():
            if name in self.recorded or name in self.refused:
                continue
            if topic_or_service_is_hidden(name) or not self.selection.matches(name):
                continue
            if len(types) != 1:
                self.refused.add(name)
                self.get_logger().warn(f'not recording {name}: it has several types {types}')
                continue
            offers = [i for i in self.get_publishers_info_by_topic(name)
                      if (i.node_name, i.node_namespace)
                      != (self.get_name(), self.get_namespace())]
            if not offers:
                continue  # no publisher yet: its QoS decides ours, so wait for one
            try:
                self._record(name, types[0], offers)
            except BagError as error:
                if self.writer.closed or self.writer.failed:
                    raise
                self.refused.add(name)
                self.get_logger().warn(f'not recording {name}: {error}')

    def _record(self, name, type_name, offers):
        msg_type = message_class(type_name)
        offered = tuple(qos_from_rclpy(i.qos_profile) for i in offers)
        reliability, durability = bag.recording_qos(offered)
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST,
                         depth=self.parameters.config.queue_depth,
                         reliability=ReliabilityPolicy[reliability.upper()],
                         durability=DurabilityPolicy[durability.upper()])
        hashes = {str(i.topic_type_hash) for i in offers} - {'INVALID'}
        type_hash = hashes.pop() if len(hashes) == 1 else type_hash_from_share(type_name)
        try:
            definition = bag.message_definition(type_name, self.read_msg)
        except BagError as error:
            definition = ''
            self.get_logger().warn(f'{name}: recorded without a schema text: {error}')
        # rclpy's default QoS-event handlers would cost time on every message (endpoints.py).
        sub = self.create_subscription(msg_type, name, _unused, qos, raw=True,
                                       callback_group=self.own_loop,
                                       event_callbacks=SubscriptionEventCallbacks(
                                           use_default_callbacks=False))
        index = self.writer.add_topic(bag.TopicInfo(name, type_name, offered, type_hash,
                                                    definition))
        self.recorded[name] = (sub, index)
        self.get_logger().info(f'recording {name} ({type_name}, {reliability}, {durability})')

    # -- the loop ---------------------------------------------------------------------------
    def take(self, sub, index, batch):
        """Append every message waiting on ``sub`` to ``batch``.

        Entries are (received ns, sent ns, topic index, CDR bytes).
        """
        with sub.handle:
            while True:
                taken = sub.handle.take_message(sub.msg_type, True)
                if taken is None:
                    return
                if self.paused:
                    self.dropped_while_paused += 1
                    continue
                data, info = taken
                received = info.get('received_timestamp') or time.time_ns()
                batch.append((received, info.get('source_timestamp') or received, index, data))

    def take_clock(self):
        """Note every /clock message waiting, with its receive time."""
        sub = self.clock_sub
        with sub.handle:
            while True:
                taken = sub.handle.take_message(sub.msg_type, False)
                if taken is None:
                    return
                msg, info = taken
                self.clock_updates.append((info.get('received_timestamp') or time.time_ns(),
                                           conversions.time_to_ns(msg.clock)))

    def write(self, batch, taken_from=None):
        """Write messages taken together, in receive order.

        The file stays in log-time order, so that even a file cut short by a crash reads
        without its index (rosbags insists): a message stamped a little earlier than one
        already written (a race between two subscriptions, microseconds) gets that later time.
        On sim time each message takes the last /clock received before it; ``taken_from``
        (system ns) is when this round's takes began: a /clock received earlier can precede no
        message still to come.
        """
        batch.sort(key=lambda m: m[0])
        writer = self.writer
        last = self.last_time
        clock = sorted(self.clock_updates)
        k = 0
        for received, sent, index, data in batch:
            if self.sim_time:
                while k < len(clock) and clock[k][0] <= received:
                    self.sim_now = clock[k][1]
                    k += 1
                if self.sim_now is None:
                    self.dropped_before_clock += 1
                    continue
                received = self.sim_now  # the send time stays the middleware's
            if last - REORDER_TOLERANCE < received < last:
                received = last
            writer.write(index, received, data, sent)
            last = received
        # A /clock received after the takes began waits for the next messages: one of them
        # may have been received before it, and taken only in the next round.
        if taken_from is None:
            taken_from = clock[-1][0] + 1 if clock else 0
        while k < len(clock) and clock[k][0] < taken_from:
            self.sim_now = clock[k][1]
            k += 1
        self.clock_updates = clock[k:]
        self.last_time = last

    def spin(self):
        """Record until the context shuts down; BagError on a disk error."""
        context = self.context
        guard_services(self)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(self)
        period = self.parameters.config.discovery_period
        wait_set = None
        entries = []
        try:
            now = time.monotonic()
            next_service = next_discovery = last_take = now
            while running(context):
                if self.writer.failed:
                    raise self.writer.failed  # from a service call (split)
                now = time.monotonic()
                if now >= next_discovery:
                    self.discover()
                    next_discovery = now + period
                if now >= next_service:
                    executor.spin_once(timeout_sec=0.0)
                    next_service = now + SERVICE_PERIOD
                self.writer.poll(now)
                if len(entries) != len(self.recorded) or wait_set is None:
                    entries = list(self.recorded.values())
                    wait_set = _rclpy.WaitSet(len(entries) + 1, 0, 0, 0, 0, 0, context.handle)
                wake = min(next_service, next_discovery,
                           self.writer.flush_deadline() or math.inf)
                wait_set.clear_entities()
                for sub, _ in entries:
                    wait_set.add_subscription(sub.handle)
                if self.clock_sub is not None:
                    wait_set.add_subscription(self.clock_sub.handle)
                wait_set.wait(max(0, int(1e9 * (wake - time.monotonic()))))
                ready = wait_set.get_ready_entities('subscription')
                if ready:
                    batch = []
                    taken_from = time.time_ns()   # the receive times' clock
                    for sub, index in entries:
                        if sub.handle.pointer in ready:
                            self.take(sub, index, batch)
                    # /clock after the messages: every /clock received before a message
                    # taken is then in hand (taken first, a /clock that came in meanwhile
                    # was missed and the message stamped up to 25 ms of sim time early).
                    if self.clock_sub is not None:
                        self.take_clock()
                    self.write(batch, taken_from)
                    rest = last_take + BATCH_PERIOD - time.monotonic()
                    if rest > 0:
                        time.sleep(rest)
                    last_take = time.monotonic()
        finally:
            # Tear down in a fixed order rather than at garbage collection: a guard condition
            # destroyed from __del__ after a signal crashed rclpy now and then.
            executor.remove_node(self)
            executor.shutdown(timeout_sec=0.0)

    def finish(self):
        """Close the bag (summary, indexes, metadata.yaml); BagError if that fails."""
        if self.writer.closed:
            return
        self.writer.close()
        counts = ', '.join(f'{name} {self.writer.counts[i]}'
                           for name, (_, i) in sorted(self.recorded.items()))
        skipped = f'; {self.dropped_before_clock} before the first /clock not written' \
            if self.dropped_before_clock else ''
        self.get_logger().get_child('bag').info(
            f'wrote {self.writer.message_count} messages to {self.output} '
            f'({len(self.writer.files)} file(s)): {counts or "no topics"}{skipped}')


def _unused(msg):
    """The subscriptions' callback: never called, the node's own loop takes the messages."""


def main(args=None):
    run_node('bag_recorder', BagRecorderNode, BagRecorderNode.spin,
             on_exit=BagRecorderNode.finish, args=args)


if __name__ == '__main__':
    main()
