"""Who may talk to the servo: every node's topics and services, per servo namespace.

The table the SROS2 access-control policy is made from (``tools/security_policy.py``,
``config/security/``); ``test/test_security_policy.py`` holds it to the endpoints the real
nodes create. Names follow ROS 2's rules, as sros2's policy format reads them: ``/x`` is
absolute, ``~/x`` is private to the node (``<ns>/<node>/x``), anything else is relative to the
servo's namespace. An interface with a ``when`` exists only in that configuration; the policy
grants it anyway, so that one set of keys serves every configuration the launch files offer.
"""

from dataclasses import dataclass
import re

from bowden_servo_ros.core.errors import ParameterError

PUBLISH, SUBSCRIBE, REPLY, REQUEST = 'publish', 'subscribe', 'reply', 'request'
KINDS = (PUBLISH, SUBSCRIBE, REPLY, REQUEST)
# Topics or services, for the policy's <topics>/<services> elements.
TOPIC_KINDS = (PUBLISH, SUBSCRIBE)
SERVICE_KINDS = (REPLY, REQUEST)

# The stack's topics (README, "The topic contract"): what bag_recorder records by default and
# what bag_player therefore plays from a bag of the stack.
STACK_TOPICS = ('joint_command', 'joint_trajectory', 'joint_states', 'servo/heater_command',
                'servo/state', 'servo/estimate', 'controller/state', 'simulator/truth',
                '/diagnostics')

# The enclave every node's keys live under: <root><namespace>/<node>.
ENCLAVE_ROOT = '/bowden_servo'


@dataclass(frozen=True)
class Interface:
    """One endpoint: a topic published or subscribed, a service served (reply) or called."""

    kind: str           # PUBLISH, SUBSCRIBE, REPLY or REQUEST
    name: str           # relative, ~/private or /absolute
    when: str = ''      # the configuration that creates it; '' = always


def _all(kind, names, when=''):
    return tuple(Interface(kind, name, when) for name in names)


# Every rclpy node: its log, its parameter events and its parameter and type services (Jazzy's
# rcl serves ~/get_type_description on every node).
NODE_BASICS = (
    _all(PUBLISH, ('/rosout', '/parameter_events'))
    + _all(REPLY, ('~/describe_parameters', '~/get_parameter_types', '~/get_parameters',
                   '~/list_parameters', '~/set_parameters', '~/set_parameters_atomically',
                   '~/get_type_description')))
# A managed (lifecycle) node: its state machine's services and transition events.
LIFECYCLE = (
    _all(PUBLISH, ('~/transition_event',))
    + _all(REPLY, ('~/change_state', '~/get_state', '~/get_available_states',
                   '~/get_available_transitions', '~/get_transition_graph')))
SIM_TIME = Interface(SUBSCRIBE, '/clock', 'use_sim_time')

