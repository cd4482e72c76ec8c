"""The one ``main()`` of the stack's nodes: init, spin, log typed errors, exit safe."""

import rclpy
from rclpy.executors import ExternalShutdownException

from bowden_servo_ros.core.errors import BowdenServoError


def run_node(name, make_node, spin, on_exit=None, args=None):
    """Create a node with ``make_node()``, ``spin(node)`` it, and always call ``on_exit(node)``.

    ``on_exit`` commands the safe state (heater off) before the node is destroyed. Only the
    shutdown exceptions end the spin quietly; a `BowdenServoError` is logged as fatal and the
    process exits with status 1.
    """
    rclpy.init(args=args)
    logger = rclpy.logging.get_logger(name)
    node = None
    failed = False
    try:
        node = make_node()
        spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except BowdenServoError as error:
        logger.fatal(str(error))
        failed = True
    finally:
        if node is not None:
            if on_exit is not None:
                try:
                    on_exit(node)
                except BowdenServoError as error:
                    logger.fatal(f'on the way out: {error}')
                    failed = True
            node.destroy_node()
        rclpy.try_shutdown()
    if failed:
        raise SystemExit(1)
