"""The truth plant (issue 11, part 2): behaviour the lumped design model does not have."""

import math

from bowden_servo_ros.core.errors import ParameterError
from bowden_servo_ros.core.model import characterisation as ch
from bowden_servo_ros.core.model.plant import DerivedConstants, PlantParameters, SmaServoPlant
from bowden_servo_ros.core.model.plant import reachable_stroke as plant_reachable_stroke
from bowden_servo_ros.core.model.truth import (
    MAX_REVERSAL_POINTS, ReturnPointHysteresis, TruthConstants, TruthParameters, TruthPlant,
    design_parameters, nominal_stress, reachable_stroke, temperature_shift)
import pytest

DT = 1e-3


def operator(params=None, start=22.0):
    p = params or TruthParameters()
    return ReturnPointHysteresis(p.transformation_steepness, p.austenite_centre_temperature,
                                 p.martensite_centre_temperature, start, heating=True)


def sweep(kin, to, step=0.05):
    """Move the operator's input to ``to`` in small steps; return xi."""
    n = max(1, int(math.ceil(abs(to - kin.u) / step)))
    start = kin.u
    for i in range(1, n + 1):
        kin.update(start + (to - start) * i / n)
    return kin.xi


# --- Return-point memory ----------------------------------------------------------------------

def test_ten_small_cycles_leave_xi_where_it_started():
    # The check on the "90 degC" alloy: 93.0-93.5 degC from xi = 0.50.
    params = TruthParameters(austenite_centre_temperature=93.0,
                             martensite_centre_temperature=67.0)
    assert abs(ch.hysteresis_return_point_error(params)) < 1e-9
    kin = operator(params)
    assert sweep(kin, 93.0) == pytest.approx(0.5, abs=1e-9)
    tops, bottoms = [], []
    for _ in range(10):
        tops.append(sweep(kin, 93.5, 0.01))
        bottoms.append(sweep(kin, 93.0, 0.01))
    # The first heating transforms to the major curve's 0.43; cooling back hardly reverses it
    # (the cooling curve lies near C_M), and from then on every cycle is the same closed loop:
    # the "about 0.43", where eq. 3 ratchets to 0.10.
    assert tops[0] == pytest.approx(1.0 / (1.0 + math.exp(0.589 * 0.5)), abs=1e-6)
    assert 0.42 < bottoms[0] < 0.44
    assert max(tops) - min(tops) < 1e-9 and max(bottoms) - min(bottoms) < 1e-9


def test_a_minor_loop_closes_at_its_reversal_point():
    kin = operator()
    sweep(kin, 76.0)          # partly austenite on the major heating curve
    sweep(kin, 60.0)          # reversal, cooling
    at_66 = sweep(kin, 66.0)  # reversal, heating
    sweep(kin, 62.0)          # an inner loop
    assert sweep(kin, 66.0) == pytest.approx(at_66, abs=1e-12)   # it closes
    depth = len(kin.points)
    sweep(kin, 60.0)
    sweep(kin, 66.0)
    assert len(kin.points) == depth   # and leaves no trace


def test_passing_the_outer_reversal_wipes_the_inner_loops_out():
    p = TruthParameters()
    kin = operator(p)
    major = ReturnPointHysteresis(p.transformation_steepness, p.austenite_centre_temperature,
                                  p.martensite_centre_temperature, 22.0, heating=True)
    sweep(kin, 75.0)
    sweep(kin, 55.0)
    sweep(kin, 70.0)
    sweep(kin, 65.0)
    assert len(kin.points) == 5   # the two ends, 75, 55, 70 (cooling from it now)
    # beyond 75 degC: back on the major heating curve, as if the loops never happened
    assert sweep(kin, 78.0) == pytest.approx(sweep(major, 78.0), abs=1e-12)
    assert len(kin.points) == 2


def test_the_memory_is_bounded():
    kin = operator()
    sweep(kin, 74.0)
    amplitude = 20.0
    for _ in range(3 * MAX_REVERSAL_POINTS):
        amplitude *= 0.97
        sweep(kin, 60.0 + 14.0 - amplitude * 0.5, 0.5)
        sweep(kin, 60.0 + 14.0 - amplitude * 0.49, 0.5)
    assert len(kin.points) <= MAX_REVERSAL_POINTS + 2
    assert 0.0 <= kin.xi <= 1.0


