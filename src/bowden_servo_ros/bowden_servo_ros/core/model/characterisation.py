"""The paper's open-loop characterisation (its Figs. 9 and 10), run on the plant model.

ROS-free, plain Python. Every experiment runs at the simulator's 1 ms step on the truth plant
(`TruthPlant`, for `TruthParameters`, the default) or on the lumped `SmaServoPlant` (for
`PlantParameters`); drives that need the plant's conductance or band take them from the truth
plant's design model (`design_parameters`).

Drive amplitudes: Fig. 9's power sine swings from 0 to ``2 P_c`` (``sine_amplitude`` 1, the
largest unclipped sine); Fig. 10's heats at full duty of the supply.

* **Sine tracking** (Fig. 9, `tracking_frequency`). The heater follows a *power* sine
  ``P(t) = P_c (1 - cos(2 pi f t))`` with ``P_c = h A_s (T_c - T_inf)`` and ``T_c`` the middle
  of the hysteresis band, ``(C_A + C_M) / 2``; the duty is ``P(t) R(xi) / V^2`` from the
  present resistance. A power sine rather than a duty sine because P = d V^2 / R(xi) changes
  by 25 % with the phase, which would bend a duty sine in step with the response; and because
  the tube conducts 16x more heat than the bare wire, so one duty range cannot suit both. With
  this drive both configurations get the same quasi-static temperature swing, from ambient to
  ``2 T_c - T_inf``: the largest unclipped sine centred on the band. Their low-frequency
  responses are then the same full stroke and the roll-off compares the thermal dynamics
  only. The paper swept a chirp; here each frequency is held until the response is periodic
  (stepped sine), and the swing (max - min angle) of one period is compared with that at a
  low reference frequency. The 70 % frequency is found by bisection in log f. The supply
  (``CharacterisationSettings.sine_voltage``, 10 V) only has to be able to give the peak.
* **Step cycle time** (Fig. 10, `step_cycle`, `cycle_time_sweep`). At a supply voltage V the
  heater is fully on until the rocker reaches 90 % of its quasi-static stroke, then off until
  it is back below 10 %. The cycle is repeated and the last one is timed (the first starts
  cold, the others from the 10 % point, as in continuous operation). A supply too weak to
  reach 90 % within ``heat_timeout`` gives no cycle (``math.inf``). The crossover voltage,
  where the tube's cycle becomes the shorter, is found by bisection between sweep points.
* **Integrator error** (`integrator_error`): the 1 ms step against a finer one on the same
  zero-order-held duty.

Angles are in rad, temperatures in degC, times in s, frequencies in Hz.
"""

from dataclasses import dataclass, field
import math

from bowden_servo_ros.core.errors import ParameterError
from bowden_servo_ros.core.model.plant import DerivedConstants, PlantParameters, SmaServoPlant
from bowden_servo_ros.core.model.truth import (
    ReturnPointHysteresis, TruthParameters, TruthPlant, design_parameters)

# The paper's figures (its Figs. 9 and 10 and their text).
PAPER_TRACKING_FREQUENCY = {'tube': 0.10, 'bare': 0.08}  # Hz, 70 % amplitude
PAPER_CROSSOVER_VOLTAGE = 9.0  # V: above it the tube's cycle is the shorter
PAPER_CYCLE_ADVANTAGE = 0.20   # 1 - t_tube / t_bare above the crossover
TRACKING_LEVEL = 0.7           # the paper's "track (70 %)"
CONFIGURATIONS = ('tube', 'bare')


def plant_of(params):
    """The plant the experiments run: `TruthPlant` for `TruthParameters`, else the lumped."""
    return TruthPlant(params) if isinstance(params, TruthParameters) else SmaServoPlant(params)


def design_of(params):
    """The lumped model of ``params`` (`design_parameters` for the truth): the drive's scale."""
    return design_parameters(params) if isinstance(params, TruthParameters) else params


def configurations(params=None):
    """Return the tube and bare-wire variants of ``params`` (default: the truth plant's)."""
    params = params or TruthParameters()
    return {'tube': params.with_values(has_tube=True),
            'bare': params.with_values(has_tube=False)}


