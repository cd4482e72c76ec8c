"""Physical invariants of the plant model (core/model/plant.py), for the tube and the bare wire."""

import math

from bowden_servo_ros.core.errors import CommandError
from bowden_servo_ros.core.model.plant import COOLING, DerivedConstants, HEATING, PhaseKinetics, \
    plant_derivatives, PlantParameters, SmaServoPlant, wire_resistance
from hypothesis import given, HealthCheck, settings, strategies as st
import pytest

VARIANTS = {'tube': PlantParameters(), 'bare': PlantParameters(has_tube=False)}


@pytest.fixture(params=sorted(VARIANTS))
def params(request):
    return VARIANTS[request.param]


def run(plant, duty, seconds, dt=1e-3):
    for _ in range(int(round(seconds / dt))):
        plant.step(duty, dt)


def duty_for(params, temperature, xi):
    """Duty whose equilibrium temperature (degC) is ``temperature`` at phase ``xi``."""
    c = DerivedConstants.of(params)
    return (c.conductance * (temperature - params.ambient_temperature)
            * wire_resistance(c, xi) / params.supply_voltage ** 2)


def quasi_static_angle(plant, xi):
    return (plant.params.angle_at_rest
            + plant.equilibrium_contraction(xi) / plant.constants.rocker_arm_radius)


def test_zero_duty_settles_to_ambient_fully_martensite(params):
    plant = SmaServoPlant(params, temperature=150.0)
    assert plant.state.martensite_fraction < 1e-3  # starts austenite
    run(plant, 0.0, 200.0, dt=5e-3)
    s = plant.state
    assert s.temperature == pytest.approx(params.ambient_temperature, abs=1e-4)
    assert s.martensite_fraction == pytest.approx(1.0, abs=1e-6)
    assert s.branch == COOLING
    assert s.heating_power == 0.0
    assert plant.angle == pytest.approx(quasi_static_angle(plant, 1.0), abs=1e-6)
    assert abs(plant.angular_velocity) < 1e-9


def test_default_start_is_ambient_martensite_at_rest(params):
    plant = SmaServoPlant(params)
    assert plant.state.temperature == params.ambient_temperature
    assert plant.state.martensite_fraction == 1.0
    run(plant, 0.0, 1.0)
    assert plant.angle == pytest.approx(quasi_static_angle(plant, 1.0), abs=1e-12)


@pytest.mark.parametrize('regime,xi,offset', [('martensite', 1.0, -30.0),
                                              ('austenite', 0.0, +50.0)])
def test_constant_duty_steady_temperature_off_band(params, regime, xi, offset):
    """Outside the band R is constant, so P = d V^2 / R and T = T_inf + P / (h A_s)."""
    c = DerivedConstants.of(params)
    temperature = params.austenite_centre_temperature + offset
    duty = duty_for(params, temperature, xi)
    plant = SmaServoPlant(params)
    run(plant, duty, 200.0, dt=5e-3)
    power = duty * params.supply_voltage ** 2 / wire_resistance(c, xi)
    assert plant.state.martensite_fraction == pytest.approx(xi, abs=1e-6)
    assert plant.state.heating_power == pytest.approx(power, rel=1e-6)
    assert plant.state.temperature == pytest.approx(
        params.ambient_temperature + power / c.conductance, abs=1e-5)


@pytest.mark.parametrize('fraction_of_band', [0.3, 0.5, 0.8])
def test_constant_duty_steady_temperature_in_band(params, fraction_of_band):
    """Inside the band P depends on xi(T): the balance holds with P taken from the state."""
    c = DerivedConstants.of(params)
    duty = (fraction_of_band * duty_for(params, params.austenite_centre_temperature, 0.0)
            + (1.0 - fraction_of_band) * duty_for(params, params.austenite_centre_temperature,
                                                  1.0))
    plant = SmaServoPlant(params)
    run(plant, duty, 400.0, dt=5e-3)
    s = plant.state
    assert 0.02 < s.martensite_fraction < 0.98  # really inside the band
    assert s.heating_power == pytest.approx(
        duty * params.supply_voltage ** 2 / wire_resistance(c, s.martensite_fraction),
        rel=1e-6)
    assert s.heating_power == pytest.approx(
        c.conductance * (s.temperature - params.ambient_temperature), rel=1e-6)


