"""Tracking metrics on sampled traces (ROS-free; the bag analysis reuses them).

Inputs are sequences of equal length: times in s, angles in rad, duty 0..1, power in W.
"""

import math

import numpy as np


def _arrays(*values):
    return [np.asarray(v, dtype=float) for v in values]


def settling_time(times, angle, target, step, band=0.02):
    """Time (s, from ``times[0]``) after which ``angle`` stays within ``band * |step|``.

    NaN if the trace ends outside the band; 0 if it never leaves it.
    """
    t, a = _arrays(times, angle)
    tolerance = band * abs(step)
    outside = np.nonzero(np.abs(a - target) > tolerance)[0]
    if outside.size == 0:
        return 0.0
    last = outside[-1]
    if last + 1 >= t.size:
        return math.nan
    return float(t[last + 1] - t[0])


def overshoot(angle, target, start):
    """Largest excursion (rad, >= 0) past ``target`` in the direction of the move."""
    (a,) = _arrays(angle)
    direction = 1.0 if target >= start else -1.0
    return max(0.0, float(np.max(direction * (a - target))))


def steady_state_error(times, angle, target, window=1.0):
    """Mean of ``angle - target`` (rad) over the last ``window`` seconds."""
    t, a = _arrays(times, angle)
    tail = t >= t[-1] - window
    return float(np.mean(a[tail] - target))


def rms_error(reference, angle):
    """Root-mean-square tracking error, rad."""
    r, a = _arrays(reference, angle)
    return float(np.sqrt(np.mean((a - r) ** 2)))


def max_error(reference, angle):
    """Largest absolute tracking error, rad."""
    r, a = _arrays(reference, angle)
    return float(np.max(np.abs(a - r)))


def duty_variation_rate(times, duty):
    """Total variation of the duty per second (1/s): a measure of chattering."""
    t, d = _arrays(times, duty)
    span = t[-1] - t[0]
    return float(np.sum(np.abs(np.diff(d))) / span) if span > 0.0 else 0.0


def heating_energy(times, power):
    """Electrical energy into the wire (J), rectangle rule on the sample grid."""
    t, p = _arrays(times, power)
    if t.size < 2:
        return 0.0
    return float(np.sum(p[:-1] * np.diff(t)))


def heater_power(duty, supply_voltage, resistance):
    """Electrical power into the wire (W): duty x V^2 / R, the plant's heating law.

    For a run without the simulator's ground truth (hardware, the emulator): ``duty`` and
    ``supply_voltage`` (V) as servo/state reports them, ``resistance`` (ohm) the wire's.
    """
    d, v, r = (np.asarray(x, dtype=float) for x in (duty, supply_voltage, resistance))
    return d * v * v / r


def swing_ratio(angle, reference):
    """Peak-to-peak of ``angle`` over peak-to-peak of ``reference`` (the paper's 70 % measure)."""
    a, r = _arrays(angle, reference)
    span = float(np.ptp(r))
    return float(np.ptp(a)) / span if span > 0.0 else math.nan


def limit_cycle_amplitude(times, angle, window=3.0):
    """Peak-to-peak (rad) of ``angle`` over the last ``window`` seconds of a hold."""
    t, a = _arrays(times, angle)
    return float(np.ptp(a[t >= t[-1] - window]))


def commanded(stamps, command_stamps):
    """Mask of ``stamps`` inside the commanded stretch: first to last of ``command_stamps``.

    Before the first command the servo idles and after the last it holds for as long as the
    recording went on; scoring either would make whole-run figures depend on when the
    recording started or stopped. All True when there are no commands. Any one time unit.
    """
    s = np.asarray(stamps)
    if len(command_stamps) == 0:
        return np.ones(s.shape, dtype=bool)
    return (s >= min(command_stamps)) & (s <= max(command_stamps))
