"""The controller's safety and command logic: modes, timeouts and refused references."""

import math

import pytest

from bowden_servo_ros.core.errors import CommandError, ParameterError
from bowden_servo_ros.core.control.supervisor import Mode, Supervisor, SupervisorConfig


def running(sup, t):
    sup.feedback(t)
    return sup.step(t)


def test_idle_until_the_first_command():
    sup = Supervisor()
    d = running(sup, 0.0)
    assert d.mode == Mode.IDLE and not d.run_controller and math.isnan(d.reference)
    sup.command(0.1, 0.01)
    d = running(sup, 0.02)
    assert d.mode == Mode.TRACKING and d.run_controller and d.reset_controller
    assert d.reference == 0.1
    d = running(sup, 0.03)
    assert d.run_controller and not d.reset_controller


@pytest.mark.parametrize('bad', [math.nan, math.inf, -math.inf, 0.8, -0.8, 'x', None])
def test_bad_references_are_refused_and_change_nothing(bad):
    sup = Supervisor()
    sup.command(0.2, 0.0)
    running(sup, 0.0)
    with pytest.raises(CommandError):
        sup.command(bad, 0.01)
    d = running(sup, 0.02)
    assert d.mode == Mode.TRACKING and d.reference == 0.2


def test_limits_are_configurable_and_inclusive():
    sup = Supervisor(SupervisorConfig(position_min_rad=-0.1, position_max_rad=0.3))
    sup.command(0.3, 0.0)
    sup.command(-0.1, 0.0)
    with pytest.raises(CommandError):
        sup.command(0.31, 0.0)


def test_command_timeout_relaxes():
    sup = Supervisor(SupervisorConfig(command_timeout_s=0.5, command_timeout_action='relax'))
    sup.command(0.2, 0.0)
    assert running(sup, 0.4).mode == Mode.TRACKING
    d = running(sup, 0.6)
    assert d.mode == Mode.RELAXED and not d.run_controller
    sup.command(0.1, 0.7)
    d = running(sup, 0.7)
    assert d.mode == Mode.TRACKING and d.reset_controller and d.reference == 0.1


def test_command_timeout_holds_the_last_reference():
    sup = Supervisor(SupervisorConfig(command_timeout_s=0.5, command_timeout_action='hold'))
    sup.command(0.2, 0.0)
    running(sup, 0.1)
    d = running(sup, 0.6)
    assert d.mode == Mode.HOLDING and d.run_controller and not d.reset_controller
    assert d.reference == 0.2


def test_feedback_timeout_turns_off_and_waits_for_a_new_command():
    sup = Supervisor(SupervisorConfig(feedback_timeout_s=0.1, command_timeout_s=0.0))
    sup.command(0.2, 0.0)
    assert running(sup, 0.0).mode == Mode.TRACKING
    d = sup.step(0.2)
    assert d.mode == Mode.FAULT and not d.run_controller and 'feedback' in d.reason
    d = running(sup, 0.3)
    assert d.mode == Mode.IDLE and not d.run_controller
    sup.command(0.1, 0.35)
    d = running(sup, 0.4)
    assert d.mode == Mode.TRACKING and d.reset_controller


def test_disable_and_enable():
    sup = Supervisor()
    sup.command(0.2, 0.0)
    running(sup, 0.0)
    sup.disable(0.1)
    d = running(sup, 0.1)
    assert d.mode == Mode.DISABLED and not d.run_controller
    sup.command(0.1, 0.15)    # accepted, but not run while disabled
    sup.enable(0.2)
    assert running(sup, 0.2).mode == Mode.IDLE   # a command from before enabling is stale
    sup.command(0.1, 0.25)
    d = running(sup, 0.25)
    assert d.mode == Mode.TRACKING and d.reset_controller


def test_start_disabled():
    sup = Supervisor(SupervisorConfig(start_enabled=False))
    sup.command(0.1, 0.0)
    assert running(sup, 0.0).mode == Mode.DISABLED


def test_latched_fault():
    sup = Supervisor()
    sup.command(0.1, 0.0)
    running(sup, 0.0)
    sup.fault('over temperature')
    d = running(sup, 0.01)
    assert d.mode == Mode.FAULT and d.reason == 'over temperature'
    sup.clear_fault()
    sup.command(0.1, 0.02)
    assert running(sup, 0.02).mode == Mode.TRACKING


def test_time_going_backwards_restarts():
    sup = Supervisor()
    sup.command(0.1, 10.0)
    assert running(sup, 10.0).mode == Mode.TRACKING
    d = running(sup, 0.0)          # the bag started again
    assert d.mode == Mode.IDLE and not d.run_controller
    sup.command(0.1, 0.1)
    assert running(sup, 0.1).reset_controller


@pytest.mark.parametrize('changes', [
    {'position_min_rad': 0.5, 'position_max_rad': 0.4},
    {'command_timeout_s': -1.0},
    {'feedback_timeout_s': 0.0},
    {'command_timeout_action': 'panic'},
    {'position_max_rad': math.nan},
    {'start_enabled': 'yes'},
])
def test_bad_configuration_is_refused(changes):
    with pytest.raises(ParameterError):
        SupervisorConfig(**changes)


def test_defaults_lie_inside_the_reachable_stroke():
    from bowden_servo_ros.core.model.plant import PlantParameters, reachable_stroke
    low, high = reachable_stroke(PlantParameters())
    c = SupervisorConfig()
    assert low < c.position_min_rad < c.position_max_rad < high


@pytest.mark.parametrize('position', [1e308, -1e308, math.radians(171.0), math.nan, math.inf])
def test_a_measurement_the_sensor_cannot_read_is_refused(position):
    sup = Supervisor()
    with pytest.raises(CommandError, match='^joint_states refused: '):
        sup.check_feedback(position)
    assert sup.check_feedback(math.radians(-60.0)) == math.radians(-60.0)  # a loaded rest


def stalled_supervisor(reference=0.5):
    sup = Supervisor(SupervisorConfig(command_timeout_s=0.0, stall_timeout_s=2.0,
                                      position_max_rad=0.6))
    sup.command(reference, 0.0)
    t = 0.0
    while not sup.observe(t, 0.1, 1.0, 1.0):
        assert running(sup, t).mode == Mode.TRACKING
        t += 0.1
    assert 1.9 < t < 2.1
    return sup, t


def test_a_stall_turns_the_heater_off_until_a_new_command():
    sup, t = stalled_supervisor()
    d = running(sup, t + 0.1)
    assert d.mode == Mode.FAULT and not d.run_controller and d.reason.startswith('stalled')
    # The same reference again (a sender that streams its target) is not a new command.
    sup.command(0.5, t + 0.2)
    assert running(sup, t + 0.3).mode == Mode.FAULT
    sup.command(0.3, t + 0.4)
    d = running(sup, t + 0.5)
    assert d.mode == Mode.TRACKING and d.reset_controller and d.reference == 0.3


def test_enabling_re_arms_the_stall_guard():
    sup, t = stalled_supervisor()
    sup.disable(t)
    sup.enable(t + 0.1)
    assert running(sup, t + 0.2).mode == Mode.IDLE
    sup.command(0.5, t + 0.3)
    assert running(sup, t + 0.4).mode == Mode.TRACKING


@pytest.mark.parametrize('changes', [{'stall_timeout_s': 0.0}, {'stall_progress_rad': -1.0},
                                     {'feedback_min_rad': 1.0, 'feedback_max_rad': 0.0}])
def test_bad_stall_or_sensor_configuration_is_refused(changes):
    with pytest.raises(ParameterError):
        SupervisorConfig(**changes)