def stroke_angles(params):
    """Quasi-static rocker angles (rad) fully martensite and fully austenite, as (rest, full)."""
    plant = plant_of(params)
    r = plant.constants.rocker_arm_radius
    return (params.angle_at_rest + plant.equilibrium_contraction(1.0) / r,
            params.angle_at_rest + plant.equilibrium_contraction(0.0) / r)


def _check_step(dt):
    if not (math.isfinite(dt) and dt > 0.0):
        raise ParameterError('dt', dt, 'must be finite and > 0 s')


# --- Sine tracking (Fig. 9) -------------------------------------------------------------------

def sine_centre_power(params):
    """Mean heating power (W) of the sine drive: holds the band's middle at equilibrium.

    For the truth plant the band and the conductance are its design model's: the middle at the
    nominal stress, the series wire-tube-ambient conductance (`design_parameters`).
    """
    params = design_of(params)
    c = DerivedConstants.of(params)
    centre = 0.5 * (params.austenite_centre_temperature + params.martensite_centre_temperature)
    if centre <= params.ambient_temperature:
        raise ParameterError('ambient_temperature', params.ambient_temperature,
                             'must be below the middle of the transformation band')
    power = c.conductance * (centre - params.ambient_temperature)
    available = params.supply_voltage ** 2 / c.resistance_austenite
    if 2.0 * power > available:
        raise ParameterError('supply_voltage', params.supply_voltage,
                             f'gives {available:.1f} W into austenite; the sine drive needs '
                             f'{2.0 * power:.1f} W')
    return power


@dataclass(frozen=True)
class SineResponse:
    """The periodic response to the power sine at one frequency."""

    frequency: float         # Hz
    angle_swing: float       # rad, max - min over one settled period
    angle_min: float         # rad
    angle_max: float         # rad
    temperature_min: float   # degC
    temperature_max: float   # degC
    peak_duty: float         # largest duty used
    trace: tuple = ()        # (t s, angle rad, power W) samples of the measured period


def sine_response(params, frequency, dt=1e-3, settle_time=40.0, record_every=0, amplitude=1.0):
    """Run the power sine at ``frequency`` (Hz) until periodic, then measure one period.

    The settling lasts ``settle_time`` seconds rounded up to whole periods (at least one),
    which is several thermal time constants. ``record_every`` > 0 keeps every n-th step of
    the measured period in ``trace``.
    """
    _check_step(dt)
    if not (math.isfinite(frequency) and frequency > 0.0):
        raise ParameterError('frequency', frequency, 'must be finite and > 0 Hz')
    centre_power = sine_centre_power(params)
    if not 0.0 < amplitude <= 1.0:
        raise ParameterError('amplitude', amplitude, 'must be in (0, 1]: a share of the '
                             'swing from ambient')
    swing_power = amplitude * centre_power
    plant = plant_of(params)
    c = plant.constants
    state = plant.state
    r_m, r_a = c.resistance_martensite, c.resistance_austenite
    per_volt2 = 1.0 / params.supply_voltage ** 2
    omega = 2.0 * math.pi * frequency
    steps_per_period = max(1, int(round(1.0 / (frequency * dt))))
    settle_periods = max(1, math.ceil(settle_time * frequency))
    cos = math.cos
    step = plant.step
    for k in range(settle_periods * steps_per_period):
        xi = state.martensite_fraction
        step((centre_power - swing_power * cos(omega * k * dt)) * (xi * r_m + (1.0 - xi) * r_a)
             * per_volt2, dt)
    a_min = t_min = math.inf
    a_max = t_max = -math.inf
    peak_duty = 0.0
    trace = []
    start = settle_periods * steps_per_period
    for k in range(start, start + steps_per_period):
        xi = state.martensite_fraction
        power = centre_power - swing_power * cos(omega * k * dt)
        duty = power * (xi * r_m + (1.0 - xi) * r_a) * per_volt2
        step(duty, dt)
        angle = plant.angle
        a_min = min(a_min, angle)
        a_max = max(a_max, angle)
        t_min = min(t_min, state.temperature)
        t_max = max(t_max, state.temperature)
        peak_duty = max(peak_duty, duty)
        if record_every and (k - start) % record_every == 0:
            trace.append(((k - start + 1) * dt, angle, power))
    return SineResponse(frequency=frequency, angle_swing=a_max - a_min, angle_min=a_min,
                        angle_max=a_max, temperature_min=t_min, temperature_max=t_max,
                        peak_duty=peak_duty, trace=tuple(trace))


