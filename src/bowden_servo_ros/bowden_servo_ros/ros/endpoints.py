"""Publishers and subscriptions without rclpy's default QoS-event handlers.

rclpy adds an incompatible-QoS event handler to every endpoint, and the executor rebuilds its
wait set with all of them on every callback: at 200 Hz that doubled a node's CPU time. The
stack's endpoints use fixed, documented QoS (README, topic contract), so the handlers go.
"""

from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks


def publisher(node, msg_type, topic, qos):
    return node.create_publisher(msg_type, topic, qos,
                                 event_callbacks=PublisherEventCallbacks(
                                     use_default_callbacks=False))


def subscription(node, msg_type, topic, callback, qos, raw=False):
    return node.create_subscription(msg_type, topic, callback, qos, raw=raw,
                                    event_callbacks=SubscriptionEventCallbacks(
                                        use_default_callbacks=False))
