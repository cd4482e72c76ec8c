"""The SROS2 policy: its shape, who may command the heater, and the real nodes' endpoints.

SROS2 cannot run here (the PyPI Fast DDS is built without DDS security), so what is checked is
the policy itself. Each node is started as a real process in a namespace, in the
configuration that creates the most endpoints, with the ``--enclave`` the launch files pass;
its publishers, subscriptions, services and clients are read from the ROS graph and compared
with the policy parsed from the XML (xml.etree), with names resolved as sros2 resolves them.
Where sros2 is installed (a normal ROS 2 install) the files are also validated by its own
loader against its schema.
"""

import signal
import xml.etree.ElementTree as ET

import pytest
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

from bowden_servo_ros.core import contract
from bowden_servo_ros.core.errors import ParameterError
from bowden_servo_ros.tools import security_policy
from conftest import executable, TOP
from test_hardware_interface_node import start_emulator

POLICY = TOP / 'config/security/bowden_servo.policy.xml'
REPLAY_POLICY = TOP / 'config/security/bowden_servo_replay.policy.xml'
SET_POLICY = TOP / 'config/security/bowden_servo_set.policy.xml'
SET_LAUNCH = TOP / 'src/bowden_servo_ros/launch/servo_set.launch.xml'


def set_instances():
    """(name, node) of servo_set.launch.xml's nodes that run under a name of their own."""
    return [(n.get('name'), n.get('exec')) for n in ET.parse(SET_LAUNCH).getroot().iter('node')
            if n.get('name') != n.get('exec')]
NS = '/sec_test'
QUALIFIERS = {'topics': ('topic', ('publish', 'subscribe')),
              'services': ('service', ('reply', 'request')),
              'actions': ('action', ('call', 'execute'))}
# Topics every servo namespace shares; anything else an enclave grants is in its namespace.
SHARED = {'/rosout', '/parameter_events', '/diagnostics', '/clock'}


def fully_qualified(name, ns, node):
    """sros2's rule (its permissions template): /x as is, ~/x in <ns>/<node>, x in <ns>."""
    base = ns if ns.endswith('/') else ns + '/'
    if name.startswith('/'):
        return name
    if name.startswith('~'):
        return base + node + name[1:]
    return base + name


def parse_policy(text):
    """{enclave path: (ns, node, {qualifier: set of names})}, checking the 0.2.0 structure.

    The structure of sros2's policy.xsd: <policy version="0.2.0"> holds one <enclaves>, of
    <enclave path> elements each holding <profiles> of <profile ns node>, whose children are
    <topics>, <services> or <actions> lists with ALLOW/DENY qualifiers. This policy only allows
    (DDS permissions deny by default), and gives each enclave one profile.
    """
    root = ET.fromstring(text)
    assert root.tag == 'policy' and root.attrib == {'version': '0.2.0'}
    assert [child.tag for child in root] == ['enclaves']
    enclaves = {}
    for enclave in root.find('enclaves'):
        assert enclave.tag == 'enclave' and set(enclave.attrib) == {'path'}
        path = enclave.get('path')
        contract.check_namespace(path, 'enclave')
        assert path not in enclaves, f'enclave {path} twice'
        assert [child.tag for child in enclave] == ['profiles']
        profiles = list(enclave.find('profiles'))
        assert [p.tag for p in profiles] == ['profile'], path
        profile = profiles[0]
        assert set(profile.attrib) == {'ns', 'node'}, path
        ns, node = profile.get('ns'), profile.get('node')
        contract.check_namespace(ns)
        names = {q: set() for _, qs in QUALIFIERS.values() for q in qs}
        for group in profile:
            item, qualifiers = QUALIFIERS[group.tag]
            assert group.attrib and set(group.attrib) <= set(qualifiers), (path, group.attrib)
            assert set(group.attrib.values()) == {'ALLOW'}, (path, group.attrib)
            assert len(group) >= 1
            for element in group:
                assert element.tag == item and element.text and not len(element), path
                for qualifier in group.attrib:
                    names[qualifier].add(fully_qualified(element.text.strip(), ns, node))
        enclaves[path] = (ns, node, names)
    assert enclaves
    return enclaves


def by_node(enclaves):
    return {(ns, node): (path, names) for path, (ns, node, names) in enclaves.items()}


def test_the_shipped_policies_are_what_the_generator_writes():
    assert POLICY.read_text() == security_policy.policy_text(['/'])
    assert REPLAY_POLICY.read_text() == security_policy.policy_text(['/'], replay=True)
    instances = set_instances()
    assert {kind for _, kind in instances} == {'simulator', 'hardware_interface'}
    assert SET_POLICY.read_text() == security_policy.policy_text(['/'], instances=instances)
    servo = parse_policy(POLICY.read_text())
    replay = parse_policy(REPLAY_POLICY.read_text())
    assert {node for _, node, _ in servo.values()} == set(contract.SERVO_NODES)
    assert {node for _, node, _ in replay.values()} == set(contract.REPLAY_NODES) == {
        'bag_player', 'excite'}
    assert sorted(servo) == [f'/bowden_servo/{n}' for n in sorted(contract.SERVO_NODES)]