def hold_duty(params, angle, seconds=30.0):
    """Hold ``angle`` with a proportional law; return the plant and the mean duty at the end."""
    plant = TruthPlant(params)
    duties = []
    for k in range(int(seconds / DT)):
        duty = min(1.0, max(0.0, 0.3 + 3.0 * (angle - plant.angle)))
        plant.step(duty, DT)
        if k * DT > seconds - 5.0:
            duties.append(duty)
    return plant, sum(duties) / len(duties)


def test_a_duty_ripple_around_a_hold_does_not_drift_the_angle():
    # The lumped plant drifts 23.5 deg in 40 s under this ripple (issue 11).
    plant, mean = hold_duty(TruthParameters(), 0.0)
    angles = []
    for k in range(int(40.0 / DT)):
        ripple = 1.05 if (k // 500) % 2 == 0 else 0.95   # +-5 %, 1 Hz square
        plant.step(mean * ripple, DT)
        if k % 1000 == 999:
            angles.append(plant.angle)
    # after the first seconds the periodic response stays put
    assert abs(angles[-1] - angles[10]) < math.radians(1.0)


# --- The paper's 5 V ------------------------------------------------------------------------

def test_the_tube_servo_moves_through_its_whole_stroke_at_5_volts():
    params = TruthParameters(supply_voltage=5.0)
    rest, full = ch.stroke_angles(params)
    plant = TruthPlant(params)
    plant.run([1.0] * int(30.0 / DT), DT)
    assert plant.angle > rest + 0.95 * (full - rest)
    assert plant.state.extra['tube_temperature'] < 78.0 + temperature_shift(
        params, nominal_stress(params))   # the tube alone stays below the band's end
    cycle = ch.step_cycle(params, 5.0)
    assert cycle.completed and cycle.cycle_time < 30.0


# --- Two thermal nodes ------------------------------------------------------------------------

def test_the_wire_leads_the_tube_on_heating():
    plant = TruthPlant(TruthParameters())
    for _ in range(int(3.0 / DT)):
        plant.step(0.5, DT)
        assert plant.state.temperature > plant.state.extra['tube_temperature']


@pytest.mark.parametrize('has_tube', [True, False])
def test_steady_state_is_power_over_the_series_conductance(has_tube):
    params = TruthParameters(has_tube=has_tube)
    c = TruthConstants.of(params)
    plant = TruthPlant(params)
    duty = 0.4 if has_tube else 0.05
    plant.run([duty] * int(150.0 / DT), DT)
    power = plant.state.heating_power
    assert plant.state.martensite_fraction < 1e-3   # xi, hence R, settled
    rise = plant.state.temperature - params.ambient_temperature
    if has_tube:
        g_ta = params.heat_transfer_coefficient * math.pi * params.tube_outer_diameter \
            * params.wire_length
        assert plant.state.extra['tube_temperature'] - params.ambient_temperature == \
            pytest.approx(power / g_ta, rel=1e-4)
        assert rise == pytest.approx(power / g_ta + power / params.wire_tube_conductance,
                                     rel=1e-4)
    else:
        assert 'tube_temperature' not in plant.state.extra
        assert c.tube_heat_capacity == 0.0
        assert rise == pytest.approx(power / c.conductance, rel=1e-4)


def test_heat_capacities_are_the_facts():
    c = TruthConstants.of(TruthParameters())
    assert c.wire_heat_capacity == pytest.approx(0.053, rel=0.02)   # [derived]
    assert c.tube_heat_capacity == pytest.approx(0.65, rel=0.05)
    assert c.latent_heat_capacity == pytest.approx(1.5, rel=0.05)
    assert c.ambient_conductance == pytest.approx(0.121, rel=0.01)


def test_no_step_size_overshoots_the_physical_bounds():
    for has_tube in (True, False):
        params = TruthParameters(has_tube=has_tube, supply_voltage=15.0)
        plant = TruthPlant(params)
        plant.step(1.0, 1e-3)
        low = params.ambient_temperature
        for dt in (0.1, 1.0, 10.0, 100.0):
            plant.step(1.0, dt)
            s = plant.state
            high = low + s.heating_power / TruthConstants.of(params).conductance
            assert low <= s.temperature <= high * (1 + 1e-9)
            assert 0.0 <= s.martensite_fraction <= 1.0
            plant.step(0.0, dt)
            assert low <= plant.state.temperature <= high


# --- Stress -------------------------------------------------------------------------------------

def test_stress_raises_the_transformation_temperatures():
    light = TruthParameters(has_tube=False)
    r = DerivedConstants.of(light).rocker_arm_radius
    area = DerivedConstants.of(light).wire_area
    heavy = light.with_values(load_torque=2.0 * r)   # +2 N on the wire
    expected = 2.0 / area / light.stress_coefficient   # K, ~6.8 at 6 MPa/K
    assert expected == pytest.approx(6.79, abs=0.05)

    def half_way(params):
        plant = TruthPlant(params)
        for _ in range(int(30.0 / DT)):
            plant.step(0.06, DT)   # the same slow heating for both
            if plant.state.martensite_fraction <= 0.5:
                return plant.state.temperature
        raise AssertionError('never half transformed')

    assert half_way(heavy) - half_way(light) == pytest.approx(expected, abs=0.4)
    assert TruthPlant(heavy).state.extra['temperature_shift'] > \
        TruthPlant(light).state.extra['temperature_shift']


# --- Coulomb friction ---------------------------------------------------------------------------

@pytest.mark.parametrize('force, moves', [(0.4, False), (0.6, True)])
def test_friction_holds_the_rocker_below_its_force(force, moves):
    params = TruthParameters(coulomb_friction=0.5)
    plant = TruthPlant(params)
    plant.run([0.0] * 200, DT)   # at rest
    x0 = plant.state.contraction
    r = plant.constants.rocker_arm_radius
    plant.set_parameters(params.with_values(load_torque=-force * r))  # pulls towards +
    plant.run([0.0] * 1000, DT)
    if moves:
        assert plant.state.contraction - x0 > 1e-6
    else:
        assert plant.state.contraction == x0 and plant.state.contraction_rate == 0.0


# --- The design model, by one rule ---------------------------------------------------------------

def test_design_model_has_the_truth_steady_temperature():
    truth = TruthParameters()
    design = design_parameters(truth)
    assert type(design) is PlantParameters
    assert DerivedConstants.of(design).conductance == pytest.approx(
        TruthConstants.of(truth).conductance, rel=1e-12)
    assert DerivedConstants.of(design).heat_capacity_sensible == pytest.approx(
        TruthConstants.of(truth).wire_heat_capacity + TruthConstants.of(truth).tube_heat_capacity)
    shift = temperature_shift(truth, nominal_stress(truth))
    assert design.austenite_centre_temperature == pytest.approx(
        truth.austenite_centre_temperature + shift)
    a, b = TruthPlant(truth), SmaServoPlant(design)
    for plant in (a, b):
        plant.run([0.5] * int(150.0 / DT), DT)
    assert a.state.temperature == pytest.approx(b.state.temperature, abs=0.05)
    # the same static angle, but for the friction's dead band (0.05 N / K_sma ~ 0.03 deg)
    assert a.angle == pytest.approx(b.angle, abs=math.radians(0.1))


def test_stroke_limits_work_for_the_truth_parameters():
    truth = TruthParameters()
    low, high = reachable_stroke(truth)
    assert low < high
    assert (low, high) == pytest.approx(plant_reachable_stroke(design_parameters(truth)))


# --- Bad input ----------------------------------------------------------------------------------

@pytest.mark.parametrize('name, value', [
    ('wire_tube_conductance', 0.0), ('wire_tube_conductance', 5.0),
    ('stress_coefficient', 0.0), ('reference_stress', -1.0), ('coulomb_friction', 3.0),
    ('coulomb_friction', math.nan), ('damping', -1.0)])
def test_bad_parameters_are_refused_by_name(name, value):
    with pytest.raises(ParameterError, match=name):
        TruthParameters(**{name: value})
    with pytest.raises(ParameterError, match=name):
        TruthParameters().with_values(**{name: value})


def test_the_truth_plant_needs_truth_parameters():
    with pytest.raises(ParameterError, match='params'):
        TruthPlant(PlantParameters())
    with pytest.raises(ParameterError, match='truth'):
        design_parameters(PlantParameters())
