"""Bags in the rosbag2 MCAP layout, written and read as raw CDR bytes, without ROS.

The writer produces what ``ros2 bag`` (Jazzy), rosbags and Foxglove read: an MCAP file with
profile ``ros2``, one ``ros2msg`` schema per type (the ``.msg`` text, then each dependency
after a line of ``=`` and ``MSG: pkg/Type``), ``cdr`` channels whose metadata holds the offered
QoS profiles (rosbag2 v9 YAML) and the type hash, chunks, a statistics record, and a
``metadata.yaml`` (version 9) beside the files of the bag directory.

The writer is crash-safe: after a SIGKILL every committed chunk still reads (`bag_writer`).

Times are integer nanoseconds (log time = receive time) unless a name says otherwise.
"""

# The pieces live in their own modules; this one names what the rest of the stack uses.
from bowden_servo_ros.core.bags.bag_format import (  # noqa: F401
    COMPRESSIONS, DEFINITION_SEPARATOR, DURATION_INFINITE, message_definition, msg_dependencies,
    msg_file_reader, namespaces_holding, normalize_type_name, parse_qos_overrides, parse_remaps,
    playback_qos, QosProfile, qos_profiles_from_yaml, qos_profiles_to_yaml, recording_qos,
    TopicSelection,
)
from bowden_servo_ros.core.bags.bag_reader import (  # noqa: F401
    BagMessage, BagReader, BagTopic, PlaybackTimeline, repair,
)
from bowden_servo_ros.core.bags.bag_writer import (  # noqa: F401
    BagWriter, BagWriterConfig, reindex, ReindexedFile, TopicInfo,
)

__all__ = ['BagMessage', 'BagReader', 'BagTopic', 'BagWriter', 'BagWriterConfig',
           'PlaybackTimeline', 'QosProfile', 'TopicInfo', 'TopicSelection',
           'message_definition', 'msg_file_reader', 'namespaces_holding', 'normalize_type_name',
           'parse_qos_overrides', 'parse_remaps', 'playback_qos', 'qos_profiles_from_yaml',
           'qos_profiles_to_yaml', 'recording_qos', 'reindex', 'ReindexedFile', 'repair']
