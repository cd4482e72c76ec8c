"""The identification experiment: an open-loop heating program and the guards that keep it safe.

`ExcitationProgram` is a heating power against time, built so that every parameter the fit
(`core.ident.fit`) estimates leaves its mark in the angle:

1. **rest**, heater off: the ambient and the rest angle (potentiometer offset, band preload);
2. **steps** at several levels of the top power ``P_top``, each held and then cooled: the
   thermal capacities and conductances (time constants and steady rises at several powers),
   the transformation temperatures and steepness (the static angle at each level on the heating
   branch, then on cooling), the stroke mapping;
3. **reversals**, from the top of the stroke a staircase that turns at ever smaller depths:
   nested minor loops, for the hysteresis's return-point memory and the latent heat;
4. **rich**, a pseudo-random binary sequence between two levels inside the transformation,
   with seeded random hold times from a tenth to half the thermal time constant: excitation at
   every frequency the heat transfer passes;
5. **cool**, heater off to the end.

``P_top`` is the model's hold power on the heating branch at the top of the stroke window (the
model: `model.*`, the design model the controller uses). The levels are fractions of it, so the
program suits any supply (the duty is the power over V^2 / R with the measured V) and any device
roughly like the model; the segments' lengths scale with the model's time constant C / G and
then together to the requested duration.

`Excitation` runs the program against the measurements, with three guards:

* **thermal**: the power never exceeds ``P_max = G (T_limit - T_ambient)``, the model's
  conductance times the allowed rise. The heat flows of wire, tube and air form a cooperative
  (Metzler) network, so under any power at or below ``P_max`` the wire stays at or below the
  steady temperature ``P_max`` gives it, ``T_limit``; `design_parameters` gives the design model
  the truth plant's steady wire temperature at every power, and latent heat only slows the rise;
* **position**: within ``position_margin`` of the top of the window the heater is off, and it
  stays off until the angle is back below twice the margin (the bottom end is the heater-off
  rest, where the band holds the wire: nothing to back off from there);
* **fault**: any fault (`stop`) ends the program at once with the heater off.

Times in s (the measurements' stamps), angles in rad, powers in W, duties in [0, 1].
"""

from bisect import bisect_right
from dataclasses import dataclass
import enum
import math
import random

import numpy as np

from bowden_servo_ros.core.errors import ParameterError
from bowden_servo_ros.core.model.lpv import HoldCurve
from bowden_servo_ros.core.model.plant import DerivedConstants, PlantParameters

# Levels, as fractions of P_top. On the model the heating branch spans about 0.85-1.0 of it
# and the cooling branch about 0.45-0.6 (the hysteresis gap between): levels spread over both
# so that a device up to tens of percent off the model still lands some inside each branch.
# The highest step goes past the top so that the fit sees the stroke's end (the position guard
# cuts it there).
STEP_LEVELS = (0.7, 0.9, 1.0, 1.2)
REVERSAL_LEVELS = (0.5, 0.95, 0.6, 0.9, 0.68, 0.85)   # turns ever closer: nested minor loops
RICH_LEVELS = (0.5, 1.05)
# Segment lengths in thermal time constants (C / G of the model), before scaling to the
# duration: rest, each step's hold and its cool-down, each reversal, rich, final cool.
REST_TAU = 1.25
STEP_HOLD_TAU = 2.5
STEP_COOL_TAU = 1.5
REVERSAL_TAU = 1.25
RICH_TAU = 10.0
COOL_TAU = 3.0
RICH_HOLD_TAU = (0.1, 0.5)   # PRBS hold times, in time constants
MIN_DURATION = 60.0          # s: shorter cannot hold a step for a time constant
MAX_DURATION = 24 * 3600.0


class Segment(enum.Enum):
    REST = 'rest'
    STEPS = 'steps'
    REVERSALS = 'reversals'
    RICH = 'rich'
    COOL = 'cool'