@dataclass(frozen=True)
class TrackingResult:
    """Where the sine-tracking swing falls to ``level`` of its low-frequency value."""

    frequency: float                 # Hz, the tracking frequency (``nan`` if not bracketed)
    level: float                     # fraction of the reference swing, 0.7
    reference: SineResponse          # at the low reference frequency
    responses: tuple = field(default=())  # every SineResponse computed, by frequency

    def ratio(self, response):
        """Swing of ``response`` relative to the reference swing."""
        return response.angle_swing / self.reference.angle_swing


def tracking_frequency(params, level=TRACKING_LEVEL, reference_frequency=0.01,
                       bracket=(0.02, 0.4), iterations=6, sweep=(), dt=1e-3,
                       settle_time=40.0, progress=None, amplitude=1.0):
    """Frequency (Hz) at which the angle swing falls to ``level`` of its low-frequency swing.

    Bisection in log f inside ``bracket`` for ``iterations`` steps, then log-linear
    interpolation between the last bracket ends. ``sweep`` adds frequencies that are only
    plotted. ``progress()`` is called after each simulated run.
    """
    if not 0.0 < level < 1.0:
        raise ParameterError('level', level, 'must be in (0, 1)')
    low, high = bracket
    if not 0.0 < reference_frequency < low < high:
        raise ParameterError('bracket', bracket,
                             'need 0 < reference_frequency < low < high (Hz)')
    responses = {}

    def response(frequency):
        if frequency not in responses:
            responses[frequency] = sine_response(params, frequency, dt, settle_time,
                                                 amplitude=amplitude)
            if progress:
                progress()
        return responses[frequency]

    reference = response(reference_frequency)
    for f in sweep:
        response(f)
    swing = reference.angle_swing
    r_low = response(low).angle_swing / swing
    r_high = response(high).angle_swing / swing
    if r_low < level:
        raise ParameterError('bracket', bracket,
                             f'the swing is already {r_low:.2f} of the reference at {low} Hz')
    if r_high >= level:
        raise ParameterError('bracket', bracket,
                             f'the swing is still {r_high:.2f} of the reference at {high} Hz')
    for _ in range(iterations):
        middle = math.sqrt(low * high)
        r = response(middle).angle_swing / swing
        if r >= level:
            low, r_low = middle, r
        else:
            high, r_high = middle, r
    frequency = low * (high / low) ** ((r_low - level) / (r_low - r_high))
    return TrackingResult(frequency=frequency, level=level, reference=reference,
                          responses=tuple(responses[f] for f in sorted(responses)))


# --- Step cycle time vs supply voltage (Fig. 10) ----------------------------------------------

@dataclass(frozen=True)
class StepCycle:
    """Timing of one open-loop step cycle at one supply voltage."""

    voltage: float            # V
    heating_time: float       # s, full duty until the rise threshold (inf: not reached)
    cooling_time: float       # s, heater off until the fall threshold (inf: not reached)
    peak_temperature: float   # degC, at the end of the heating

    @property
    def cycle_time(self):
        """Heating plus cooling time in s; ``math.inf`` when the cycle does not complete."""
        return self.heating_time + self.cooling_time

    @property
    def completed(self):
        return math.isfinite(self.cycle_time)


