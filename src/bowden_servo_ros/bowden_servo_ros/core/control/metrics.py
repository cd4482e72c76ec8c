"""Tracking metrics on sampled traces (ROS-free; the bag analysis reuses them).

Inputs are sequences of equal length: times in s, angles in rad, duty 0..1, power in W.
"""

from dataclasses import dataclass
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


@dataclass(frozen=True)
class FrequencyPoint:
    """The tracked response at one frequency: ``swing`` (peak-to-peak ratio, the paper's 70 %
    measure), ``gain`` (ratio of the fundamentals) and ``phase_lag`` (rad, > 0 = angle behind,
    in (-pi, pi]) of the angle against the reference."""

    frequency: float   # Hz
    swing: float
    gain: float
    phase_lag: float   # rad


def _fundamental(t, x, frequency):
    """Least-squares ``(amplitude, phase rad)`` of the sine at ``frequency`` Hz in ``x``."""
    w = 2.0 * math.pi * frequency
    basis = np.column_stack([np.sin(w * t), np.cos(w * t), np.ones_like(t)])
    (s, c, _), *_ = np.linalg.lstsq(basis, x, rcond=None)
    return math.hypot(s, c), math.atan2(c, s)


def frequency_response(times, angle, reference, frequency):
    """`FrequencyPoint` of a sine-tracking run (times s, angles rad; whole periods best).

    The swing alone cannot tell a response that follows from one that swings as wide half a
    period late (180 deg behind, its error twice the reference's amplitude): the phase lag of
    the fundamental is reported beside it.
    """
    t, a, r = _arrays(times, angle, reference)
    if not (frequency > 0.0 and math.isfinite(frequency)):
        raise ValueError(f'frequency {frequency!r} Hz must be finite and > 0')
    amp_a, phase_a = _fundamental(t, a, frequency)
    amp_r, phase_r = _fundamental(t, r, frequency)
    lag = math.remainder(phase_r - phase_a, 2.0 * math.pi)
    if lag <= -math.pi:
        lag += 2.0 * math.pi
    return FrequencyPoint(frequency=float(frequency), swing=swing_ratio(a, r),
                          gain=amp_a / amp_r if amp_r > 0.0 else math.nan, phase_lag=lag)


@dataclass(frozen=True)
class Bandwidth:
    """The result of `bandwidth_scan`: ``frequency`` Hz (NaN if not bracketed), the phase lag
    (rad) there, and the scan's bracket ``(below, above)`` Hz."""

    frequency: float
    phase_lag: float
    bracket: tuple


def bandwidth_scan(points, threshold=0.7):
    """The first frequency, scanning upward, at which the swing falls below ``threshold``.

    ``points``: `FrequencyPoint`s in any order. The crossing is interpolated in log frequency
    between the last point at or above the threshold and the first below it, and the phase
    lag with it. A response that is not monotonic in frequency (a swing that recovers at a
    higher frequency, half a period late) does not move the result: what counts is where the
    swing is first lost. NaN when the lowest frequency is already below the threshold or no
    point is.
    """
    ordered = sorted(points, key=lambda p: p.frequency)
    for i, p in enumerate(ordered):
        if p.swing < threshold:
            if i == 0:
                return Bandwidth(math.nan, math.nan, (math.nan, p.frequency))
            q = ordered[i - 1]
            u = (q.swing - threshold) / (q.swing - p.swing)
            f = q.frequency * (p.frequency / q.frequency) ** u
            return Bandwidth(float(f), q.phase_lag + u * (p.phase_lag - q.phase_lag),
                             (q.frequency, p.frequency))
    top = ordered[-1].frequency if ordered else math.nan
    return Bandwidth(math.nan, math.nan, (top, math.nan))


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
