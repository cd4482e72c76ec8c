"""Identification of a device: the experiment (`excite`), the fit (`identify`), its file.

The program (core.ident.excitation) is checked on its own and on the truth plant; the node in
lockstep with a real simulator process, its bag read back by rosbags; the fit on a simulated
device whose parameters it does not know, and the identify command on the node's bag.
"""

import math
import re
import subprocess

import numpy as np
import pytest
from scipy.signal import lfilter
import yaml

from conftest import executable, Process, TOP
from test_bag_core import rosbags_read

from bowden_servo_ros.core.errors import ExperimentError, ParameterError
from bowden_servo_ros.core.ident import fit as ident
from bowden_servo_ros.core.ident.excitation import (
    Excitation, ExcitationConfig, ExcitationProgram, Phase, run_on, Segment)
from bowden_servo_ros.core.ident.parameter_file import parameter_text, read_truth
from bowden_servo_ros.core.model.plant import Potentiometer, PotentiometerParameters
from bowden_servo_ros.core.model.truth import design_parameters, TruthParameters, TruthPlant

MODEL = design_parameters(TruthParameters())
NS = '/excite_test'
PERIOD = 0.005    # s, the feedback period


def run_on_truth(config, params=None, supply=None):
    """The program on the truth plant at 200 Hz: (excitation, [(t, angle, duty, T_wire)])."""
    params = params or TruthParameters()
    plant = TruthPlant(params)
    excitation = Excitation(config, MODEL)
    trace, t = [], 0.0
    supply = params.supply_voltage if supply is None else supply
    while not excitation.finished:
        step = excitation.update(t, plant.angle, supply)
        for _ in range(5):
            plant.step(step.duty, PERIOD / 5)
        trace.append((t, plant.angle, step.duty, plant.state.temperature))
        t += PERIOD
    return excitation, trace


def test_the_program_runs_its_segments_in_order_and_fills_the_duration():
    program = ExcitationProgram(ExcitationConfig(duration=300.0), MODEL)
    assert math.isclose(program.duration, 300.0)
    segments = program.segments()
    assert [s for s, _, _ in segments] == [Segment.REST, Segment.STEPS, Segment.REVERSALS,
                                           Segment.RICH, Segment.COOL]
    assert segments[0][1] == 0.0 and math.isclose(segments[-1][2], 300.0)
    assert all(a < b for _, a, b in segments)
    # Rest and cool-down heat nothing; the steps have several levels and cool-downs between.
    assert program.power(1.0) == 0.0 and program.power(299.9) == 0.0
    steps = [p.level for p in program.pieces if p.segment == Segment.STEPS]
    assert len({level for level in steps if level > 0}) >= 3 and steps.count(0.0) >= 2
    # The reversals turn at ever smaller depths.
    turns = [p.level for p in program.pieces if p.segment == Segment.REVERSALS]
    depths = [abs(b - a) for a, b in zip(turns, turns[1:])]
    assert len(depths) >= 4 and depths == sorted(depths, reverse=True)
    # The rich segment switches many times, at seeded random moments.
    rich = [p for p in program.pieces if p.segment == Segment.RICH]
    assert len(rich) >= 15 and len({round(b.start - a.start, 6)
                                    for a, b in zip(rich, rich[1:])}) > 10


def test_the_seed_fixes_the_random_segment():
    def rich(seed):
        program = ExcitationProgram(ExcitationConfig(seed=seed), MODEL)
        return [(p.start, p.level) for p in program.pieces if p.segment == Segment.RICH]
    assert rich(3) == rich(3)
    assert rich(3) != rich(4)


def test_the_power_never_exceeds_the_cap_and_the_duty_never_duty_max():
    config = ExcitationConfig(duration=120.0, temperature_limit=80.0, duty_max=0.3)
    excitation = Excitation(config, MODEL)
    cap = excitation.program.max_power
    assert math.isclose(cap, 0.0862 * (80.0 - 22.0), rel_tol=0.01)
    powers = [excitation.program.power(0.01 * k) for k in range(12000)]
    assert max(powers) == pytest.approx(cap)   # the top step is capped
    duties = [excitation.update(0.01 * k, math.radians(-40.0), 5.0).duty for k in range(12000)]
    assert max(duties) == 0.3 and min(duties) == 0.0


