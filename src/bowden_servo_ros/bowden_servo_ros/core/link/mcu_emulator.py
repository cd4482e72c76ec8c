"""A microcontroller emulator that speaks the firmware's protocol on a real pty.

`McuEmulator` plays the ATmega328P of firmware/: it opens a pseudo-terminal (pyserial opens
the slave path like /dev/ttyACM0), streams FEEDBACK at the configured rate, answers HELLO,
SET_CONFIG, SET_ENABLE and CLEAR_FAULT, and heats a plant (default: the truth plant,
`TruthPlant`; any with `SmaServoPlant`'s interface) whose angle it reads back
through a `Potentiometer`. Its heater safety is `FirmwareSafety`, a line-by-line mirror of
firmware/src/safety.c (the tests drive both with the same sequences and compare), and its
frame handling mirrors firmware/src/main.c (a SET_DUTY must be newer than the last one taken).

Faults can be injected on a schedule (`EmulatorFaults`) or at run time: garbage bytes, dropped
or corrupted frames, a frozen MCU, a reset, unplugging and replugging the port, and an open or
shorted potentiometer. No ROS here: the ``mcu_emulator`` executable wraps this class.

With ``channels`` N of 2..6 it is the multi-channel board of protocol version 4: one plant and
one potentiometer per channel, `BoardSafety` (a `FirmwareSafety` per channel and the global
link watchdog), SET_DUTY_N (its second copy a duplicate), SET_CONFIG_N and CLEAR_FAULT_N, and
FEEDBACK_N once with its Reed-Solomon parity. One channel is version 3's single-channel board.
"""

import copy
from dataclasses import dataclass, fields
import errno
import math
import os
import queue
import random
import select
import termios
import threading
import time
import tty

from bowden_servo_ros.core.errors import LinkError, ParameterError
from bowden_servo_ros.core.model.plant import Potentiometer
from bowden_servo_ros.core.model.truth import TruthPlant
from bowden_servo_ros.core.link.protocol import (
    Ack, AckResult, ADC_FULL_SCALE, ALL_CHANNELS, ClearFault, ClearFaultN, config_problem,
    DEFAULT_CONFIG, DEVICE_AMBIENT_CONDUCTANCE_UW_PER_K, DEVICE_RESISTANCE_MOHM,
    DEVICE_TUBE_HEAT_CAPACITY_UJ_PER_K, DEVICE_WIRE_HEAT_CAPACITY_UJ_PER_K,
    DEVICE_WIRE_TUBE_CONDUCTANCE_UW_PER_K, DUTY_FULL_SCALE, DUTY_KEEP,
    FEEDBACK_COPIES, FaultFlags, Feedback, FeedbackN, FrameDecoder, Hello, HelloAck,
    HOST_TO_MCU, LATCHED_FAULTS, MAX_CHANNELS, McuConfig, POWER_CEILING_MW, PROTOCOL_VERSION,
    ResetCause, SetConfig, SetConfigN, SetDuty, SetDutyN, SetEnable, StatusFlags,
    THERMAL_FULL_SCALE, THERMAL_LOAD_N_FULL_SCALE,
)

FIRMWARE_NAME = 'bsv-emu'
FIRMWARE_VERSION = 0x0400
PWM_FREQUENCY_HZ = 8000
# As the firmware for N > 1 channels: six outputs on three 8-bit timers need TOP = 0xFF,
# 16 MHz / 8 / 256 (firmware/README.md, "Carrier").
PWM_FREQUENCY_N_HZ = 7812
# As firmware/src/board.h: 5 V AVCC, 47k / 10k divider, mV at 4095 counts (integer arithmetic).
SUPPLY_FULL_SCALE_MV = 5000 * 4095 // 4096 * 57 // 10
ADC_PERIOD_MS = 4          # a new oversampled pot reading every ~3.5 ms on the AVR
TICK_S = 1e-3              # the firmware's safety tick and the plant's step