@dataclass(frozen=True)
class ExcitationConfig:
    """What the experiment may do."""

    duration: float = 300.0               # s, the whole program
    seed: int = 1                         # of the rich segment's hold times
    duty_max: float = 1.0                 # cap on the duty it sends
    position_min: float = math.radians(-45.0)   # rad, the stroke window
    position_max: float = math.radians(40.0)
    position_margin: float = math.radians(3.0)  # rad, the top's back-off band
    temperature_limit: float = 110.0      # degC, the wire's steady temperature at P_max
    min_supply_voltage: float = 1.0       # V, below it the heater cannot work: a fault

    def __post_init__(self):
        if not MIN_DURATION <= self.duration <= MAX_DURATION:
            raise ParameterError('duration', self.duration,
                                 f'must be in [{MIN_DURATION:g}, {MAX_DURATION:g}] s: the '
                                 'steps need a thermal time constant each')
        if not 0.0 < self.duty_max <= 1.0:
            raise ParameterError('duty_max', self.duty_max, 'must be in (0, 1]')
        if not self.position_min < self.position_max:
            raise ParameterError('position_max', self.position_max,
                                 f'must be above position_min ({self.position_min!r})')
        if not 0.0 < 2.0 * self.position_margin < self.position_max - self.position_min:
            raise ParameterError('position_margin', self.position_margin,
                                 'must be > 0 and twice it inside the stroke window')
        if not math.isfinite(self.temperature_limit):
            raise ParameterError('temperature_limit', self.temperature_limit, 'must be finite')
        if not (math.isfinite(self.min_supply_voltage) and self.min_supply_voltage >= 0.0):
            raise ParameterError('min_supply_voltage', self.min_supply_voltage, 'must be >= 0 V')


@dataclass(frozen=True)
class Piece:
    start: float      # s from the program's start
    segment: Segment
    level: float      # fraction of P_top


class ExcitationProgram:
    """The power program: pieces of constant power, ``power(t)`` W at ``t`` s from the start."""

    def __init__(self, config, model):
        if not isinstance(model, PlantParameters):
            raise ParameterError('model', type(model).__name__, 'must be PlantParameters')
        self.config = config
        self.model = model
        c = DerivedConstants.of(model)
        self.time_constant = c.heat_capacity_sensible / c.conductance   # s, C / G
        self.curve = curve = HoldCurve.of(model)
        top = config.position_max - config.position_margin
        self.top_power = max(1e-6, float(np.interp(top, curve.angles, curve.power_heating)))
        self.max_power = c.conductance * (config.temperature_limit - model.ambient_temperature)
        if self.max_power <= 0.0:
            raise ParameterError('temperature_limit', config.temperature_limit,
                                 f'must be above the ambient, {model.ambient_temperature:g} C')
        self.resistance_min = min(c.resistance_martensite, c.resistance_austenite)
        self.pieces = self._build(config)
        self._starts = [p.start for p in self.pieces]

    def _build(self, config):
        plan = [(Segment.REST, REST_TAU, 0.0)]
        for level in STEP_LEVELS[:-1]:
            plan += [(Segment.STEPS, STEP_HOLD_TAU, level), (Segment.STEPS, STEP_COOL_TAU, 0.0)]
        # The last, highest step is not cooled: the reversals start from the top of the stroke.
        plan.append((Segment.STEPS, STEP_HOLD_TAU, STEP_LEVELS[-1]))
        plan += [(Segment.REVERSALS, REVERSAL_TAU, level) for level in REVERSAL_LEVELS]
        rich_index = len(plan)
        plan += [(Segment.RICH, RICH_TAU, None), (Segment.COOL, COOL_TAU, 0.0)]
        scale = config.duration / (self.time_constant * sum(tau for _, tau, _ in plan))
        pieces, t = [], 0.0
        rng = random.Random(config.seed)
        for index, (segment, tau, level) in enumerate(plan):
            length = tau * self.time_constant * scale
            if index != rich_index:
                pieces.append(Piece(t, segment, level))
            else:   # alternate the two levels with seeded random holds
                low, high = (h * self.time_constant * scale for h in RICH_HOLD_TAU)
                s, k = t, rng.randrange(2)
                while s < t + length:
                    pieces.append(Piece(s, segment, RICH_LEVELS[k]))
                    s += rng.uniform(low, high)
                    k = 1 - k
            t += length
        self.duration = t
        return pieces

    def piece(self, t):
        """The piece in effect ``t`` s after the start (the last one after the end)."""
        return self.pieces[max(0, bisect_right(self._starts, t) - 1)]

    def power(self, t):
        """Programmed heating power (W) ``t`` s after the start, within the thermal cap."""
        if t >= self.duration:
            return 0.0
        return min(self.max_power, self.piece(t).level * self.top_power)

    def segments(self):
        """(segment, start s, end s) of each segment, in order."""
        out = []
        for p in self.pieces:
            if out and out[-1][0] == p.segment:
                continue
            if out:
                out[-1] = (out[-1][0], out[-1][1], p.start)
            out.append((p.segment, p.start, self.duration))
        return out


