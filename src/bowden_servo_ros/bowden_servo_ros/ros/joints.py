"""Nodes that serve several joints: the ``joints`` parameter and per-joint overrides.

A node with ``joints: [thumb, index]`` runs one plant, law or channel per joint. Every
parameter in the node's ``per_joint`` set may be given again under a joint's name
(``thumb.limits.position_max``, in YAML ``thumb: {limits: {position_max: 0.5}}``); a joint without
its own value takes the shared one (``limits.position_max``). Only the overrides given at start
(files, -p) are declared, so a node of 12 joints does not list 12 copies of every parameter;
they can then be changed at run time like any other. An override of a node-wide parameter, or
of one the node does not have, is refused, so a typo does not pass silently.
"""

from dataclasses import dataclass
import re

from bowden_servo_ros.core.errors import BowdenServoError, ParameterError
from bowden_servo_ros.ros.parameters import ParameterSpec, RefusalNames, RefusedParameter, \
    shown_value, StringArraySpec

# A joint's name is also a parameter prefix: one ROS name token.
_JOINT_NAME = re.compile(r'^[A-Za-z_][A-Za-z0-9_]*$')


def joints_spec(what='plant'):
    """The ``joints`` parameter: the joints one node serves, one ``what`` each."""
    return StringArraySpec('joints', [], f'Joints this node serves, one {what} each, in '
                           'joint_states order; per-joint values go under <joint>.<parameter>; '
                           'empty = the single joint joint_name', read_only=True)


def joint_list(value, specs=()):
    """The ``joints`` value as a tuple of names, or ParameterError naming ``joints``.

    Each name must be one ROS name token (it prefixes the joint's parameters), appear once,
    and not be the first part of one of ``specs``' names (``gains`` would be ambiguous).
    """
    if value is None or (isinstance(value, (list, tuple)) and not value):
        return ()
    if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
        raise ParameterError('joints', value, 'must be a list of joint names')
    groups = {s.name.split('.', 1)[0] for s in specs}
    for name in value:
        if not _JOINT_NAME.match(name):
            raise ParameterError('joints', value, f'joint name {name!r} must be letters, digits '
                                 'and _, not starting with a digit (it prefixes the joint\'s '
                                 'parameters)')
        if name in groups:
            raise ParameterError('joints', value, f'joint name {name!r} is also a parameter '
                                 'name or group of this node')
        if value.count(name) > 1:
            raise ParameterError('joints', value, f'joint {name!r} is named twice')
    return tuple(value)


def per_joint_specs(specs, joints, overrides, per_joint):
    """The specs of the per-joint overrides given in ``overrides`` ({name: value}).

    Each is ``<joint>.<name>`` with the shared spec's type, range and description. Raises
    ParameterError for an override under a joint's name of a parameter that is node-wide or
    unknown.
    """
    by_name = {s.name: s for s in specs}
    out = []
    for key, value in overrides.items():
        joint, _, name = key.partition('.')
        if joint not in joints or not name:
            continue
        if name not in by_name:
            raise ParameterError(key, value, f'{name!r} is not a parameter of this node')
        if name not in per_joint:
            raise ParameterError(key, value, f'{name} is node-wide: it cannot be set per joint')
        s = by_name[name]
        out.append(ParameterSpec(key, s.default, f'{s.description} (joint {joint})', s.unit,
                                 s.minimum, s.maximum, s.read_only, s.choices))
    return out


def joint_values(values, joint, per_joint):
    """The shared ``values`` with ``joint``'s overrides in their place, keyed by shared names
    (``joint_name``, if the node has it, is ``joint``)."""
    out = dict(values)
    if 'joint_name' in out:
        out['joint_name'] = joint
    prefix = joint + '.'
    for key, value in values.items():
        if key.startswith(prefix) and key[len(prefix):] in per_joint:
            out[key[len(prefix):]] = value
    return {k: v for k, v in out.items() if not _is_override(k, values)}


def _is_override(key, values):
    joint, _, name = key.partition('.')
    return bool(name) and name in values


def build_joint(build, values, joint, per_joint, specs):
    """``build(joint_values(...))``, with a refusal named by the parameter the user set.

    A refusal of a value the joint overrides names ``<joint>.<name>``; one of a shared value
    names the shared parameter and the joint it was refused for.
    """
    own = joint_values(values, joint, per_joint)
    try:
        return build(own)
    except BowdenServoError as error:
        if not isinstance(error, ParameterError):
            raise BowdenServoError(f'joint {joint!r}: {error}') from None
        shared = RefusalNames(specs).refusal(error, own, set())
        settings = []
        for name, value in shared.settings:
            key = f'{joint}.{name}'
            settings.append((key, values[key]) if key in values else (name, value))
        raise RefusedParameter(settings, f'(joint {joint!r}) {shared.reason}') from None


def describe_overrides(values, joints):
    """'thumb: limits.position_max=0.5; index: -' for a log line."""
    parts = []
    for joint in joints:
        own = [f'{k[len(joint) + 1:]}={shown_value(v)}' for k, v in sorted(values.items())
               if k.startswith(joint + '.')]
        parts.append(f'{joint}: {", ".join(own) or "shared values"}')
    return '; '.join(parts)


@dataclass(frozen=True)
class JointSet:
    """The configs of the joints one node serves, in order; ``arrays``: the joints form (the
    array messages) rather than the single joint_name."""

    joints: tuple
    arrays: bool

    @property
    def node(self):
        """The node-wide values (rates, diagnostics_period, ...): any joint's, all the same."""
        return self.joints[0]

    @classmethod
    def of(cls, values, build, specs, per_joint, adjust=None):
        """The set of ``values``: ``build`` (one joint's values -> its config) once for the
        single joint, or per joint of ``joints`` through `build_joint`; ``adjust(own, joint,
        index)`` may change a joint's values first (the simulator's per-joint seed)."""
        joints = joint_list(values.get('joints'), specs)
        if not joints:
            return cls((build(values),), False)
        configs = []
        for index, joint in enumerate(joints):
            def one(own, joint=joint, index=index):
                return build(adjust(own, joint, index) if adjust else own)
            configs.append(build_joint(one, values, joint, per_joint, specs))
        return cls(tuple(configs), True)
