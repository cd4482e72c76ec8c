"""The main job end to end, and a replay of its commands.

`servo_demo` brings up the simulated servo, drives a Fig. 12 sequence, records a bag and prints
the figures; `analyse_bag` gets the same figures from the bag. The recorded joint_command
stream, replayed into a fresh simulator and controller, reproduces the run it came from: both
in lockstep on sim time, since two real-time runs on a loaded 2-core machine differ by more
than the 5 % the replay is held to (RMS error by up to 7 %, heating energy 6.3 %, here).
"""

import pathlib
import re
import subprocess

from conftest import executable, TOP

NS = '/servo_demo'
TIME_SCALE = 4.0    # the top speed of the lockstep runs
COUNT_DEG = 0.09    # one potentiometer count, 0.083 deg, and rounding to 0.01 deg


def figures(text):
    """{move: (settling s, overshoot deg, error deg)} and the whole-run numbers of a table."""
    rows = {m[0]: tuple(float(x) for x in m[1:]) for m in re.findall(
        r'^\s*([+-]\d+ -> [+-]\d+) deg\s+(\S+)\s+(\S+) deg\s+(\S+) deg', text, re.M)}
    run = re.search(r'RMS error (\S+) deg, max (\S+) deg, duty TV (\S+) /s, heating energy '
                    r'(\S+) J', text)
    return rows, tuple(float(x) for x in run.groups())


def run_demo(tmp_path, name, *args, overshoot_limit=1.0, error_limit=0.5, moves=6,
             settles=True):
    demo = subprocess.run([executable('servo_demo'), '--output', str(tmp_path / name),
                           '--no-progress', '--moves', str(moves), *args], capture_output=True,
                          text=True, timeout=300)
    assert demo.returncode == 0, demo.stdout + demo.stderr
    rows, run = figures(demo.stdout)
    assert len(rows) == moves, demo.stdout
    for move, (settle, overshoot, error) in rows.items():
        # The controller issue's goals: overshoot under 1 deg, steady-state error under 0.5,
        # and every step settled into its 2 % band (the hold band ended the hunting in the
        # hysteresis gap, issue 11 part 4).
        assert overshoot < overshoot_limit and abs(error) < error_limit, (move, demo.stdout)
        assert not settles or settle == settle, (move, demo.stdout)
    bag = tmp_path / name / 'bag'
    assert (bag / 'metadata.yaml').is_file()
    assert f'bag: {bag}' in demo.stdout
    png = tmp_path / name / 'run.png'
    assert png.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    assert f'plot: {png}' in demo.stdout
    return bag, rows, run


