"""What a rosbag2 MCAP bag holds, shared by the writer and the reader (`core.bags.bag`).

The names and versions of the layout, the QoS profiles of the channel metadata (rosbag2 v9
YAML), ``ros2msg`` message definitions, topic selection and remapping, and the MCAP records
that end a file whose summary is not written yet.
"""

from dataclasses import dataclass, replace
import pathlib
import re
import struct

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import DataEnd, Footer
from mcap.writer import CompressionType, MCAP0_MAGIC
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
LIBRARY = 'bowden_servo bag writer'
NS_PER_S = 1_000_000_000
# Shortest time between two rewrites of metadata.yaml for new counts, s.
METADATA_PERIOD = 1.0
# RMW_DURATION_INFINITE, as the graph reports "no deadline" and rosbag2 writes it: (s, ns).
DURATION_INFINITE = (9223372036, 854775807)
# Message record overhead inside a chunk: opcode, length, channel, sequence, two times (bytes).
MESSAGE_OVERHEAD = 1 + 8 + 2 + 4 + 8 + 8
MESSAGE_FIELDS = struct.Struct('<HIQQ')
RECORD_HEAD = struct.Struct('<BQ')
CHUNK_HEAD = struct.Struct('<QQQI')


# libyaml's emitter where PyYAML has it: metadata.yaml is rewritten on every new topic and
# file, and the pure-Python emitter took longer for ten topics than writing 100 k messages.
_DUMPER = getattr(yaml, 'CSafeDumper', yaml.SafeDumper)


def dump_yaml(data, **options):
    """``yaml.safe_dump`` of ``data`` in the given key order, with libyaml if available."""
    return yaml.dump(data, Dumper=_DUMPER, sort_keys=False, **options)


def bag_os_error(action, path, error):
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
    return dump_yaml([p.to_dict() for p in profiles], default_flow_style=False).strip()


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


def namespaces_holding(topics, relative_names=()):
    """The namespaces in which fully qualified ``topics`` hold any of ``relative_names``.

    E.g. ('/left/joint_command', '/right/joint_command'), ('joint_command',) ->
    ['/left', '/right']; with no relative names, the namespace of every topic. For a player
    that finds nothing to play in its own namespace, to say where the bag's topics are.
    """
    found = set()
    for topic in topics:
        for name in relative_names or (topic.rsplit('/', 1)[-1],):
            if topic.endswith('/' + name.strip('/')):
                found.add(topic[:-len(name.strip('/')) - 1] or '/')
    return sorted(found)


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


# -- The end of a file whose summary is not written yet ------------------------------------


def provisional_end():
    """DataEnd, a Footer that points at no summary, and the closing magic."""
    builder = RecordBuilder()
    DataEnd(data_section_crc=0).write(builder)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(builder)
    return builder.end() + MCAP0_MAGIC


PROVISIONAL_END = provisional_end()
FOOTER_SIZE = 1 + 8 + 20
FOOTER_HEAD = RECORD_HEAD.pack(Opcode.FOOTER, 20)
