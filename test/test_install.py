"""The package installs in the ament layout, its executables start, its core needs no ROS."""

import os
import pathlib
import subprocess
import sys

from ament_index_python.packages import get_package_share_directory

from conftest import executable, TOP

NODES = ['simulator', 'controller', 'hardware_interface']
# Nodes that need an argument to start (a bag to play, a directory to record to) are started
# by their own tests.
OTHER_NODES = ['bag_recorder', 'bag_player']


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
    modules = sorted(p.stem for p in core.glob('*.py') if p.stem != '__init__')
    assert 'plant' in modules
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
