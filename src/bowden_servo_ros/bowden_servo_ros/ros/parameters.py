"""Declaring a node's parameters once, from a table of specs, with descriptors.

Each node lists its parameters as `ParameterSpec` rows. `ParameterTable` declares them all
with a descriptor (description with the unit, range, read-only), checks the start-up values
(files, -p) itself so that a refusal is one `ParameterError` line rather than rclpy's
traceback (an integer given for a double is taken as that double), builds the node's frozen
core config from them, and validates run-time changes through the same build. Every refusal
names the ROS parameter the user set, with the user's value (`RefusalNames`), however the core
config names its fields.
"""

import array
from dataclasses import dataclass
import math
import re

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rcl_interfaces.msg import SetParametersResult
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.parameter import Parameter

from bowden_servo_ros.core.errors import BowdenServoError, ParameterError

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

    def check_choice(self, value):
        """Raise `ParameterError` if ``value`` is not one of this spec's choices."""
        if self.choices and value not in self.choices:
            raise ParameterError(self.name, value, 'must be one of '
                                 + ', '.join(shown_value(c) for c in self.choices))

    def coerce(self, value):
        """Return a start-up value (file, -p) in this spec's type, or raise `ParameterError`.

        The checks are the descriptor's (type, range) and the choices, so that a refusal is
        one line naming the parameter rather than rclpy's traceback; an integer given for a
        double (``duty_max: 1``) is taken as that double.
        """
        kind = _kind(self.default)
        if kind is float and _kind(value) is int:
            value = float(value)
        if kind is not list and _kind(value) is not kind:
            raise ParameterError(self.name, value, f'must be {_KIND_TEXT[kind]}, not '
                                 f'{_KIND_TEXT.get(_kind(value), "that")}')
        if kind in (int, float) and (self.minimum is not None or self.maximum is not None):
            lo = -math.inf if self.minimum is None else self.minimum
            hi = math.inf if self.maximum is None else self.maximum
            if not lo <= value <= hi:
                unit = f' {self.unit}' if self.unit not in ('', '1') else ''
                raise ParameterError(self.name, value, f'out of range [{lo:g}, {hi:g}]{unit}')
        self.check_choice(value)
        return value


class StringArraySpec(ParameterSpec):
    """A string-array parameter whose default may be empty.

    rclpy types an empty default as a byte array and would then refuse strings, so the
    descriptor allows dynamic typing; the config builder checks the type instead.
    """

    def descriptor(self):
        d = super().descriptor()
        d.dynamic_typing = True
        return d


def _kind(value):
    """The parameter type a value has: bool, int, float, str or list (None if none)."""
    for kind in (bool, int, float, str):
        if isinstance(value, kind):
            return kind
    if isinstance(value, (list, tuple, array.array)):
        return list
    return None


_KIND_TEXT = {bool: 'true or false', int: 'an integer', float: 'a number', str: 'a string',
              list: 'a list'}


def joint_name_spec():
    """The ``joint_name`` parameter every node shares, with one default."""
    return ParameterSpec('joint_name', JOINT_NAME_DEFAULT,
                         'Name of the joint this servo drives, in joint_states and '
                         'joint_command', read_only=True)


class ParameterTable:
    """Declares a node's parameters and guards start-up values and run-time changes to them.

    ``build`` turns a ``{name: value}`` dict into the node's frozen config (or raises
    `BowdenServoError` with the reason); ``apply`` receives the new config once a change has
    been accepted. Every refusal, at start-up (raised as `ParameterError`, which run_node logs
    as one line) or from set_parameters (the result's reason), names the ROS parameter the
    user set and the user's value (`RefusalNames`); ``names`` maps the core fields that cannot
    be told from the specs (``{'command_timeout': 'timeouts.heater_command'}``).
    """

    def __init__(self, node, specs, build, apply=None, names=None):
        self._node = node
        self._specs = {s.name: s for s in specs}
        self._build = build
        self._apply = apply
        self.names = RefusalNames(specs, names)
        overrides = parameter_overrides(node)
        for spec in specs:
            value = spec.default
            if spec.name in overrides:
                value = spec.coerce(overrides[spec.name])
            try:
                node.declare_parameter(spec.name, value, spec.descriptor(), ignore_override=True)
            except (InvalidParameterTypeException, InvalidParameterValueException) as error:
                # coerce() checks what rclpy checks; this is the guard should they differ.
                raise ParameterError(spec.name, value, str(error)) from None
        self.values = {name: node.get_parameter(name).value for name in self._specs}
        set_by_user = {name for name, spec in self._specs.items()
                       if not _same(self.values[name], spec.default)}
        try:
            self.config = build(dict(self.values))
        except BowdenServoError as error:
            raise self.names.refusal(error, self.values, set_by_user) from None
        node.add_pre_set_parameters_callback(self._on_pre_set)
        node.add_on_set_parameters_callback(self._on_set)
        node.add_post_set_parameters_callback(self._on_post_set)

    def _on_pre_set(self, parameters):
        # ros2 param set x 2 sends an integer: a double parameter takes it as 2.0.
        out = []
        for p in parameters:
            spec = self._specs.get(p.name)
            if (spec is not None and _kind(spec.default) is float
                    and p.type_ == Parameter.Type.INTEGER):
                p = Parameter(p.name, Parameter.Type.DOUBLE, float(p.value))
            out.append(p)
        return out

    def _on_set(self, parameters):
        candidate = dict(self.values)
        changed = set()
        for p in parameters:
            spec = self._specs.get(p.name)
            if spec is None:
                continue
            try:
                spec.check_choice(p.value)
            except ParameterError as error:
                return SetParametersResult(successful=False, reason=str(error))
            candidate[p.name] = p.value
            changed.add(p.name)
        try:
            self._build(candidate)
        except BowdenServoError as error:
            refusal = self.names.refusal(error, candidate, changed)
            return SetParametersResult(successful=False, reason=str(refusal))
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