@pytest.mark.parametrize('supply', [5.0, 12.0])
def test_on_the_truth_plant_it_covers_the_stroke_and_the_wire_stays_under_its_limit(supply):
    params = TruthParameters().with_values(supply_voltage=supply)
    config = ExcitationConfig(duration=300.0, temperature_limit=100.0)
    excitation, trace = run_on_truth(config, params)
    assert excitation.phase == Phase.DONE
    angles = [a for _, a, _, _ in trace]
    # From the rest (-48.3 deg) to past 80 % of the window's top (37 deg).
    assert min(angles) < math.radians(-45.0) and max(angles) > math.radians(25.0)
    # The cap's steady wire temperature is the limit; the wire never passes it.
    assert max(t for *_, t in trace) < 100.0
    assert trace[-1][2] == 0.0


def test_it_backs_off_near_the_top_of_the_window():
    config = ExcitationConfig(duration=120.0, position_max=math.radians(10.0))
    excitation, trace = run_on_truth(config)
    assert excitation.backed_off >= 1
    top = config.position_max - config.position_margin
    # Heater off from the first sample above the band until back below twice the margin.
    above = [k for k, (_, a, _, _) in enumerate(trace) if a > top]
    assert above
    k = above[0]
    assert trace[k + 1][2] == 0.0
    assert max(a for _, a, _, _ in trace) < config.position_max


def test_a_fault_ends_the_program_with_the_heater_off():
    excitation = Excitation(ExcitationConfig(), MODEL)
    for k in range(3000):   # into the first heating step
        step = excitation.update(k * 0.01, math.radians(-45.0), 10.0)
    assert step.duty > 0.0 and excitation.phase == Phase.RUNNING
    excitation.stop('over temperature')
    assert excitation.phase == Phase.FAULT and excitation.reason == 'over temperature'
    assert excitation.update(30.01, math.radians(-45.0), 10.0).duty == 0.0
    # The program's own checks.
    for bad in ((1.0, math.nan, 10.0), (1.0, 0.0, 0.2), (1.0, 0.0, math.nan)):
        excitation = Excitation(ExcitationConfig(), MODEL)
        excitation.update(0.0, 0.0, 10.0)
        assert excitation.update(*bad).duty == 0.0 and excitation.phase == Phase.FAULT, bad
        assert excitation.reason
    excitation = Excitation(ExcitationConfig(), MODEL)
    excitation.update(5.0, 0.0, 10.0)
    assert excitation.update(4.0, 0.0, 10.0).duty == 0.0 and 'back' in excitation.reason


@pytest.mark.parametrize('field, value', [('duration', 10.0), ('duty_max', 0.0),
                                          ('position_max', math.radians(-50.0)),
                                          ('position_margin', 1.0),
                                          ('temperature_limit', math.inf)])
def test_a_bad_setting_is_refused_by_name(field, value):
    with pytest.raises(ParameterError, match=field):
        ExcitationConfig(**{field: value})


def test_a_limit_below_the_ambient_is_refused():
    with pytest.raises(ParameterError, match='temperature_limit'):
        ExcitationProgram(ExcitationConfig(temperature_limit=20.0), MODEL)


def start_simulator(start, *args):
    return start([executable('simulator'), '--ros-args', '--params-file',
                  TOP / 'config/simulator.yaml', '-r', f'__ns:={NS}', '-p',
                  'time_scale:=8.0', '-p', 'publish_clock:=true', '-p', 'lockstep:=true',
                  *args])


def start_excite(start, output, *args):
    return start([executable('excite'), '--ros-args', '--params-file',
                  TOP / 'config/excite.yaml', '-r', f'__ns:={NS}', '-p',
                  'use_sim_time:=true', '-p', f'output:={output}', *args])


def stamp(msg):
    return msg.header.stamp.sec * 10 ** 9 + msg.header.stamp.nanosec


@pytest.fixture(scope='module')
def excite_bag(tmp_path_factory):
    """A 60 s excitation of the simulated servo in lockstep: (bag path, excite's output)."""
    path = tmp_path_factory.mktemp('excite') / 'bag'
    sim = start_simulator(Process)
    excite = start_excite(Process, path, '-p', 'duration:=60.0')
    try:
        code = excite.popen.wait(120)
    finally:
        excite.stop()
        sim.stop()
    assert code == 0, excite.output()
    return path, excite.output()


