"""Potentiometer counts to joint angle, and the procedure that measures it (ROS-free)."""

from dataclasses import dataclass
import math

from bowden_servo_ros.core.errors import ParameterError
from bowden_servo_ros.core.link.protocol import ADC_FULL_SCALE


class NotCalibratedError(ParameterError):
    """The potentiometer calibration is missing: the heater must not be enabled."""

    def __init__(self, calibration):
        super().__init__('calibration.counts_per_radian', calibration.counts_per_radian,
                         'the servo is not calibrated, so the heater stays disabled: set '
                         'calibration.zero_counts, counts_per_radian and direction (see the '
                         'calibration procedure)')


@dataclass(frozen=True)
class Calibration:
    """Potentiometer counts to joint angle: ``angle = direction (counts - zero_counts) / gain``.

    ``counts_per_radian`` (the gain) 0 means not calibrated: angles are NaN and the heater
    cannot be enabled.

    Procedure, once per servo (after assembly, or after the potentiometer was remounted):

    1. Start the node with ``calibration.counts_per_radian:=0.0`` and configure it (it will
       not activate, so the heater stays off); watch ``potentiometer_counts`` on
       ``servo/state``.
    2. Cold stop: with the heater off the antagonist band holds the rocker at its -45 deg
       stop. Note the mean counts over a second: ``c_low``.
    3. Hot stop: turn the horn by hand to the +45 deg stop and hold it there (no heating is
       needed); note ``c_high``. If the stops of your build are not at -45/+45 deg, measure
       their angles with a protractor.
    4. ``Calibration.from_stops(c_low, c_high[, angle_low, angle_high])`` computes the three
       values: gain = ``|c_high - c_low| / (angle_high - angle_low)``, direction = the sign
       of ``c_high - c_low``, zero_counts = ``c_low - direction gain angle_low`` (the mean of
       the two for symmetric stops).
    5. Put them in the node's YAML, restart (or set them while the node is inactive),
       activate, and check that joint_states reads -0.785 and +0.785 rad at the stops.
    """

    zero_counts: float = ADC_FULL_SCALE / 2.0
    counts_per_radian: float = 0.0
    direction: int = 1

    def __post_init__(self):
        if not (math.isfinite(self.zero_counts) and 0.0 <= self.zero_counts <= ADC_FULL_SCALE):
            raise ParameterError('zero_counts', self.zero_counts,
                                 f'must be in [0, {ADC_FULL_SCALE}] counts')
        if not (math.isfinite(self.counts_per_radian) and self.counts_per_radian >= 0.0):
            raise ParameterError('counts_per_radian', self.counts_per_radian,
                                 'must be > 0 counts/rad, or 0 for not calibrated')
        if self.direction not in (1, -1):
            raise ParameterError('direction', self.direction, 'must be +1 or -1')

    @property
    def is_calibrated(self):
        return self.counts_per_radian > 0.0

    def angle(self, counts):
        """Return the joint angle in rad of a potentiometer reading; NaN if not calibrated."""
        if not self.counts_per_radian > 0.0:
            return math.nan
        return self.direction * (counts - self.zero_counts) / self.counts_per_radian

    def counts(self, angle):
        """Return the potentiometer reading expected at a joint angle in rad, as a float."""
        return self.zero_counts + self.direction * angle * self.counts_per_radian

    @classmethod
    def from_stops(cls, counts_low, counts_high, angle_low=-math.pi / 4, angle_high=math.pi / 4):
        """Calibrate from the counts read at two known angles (rad), e.g. the hard stops."""
        if not angle_high > angle_low:
            raise ParameterError('angle_high', angle_high, f'must exceed angle_low={angle_low}')
        span = counts_high - counts_low
        if not abs(span) >= 1.0:
            raise ParameterError('counts_high', counts_high,
                                 f'must differ from counts_low={counts_low}: did the rocker '
                                 'move between the stops?')
        direction = 1 if span > 0 else -1
        gain = abs(span) / (angle_high - angle_low)
        return cls(zero_counts=counts_low - direction * gain * angle_low,
                   counts_per_radian=gain, direction=direction)

    @classmethod
    def from_potentiometer(cls, params):
        """Return the exact calibration of a modelled `plant.PotentiometerParameters`."""
        return cls(zero_counts=float(params.counts_at_zero),
                   counts_per_radian=params.nominal_counts_per_radian * (1.0 + params.gain_error),
                   direction=params.direction)
