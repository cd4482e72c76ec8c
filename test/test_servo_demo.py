"""The main job end to end: bring-up, a Fig. 12 sequence of moves, figures and a plot."""

import re
import subprocess

from conftest import executable


def test_the_main_job_tracks_the_moves_and_writes_a_plot(tmp_path):
    result = subprocess.run([executable('servo_demo'), '--time-scale', '1', '--output',
                             str(tmp_path), '--no-progress'], capture_output=True, text=True,
                            timeout=180)
    assert result.returncode == 0, result.stdout + result.stderr
    rows = re.findall(r'^\s*([+-]\d+) -> ([+-]\d+) deg\s+(\S+)\s+(\S+) deg\s+(\S+) deg',
                      result.stdout, re.M)
    assert len(rows) == 6, result.stdout
    for start, target, settle, overshoot, error in rows:
        # The controller issue's goals: overshoot under 1 deg, steady-state error under 0.5.
        assert abs(float(error)) < 0.5, (start, target, error)
        assert float(overshoot) < 1.0, (start, target, overshoot)
        assert settle != 'nan', (start, target, 'never settled')
    png = tmp_path / 'run.png'
    assert png.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    assert f'plot: {png}' in result.stdout
