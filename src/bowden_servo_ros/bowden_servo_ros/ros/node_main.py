"""The one ``main()`` of the stack's nodes: init, spin, log typed errors, exit safe."""

import gc
import os
import signal
import threading

import rclpy
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.executors import ExternalShutdownException
from rclpy.signals import SignalHandlerOptions

from bowden_servo_ros.core.errors import BowdenServoError, ParameterError


_stop = threading.Event()


def stop_requested():
    """True once SIGINT or SIGTERM came: the stack's spins end at their next step."""
    return _stop.is_set()


def running(context):
    """Whether a spin loop on ``context`` goes on: the context is up and no stop was asked."""
    return context.ok() and not _stop.is_set()


def use_realtime_scheduling(priority, name='realtime_priority'):
    """Run every thread of this process (the middleware's too) under SCHED_FIFO ``priority``.

    0 leaves the scheduling as it is. On a busy machine an ordinary thread woke up to 195 ms
    late from a 50 ms sleep (a 2-core machine at load 6-9: a bag player's messages went out
    that late); under SCHED_FIFO the worst was 3.5 ms. Threads started later inherit it.
    Raises `ParameterError` if the process may not (it needs root, CAP_SYS_NICE or an rtprio
    limit, ulimit -r).
    """
    if not priority:
        return
    try:
        for tid in os.listdir('/proc/self/task'):
            os.sched_setscheduler(int(tid), os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        raise ParameterError(name, priority, 'SCHED_FIFO is not permitted: run as root, with '
                             'CAP_SYS_NICE or an rtprio limit (ulimit -r)') from None
    except ProcessLookupError:
        pass   # a thread that ended meanwhile


def _on_signal(signum, frame):
    # The first signal only asks: an exception raised at an arbitrary bytecode surfaced, for
    # one, as a RuntimeError out of rclpy's take_message. A second one does not wait.
    if _stop.is_set():
        raise KeyboardInterrupt(signal.Signals(signum).name)
    _stop.set()


def run_node(name, make_node, spin, on_exit=None, args=None):
    """Create a node with ``make_node()``, ``spin(node)`` it, and always call ``on_exit(node)``.

    ``on_exit`` commands the safe state (heater off) before the node is destroyed. Only the
    shutdown exceptions end the spin quietly; a `BowdenServoError` (a parameter refused at
    start-up among them) is logged as one fatal line and the process exits with status 1.

    SIGINT and SIGTERM are handled here, in the main thread, rather than by rclpy: rclpy's own
    handler shuts the context down from a thread of its own, racing this teardown (seen: a
    SIGSEGV destroying a publisher, a hang at exit), and it would leave ``on_exit`` a dead
    context to send the heater-off command on. A signal sets `stop_requested`; every spin of
    the stack waits in bounded steps and returns at the next one.
    """
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    previous = {sig: signal.signal(sig, _on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    logger = rclpy.logging.get_logger(name)
    node = None
    failed = False
    try:
        node = make_node()
        # What start-up made (modules, the node, its tables) lives as long as the process;
        # frozen, a full collection no longer walks it: 10-20 ms each time for a controller's
        # 38 000 objects (at load 6), a late control step whenever one came.
        gc.collect()
        gc.freeze()
        spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except BowdenServoError as error:
        logger.fatal(f'{error}; {name} stopped')
        failed = True
    except (InvalidParameterTypeException, InvalidParameterValueException) as error:
        # rclpy's own parameters (use_sim_time), declared in Node.__init__; the stack's own
        # are checked by ParameterTable and arrive above as a ParameterError.
        logger.fatal(f'{error}; {name} stopped')
        failed = True
    finally:
        # A second signal must not cut the way to the safe state short.
        for sig in previous:
            signal.signal(sig, signal.SIG_IGN)
        if node is not None:
            if on_exit is not None:
                try:
                    on_exit(node)
                except BowdenServoError as error:
                    logger.fatal(f'on the way out: {error}')
                    failed = True
            node.destroy_node()
        rclpy.try_shutdown()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if failed:
        raise SystemExit(1)