def analyse(bag, tmp_path):
    result = subprocess.run([executable('analyse_bag'), bag, '--namespace', NS, '--output',
                             tmp_path, '--no-progress'], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr
    assert (tmp_path / f'{pathlib.Path(bag).name}.png').is_file()
    return figures(result.stdout)


def test_the_main_job_in_real_time(tmp_path):
    # In real time the graph adds 1-3 control periods of transport on a loaded 2-core machine,
    # with spikes of tens to hundreds of ms: the lag-budgeted SMC then overshoots a little and,
    # slowed by the latency it schedules its approach on, may end a step's 8 s short of the
    # target (seen: 1.7 deg at load 4-5). The controller's goals are the lockstep run's, below,
    # which drives all six steps; here the main job runs in real time and its bag gives back
    # its figures. Three of the six steps (-30 -> 0 -> +30 -> +10 deg, both ways).
    bag, rows, run = run_demo(tmp_path, 'demo', overshoot_limit=4.0, error_limit=5.0, moves=3,
                              settles=False)
    # The figures printed are those anyone gets from the bag later.
    # (By their text: a NaN settling time, a step that did not settle, equals itself.)
    assert repr(analyse(bag, tmp_path)) == repr((rows, run))


def test_a_replay_of_the_recorded_commands_reproduces_the_run(process, ros, tmp_path):
    """In lockstep on sim time both runs are the same on any machine, however loaded."""
    original_bag, rows_a, run_a = run_demo(tmp_path, 'demo', '--lockstep', '--time-scale',
                                           str(TIME_SCALE))
    replay_bag = tmp_path / 'replay'
    common = ['--ros-args', '-r', f'__ns:={NS}']
    recorder = process([executable('bag_recorder'), *common, '--params-file',
                        TOP / 'config/bag_recorder.yaml', '-p', f'output:={replay_bag}',
                        '-p', 'use_sim_time:=true'])
    ctl = process([executable('controller'), *common, '--params-file',
                   TOP / 'config/controller.yaml', '-p', 'command_timeout:=0.0', '-p',
                   'use_sim_time:=true'])
    player = process([executable('bag_player'), *common, '--params-file',
                      TOP / 'config/bag_player.yaml', '-p', f'bag:={original_bag}', '-p',
                      f'topics:=[{NS}/joint_command]', '-p', 'follow_clock:=true'])
    # The simulation starts last, at sim time 0 as the original did: the player then plays
    # each command at the sim time it was recorded at, into the same simulation.
    node = ros.node('replay_check')
    assert ros.spin_until(lambda: node.count_subscribers(f'{NS}/joint_command') >= 2
                          and node.count_publishers(f'{NS}/joint_command') >= 1, 60), \
        ctl.output() + recorder.output() + player.output()
    sim = process([executable('simulator'), *common, '--params-file',
                   TOP / 'config/simulator.yaml', '-p', f'time_scale:={TIME_SCALE}', '-p',
                   'publish_clock:=true', '-p', 'lockstep:=true'])
    assert player.popen.wait(240) == 0, player.output()
    for p in (recorder, ctl, sim):
        assert p.stop() == 0, p.output()
    assert 'lockstep' in sim.output()

    rows_b, run_b = analyse(replay_bag, tmp_path)
    assert rows_b.keys() == rows_a.keys(), (rows_a, rows_b)
    # The bound: every tracking figure within 5 %. Overshoot and error are hundredths
    # of a degree, where 5 % is below one ADC count (0.08 deg): those may differ by a count.
    for move, (settle_a, over_a, err_a) in rows_a.items():
        settle_b, over_b, err_b = rows_b[move]
        assert abs(settle_b - settle_a) <= 0.05 * settle_a, (move, settle_a, settle_b)
        assert abs(over_b - over_a) <= max(0.05 * over_a, COUNT_DEG), (move, over_a, over_b)
        assert abs(err_b - err_a) <= max(0.05 * abs(err_a), COUNT_DEG), (move, err_a, err_b)
    for name, a, b in zip(('RMS error', 'max error', 'duty TV', 'heating energy'), run_a,
                          run_b):
        assert abs(b - a) <= 0.05 * abs(a), (name, a, b)


def test_the_main_job_on_the_emulator_reports_the_heating_energy(tmp_path):
    """No ground truth on the hardware path: the energy comes from servo/state (duty, supply)
    and the wire's resistance, not NaN."""
    # Two of the six steps (-30 -> 0 -> +30 deg): the hardware path is real time only.
    demo = subprocess.run([executable('servo_demo'), '--emulator', '--moves', '2', '--output',
                           str(tmp_path / 'emu'), '--no-progress'], capture_output=True,
                          text=True, timeout=300)
    assert demo.returncode == 0, demo.stdout + demo.stderr
    rows, run = figures(demo.stdout)
    energy = run[3]
    assert 'energy estimated from servo/state' in demo.stdout, demo.stdout
    # Heating the emulated 0.25 mm wire through a 24 s run: tens of joules, not NaN.
    assert 5.0 < energy < 500.0, demo.stdout
    steps = re.findall(r'^\s*[+-]\d+ -> [+-]\d+ deg.*\s(\S+)$', demo.stdout, re.M)
    assert len(steps) == 2 and all(float(e) == float(e) for e in steps), demo.stdout


def test_the_estimated_heating_power_is_duty_times_v_squared_over_r():
    from bowden_servo_msgs.msg import ServoState
    from bowden_servo_ros.core.control import metrics
    from bowden_servo_ros.core.model.lpv import HoldCurve
    from bowden_servo_ros.core.model.plant import PlantParameters
    from bowden_servo_ros.tools.analysis import estimated_power
    assert metrics.heater_power(0.5, 10.0, 4.0) == 12.5
    states = [ServoState(duty_applied=d, supply_voltage=10.0, position=a)
              for d, a in ((0.0, -0.5), (0.5, 0.0), (1.0, 0.5), (1.0, float('nan')))]
    for k, state in enumerate(states):
        state.header.stamp.sec = k
    t, power = estimated_power(states)
    curve = HoldCurve.of(PlantParameters())
    assert list(t) == [0.0, 1.0, 2.0, 3.0]
    assert power[0] == 0.0
    assert abs(power[1] - 0.5 * 100.0 / curve.resistance_at(0.0)) < 1e-12
    assert abs(power[2] - 100.0 / curve.resistance_at(0.5)) < 1e-12
    assert abs(power[3] - 100.0 / curve.resistance_at(0.0)) < 1e-12, 'unknown angle: mid'