def _same(a, b):
    # NaN defaults (the simulator's initial_temperature) equal themselves here.
    return a == b or (isinstance(a, float) and isinstance(b, float) and a != a and b != b)


def parameter_overrides(node):
    """The node's parameter overrides (files, -p), {name: value}, before declaration.

    rclpy keeps them in Node._parameter_overrides and has no public getter; they are read here
    so that a value can be checked (one clean line) and an integer converted for a double
    before declare_parameter, which would raise with a traceback instead.
    """
    return {name: p.value for name, p in getattr(node, '_parameter_overrides', {}).items()}


class RefusedParameter(ParameterError):
    """A refusal of one or more ROS parameters, named with the values the user gave."""

    def __init__(self, settings, reason):
        ParameterError.__init__(self, settings[0][0], settings[0][1], reason)
        self.settings = list(settings)
        shown = ', '.join(f'{name}={shown_value(value)}' for name, value in settings)
        self.args = (f'parameter {shown} refused: {reason}',)

    def __str__(self):
        return self.args[0]


def shown_value(value):
    """A parameter value as a user writes it (YAML-like), not as a Python repr."""
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, str):
        return repr(value)
    if isinstance(value, (list, tuple, array.array)):
        return '[' + ', '.join(shown_value(v) for v in value) + ']'
    return str(value)


def _short(value):
    return f'{value:.6g}' if isinstance(value, float) else shown_value(value)


# Unit words the core appends to field names (position_max_rad, watchdog_timeout_ms).
_UNIT_WORDS = frozenset(('rad', 's', 'ms', 'hz', 'v', 'w', 'per', 'counts', 'c', 'k', 'm', 'n',
                         'j', 'kg', 'ohm', 'a', 'deg'))
# A core field name: snake_case with an underscore, not part of a dotted (ROS) name.
_FIELD = re.compile(r'(?<![\w.])[a-z][a-z0-9]*(?:_[a-z0-9]+)+(?!\w|\.\w)')


class RefusalNames:
    """Names a core refusal by the ROS parameters the user set.

    A core config names its own fields (``position_max_rad``, ``calibration``); each is
    matched to a spec by its name, then by its last part with the unit words stripped
    (``position_max_rad`` -> ``limits.position_max``), or to a group of specs by prefix
    (``calibration`` -> ``calibration.*``). ``names`` adds what cannot be matched so.
    """

    def __init__(self, specs, names=None):
        self._names = [s.name for s in specs]
        self._defaults = {s.name: s.default for s in specs}
        self._explicit = dict(names or {})

    def ros_names(self, field):
        """The spec names ``field`` may stand for: itself, one by suffix, or a group."""
        if field in self._explicit:
            return [self._explicit[field]]
        if field in self._names:
            return [field]
        group = [n for n in self._names if n.startswith(field + '.')]
        if group:
            return group
        words = field.split('_')
        while words:
            leaf = '_'.join(words)
            found = [n for n in self._names if n.rsplit('.', 1)[-1] == leaf]
            if found:
                return found
            if len(words) < 2 or words[-1] not in _UNIT_WORDS:
                break
            words.pop()
        return []

    def _one(self, field, values, changed):
        found = self.ros_names(field)
        if len(found) > 1:
            found = [n for n in found if n in changed] or found
        return found[0] if len(found) == 1 else None

    def translate(self, text, values, changed):
        """``text`` with the core's field names replaced by the ROS parameters' names."""
        def name(match):
            return self._one(match.group(0), values, changed) or match.group(0)
        return _FIELD.sub(name, text)

    def refusal(self, error, values, changed):
        """A `RefusedParameter` for a `BowdenServoError` of the core config builder.

        ``values`` are the parameters as the build saw them, ``changed`` the names the user
        set (the request at run time; those off their defaults at start-up).
        """
        if isinstance(error, RefusedParameter):
            return error
        if not isinstance(error, ParameterError):
            reason = self.translate(str(error), values, changed)
            settings = [(n, values[n]) for n in sorted(changed)]
            return RefusedParameter(settings, reason) if settings else BowdenServoError(reason)
        reason = self.translate(str(error.reason), values, changed)
        found = self.ros_names(error.name)
        if len(found) > 1 and not all(n.startswith(error.name + '.') for n in found):
            found = [n for n in found if n in changed] or found[:0]
        elif len(found) > 1:   # a group: the members the user set
            found = [n for n in found if n in changed] or found
        if found and (not changed or set(found) & set(changed)):
            subject = [n for n in found if n in changed] or found
            return RefusedParameter([(n, values[n]) for n in subject], reason)
        if found:
            # The user set another parameter that the named one is checked against.
            named = [n for n in sorted(changed) if n in reason] or sorted(changed)
            lead = ', '.join(f'{n}={_short(values[n])}' for n in found)
            return RefusedParameter([(n, values[n]) for n in named], f'{lead} {reason}')
        settings = [(n, values[n]) for n in sorted(changed)]
        if not settings:
            return RefusedParameter([(error.name, error.value)], reason)
        return RefusedParameter(settings, reason)


def grouped(values, prefix):
    """The values whose names start with ``prefix.``, with the prefix removed."""
    n = len(prefix) + 1
    return {k[n:]: v for k, v in values.items() if k.startswith(prefix + '.')}