def step_cycle(params, voltage, rise=0.9, fall=0.1, cycles=2, dt=1e-3, heat_timeout=60.0,
               cool_timeout=120.0, duty=1.0):
    """Time the last of ``cycles`` step cycles at supply ``voltage`` (V).

    Heat at ``duty`` (the step's amplitude; Fig. 10's is full duty) until the angle passes
    ``rise`` of the quasi-static stroke, then cool with the heater off until it is back below
    ``fall``. The heating power is ``duty V^2 / R(xi)``, so a cycle at ``duty`` and ``V`` is
    the full-duty cycle at ``V sqrt(duty)`` (`STEP_DUTY_SENSITIVITY`).
    """
    _check_step(dt)
    if not 0.0 <= fall < rise <= 1.0:
        raise ParameterError('rise', rise, 'need 0 <= fall < rise <= 1')
    if not 0.0 < duty <= 1.0:
        raise ParameterError('duty', duty, 'must be in (0, 1]')
    if cycles < 1:
        raise ParameterError('cycles', cycles, 'must be >= 1')
    params = params.with_values(supply_voltage=voltage)
    rest, full = stroke_angles(params)
    up = rest + rise * (full - rest)
    down = rest + fall * (full - rest)
    plant = plant_of(params)
    step = plant.step
    heat_steps = int(round(heat_timeout / dt))
    cool_steps = int(round(cool_timeout / dt))
    heating = cooling = math.inf
    peak = params.ambient_temperature
    for _ in range(cycles):
        for n in range(1, heat_steps + 1):
            step(duty, dt)
            if plant.angle >= up:
                break
        else:
            return StepCycle(voltage, math.inf, math.inf, plant.state.temperature)
        heating = n * dt
        peak = plant.state.temperature
        for n in range(1, cool_steps + 1):
            step(0.0, dt)
            if plant.angle <= down:
                break
        else:
            return StepCycle(voltage, heating, math.inf, peak)
        cooling = n * dt
    return StepCycle(voltage, heating, cooling, peak)


# Fig. 10's drive amplitude and the sensitivity of its result to it. The paper does not state
# the step's duty; here it is full duty. Since only duty V^2 heats, a step at duty d puts every
# cycle, the crossover included, at 1 / sqrt(d) times its full-duty voltage (a 5.57 V crossover
# would be the paper's 9 V at d = 0.38, but then the tube completes no Fig. 10 cycle at 5 V).
STEP_DUTY_SENSITIVITY = 'crossover(d) = crossover(1) / sqrt(d)'


def crossover_at_duty(full_duty_crossover, duty):
    """The crossover voltage (V) of a step at ``duty`` from the full-duty one (`step_cycle`)."""
    if not 0.0 < duty <= 1.0:
        raise ParameterError('duty', duty, 'must be in (0, 1]')
    return full_duty_crossover / math.sqrt(duty)


@dataclass(frozen=True)
class CycleComparison:
    """Step cycles of the tube and the bare wire over a voltage sweep, and their crossover."""

    tube: tuple                  # StepCycle per voltage
    bare: tuple                  # StepCycle per voltage
    crossover_voltage: float     # V; nan if the tube never becomes the faster
    advantage: float             # mean 1 - t_tube / t_bare from crossover + margin up; or nan
    advantage_margin: float      # V above the crossover where ``advantage`` starts

    @property
    def voltages(self):
        return tuple(c.voltage for c in self.tube)

    def advantages(self):
        """1 - t_tube / t_bare at each voltage (-inf where the tube completes no cycle)."""
        return tuple(1.0 - t.cycle_time / b.cycle_time for t, b in zip(self.tube, self.bare))


def cycle_time_sweep(params, voltages, crossover_iterations=6, advantage_margin=2.0,
                     progress=None, **cycle_options):
    """Step cycles of both configurations at each voltage, the crossover and the advantage.

    The crossover is bisected between the first pair of sweep voltages where the tube goes
    from slower to faster, then interpolated linearly. ``progress()`` is called per cycle run.
    """
    configs = configurations(params)

    def run(name, voltage):
        result = step_cycle(configs[name], voltage, **cycle_options)
        if progress:
            progress()
        return result

    voltages = sorted(voltages)
    tube = [run('tube', v) for v in voltages]
    bare = [run('bare', v) for v in voltages]

    def lead(t, b):  # > 0 while the bare wire is the faster
        return t.cycle_time - b.cycle_time

    crossover = math.nan
    for i in range(len(voltages) - 1):
        if lead(tube[i], bare[i]) > 0.0 >= lead(tube[i + 1], bare[i + 1]):
            low, high = voltages[i], voltages[i + 1]
            d_low = lead(tube[i], bare[i])
            d_high = lead(tube[i + 1], bare[i + 1])
            for _ in range(crossover_iterations):
                middle = 0.5 * (low + high)
                d = lead(run('tube', middle), run('bare', middle))
                if d > 0.0:
                    low, d_low = middle, d
                else:
                    high, d_high = middle, d
            crossover = high if math.isinf(d_low) else \
                low + (high - low) * d_low / (d_low - d_high)
            break
    advantage = math.nan
    if math.isfinite(crossover):
        above = [1.0 - t.cycle_time / b.cycle_time for t, b in zip(tube, bare)
                 if t.voltage >= crossover + advantage_margin]
        if above:
            advantage = sum(above) / len(above)
    return CycleComparison(tube=tuple(tube), bare=tuple(bare), crossover_voltage=crossover,
                           advantage=advantage, advantage_margin=advantage_margin)


