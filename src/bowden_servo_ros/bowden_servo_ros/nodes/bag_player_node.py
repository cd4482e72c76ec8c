"""The `bag_player` node: plays a rosbag2 MCAP bag at its recorded timing, as raw CDR.

Plays any rosbag2 MCAP bag (this stack's, ``ros2 bag``'s, rosbags' or mcap_ros2's): each
message goes out when its receive (log) time comes, scaled by ``rate``, from a loop of its own
that sleeps to each deadline (rclpy timers would add milliseconds of jitter). Each topic is
published with the reliability and durability its publishers offered when it was recorded
(rosbag2's rule: the recorded policies when all publishers agreed, else reliable and
volatile), unless ``qos_overrides`` says otherwise. With ``clock`` > 0 it publishes the bag
time on /clock, so nodes on use_sim_time follow the bag.

With ``loop``, playback starts again from ``start_offset`` after the last message: bag time
and /clock jump back then (the messages' own header stamps repeat), and nodes on sim time see
time go backwards (rclpy clocks accept it; time-keyed buffers such as tf may need a reset).
Services ``~/pause`` and ``~/resume`` (std_srvs/Trigger); ``rate`` and ``loop`` can change
while it plays. Without loop the node exits (status 0) after the last message. Under load,
running it with real-time priority (``chrt -f 20 bag_player ...``) keeps its wake-ups on time.
"""

from dataclasses import dataclass
import gc
import math
import time

from rclpy.duration import Duration
from rclpy.event_handler import PublisherEventCallbacks
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock as ClockMsg
from std_srvs.srv import Trigger

from bowden_servo_ros.core.bags import bag
from bowden_servo_ros.core.errors import BagError, ParameterError
from bowden_servo_ros.nodes.bag_recorder_node import message_class, string_list
from bowden_servo_ros.ros import conversions
from bowden_servo_ros.ros.endpoints import subscription
from bowden_servo_ros.ros.node_main import run_node, running, stop_requested, \
    use_realtime_scheduling
from bowden_servo_ros.ros.parameters import ParameterSpec, ParameterTable, StringArraySpec
from bowden_servo_ros.ros.spinning import FastLane, guard_services

# How often the executor serves services and parameters, s; and the gap before a message
# deadline within which it does not, so as not to make that message late, s.
SERVICE_PERIOD = 0.05
SERVICE_GUARD = 0.002
SERVICE_MAX_DELAY = 0.25
# Lateness histogram of the pass summary: bins of 0.1 ms up to 100 ms.
LATENESS_BIN = 1e-4
LATENESS_BINS = 1000
# How long the end of play waits for reliable subscribers to acknowledge the last messages, s.
DELIVERY_TIMEOUT = 1.0

SPECS = [
    ParameterSpec('bag', '', 'Bag to play: a rosbag2 directory or one .mcap file',
                  read_only=True),
    ParameterSpec('rate', 1.0, 'Playback speed: bag seconds per wall second', '1', 0.1, 10.0),
    ParameterSpec('loop', False, 'At the end play again from start_offset (bag time and '
                  '/clock jump back)'),
    ParameterSpec('start_offset', 0.0, 'Bag time skipped from the first message', 's', 0.0,
                  1e9, read_only=True),
    ParameterSpec('duration', 0.0, 'Bag time played from start_offset; 0 = to the end', 's',
                  0.0, 1e9, read_only=True),
    ParameterSpec('clock', 0.0, 'Rate of /clock carrying the bag time; 0 = no /clock', 'Hz',
                  0.0, 1000.0, read_only=True),
    ParameterSpec('follow_clock', False, "Play each message when the graph's /clock (a "
                  "simulator's) reaches the time it was recorded at: for a bag recorded on sim "
                  'time, replayed into a fresh simulation (rate 1, no delay)', read_only=True),
    StringArraySpec('topics', [], 'Topics to play: recorded names (relative ones in the node '
                    'namespace) or regular expressions on them; empty = all', read_only=True),
    StringArraySpec('exclude_topics', [], 'Topics not to play: names or regular expressions',
                    read_only=True),
    StringArraySpec('remap', [], "Publish a recorded topic under another name: 'from:=to' "
                    '(relative names in the node namespace)', read_only=True),
    StringArraySpec('qos_overrides', [], "QoS instead of the recorded one: 'TOPIC:reliability="
                    "reliable|best_effort,durability=volatile|transient_local,depth=N'",
                    read_only=True),
    ParameterSpec('start_paused', False, 'Start paused (~/resume starts playing)',
                  read_only=True),
    ParameterSpec('delay', 0.0, 'Wait before the first message, for subscribers to connect',
                  's', 0.0, 3600.0, read_only=True),
    ParameterSpec('realtime_priority', 0, 'SCHED_FIFO priority of the process, for exact '
                  'timing on a busy machine; 0 = normal scheduling (needs root, CAP_SYS_NICE '
                  'or ulimit -r)', '', 0, 99, read_only=True),
]


