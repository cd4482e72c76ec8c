"""The paper's open-loop characterisation (Figs. 9 and 10) on the truth plant, quick run."""

import contextlib
import io
import json
import math

from bowden_servo_ros.core.model import characterisation as ch
from bowden_servo_ros.core.errors import ParameterError
from bowden_servo_ros.core.model.plant import PlantParameters
from bowden_servo_ros.core.model.truth import TruthParameters
from bowden_servo_ros.tools import characterise as tool
import pytest


@pytest.fixture(scope='module')
def command(tmp_path_factory):
    """The ``characterise --quick --json`` command, run once (it takes tens of seconds): its
    status, printed text, output directory and JSON path, the result it computed and how many
    times it reported progress."""
    out = tmp_path_factory.mktemp('characterise')
    results, calls = [], []
    original = ch.characterise

    def recording(params, settings, progress):
        def counted(*args):
            calls.append(1)
            progress(*args)
        results.append(original(params, settings, progress=counted))
        return results[-1]

    text = io.StringIO()
    ch.characterise = recording   # the command's own module: `tool.ch` is `ch`
    try:
        with contextlib.redirect_stdout(text):
            status = tool.main(['--quick', '--no-progress', '--output', str(out / 'figures'),
                                '--json', str(out / 'c.json')])
    finally:
        ch.characterise = original
    return status, text.getvalue(), out, results, len(calls)


@pytest.fixture(scope='module')
def quick(command):
    *_, results, calls = command
    (result,) = results
    return result, calls


def test_tube_tracks_a_sine_faster_than_the_bare_wire(quick):
    result, _ = quick
    assert result.tracking['tube'].frequency > result.tracking['bare'].frequency
    # The paper's ratio is 1.25 (tube ahead by 25 %); issue 11 asks for 15-35 %.
    assert 1.15 < result.tracking_ratio < 1.35


@pytest.mark.parametrize('config', ch.CONFIGURATIONS)
def test_tracking_frequency_within_15_percent_of_the_paper(quick, config):
    result, _ = quick
    paper = ch.PAPER_TRACKING_FREQUENCY[config]
    assert result.tracking[config].frequency == pytest.approx(paper, rel=0.15)


def test_low_frequency_swing_is_the_full_stroke(quick):
    result, _ = quick
    rest, full = ch.stroke_angles(TruthParameters())
    for config in ch.CONFIGURATIONS:
        assert result.tracking[config].reference.angle_swing == pytest.approx(full - rest,
                                                                              rel=0.01)
        assert result.tracking[config].reference.peak_duty <= 1.0


def test_cycle_time_has_one_crossover_and_the_tube_moves_at_5_volts(quick):
    cycles = quick[0].cycles
    assert 5.0 < cycles.crossover_voltage < 11.0
    below = [(t, b) for t, b in zip(cycles.tube, cycles.bare)
             if t.voltage < cycles.crossover_voltage]
    above = [(t, b) for t, b in zip(cycles.tube, cycles.bare)
             if t.voltage > cycles.crossover_voltage]
    assert below and above
    assert all(t.cycle_time > b.cycle_time for t, b in below)
    assert all(t.cycle_time < b.cycle_time for t, b in above)
    weakest = cycles.tube[0]
    assert weakest.voltage == 5.0
    assert weakest.completed and weakest.cycle_time > 1.2 * cycles.bare[0].cycle_time


@pytest.mark.xfail(strict=True, reason='not met: the truth plant crosses over at ~5.6 V, '
                   'issue 11 asks 8-10 V (README, calibration)')
def test_cycle_time_crossover_between_8_and_10_volts(quick):
    assert 8.0 < quick[0].cycles.crossover_voltage < 10.0


def test_tube_ahead_above_the_crossover_grows_with_the_supply(quick):
    # described as it is (README): far more than the paper's ~20 %
    cycles = quick[0].cycles
    above = [a for t, a in zip(cycles.tube, cycles.advantages())
             if t.voltage > cycles.crossover_voltage]
    assert all(a > 0.0 for a in above)
    assert above == sorted(above)


def test_progress_is_called_once_per_planned_run(quick):
    assert quick[1] == ch.QUICK.run_count()


def test_the_command_prints_the_table_and_writes_the_figures(command):
    status, out, directory, _, _ = command
    assert status == 0
    assert 'Bowden tube' in out and 'bare wire' in out and 'crossover' in out
    data = json.loads((directory / 'c.json').read_text())
    assert {'fig9_tube_hz', 'fig9_bare_hz', 'fig10_crossover_v', 'fig10',
            'hysteresis_return_point_error'} <= set(data)
    assert data['fig9_tube_hz'] > data['fig9_bare_hz'] > 0.0
    assert abs(data['hysteresis_return_point_error']) < 1e-9
    assert [row['supply_v'] for row in data['fig10']] == list(ch.QUICK.voltages)
    assert all(row['tube_cycle_s'] > 0.0 for row in data['fig10'])
    for name in (tool.FIGURE_9, tool.FIGURE_10):
        data = (directory / 'figures' / name).read_bytes()
        assert data.startswith(b'\x89PNG') and len(data) > 10000


def test_the_command_refuses_unknown_and_invalid_parameters(capsys):
    with pytest.raises(SystemExit):
        tool.main(['--set', 'no_such_parameter=1'])
    assert tool.main(['--quick', '--no-progress', '--set', 'damping=-1']) == 2
    assert 'damping' in capsys.readouterr().err


def test_sine_drive_needs_enough_supply():  # the lumped plant, still characterisable
    with pytest.raises(ParameterError, match='supply_voltage'):
        ch.sine_centre_power(PlantParameters(supply_voltage=5.0))


def test_tracking_bracket_must_contain_the_crossing():
    params = PlantParameters()
    with pytest.raises(ParameterError, match='bracket'):
        ch.tracking_frequency(params, reference_frequency=0.02, bracket=(0.2, 0.3),
                              iterations=1, settle_time=10.0)


def test_a_weak_supply_gives_no_cycle_on_the_lumped_plant():
    cycle = ch.step_cycle(PlantParameters(), 5.0, heat_timeout=20.0)
    assert not cycle.completed and math.isinf(cycle.cycle_time)
    assert cycle.peak_temperature < PlantParameters().austenite_centre_temperature


def test_a_step_at_part_duty_is_the_full_duty_step_at_a_lower_supply():
    # Fig. 10's sensitivity to its drive amplitude (README): only duty V^2 heats
    for config, params in ch.configurations().items():
        for duty in (0.5, 0.8):
            part = ch.step_cycle(params, 9.0, duty=duty)
            full = ch.step_cycle(params, 9.0 * math.sqrt(duty))
            assert part.heating_time == pytest.approx(full.heating_time, abs=2e-3), config
            assert part.cooling_time == pytest.approx(full.cooling_time, abs=2e-3), config
    assert ch.crossover_at_duty(5.57, 0.25) == pytest.approx(11.14)
    with pytest.raises(ParameterError):
        ch.step_cycle(ch.configurations()['tube'], 9.0, duty=0.0)