# --- The whole characterisation ---------------------------------------------------------------

@dataclass(frozen=True)
class CharacterisationSettings:
    """How finely to run the characterisation; `FULL` and `QUICK` are the presets."""

    reference_frequency: float = 0.01   # Hz, the "low frequency" of the 70 % criterion
    bracket: tuple = (0.02, 0.4)        # Hz, bisection range of the tracking frequency
    iterations: int = 7                 # bisection steps in log f
    sweep: tuple = (0.015, 0.02, 0.03, 0.04, 0.05, 0.06, 0.07, 0.08, 0.09, 0.1, 0.12, 0.15,
                    0.2, 0.3)          # Hz, extra points for the plot
    trace_frequency: float = 0.1        # Hz, the time traces plotted beside the sweep
    # V for the sine test: with a power sine it only has to supply the peak (14 W, tube),
    # 7.5 V or more
    sine_voltage: float = 10.0
    # the power sine's swing as a share of P_c (1: from 0 to 2 P_c, the largest unclipped one);
    # Fig. 9 depends on it (README, calibration table)
    sine_amplitude: float = 1.0
    voltages: tuple = tuple(5.0 + 0.5 * i for i in range(21))  # V, 5 to 15
    crossover_iterations: int = 6
    # s of settling before a sine period is measured: near the 70 % point the bare wire's
    # swing is within 0.2 % of its periodic value after 80 s, 2 % after 40 s
    settle_time: float = 80.0
    dt: float = 1e-3                    # s, the simulator's physics step

    def run_count(self):
        """Count the simulated runs, for a progress bar (the crossover's as planned)."""
        sine = 1 + len(set(self.sweep) | set(self.bracket)) + self.iterations + 1
        return len(CONFIGURATIONS) * (sine + len(self.voltages) + self.crossover_iterations)


FULL = CharacterisationSettings()
QUICK = CharacterisationSettings(reference_frequency=0.02, bracket=(0.03, 0.25), iterations=5,
                                 sweep=(), voltages=(5.0, 7.0, 9.0, 11.0, 13.0, 15.0),
                                 crossover_iterations=4, settle_time=40.0)


@dataclass(frozen=True)
class Characterisation:
    """Results of `characterise`: both figures' analogues."""

    params: PlantParameters      # the base parameters (has_tube is overridden per config)
    settings: CharacterisationSettings
    tracking: dict               # config name -> TrackingResult
    traces: dict                 # config name -> SineResponse at trace_frequency, recorded
    cycles: CycleComparison

    @property
    def tracking_ratio(self):
        """Tube tracking frequency over the bare wire's (the paper: 1.25)."""
        return self.tracking['tube'].frequency / self.tracking['bare'].frequency


def characterise(params=None, settings=FULL, progress=None):
    """Run the sine-tracking and step-cycle experiments on the tube and the bare wire."""
    params = params or TruthParameters()
    configs = configurations(params.with_values(supply_voltage=settings.sine_voltage))
    tracking = {}
    traces = {}
    for name in CONFIGURATIONS:
        tracking[name] = tracking_frequency(
            configs[name], reference_frequency=settings.reference_frequency,
            bracket=settings.bracket, iterations=settings.iterations, sweep=settings.sweep,
            dt=settings.dt, settle_time=settings.settle_time, progress=progress,
            amplitude=settings.sine_amplitude)
        traces[name] = sine_response(configs[name], settings.trace_frequency, settings.dt,
                                     settings.settle_time, record_every=20)
        if progress:
            progress()
    cycles = cycle_time_sweep(params, settings.voltages,
                              crossover_iterations=settings.crossover_iterations,
                              progress=progress, dt=settings.dt)
    return Characterisation(params=params, settings=settings, tracking=tracking,
                            traces=traces, cycles=cycles)


# --- Integrator accuracy ----------------------------------------------------------------------

@dataclass(frozen=True)
class IntegratorError:
    """Largest differences between the coarse and the fine integration of one run."""

    angle: float        # rad
    temperature: float  # K
    fraction: float     # martensite fraction, 1


