"""Declaring a node's parameters once, from a table of specs, with descriptors.

Each node lists its parameters as `ParameterSpec` rows. `declare_parameters` declares them all
with a descriptor (description with the unit, range, read-only) and returns their values;
`ParameterTable` then validates run-time changes through a function of the node's that builds
its frozen core config and raises `ParameterError` with the reason when a value is bad.
"""

from dataclasses import dataclass
import math

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rcl_interfaces.msg import SetParametersResult

from bowden_servo_ros.core.errors import BowdenServoError

JOINT_NAME_DEFAULT = 'servo_joint'


@dataclass(frozen=True)
class ParameterSpec:
    """One parameter: name, default (its type is the parameter's), unit, meaning and limits."""

    name: str
    default: object
    description: str
    unit: str = ''
    minimum: float = None
    maximum: float = None
    read_only: bool = False
    choices: tuple = ()

    def descriptor(self):
        text = self.description + (f' [{self.unit}]' if self.unit else '')
        if self.choices:
            text += ' (one of: ' + ', '.join(map(str, self.choices)) + ')'
        d = ParameterDescriptor(name=self.name, description=text, read_only=self.read_only)
        if self.minimum is not None or self.maximum is not None:
            lo = -math.inf if self.minimum is None else self.minimum
            hi = math.inf if self.maximum is None else self.maximum
            if isinstance(self.default, bool):
                pass
            elif isinstance(self.default, int):
                d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=0)]
            elif isinstance(self.default, float):
                d.floating_point_range = [FloatingPointRange(from_value=float(lo),
                                                             to_value=float(hi), step=0.0)]
        return d

    def check(self, value):
        """Return a reason string if ``value`` breaks this spec's choices, else None."""
        if self.choices and value not in self.choices:
            return f'{self.name} must be one of {list(self.choices)}, not {value!r}'
        return None


def joint_name_spec():
    """The ``joint_name`` parameter every node shares, with one default."""
    return ParameterSpec('joint_name', JOINT_NAME_DEFAULT,
                         'Name of the joint this servo drives, in joint_states and '
                         'joint_command', read_only=True)


class ParameterTable:
    """Declares a node's parameters and guards run-time changes to them.

    ``build`` turns a ``{name: value}`` dict into the node's frozen config (or raises
    `BowdenServoError` with the reason); ``apply`` receives the new config once a change has
    been accepted.
    """

    def __init__(self, node, specs, build, apply=None):
        self._node = node
        self._specs = {s.name: s for s in specs}
        self._build = build
        self._apply = apply
        for spec in specs:
            node.declare_parameter(spec.name, spec.default, spec.descriptor())
        self.values = {name: node.get_parameter(name).value for name in self._specs}
        for spec in specs:
            reason = spec.check(self.values[spec.name])
            if reason:
                raise BowdenServoError(reason)
        self.config = build(dict(self.values))
        node.add_on_set_parameters_callback(self._on_set)
        node.add_post_set_parameters_callback(self._on_post_set)

    def _on_set(self, parameters):
        candidate = dict(self.values)
        for p in parameters:
            spec = self._specs.get(p.name)
            if spec is None:
                continue
            reason = spec.check(p.value)
            if reason:
                return SetParametersResult(successful=False, reason=reason)
            candidate[p.name] = p.value
        try:
            self._build(candidate)
        except BowdenServoError as error:
            return SetParametersResult(successful=False, reason=str(error))
        return SetParametersResult(successful=True)

    def _on_post_set(self, parameters):
        changed = False
        for p in parameters:
            if p.name in self._specs:
                self.values[p.name] = p.value
                changed = True
        if changed:
            self.config = self._build(dict(self.values))
            if self._apply:
                self._apply(self.config)


def grouped(values, prefix):
    """The values whose names start with ``prefix.``, with the prefix removed."""
    n = len(prefix) + 1
    return {k[n:]: v for k, v in values.items() if k.startswith(prefix + '.')}
