"""The ROS side of recording a topic: its message class, type hash and QoS as a bag wants them.

Shared by the `bag_recorder` node and the nodes that record what they exchange themselves
(`excite`). `topic_info` builds the `bag.TopicInfo` of a topic with its schema text.
"""

import importlib
import json
import pathlib

from ament_index_python.packages import get_package_share_directory, PackageNotFoundError

from bowden_servo_ros.core.bags import bag
from bowden_servo_ros.core.errors import BagError


def message_class(type_name):
    """The Python class of 'pkg/msg/Type'; BagError if it is not installed."""
    pkg, kind, name = bag.normalize_type_name(type_name).split('/')
    try:
        return getattr(importlib.import_module(f'{pkg}.{kind}'), name)
    except (ImportError, AttributeError) as error:
        raise BagError(f'message type {type_name} is not installed: {error}') from None


def type_hash_from_share(type_name):
    """The RIHS01 hash of a type from share/<pkg>/msg/<Type>.json ('' if not there)."""
    pkg, _, name = bag.normalize_type_name(type_name).split('/')
    try:
        path = pathlib.Path(get_package_share_directory(pkg)) / 'msg' / f'{name}.json'
        for entry in json.loads(path.read_text())['type_hashes']:
            if entry['type_name'] == type_name:
                return entry['hash_string']
    except (PackageNotFoundError, OSError, ValueError, KeyError, TypeError):
        pass
    return ''


def _duration(d):
    ns = d.nanoseconds
    return (ns // 1_000_000_000, ns % 1_000_000_000)


def qos_from_rclpy(profile):
    """Convert an rclpy QoSProfile (an offer as the graph reports it) to a bag.QosProfile."""
    return bag.QosProfile(
        history=profile.history.name.lower(), depth=profile.depth,
        reliability=profile.reliability.name.lower(),
        durability=profile.durability.name.lower(),
        deadline=_duration(profile.deadline), lifespan=_duration(profile.lifespan),
        liveliness=profile.liveliness.name.lower(),
        liveliness_lease_duration=_duration(profile.liveliness_lease_duration),
        avoid_ros_namespace_conventions=profile.avoid_ros_namespace_conventions)


_read_msg = bag.msg_file_reader(get_package_share_directory)


def topic_info(name, type_name, offers):
    """`bag.TopicInfo` of topic ``name`` (fully qualified) of ``type_name`` ('pkg/msg/Type'),
    offered with the rclpy QoS profiles ``offers``; the schema text from the ament index."""
    return bag.TopicInfo(name, type_name, tuple(qos_from_rclpy(q) for q in offers),
                         type_hash_from_share(type_name),
                         bag.message_definition(type_name, _read_msg))
