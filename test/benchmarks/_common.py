"""Helpers shared by the benchmark scripts: CPU time of a process, percentiles."""

import os
import pathlib
import sys

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
import conftest  # noqa: E402,F401  (loopback DDS, private domain)

TICKS = os.sysconf('SC_CLK_TCK')


def cpu_seconds(pid):
    """User + system CPU time (s) of process ``pid`` and its threads."""
    fields = pathlib.Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICKS


def percentile(values, q):
    values = sorted(values)
    if not values:
        return float('nan')
    i = min(len(values) - 1, max(0, int(round(q / 100 * (len(values) - 1)))))
    return values[i]


def start_servo():
    """The simulator and the controller (no command timeout) as processes, shipped parameters."""
    top = conftest.TOP
    sim = conftest.Process([conftest.executable('simulator'), '--ros-args', '--params-file',
                            top / 'config/simulator.yaml'])
    ctl = conftest.Process([conftest.executable('controller'), '--ros-args', '--params-file',
                            top / 'config/controller.yaml', '-p', 'command_timeout:=0.0'])
    return sim, ctl