def representative_runs(params):
    """Named duty programs ``duty(t)`` with their durations (s), scaled to ``params``.

    * 'step heat': the duty ``d_hot`` that would hold an austenite wire 40 K above C_A, for
      20 s, then off: the whole band, slowly, on both the tube and the bare wire;
    * 'sine duty': a 0.1 Hz duty sine from 0 to ``d_hot``;
    * 'full pulse': full duty for as long as it takes, without losses, to bring the wire from
      ambient to C_A + 20 K through all of its latent heat, then off: the fastest heating the
      supply gives (the tube ~2.6 s, the bare wire ~0.26 s at 10 V).
    """
    design = design_of(params)
    c = DerivedConstants.of(design)
    volt2 = params.supply_voltage ** 2
    d_hot = min(1.0, c.conductance * (design.austenite_centre_temperature + 40.0
                                      - params.ambient_temperature)
                * c.resistance_austenite / volt2)
    energy = (c.heat_capacity_sensible * (design.austenite_centre_temperature + 20.0
                                          - params.ambient_temperature)
              + c.latent_heat_capacity)
    pulse = energy * c.resistance_austenite / volt2 if volt2 > 0.0 else 0.0
    return {
        'step heat': (lambda t: d_hot if t < 20.0 else 0.0, 50.0),
        'sine duty': (lambda t: 0.5 * d_hot * (1.0 - math.cos(2.0 * math.pi * 0.1 * t)),
                      60.0),
        'full pulse': (lambda t: 1.0 if t < pulse else 0.0, 30.0),
    }


def integrator_error(params, duty, duration, dt=1e-3, refinement=10):
    """Compare ``SmaServoPlant`` at ``dt`` with ``dt / refinement`` on the run ``duty(t)``.

    The duty is held over each coarse step in both runs (a controller at 1 / dt), and the
    states are compared at the coarse step times.
    """
    _check_step(dt)
    if refinement < 2:
        raise ParameterError('refinement', refinement, 'must be >= 2')
    coarse = plant_of(params)
    fine = plant_of(params)
    fine_dt = dt / refinement
    worst = [0.0, 0.0, 0.0]
    for k in range(int(round(duration / dt))):
        d = duty(k * dt)
        coarse.step(d, dt)
        for _ in range(refinement):
            fine.step(d, fine_dt)
        worst[0] = max(worst[0], abs(coarse.angle - fine.angle))
        worst[1] = max(worst[1], abs(coarse.state.temperature - fine.state.temperature))
        worst[2] = max(worst[2], abs(coarse.state.martensite_fraction
                                     - fine.state.martensite_fraction))
    return IntegratorError(*worst)


# --- Return-point memory ----------------------------------------------------------------------

def hysteresis_return_point_error(params=None, cycles=10, span=0.5, step=0.01):
    """Drift of xi over ``cycles`` small temperature cycles (the issue's check); near 0.

    The truth plant's hysteresis operator (no stress shift: ``u`` is the temperature) is heated
    from cold to C_A, where xi = 0.50 on the major heating curve (93.0 degC for the "90 degC"
    alloy), then cycled between C_A and C_A + ``span`` in ``step`` K steps. The first heating to
    C_A + span transforms (xi 0.50 to 0.43) and the cooling back hardly returns any (the cooling
    curve lies near C_M): the cycle is then a closed minor loop. The result is xi at the end of
    the last cycle minus xi at the end of the first, both back at C_A. The lumped model's eq. 3
    ratchets instead (0.50 to 0.10 over ten 93.0-93.5 degC cycles).
    """
    params = params or TruthParameters()
    c_a = params.austenite_centre_temperature
    kin = ReturnPointHysteresis(params.transformation_steepness, c_a,
                                params.martensite_centre_temperature,
                                params.ambient_temperature, heating=True)
    n = max(1, int(round(span / step)))
    u = params.ambient_temperature
    while u < c_a:
        u = min(c_a, u + 1.0)
        kin.update(u)
    after_first = None
    for _ in range(cycles):
        for i in range(1, n + 1):
            kin.update(c_a + span * i / n)
        for i in range(n - 1, -1, -1):
            kin.update(c_a + span * i / n)
        if after_first is None:
            after_first = kin.xi
    return kin.xi - after_first
