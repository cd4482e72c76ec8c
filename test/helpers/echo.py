"""Republishes every message of the given types from <topic> to <topic>/echo.

    python echo.py TOPIC=pkg/msg/Type [TOPIC=pkg/msg/Type ...]

Prints 'ready' once its subscriptions exist. Used to check that messages cross processes
intact.
"""

import importlib
import sys

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node


def message_type(name):
    package, _, type_name = name.split('/')
    return getattr(importlib.import_module(f'{package}.msg'), type_name)


def main():
    rclpy.init()
    node = Node('echo')
    keep = []
    for arg in sys.argv[1:]:
        topic, type_name = arg.split('=')
        msg_type = message_type(type_name)
        pub = node.create_publisher(msg_type, topic + '/echo', 10)
        keep.append(node.create_subscription(msg_type, topic, pub.publish, 10))
    print('ready', flush=True)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