def test_energy_balance_with_latent_heat(params):
    """Heat in minus heat lost equals sensible plus latent heat stored, to 0.1 %."""
    c = DerivedConstants.of(params)
    duty = duty_for(params, params.austenite_centre_temperature + 30.0, 0.0)
    plant = SmaServoPlant(params)
    dt = 1e-3
    supplied = lost = 0.0
    for _ in range(int(60.0 / dt)):
        before = plant.state.temperature
        plant.step(duty, dt)
        supplied += plant.state.heating_power * dt
        mean = 0.5 * (before + plant.state.temperature)
        lost += c.conductance * (mean - params.ambient_temperature) * dt
    s = plant.state
    assert s.martensite_fraction < 1e-3  # went through the whole transformation
    stored = (c.heat_capacity_sensible * (s.temperature - params.ambient_temperature)
              + c.latent_heat_capacity * (1.0 - s.martensite_fraction))
    assert supplied - lost == pytest.approx(stored, rel=1e-3)


def test_derivatives_match_the_step(params):
    plant = SmaServoPlant(params, temperature=params.austenite_centre_temperature - 2.0)
    plant.kinetics.reinitialise(plant.state.temperature, 0.7, HEATING)
    plant.state.martensite_fraction = 0.7
    s, dt, duty = plant.state, 1e-7, 0.3
    t0, xi0, x0 = s.temperature, s.martensite_fraction, s.contraction
    d_t, d_xi, d_x, _ = plant_derivatives(params, t0, plant.kinetics.slope(t0), xi0, x0,
                                          s.contraction_rate, duty)
    plant.step(duty, dt)
    assert (s.temperature - t0) / dt == pytest.approx(d_t, rel=1e-4)
    assert (s.martensite_fraction - xi0) / dt == pytest.approx(d_xi, rel=1e-3)


def ramp(params, start, end, seconds, plant, dt=1e-2):
    """Move the equilibrium temperature linearly; return (T, xi) after each step."""
    samples = []
    n = int(round(seconds / dt))
    for i in range(n):
        target = start + (end - start) * (i + 1) / n
        plant.step(duty_for(params, target, plant.state.martensite_fraction), dt)
        samples.append((plant.state.temperature, plant.state.martensite_fraction))
    return samples


def fraction_at(samples, temperature, rising):
    """Return xi where the samples first cross ``temperature`` in the given direction."""
    for (t_a, xi_a), (t_b, xi_b) in zip(samples, samples[1:]):
        if (t_a <= temperature < t_b) if rising else (t_a >= temperature > t_b):
            return xi_a + (xi_b - xi_a) * (temperature - t_a) / (t_b - t_a)
    raise AssertionError(f'{temperature} degC never crossed')


def test_major_loop_heating_and_cooling_differ(params):
    """At the same temperature xi is high on the way up and low on the way down."""
    hot = params.austenite_centre_temperature + 40.0
    plant = SmaServoPlant(params)
    up = ramp(params, params.ambient_temperature, hot, 400.0, plant)
    down = ramp(params, hot, params.ambient_temperature, 400.0, plant)
    middle = 0.5 * (params.austenite_centre_temperature + params.martensite_centre_temperature)
    assert fraction_at(up, middle, rising=True) > 0.95
    assert fraction_at(down, middle, rising=False) < 0.05
    # Heating transforms around C_A and cooling around C_M, lagging a little on the ramp.
    assert 0.2 < fraction_at(up, params.austenite_centre_temperature, True) < 0.8
    assert 0.2 < fraction_at(down, params.martensite_centre_temperature, False) < 0.8
    assert down[-1][1] > 0.999