# The thermal budget's fixed point, as firmware/src/device.h computes it.
POWER_FRACTION_BITS = 13   # power units of 10000/8192 mW: duty x power >> 13 is uJ per ms
POWER_SCALE = -(-(SUPPLY_FULL_SCALE_MV ** 2 * 65536 * 8192)
                // (4095 * 4095 * DEVICE_RESISTANCE_MOHM * 10000))   # rounded up: 638
POWER_CEILING_UNITS = POWER_CEILING_MW * 8192 // 10000
# The two nodes (device.h): rise scales rounded up, conductance scales rounded down.
WIRE_MK_SCALE = -(-65536000 // DEVICE_WIRE_HEAT_CAPACITY_UJ_PER_K)           # 1237
TUBE_MK_SCALE = -(-65536000 // DEVICE_TUBE_HEAT_CAPACITY_UJ_PER_K)           # 102
WIRE_TUBE_SCALE = 65536 * DEVICE_WIRE_TUBE_CONDUCTANCE_UW_PER_K // 1000000
AMBIENT_SCALE = 65536 * DEVICE_AMBIENT_CONDUCTANCE_UW_PER_K // 1000000       # 7929

_U32 = 0xFFFFFFFF
_LATCHED = int(LATCHED_FAULTS)
_DUTY_CAPPED = int(FaultFlags.DUTY_CAPPED)


class FirmwareSafety:
    """Python twin of firmware/src/safety.c: same state, same integer arithmetic, same order.

    Time is the MCU's millisecond counter (wraps at 2^32). Duty is in counts of
    `DUTY_FULL_SCALE`. The thermal budget is a model of two nodes, wire and tube:
    ``heat_wire_uj`` and ``heat_tube_uj`` above ambient (uJ); ``wire_rise_mk`` (mK) trips
    THERMAL_BUDGET_SPENT at ``rise_limit_mk`` = thermal_limit.
    """

    POT_DEBOUNCE = 3

    def __init__(self, after_reset=True):
        self.enabled = False
        self.faults = int(FaultFlags.RESET_BROWN_OUT) if after_reset else 0
        self.duty_cmd = 0
        self.last_cmd_ms = 0
        self.heat_wire_uj = 0
        self.heat_tube_uj = 0
        self.wire_rise_mk = 0
        self.pot_low = 0
        self.pot_high = 0
        self.duty_ceiling = DUTY_FULL_SCALE
        self.power_full = 0
        self._apply(DEFAULT_CONFIG)
        self.supply_sample(ADC_FULL_SCALE)   # the worst case until the ADC has measured

    @property
    def fault_flags(self):
        return FaultFlags(self.faults)

    def _duty_limit(self):
        return min(self.config.duty_cap_counts, self.duty_ceiling)

    def _update_capped(self):
        if self.duty_cmd > self._duty_limit():
            self.faults |= _DUTY_CAPPED
        else:
            self.faults &= ~_DUTY_CAPPED & 0xFF

    def _trip(self, fault):
        self.faults |= int(fault)
        self.duty_cmd = 0
        self._update_capped()

    def _apply(self, config):
        self.config = config
        self.rise_limit_mk = config.thermal_limit_dk * 100
        self._update_capped()

    def configure(self, values):
        """Apply a config (any object with `McuConfig`'s fields) if valid; an `AckResult`."""
        problem = config_problem(values)
        if problem is not None:
            return problem[3]
        self._apply(McuConfig(**{f.name: getattr(values, f.name) for f in fields(McuConfig)}))
        return AckResult.OK

    def set_enabled(self, enable, now_ms):
        self.duty_cmd = 0
        self._update_capped()
        if not enable:
            self.enabled = False
            return AckResult.OK
        if self.faults & _LATCHED:
            self.enabled = False
            return AckResult.FAULT_ACTIVE
        self.enabled = True
        self.last_cmd_ms = now_ms
        return AckResult.OK

    def command(self, duty_counts, now_ms):
        """Take a heater command; True if accepted (in range), which feeds the watchdog."""
        if duty_counts > DUTY_FULL_SCALE:
            return False
        self.last_cmd_ms = now_ms
        if self.enabled and not self.faults & _LATCHED:
            self.duty_cmd = duty_counts
        else:
            self.duty_cmd = 0
        self._update_capped()
        return True

    def clear(self, mask, now_ms):
        """Clear the latched faults in ``mask`` whose cause is gone; an `AckResult`."""
        keep = 0
        # A cause still present keeps its fault; the thermal one stays until the wire has
        # cooled to half the limit, so that clearing it does not chatter at the limit.
        if self.wire_rise_mk > self.rise_limit_mk // 2:
            keep |= int(FaultFlags.THERMAL_BUDGET_SPENT)
        if self.pot_low:
            keep |= int(FaultFlags.POT_OPEN)
        if self.pot_high:
            keep |= int(FaultFlags.POT_SHORTED)
        clear = int(mask) & _LATCHED & ~keep & 0xFF
        self.faults &= ~clear & 0xFF
        if clear & FaultFlags.WATCHDOG_TRIPPED:
            self.last_cmd_ms = now_ms
        if int(mask) & self.faults & _LATCHED:
            return AckResult.FAULT_PERSISTS
        return AckResult.OK

    def pot_sample(self, counts):
        if counts < self.config.pot_open_below:
            self.pot_high = 0
            self.pot_low = min(self.pot_low + 1, self.POT_DEBOUNCE)
            if self.pot_low >= self.POT_DEBOUNCE:
                self._trip(FaultFlags.POT_OPEN)
        elif counts > self.config.pot_shorted_above:
            self.pot_low = 0
            self.pot_high = min(self.pot_high + 1, self.POT_DEBOUNCE)
            if self.pot_high >= self.POT_DEBOUNCE:
                self._trip(FaultFlags.POT_SHORTED)
        else:
            self.pot_low = 0
            self.pot_high = 0

    def supply_sample(self, counts):
        """One supply reading (12-bit counts): the power at full duty, and the duty ceiling."""
        counts = min(counts, ADC_FULL_SCALE)
        self.power_full = (((counts * counts) >> 8) * POWER_SCALE) >> 8
        if self.power_full > POWER_CEILING_UNITS:
            self.duty_ceiling = POWER_CEILING_UNITS * DUTY_FULL_SCALE // self.power_full
        else:
            self.duty_ceiling = DUTY_FULL_SCALE
        self._update_capped()

    def output(self):
        """Duty to apply now, counts: 0 unless enabled and free of latched faults."""
        if not self.enabled or self.faults & _LATCHED:
            return 0
        return min(self.duty_cmd, self._duty_limit())

    def tick(self, now_ms):
        """Advance one millisecond to ``now_ms``: thermal budget, then link watchdog."""
        rise_w = ((self.heat_wire_uj >> 2) * WIRE_MK_SCALE) >> 14
        rise_t = ((self.heat_tube_uj >> 4) * TUBE_MK_SCALE) >> 12
        if rise_w >= rise_t:
            flow = min(self.heat_wire_uj, ((rise_w - rise_t) * WIRE_TUBE_SCALE) >> 16)
            self.heat_wire_uj -= flow
            self.heat_tube_uj += flow
        else:
            flow = min(self.heat_tube_uj, ((rise_t - rise_w) * WIRE_TUBE_SCALE) >> 16)
            self.heat_tube_uj -= flow
            self.heat_wire_uj += flow
        self.heat_tube_uj -= min(self.heat_tube_uj, (rise_t * AMBIENT_SCALE) >> 16)
        self.heat_wire_uj += (self.output() * self.power_full
                              + (1 << POWER_FRACTION_BITS) - 1) >> POWER_FRACTION_BITS
        self.wire_rise_mk = ((self.heat_wire_uj >> 2) * WIRE_MK_SCALE) >> 14
        if self.wire_rise_mk >= self.rise_limit_mk:
            self._trip(FaultFlags.THERMAL_BUDGET_SPENT)
        if (self.enabled and not self.faults & _LATCHED
                and ((now_ms - self.last_cmd_ms) & _U32) > self.config.watchdog_timeout_ms):
            self._trip(FaultFlags.WATCHDOG_TRIPPED)

    def thermal_load(self):
        """The wire's modelled rise in counts of `THERMAL_FULL_SCALE` of its limit (saturates)."""
        return min(THERMAL_FULL_SCALE, self.wire_rise_mk * 100 // self.config.thermal_limit_dk)

    def thermal_load_n(self):
        """FEEDBACK_N's thermal_load: the rise in 1/250 of the limit, rounded down, saturating.

        rise_mk / (limit_dk x 100) x 250 = rise_mk x 5 / (2 limit_dk).
        """
        return min(THERMAL_LOAD_N_FULL_SCALE,
                   self.wire_rise_mk * 5 // (2 * self.config.thermal_limit_dk))


_WATCHDOG = int(FaultFlags.WATCHDOG_TRIPPED)
_BROWN_OUT = int(FaultFlags.RESET_BROWN_OUT)


class BoardSafety:
    """The safety of a board with N channels (protocol version 4), as the firmware's.

    One `FirmwareSafety` per channel (its own watchdog, duty cap, thermal budget, pot checks
    and latched faults: a fault cuts that channel only) and, over them, the global link
    watchdog: no valid SET_DUTY_N at all for the shortest watchdog timeout of any channel
    trips every channel's watchdog at once. SET_ENABLE is board-wide; with N > 1 it
    is refused only while RESET_BROWN_OUT is latched (in any channel), and a channel with
    another latched fault stays cut until it is cleared.
    """

    def __init__(self, channels, after_reset=True):
        self.channels = [FirmwareSafety(after_reset) for _ in range(channels)]
        self.enabled = False
        self.last_frame_ms = 0     # the last valid SET_DUTY_N (or the enable)

    def __len__(self):
        return len(self.channels)

    def _addressed(self, channel):
        if channel == ALL_CHANNELS:
            return self.channels
        if 0 <= channel < len(self.channels):
            return [self.channels[channel]]
        return None

    def configure(self, channel, values):
        """Apply a config to one channel or all (`ALL_CHANNELS`); an `AckResult`."""
        addressed = self._addressed(channel)
        if addressed is None:
            return AckResult.INVALID_VALUE
        problem = config_problem(values)
        if problem is not None:
            return problem[3]
        for safety in addressed:
            safety.configure(values)
        return AckResult.OK

    def set_enabled(self, enable, now_ms):
        """SET_ENABLE for the whole board; an `AckResult`."""
        if enable and any(s.faults & _BROWN_OUT for s in self.channels):
            enable_result = AckResult.FAULT_ACTIVE
            enable = False
        else:
            enable_result = AckResult.OK
        for safety in self.channels:
            safety.duty_cmd = 0
            safety.enabled = bool(enable)
            safety.last_cmd_ms = now_ms
            safety._update_capped()
        self.enabled = bool(enable)
        self.last_frame_ms = now_ms
        return enable_result

    def command(self, duty_counts, now_ms):
        """One SET_DUTY_N's entries; True if taken (all in range). KEEP feeds no watchdog."""
        if len(duty_counts) != len(self.channels) or any(
                d > DUTY_FULL_SCALE and d != DUTY_KEEP for d in duty_counts):
            return False
        for safety, duty in zip(self.channels, duty_counts):
            if duty != DUTY_KEEP:
                safety.command(duty, now_ms)
        self.last_frame_ms = now_ms
        return True

    def clear(self, channel, mask, now_ms):
        """CLEAR_FAULT(_N) for one channel or all; an `AckResult`."""
        addressed = self._addressed(channel)
        if addressed is None:
            return AckResult.INVALID_VALUE
        results = [safety.clear(mask, now_ms) for safety in addressed]
        if int(mask) & _WATCHDOG:
            self.last_frame_ms = now_ms   # as a channel's watchdog restarts at its clear
        if any(r != AckResult.OK for r in results):
            return AckResult.FAULT_PERSISTS
        return AckResult.OK

    def supply_sample(self, counts):
        for safety in self.channels:
            safety.supply_sample(counts)

    def tick(self, now_ms):
        """One millisecond: every channel's tick, then the global link watchdog."""
        for safety in self.channels:
            safety.tick(now_ms)
        if not self.enabled:
            return
        timeout = min(s.config.watchdog_timeout_ms for s in self.channels)
        if ((now_ms - self.last_frame_ms) & _U32) > timeout:
            for safety in self.channels:
                if safety.enabled and not safety.faults & _LATCHED:
                    safety._trip(FaultFlags.WATCHDOG_TRIPPED)

    def outputs(self):
        return [safety.output() for safety in self.channels]


def _seq_newer(seq, reference):
    """Whether 16-bit ``seq`` comes after ``reference`` (less than half a turn on)."""
    return 0 < ((seq - reference) & 0xFFFF) < 0x8000


@dataclass(frozen=True)
class EmulatorFaults:
    """Faults to inject. Rates are probabilities per frame; times are s since the start."""

    garbage_rate: float = 0.0      # a burst of 1-16 random bytes before an outgoing frame
    drop_rate: float = 0.0         # an outgoing frame is not sent (its seq is used up)
    corrupt_rate: float = 0.0      # one byte of an outgoing frame is replaced
    rx_drop_rate: float = 0.0      # an incoming frame is ignored, as if lost on the wire
    freeze_after: float = None     # the MCU stops sending and reading (its safety runs on)
    freeze_for: float = None       # ... and resumes after this long (None: stays frozen)
    reset_after: float = None      # the MCU resets (brown-out) and reboots
    unplug_after: float = None     # the port vanishes and the MCU loses power
    replug_after: float = None     # s after the unplug: a new port, the MCU boots
    pot_fault: str = None          # 'open' or 'shorted' ...
    pot_fault_after: float = 0.0   # ... from this time on ...
    pot_fault_channel: int = 0     # ... on this channel

    def __post_init__(self):
        for name in ('garbage_rate', 'drop_rate', 'corrupt_rate', 'rx_drop_rate'):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 0.0 <= value <= 1.0):
                raise ParameterError(name, value, 'must be a probability in [0, 1]')
        for name in ('freeze_after', 'freeze_for', 'reset_after', 'unplug_after',
                     'replug_after', 'pot_fault_after'):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value >= 0.0):
                raise ParameterError(name, value, 'must be a time >= 0 s')
        if self.pot_fault not in (None, 'open', 'shorted'):
            raise ParameterError('pot_fault', self.pot_fault, "must be 'open' or 'shorted'")
        if self.replug_after is not None and self.unplug_after is None:
            raise ParameterError('replug_after', self.replug_after, 'needs unplug_after')
        if (not isinstance(self.pot_fault_channel, int)
                or not 0 <= self.pot_fault_channel < MAX_CHANNELS):
            raise ParameterError('pot_fault_channel', self.pot_fault_channel,
                                 f'must be a channel index in [0, {MAX_CHANNELS - 1}]')


@dataclass
class EmulatorStats:
    """What the emulator did, for tests and logs."""

    frames_tx: int = 0
    frames_rx: int = 0
    dropped: int = 0
    corrupted: int = 0
    garbage_bursts: int = 0
    rx_dropped: int = 0
    bytes_lost: int = 0        # the pty was full (nobody reading)
    duty_taken: int = 0        # SET_DUTY / SET_DUTY_N frames taken (a new seq, valid)
    duty_duplicates: int = 0   # SET_DUTY_N copies with the seq last taken (not rx_errors)
    boots: int = 0
    unplugs: int = 0


class McuEmulator:
    """The emulated microcontroller; run it with `start` (a thread) or `run` (blocking)."""

    def __init__(self, plant=None, potentiometer=None, faults=None, link_path=None, seed=0,
                 supply_noise_counts=1.0, on_port=None, clock=time.monotonic, channels=1,
                 plants=None, potentiometers=None):
        """Create the emulator (nothing opens until `start` or `run`).

        ``link_path``: also make this path a symlink to the pty (removed on unplug and exit).
        ``on_port``: called with the slave path at every plug (the executable prints it).
        ``channels``: heater channels, 1..6. Each has a plant and a potentiometer: ``plants``
        / ``potentiometers`` (one per channel), or copies of ``plant`` and potentiometers
        with ``potentiometer``'s parameters seeded per channel. The supply is channel 0's
        plant's.
        """
        if (not isinstance(channels, int) or isinstance(channels, bool)
                or not 1 <= channels <= MAX_CHANNELS):
            raise ParameterError('channels', channels, f'must be an integer in [1, {MAX_CHANNELS}]')
        self.channels = channels
        if plants is None:
            first = plant or TruthPlant()
            plants = [first] + [copy.deepcopy(first) for _ in range(channels - 1)]
        if potentiometers is None:
            first = potentiometer or Potentiometer(seed=seed)
            potentiometers = [first] + [Potentiometer(first.params, seed=seed + 1000 * i)
                                        for i in range(1, channels)]
        for name, items in (('plants', plants), ('potentiometers', potentiometers)):
            if len(items) != channels:
                raise ParameterError(name, len(items), f'needs one per channel ({channels})')
        self.plants = list(plants)
        self.potentiometers = list(potentiometers)
        self.plant = self.plants[0]
        self.potentiometer = self.potentiometers[0]
        self.pot_faults = [None] * channels
        self.faults = faults or EmulatorFaults()
        self.link_path = link_path
        self.supply_noise_counts = supply_noise_counts
        self.on_port = on_port
        self.clock = clock
        self.stats = EmulatorStats()
        self._random = random.Random(seed)
        self._actions = queue.SimpleQueue()
        self._stop = threading.Event()
        self._thread = None
        self._plugged = threading.Condition()
        self._master = self._slave = None
        self.port = None             # slave path while plugged, else None
        self.frozen = False
        self.powered = False
        self.sim_ms = 0              # ms since the emulator started (plant time)
        self._boot(ResetCause.POWER_ON)

    # ---- life cycle

    def start(self):
        """Open the port and run in a background thread; return the slave path."""
        self._plug()
        self._thread = threading.Thread(target=self._loop, name='mcu-emulator', daemon=True)
        self._thread.start()
        return self.port

    def run(self, stop_event=None):
        """Open the port and run in this thread until `stop` (or ``stop_event`` is set)."""
        if stop_event is not None:
            self._stop = stop_event
        self._plug()
        self._loop()

    def stop(self, timeout=2.0):
        """Stop the loop, close the port and remove the link."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout)
        self._unplug_port()

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.stop()

    def wait_plugged(self, timeout):
        """Block until the port exists; return its path (`LinkError` after ``timeout`` s)."""
        with self._plugged:
            if not self._plugged.wait_for(lambda: self.port is not None, timeout):
                raise LinkError(f'emulator port not plugged in within {timeout} s')
            return self.port

    def wait_unplugged(self, timeout):
        """Block until the port is gone (`LinkError` after ``timeout`` s)."""
        with self._plugged:
            if not self._plugged.wait_for(lambda: self.port is None, timeout):
                raise LinkError(f'emulator port still plugged in after {timeout} s')

    # ---- fault injection at run time (thread-safe: the loop executes them)

    def freeze(self, duration=None):
        """Stop sending and reading for ``duration`` s (None: until `unfreeze`)."""
        self._actions.put(lambda: self._freeze(duration))

    def unfreeze(self):
        self._actions.put(lambda: setattr(self, 'frozen', False))

    def reset(self, cause=ResetCause.BROWN_OUT):
        """Reset the MCU now (MCUSR ``cause``); it reboots at once, heater off."""
        self._actions.put(lambda: self._boot(cause))

    def unplug(self, replug_after=None):
        """Make the port vanish (MCU unpowered); replug after ``replug_after`` s if given."""
        self._actions.put(lambda: self._do_unplug(replug_after))

    def replug(self):
        """Bring the port back (a new pty; the link path points to it) and boot the MCU."""
        self._actions.put(self._do_replug)

    def set_pot_fault(self, kind, channel=0):
        """'open', 'shorted' or None: what the potentiometer input of ``channel`` reads."""
        if kind not in (None, 'open', 'shorted'):
            raise ParameterError('pot_fault', kind, "must be 'open', 'shorted' or None")
        if not isinstance(channel, int) or not 0 <= channel < self.channels:
            raise ParameterError('channel', channel,
                                 f'must be a channel index in [0, {self.channels - 1}]')
        self._actions.put(lambda: self.pot_faults.__setitem__(channel, kind))

    @property
    def pot_fault(self):
        """Channel 0's potentiometer fault (the one-channel board's)."""
        return self.pot_faults[0]

    @pot_fault.setter
    def pot_fault(self, kind):
        self.pot_faults[0] = kind

    def call(self, function, timeout=1.0):
        """Run ``function()`` in the emulator's thread and return its result (for tests)."""
        done = threading.Event()
        box = []
        self._actions.put(lambda: (box.append(function()), done.set()))
        if not done.wait(timeout):
            raise LinkError(f'emulator did not run a call within {timeout} s')
        return box[0]

    # ---- port

    def _plug(self):
        master, slave = os.openpty()
        # Raw before anyone opens it: with the default echo the pty would send our own
        # feedback back to us as if the host had written it.
        tty.setraw(slave, termios.TCSANOW)
        os.set_blocking(master, False)
        path = os.ttyname(slave)
        self._master, self._slave = master, slave
        if self.link_path:
            try:
                os.unlink(self.link_path)
            except FileNotFoundError:
                pass
            os.symlink(path, self.link_path)
        with self._plugged:
            self.port = path
            self._plugged.notify_all()
        if self.on_port is not None:
            self.on_port(path)
        return path

    def _unplug_port(self):
        if self.link_path and self.port is not None:
            try:
                os.unlink(self.link_path)
            except FileNotFoundError:
                pass
        for fd in (self._master, self._slave):
            if fd is not None:
                os.close(fd)
        self._master = self._slave = None
        with self._plugged:
            self.port = None
            self._plugged.notify_all()

    def _do_unplug(self, replug_after=None):
        if self.port is None:
            return
        self._unplug_port()
        self.powered = False     # USB-powered: the MCU is off, the gate pull-down holds
        self.stats.unplugs += 1
        self._replug_at_ms = (None if replug_after is None
                              else self.sim_ms + int(round(replug_after * 1000.0)))

    def _do_replug(self):
        self._replug_at_ms = None
        if self.port is not None:
            return
        self._boot(ResetCause.POWER_ON)
        self._plug()

    # ---- the MCU

    def _boot(self, cause):
        """Power-on or reset: the firmware's main() from the start."""
        self.powered = True
        self.frozen = False
        self.reset_cause = cause
        self.board = BoardSafety(self.channels, after_reset=True)
        self.safety = self.board.channels[0]   # the one-channel board's
        self.decoder = FrameDecoder(HOST_TO_MCU, channels=1)   # no FEC towards the MCU
        self.connected = False
        self.tx_seq = 0
        self.last_duty_seq = 0       # newest SET_DUTY taken, or the session's HELLO
        self.invalid_commands = 0    # refused SET_DUTY: out of range, or not newer
        self.stale_commands = 0      # of which not newer (replayed or reordered)
        self.mcu_ms = 0
        self.adc_pots = [self._read_pot(i) for i in range(self.channels)]
        self.adc_supply = self._supply_counts()
        self.feedback_period_us = 1_000_000 // self.safety.config.feedback_rate_hz
        self.next_feedback_us = self.feedback_period_us
        self.stats.boots += 1

    def _freeze(self, duration):
        self.frozen = True
        self._unfreeze_at_ms = (None if duration is None
                                else self.sim_ms + int(round(duration * 1000.0)))

    def _loop(self):
        self._unfreeze_at_ms = None
        self._replug_at_ms = None
        scheduled = self._schedule()
        start = self.clock()
        try:
            while not self._stop.is_set():
                while True:
                    try:
                        action = self._actions.get_nowait()
                    except queue.Empty:
                        break
                    action()
                due_ms = int((self.clock() - start) * 1000.0)
                if due_ms - self.sim_ms > 500:
                    # Suspended for a while (debugger, overloaded CI): catch up by jumping
                    # rather than stepping a second of backlog through at full speed.
                    start += (due_ms - self.sim_ms - 1) / 1000.0
                    due_ms = self.sim_ms + 1
                while self.sim_ms < due_ms:
                    self.sim_ms += 1
                    scheduled = self._run_schedule(scheduled)
                    self._tick()
                self._send_due_feedback()
                self._receive()
                wait = start + (self.sim_ms + 1) / 1000.0 - self.clock()
                if wait > 0.0:
                    if self._master is not None:
                        select.select([self._master], [], [], wait)
                    else:
                        time.sleep(wait)
        finally:
            self._unplug_port()

    def _schedule(self):
        f = self.faults
        events = []

        def at(seconds, action):
            if seconds is not None:
                events.append((int(round(seconds * 1000.0)), action))

        at(f.freeze_after, lambda: self._freeze(f.freeze_for))
        at(f.reset_after, lambda: self._boot(ResetCause.BROWN_OUT))
        at(f.unplug_after, lambda: self._do_unplug(f.replug_after))
        if f.pot_fault is not None:
            if f.pot_fault_channel >= self.channels:
                raise ParameterError('pot_fault_channel', f.pot_fault_channel,
                                     f'must be below the channel count {self.channels}')
            at(f.pot_fault_after,
               lambda: self.pot_faults.__setitem__(f.pot_fault_channel, f.pot_fault))
        return sorted(events, key=lambda e: e[0])

    def _run_schedule(self, events):
        while events and events[0][0] <= self.sim_ms:
            events.pop(0)[1]()
        if self._unfreeze_at_ms is not None and self.sim_ms >= self._unfreeze_at_ms:
            self.frozen = False
            self._unfreeze_at_ms = None
        if self._replug_at_ms is not None and self.sim_ms >= self._replug_at_ms:
            self._do_replug()
        return events

    @property
    def adc_pot(self):
        """Channel 0's latest pot reading (the one-channel board's)."""
        return self.adc_pots[0]

    def _tick(self):
        """One millisecond of the firmware's main loop and of the plants."""
        duties = None
        if self.powered:
            self.mcu_ms = (self.mcu_ms + 1) & _U32
            board = self.board
            # The ADC alternates inputs; FEEDBACK reports the latest reading of each, the one
            # the safety logic saw (main.c: adc_pot, adc_supply). Every pot in the pot phase.
            phase = self.mcu_ms % ADC_PERIOD_MS
            if phase == 0:
                for i, safety in enumerate(board.channels):
                    self.adc_pots[i] = self._read_pot(i)
                    safety.pot_sample(self.adc_pots[i])
            elif phase == ADC_PERIOD_MS // 2:
                self.adc_supply = self._supply_counts()
                board.supply_sample(self.adc_supply)
            if self.channels == 1:
                self.safety.tick(self.mcu_ms)
            else:
                board.tick(self.mcu_ms)
            duties = board.outputs()
        for i, plant in enumerate(self.plants):
            plant.step(duties[i] / DUTY_FULL_SCALE if duties else 0.0, TICK_S)

    def _send_due_feedback(self):
        """As main.c, once per pass of the loop: at most one FEEDBACK, stamped now.

        A loop that fell behind (here: a thread the OS did not run for a while) skips the
        samples it missed rather than sending a burst of old ones, as the firmware does.
        """
        if not self.powered:
            return
        mcu_us = (self.mcu_ms * 1000) & _U32
        if ((mcu_us - self.next_feedback_us) & _U32) < 0x80000000:
            self.next_feedback_us = (self.next_feedback_us + self.feedback_period_us) & _U32
            if ((mcu_us - self.next_feedback_us) & _U32) < 0x80000000:
                self.next_feedback_us = (mcu_us + self.feedback_period_us) & _U32
            if not self.frozen:
                if self.channels == 1:
                    self._send_feedback(mcu_us, self.safety.output())
                else:
                    self._send_feedback_n(mcu_us)

    def _read_pot(self, channel):
        # The one-channel board's hook keeps its signature (subclasses override it).
        return self._pot_counts() if self.channels == 1 else self._pot_counts(channel)

    def _pot_counts(self, channel=0):
        fault = self.pot_faults[channel]
        if fault == 'open':
            return self._random.randint(0, 3)
        if fault == 'shorted':
            return ADC_FULL_SCALE - self._random.randint(0, 3)
        return self.potentiometers[channel].read(self.plants[channel].angle)

    def _supply_counts(self):
        counts = (self.plant.params.supply_voltage * 1000.0 / SUPPLY_FULL_SCALE_MV
                  * ADC_FULL_SCALE)
        if self.supply_noise_counts > 0.0:
            counts += self._random.gauss(0.0, self.supply_noise_counts)
        return min(ADC_FULL_SCALE, max(0, int(round(counts))))

    def _send_feedback(self, mcu_us, duty):
        s = self.safety
        status = ((StatusFlags.CONNECTED if self.connected else 0)
                  | (StatusFlags.ENABLED if s.enabled else 0)
                  | (StatusFlags.HEATER_ON if duty else 0))
        errors = self.decoder.stats.errors + self.invalid_commands
        self._send(Feedback, mcu_time_us=mcu_us, pot_counts=self.adc_pot,
                   supply_counts=self.adc_supply, duty_counts=duty, status=int(status),
                   faults=s.faults, last_duty_seq=self.last_duty_seq,
                   thermal_load=s.thermal_load(), rx_errors=errors & 0xFF)

    def _send_feedback_n(self, mcu_us):
        board = self.board
        duties = board.outputs()
        status = ((StatusFlags.CONNECTED if self.connected else 0)
                  | (StatusFlags.ENABLED if board.enabled else 0)
                  | (StatusFlags.HEATER_ON if any(duties) else 0))
        errors = self.decoder.stats.errors + self.invalid_commands
        records = [(self.adc_pots[i], duties[i], s.faults, s.thermal_load_n())
                   for i, s in enumerate(board.channels)]
        self._send(FeedbackN, mcu_time_us=mcu_us, supply_counts=self.adc_supply,
                   status=int(status), rx_errors=errors & 0xFF,
                   last_duty_seq=self.last_duty_seq, channels=records)

    def _send(self, frame_type, **values):
        frame = frame_type(self.tx_seq, **values)
        self.tx_seq = (self.tx_seq + 1) & 0xFFFF
        self.stats.frames_tx += 1
        f, rng = self.faults, self._random
        if f.drop_rate and rng.random() < f.drop_rate:
            self.stats.dropped += 1
            return
        wire = frame.encode()
        data = bytearray(wire)
        if f.corrupt_rate and rng.random() < f.corrupt_rate:
            if frame_type is FeedbackN:
                # One byte error in C, not a 0x00 (that would cut the run): the parity can
                # put it right.
                i = rng.randrange(len(data) - 8)
                data[i] = (data[i] - 1 + rng.randrange(1, 255)) % 255 + 1   # C has no 0x00
            else:
                i = rng.randrange(len(data) - 1)     # not the delimiter
                data[i] = (data[i] + rng.randrange(1, 256)) & 0xFF
            self.stats.corrupted += 1
        if f.garbage_rate and rng.random() < f.garbage_rate:
            data[:0] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 16)))
            self.stats.garbage_bursts += 1
        if frame_type is Feedback:
            # Protocol version 2: the copies follow the first one (faults hit the first only).
            data += wire * (FEEDBACK_COPIES - 1)
        self._write(bytes(data))

    def _write(self, data):
        if self._master is None:
            return
        try:
            written = os.write(self._master, data)
        except BlockingIOError:
            written = 0
        except OSError as exc:
            if exc.errno != errno.EIO:
                raise
            written = 0
        # A full pty drops the rest, as a USB bridge with nobody reading does.
        self.stats.bytes_lost += len(data) - written

    def _receive(self):
        if self._master is None:
            return
        try:
            data = os.read(self._master, 4096)
        except BlockingIOError:
            return
        except OSError as exc:
            if exc.errno == errno.EIO:
                return
            raise
        if not self.powered or self.frozen:
            return   # a frozen loop never empties the UART
        for frame in self.decoder.feed(data):
            self.stats.frames_rx += 1
            if self.faults.rx_drop_rate and self._random.random() < self.faults.rx_drop_rate:
                self.stats.rx_dropped += 1
                continue
            self._handle(frame)

    def _handle(self, frame):
        """As handle_frame() in firmware/src/main.c."""
        s, board, now = self.safety, self.board, self.mcu_ms
        single = self.channels == 1
        if isinstance(frame, Hello):
            self.connected = frame.protocol_version == PROTOCOL_VERSION
            if single:
                s.set_enabled(False, now)
            else:
                board.set_enabled(False, now)
            self.last_duty_seq = frame.seq   # only SET_DUTY sent after this HELLO counts
            pwm_hz = PWM_FREQUENCY_HZ if self.channels == 1 else PWM_FREQUENCY_N_HZ
            self._send(HelloAck, protocol_version=PROTOCOL_VERSION,
                       firmware_version=FIRMWARE_VERSION, firmware_name=FIRMWARE_NAME,
                       reset_cause=int(self.reset_cause), pwm_frequency_hz=pwm_hz,
                       supply_full_scale_mv=SUPPLY_FULL_SCALE_MV, channels=self.channels)
            return
        if single and isinstance(frame, (SetDutyN, SetConfigN, ClearFaultN)):
            self.invalid_commands += 1   # a one-channel board knows no N-channel frames
            return
        if not self.connected:
            if not isinstance(frame, (SetDuty, SetDutyN)):
                self._ack(frame, AckResult.NOT_CONNECTED)
            return
        if isinstance(frame, (SetDuty, SetDutyN)):
            self._take_duty(frame, now)
        elif isinstance(frame, (SetConfig, SetConfigN)):
            channel = frame.channel if isinstance(frame, SetConfigN) else ALL_CHANNELS
            result = board.configure(channel, frame)
            if result == AckResult.OK:   # board-wide: the last one set wins
                self.feedback_period_us = 1_000_000 // frame.feedback_rate_hz
            self._ack(frame, result)
        elif isinstance(frame, SetEnable):
            if frame.enable > 1:
                result = AckResult.INVALID_VALUE
            elif single:
                result = s.set_enabled(bool(frame.enable), now)
            else:
                result = board.set_enabled(bool(frame.enable), now)
            self._ack(frame, result)
        elif isinstance(frame, (ClearFault, ClearFaultN)):
            channel = frame.channel if isinstance(frame, ClearFaultN) else ALL_CHANNELS
            self._ack(frame, board.clear(channel, frame.mask, now))

    def _take_duty(self, frame, now):
        """SET_DUTY on a one-channel board, SET_DUTY_N (all N entries) on an N-channel one."""
        if isinstance(frame, SetDutyN) != (self.channels > 1):
            self.invalid_commands += 1   # the other board's frame
            return
        if frame.seq == self.last_duty_seq and isinstance(frame, SetDutyN):
            self.stats.duty_duplicates += 1   # the second copy: not newer, not an error
            return
        # A replayed or reordered command neither heats nor feeds the watchdog.
        if not _seq_newer(frame.seq, self.last_duty_seq):
            self.stale_commands += 1
            self.invalid_commands += 1
            return
        if isinstance(frame, SetDuty):
            taken = self.safety.command(frame.duty_counts, now)
        else:
            taken = self.board.command(frame.duty_counts, now)
        if taken:
            self.last_duty_seq = frame.seq
            self.stats.duty_taken += 1
        else:
            self.invalid_commands += 1

    def _ack(self, frame, result):
        self._send(Ack, acked_opcode=int(frame.OPCODE), acked_seq=frame.seq, result=int(result))
