"""Reading and setting a running node's parameters through its services, as ros2 param does."""

from rcl_interfaces.msg import ParameterType
from rcl_interfaces.srv import GetParameters, SetParameters
from rclpy.parameter import Parameter


# A service is "ready" once the server's request reader has matched the client; its response
# writer may match the client's reader a moment later, and a response sent before that is lost
# (seen once in CI: a bag_player's get_parameters never answered in 10 s). A request is
# therefore sent again every RETRY_PERIOD until one is answered; reads and sets are idempotent.
RETRY_PERIOD = 2.0


def call_service(ros, node, srv_type, service, request, timeout=20):
    """The response of ``service`` to ``request``, sent again every RETRY_PERIOD until one
    comes (AssertionError after ``timeout`` s); for idempotent requests only."""
    client = node.create_client(srv_type, service)
    try:
        assert ros.spin_until(client.service_is_ready, timeout), f'{service} not served'
        for _ in range(int(timeout / RETRY_PERIOD)):
            future = client.call_async(request)
            if ros.spin_until(future.done, RETRY_PERIOD):
                return future.result()
            client.remove_pending_request(future)
        raise AssertionError(f'{service} did not answer in {timeout} s')
    finally:
        node.destroy_client(client)


def get_parameters(ros, node, node_name, names):
    """{name: (ParameterType, value)} of ``node_name``'s parameters ``names``."""
    response = call_service(ros, node, GetParameters, f'{node_name}/get_parameters',
                     GetParameters.Request(names=list(names)))
    values = {}
    for name, value in zip(names, response.values):
        values[name] = (value.type, Parameter.from_parameter_msg(
            _message(name, value)).value if value.type != ParameterType.PARAMETER_NOT_SET
            else None)
    return values


def _message(name, value):
    from rcl_interfaces.msg import Parameter as ParameterMsg
    return ParameterMsg(name=name, value=value)


def set_parameters(ros, node, node_name, **values):
    """Set ``node_name``'s parameters ('a__b' stands for 'a.b'); one SetParametersResult each."""
    parameters = [Parameter(k.replace('__', '.'), value=v).to_parameter_msg()
                  for k, v in values.items()]
    return call_service(ros, node, SetParameters, f'{node_name}/set_parameters',
                 SetParameters.Request(parameters=parameters)).results