def test_the_node_runs_in_lockstep_and_leaves_a_bag_with_what_a_fit_needs(excite_bag):
    path, output = excite_bag
    assert 'excitation done' in output
    messages = rosbags_read(path)
    by_topic = {}
    for topic, t, msg in messages:
        by_topic.setdefault(topic, []).append((t, msg))
    assert set(by_topic) == {f'{NS}/joint_states', f'{NS}/servo/state',
                             f'{NS}/servo/heater_command', f'{NS}/simulator/truth'}
    joints = [m for _, m in by_topic[f'{NS}/joint_states']]
    commands = [m for _, m in by_topic[f'{NS}/servo/heater_command']]
    # 60 s of feedback at 200 Hz, every one answered with its own stamp (lockstep).
    assert 60 * 200 - 5 <= len(joints) <= 60 * 200 + 5
    answered = {c.source_stamp.sec * 10 ** 9 + c.source_stamp.nanosec for c in commands}
    assert {stamp(j) for j in joints} <= answered
    duties = [c.duty for c in commands]
    assert duties[0] == 0.0 and duties[-1] == 0.0 and max(duties) > 0.05
    # The servo moved (a 60 s program holds its steps for only 1 s per time constant), and
    # the simulator never cut the heater.
    truth = [m.position for _, m in by_topic[f'{NS}/simulator/truth']]
    assert max(truth) > min(truth) + math.radians(10.0)
    states = [m for _, m in by_topic[f'{NS}/servo/state']]
    assert all(s.fault_flags == 0 for s in states[len(states) // 10:])


def test_a_fault_on_the_servo_stops_it_with_the_heater_off_and_the_bag_kept(process, tmp_path):
    # The simulator's own cut at 60 C: servo/state reports OVER_TEMPERATURE in the steps.
    sim = start_simulator(process, '-p', 'safety.temperature_limit:=60.0')
    excite = start_excite(process, tmp_path / 'bag', '-p', 'duration:=60.0')
    assert excite.popen.wait(120) == 1, excite.output()
    assert 'fault flags 0x40' in excite.output() and 'heater off' in excite.output()
    sim.stop()
    messages = rosbags_read(tmp_path / 'bag')
    commands = [m for topic, _, m in messages if topic == f'{NS}/servo/heater_command']
    assert commands and commands[-1].duty == 0.0
    assert any(topic == f'{NS}/joint_states' for topic, _, _ in messages)


# -- the fit --------------------------------------------------------------------------------

def experiment(params, seed, duration=150.0, noise=0.5):
    """`excite`'s program on a simulated device, as its bag would hold it: a `fit.Record`."""
    pot = Potentiometer(PotentiometerParameters(noise_counts=noise), seed=seed)
    excitation = Excitation(ExcitationConfig(duration=duration, seed=seed), MODEL)
    return ident.Record(f'seed {seed}', *run_on(TruthPlant(params), excitation, pot))


FREE = ('wire_tube_conductance', 'austenite_centre_temperature',
        'martensite_centre_temperature', 'angle_at_rest')
DEVICE = TruthParameters().with_values(wire_tube_conductance=0.24,
                                       austenite_centre_temperature=76.0,
                                       martensite_centre_temperature=50.0, angle_at_rest=-0.80)


def test_the_fit_recovers_a_device_it_was_not_told_and_predicts_a_held_out_run():
    fixed = [p.name for p in ident.FIT_PARAMETERS if p.name not in FREE]
    # The defect and the exact steps at 10 ms, not the default 5 ms: half their cost in CI; the
    # identify test below runs the defaults.
    result = ident.fit([experiment(DEVICE, seed=1)], TruthParameters(), fixed=fixed,
                       workers=1, exact_dt=0.01, polish_evaluations=3)
    assert [e.name for e in result.estimates] == list(FREE)
    for e in result.estimates:
        true = getattr(DEVICE, e.name)
        assert abs(e.value - true) <= 0.03 * abs(true), (e, true)
        assert e.low < e.value < e.high
    (rms,) = result.rms.values()
    (start,) = result.initial_rms.values()
    # Down to the potentiometer's noise (0.5 counts, 0.04 deg), from degrees.
    assert rms < math.radians(0.15) and rms < start / 10.0
    ((held_rms, held_max),) = ident.errors(result.params, [experiment(DEVICE, seed=2)]).values()
    assert held_rms < math.radians(0.2) and held_max < math.radians(1.0)


def test_a_record_it_cannot_use_is_refused_with_what_is_missing():
    t = np.arange(1000) * PERIOD
    flat = np.full(1000, -0.84)
    with pytest.raises(ExperimentError, match='never on'):
        ident.Record('cold', t, np.zeros(1000), np.full(1000, 10.0), flat)
    with pytest.raises(ExperimentError, match='never left its stop'):
        ident.Record('stuck', t, np.full(1000, 0.1), np.full(1000, 10.0), flat)
    with pytest.raises(ExperimentError, match='samples'):
        ident.Record('short', t[:50], np.ones(50), np.ones(50), np.linspace(0, 1, 50))
    with pytest.raises(ParameterError, match='fixed'):
        ident.fitted_parameters(TruthParameters(), fixed=['wire_colour'])


def test_the_parameter_file_holds_the_truth_for_the_simulator_and_its_design_for_the_controller(
        tmp_path):
    text = parameter_text(DEVICE, ['a test'])
    assert text.startswith('# a test\n')
    tree = yaml.safe_load(text)
    assert list(tree) == ['/**']
    groups = tree['/**']['ros__parameters']
    assert groups['plant']['wire_tube_conductance'] == 0.24
    design = design_parameters(DEVICE)
    assert groups['model']['heat_transfer_coefficient'] == design.heat_transfer_coefficient
    path = tmp_path / 'device.yaml'
    path.write_text(text)
    assert read_truth(path) == DEVICE


def test_identify_fits_the_excite_bag_and_the_nodes_take_its_file(excite_bag, tmp_path,
                                                                   process):
    path, _ = excite_bag
    out = tmp_path / 'device.yaml'
    # Three parameters free (the fit of them all is the test above's and bench_identify's).
    fixed = [a for p in ident.FIT_PARAMETERS if p.name not in FREE[:3]
             for a in ('--fix', p.name)]
    result = subprocess.run([executable('identify'), '--bag', path, '--output', out,
                             '--holdout', path, '--plot', tmp_path / 'fit.png', *fixed],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout + result.stderr
    for line in ('95 % interval', 'fit time'):
        assert line in result.stdout, result.stdout
    # The fitted model follows the bag (0.04 deg of noise) better than the start did.
    rms = {kind: float(value) for kind, value in re.findall(
        r'^  (training|holdout|training, start) +bag: RMS (\S+) deg', result.stdout, re.M)}
    assert rms.keys() == {'training', 'holdout', 'training, start'}, result.stdout
    assert rms['training'] < 0.2 and rms['holdout'] < 0.2, result.stdout
    assert (tmp_path / 'fit.png').read_bytes()[:4] == b'\x89PNG'
    fitted = read_truth(out)
    assert fitted != TruthParameters()
    # Both nodes start on it, each taking its group.
    for name in ('simulator', 'controller'):
        node = process([executable(name), '--ros-args', '--params-file',
                        TOP / f'config/{name}.yaml', '--params-file', out])
        assert node.wait_for_line(lambda line: '[INFO]' in line, 30), node.output()
        assert 'refused' not in node.output() and node.stop() == 0, node.output()


def test_identify_says_what_a_bag_lacks(tmp_path):
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState
    from bowden_servo_ros.core.bags import bag
    from bowden_servo_ros.ros.bag_topics import topic_info
    from bowden_servo_ros.ros.endpoints import JOINT_STATES_QOS
    writer = bag.BagWriter(tmp_path / 'cold')
    index = writer.add_topic(topic_info('/s/joint_states', 'sensor_msgs/msg/JointState',
                                        (JOINT_STATES_QOS,)))
    for k in range(10):
        msg = JointState(name=['servo_joint'], position=[-0.84])
        msg.header.stamp.nanosec = k * 5_000_000
        writer.write(index, k * 5_000_000, serialize_message(msg))
    writer.close()
    result = subprocess.run([executable('identify'), '--bag', tmp_path / 'cold', '--output',
                             tmp_path / 'x.yaml'], capture_output=True, text=True, timeout=60)
    assert result.returncode == 1
    assert 'no /s/servo/heater_command messages' in result.stderr, result.stderr
    assert not (tmp_path / 'x.yaml').exists()


def test_the_bag_fields_identify_reads_are_those_rclpy_decodes():
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState
    from bowden_servo_msgs.msg import ServoState
    from bowden_servo_ros.tools.identify import joint_state_fields, servo_state_fields
    rng = np.random.default_rng(7)
    for k in range(50):
        names = [f'j{i}' * (1 + k % 3) for i in range(k % 4)]
        js = JointState(name=names, position=list(rng.normal(size=len(names))))
        js.header.stamp.sec, js.header.stamp.nanosec = k * 1000, 999_999_999 - k
        js.header.frame_id = 'f' * (k % 5)
        assert joint_state_fields(serialize_message(js)) == (
            k * 1000 * 10 ** 9 + 999_999_999 - k, names, tuple(js.position))
        state = ServoState(joint_name='x' * (k % 7), potentiometer_counts=k,
                           position=float(rng.normal()), duty_applied=float(rng.uniform()),
                           duty_commanded=0.5, supply_voltage=float(rng.uniform(1, 24)),
                           heater_enabled=bool(k % 2), fault_flags=k)
        state.header.stamp.sec = k
        assert servo_state_fields(serialize_message(state)) == (
            k * 10 ** 9, state.duty_applied, state.supply_voltage)


def test_every_trial_point_inside_the_fit_bounds_is_a_valid_device():
    base = TruthParameters()
    specs = ident.fitted_parameters(base)
    rng = np.random.default_rng(3)
    corners = [[ident._to_z(s, s.low) for s in specs],
               [ident._to_z(s, s.high) for s in specs]]
    for z in corners + [[ident._to_z(s, rng.uniform(s.low, s.high)) for s in specs]
                        for _ in range(200)]:
        params = ident._params_of(base, specs, z)   # raises ParameterError if not
        assert params.austenite_centre_temperature > params.martensite_centre_temperature


def test_the_intervals_count_residuals_correlated_in_time():
    # A linear model with slow regressors and AR(1) errors (rho 0.95, as a slow model error):
    # the sandwich's standard errors match the spread of the estimates over seeded replicas;
    # s^2 (J^T J)^-1, which takes the residuals as white, is several times too narrow.
    rng = np.random.default_rng(12)
    n, rho = 3000, 0.95
    t = np.arange(n) * 0.05
    jac = np.column_stack([np.ones(n), np.sin(2 * math.pi * t / 40.0),
                           np.sign(np.sin(2 * math.pi * t / 25.0))])
    estimates, hac, white = [], [], []
    for _ in range(150):
        shocks = rng.normal(scale=math.sqrt(1 - rho ** 2), size=n)
        shocks[0] = rng.normal()   # the stationary start
        e = lfilter([1.0], [1.0, -rho], shocks)
        beta, *_ = np.linalg.lstsq(jac, e, rcond=None)
        r = e - jac @ beta
        estimates.append(beta)
        hac.append(np.diag(ident.hac_covariance(jac, r, [n], bandwidth=200)))
        white.append(np.diag(np.linalg.inv(jac.T @ jac)) * (r @ r) / (n - 3))
    spread = np.var(estimates, axis=0)
    # (Bartlett weights err low by ~ sum l rho^l / (L + 1) / tau, here 10-20 %.)
    assert np.all(np.abs(np.mean(hac, axis=0) / spread - 1.0) < 0.4), (np.mean(hac, 0), spread)
    assert np.all(np.mean(white, axis=0) < spread / 5.0)


def test_a_group_the_data_cannot_separate_is_named_and_an_independent_one_is_not():
    rng = np.random.default_rng(5)
    a, b, c = rng.normal(size=(3, 1000))
    # The third column is nearly the sum of the first two: a, b and a + b are inseparable
    # (pairwise the columns correlate at 0.71 only).
    jac = np.column_stack([a, b, a + b + 1e-3 * rng.normal(size=1000), c])
    groups = ident.inseparable_groups(jac.T @ jac, ['a', 'b', 'sum', 'c'], 1000.0)
    assert [sorted(members) for members, _ in groups] == [['a', 'b', 'sum']]
    assert groups[0][1] > 1e5
    inflation, _, _ = ident.collinearity(jac.T @ jac)
    assert np.all(inflation[:3] > 1e5) and inflation[3] < 1.1
    three = jac[:, [0, 1, 3]]
    assert ident.inseparable_groups(three.T @ three, ['a', 'b', 'c'], 1000.0) == ()


def test_the_temperature_scale_is_what_the_angle_cannot_see():
    # Every temperature above the ambient 10 % higher, with the capacities, conductances and
    # steepness divided by 1.1: the angle changes a fraction of what the tube-air conductance
    # alone 10 % off does (the rest is the stress shift, which a fit takes up with the band's
    # rate: bench_identify's fits lie up to 18 % along this scale).
    base = TruthParameters()
    specs = ident.fitted_parameters(base)
    z = np.array([ident._to_z(s, getattr(base, s.name)) for s in specs])
    grid = ident.Grid.of(experiment(base, seed=3, duration=60.0, noise=0.0), 0.05)
    angles = ident.simulate_one(base, grid)

    def rms_change(params):
        return math.degrees(float(np.sqrt(np.mean((ident.simulate_one(params, grid)
                                                   - angles) ** 2))))
    scaled = ident._params_of(base, specs, ident.temperature_scaled(
        specs, z, 1.1, base.ambient_temperature))
    assert scaled.heat_transfer_coefficient == pytest.approx(base.heat_transfer_coefficient / 1.1)
    one = base.with_values(heat_transfer_coefficient=base.heat_transfer_coefficient / 1.1)
    assert rms_change(scaled) < rms_change(one) / 4.0, (rms_change(scaled), rms_change(one))
