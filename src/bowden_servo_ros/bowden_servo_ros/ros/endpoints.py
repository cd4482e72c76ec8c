"""Publishers and subscriptions without rclpy's default QoS-event handlers.

rclpy adds an incompatible-QoS event handler to every endpoint, and the executor rebuilds its
wait set with all of them on every callback: at 200 Hz that doubled a node's CPU time. The
stack's endpoints use fixed, documented QoS (README, topic contract), so the handlers go.
"""

from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

# joint_states is offered reliable: a reliable writer matches both a default (reliable)
# reader, as robot_state_publisher creates, and a sensor-data (best effort) one; a best-effort
# writer matches only the latter. Keep-last never blocks the writer on a slow reader.
JOINT_STATES_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                              reliability=ReliabilityPolicy.RELIABLE,
                              durability=DurabilityPolicy.VOLATILE)


def publisher(node, msg_type, topic, qos):
    return node.create_publisher(msg_type, topic, qos,
                                 event_callbacks=PublisherEventCallbacks(
                                     use_default_callbacks=False))


def subscription(node, msg_type, topic, callback, qos, raw=False):
    return node.create_subscription(msg_type, topic, callback, qos, raw=raw,
                                    event_callbacks=SubscriptionEventCallbacks(
                                        use_default_callbacks=False))
