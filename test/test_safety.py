"""The heater guard: timeout, cap and over-temperature all end in a safe duty."""

import math

from hypothesis import given, settings, strategies as st
import pytest

from bowden_servo_ros.core.errors import ParameterError
from bowden_servo_ros.core.control.safety import (FAULT_DUTY_CAPPED, FAULT_OVER_TEMPERATURE,
                                          FAULT_WATCHDOG_TRIPPED, HeaterGuard,
                                          HeaterSafetyConfig)


def test_no_command_yet_means_heater_off():
    guard = HeaterGuard()
    assert guard.applied_duty(0.0, 22.0) == 0.0
    assert guard.fault_flags == 0


def test_a_stale_command_turns_the_heater_off():
    guard = HeaterGuard(HeaterSafetyConfig(command_timeout=0.1))
    guard.command(0.5, 1.0)
    assert guard.applied_duty(1.09, 22.0) == 0.5
    assert guard.applied_duty(1.11, 22.0) == 0.0
    assert guard.fault_flags & FAULT_WATCHDOG_TRIPPED
    guard.command(0.5, 1.2)
    assert guard.applied_duty(1.2, 22.0) == 0.5 and guard.fault_flags == 0


def test_duty_is_capped():
    guard = HeaterGuard(HeaterSafetyConfig(duty_max=0.4))
    guard.command(0.9, 0.0)
    assert guard.applied_duty(0.0, 22.0) == 0.4
    assert guard.fault_flags == FAULT_DUTY_CAPPED


def test_over_temperature_cuts_until_cooled_by_the_hysteresis():
    guard = HeaterGuard(HeaterSafetyConfig(temperature_limit=100.0, temperature_hysteresis=10.0,
                                           command_timeout=10.0))
    guard.command(1.0, 0.0)
    assert guard.applied_duty(0.0, 99.0) == 1.0
    assert guard.applied_duty(0.1, 100.5) == 0.0
    assert guard.fault_flags & FAULT_OVER_TEMPERATURE
    assert guard.applied_duty(0.2, 95.0) == 0.0, 'still inside the hysteresis band'
    assert guard.applied_duty(0.3, 89.0) == 1.0


@settings(derandomize=True, max_examples=300)
@given(st.lists(st.tuples(st.floats(allow_nan=True, allow_infinity=True),
                          st.floats(0.0, 0.5), st.floats(-50.0, 300.0)), max_size=50))
def test_applied_duty_never_leaves_its_bounds(commands):
    config = HeaterSafetyConfig(duty_max=0.8, temperature_limit=120.0)
    guard = HeaterGuard(config)
    time = 0.0
    for duty, dt, temperature in commands:
        guard.command(duty, time)
        time += dt
        applied = guard.applied_duty(time, temperature)
        assert 0.0 <= applied <= config.duty_max
        if temperature > config.temperature_limit or not math.isfinite(duty):
            assert applied == 0.0


@pytest.mark.parametrize('field, value', [('command_timeout', 0.0), ('duty_max', 1.5),
                                          ('duty_max', 0.0), ('temperature_limit', math.nan),
                                          ('temperature_hysteresis', -1.0)])
def test_bad_limits_are_refused(field, value):
    with pytest.raises(ParameterError, match=field):
        HeaterSafetyConfig(**{field: value})