class Phase(enum.Enum):
    WAITING = 'waiting'       # no measurement yet
    RUNNING = 'running'
    BACKING_OFF = 'backing off'
    DONE = 'done'
    FAULT = 'fault'


@dataclass(frozen=True)
class ExcitationStep:
    duty: float
    phase: Phase
    segment: Segment


class Excitation:
    """The program against the measurements: ``update`` once per measurement."""

    def __init__(self, config, model):
        self.config = config
        self.program = ExcitationProgram(config, model)
        self.start = None
        self.phase = Phase.WAITING
        self.reason = ''
        self.backed_off = 0     # times the position guard cut the heater

    @property
    def finished(self):
        return self.phase in (Phase.DONE, Phase.FAULT)

    def elapsed(self, t):
        return 0.0 if self.start is None else t - self.start

    def update(self, t, angle, supply_voltage):
        """Duty for the measurement ``angle`` (rad) at ``t`` (s) with the supply (V)."""
        cfg = self.config
        if self.finished:
            return ExcitationStep(0.0, self.phase, Segment.COOL)
        if not (math.isfinite(t) and math.isfinite(angle)):
            self.stop(f'measurement not finite (t={t!r}, angle={angle!r})')
            return ExcitationStep(0.0, self.phase, Segment.COOL)
        if not (math.isfinite(supply_voltage) and supply_voltage >= cfg.min_supply_voltage):
            self.stop(f'supply {supply_voltage!r} V is below min_supply_voltage '
                      f'({cfg.min_supply_voltage:g} V): the heater cannot work')
            return ExcitationStep(0.0, self.phase, Segment.COOL)
        if self.start is None:
            self.start = t
            self.phase = Phase.RUNNING
        elapsed = t - self.start
        if elapsed < 0.0:
            self.stop(f'time ran back by {-elapsed:.3f} s')
            return ExcitationStep(0.0, self.phase, Segment.COOL)
        piece = self.program.piece(elapsed)
        if elapsed >= self.program.duration:
            self.phase = Phase.DONE
            return ExcitationStep(0.0, self.phase, piece.segment)
        top = cfg.position_max - cfg.position_margin
        if self.phase == Phase.RUNNING and angle > top:
            self.phase = Phase.BACKING_OFF
            self.backed_off += 1
        elif self.phase == Phase.BACKING_OFF and angle < top - cfg.position_margin:
            self.phase = Phase.RUNNING
        if self.phase == Phase.BACKING_OFF:
            return ExcitationStep(0.0, self.phase, piece.segment)
        power = self.program.power(elapsed)
        # The model's resistance at this angle gives the programmed power; the thermal cap is
        # taken at the lowest resistance, so that no phase fraction gives more than P_max.
        v2 = supply_voltage * supply_voltage
        duty = min(power * self.program.curve.resistance_at(angle),
                   self.program.max_power * self.program.resistance_min) / v2
        return ExcitationStep(min(cfg.duty_max, duty), self.phase, piece.segment)

    def stop(self, reason):
        """A fault: the program ends with the heater off."""
        if not self.finished:
            self.phase = Phase.FAULT
            self.reason = reason


def run_on(plant, excitation, potentiometer=None, period=0.005, substeps=5):
    """Run ``excitation`` on a simulated ``plant`` (`TruthPlant` or `SmaServoPlant`) as the node
    runs it on a servo: the duty answers each sample of the angle (read through
    ``potentiometer``, a `Potentiometer`, when given), held for ``period`` s in ``substeps``
    physics steps. Returns numpy arrays (t s, duty, supply V, measured angle rad) per sample,
    as a bag of the experiment holds them."""
    supply = plant.params.supply_voltage
    rows, t = [], 0.0
    dt = period / substeps
    while not excitation.finished:
        angle = plant.angle if potentiometer is None else \
            potentiometer.params.angle_of(potentiometer.read(plant.angle))
        duty = excitation.update(t, angle, supply).duty
        rows.append((t, duty, supply, angle))
        for _ in range(substeps):
            plant.step(duty, dt)
        t += period
    return tuple(np.array(column) for column in zip(*rows))
