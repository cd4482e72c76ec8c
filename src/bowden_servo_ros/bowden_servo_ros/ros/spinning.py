"""Spinning a node with a fixed-rate tick and fast subscriptions, on one thread.

At 200 Hz rclpy's own machinery costs more than the work: an empty 200 Hz timer took 5% of a
core here, and every message woke an executor that rebuilt its wait set (about 6% for one
200 Hz subscription); a second thread for the tick fought the executor for the GIL (p99 period
jitter 9 ms). So `spin_ticked` waits itself, on a small wait set of just the fast
subscriptions, calls the tick at absolute deadlines, and lets the executor serve everything
else (parameter services, slow timers) at ``service_period``.
"""

from contextlib import ExitStack
import time

from rcl_interfaces.msg import SetParametersResult
from rclpy.exceptions import InvalidHandle
from rclpy.executors import SingleThreadedExecutor
# The wait set is rclpy's own (rclpy.wait_for_message uses it the same way).
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

from bowden_servo_ros.ros.node_main import running


class TickStatistics:
    """Counts of a ticked spin, for diagnostics."""

    def __init__(self):
        self.ticks = 0
        self.overruns = 0


class FastLane:
    """A wait set of a few subscriptions whose messages are taken at once, not by an executor.

    No SIGINT guard condition: the callers wait in bounded steps, after which they see
    `stop_requested` (the signal handler of run_node).
    """

    def __init__(self, context, capacity):
        self.context = context
        self._wait_set = _rclpy.WaitSet(capacity, 0, 0, 0, 0, 0, context.handle)

    def take(self, subscriptions, timeout_s):
        """Wait up to ``timeout_s`` for messages; [(subscription, message)], None on shutdown.

        The handles are held, as rclpy's executor holds them. Under `run_node` no other thread
        shuts the context down (a signal only sets `stop_requested`), so this and the except
        clause are guards for a caller that does: a shutdown in between then ends the wait like
        context.ok() would (rclpy raises any of these; seen before run_node took the signals
        over, a RuntimeError from take_message of the /clock subscription).
        """
        context = self.context
        wait_set = self._wait_set
        try:
            with ExitStack() as held:
                held.enter_context(context.handle)
                for sub in subscriptions:
                    held.enter_context(sub.handle)
                wait_set.clear_entities()
                for sub in subscriptions:
                    wait_set.add_subscription(sub.handle)
                wait_set.wait(max(0, int(1e9 * timeout_s)))
                ready = wait_set.get_ready_entities('subscription')
            taken = []
            for sub in subscriptions:
                if sub.handle.pointer in ready:
                    with sub.handle:
                        message = sub.handle.take_message(sub.msg_type, sub.raw)
                    if message is not None:
                        taken.append((sub, message[0]))
            return taken
        except (InvalidHandle, _rclpy.RCLError, RuntimeError):
            if context.ok():
                raise
            return None

    def destroy(self):
        self._wait_set.destroy_when_not_in_use()


def guard_services(node):
    """Wrap every service callback of ``node`` so that no request can end the node.

    A callback that raises would end the spin: rclpy's own parameter service raises
    ValueError for a ParameterValue of a type it does not know (``type: 99``). The request is
    answered instead with the response refusing it (every parameter of a SetParameters
    request refused with the reason; ``success`` false where the response has it), and the
    error is logged. Call it once the node has created its services.
    """
    logger = node.get_logger()
    for srv in node.services:
        if not getattr(srv.callback, 'guarded', False):
            srv.callback = _guarded(srv, srv.callback, logger)


def _guarded(srv, callback, logger):
    def guarded(request, response):
        try:
            return callback(request, response)
        except Exception as error:  # noqa: B902 - a request must not end the node
            reason = f'request refused: {type(error).__name__}: {error}'
            logger.error(f'{srv.srv_name}: {reason}')
            return _refusal(srv.srv_type.Response(), request, reason)
    guarded.guarded = True
    return guarded


def _refusal(response, request, reason):
    if hasattr(response, 'results') and hasattr(request, 'parameters'):
        response.results = [SetParametersResult(successful=False, reason=reason)
                            for _ in request.parameters]
    elif isinstance(getattr(response, 'result', None), SetParametersResult):
        response.result = SetParametersResult(successful=False, reason=reason)
    if hasattr(response, 'success'):
        response.success = False
    if hasattr(response, 'message'):
        response.message = reason
    return response


def spin_ticked(node, period, tick, fast_subscriptions=(), service_period=0.05,
                statistics=None, until=None):
    """Spin ``node``, calling ``tick()`` every ``period`` s of the monotonic clock.

    Messages of ``fast_subscriptions`` are taken as soon as they arrive and handed to the
    subscriptions' own callbacks. Deadlines are absolute (start + k * period), so the mean rate
    is exact; after an overrun of more than a whole period the missed ticks are skipped. The
    spin also ends once ``until()`` is true (checked after every tick and message).
    """
    context = node.context
    guard_services(node)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    statistics = statistics or TickStatistics()
    lane = FastLane(context, len(fast_subscriptions) + 1)
    try:
        now = time.monotonic()
        deadline = now
        next_service = now
        while running(context) and not (until is not None and until()):
            now = time.monotonic()
            if now >= deadline:
                tick()
                statistics.ticks += 1
                deadline += period
                if deadline < now - period:
                    statistics.overruns += 1
                    deadline = now
                continue
            if now >= next_service:
                executor.spin_once(timeout_sec=0.0)
                next_service = now + service_period
                continue
            # Under use_sim_time the node's /clock subscription must keep up too, or every
            # stamp the node takes lags the simulation.
            clock_sub = getattr(node._time_source, '_clock_sub', None)
            fast = list(fast_subscriptions) + ([clock_sub] if clock_sub is not None else [])
            if not fast:
                # Nothing to wait on: a sleep took a quarter of the CPU of an empty wait set's
                # wait (35 vs 140 us here; the estimator node ticks at 50 Hz).
                time.sleep(min(deadline, next_service) - now)
                continue
            taken = lane.take(fast, min(deadline, next_service) - now)
            if taken is None:
                break
            for sub, message in taken:
                sub.callback(message)
    finally:
        # Tear down in a fixed order rather than at garbage collection: rclpy objects
        # destroyed from __del__ after a signal crashed the process now and then.
        executor.remove_node(node)
        executor.shutdown(timeout_sec=0.0)
        lane.destroy()
