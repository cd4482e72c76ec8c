"""Parameter files apply under any namespace; joint_states reach default and sensor-data readers.

rcl matches a parameter file's top key against the node's full name: ``controller:`` matches
only ``/controller``, so under ``-r __ns:=/left`` (the README's many-servo recipe) such a file
is dropped without a word. The shipped files are keyed ``/**/<node>:``; each test below takes
the shipped file as it is, changes one value and reads it back from a namespaced process.
"""

import math

from rcl_interfaces.msg import ParameterType
import pytest
from rclpy.qos import qos_profile_sensor_data, QoSProfile
from sensor_msgs.msg import JointState
import yaml

from conftest import executable, TOP
from helpers.ros_params import get_parameters

NS = '/left'
# node, a parameter and a value other than the shipped one (a double, to show the type too)
CHANGED = [
    ('controller', 'command_timeout', 2.5),
    ('simulator', 'safety.temperature_limit', 120.0),
    ('hardware_interface', 'velocity_filter', 0.05),
    ('bag_recorder', 'chunk_interval', 0.5),
]


def edited_file(tmp_path, node, name, value, key=None):
    """The shipped config/<node>.yaml with ``name`` set to ``value`` (and top key ``key``)."""
    data = yaml.safe_load((TOP / f'config/{node}.yaml').read_text())
    (top, body), = data.items()
    group = body['ros__parameters']
    *path, leaf = name.split('.')
    for part in path:
        group = group[part]
    assert group[leaf] != value, 'the test value must not be the shipped one'
    group[leaf] = value
    path = tmp_path / f'{node}.yaml'
    path.write_text(yaml.safe_dump({key or top: body}))
    return path


def start(process, tmp_path, node, params):
    args = [executable(node), '--ros-args', '--params-file', params, '-r', f'__ns:={NS}']
    if node == 'bag_recorder':
        args += ['-p', f'output:={tmp_path / "bag"}']
    return process(args)


@pytest.mark.parametrize('node, name, value', CHANGED, ids=[c[0] for c in CHANGED])
def test_a_shipped_parameter_file_applies_in_a_namespace(node, name, value, process, ros,
                                                         tmp_path):
    proc = start(process, tmp_path, node, edited_file(tmp_path, node, name, value))
    probe = ros.node('namespace_probe')
    got = get_parameters(ros, probe, f'{NS}/{node}', [name])[name]
    assert got == (ParameterType.PARAMETER_DOUBLE, value), proc.output()


def test_a_file_keyed_by_the_bare_name_is_dropped_in_a_namespace(process, ros, tmp_path):
    """Why the files are keyed /**/<node>: rcl's own rule, shown, so the test above can fail."""
    params = edited_file(tmp_path, 'controller', 'command_timeout', 2.5, key='controller')
    proc = start(process, tmp_path, 'controller', params)
    probe = ros.node('namespace_probe')
    got = get_parameters(ros, probe, f'{NS}/controller', ['command_timeout'])
    assert got['command_timeout'][1] == 1.0, ('the declared default, not the file', 
                                              proc.output())


def receivers(ros, topic):
    """A default (reliable, depth 10) and a sensor-data (best effort) subscriber of topic."""
    node = ros.node('joint_states_readers')
    got = {'default': [], 'sensor_data': []}
    for kind, qos in (('default', QoSProfile(depth=10)),
                      ('sensor_data', qos_profile_sensor_data)):
        node.create_subscription(JointState, topic, got[kind].append, qos)
    return got


def test_joint_states_of_the_simulator_reach_default_and_sensor_data_readers(process, ros):
    sim = process([executable('simulator'), '--ros-args', '--params-file',
                   TOP / 'config/simulator.yaml', '-r', f'__ns:={NS}'])
    got = receivers(ros, f'{NS}/joint_states')
    assert ros.spin_until(lambda: min(map(len, got.values())) >= 20, 30), \
        ({k: len(v) for k, v in got.items()}, sim.output())
    assert all(math.isfinite(m.position[0]) for m in got['default'])


def test_joint_states_of_the_hardware_interface_reach_both_readers(process, ros, tmp_path):
    port = str(tmp_path / 'ttyBSV')
    emulator = process([executable('mcu_emulator'), '--link', port])
    assert emulator.wait_for_line(lambda line: line.startswith('/dev/'), 30), emulator.output()
    hw = process([executable('hardware_interface'), '--ros-args', '--params-file',
                  TOP / 'config/hardware_interface.yaml', '-r', f'__ns:={NS}',
                  '-p', f'port:={port}', '-p', 'autostart:=true'])
    got = receivers(ros, f'{NS}/joint_states')
    assert ros.spin_until(lambda: min(map(len, got.values())) >= 20, 30), \
        ({k: len(v) for k, v in got.items()}, hw.output())
