"""The main job end to end, then its replay.

`servo_demo` brings up the simulated servo, drives a Fig. 12 sequence, records a bag and prints
the figures; the recorded joint_command stream, replayed into a fresh simulator and controller,
reproduces the run it came from; `analyse_bag` reads both bags. Real time: on sim time a
loaded 2-core machine delays the control loop and the runs stop being comparable.
"""

import re
import subprocess

from conftest import executable, TOP

NS = '/servo_demo'


def figures(text):
    """{move: (settling s, overshoot deg, error deg)} and the whole-run numbers of a table."""
    rows = {m[0]: tuple(float(x) for x in m[1:]) for m in re.findall(
        r'^\s*([+-]\d+ -> [+-]\d+) deg\s+(\S+)\s+(\S+) deg\s+(\S+) deg', text, re.M)}
    run = re.search(r'RMS error (\S+) deg, max (\S+) deg, duty TV (\S+) /s, heating energy '
                    r'(\S+) J', text)
    return rows, tuple(float(x) for x in run.groups())


def test_the_main_job_then_its_replay(process, tmp_path):
    demo = subprocess.run([executable('servo_demo'), '--output', str(tmp_path / 'demo'),
                           '--no-progress'], capture_output=True, text=True, timeout=180)
    assert demo.returncode == 0, demo.stdout + demo.stderr
    rows, _ = figures(demo.stdout)
    assert len(rows) == 6, demo.stdout
    for move, (settle, overshoot, error) in rows.items():
        # The controller issue's goals: overshoot under 1 deg, steady-state error under 0.5.
        assert overshoot < 1.0 and abs(error) < 0.5 and settle == settle, (move, demo.stdout)
    original_bag = tmp_path / 'demo/bag'
    assert (original_bag / 'metadata.yaml').is_file()
    assert f'bag: {original_bag}' in demo.stdout
    png = tmp_path / 'demo/run.png'
    assert png.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    assert f'plot: {png}' in demo.stdout

    replay_bag = tmp_path / 'replay'
    common = ['--ros-args', '-r', f'__ns:={NS}']
    recorder = process([executable('bag_recorder'), *common, '--params-file',
                        TOP / 'config/bag_recorder.yaml', '-p', f'output:={replay_bag}'])
    sim = process([executable('simulator'), *common, '--params-file',
                   TOP / 'config/simulator.yaml'])
    ctl = process([executable('controller'), *common, '--params-file',
                   TOP / 'config/controller.yaml', '-p', 'command_timeout:=0.0'])
    player = process([executable('bag_player'), *common, '--params-file',
                      TOP / 'config/bag_player.yaml', '-p', f'bag:={original_bag}', '-p',
                      f'topics:=[{NS}/joint_command]', '-p', 'delay:=2.0'])
    assert player.popen.wait(120) == 0, player.output()
    for p in (recorder, ctl, sim):
        assert p.stop() == 0, p.output()

    original = subprocess.run([executable('analyse_bag'), original_bag, '--namespace', NS,
                               '--output', tmp_path, '--no-progress'],
                              capture_output=True, text=True, timeout=120)
    replayed = subprocess.run([executable('analyse_bag'), replay_bag, '--namespace', NS,
                               '--output', tmp_path, '--no-progress'],
                              capture_output=True, text=True, timeout=120)
    assert original.returncode == 0 and replayed.returncode == 0, replayed.stderr
    assert (tmp_path / 'replay.png').is_file()
    rows_a, run_a = figures(original.stdout)
    rows_b, run_b = figures(replayed.stdout)
    assert len(rows_a) == 6 and rows_b.keys() == rows_a.keys(), (original.stdout,
                                                                  replayed.stdout)
    # Two real-time runs of the same commands are not the same run: step edges land anywhere
    # in a 50 ms command period, and right after a step the error changes at ~100 deg/s, so
    # the whole-run RMS error differed by up to 7 % and the heating energy by up to 6.3 %
    # between runs here; both are held to 15 %. Per step: the overshoot and the error are
    # hundredths of a degree, where 5 % is below one ADC count (0.08 deg), so they are
    # compared to 0.1 deg; settling times of 0.4-3 s differed by up to 0.34 s (the wire's
    # state inside the hysteresis gap at a step moves with the step's timing): 0.5 s.
    for move, (settle_a, over_a, err_a) in rows_a.items():
        settle_b, over_b, err_b = rows_b[move]
        assert abs(settle_b - settle_a) <= max(0.05 * settle_a, 0.5), (move, settle_a, settle_b)
        assert abs(over_b - over_a) <= 0.1 and abs(err_b - err_a) <= 0.1, move
    rms_a, _, _, energy_a = run_a
    rms_b, _, _, energy_b = run_b
    assert abs(rms_b - rms_a) <= 0.15 * rms_a, (rms_a, rms_b)
    assert abs(energy_b - energy_a) <= 0.15 * energy_a, (energy_a, energy_b)
