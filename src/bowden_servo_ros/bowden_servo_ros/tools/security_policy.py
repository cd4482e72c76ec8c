"""Write the SROS2 access-control policy of the stack for a list of servo namespaces.

Usage: ``security_policy [--namespace NS ...] [--replay] [--player-topics T ...]
[--instance NAME=NODE ...] [--enclave-root R] [--output FILE]``.

One enclave per node and namespace (``<root><ns>/<node>``), so that each process holds keys
for its own topics only: the controller's keys are the only ones that may publish
``servo/heater_command``. The policy is the sros2 format 0.2.0; the names in each profile are
those of ``core/contract.py``, which sros2 resolves in the profile's namespace when it makes
the DDS permissions. ROS-free: it runs where the keystore is made.

A servo set (launch/servo_set.launch.xml) runs one simulator or hardware interface per
microcontroller in one namespace, so under names of their own: ``--instance
simulator_hand=simulator`` adds the enclave of a node named simulator_hand with the
simulator's grants (``config/security/bowden_servo_set.policy.xml`` is the shipped set's).
"""

import argparse
import sys
import xml.etree.ElementTree as ET

from bowden_servo_ros.core import contract
from bowden_servo_ros.core.errors import ParameterError

POLICY_VERSION = '0.2.0'
# An XML comment may not hold a double hyphen, so the header names the options in words.
HEADER = ('<?xml version="1.0" encoding="UTF-8"?>\n'
          '<!-- SROS2 access-control policy of bowden_servo: {what}.\n'
          '     Servo namespaces: {namespaces}; enclaves {root}<namespace>/<node>{played}.\n'
          '     Written by the security_policy command; regenerate it rather than edit it:\n'
          '     test/test_security_policy.py holds the shipped files to the generator, and '
          'the\n     generator to the endpoints the running nodes create. -->\n')
WHAT = {False: 'the servo nodes, one enclave each',
        True: 'bag_player and excite only. They drive the heater (the player\n     '
              'publishes every topic it plays, servo/heater_command included; excite heats\n     '
              'open loop): keep them out of a production keystore'}


def _expressions(parent, tag, qualifier, names):
    """<topics publish="ALLOW"><topic>name</topic>...</topics> and the like, sorted."""
    if not names:
        return
    group = ET.SubElement(parent, tag + 's', {qualifier: 'ALLOW'})
    for name in sorted(names):
        ET.SubElement(group, tag).text = name


def profile(parent, node, namespace, player_topics=None, kind=None):
    """Append the <profile> of ``node`` in ``namespace``: each kind of interface it uses
    (those of the stack's node ``kind``, ``node`` itself if None)."""
    element = ET.SubElement(parent, 'profile', {'ns': namespace, 'node': node})
    items = contract.interfaces(kind or node, player_topics)
    for kind in contract.KINDS:
        tag = 'topic' if kind in contract.TOPIC_KINDS else 'service'
        _expressions(element, tag, kind, {i.name for i in items if i.kind == kind})
    return element


def parse_instance(text):
    """'NAME=NODE' -> (NAME, NODE): a node of the stack's kind NODE run under the name NAME."""
    name, _, kind = text.partition('=')
    if kind not in contract.NODES:
        raise ParameterError('instance', text, f'must be NAME=NODE with NODE one of '
                             f'{", ".join(contract.NODES)}')
    if not contract.check_topic(name) or '/' in name or name.startswith('~'):
        raise ParameterError('instance', text, 'NAME must be a plain node name')
    return name, kind


def policy(namespaces, nodes, root=contract.ENCLAVE_ROOT, player_topics=None):
    """The <policy> element: one enclave with one profile per node and namespace; a node is
    a name of the stack's nodes or a (name, node) instance."""
    namespaces = [contract.check_namespace(ns) for ns in namespaces]
    if not namespaces:
        raise ParameterError('namespace', namespaces, 'give at least one servo namespace')
    if len(set(namespaces)) != len(namespaces):
        raise ParameterError('namespace', namespaces, 'names a namespace twice')
    top = ET.Element('policy', {'version': POLICY_VERSION})
    enclaves = ET.SubElement(top, 'enclaves')
    for namespace in namespaces:
        for node in nodes:
            name, kind = node if isinstance(node, tuple) else (node, node)
            enclave = ET.SubElement(enclaves, 'enclave',
                                    {'path': contract.enclave(namespace, name, root)})
            profile(ET.SubElement(enclave, 'profiles'), name, namespace, player_topics, kind)
    return top


def policy_text(namespaces, replay=False, root=contract.ENCLAVE_ROOT, player_topics=None,
                instances=()):
    """The policy file's text: the servo nodes' enclaves, or (``replay``) the player's; with
    the (name, node) ``instances`` added."""
    nodes = list(contract.REPLAY_NODES if replay else contract.SERVO_NODES) + list(instances)
    top = policy(namespaces, nodes, root, player_topics)
    ET.indent(top, space='  ')
    played = ('; bag_player may play only ' + ', '.join(player_topics)
              if replay and player_topics else '')
    if instances:
        played += ';\n     also ' + ', '.join(f'{name} (a {kind})' for name, kind in instances)
    header = HEADER.format(what=WHAT[replay], namespaces=' '.join(namespaces),
                           root=root.rstrip('/'), played=played)
    return header + ET.tostring(top, encoding='unicode') + '\n'


def parse_args(argv):
    parser = argparse.ArgumentParser(
        prog='security_policy',
        description='Write the SROS2 policy of the stack: one enclave per node and servo '
                    'namespace (<enclave-root><namespace>/<node>).')
    parser.add_argument('--namespace', action='append', metavar='NS',
                        help="a servo's namespace, once per servo (default: /)")
    parser.add_argument('--replay', action='store_true',
                        help="the enclaves of bag_player and excite instead of the servo "
                             "nodes': keys that may drive the heater")
    parser.add_argument('--player-topics', nargs='+', metavar='TOPIC',
                        help='with --replay: only these topics may be played (for example '
                             'joint_command, as replay.launch.xml plays); default: the stack '
                             'topics')
    parser.add_argument('--instance', action='append', metavar='NAME=NODE', default=[],
                        help='also an enclave for a node of kind NODE run as NAME (a servo '
                             "set's simulator_hand=simulator); repeat for each")
    parser.add_argument('--enclave-root', default=contract.ENCLAVE_ROOT,
                        help='prefix of every enclave (default: %(default)s)')
    parser.add_argument('--output', '-o', help='file to write (default: standard output)')
    args = parser.parse_args(argv)
    if args.player_topics and not args.replay:
        parser.error('--player-topics needs --replay')
    return args


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    args = parse_args(argv)
    try:
        text = policy_text(args.namespace or ['/'], args.replay, args.enclave_root,
                           args.player_topics, [parse_instance(i) for i in args.instance])
    except ParameterError as error:
        print(f'security_policy: {error}', file=sys.stderr)
        return 2
    if args.output:
        with open(args.output, 'w', encoding='utf-8') as stream:
            stream.write(text)
    else:
        sys.stdout.write(text)
    return 0


if __name__ == '__main__':
    sys.exit(main())
