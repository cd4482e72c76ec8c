"""Each launch file agrees with the package: executables, parameter files, parameters, topics.

ros2 launch is not installable here, so this reads the XML the way launch_ros would resolve
it: $(find-pkg-share ...) and $(var ...) substitutions, nodes, params and remaps.
"""

import pathlib
import re
import xml.etree.ElementTree as ET

from ament_index_python.packages import get_package_share_directory
import pytest

from conftest import executable
from helpers.parameter_tables import NODES

SHARE = pathlib.Path(get_package_share_directory('bowden_servo_ros'))
LAUNCH_FILES = sorted((SHARE / 'launch').glob('*.launch.xml'))
NODE_MODULES = NODES
# Parameters every rclpy node declares itself.
STANDARD_PARAMETERS = {'use_sim_time'}
SET_LAUNCH, SET_FILE = 'servo_set.launch.xml', 'servo_set.yaml'
CONTRACT_TOPICS = {'joint_command', 'joint_states', 'servo/heater_command', 'servo/state',
                   'servo/estimate', 'controller/state', 'simulator/truth', '/diagnostics',
                   '/clock'}


def resolve(text, arguments):
    """Apply the substitutions these launch files use."""
    text = re.sub(r'\$\(var ([\w]+)\)', lambda m: arguments[m.group(1)], text)
    return re.sub(r'\$\(find-pkg-share ([\w]+)\)',
                  lambda m: get_package_share_directory(m.group(1)), text)


def nodes_of(path):
    root = ET.parse(path).getroot()
    assert root.tag == 'launch'
    arguments = {a.get('name'): a.get('default', '<required>') for a in root.iter('arg')}
    for node in root.iter('node'):
        yield node, arguments


def declared(exe):
    specs = __import__(NODE_MODULES[exe], fromlist=['SPECS']).SPECS
    return {s.name for s in specs} | STANDARD_PARAMETERS


def test_the_setups_are_installed():
    names = {p.name for p in LAUNCH_FILES}
    assert names == {'sim_servo.launch.xml', 'real_servo.launch.xml', 'replay.launch.xml',
                     'servo_set.launch.xml'}


@pytest.mark.parametrize('path', LAUNCH_FILES, ids=lambda p: p.name)
def test_launch_file_matches_the_package(path):
    root = ET.parse(path).getroot()
    for arg in root.iter('arg'):
        assert arg.get('name'), 'every argument is named'
    executables = []
    for node, arguments in nodes_of(path):
        assert node.get('pkg') == 'bowden_servo_ros'
        exe = node.get('exec')
        executables.append(exe)
        assert executable(exe).is_file(), f'{exe} is not installed'
        names = declared(exe)
        for param in node.iter('param'):
            if param.get('from') is not None:
                file = pathlib.Path(resolve(param.get('from'), arguments))
                assert file.is_file(), f'{path.name}: {file} does not exist'
                assert file.name in (f'{exe}.yaml', SET_FILE), 'each node takes its own file'
            else:
                assert param.get('name') in names, \
                    f'{path.name}: {exe} declares no parameter {param.get("name")!r}'
        for remap in node.iter('remap'):
            assert resolve(remap.get('to'), arguments) in CONTRACT_TOPICS, remap.attrib
    assert 'controller' in executables
    one_joint = () if path.name == SET_LAUNCH else ('joint_name',)
    for arg_name in ('namespace', *one_joint, 'record', 'use_sim_time'):
        assert root.find(f"arg[@name='{arg_name}']") is not None, f'no {arg_name} argument'


@pytest.mark.parametrize('path', LAUNCH_FILES, ids=lambda p: p.name)
def test_every_argument_is_described_and_recording_is_opt_in(path):
    """ros2 launch --show-args prints each description; a launch writes no bag unasked."""
    root = ET.parse(path).getroot()
    for arg in root.iter('arg'):
        assert (arg.get('description') or '').strip(), f'{path.name}: {arg.get("name")}'
    record = root.find("arg[@name='record']")
    assert record is not None and record.get('default') == 'false', path.name
    for node in root.iter('node'):
        if node.get('exec') == 'bag_recorder':
            assert node.get('if') == '$(var record)', f'{path.name}: the recorder is opt-in'
        if node.get('exec') == 'estimator':
            assert node.get('if') == '$(var estimate)', f'{path.name}: the estimator is opt-in'
            assert root.find("arg[@name='estimate']").get('default') == 'false', path.name


def flatten(tree, prefix=''):
    out = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            out.update(flatten(value, f'{prefix}{key}.'))
        else:
            out[f'{prefix}{key}'] = value
    return out


def test_the_servo_set_file_gives_each_node_of_its_launch_file_valid_joints():
    """Each key of servo_set.yaml is a node of servo_set.launch.xml; each simulator serves at
    most one microcontroller's channels, none shares a joint; the controller serves them all;
    every value is one the node declares (a joint's own values as the simulator takes them)."""
    import yaml
    from bowden_servo_ros.core.link.protocol import MAX_CHANNELS
    from bowden_servo_ros.nodes.simulator_node import node_specs
    tree = yaml.safe_load((SHARE / 'config' / SET_FILE).read_text())
    nodes = {node.get('name'): node.get('exec') for node, _ in nodes_of(SHARE / 'launch' /
                                                                        SET_LAUNCH)}
    simulated = []
    for key, body in tree.items():
        name = key.removeprefix('/**/')
        assert name in nodes, f'{key} names no node of {SET_LAUNCH}'
        values = flatten(body['ros__parameters'])
        if nodes[name] == 'simulator':
            assert 1 <= len(values['joints']) <= MAX_CHANNELS, key
            specs = {s.name for s in node_specs(values)}
            assert set(values) <= specs, set(values) - specs
            simulated += values['joints']
        else:
            assert set(values) <= declared(nodes[name]), key
    assert len(set(simulated)) == len(simulated), 'a joint is simulated twice'
    controlled = tree['/**/controller']['ros__parameters']['joints']
    assert sorted(controlled) == sorted(simulated)
    assert {exe for exe in nodes.values()} >= {'simulator', 'controller'}
