"""Tracking figures of a recorded run, from controller/state and simulator/truth messages.

Shared by `servo_demo` (live) and `analyse_bag` (from a bag): the run is cut into the
stretches where the reference was constant (the steps of the run), and each is scored with
`core.control.metrics`, on the true angle when the simulator's ground truth is there and on the
measured one otherwise.
"""

from dataclasses import dataclass
import math

import numpy as np

from bowden_servo_ros.core.control import metrics
from bowden_servo_ros.ros.conversions import time_to_seconds

# A stretch shorter than this (s) is a ramp or a sine sample, not a step to score.
MIN_STEP_S = 1.0


@dataclass
class Trace:
    """A run as arrays: times in s from the first sample, angles in rad.

    ``power_t`` / ``power`` (W) are the heating power the energy figures integrate: the
    simulator's truth when the run has it, else estimated from servo/state (duty, supply) and
    the model wire's resistance (`estimated_power`); empty if neither.
    """

    t: np.ndarray
    reference: np.ndarray
    position: np.ndarray      # measured (controller's estimate)
    duty: np.ndarray
    truth_t: np.ndarray
    truth_position: np.ndarray
    power_t: np.ndarray
    power: np.ndarray         # W
    power_estimated: bool = False

    @classmethod
    def of(cls, control_states, truths, t0=None, servo_states=(), params=None):
        t = np.array([time_to_seconds(c.header.stamp) for c in control_states])
        tt = np.array([time_to_seconds(m.header.stamp) for m in truths])
        if t0 is None:
            t0 = t[0] if t.size else 0.0
        if truths:
            power_t, power = tt, np.array([m.heating_power for m in truths])
        else:
            power_t, power = estimated_power(servo_states, params)
        return cls(t=t - t0, reference=np.array([c.reference for c in control_states]),
                   position=np.array([c.position for c in control_states]),
                   duty=np.array([c.duty for c in control_states]),
                   truth_t=tt - t0, truth_position=np.array([m.position for m in truths]),
                   power_t=power_t - t0 if power_t.size else power_t, power=power,
                   power_estimated=not truths and bool(power.size))


def estimated_power(servo_states, params=None):
    """(times s, W) of the heating power from servo/state: duty_applied x V^2 / R.

    R is the model wire's resistance at the static martensite fraction of the measured angle
    (`lpv.HoldCurve`, of ``params``, default the stack's `PlantParameters`: those the emulator
    runs); where the angle is unknown, at mid-stroke.
    """
    if not servo_states:
        return np.array([]), np.array([])
    from bowden_servo_ros.core.model.lpv import HoldCurve
    from bowden_servo_ros.core.model.plant import PlantParameters
    curve = HoldCurve.of(params or PlantParameters())
    t = np.array([time_to_seconds(m.header.stamp) for m in servo_states])
    angle = np.array([m.position for m in servo_states])
    resistance = np.array([curve.resistance_at(a if math.isfinite(a) else 0.0) for a in angle])
    return t, metrics.heater_power([m.duty_applied for m in servo_states],
                                   [m.supply_voltage for m in servo_states], resistance)


def steps(trace):
    """``(begin s, end s, previous reference, reference)`` of each constant-reference stretch."""
    r = trace.reference
    valid = np.isfinite(r)
    out = []
    i = 0
    while i < r.size:
        if not valid[i]:
            i += 1
            continue
        j = i
        while j + 1 < r.size and valid[j + 1] and r[j + 1] == r[i]:
            j += 1
        previous = r[i - 1] if i > 0 and valid[i - 1] else math.nan
        if trace.t[j] - trace.t[i] >= MIN_STEP_S and math.isfinite(previous):
            out.append((trace.t[i], trace.t[j], previous, r[i]))
        i = j + 1
    return out


def step_figures(trace):
    """One dict of figures per step: settling (s), overshoot and error (deg), TV/s, J."""
    rows = []
    truth = trace.truth_t.size > 0
    for begin, end, previous, target in steps(trace):
        c = (trace.t >= begin) & (trace.t <= end)
        if truth:
            s = (trace.truth_t >= begin) & (trace.truth_t <= end)
            t, angle = trace.truth_t[s], trace.truth_position[s]
        else:
            t, angle = trace.t[c], trace.position[c]
        if t.size < 10:
            continue
        rows.append({
            'move': f'{math.degrees(previous):+.0f} -> {math.degrees(target):+.0f} deg',
            'settling_s': metrics.settling_time(t, angle, target, target - previous),
            'overshoot_deg': math.degrees(metrics.overshoot(angle, target, previous)),
            'steady_error_deg': math.degrees(metrics.steady_state_error(t, angle, target)),
            'duty_tv_per_s': metrics.duty_variation_rate(trace.t[c], trace.duty[c]),
            'energy_j': _energy(trace, begin, end),
        })
    return rows


def run_figures(trace):
    """Whole-run figures: RMS and max tracking error (deg), duty TV/s, energy (J)."""
    ok = np.isfinite(trace.reference) & np.isfinite(trace.position)
    if not ok.any():
        return {}
    return {
        'rms_error_deg': math.degrees(metrics.rms_error(trace.reference[ok],
                                                        trace.position[ok])),
        'max_error_deg': math.degrees(metrics.max_error(trace.reference[ok],
                                                        trace.position[ok])),
        'duty_tv_per_s': metrics.duty_variation_rate(trace.t, trace.duty),
        'energy_j': _energy(trace),
    }


def _energy(trace, begin=-math.inf, end=math.inf):
    """Heating energy (J) between ``begin`` and ``end`` s; NaN without a power trace."""
    if not trace.power.size:
        return math.nan
    s = (trace.power_t >= begin) & (trace.power_t <= end)
    return metrics.heating_energy(trace.power_t[s], trace.power[s])


def format_figures(rows, run, estimated=False):
    """The figures as the text table both commands print."""
    lines = [f'{"move":>18} {"settle 2% s":>12} {"overshoot":>10} {"ss error":>9} '
             f'{"duty TV/s":>10} {"energy J":>9}']
    for r in rows:
        lines.append(f'{r["move"]:>18} {r["settling_s"]:>12.2f} {r["overshoot_deg"]:>8.2f} deg '
                     f'{r["steady_error_deg"]:>+6.2f} deg {r["duty_tv_per_s"]:>9.2f} '
                     f'{r["energy_j"]:>9.1f}')
    if run:
        lines.append(f'whole run: RMS error {run["rms_error_deg"]:.2f} deg, max '
                     f'{run["max_error_deg"]:.2f} deg, duty TV {run["duty_tv_per_s"]:.2f} /s, '
                     f'heating energy {run["energy_j"]:.1f} J')
    if estimated:
        lines.append('energy estimated from servo/state: duty x V^2 / R of the model wire '
                     '(no ground truth in this run)')
    return '\n'.join(lines)
