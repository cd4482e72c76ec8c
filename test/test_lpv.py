"""LPV snapshots and the design drawn from them: signs, orders, and consistency with the plant."""

import math

import numpy as np
import pytest

from bowden_servo_ros.core.model.lpv import (
    HoldCurve, design_controller, linearise, lpv_table, relative_degree, snapshot)
from bowden_servo_ros.core.model.plant import (
    COOLING, DerivedConstants, HEATING, PlantParameters, SmaServoPlant)
from bowden_servo_ros.tools import lpv_table as lpv_tool

TUBE = PlantParameters()
BARE = PlantParameters(has_tube=False)


@pytest.fixture(scope='module', params=[TUBE, BARE], ids=['tube', 'bare'])
def table(request):
    return request.param, lpv_table(request.param)


def test_thermal_pole_is_dominant_and_stable(table):
    params, rows = table
    for s in rows:
        assert s.thermal_pole < 0.0
        for p in s.mechanical_poles:
            assert p.real < 0.0
            assert abs(p.real) > 100.0 * abs(s.thermal_pole)


def test_latent_heat_slows_the_thermal_pole_by_c_eff(table):
    params, rows = table
    c = DerivedConstants.of(params)
    for s in rows:
        c_eff = c.heat_capacity_sensible + c.latent_heat_capacity * abs(s.xi_slope)
        assert s.thermal_pole == pytest.approx(-c.conductance / c_eff, rel=1e-4)
        assert s.latent_shift >= 1.0 - 1e-9
    peak = max(rows, key=lambda s: abs(s.xi_slope))
    assert peak.latent_shift > 1.1


def test_bare_wire_feels_latent_heat_more_than_the_tube():
    tube = max(s.latent_shift for s in lpv_table(TUBE))
    bare = max(s.latent_shift for s in lpv_table(BARE))
    assert bare > 2.0 * tube


def test_relative_degree_is_three_inside_the_transformation(table):
    params, rows = table
    for s in rows:
        assert s.relative_degree == (3 if s.xi_slope != 0.0 else 0)


def test_heating_raises_the_angle(table):
    params, rows = table
    for s in rows:
        if s.xi_slope != 0.0:
            assert s.dc_gain > 0.0 and s.rate_gain > 0.0
            assert s.heating_rate > 0.0 > s.cooling_rate


def test_rate_gain_peaks_mid_transformation(table):
    params, rows = table
    heating = [s for s in rows if s.branch == 'heating']
    gains = [s.rate_gain for s in heating]
    best = heating[int(np.argmax(gains))].martensite_fraction
    assert 0.25 <= best <= 0.75
    assert gains[0] < 0.5 * max(gains) and gains[-1] < 0.5 * max(gains)


def test_branches_are_separated_by_the_hysteresis_gap():
    for xi in (0.1, 0.5, 0.9):
        up = snapshot(TUBE, xi, HEATING)
        down = snapshot(TUBE, xi, COOLING)
        gap = TUBE.austenite_centre_temperature - TUBE.martensite_centre_temperature
        assert up.temperature - down.temperature == pytest.approx(gap, abs=1e-6)
        assert up.angle == pytest.approx(down.angle)


def test_relative_degree_of_a_known_chain():
    a = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [2.0, -3.0, -4.0]])
    b = np.array([[1.0], [0.0], [0.0]])
    c = np.array([[0.0, 1.0, 0.0]])
    assert relative_degree(a, b, c) == 3
    assert relative_degree(a, b, np.array([[1.0, 0.0, 0.0]])) == 1
    assert relative_degree(a, np.zeros((3, 1)), c) == 0


def test_quasi_static_rate_gain_matches_the_simulated_plant():
    """Hold on the heating branch at mid-transformation, add 2 % duty: the angle rate agrees."""
    s = snapshot(TUBE, 0.5, HEATING)
    plant = SmaServoPlant(TUBE)
    while plant.state.martensite_fraction > 0.5:
        plant.step(1.0, 1e-4)
    hold = (plant.constants.conductance
            * (plant.state.temperature - TUBE.ambient_temperature)
            * (0.5 * (plant.constants.resistance_martensite
                      + plant.constants.resistance_austenite)) / TUBE.supply_voltage ** 2)
    for _ in range(50):   # let the mechanics settle at a held temperature
        plant.step(hold, 1e-3)
    a0 = plant.angle
    extra = 0.02
    for _ in range(20):
        plant.step(hold + extra, 1e-3)
    rate = (plant.angle - a0) / 0.02
    assert rate == pytest.approx(s.rate_gain * extra, rel=0.35)


def test_linearisation_at_zero_duty_has_no_electrical_feedback():
    s = snapshot(TUBE, 0.5, HEATING)
    a, b, c = linearise(TUBE, 0.5, s.xi_slope, s.temperature, 0.0)
    assert a[0, 0] == pytest.approx(s.thermal_pole)
    assert b[0, 0] > 0.0 and b[1, 0] == 0.0 and b[2, 0] == 0.0


@pytest.mark.parametrize('params', [TUBE, BARE], ids=['tube', 'bare'])
def test_design_is_consistent(params):
    d = design_controller(params, 200.0)
    assert d.fast_root >= d.sliding_bandwidth > 0.0
    assert d.sliding_bandwidth * d.stop_delay <= 0.25 + 1e-12
    assert d.reaching_bandwidth * d.stop_delay == pytest.approx(1.0)
    assert d.reaching_bandwidth > d.sliding_bandwidth
    # from the knee's rate a stop lands inside the reversal dead zone
    assert d.sliding_bandwidth * d.knee * d.stop_delay < d.reversal_dead_zone
    assert d.knee > d.reversal_dead_zone
    assert d.observer_bandwidth <= 0.5 / d.control_period
    assert d.observer_bandwidth < d.slowest_mechanical_pole
    assert d.observer_bandwidth < d.fast_observer_bandwidth <= math.pi / d.control_period
    assert d.stop_delay < d.loop_delay
    assert d.sliding_bandwidth > 10.0 * abs(d.slowest_thermal_pole)
    assert d.reversal_dead_zone > d.dead_zone > 0.0
    assert d.gain * d.peak_rate_gain == pytest.approx(d.rate_loop_gain)
    assert len(d.reasons) >= 6


