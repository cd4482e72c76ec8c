"""Parameter refusals of every node: one clean line at start-up, named as the user set them.

Each node type runs as a real process with a value its descriptor refuses (range, type): it
exits with status 1 and one FATAL line naming the parameter, the value and the reason, no
traceback; an integer literal for a double parameter is taken and reads back as a double.
"""

from rcl_interfaces.msg import ParameterType
import pytest
import yaml

from bowden_servo_ros.ros.parameters import ParameterSpec, RefusalNames
from conftest import executable, TOP
from helpers.ros_params import get_parameters, set_parameters
from test_bag_nodes import simple_bag

NS = '/param_test'


def command(name, *args, tmp_path=None):
    argv = [executable(name), '--ros-args', '--params-file', TOP / f'config/{name}.yaml',
            '-r', f'__ns:={NS}']
    if name == 'bag_recorder':
        argv += ['-p', f'output:={tmp_path / "bag"}']
    if name == 'bag_player':
        if not (tmp_path / 'play').exists():
            simple_bag(tmp_path / 'play', ['/param_test/x'], n=2000)
        argv += ['-p', f'bag:={tmp_path / "play"}']
    return argv + list(args)


# node, a double parameter, a value out of its range, that range as the refusal says it, an
# integer literal in range
CASES = [
    ('controller', 'duty_max', '2.0', 'out of range [0.01, 1]', '1'),
    ('simulator', 'safety.temperature_limit', '250.0', 'out of range [0, 200] degC', '120'),
    ('hardware_interface', 'velocity_filter', '5.0', 'out of range [0, 1] s', '1'),
    ('bag_recorder', 'chunk_interval', '0.0', 'out of range [0.01, 3600] s', '2'),
    ('bag_player', 'rate', '20.0', 'out of range [0.1, 10]', '2'),
]


def refused_once(proc, text):
    """The process ended with status 1 and one FATAL line carrying ``text``, no traceback."""
    assert proc.popen.wait(30) == 1, proc.output()
    output = proc.output()
    fatal = [line for line in output.splitlines() if 'FATAL' in line]
    assert len(fatal) == 1 and text in fatal[0], output
    assert 'Traceback' not in output and 'Exception' not in output, output


@pytest.mark.parametrize('node, name, bad, reason, integer', CASES,
                         ids=[c[0] for c in CASES])
def test_a_refused_start_up_value_is_one_line_and_an_integer_is_a_double(
        node, name, bad, reason, integer, process, ros, tmp_path):
    proc = process(command(node, '-p', f'{name}:={bad}', tmp_path=tmp_path))
    refused_once(proc, f'parameter {name}={bad} refused: {reason}')
    proc = process(command(node, '-p', f'{name}:=fast', tmp_path=tmp_path))
    refused_once(proc, f"parameter {name}='fast' refused: must be a number, not a string")
    proc = process(command(node, '-p', f'{name}:={integer}', tmp_path=tmp_path))
    probe = ros.node('param_probe')
    got = get_parameters(ros, probe, f'{NS}/{node}', [name])[name]
    assert got == (ParameterType.PARAMETER_DOUBLE, float(integer)), proc.output()
    # At run time too (ros2 param set sends an integer), if the parameter is live.
    if node in ('controller', 'simulator'):
        result = set_parameters(ros, probe, f'{NS}/{node}',
                                **{name.replace('.', '__'): int(float(bad))})
        assert not result[0].successful and 'range' in result[0].reason.lower()
        ok = set_parameters(ros, probe, f'{NS}/{node}',
                            **{name.replace('.', '__'): int(integer)})
        assert ok[0].successful, ok[0].reason
    assert proc.popen.poll() is None, proc.output()


def test_an_integer_in_a_parameter_file_is_taken_for_a_double(process, ros, tmp_path):
    params = tmp_path / 'controller.yaml'
    params.write_text('/**/controller:\n  ros__parameters:\n    command_timeout: 2\n'
                      '    gains:\n      rate_loop_gain: 2\n')
    proc = process([executable('controller'), '--ros-args', '--params-file', params,
                    '-r', f'__ns:={NS}'])
    probe = ros.node('param_probe')
    got = get_parameters(ros, probe, f'{NS}/controller', ['command_timeout',
                                                         'gains.rate_loop_gain'])
    assert got == {'command_timeout': (ParameterType.PARAMETER_DOUBLE, 2.0),
                   'gains.rate_loop_gain': (ParameterType.PARAMETER_DOUBLE, 2.0)}, \
        proc.output()


def test_a_wrong_type_for_an_integer_or_a_choice_is_one_line(process, tmp_path):
    proc = process(command('bag_recorder', '-p', 'chunk_size:=1.5', tmp_path=tmp_path))
    refused_once(proc, 'parameter chunk_size=1.5 refused: must be an integer, not a number')
    proc = process(command('hardware_interface', '-p', 'calibration.direction:=2'))
    refused_once(proc, 'parameter calibration.direction=2 refused: must be one of 1, -1')
    proc = process(command('controller', '-p', 'start_enabled:=3'))
    refused_once(proc, 'parameter start_enabled=3 refused: must be true or false, not an '
                 'integer')


