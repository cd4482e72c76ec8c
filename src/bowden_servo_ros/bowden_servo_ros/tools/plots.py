"""PNG plots of a servo run (the analogue of the paper's Fig. 12), from recorded messages."""

import math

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
    axes[-1].set_xlabel('time, s')
    for a in axes:
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