def test_xi_is_continuous_at_reversals_and_minor_loops_form(params):
    """Reverse the heating half-way through the band, several times: xi never jumps."""
    plant = SmaServoPlant(params)
    c_a = params.austenite_centre_temperature
    dt = 1e-3
    trace = []

    def go(duty, until):
        for _ in range(200000):
            before = (plant.state.temperature, plant.state.martensite_fraction,
                      plant.state.branch)
            plant.step(duty, dt)
            trace.append((before, (plant.state.temperature, plant.state.martensite_fraction,
                                   plant.state.branch)))
            if until(plant.state):
                return
        raise AssertionError('the condition was never reached')

    hot = duty_for(params, c_a + 30.0, 0.5)
    go(hot, lambda s: s.martensite_fraction < 0.5)   # half-way through M -> A
    reversal = plant.state.martensite_fraction
    go(0.0, lambda s: s.temperature < c_a - 8.0)      # cool a little: a minor loop
    inside = plant.state.martensite_fraction
    go(hot, lambda s: s.temperature > c_a - 4.0)      # and heat again
    go(0.0, lambda s: s.temperature < params.ambient_temperature + 1.0)

    # Well above C_M the cooling branch hardly moves: xi stays near the reversal value,
    # between the major heating branch (xi ~ 1 there) and the major cooling one (~0).
    assert abs(inside - reversal) < 0.05
    reversals = [(a, b) for a, b in trace if a[2] != b[2]]
    assert len(reversals) >= 3
    for (t_a, xi_a, _), (t_b, xi_b, _) in reversals:
        assert abs(xi_b - xi_a) <= 0.6 * abs(t_b - t_a) + 1e-9  # |dxi/dT| <= k / 4 ~ 0.15/K
    assert max(abs(b[1] - a[1]) for a, b in trace) < 0.01
    assert plant.state.martensite_fraction > 0.999  # a full cooling wipes the memory


def test_kinetics_reinitialisation_keeps_xi_and_slope_is_the_derivative():
    p = PlantParameters()
    for branch in (HEATING, COOLING):
        for temperature in (40.0, 70.0, 80.0, 93.0, 120.0):
            for xi in (0.0, 0.1, 0.5, 0.9, 1.0):
                kin = PhaseKinetics(p, temperature, xi=xi, branch=branch)
                assert kin.fraction(temperature) == pytest.approx(xi, abs=1e-12)
                if 0.0 < xi < 1.0:
                    h = 1e-5
                    numeric = (kin.fraction(temperature + h) - kin.fraction(temperature - h)) \
                        / (2 * h)
                    assert kin.slope(temperature) == pytest.approx(numeric, rel=1e-4,
                                                                   abs=1e-12)


def test_no_failure_at_extreme_temperatures():
    """A bare wire at 15 V runs away to thousands of degC; reversals there must still work."""
    p = PlantParameters(has_tube=False, supply_voltage=15.0)
    plant = SmaServoPlant(p)
    for duty in (1.0, 0.9, 1.0, 0.5, 1.0):
        run(plant, duty, 10.0, dt=1e-2)
        assert math.isfinite(plant.state.temperature)
        assert 0.0 <= plant.state.martensite_fraction <= 1.0
    assert plant.state.temperature > 2000.0
    kin = PhaseKinetics(p, 5000.0, xi=0.0, branch=HEATING)
    assert kin.fraction(6000.0) == 0.0 and kin.slope(6000.0) == 0.0


@pytest.mark.parametrize('dt', [-1e-3, math.nan, math.inf])
def test_step_refuses_bad_time_steps(dt):
    with pytest.raises(CommandError, match='dt='):
        SmaServoPlant().step(0.5, dt)


def test_set_parameters_keeps_the_state_continuous():
    plant = SmaServoPlant()
    while plant.state.martensite_fraction > 0.5:
        plant.step(0.6, 1e-3)
    xi = plant.state.martensite_fraction
    plant.set_parameters(plant.params.with_values(austenite_centre_temperature=95.0,
                                                  supply_voltage=12.0))
    assert plant.kinetics.fraction(plant.state.temperature) == pytest.approx(xi, abs=1e-12)
    plant.step(0.6, 1e-3)
    assert abs(plant.state.martensite_fraction - xi) < 1e-2


DUTIES = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                   st.sampled_from([math.nan, math.inf, -math.inf, -1.0, 0.0, 0.3, 1.0, 7.0]),
                   st.floats(0.0, 1.0))


