"""The package installs in the ament layout, its executables start, its core needs no ROS."""

import os
import pathlib
import re
import subprocess
import sys

from ament_index_python.packages import get_package_share_directory

from conftest import executable, TOP

NODES = ['simulator', 'controller', 'hardware_interface', 'estimator']
# Nodes that need an argument to start (a bag to play, a directory to record to) are started
# by their own tests.
OTHER_NODES = ['bag_recorder', 'bag_player', 'excite']


def console_scripts():
    """The console_scripts names of setup.py."""
    text = (TOP / 'src/bowden_servo_ros/setup.py').read_text()
    block = text.split("'console_scripts': [")[1].split(']')[0]
    return [line.split('=')[0].strip(" '") for line in block.splitlines() if '=' in line]


def test_every_console_script_is_installed_in_lib_pkg():
    names = console_scripts()
    assert set(NODES) <= set(names)
    for name in names:
        path = executable(name)
        assert os.access(path, os.X_OK), path


def test_config_files_are_installed_in_share():
    share = pathlib.Path(get_package_share_directory('bowden_servo_ros'))
    for path in (TOP / 'config').glob('*.yaml'):
        assert (share / 'config' / path.name).is_file(), path.name
    assert (share / 'package.xml').is_file()


def test_every_node_starts_and_stops_on_sigint(process):
    for name in NODES:
        proc = process([executable(name)])
        assert proc.wait_for_line(lambda line: '[INFO]' in line, 30), proc.output()
        assert proc.stop() == 0, proc.output()


def test_every_command_answers_help():
    for name in sorted(set(console_scripts()) - set(NODES) - set(OTHER_NODES)):
        result = subprocess.run([executable(name), '--help'], capture_output=True, text=True,
                                timeout=60)
        assert result.returncode == 0, result.stderr
        assert 'usage' in result.stdout.lower()


def test_the_core_imports_with_rclpy_unavailable():
    core = TOP / 'src/bowden_servo_ros/bowden_servo_ros/core'
    modules = sorted('.'.join(p.relative_to(core).with_suffix('').parts)
                     for p in core.rglob('*.py') if p.stem != '__init__')
    assert 'model.plant' in modules and 'link.protocol' in modules
    # A meta-path finder that refuses every ROS package makes any ROS import fail.
    code = (
        'import sys\n'
        'class Block:\n'
        '    def find_spec(self, name, path=None, target=None):\n'
        '        if name.split(".")[0] in {"rclpy", "std_msgs", "sensor_msgs", '
        '"bowden_servo_msgs", "diagnostic_msgs", "builtin_interfaces", "rcl_interfaces"}:\n'
        '            raise ImportError("blocked: " + name)\n'
        'sys.meta_path.insert(0, Block())\n'
        'import importlib\n'
        f'for m in {modules!r}:\n'
        '    importlib.import_module("bowden_servo_ros.core." + m)\n'
        'print("ok")\n')
    result = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 0 and result.stdout.strip() == 'ok', result.stderr


def exec_depends():
    import xml.etree.ElementTree as ET
    root = ET.parse(TOP / 'src/bowden_servo_ros/package.xml').getroot()
    return {e.text for e in root.iter('exec_depend')} | {e.text for e in root.iter('depend')}


# Python imports that are not ROS packages, and the rosdep key that provides each (None: no
# key, pip; package.xml says so in a comment).
PYTHON_KEYS = {'numpy': 'python3-numpy', 'yaml': 'python3-yaml', 'serial': 'python3-serial',
               'matplotlib': 'python3-matplotlib', 'tqdm': 'python3-tqdm', 'mcap': None,
               'zstandard': None, 'lz4': None}


def test_package_xml_declares_what_the_package_imports_and_launches():
    import ast
    from ament_index_python.packages import get_packages_with_prefixes
    ros_packages = set(get_packages_with_prefixes())
    declared = exec_depends()
    imported = set()
    for path in (TOP / 'src/bowden_servo_ros/bowden_servo_ros').rglob('*.py'):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                imported |= {a.name.split('.')[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                imported.add(node.module.split('.')[0])
    for name in sorted(imported - {'bowden_servo_ros'}):
        if name in ros_packages:
            assert name in declared, f'exec_depend {name}: the package imports it'
        elif name in PYTHON_KEYS and PYTHON_KEYS[name]:
            assert PYTHON_KEYS[name] in declared, f'exec_depend {PYTHON_KEYS[name]} ({name})'
    # The launch files: ros2 launch with the XML front end, <node> of launch_ros, and every
    # package whose share or executables they name.
    assert {'ros2launch', 'launch', 'launch_xml', 'launch_ros'} <= declared
    for path in (TOP / 'src/bowden_servo_ros/launch').glob('*.launch.xml'):
        text = path.read_text()
        for pkg in set(re.findall(r'find-pkg-share (\w+)', text)
                       + re.findall(r'pkg="(\w+)"', text)) - {'bowden_servo_ros'}:
            assert pkg in declared, f'{path.name} uses {pkg}'