def test_design_follows_the_model():
    """A stiffer plant (higher supply, so more angle rate per duty) gets a smaller power gain
    in duty terms; the design is recomputed, not stored."""
    low = design_controller(PlantParameters(supply_voltage=8.0))
    high = design_controller(PlantParameters(supply_voltage=12.0))
    assert high.peak_rate_gain_duty > low.peak_rate_gain_duty
    assert high.peak_rate_gain == pytest.approx(low.peak_rate_gain, rel=1e-6)


def test_hold_curve_brackets_the_two_branches():
    curve = HoldCurve.of(TUBE)
    assert list(curve.angles) == sorted(curve.angles)
    for a in np.linspace(-0.6, 0.6, 7):
        h = np.interp(a, curve.angles, curve.power_heating)
        c = np.interp(a, curve.angles, curve.power_cooling)
        assert h > curve.hold_power(a) > c >= 0.0


def test_hold_curve_look_ups_are_np_interp_bit_for_bit():
    # the scalar look-ups (a control step makes 3-5 per joint) against np.interp on the tables:
    # between knots, at every knot, beyond both ends, NaN
    curve = HoldCurve.of(TUBE)
    rng = np.random.default_rng(7)
    angles = np.concatenate([rng.uniform(-1.2, 1.2, 4000), curve.angles,
                             [curve.angles[0] - 1.0, curve.angles[-1] + 1.0]])
    for a in map(float, angles):
        def interp(name):
            return float(np.interp(a, curve.angles, getattr(curve, name)))
        h, c = interp('power_heating'), interp('power_cooling')
        assert curve.hold_power(a) == 0.5 * (h + c)
        assert curve.gap_margin(a) == 0.5 * (h - c)
        assert curve.resistance_at(a) == interp('resistance')
        assert curve.reversal_time(a, HEATING) == interp('cooling_time')
        assert curve.reversal_time(a, COOLING) == interp('heating_time')
    assert all(math.isnan(v) for v in (curve.hold_power(math.nan), curve.gap_margin(math.nan),
                                       curve.resistance_at(math.nan),
                                       curve.reversal_time(math.nan, HEATING)))


def test_lpv_table_command_prints_both_plants(capsys):
    assert lpv_tool.main([]) == 0
    out = capsys.readouterr().out
    assert 'Bowden tube' in out and 'bare wire' in out
    assert 'sliding bandwidth alpha' in out and 'relative degree' in out


def test_lpv_table_command_refuses_bad_values(capsys):
    assert lpv_tool.main(['--supply-voltage', '-3', '--tube-only']) == 2
    assert 'supply_voltage' in capsys.readouterr().err
    assert math.isfinite(design_controller().sliding_bandwidth)


def test_surface_order_on_the_snapshots():
    """First- against second-order sliding surface (the paper's future work), linearised in
    the boundary layer on every snapshot where the angle sees the temperature: both stable
    with the design's gains; the integrating second-order surface tolerates far less heating
    lag, and less the steeper its alpha, which is why alpha is scheduled on a lag budget."""
    from bowden_servo_ros.core.model.lpv import LAG_MARGIN_MAX, surface_stability
    design = design_controller(TUBE)
    steep = surface_stability(TUBE, design)
    assert len(steep) == len([s for s in lpv_table(TUBE) if s.xi_slope != 0.0])
    for row in steep:
        assert row.first.slowest_pole < 0.0 and row.second.slowest_pole < 0.0, row.label
        assert len(row.first.poles) == 3 and len(row.second.poles) == 4
        assert 0.0 < row.second.lag_margin < row.first.lag_margin <= LAG_MARGIN_MAX
    alpha_budget, _ = design.surface_slopes(0.1)   # the slopes for a 100 ms lag budget
    budget = surface_stability(TUBE, design, alpha=alpha_budget)
    assert min(r.second.lag_margin for r in steep) < 0.1 < 2.0 * 0.1 < \
        min(r.second.lag_margin for r in budget)


def test_the_lag_margin_is_where_a_pole_crosses():
    """Just inside the margin every pole is in the left half-plane; just past it one is not."""
    from bowden_servo_ros.core.model.lpv import surface_loop, surface_stability
    design = design_controller(TUBE)
    row = surface_stability(TUBE, design)[3]
    snap = [s for s in lpv_table(TUBE) if s.xi_slope != 0.0][3]
    c = DerivedConstants.of(TUBE)
    a, b, cm = linearise(TUBE, snap.martensite_fraction, snap.xi_slope, snap.temperature,
                         snap.hold_duty, c)
    from bowden_servo_ros.core.model.plant import wire_resistance
    b_power = b * wire_resistance(c, snap.martensite_fraction) / TUBE.supply_voltage ** 2
    margin = row.second.lag_margin

    def worst(lag):
        m = surface_loop(a, b_power, cm, 2, design.sliding_bandwidth, design.gain,
                         design.fast_root, lag)
        return max(np.linalg.eigvals(m).real)

    assert worst(0.95 * margin) < 0.0 < worst(1.05 * margin)
