"""PNG plots of a servo run (the analogue of the paper's Fig. 12), from recorded messages, and
of a fitted model against its bags."""

import math

import numpy as np

from bowden_servo_ros.ros.conversions import time_to_seconds


def plot_run(path, control_states, truths, t0=0.0):
    """Reference and angle, duty, sliding variable, temperature and phase fraction -> PNG.

    ``control_states`` are ControllerState messages, ``truths`` PlantTruth messages (may be
    empty: a real servo has no ground truth); times are shown relative to ``t0`` (s).
    """
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    t = [time_to_seconds(c.header.stamp) - t0 for c in control_states]
    rows = 4 if truths else 3
    fig, axes = plt.subplots(rows, 1, figsize=(9, 2.2 * rows), sharex=True)
    ax = axes[0]
    ax.plot(t, [math.degrees(c.reference) for c in control_states], 'k--', lw=1,
            label='reference')
    ax.plot(t, [math.degrees(c.position) for c in control_states], lw=1.2,
            label='angle (measured)')
    if truths:
        ax.plot([time_to_seconds(m.header.stamp) - t0 for m in truths],
                [math.degrees(m.position) for m in truths], lw=0.8, alpha=0.7,
                label='angle (true)')
    ax.set_ylabel('angle, deg')
    ax.legend(loc='upper right', fontsize=8)
    ax.set_title('Bowden-tube SMA servo: tracking')
    axes[1].plot(t, [c.duty for c in control_states], lw=0.8)
    axes[1].set_ylabel('duty')
    axes[2].plot(t, [c.sliding_variable for c in control_states], lw=0.8)
    axes[2].set_ylabel('sliding var.')
    if truths:
        tt = [time_to_seconds(m.header.stamp) - t0 for m in truths]
        axes[3].plot(tt, [m.wire_temperature for m in truths], 'r', lw=1)
        axes[3].set_ylabel('T, degC', color='r')
        twin = axes[3].twinx()
        twin.plot(tt, [m.martensite_fraction for m in truths], 'b', lw=1)
        twin.set_ylabel('xi', color='b')
    return _save(fig, axes, path)


def plot_fit(path, params, record, holdout=None, dt=0.005):
    """The fitted model's angle against a bag's (and a held-out one's), with the duty -> PNG.

    ``record``/``holdout`` are `core.ident.fit.Record`s; ``params`` the fitted TruthParameters.
    """
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    from bowden_servo_ros.core.ident.fit import Grid, simulate_one

    shown = [(r, label) for r, label in ((record, 'training'), (holdout, 'held out')) if r]
    fig, axes = plt.subplots(2 * len(shown), 1, figsize=(10, 2.6 * 2 * len(shown)))
    for k, (r, label) in enumerate(shown):
        grid = Grid.of(r, dt)
        t = (1 + np.arange(len(grid.duty))) * dt
        model = simulate_one(params, grid)
        ax = axes[2 * k]
        ax.plot(r.t - r.t[0], np.degrees(r.angle), lw=1.2, label='measured')
        ax.plot(t, np.degrees(model), lw=0.9, label='fitted model')
        rms = math.degrees(float(np.sqrt(np.mean((model - grid.angle) ** 2))))
        ax.set_title(f'{label}: {r.name}, RMS error {rms:.2f} deg')
        ax.set_ylabel('angle, deg')
        ax.legend(loc='upper right', fontsize=8)
        axes[2 * k + 1].plot(r.t - r.t[0], r.duty, lw=0.6)
        axes[2 * k + 1].set_ylabel('duty applied')
    return _save(fig, axes, path)


def _save(fig, axes, path):
    """Time axis label, grids, the PNG; the figure closed."""
    import matplotlib.pyplot as plt
    axes[-1].set_xlabel('time, s')
    for a in axes:
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
