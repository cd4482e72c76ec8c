"""Per-joint parameters of the nodes that serve several joints (ros/joints.py)."""

import pytest

from bowden_servo_ros.core.errors import ParameterError
from bowden_servo_ros.ros.joints import build_joint, joint_list, joint_values, per_joint_specs
from bowden_servo_ros.ros.parameters import ParameterSpec

SPECS = [ParameterSpec('joint_name', 'servo_joint', 'joint'),
         ParameterSpec('limits.position_max', 0.7, 'top', 'rad', -3.0, 3.0),
         ParameterSpec('control_rate', 200.0, 'rate', 'Hz')]
PER_JOINT = {'limits.position_max'}


def test_joint_names_are_checked_and_named_by_the_joints_parameter():
    assert joint_list(['thumb', 'index_1'], SPECS) == ('thumb', 'index_1')
    assert joint_list([], SPECS) == () and joint_list(None, SPECS) == ()
    for bad, words in ((['a', 'a'], 'named twice'), (['1a'], 'letters'),
                       (['limits'], 'parameter name or group'), ('thumb', 'list')):
        with pytest.raises(ParameterError, match=words) as info:
            joint_list(bad, SPECS)
        assert info.value.name == 'joints'


def test_only_the_overrides_given_are_declared_with_the_shared_descriptor():
    given = {'thumb.limits.position_max': 0.5, 'other_node.x': 1, 'limits.position_max': 0.6}
    specs = per_joint_specs(SPECS, ('thumb', 'index'), given, PER_JOINT)
    assert [s.name for s in specs] == ['thumb.limits.position_max']
    assert (specs[0].minimum, specs[0].maximum, specs[0].unit) == (-3.0, 3.0, 'rad')


@pytest.mark.parametrize('key, words', [('thumb.control_rate', 'node-wide'),
                                        ('thumb.limits.position_mx', 'not a parameter')])
def test_an_override_of_a_node_wide_or_unknown_parameter_is_refused(key, words):
    with pytest.raises(ParameterError, match=words) as info:
        per_joint_specs(SPECS, ('thumb',), {key: 1.0}, PER_JOINT)
    assert info.value.name == key


def test_a_joint_takes_its_override_and_otherwise_the_shared_value():
    values = {'joint_name': 'servo_joint', 'limits.position_max': 0.6, 'control_rate': 200.0,
              'thumb.limits.position_max': 0.5}
    assert joint_values(values, 'thumb', PER_JOINT) == {
        'joint_name': 'thumb', 'limits.position_max': 0.5, 'control_rate': 200.0}
    assert joint_values(values, 'index', PER_JOINT)['limits.position_max'] == 0.6


def _build(values):
    if values['limits.position_max'] > 0.55:
        raise ParameterError('position_max_rad', values['limits.position_max'], 'too high')
    return values['limits.position_max']


def test_a_refusal_names_the_parameter_the_user_set_and_the_joint():
    values = {'joint_name': 'j', 'limits.position_max': 0.6, 'control_rate': 200.0,
              'thumb.limits.position_max': 0.5}
    assert build_joint(_build, values, 'thumb', PER_JOINT, SPECS) == 0.5
    with pytest.raises(ParameterError) as shared:
        build_joint(_build, values, 'index', PER_JOINT, SPECS)
    assert str(shared.value) == \
        "parameter limits.position_max=0.6 refused: (joint 'index') too high"
    values['thumb.limits.position_max'] = 0.9
    with pytest.raises(ParameterError) as own:
        build_joint(_build, values, 'thumb', PER_JOINT, SPECS)
    assert own.value.name == 'thumb.limits.position_max' and "(joint 'thumb')" in str(own.value)