def test_the_controller_limits_are_refused_by_the_ros_names(process, ros):
    # Just above the shipped highest reference (still inside the reachable stroke).
    shipped = yaml.safe_load((TOP / 'config/controller.yaml').read_text())
    high = next(iter(shipped.values()))['ros__parameters']['limits']['position_max']
    low = round(high + 0.02, 3)
    proc = process(command('controller', '-p', f'limits.position_min:={low}'))
    refused_once(proc, f'parameter limits.position_min={low} refused: limits.position_max='
                 f'{high:.6g} must be above limits.position_min')
    assert 'position_max_rad' not in proc.output()
    proc = process(command('controller'))
    probe = ros.node('param_probe')
    result = set_parameters(ros, probe, f'{NS}/controller', limits__position_max=-0.8)[0]
    assert not result.successful
    assert result.reason.startswith('parameter limits.position_max=-0.8 refused: must be '
                                    'above limits.position_min'), result.reason
    result = set_parameters(ros, probe, f'{NS}/controller', limits__position_min=0.5,
                            limits__position_max=0.25)[1]
    assert result.reason.startswith('parameter limits.position_max=0.25 refused: must be '
                                    'above limits.position_min'), result.reason
    assert '_rad' not in result.reason
    assert proc.popen.poll() is None, proc.output()


def test_the_hardware_calibration_is_refused_by_the_ros_names(process, ros, tmp_path):
    port = str(tmp_path / 'ttyBSV')
    emulator = process([executable('mcu_emulator'), '--link', port])
    assert emulator.wait_for_line(lambda line: line.startswith('/dev/'), 30), emulator.output()
    proc = process(command('hardware_interface', '-p', f'port:={port}', '-p',
                           'autostart:=true'))
    assert proc.wait_for_line(lambda line: 'active: heater enabled' in line, 30), proc.output()
    probe = ros.node('param_probe')
    result = set_parameters(ros, probe, f'{NS}/hardware_interface',
                            calibration__zero_counts=2000.0)[0]
    assert not result.successful
    assert result.reason == ('parameter calibration.zero_counts=2000.0 refused: cannot change '
                             'while active: deactivate first'), result.reason
    assert proc.popen.poll() is None, proc.output()


# -- the naming rule, on specs alone --------------------------------------------------------

SPECS = [ParameterSpec('limits.position_min', -0.5, ''), ParameterSpec('limits.position_max',
         0.5, ''), ParameterSpec('gains.sliding_bandwidth', 0.0, ''),
         ParameterSpec('calibration.zero_counts', 2048.0, ''),
         ParameterSpec('calibration.direction', 1, ''), ParameterSpec('model.direction', 1, ''),
         ParameterSpec('timeouts.heater_command', 0.1, '')]


def test_core_field_names_map_to_the_ros_parameters():
    names = RefusalNames(SPECS, {'command_timeout': 'timeouts.heater_command'})
    assert names.ros_names('position_max_rad') == ['limits.position_max']
    assert names.ros_names('sliding_bandwidth_rad_s') == ['gains.sliding_bandwidth']
    assert names.ros_names('calibration') == ['calibration.zero_counts',
                                              'calibration.direction']
    assert names.ros_names('command_timeout') == ['timeouts.heater_command']
    assert names.ros_names('direction') == ['calibration.direction', 'model.direction']
    assert names.ros_names('position') == [], 'a unit word is stripped, never a name part'
    values = {s.name: s.default for s in SPECS}
    assert names.translate('must be above position_min_rad', values, set()) == \
        'must be above limits.position_min'
    assert names.translate('above limits.position_min (0.7), not position_max_rad.', values,
                           set()) == 'above limits.position_min (0.7), not limits.position_max.'


# Values that would switch a protection off (each was once accepted): node, parameter, value.
PROTECTION_OFF = [
    ('simulator', 'safety.command_timeout', 10.0),
    ('controller', 'feedback_timeout', 10.0),
    ('hardware_interface', 'mcu.pot_open_below', 0),
    ('hardware_interface', 'mcu.pot_shorted_above', 4095),
    ('hardware_interface', 'limits.position_max', 3.2),
]


@pytest.mark.parametrize('node', sorted({c[0] for c in PROTECTION_OFF}))
def test_a_value_that_switches_a_protection_off_is_refused(node, process, ros, tmp_path):
    proc = process(command(node, tmp_path=tmp_path))
    probe = ros.node('param_probe')
    for _, name, value in (c for c in PROTECTION_OFF if c[0] == node):
        before = get_parameters(ros, probe, f'{NS}/{node}', [name])[name]
        result = set_parameters(ros, probe, f'{NS}/{node}', **{name.replace('.', '__'): value})
        assert not result[0].successful, f'{name}={value} accepted'
        assert get_parameters(ros, probe, f'{NS}/{node}', [name])[name] == before
    assert proc.popen.poll() is None, proc.output()