@dataclass(frozen=True)
class PlayerConfig:
    """The player's parameters, validated."""

    bag: str
    rate: float
    loop: bool
    start_offset: float
    duration: float
    clock: float
    follow_clock: bool
    topics: tuple
    exclude_topics: tuple
    remap: tuple            # 'from:=to' entries, resolved by the node
    qos_overrides: dict
    start_paused: bool
    delay: float
    realtime_priority: int

    @classmethod
    def from_values(cls, values):
        plain = dict(values)
        for name in ('topics', 'exclude_topics', 'remap', 'qos_overrides'):
            plain[name] = string_list(name, values[name])
        if not plain['bag']:
            raise ParameterError('bag', '', 'give a bag directory or an .mcap file')
        if plain['follow_clock']:
            for name, neutral in (('clock', 0.0), ('rate', 1.0), ('delay', 0.0)):
                if plain[name] != neutral:
                    raise ParameterError(name, plain[name], f'must be {neutral} with '
                                         'follow_clock: the /clock sets the times')
        bag.TopicSelection(plain['topics'], plain['exclude_topics'])
        bag.parse_remaps(plain['remap'])
        plain['qos_overrides'] = bag.parse_qos_overrides(plain['qos_overrides'])
        return cls(**plain)


def qos_to_rclpy(profile, override=None):
    """bag.QosProfile (+ override {policy: value}) -> the rclpy profile to publish with."""
    override = override or {}
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=override.get('depth', profile.depth),
        reliability=ReliabilityPolicy[override.get('reliability',
                                                   profile.reliability).upper()],
        durability=DurabilityPolicy[override.get('durability', profile.durability).upper()])


