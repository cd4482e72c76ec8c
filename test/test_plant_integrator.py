"""Accuracy, order and stiff stability of the plants' steps at the simulator's 1 ms step.

Both plants: the lumped design model (`SmaServoPlant`) and the truth plant the simulator runs
(`TruthPlant`).
"""

import math
import time

from bowden_servo_ros.core.model.characterisation import configurations, integrator_error, \
    representative_runs, stroke_angles
from bowden_servo_ros.core.model.plant import PlantParameters, SmaServoPlant
import pytest

# Largest errors of the 1 ms step against a 0.1 ms one (measured: see bench_plant.py), with
# a margin of about 2. 'full pulse' on the bare wire heats at up to ~460 K/s, past Dynalloy's
# rating. The truth plant's are larger: its stress shift is taken at the start of each step
# and its friction and reversals are first order.
LIMITS = {  # (angle deg, temperature K, phase fraction)
    ('lumped', 'tube', 'step heat'): (1e-4, 1e-5, 1e-3),
    ('lumped', 'tube', 'sine duty'): (1e-4, 1e-5, 1e-3),
    ('lumped', 'tube', 'full pulse'): (1e-3, 1e-4, 1e-3),
    ('lumped', 'bare', 'step heat'): (1e-4, 1e-4, 1e-3),
    ('lumped', 'bare', 'sine duty'): (1e-4, 1e-4, 1e-3),
    ('lumped', 'bare', 'full pulse'): (0.05, 0.03, 1e-3),
    ('truth', 'tube', 'step heat'): (7e-3, 2e-4, 1e-4),      # measured 3.4e-3, 8.5e-5, 3.7e-5
    ('truth', 'tube', 'full pulse'): (0.07, 2e-3, 1e-3),     # 3.6e-2, 9.4e-4, 3.9e-4
    ('truth', 'bare', 'sine duty'): (0.025, 9e-3, 3e-4),     # 1.1e-2, 4.4e-3, 1.2e-4
    ('truth', 'bare', 'full pulse'): (0.2, 0.02, 2.5e-3),    # 0.10, 9.9e-3, 1.1e-3
}


def variants(plant):
    """The tube and bare-wire parameters of the lumped plant or of the truth plant."""
    return configurations(PlantParameters() if plant == 'lumped' else None)


@pytest.mark.parametrize('plant,config,run', sorted(LIMITS))
def test_one_millisecond_step_against_a_ten_times_finer_one(plant, config, run,
                                                             record_property):
    params = variants(plant)[config]
    duty, duration = representative_runs(params)[run]
    error = integrator_error(params, duty, duration, dt=1e-3, refinement=10)
    angle_limit, temperature_limit, fraction_limit = LIMITS[plant, config, run]
    record_property('max_angle_error_deg', math.degrees(error.angle))
    record_property('max_temperature_error_K', error.temperature)
    assert math.degrees(error.angle) < angle_limit, error
    assert error.temperature < temperature_limit, error
    assert error.fraction < fraction_limit, error


@pytest.mark.parametrize('config', ['tube', 'bare'])
def test_the_lumped_scheme_is_second_order(config):
    """Halving the step quarters both the temperature and the angle error (the truth plant's
    first-order parts, stress and reversals, leave it no clean order: bench_plant.py)."""
    params = variants('lumped')[config]
    duty, _ = representative_runs(params)['sine duty']
    # 25 s: the first heating through the whole band and the cooling back
    coarse = integrator_error(params, duty, 25.0, dt=2e-3, refinement=10)
    fine = integrator_error(params, duty, 25.0, dt=1e-3, refinement=5)
    assert coarse.temperature / fine.temperature > 3.5
    assert coarse.angle / fine.angle > 3.5


def slowest_mechanical_decay(params):
    """|Re| of the slower mechanical eigenvalue (1/s), fully martensite."""
    plant = SmaServoPlant(params)
    k = (plant.constants.stiffness_martensite + params.antagonist_stiffness) \
        / params.effective_mass
    b = params.damping / params.effective_mass
    discriminant = b * b / 4.0 - k
    return b / 2.0 - math.sqrt(discriminant) if discriminant > 0.0 else b / 2.0


STIFFNESS_CASES = [(1.0, 20.0), (1e-4, 20.0), (1e-4, 0.01), (1.0, 0.5)]


@pytest.mark.parametrize('mass_factor,damping', STIFFNESS_CASES)
def test_a_kick_decays_at_least_as_fast_as_the_physics(mass_factor, damping):
    """Modes up to ~120000 rad/s, nearly undamped, at 1 ms: nothing grows.

    The modes that the step cannot resolve are damped at once (L-stability).
    """
    params = PlantParameters(effective_mass=5e-3 * mass_factor, damping=damping)
    plant = SmaServoPlant(params)
    plant.state.contraction_rate = 1.0  # a kick of ~200 rad/s on the rocker
    kick = plant.angular_velocity
    decay = slowest_mechanical_decay(params)
    for k in range(300):
        plant.step(0.0, 1e-3)
        envelope = kick * (1.1 * math.exp(-decay * (k + 1) * 1e-3) + 0.01)
        assert abs(plant.angular_velocity) <= envelope, k
    assert abs(plant.angular_velocity) < 1e-3 * kick


@pytest.mark.parametrize('mass_factor,damping', STIFFNESS_CASES)
def test_a_full_stroke_neither_rings_nor_overshoots(mass_factor, damping):
    params = PlantParameters(effective_mass=5e-3 * mass_factor, damping=damping)
    rest, full = stroke_angles(params)
    plant = SmaServoPlant(params)
    low = high = plant.angle
    for k in range(40000):
        plant.step(1.0 if k < 8000 else 0.0, 1e-3)
        low = min(low, plant.angle)
        high = max(high, plant.angle)
    margin = math.radians(0.1)
    assert full - math.radians(1.0) < high <= full + margin
    assert low >= rest - margin
    assert plant.angle == pytest.approx(rest, abs=1e-6)
    assert abs(plant.angular_velocity) < 1e-6


def test_mechanics_rest_exactly_at_equilibrium():
    plant = SmaServoPlant()
    x = plant.state.contraction
    for _ in range(1000):
        plant.step(0.0, 1e-3)
    assert plant.state.contraction == pytest.approx(x, abs=1e-15)
    assert plant.state.contraction_rate == pytest.approx(0.0, abs=1e-12)


def test_zero_step_changes_nothing_but_records_the_duty():
    plant = SmaServoPlant()
    before = (plant.state.temperature, plant.state.martensite_fraction,
              plant.state.contraction)
    plant.step(0.7, 0.0)
    assert (plant.state.temperature, plant.state.martensite_fraction,
            plant.state.contraction) == pytest.approx(before, abs=1e-15)
    assert plant.state.duty == 0.7


def test_sixty_seconds_at_one_kilohertz_is_fast():
    """The benchmark asks for <= 0.5 s; this loose bound only catches gross regressions."""
    plant = SmaServoPlant()
    start = time.perf_counter()
    for k in range(60000):
        plant.step(0.5 + 0.5 * math.sin(k * 6.283e-4), 1e-3)
    assert time.perf_counter() - start < 2.0
