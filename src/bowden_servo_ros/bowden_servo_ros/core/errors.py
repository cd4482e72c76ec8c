"""The typed error hierarchy of the stack; each error builds its own message."""


class BowdenServoError(Exception):
    """Base class of every error the stack raises on purpose."""


class ParameterError(BowdenServoError, ValueError):
    """A configuration value is out of range or inconsistent with another one."""

    def __init__(self, name, value, reason):
        self.name = name
        self.value = value
        self.reason = reason
        super().__init__(f'parameter {name}={value!r} refused: {reason}')


class CommandError(BowdenServoError, ValueError):
    """A command (reference, duty) is not finite, out of limits or malformed."""

    def __init__(self, what, reason):
        self.what = what
        self.reason = reason
        super().__init__(f'{what} refused: {reason}')


class TrajectoryError(CommandError):
    """A trajectory is refused as a whole; ``point`` (index) and ``joint`` (name) say where,
    None when the fault is not at one point or one joint."""

    def __init__(self, reason, point=None, joint=None):
        self.point = point
        self.joint = joint
        super().__init__('trajectory', reason)


class ProtocolError(BowdenServoError):
    """A frame on the serial link is malformed, corrupted or of the wrong version."""


class LinkError(BowdenServoError, OSError):
    """The serial link to the microcontroller is down or does not answer."""


class BagError(BowdenServoError, OSError):
    """A bag cannot be written or read."""


class ExperimentError(BowdenServoError):
    """An identification experiment stopped on a fault, or its data cannot serve a fit."""