class BagPlayerNode(Node):
    """Publishes the messages of a bag at their recorded timing."""

    def __init__(self):
        super().__init__('bag_player')
        self.parameters = ParameterTable(self, SPECS, PlayerConfig.from_values,
                                         self._apply_config)
        cfg = self.parameters.config
        use_realtime_scheduling(cfg.realtime_priority)
        self.reader = bag.BagReader(cfg.bag)
        if not self.reader.complete:
            self.get_logger().warn(f'{cfg.bag} was not closed (a crash?): playing what it '
                                   'holds up to its last whole chunk')
        # Relative names are those of the node's namespace, as the recorder's are; ROS remap
        # rules (-r) apply once, when the publishers are created.

        def expand(name):
            return self.resolve_topic_name(name, only_expand=True)

        selection = bag.TopicSelection(cfg.topics, cfg.exclude_topics, resolve=expand)
        remaps = bag.parse_remaps(cfg.remap, resolve=expand)
        overrides = {expand(k): v for k, v in cfg.qos_overrides.items()}
        self.publishers_by_topic = {}
        for topic in self.reader.topics:
            if not selection.matches(topic.name):
                continue
            try:
                msg_type = message_class(topic.type)
            except BagError as error:
                self.get_logger().warn(f'not playing {topic.name}: {error}')
                continue
            name = expand(remaps.get(topic.name, topic.name))
            override = overrides.get(topic.name) or overrides.get(name)
            qos = qos_to_rclpy(bag.playback_qos(topic.offered_qos_profiles), override)
            pub = self.create_publisher(
                msg_type, name, qos,
                event_callbacks=PublisherEventCallbacks(use_default_callbacks=False))
            self.publishers_by_topic[topic.name] = pub
            name = pub.topic_name
            self.get_logger().info(
                f'playing {topic.name}' + (f' as {name}' if name != topic.name else '')
                + f' ({topic.type}, {topic.message_count} messages, '
                f'{qos.reliability.name.lower()}, {qos.durability.name.lower()})')
        if not self.publishers_by_topic:
            self._say_where_the_topics_are(cfg)
        self.clock_pub = self.create_publisher(ClockMsg, '/clock', 10) if cfg.clock else None
        self.graph_clock_s = None
        self.graph_clock_sub = subscription(
            self, ClockMsg, '/clock', self._on_graph_clock,
            QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)) \
            if cfg.follow_clock else None
        self.start_ns = self.reader.start_time + int(round(cfg.start_offset * 1e9))
        self.stop_ns = self.start_ns + int(round(cfg.duration * 1e9)) if cfg.duration \
            else None
        # Following /clock, bag time is the graph's time.
        self.timeline = bag.PlaybackTimeline(
            self.start_ns, cfg.rate,
            self.start_ns * 1e-9 if cfg.follow_clock else self._now() + cfg.delay,
            paused=cfg.start_paused)
        self.create_service(Trigger, '~/pause', self._on_pause)
        self.create_service(Trigger, '~/resume', self._on_resume)
        self.played = 0
        self.get_logger().info(
            f'playing {cfg.bag}: {len(self.publishers_by_topic)} topic(s) at rate {cfg.rate}'
            f'{", looping" if cfg.loop else ""}{", paused" if cfg.start_paused else ""}'
            f'{", on the /clock" if cfg.follow_clock else ""}')

    def _say_where_the_topics_are(self, cfg):
        """Nothing selected: name the namespaces the bag holds the wanted topics in."""
        relative = [t for t in cfg.topics if not t.startswith('/')]
        names = [t.name for t in self.reader.topics]
        spaces = bag.namespaces_holding(names, relative)
        if not spaces:
            self.get_logger().warn(f'no topic of {cfg.bag} selected; the bag holds only '
                                   + ', '.join(names))
            return
        self.get_logger().warn(
            f'no topic of {cfg.bag} selected in namespace {self.get_namespace()}; the bag '
            f'holds {", ".join(relative) or "its topics"} in namespace(s) {", ".join(spaces)}: '
            'play it in one (-r __ns:=NS, or namespace:=NS of replay.launch.xml)')

    def _now(self):
        """The time the timeline runs on, s: monotonic, or the graph's /clock when followed."""
        if self.graph_clock_sub is None:
            return time.monotonic()
        return self.graph_clock_s if self.graph_clock_s is not None else 0.0

    def _on_graph_clock(self, msg):
        self.graph_clock_s = conversions.time_to_ns(msg.clock) * 1e-9

    def _wait(self, lane, seconds):
        """Sleep ``seconds``; following /clock, wait for the next /clock instead."""
        if lane is None:
            time.sleep(max(0.0, seconds))
            return
        for sub, message in lane.take([self.graph_clock_sub], SERVICE_PERIOD) or ():
            sub.callback(message)

    def _apply_config(self, cfg):
        if cfg.rate != self.timeline.rate:
            self.timeline.set_rate(cfg.rate, self._now())

    def _on_pause(self, request, response):
        self.timeline.pause(self._now())
        response.success = True
        response.message = 'paused'
        return response

    def _on_resume(self, request, response):
        self.timeline.resume(self._now())
        response.success = True
        response.message = 'playing'
        return response

    def play(self):
        """Play the bag (again while ``loop``) until its end or shutdown."""
        guard_services(self)
        executor = SingleThreadedExecutor(context=self.context)
        executor.add_node(self)
        # A full garbage collection over everything loaded so far (modules, rclpy, the bag's
        # index) took 10-25 ms and made messages that late: exempt those objects from it.
        gc.freeze()
        lane = FastLane(self.context, 1) if self.graph_clock_sub is not None else None
        try:
            while lane is not None and self.graph_clock_s is None and running(self.context):
                executor.spin_once(timeout_sec=0.0)
                self._wait(lane, SERVICE_PERIOD)
            if lane is not None and self._now() > self.start_ns * 1e-9:
                self.get_logger().warn(
                    f'the /clock was at {self._now():.3f} s when the player joined, past the '
                    f'bag start ({self.start_ns * 1e-9:.3f} s): start the player before the '
                    'simulation, or the first messages go out late')
            while running(self.context):
                if not self._play_once(executor, lane):
                    self.get_logger().warn('nothing to play: no message of the selected '
                                           'topics in the time range')
                    return
                if not (self.parameters.config.loop and running(self.context)):
                    return
                self.timeline.restart(self.start_ns, self._now())
        finally:
            # Tear down in a fixed order rather than at garbage collection (see the recorder).
            executor.remove_node(self)
            executor.shutdown(timeout_sec=0.0)
            if lane is not None:
                lane.destroy()

    def await_delivery(self):
        """Wait for reliable subscribers to acknowledge what was played, as far as they do.

        Exiting right after the last publish lost that message now and then.
        """
        for pub in self.publishers_by_topic.values():
            pub.wait_for_all_acked(Duration(seconds=DELIVERY_TIMEOUT))

    def _play_once(self, executor, lane):
        """Play from start_offset to the end or duration; False if there was nothing."""
        timeline = self.timeline
        publishers = self.publishers_by_topic
        period = 1.0 / self.parameters.config.clock if self.clock_pub else math.inf
        messages = self.reader.messages(topics=list(publishers), start_ns=self.start_ns,
                                        stop_ns=self.stop_ns)
        msg = next(messages, None)
        if msg is None:
            return False
        cpu0 = time.process_time()
        count = 0
        worst = 0.0
        # Where lateness can come from, s: inside publish() (a reliable writer may block),
        # serving the services, waking up late from a sleep (the CPU busy elsewhere).
        longest_publish = longest_spin = longest_oversleep = 0.0
        lateness_bins = [0] * LATENESS_BINS
        now = self._now()
        started = None
        next_clock = now if self.clock_pub else math.inf
        next_service = time.monotonic()   # services run on the wall clock, /clock or not
        while msg is not None and running(self.context):
            now = self._now()
            due = timeline.due(msg.log_time)
            if now >= due:
                before = time.monotonic()
                publishers[msg.topic].publish(msg.data)
                took = time.monotonic() - before
                if took > longest_publish:
                    longest_publish = took
                lateness = now - due
                if started is None:
                    started = now
                count += 1
                lateness_bins[min(LATENESS_BINS - 1, int(lateness / LATENESS_BIN))] += 1
                if lateness > worst:
                    worst = lateness
                msg = next(messages, None)
                continue
            if now >= next_clock:
                self.clock_pub.publish(ClockMsg(clock=conversions.time_from_ns(
                    timeline.bag_time(now))))
                next_clock = max(next_clock + period, now)
                continue
            wall = time.monotonic()
            if wall >= next_service and (due - now > SERVICE_GUARD
                                         or wall >= next_service + SERVICE_MAX_DELAY):
                executor.spin_once(timeout_sec=0.0)
                next_service = time.monotonic()
                longest_spin = max(longest_spin, next_service - wall)
                next_service += SERVICE_PERIOD
                continue
            wake = min(due, next_clock,
                       now + next_service - wall if due - now > SERVICE_GUARD else due)
            asleep = min(wake, now + SERVICE_PERIOD) - now
            before = time.monotonic()
            self._wait(lane, asleep)
            longest_oversleep = max(longest_oversleep, time.monotonic() - before - asleep)
        self.played += count
        self.get_logger().get_child('bag').info(
            f'played {count} messages in {self._now() - (started or now):.3f} s; '
            f'lateness p50 <= {_quantile(lateness_bins, 0.5):.1f} ms, p99 <= '
            f'{_quantile(lateness_bins, 0.99):.1f} ms, worst {worst * 1e3:.2f} ms (longest '
            f'publish {longest_publish * 1e3:.2f} ms, service spin {longest_spin * 1e3:.2f} ms, '
            f'oversleep {longest_oversleep * 1e3:.2f} ms); CPU '
            f'{time.process_time() - cpu0:.2f} s')
        return True


def _quantile(bins, q):
    """The upper edge (ms) of the histogram bin holding quantile ``q``."""
    total = sum(bins)
    seen = 0
    for i, n in enumerate(bins):
        seen += n
        if seen >= q * total:
            return (i + 1) * LATENESS_BIN * 1e3
    return len(bins) * LATENESS_BIN * 1e3


def _reduce_timer_slack():
    """Ask Linux to wake the thread within 1 us of its sleeps rather than 50 us."""
    try:
        import ctypes
        ctypes.CDLL(None).prctl(29, 1000, 0, 0, 0)  # PR_SET_TIMERSLACK, ns
    except (OSError, AttributeError):
        pass


def _play(node):
    _reduce_timer_slack()
    node.play()
    if not stop_requested():
        node.await_delivery()


def main(args=None):
    run_node('bag_player', BagPlayerNode, _play, on_exit=lambda node: node.reader.close(),
             args=args)


if __name__ == '__main__':
    main()