def test_sros2_loads_and_validates_the_policies():
    sros2_policy = pytest.importorskip('sros2.policy', reason='sros2 (a ROS 2 install) only')
    for path in (POLICY, REPLAY_POLICY, SET_POLICY):
        sros2_policy.load_policy(path)


def heater_publishers(enclaves):
    return {(path, name) for path, (_, _, names) in enclaves.items()
            for name in names['publish'] if name.endswith('/servo/heater_command')}


def test_only_each_servos_controller_may_publish_its_heater_command():
    namespaces = ['/', '/left', '/right_gripper']
    servo = parse_policy(security_policy.policy_text(namespaces))
    assert heater_publishers(servo) == {
        ('/bowden_servo/controller', '/servo/heater_command'),
        ('/bowden_servo/left/controller', '/left/servo/heater_command'),
        ('/bowden_servo/right_gripper/controller', '/right_gripper/servo/heater_command')}
    # The player's and the experiment's keys may: that is why they are apart. The player
    # narrowed to joint_command may not; the experiment heats open loop, it always may.
    replay = parse_policy(security_policy.policy_text(namespaces, replay=True))
    experiment = {'/bowden_servo/excite', '/bowden_servo/left/excite',
                  '/bowden_servo/right_gripper/excite'}
    assert {path for path, _ in heater_publishers(replay)} == {
        '/bowden_servo/bag_player', '/bowden_servo/left/bag_player',
        '/bowden_servo/right_gripper/bag_player'} | experiment
    narrow = parse_policy(security_policy.policy_text(
        namespaces, replay=True, player_topics=['joint_command']))
    assert {path for path, _ in heater_publishers(narrow)} == experiment
    assert by_node(narrow)[('/left', 'bag_player')][1]['publish'] == {
        '/left/joint_command', '/clock', '/rosout', '/parameter_events'}


def test_each_enclave_grants_only_its_own_namespace_and_the_shared_topics():
    enclaves = {**parse_policy(security_policy.policy_text(['/left', '/right'])),
                **parse_policy(security_policy.policy_text(['/left', '/right'], replay=True))}
    assert len(enclaves) == 2 * len(contract.NODES)
    for path, (ns, node, names) in enclaves.items():
        assert path == f'/bowden_servo{ns}/{node}'
        for qualifier, found in names.items():
            for name in found - SHARED:
                assert name.startswith(ns + '/'), (path, qualifier, name)


def test_the_generator_refuses_what_is_not_a_namespace_or_a_topic(capsys):
    for bad in ('left', '/left/', '//left', '/1left', '/le-ft'):
        with pytest.raises(ParameterError, match='namespace'):
            security_policy.policy_text([bad])
    with pytest.raises(ParameterError, match='twice'):
        security_policy.policy_text(['/left', '/left'])
    with pytest.raises(ParameterError, match='topic'):
        security_policy.policy_text(['/'], replay=True, player_topics=['joint command'])
    assert security_policy.main(['--namespace', 'left']) == 2
    assert "namespace='left' refused" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        security_policy.main(['--player-topics', 'joint_command'])


LAUNCH_FILES = sorted((TOP / 'src/bowden_servo_ros/launch').glob('*.launch.xml'))


@pytest.mark.parametrize('path', LAUNCH_FILES, ids=lambda p: p.name)
def test_the_launch_files_start_each_node_in_its_enclave(path):
    root = ET.parse(path).getroot()
    arguments = {a.get('name'): a.get('default') for a in root.iter('arg')}
    assert arguments.get('enclave') == contract.ENCLAVE_ROOT, \
        f'{path.name}: no enclave argument defaulting to {contract.ENCLAVE_ROOT}'
    enclaves = {**by_node(parse_policy(POLICY.read_text())),
                **by_node(parse_policy(REPLAY_POLICY.read_text())),
                **by_node(parse_policy(SET_POLICY.read_text()))}
    for node in root.iter('node'):
        name = node.get('name')
        ros_args = node.get('ros_args') or ''

        def words(enclave_root):
            # launch_ros substitutes, then splits the command line into words.
            return ros_args.replace('$(var enclave)', enclave_root).split()
        # At the default namespace the enclave is the shipped policy's; with namespace:=/x
        # and enclave:=/bowden_servo/x, the one security_policy --namespace /x writes.
        assert words(arguments['enclave']) == ['--enclave', enclaves[('/', name)][0]], \
            (path.name, name, ros_args)
        assert words('/bowden_servo/left') == ['--enclave', contract.enclave('/left', name)]


# ---- the real nodes

