"""The heater's host-independent safety rules, as the simulator applies them.

The rules mirror the firmware's (firmware/PROTOCOL.md): a heater command older than the
timeout turns the heater off, the duty is clipped to a cap, and an over-temperature cuts the
heater until the wire has cooled by a hysteresis band. Heater off is the safe state, so every
doubt (no command yet, a command that is not finite) ends in duty 0.
"""

from dataclasses import dataclass
import math

from bowden_servo_ros.core.errors import ParameterError

FAULT_WATCHDOG_TRIPPED = 1
FAULT_DUTY_CAPPED = 2
FAULT_THERMAL_BUDGET_SPENT = 4
FAULT_POTENTIOMETER_OPEN = 8
FAULT_POTENTIOMETER_SHORTED = 16
FAULT_RESET = 32
FAULT_OVER_TEMPERATURE = 64
FAULT_LINK_LOST = 128


@dataclass(frozen=True)
class HeaterSafetyConfig:
    """Limits of the heater guard."""

    command_timeout: float = 0.1          # s without a fresh command -> duty 0
    duty_max: float = 1.0                 # cap on the applied duty, in (0, 1]
    temperature_limit: float = 130.0      # degC: the heater is cut above it
    temperature_hysteresis: float = 10.0  # K the wire must cool before heating again

    def __post_init__(self):
        if not (math.isfinite(self.command_timeout) and self.command_timeout > 0.0):
            raise ParameterError('command_timeout', self.command_timeout, 'must be > 0 s')
        if not 0.0 < self.duty_max <= 1.0:
            raise ParameterError('duty_max', self.duty_max, 'must be in (0, 1]')
        if not math.isfinite(self.temperature_limit):
            raise ParameterError('temperature_limit', self.temperature_limit, 'must be finite')
        if not (math.isfinite(self.temperature_hysteresis) and self.temperature_hysteresis >= 0):
            raise ParameterError('temperature_hysteresis', self.temperature_hysteresis,
                                 'must be >= 0 K')


class HeaterGuard:
    """Turns the commanded duty into the duty the heater may apply, with fault flags."""

    def __init__(self, config=None):
        self.config = config or HeaterSafetyConfig()
        self.commanded_duty = 0.0
        self.command_time = None
        self.over_temperature = False
        self.fault_flags = 0

    def command(self, duty, time):
        """Record a heater command at ``time`` (s); a non-finite duty counts as 0."""
        self.commanded_duty = min(1.0, max(0.0, duty)) if math.isfinite(duty) else 0.0
        self.command_time = time

    def applied_duty(self, time, temperature):
        """Duty allowed at ``time`` (s) with the wire at ``temperature`` (degC)."""
        c = self.config
        flags = 0
        if temperature > c.temperature_limit:
            self.over_temperature = True
        elif temperature < c.temperature_limit - c.temperature_hysteresis:
            self.over_temperature = False
        duty = self.commanded_duty
        if self.command_time is None or time - self.command_time > c.command_timeout:
            duty = 0.0
            if self.command_time is not None:
                flags |= FAULT_WATCHDOG_TRIPPED
        if duty > c.duty_max:
            duty = c.duty_max
            flags |= FAULT_DUTY_CAPPED
        if self.over_temperature:
            duty = 0.0
            flags |= FAULT_OVER_TEMPERATURE
        self.fault_flags = flags
        return duty
