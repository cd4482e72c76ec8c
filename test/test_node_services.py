"""No request on any service ends the controller or the simulator (issue 10, part 2).

Every parameter gets every kind of bad value (not finite, huge, of the wrong type, malformed),
one at a time and atomically; ~/enable is called over and over; unknown names are asked for.
The node answers each request and goes on publishing.
"""

import math

from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import Parameter as ParameterMsg, ParameterType, ParameterValue
from rcl_interfaces.srv import (DescribeParameters, GetParameters, ListParameters,
                                SetParameters, SetParametersAtomically)
from rclpy.qos import qos_profile_sensor_data
import pytest
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool

from conftest import executable, TOP
from helpers.ros_params import call_service, RETRY_PERIOD

NS = '/svc_test'

BAD_VALUES = [
    ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=math.nan),
    ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=math.inf),
    ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=-math.inf),
    ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=1e308),
    ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=-1e308),
    ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=2 ** 63 - 1),
    ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=-2 ** 63),
    ParameterValue(type=ParameterType.PARAMETER_STRING, string_value='x' * 10_000),
    ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=''),
    ParameterValue(type=ParameterType.PARAMETER_BOOL, bool_value=True),
    ParameterValue(type=ParameterType.PARAMETER_DOUBLE_ARRAY, double_array_value=[1.0, 2.0]),
    ParameterValue(type=ParameterType.PARAMETER_NOT_SET),
]


class Client:
    def __init__(self, ros, node, name):
        self.ros, self.node, self.name = ros, node, name

    def call(self, srv_type, service, request):
        # Sent again until answered (a response can be lost to discovery; every request of
        # these tests is idempotent: refused values are refused again).
        return call_service(self.ros, self.node, srv_type, f'{NS}/{self.name}/{service}',
                            request, timeout=30)


def hammer_parameters(client, process_handle):
    names = client.call(ListParameters, 'list_parameters', ListParameters.Request()).result.names
    assert len(names) > 20
    for value in BAD_VALUES:
        request = SetParameters.Request(parameters=[ParameterMsg(name=n, value=value)
                                                    for n in names])
        results = client.call(SetParameters, 'set_parameters', request).results
        assert len(results) == len(names)
        assert process_handle.popen.poll() is None, process_handle.output()
        accepted = [n for n, r in zip(names, results) if r.successful]
        # Only values that are sound for a parameter may pass (a bool for a bool ...).
        assert not accepted or value.type in (ParameterType.PARAMETER_BOOL,
                                              ParameterType.PARAMETER_STRING,
                                              ParameterType.PARAMETER_INTEGER), (value, accepted)
        atomically = client.call(SetParametersAtomically, 'set_parameters_atomically',
                                 SetParametersAtomically.Request(parameters=request.parameters))
        assert not atomically.result.successful
    unknown = ['no.such.parameter', '', '..', 'x' * 1000]
    client.call(GetParameters, 'get_parameters', GetParameters.Request(names=unknown))
    client.call(DescribeParameters, 'describe_parameters',
                DescribeParameters.Request(names=unknown))
    result = client.call(SetParameters, 'set_parameters', SetParameters.Request(parameters=[
        ParameterMsg(name=n, value=BAD_VALUES[0]) for n in unknown])).results
    # (rclpy answers success for the empty name and changes nothing)
    assert not any(r.successful for n, r in zip(unknown, result) if n), result
    assert process_handle.popen.poll() is None, process_handle.output()


@pytest.mark.parametrize('node', ['controller', 'simulator'])
def test_no_parameter_request_ends_the_node(ros, process, node):
    proc = process([executable(node), '--ros-args', '--params-file',
                    TOP / f'config/{node}.yaml', '-r', f'__ns:={NS}'])
    test_node = ros.node(f'{node}_hammer')
    client = Client(ros, test_node, node)
    hammer_parameters(client, proc)
    # A bool True is a sound value, and use_sim_time took it: back to the wall clock.
    result = client.call(SetParameters, 'set_parameters', SetParameters.Request(parameters=[
        ParameterMsg(name='use_sim_time', value=ParameterValue(
            type=ParameterType.PARAMETER_BOOL, bool_value=False))])).results[0]
    assert result.successful, result.reason
    # Alive and at work: the simulator's joint_states, the controller's diagnostics.
    seen = []
    if node == 'simulator':
        test_node.create_subscription(JointState, f'{NS}/joint_states', seen.append,
                                      qos_profile_sensor_data)
    else:
        test_node.create_subscription(DiagnosticArray, '/diagnostics', seen.append, 10)
    assert ros.spin_until(lambda: len(seen) > 2, 20), proc.output()
    assert proc.popen.poll() is None
    assert 'Traceback' not in proc.output(), proc.output()
    assert proc.stop() == 0, proc.output()


def test_enable_requests_over_and_over_leave_the_controller_running(ros, process):
    ctl = process([executable('controller'), '--ros-args', '--params-file',
                   TOP / 'config/controller.yaml', '-r', f'__ns:={NS}'])
    node = ros.node('enable_hammer')
    enable = node.create_client(SetBool, f'{NS}/controller/enable')
    assert ros.spin_until(enable.service_is_ready, 30), ctl.output()
    # Until a first answer comes, a response may be lost to discovery (helpers/ros_params.py):
    # the first request is sent again until answered; from then on the path stands.
    for _ in range(10):
        future = enable.call_async(SetBool.Request(data=True))
        if ros.spin_until(future.done, RETRY_PERIOD):
            break
        enable.remove_pending_request(future)
    assert future.done() and future.result().success, ctl.output()
    # One after the other: the service's queue keeps the last 10 requests, as DDS does.
    for k in range(60):
        future = enable.call_async(SetBool.Request(data=k % 3 != 0))
        assert ros.spin_until(future.done, 10), k
        assert future.result().success
    assert future.result().message == 'enabled'
    assert ctl.popen.poll() is None and 'Traceback' not in ctl.output(), ctl.output()
    assert ctl.stop() == 0, ctl.output()


@pytest.mark.parametrize('node', ['controller', 'simulator'])
def test_a_parameter_value_of_no_known_type_does_not_end_the_node(ros, process, node):
    # rclpy's parameter service raises ValueError for it out of the spin; ros.spinning guards.
    proc = process([executable(node), '--ros-args', '--params-file',
                    TOP / f'config/{node}.yaml', '-r', f'__ns:={NS}'])
    client = Client(ros, ros.node(f'{node}_type_probe'), node)
    request = SetParameters.Request(parameters=[ParameterMsg(
        name='diagnostics_period', value=ParameterValue(type=99))])
    set_client = client.node.create_client(SetParameters, f'{NS}/{node}/set_parameters')
    assert ros.spin_until(set_client.service_is_ready, 30), proc.output()
    future = set_client.call_async(request)
    ros.spin_until(lambda: future.done() or proc.popen.poll() is not None, 10)
    assert proc.popen.poll() is None, proc.output()[-600:]