def graph_of(probe, node, ns):
    """{qualifier: set of names} of ``node`` in ``ns`` as the ROS graph shows it, or None."""
    if (node, ns) not in probe.get_node_names_and_namespaces():
        return None
    return {
        'publish': {n for n, _ in probe.get_publisher_names_and_types_by_node(node, ns)},
        'subscribe': {n for n, _ in probe.get_subscriber_names_and_types_by_node(node, ns)},
        'reply': {n for n, _ in probe.get_service_names_and_types_by_node(node, ns)},
        'request': {n for n, _ in probe.get_client_names_and_types_by_node(node, ns)},
    }


def differences(seen, allowed):
    """What the node uses beyond the policy, and what the policy grants beyond its use."""
    return {q: {'not granted': sorted(seen[q] - allowed.get(q, set())),
                'granted, unused': sorted(allowed.get(q, set()) - seen[q])}
            for q in seen if seen[q] != allowed.get(q, set())}


def wait_graph(ros, probe, expected, timeout=60.0):
    """Spin until every (ns, node) shows exactly ``expected``; the graphs last seen."""
    seen = {}

    def settled():
        for key, allowed in expected.items():
            seen[key] = graph_of(probe, key[1], key[0])
            if seen[key] is None or differences(seen[key], allowed):
                return False
        return True

    ros.spin_until(settled, timeout)
    return seen


def test_the_running_nodes_use_exactly_what_the_policy_grants(ros, process, tmp_path):
    servo = by_node(parse_policy(security_policy.policy_text([NS])))
    replay = by_node(parse_policy(security_policy.policy_text([NS], replay=True)))

    def start(node, *args):
        path = servo[(NS, node)][0] if (NS, node) in servo else replay[(NS, node)][0]
        return process([executable(node), '--ros-args', '--params-file',
                        TOP / f'config/{node}.yaml', '-r', f'__ns:={NS}',
                        '--enclave', path, *args])

    # Every optional endpoint on: /clock published and followed, truth published, the
    # hardware interface configured (autostart) so that its data publishers exist.
    port = str(tmp_path / 'ttyBSV')
    start_emulator(process, port)
    procs = {
        'simulator': start('simulator', '-p', 'publish_clock:=true', '-p', 'publish_truth:=true'),
        'controller': start('controller', '-p', 'use_sim_time:=true'),
        'hardware_interface': start('hardware_interface', '-p', f'port:={port}',
                                    '-p', 'autostart:=true', '-p', 'use_sim_time:=true'),
        'bag_recorder': start('bag_recorder', '-p', f'output:={tmp_path / "bag"}',
                              '-p', 'use_sim_time:=true'),
        'estimator': start('estimator', '-p', 'use_sim_time:=true'),
    }
    probe = ros.node('security_probe')
    # The recorder subscribes to the stack topics that are published: joint_command and
    # joint_trajectory too (an empty trajectory: refused, nothing moves).
    command = probe.create_publisher(JointState, f'{NS}/joint_command', 10)
    trajectory = probe.create_publisher(JointTrajectory, f'{NS}/joint_trajectory', 10)
    probe.create_timer(0.1, lambda: command.publish(JointState(name=['servo_joint'],
                                                               position=[0.1])))
    probe.create_timer(0.5, lambda: trajectory.publish(JointTrajectory()))
    expected = {key: names for key, (_, names) in servo.items()}
    seen = wait_graph(ros, probe, expected)
    for key, allowed in expected.items():
        assert seen[key] is not None, (key, procs[key[1]].output()[-3000:])
        assert not differences(seen[key], allowed), (key, differences(seen[key], allowed))
    enclaves = {(ns, node): path
                for node, ns, path in probe.get_node_names_and_namespaces_with_enclaves()}
    for key, (path, _) in servo.items():
        assert enclaves[key] == path
    for name in ('bag_recorder', 'hardware_interface', 'controller', 'simulator'):
        assert procs[name].stop(signal.SIGINT) == 0, procs[name].output()[-3000:]

    # The player, on the bag of that run (all nine stack topics): once publishing /clock,
    # once following it; the two together use every grant of its enclave.
    key = (NS, 'bag_player')
    path, allowed = replay[key]
    runs = {'clock:=100.0': {**allowed, 'subscribe': allowed['subscribe'] - {'/clock'}},
            'follow_clock:=true': {**allowed, 'publish': allowed['publish'] - {'/clock'}}}
    for option, expected in runs.items():
        proc = start('bag_player', '-p', f'bag:={tmp_path / "bag"}', '-p', option,
                     '-p', 'start_paused:=true')
        assert proc.wait_for_line(lambda line: '9 topic(s)' in line, 30), proc.output()
        seen = wait_graph(ros, probe, {key: expected})
        assert seen[key] is not None and not differences(seen[key], expected), (
            option, seen[key] and differences(seen[key], expected))
        enclaves = {(ns, node): p
                    for node, ns, p in probe.get_node_names_and_namespaces_with_enclaves()}
        assert enclaves[key] == path
        assert proc.stop(signal.SIGINT) == 0, proc.output()[-3000:]