@settings(derandomize=True, max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(has_tube=st.booleans(), voltage=st.sampled_from([5.0, 10.0, 15.0]),
       dt=st.sampled_from([1e-3, 1e-2, 5e-2]),
       program=st.lists(st.tuples(DUTIES, st.integers(1, 400)), min_size=1, max_size=12))
def test_states_stay_within_physical_bounds(has_tube, voltage, dt, program):
    """For any command sequence: T_inf <= T <= T_inf + V^2 / (R_min h A_s), 0 <= xi, d <= 1."""
    p = PlantParameters(has_tube=has_tube, supply_voltage=voltage)
    c = DerivedConstants.of(p)
    r_min = min(c.resistance_martensite, c.resistance_austenite)
    t_max = p.ambient_temperature + voltage ** 2 / (r_min * c.conductance)
    plant = SmaServoPlant(p)
    rest = quasi_static_angle(plant, 1.0)
    full = quasi_static_angle(plant, 0.0)
    margin = math.radians(0.5)
    for duty, steps in program:
        for _ in range(steps):
            plant.step(duty, dt)
            s = plant.state
            assert p.ambient_temperature <= s.temperature <= t_max * (1.0 + 1e-12)
            assert 0.0 <= s.martensite_fraction <= 1.0
            assert 0.0 <= s.duty <= 1.0
            assert 0.0 <= s.heating_power <= voltage ** 2 / r_min * (1.0 + 1e-12)
            assert rest - margin <= plant.angle <= full + margin
            assert math.isfinite(plant.angular_velocity)


def test_the_reachable_stroke_of_the_shipped_device():
    """Rest (fully martensite, heater off) -48.3 deg, fully austenite +43.9 deg: a +45 deg
    reference is never reached. A load torque shifts both ends down."""
    from bowden_servo_ros.core.model.plant import reachable_stroke
    low, high = reachable_stroke(PlantParameters())
    assert math.degrees(low) == pytest.approx(-48.28, abs=0.01)
    assert math.degrees(high) == pytest.approx(43.87, abs=0.01)
    loaded = reachable_stroke(PlantParameters(load_torque=0.04))
    assert loaded[0] < low and loaded[1] < high
    # They are where the plant comes to rest: cold and heater off, then at full heat.
    plant = SmaServoPlant(PlantParameters())
    assert plant.angle == pytest.approx(low, abs=1e-9)
    for _ in range(30_000):
        plant.step(1.0, 1e-3)
    assert plant.angle == pytest.approx(high, abs=math.radians(0.01))


@pytest.mark.parametrize('name, value', [
    ('ambient_temperature', -300.0), ('ambient_temperature', 1e6), ('ambient_temperature', 86.0),
    ('supply_voltage', 1e6), ('supply_voltage', 30.0), ('supply_voltage', -1.0),
    ('load_torque', 1e9), ('load_torque', -0.05), ('load_torque', 0.044),
    ('wire_diameter', 1.0), ('heat_transfer_coefficient', 1e5), ('stroke_angle', 10.0),
    ('recoverable_strain', 0.5), ('antagonist_preload', -1.0), ('effective_mass', 1e3),
])
def test_values_outside_the_physical_range_are_refused_with_the_reason(name, value):
    from bowden_servo_ros.core.errors import ParameterError
    with pytest.raises(ParameterError, match=f'^parameter {name}=.* refused: must be'):
        PlantParameters(**{name: value})


def test_the_load_is_bounded_by_the_wire_at_its_safe_stress():
    from bowden_servo_ros.core.model.plant import SAFE_STRESS, safe_load_torque
    p = PlantParameters()
    # 172 MPa on 0.0491 mm^2 is 8.44 N, on the model's 5.09 mm arm 43 N mm; at the paper's
    # 180 MPa 45 N mm (the paper's 49 N mm implies a 5.5 mm arm [derived]).
    assert safe_load_torque(p) == pytest.approx(0.0430, abs=1e-4)
    assert safe_load_torque(p) * 180e6 / SAFE_STRESS == pytest.approx(0.045, abs=1e-3)
    assert PlantParameters(load_torque=0.043).load_torque == 0.043
    thick = PlantParameters(wire_diameter=0.5e-3, load_torque=0.1)   # a thicker wire carries more
    assert thick.load_torque == 0.1


@pytest.mark.parametrize('changes', [{'counts_at_zero': 5000.0}, {'counts_at_zero': -1.0},
                                     {'gain_error': 0.9}, {'noise_counts': 1e9}])
def test_potentiometer_values_outside_its_range_are_refused(changes):
    from bowden_servo_ros.core.errors import ParameterError
    from bowden_servo_ros.core.model.plant import PotentiometerParameters
    with pytest.raises(ParameterError):
        PotentiometerParameters(**changes)
