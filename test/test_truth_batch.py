"""TruthBatch (issues 12 and 13): N truth plants stepped together equal N scalar TruthPlants."""

import math
import random

import numpy as np
import pytest

from bowden_servo_ros.core.errors import CommandError, ParameterError
from bowden_servo_ros.core.model.plant import PlantParameters
from bowden_servo_ros.core.model.truth import (
    MAX_REVERSAL_POINTS, ReturnPointHysteresis, TruthParameters, TruthPlant)
from bowden_servo_ros.core.model.truth_batch import ReturnPointBatch, TruthBatch

DT = 5e-3   # s: equivalence, not accuracy, is tested; a coarse step keeps the test fast
TOL = 1e-9   # rad, K and xi, absolute (seen: 7e-14 rad, 1.4e-12 K, 4e-14)


def duty_program(seed, seconds, dt=DT):
    """Seeded duty pieces: sines (shallow reversals), square steps, random levels and noise."""
    rng = random.Random(seed)
    steps = int(round(seconds / dt))
    duties = []
    while len(duties) < steps:
        length = rng.randint(100, 800)
        kind = rng.randrange(4)
        if kind == 0:
            f, mean, amp = rng.uniform(0.1, 3.0), rng.uniform(0.2, 0.6), rng.uniform(0.05, 0.5)
            piece = [mean + amp * math.sin(2 * math.pi * f * i * dt) for i in range(length)]
        elif kind == 1:
            low, high, half = rng.random() * 0.3, 0.4 + rng.random() * 0.6, rng.randint(20, 200)
            piece = [high if (i // half) % 2 else low for i in range(length)]
        elif kind == 2:
            piece = [rng.random()] * length
        else:
            piece = [rng.random() for _ in range(length)]
        duties.extend(piece)
    return duties[:steps]


def nested_program(seconds, dt=DT, warm=8.0, mean=0.5, f=4.0, decay=0.92):
    """A hold, then an oscillation decaying by ``decay`` per cycle: loops nested ever deeper."""
    def duty(t):
        if t < warm:
            return mean
        c = (t - warm) * f
        return mean * (1.0 + 0.9 * decay ** c * math.sin(2 * math.pi * c))
    return [duty(i * dt) for i in range(int(round(seconds / dt)))]


def compare(params, temperatures, duties, dt=DT):
    """Step a batch and the scalar plants with ``duties`` (T, N); return the largest
    differences (angle rad, wire and tube temperature K, xi), the batch, the plants and the
    deepest stack each plant had after a step."""
    batch = TruthBatch(params, temperatures)
    plants = [TruthPlant(p, t) for p, t in zip(params, temperatures)]
    worst = np.zeros(4)
    deepest = np.zeros(len(plants), dtype=int)

    def check():
        for i, plant in enumerate(plants):
            s = plant.state
            tube = s.extra.get('tube_temperature', math.nan)
            diff = (abs(batch.angle[i] - plant.angle),
                    abs(batch.temperature[i] - s.temperature),
                    0.0 if math.isnan(tube) and math.isnan(batch.tube_temperature[i])
                    else abs(batch.tube_temperature[i] - tube),
                    abs(batch.martensite_fraction[i] - s.martensite_fraction))
            np.maximum(worst, diff, out=worst)

    check()
    for row in duties:
        batch.step(row, dt)
        for plant, duty in zip(plants, row):
            plant.step(duty, dt)
        check()
        np.maximum(deepest, batch.kinetics.depth, out=deepest)
    return worst, batch, plants, deepest


def test_one_plant_equals_the_truth_plant():
    duties = np.array(duty_program(1, 20.0))[:, None]
    worst, batch, _, _ = compare([TruthParameters()], [None], duties)
    assert worst[0] <= TOL and worst[1] <= TOL and worst[3] <= TOL
    assert batch.kinetics.reversals > 10 and batch.kinetics.wipe_outs > 0


def test_five_different_plants_equal_their_truth_plants():
    params = [
        TruthParameters(),
        # bare wire at 3 V, loops nested until the stack's capacity rule drops pairs
        TruthParameters(has_tube=False, supply_voltage=3.0),
        TruthParameters(austenite_centre_temperature=80.0, martensite_centre_temperature=55.0,
                        heat_transfer_coefficient=60.0, coulomb_friction=0.3),
        TruthParameters(supply_voltage=7.0, load_torque=0.01, ambient_temperature=30.0,
                        wire_tube_conductance=0.1, reference_stress=50e6),
        # bare wire in its transformation band, loops nested deep
        TruthParameters(has_tube=False, supply_voltage=3.0, ambient_temperature=25.0,
                        bare_wire_heat_transfer_coefficient=110.0),
    ]
    temperatures = [None, 70.0, None, 45.0, None]
    seconds = 24.0
    random_duties = [duty_program(seed, seconds) for seed in (2, 3, 4)]
    duties = np.array([random_duties[0], nested_program(seconds), random_duties[1],
                       random_duties[2], nested_program(seconds, mean=0.33, f=2.0, warm=12.0)]).T
    worst, batch, plants, deepest = compare(params, temperatures, duties)
    assert worst[0] <= TOL and worst[1] <= TOL and worst[2] <= TOL
    assert worst[3] <= TOL
    kin = batch.kinetics
    # every path of the stack was taken: reversals, wipe-outs, the capacity rule
    assert deepest.max() == MAX_REVERSAL_POINTS + 2 and kin.capacity_drops > 0
    assert kin.wipe_outs > 10 and kin.reversals > 100
    assert max(len(p.kinetics.points) for p in plants) == MAX_REVERSAL_POINTS + 2
    # the deep plant in the band: its loops change xi, not only the flat tails
    assert kin.depth[4] >= 20 and 0.05 < batch.martensite_fraction[4] < 0.95
    # and the stacks are the scalar's, point for point
    for i, plant in enumerate(plants):
        points = plant.kinetics.points
        assert kin.depth[i] == len(points)
        assert kin.points_u[i, :len(points)] == pytest.approx([q[0] for q in points],
                                                              abs=1e-9)
        assert kin.points_xi[i, :len(points)] == pytest.approx([q[1] for q in points],
                                                               abs=1e-12)


def test_initial_state_is_the_truth_plants():
    params = [TruthParameters(), TruthParameters(has_tube=False, load_torque=0.02),
              TruthParameters(reference_stress=80e6)]
    for temperatures in ([None, None, None], [60.0, 75.0, None]):
        batch = TruthBatch(params, temperatures)
        for i, (p, t) in enumerate(zip(params, temperatures)):
            plant = TruthPlant(p, t)
            s = plant.state
            assert batch.temperature[i] == s.temperature
            assert batch.martensite_fraction[i] == pytest.approx(s.martensite_fraction,
                                                                 abs=1e-15)
            assert batch.contraction[i] == pytest.approx(s.contraction, rel=1e-14)
            assert batch.contraction_rate[i] == 0.0
            assert batch.wire_stress[i] == pytest.approx(s.extra['wire_stress'], rel=1e-14)
            assert batch.temperature_shift[i] == pytest.approx(s.extra['temperature_shift'],
                                                               rel=1e-14, abs=1e-15)
            assert batch.kinetics.u[i] == pytest.approx(plant.kinetics.u, rel=1e-15)
            assert bool(batch.kinetics.heating[i]) == plant.kinetics.heating
            assert math.isnan(batch.tube_temperature[i]) == (not p.has_tube)
    assert TruthBatch(params).time == 0.0


def test_the_batched_operator_is_the_scalar_one_through_capacity_and_wipe_out():
    # Inputs straight into the operators: an oscillation nested 50 deep around C_A (the
    # capacity rule drops pairs from the 33rd), a sweep that wipes out every loop, then a
    # random walk with repeated inputs (no move) and small reversals.
    # the fourth, steep and 100 K up, saturates its logistic (|z| > 700): zero-span branches
    ks, c_as, c_ms = [0.589, 1.2, 0.3, 5.0], [73.0, 80.0, 60.0, 73.0], [47.0, 50.0, 40.0, 47.0]
    rng = np.random.default_rng(7)
    inputs = [73.0 + 12.0 * 0.95 ** (j / 20.0) * math.sin(2 * math.pi * j / 40.0)
              for j in range(2000)]
    inputs += list(np.linspace(inputs[-1], 130.0, 50)) + list(np.linspace(130.0, 20.0, 80))
    walk = 60.0 + np.cumsum(rng.normal(0.0, 0.8, 1500) * (rng.random(1500) < 0.7))
    inputs += list(walk)
    scalar = [ReturnPointHysteresis(k, c_a, c_m, 22.0, heating=True)
              for k, c_a, c_m in zip(ks, c_as, c_ms)]
    batch = ReturnPointBatch(ks, c_as, c_ms, [22.0] * 4, [True] * 4)
    assert batch.xi == pytest.approx([kin.xi for kin in scalar], abs=1e-15)
    deepest = 0
    offsets = np.array([0.0, 5.0, -10.0, 100.0])
    for u in inputs:
        us = u + offsets
        xi = batch.update(us)
        for i, kin in enumerate(scalar):
            assert xi[i] == pytest.approx(kin.update(us[i]), abs=1e-12)
        deepest = max(deepest, max(len(kin.points) for kin in scalar))
    assert deepest == MAX_REVERSAL_POINTS + 2
    assert batch.capacity_drops > 0 and batch.wipe_outs > 30
    for i, kin in enumerate(scalar):
        assert batch.depth[i] == len(kin.points)
        assert list(batch.points_u[i, :len(kin.points)]) == [q[0] for q in kin.points]


def test_duty_is_clamped_like_the_truth_plant_and_a_scalar_is_broadcast():
    duties = [math.nan, -1.0, 2.0, math.inf, -math.inf, 0.5]
    params = [TruthParameters()] * len(duties)
    batch = TruthBatch(params)
    plants = [TruthPlant(p) for p in params]
    for _ in range(200):
        batch.step(np.array(duties), 1e-3)
        for plant, duty in zip(plants, duties):
            plant.step(duty, 1e-3)
    assert list(batch.duty) == [0.0, 0.0, 1.0, 1.0, 0.0, 0.5]
    for i, plant in enumerate(plants):
        assert batch.temperature[i] == pytest.approx(plant.state.temperature, abs=1e-9)
        assert batch.angle[i] == pytest.approx(plant.angle, abs=1e-12)
        assert batch.heating_power[i] == pytest.approx(plant.state.heating_power, rel=1e-12)
    assert batch.temperature[0] == batch.temperature[1] == batch.temperature[4]
    assert batch.temperature[2] == batch.temperature[3] > batch.temperature[5]
    # a scalar duty for every plant
    both = TruthBatch([TruthParameters(), TruthParameters(has_tube=False)])
    both.step(0.7, 1e-3)
    assert list(both.duty) == [0.7, 0.7]


def test_dt_zero_changes_nothing_and_a_bad_dt_or_duty_shape_is_refused():
    batch = TruthBatch([TruthParameters(), TruthParameters(has_tube=False)])
    batch.step([0.5, 0.5], 1e-3)
    before = {name: np.copy(getattr(batch, name)) for name in (
        'temperature', 'tube_temperature', 'martensite_fraction', 'contraction',
        'contraction_rate', 'heating_power', 'wire_stress', 'duty')}
    time = batch.time
    batch.step([1.0, 1.0], 0.0)
    assert batch.time == time
    for name, value in before.items():
        np.testing.assert_array_equal(getattr(batch, name), value)
    for dt in (-1e-3, math.nan, math.inf, -math.inf):
        with pytest.raises(CommandError):
            batch.step([0.5, 0.5], dt)
    with pytest.raises(CommandError):
        batch.step([0.5, 0.5, 0.5], 1e-3)
    with pytest.raises(CommandError):
        batch.run(np.zeros((3, 3)), 1e-3)
    assert batch.time == time


def test_bare_wires_without_friction_equal_their_truth_plants():
    # all bare (no tube path at all) and no friction anywhere (its stages skipped)
    params = [TruthParameters(has_tube=False, coulomb_friction=0.0),
              TruthParameters(has_tube=False, coulomb_friction=0.0, supply_voltage=4.0,
                              load_torque=-0.01)]
    duties = np.array([duty_program(8, 10.0), duty_program(9, 10.0)]).T
    worst, batch, _, _ = compare(params, [None, 50.0], duties)
    assert worst[0] <= TOL and worst[1] <= TOL and worst[3] <= TOL
    assert np.isnan(batch.tube_temperature).all() and batch.kinetics.reversals > 10


def test_run_gives_the_angle_after_each_step():
    params = [TruthParameters(), TruthParameters(has_tube=False)]
    duties = np.array([duty_program(5, 2.0), duty_program(6, 2.0)]).T
    angles = TruthBatch(params).run(duties, DT)
    assert angles.shape == duties.shape
    stepped = TruthBatch(params)
    for row, expected in zip(duties, angles):
        stepped.step(row, DT)
        np.testing.assert_array_equal(stepped.angle, expected)
    # one duty for all plants
    same = TruthBatch(params).run(duties[:, 0], DT)
    assert same.shape == duties.shape
    assert same[-1, 0] == angles[-1, 0]
    plant = TruthPlant(params[1])
    assert same[-1, 1] == pytest.approx(plant.run(duties[:, 0], DT)[-1], abs=1e-12)


def test_only_truth_parameters_are_taken():
    with pytest.raises(ParameterError):
        TruthBatch([TruthParameters(), PlantParameters()])
    with pytest.raises(ParameterError):
        TruthBatch([])
    with pytest.raises(ParameterError):
        TruthBatch([TruthParameters()], [None, None])