# Each node's own interfaces, beyond NODE_BASICS (and LIFECYCLE for managed nodes).
NODES = {
    'simulator': (
        _all(PUBLISH, ('joint_states', 'servo/state', '/diagnostics'))
        + (Interface(PUBLISH, 'simulator/truth', 'publish_truth'),
           Interface(PUBLISH, '/clock', 'publish_clock or time_scale != 1'),
           Interface(SUBSCRIBE, 'servo/heater_command'))),
    'controller': (
        _all(PUBLISH, ('servo/heater_command', 'controller/state', '/diagnostics'))
        + _all(SUBSCRIBE, ('joint_states', 'joint_command', 'servo/state', 'joint_trajectory'))
        + (SIM_TIME, Interface(REPLY, '~/enable'))),
    'hardware_interface': (
        _all(PUBLISH, ('joint_states', 'servo/state'), 'configured')
        + (Interface(PUBLISH, '/diagnostics'), Interface(SUBSCRIBE, 'servo/heater_command'),
           SIM_TIME)),
    'bag_recorder': (
        _all(SUBSCRIBE, STACK_TOPICS, 'the topic is published (default topics)')
        + (SIM_TIME,) + _all(REPLY, ('~/pause', '~/resume', '~/split'))),
    'bag_player': (
        _all(PUBLISH, STACK_TOPICS, 'the bag holds the topic')
        + (Interface(PUBLISH, '/clock', 'clock > 0'),
           Interface(SUBSCRIBE, '/clock', 'follow_clock'))
        + _all(REPLY, ('~/pause', '~/resume'))),
    'excite': (
        _all(PUBLISH, ('servo/heater_command', '/diagnostics'))
        + _all(SUBSCRIBE, ('joint_states', 'servo/state', 'simulator/truth')) + (SIM_TIME,)),
    'estimator': (
        _all(PUBLISH, ('servo/estimate', '/diagnostics'))
        + (Interface(SUBSCRIBE, 'servo/state'), SIM_TIME)),
}
MANAGED_NODES = frozenset({'hardware_interface'})
# The nodes of a servo in use. The player (it may publish every topic it plays,
# servo/heater_command included) and the identification experiment (it drives the heater open
# loop) get keys of their own, in the replay policy, so a production keystore can leave them out.
SERVO_NODES = ('simulator', 'controller', 'hardware_interface', 'bag_recorder', 'estimator')
REPLAY_NODES = ('bag_player', 'excite')

_NAMESPACE = re.compile(r'^(/|(/[A-Za-z_][A-Za-z0-9_]*)+)$')
_TOPIC = re.compile(r'^(~/|/)?[A-Za-z_][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)*$')


def check_namespace(namespace, what='namespace'):
    """Return ``namespace`` if it is an absolute ROS namespace, else raise ParameterError."""
    if not isinstance(namespace, str) or not _NAMESPACE.match(namespace):
        raise ParameterError(what, namespace, 'must be an absolute ROS namespace such as '
                             "'/' or '/left_gripper' (letters, digits, _, no trailing /)")
    return namespace


def check_topic(name):
    """Return ``name`` if it is a valid relative, private or absolute topic name."""
    if not isinstance(name, str) or not _TOPIC.match(name):
        raise ParameterError('topic', name, 'must be a ROS topic name such as joint_command '
                             'or /diagnostics')
    return name


def resolve(name, namespace, node):
    """The fully qualified name of ``name`` for ``node`` in ``namespace`` (ROS 2 rules)."""
    prefix = '' if namespace == '/' else namespace
    if name.startswith('/'):
        return name
    if name.startswith('~/'):
        return f'{prefix}/{node}/{name[2:]}'
    return f'{prefix}/{name}'


def enclave(namespace, node, root=ENCLAVE_ROOT):
    """The enclave of ``node`` in ``namespace``: ``<root><namespace>/<node>``."""
    check_namespace(root, 'enclave_root')
    check_namespace(namespace)
    base = root.rstrip('/') + ('' if namespace == '/' else namespace)
    return f'{base}/{node}'


def interfaces(node, player_topics=None):
    """Every interface of ``node``, NODE_BASICS (and LIFECYCLE) included.

    ``player_topics`` narrows what bag_player may publish (for example only joint_command, as
    the replay launch file plays); None = STACK_TOPICS.
    """
    if node not in NODES:
        raise ParameterError('node', node, f'is not a node of the stack ({", ".join(NODES)})')
    own = NODES[node]
    if node == 'bag_player' and player_topics is not None:
        played = tuple(check_topic(t) for t in player_topics)
        own = (_all(PUBLISH, played, 'the bag holds the topic')
               + tuple(i for i in own if not (i.kind == PUBLISH and i.name in STACK_TOPICS)))
    return NODE_BASICS + (LIFECYCLE if node in MANAGED_NODES else ()) + own


def granted(node, namespace, player_topics=None):
    """{kind: frozenset of fully qualified names} that ``node`` in ``namespace`` may use."""
    check_namespace(namespace)
    names = {kind: set() for kind in KINDS}
    for item in interfaces(node, player_topics):
        names[item.kind].add(resolve(item.name, namespace, node))
    return {kind: frozenset(found) for kind, found in names.items()}
