"""The hardware link core over a real pty, against the MCU emulator in this process.

`ObservedEmulator` (also used by test_hardware_interface_node.py and the benchmark) records
when the emulated MCU's heater output changes, can corrupt bytes in both directions and can
announce another protocol version.
"""

import dataclasses
import gc
import math
import random
import threading
import time

from hypothesis import given, settings, strategies as st
import pytest

from bowden_servo_ros.core.errors import CommandError, ParameterError
from bowden_servo_ros.core.link.calibration import Calibration, NotCalibratedError
from bowden_servo_ros.core.link.hardware_link import (
    ChannelConfig, ChannelCountError, HardwareLink, HardwareLinkConfig, LinkNotReadyError,
    ServoSample)
from bowden_servo_ros.core.link.link_health import LinkState
from bowden_servo_ros.core.link.mcu_emulator import McuEmulator
from bowden_servo_ros.core.model.plant import PotentiometerParameters
from bowden_servo_ros.core.link.protocol import (
    FaultFlags, Feedback, FeedbackN, Hello, HelloAck, LATCHED_FAULTS, PROTOCOL_VERSION, SetEnable,
    StatusFlags, VersionMismatchError,
)

EMULATOR_CALIBRATION = Calibration.from_potentiometer(PotentiometerParameters())
WAIT = 3.0   # s, the longest any event below may take


class ObservedEmulator(McuEmulator):
    """The emulator with a log of its heater output and optional faults of its own.

    ``heater_log``: (host time, duty counts) at each change of the applied duty (channel 0's;
    ``heater_logs[i]`` channel i's, `channel_output` its duty now).
    ``ready_log``: host times of each FEEDBACK that first showed the heater ready (ENABLED and
    no latched fault on any channel) after one that did not: "fresh feedback" for the host.
    ``byte_error_rate``: each byte either way is replaced with this probability.
    ``protocol_version``: what HELLO_ACK announces (another one: the MCU stays unconnected).
    `stamp_pot` makes the potentiometer read a ramp that names the MCU millisecond of each
    sample, so that a published servo/state tells how old it is (`pot_stamp_age_ms`).
    """

    def __init__(self, *args, byte_error_rate=0.0, protocol_version=PROTOCOL_VERSION,
                 record=False, **kwargs):
        self.heater_logs = [[] for _ in range(kwargs.get('channels', 1))]
        self.heater_log = self.heater_logs[0]
        self._outputs = [0] * len(self.heater_logs)
        self.ready_log = []
        self.sent = {}                 # seq -> Feedback as sent, with record=True
        self._ready = False
        self.byte_error_rate = byte_error_rate
        self.protocol_version = protocol_version
        self.record = record
        self.bytes_corrupted = 0
        self._stamp_from = None        # MCU ms at which the pot ramp started
        self._corrupter = random.Random(7)
        super().__init__(*args, **kwargs)

    def heater_on(self):
        return self._outputs[0] > 0

    def channel_output(self, channel):
        """Duty counts channel ``channel``'s heater applies now."""
        return self._outputs[channel]

    def first_change_after(self, t, on=None, channel=0):
        """Host time of the first heater change after ``t`` (to on/off if ``on`` is given)."""
        for when, duty in list(self.heater_logs[channel]):
            if when > t and (on is None or (duty > 0) == on):
                return when
        return None

    # Counts: above POT_OPEN, and 12 s of ramp before the hardware link's position_max.
    STAMP_BASE, STAMP_SPAN, STAMP_MS = 100, 2400, 5

    def stamp_pot(self, on=True):
        """Read the pot as a ramp of one count per 5 ms from now (``on``), or as the plant."""
        self._stamp_from = self.mcu_ms if on else None

    def _pot_counts(self, channel=0):
        if self._stamp_from is not None:
            step = (self.mcu_ms - self._stamp_from) // self.STAMP_MS
            return self.STAMP_BASE + step % self.STAMP_SPAN
        return super()._pot_counts(channel)

    def pot_stamp_age_ms(self, counts):
        """ms since the MCU sampled a stamped pot reading (`stamp_pot`), within 12 s."""
        sampled = self._stamp_from + self.STAMP_MS * (counts - self.STAMP_BASE)
        return (self.mcu_ms - sampled) % (self.STAMP_MS * self.STAMP_SPAN)

    def ready_after(self, t):
        """Host time of the first "fresh" FEEDBACK sent after ``t`` (None if none)."""
        return next((when for when in list(self.ready_log) if when > t), None)

    def _boot(self, cause):
        super()._boot(cause)
        feed = self.decoder.feed
        self.decoder.feed = lambda data: feed(self._corrupt(data))

    def _tick(self):
        super()._tick()
        outputs = self.board.outputs() if self.powered else [0] * len(self._outputs)
        if outputs != self._outputs:
            now = self.clock()
            for i, (old, new) in enumerate(zip(self._outputs, outputs)):
                if old != new:
                    self.heater_logs[i].append((now, new))
            self._outputs = outputs

    def _send(self, frame_type, **values):
        if frame_type in (Feedback, FeedbackN):
            if self.record:
                self.sent[self.tx_seq] = frame_type(self.tx_seq, **values)
            faults = values['faults'] if frame_type is Feedback else 0
            for record in values.get('channels', ()):
                faults |= record[2]
            ready = bool(values['status'] & StatusFlags.ENABLED
                         and not faults & LATCHED_FAULTS)
            if ready and not self._ready:
                self.ready_log.append(self.clock())
            self._ready = ready
        super()._send(frame_type, **values)

    def _write(self, data):
        super()._write(self._corrupt(data))

    def _handle(self, frame):
        if isinstance(frame, (Hello, SetEnable)):
            self._ready = False    # a new session or enable: the next ready frame is fresh
        if isinstance(frame, Hello) and self.protocol_version != PROTOCOL_VERSION:
            self.connected = False   # as firmware of another version: it never connects
            self._send(HelloAck, protocol_version=self.protocol_version,
                       firmware_version=0x0200, firmware_name='bsv-fw',
                       reset_cause=int(self.reset_cause), pwm_frequency_hz=8000,
                       supply_full_scale_mv=28488)
            return
        super()._handle(frame)

    def _corrupt(self, data):
        if not self.byte_error_rate:
            return data
        out = bytearray(data)
        for i in range(len(out)):
            if self._corrupter.random() < self.byte_error_rate:
                out[i] = (out[i] + self._corrupter.randrange(1, 256)) & 0xFF
                self.bytes_corrupted += 1
        return bytes(out)

    def set_faults(self, **changes):
        """Change the injected `EmulatorFaults` at run time."""
        self.call(lambda: setattr(self, 'faults', dataclasses.replace(self.faults, **changes)))


class Recorder:
    """Collects what a `HardwareLink` reports."""

    def __init__(self):
        self.samples = []
        self.events = []
        self._cond = threading.Condition()

    def sample(self, s):
        with self._cond:
            self.samples.append(s)
            self._cond.notify_all()

    def event(self, level, text):
        self.events.append((level, text))

    def wait(self, predicate, timeout=WAIT, since=None):
        """Wait for a sample (a tuple of them with joints) that satisfies ``predicate``;
        return it.

        Only samples from now on count, or from host time ``since`` if given.
        """
        deadline = time.monotonic() + timeout
        seen = len(self.samples)
        if since is not None:
            seen = next((i for i, s in enumerate(self.samples)
                         if (s[0] if isinstance(s, tuple) else s).time >= since), seen)
        with self._cond:
            while True:
                for s in self.samples[seen:]:
                    if predicate(s):
                        return s
                seen = len(self.samples)
                left = deadline - time.monotonic()
                if left <= 0:
                    pytest.fail(f'no matching sample within {timeout} s; events: {self.events}')
                self._cond.wait(left)


def wait_until(predicate, timeout=WAIT, poll=0.002):
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(poll)
    return True


class Heater:
    """Sends heater commands to a link at 200 Hz from a thread, like the controller."""

    def __init__(self, hardware, duty=0.3):
        self.hardware = hardware
        self.duty = duty
        self.running = True
        self.last_sent = None
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while self.running:
            if self.duty is not None:
                self.hardware.command(self.duty)
                self.last_sent = time.monotonic()
            time.sleep(0.005)

    def stop(self):
        self.running = False
        self._thread.join()


@pytest.fixture
def rig(tmp_path):
    """An emulator on a pty link path and a factory of open links to it."""
    made = []

    class Rig:
        port = str(tmp_path / 'ttyBSV')
        emulator = None

        def start(self, faults=None, **emulator_kwargs):
            self.emulator = ObservedEmulator(faults=faults, link_path=self.port, seed=5,
                                             **emulator_kwargs)
            self.emulator.start()
            return self.emulator

        def link(self, calibration=EMULATOR_CALIBRATION, open_now=True, **config):
            self.recorder = Recorder()
            cfg = HardwareLinkConfig(port=self.port, calibration=calibration, **config)
            hardware = HardwareLink(cfg, self.recorder.sample, self.recorder.event)
            made.append(hardware)
            if open_now:
                hardware.open()
            return hardware

    rig = Rig()
    yield rig
    for hardware in made:
        hardware.close()
    if rig.emulator is not None:
        rig.emulator.stop()


def heating(rig, hardware, duty=0.3):
    """Enable and command ``duty`` until the emulated heater is on; return the `Heater`."""
    hardware.enable()
    heater = Heater(hardware, duty)
    assert wait_until(rig.emulator.heater_on), rig.recorder.events
    return heater


# ---- calibration and configuration


@settings(derandomize=True, max_examples=200)
@given(st.floats(0.0, 4095.0), st.floats(50.0, 5000.0), st.sampled_from([1, -1]),
       st.floats(-math.pi, math.pi))
def test_calibration_round_trips(zero, gain, direction, angle):
    cal = Calibration(zero, gain, direction)
    assert cal.is_calibrated
    assert cal.angle(cal.counts(angle)) == pytest.approx(angle, abs=1e-9)


def test_calibration_from_the_stops():
    true = Calibration(zero_counts=2100.0, counts_per_radian=650.0, direction=-1)
    low, high = true.counts(-math.pi / 4), true.counts(math.pi / 4)
    cal = Calibration.from_stops(low, high)
    assert (cal.zero_counts, cal.direction) == (pytest.approx(2100.0), -1)
    assert cal.counts_per_radian == pytest.approx(650.0)
    # Stops measured elsewhere than +-45 deg
    cal = Calibration.from_stops(true.counts(-0.7), true.counts(0.8), -0.7, 0.8)
    assert cal.angle(true.counts(0.1)) == pytest.approx(0.1)
    with pytest.raises(ParameterError, match='did the rocker move'):
        Calibration.from_stops(1500, 1500.5)
    with pytest.raises(ParameterError, match='angle_high'):
        Calibration.from_stops(1000, 2000, 0.5, 0.5)


def test_the_emulator_calibration_reads_its_potentiometer():
    pot = PotentiometerParameters(noise_counts=0.0)
    from bowden_servo_ros.core.model.plant import Potentiometer
    counts = Potentiometer(pot).read(0.5)
    assert EMULATOR_CALIBRATION.angle(counts) == pytest.approx(0.5, abs=1e-3)


def test_uncalibrated_reads_nan_and_bad_values_are_refused():
    cal = Calibration()
    assert not cal.is_calibrated and math.isnan(cal.angle(2000))
    with pytest.raises(ParameterError, match='direction'):
        Calibration(direction=0)
    with pytest.raises(ParameterError, match='counts_per_radian'):
        Calibration(counts_per_radian=-1.0)


@pytest.mark.parametrize('changes, match', [
    ({'feedback_rate': 300.0}, 'feedback_rate'),
    ({'feedback_rate': 200.5}, 'whole number'),
    ({'feedback_timeout': 0.005}, 'two feedback periods'),
    ({'backoff_max': 0.01}, 'backoff_max'),
    ({'position_min': 1.0}, 'position_max'),
    ({'watchdog_timeout': 6.0}, 'watchdog ceiling'),
    ({'watchdog_timeout': 0.005}, 'watchdog_timeout'),
    ({'pot_open_below': 4080}, 'pot_open_below'),
    ({'command_timeout': 0.0}, 'command_timeout'),
    # Safety settings looser than the firmware's ceilings are refused on the host too.
    ({'command_timeout': 10.0}, 'command_timeout.*ceiling'),
    ({'feedback_timeout': 1.0}, 'feedback_timeout.*ceiling'),
    ({'feedback_age': 0.06}, 'feedback_age'),
    ({'feedback_age': 0.005}, 'feedback_age'),
    ({'thermal_limit': 116.0}, 'thermal_limit.*stricter'),
    ({'duty_max': 1.5}, 'duty_max'),
])
def test_config_is_validated(changes, match):
    with pytest.raises(ParameterError, match=match):
        HardwareLinkConfig(**changes)


# ---- the session


def test_open_streams_calibrated_samples_at_the_feedback_rate(rig):
    emu = rig.start()
    hardware = rig.link()
    assert hardware.state == LinkState.CONNECTED
    assert hardware.hello.firmware == 'bsv-emu 4.0'
    first = rig.recorder.wait(lambda s: True)
    before = hardware.health()
    time.sleep(1.0)
    health = hardware.health()
    # Every frame arrives; on a loaded machine a few wait too long in the reader's queue and
    # are dropped as stale (older than feedback_age by the MCU clock), and an emulator thread
    # that ran late skips a sample as the firmware's loop would.
    arrived = health.feedback_frames - before.feedback_frames   # stale ones included
    assert arrived == pytest.approx(200.0, rel=0.1)
    assert health.frame_rate > 150.0
    assert health.lost_frames == 0 and health.crc_errors == 0
    s = rig.recorder.samples[-1]
    true_angle = emu.call(lambda: emu.plant.angle)
    assert s.position == pytest.approx(true_angle, abs=0.01)
    assert abs(s.velocity) < 0.5 and s.supply_voltage == pytest.approx(10.0, abs=0.05)
    assert not s.heater_enabled and s.duty_applied == 0.0
    assert s.fault_flags == 0, 'the handshake cleared RESET_BROWN_OUT'
    assert first.time < s.time


def test_enable_is_refused_uncalibrated_or_without_a_session(rig):
    rig.start()
    hardware = rig.link(calibration=Calibration())
    with pytest.raises(NotCalibratedError, match='not calibrated'):
        hardware.enable()
    assert math.isnan(rig.recorder.wait(lambda s: True).position)
    closed = rig.link(open_now=False)
    with pytest.raises(LinkNotReadyError):
        closed.enable()
    with pytest.raises(CommandError):
        hardware.command(1.5)


def test_no_heat_before_fresh_feedback_and_a_command_after_it(rig):
    emu = rig.start()
    hardware = rig.link()
    hardware.command(0.4)          # before enable: must never heat
    enabled_at = time.monotonic()
    hardware.enable()
    rig.recorder.wait(lambda s: s.heater_enabled)
    time.sleep(0.05)
    assert not emu.heater_log, 'a command older than the fresh feedback heated'
    hardware.command(0.4)
    assert wait_until(emu.heater_on)
    first_on = emu.first_change_after(enabled_at, on=True)
    assert first_on > emu.ready_after(enabled_at), 'heated before the MCU reported enabled'
    s = rig.recorder.wait(lambda s: s.duty_applied > 0)
    assert s.duty_applied == 0.4 and s.heater_enabled


def test_stale_commands_turn_the_heater_off_while_keepalive_feeds_the_watchdog(rig):
    emu = rig.start()
    hardware = rig.link(command_timeout=0.1)
    heater = heating(rig, hardware)
    heater.stop()
    off = None
    assert wait_until(lambda: not emu.heater_on())
    off = emu.first_change_after(heater.last_sent, on=False)
    assert 0.1 <= off - heater.last_sent < 0.15
    s = rig.recorder.wait(lambda s: s.duty_applied == 0.0)
    assert s.fault_flags & FaultFlags.WATCHDOG_TRIPPED, 'the host reports the stale command'
    time.sleep(0.3)   # three MCU watchdog periods without commands
    assert not emu.call(lambda: emu.safety.faults) & FaultFlags.WATCHDOG_TRIPPED
    heater = heating(rig, hardware)   # commands again: heating again
    heater.stop()


def test_disable_sends_duty_zero_then_disables(rig):
    emu = rig.start()
    hardware = rig.link()
    heater = heating(rig, hardware)
    t = time.monotonic()
    assert hardware.disable()
    assert wait_until(lambda: not emu.heater_on(), 0.05)   # the emulator's next 1 ms tick
    assert emu.first_change_after(t, on=False) - t < 0.05
    assert not emu.call(lambda: emu.safety.enabled)
    assert not emu.call(lambda: emu.safety.faults), 'turned off by command, not by watchdog'
    time.sleep(0.05)
    assert not emu.heater_on(), 'commands after disable do not heat'
    heater.stop()
    assert hardware.state == LinkState.CONNECTED


def test_feedback_loss_turns_the_heater_off_from_the_host_then_recovers(rig):
    emu = rig.start()
    hardware = rig.link()
    heater = heating(rig, hardware)
    t = time.monotonic()
    emu.set_faults(drop_rate=1.0)   # the MCU's transmissions are lost; it still listens
    assert wait_until(lambda: not emu.heater_on(), 0.2)
    assert emu.first_change_after(t, on=False) - t < 0.1
    assert not emu.call(lambda: emu.safety.enabled), 'the host disabled it (no watchdog trip)'
    lost = rig.recorder.wait(lambda s: s.fault_flags & FaultFlags.LINK_LOST, since=t)
    assert not lost.heater_enabled and lost.feedback is None
    t = time.monotonic()
    emu.set_faults(drop_rate=0.0)
    assert wait_until(emu.heater_on), rig.recorder.events
    assert emu.first_change_after(t, on=True) > emu.ready_after(t)
    health = hardware.health()
    assert health.link_losses == 1 and health.reconnects == 1
    heater.stop()


def test_frozen_mcu_is_cut_by_its_watchdog_and_the_link_recovers(rig):
    emu = rig.start()
    hardware = rig.link()
    heater = heating(rig, hardware)
    t = time.monotonic()
    emu.freeze(0.5)
    assert wait_until(lambda: not emu.heater_on(), 0.3)
    assert emu.first_change_after(t, on=False) - t <= 0.13   # watchdog_timeout 0.1 s
    rig.recorder.wait(lambda s: s.fault_flags & FaultFlags.LINK_LOST, since=t)
    assert wait_until(emu.heater_on), rig.recorder.events
    assert emu.first_change_after(t, on=True) > emu.ready_after(t)
    # The trip latched while the link was down; the reconnect clears it, but says so first.
    health = hardware.health()
    assert health.watchdog_trips == 1 and health.outage_watchdog_trips == 1
    assert any('watchdog tripped during the link outage' in text
               for _, text in rig.recorder.events), rig.recorder.events
    heater.stop()


def test_a_host_stall_publishes_no_stale_sample_and_heats_only_after_fresh_feedback(rig):
    emu = rig.start()
    hardware = rig.link()
    ages = []                  # ms: MCU clock now - the MCU time of each sample published

    def publish(sample):
        if sample.feedback is not None:
            ages.append(emu.mcu_ms - sample.feedback.mcu_time_us // 1000)
        rig.recorder.sample(sample)

    hardware._on_sample = publish
    heater = heating(rig, hardware)
    # The reader thread stalls for 3 s (the lock it needs is held), as a host does under a
    # debugger or a swap storm; the MCU keeps streaming into the port's buffer meanwhile.
    with hardware._lock:
        assert wait_until(lambda: not emu.heater_on(), 0.3)   # its watchdog cuts the heater
        stalled = len(ages)
        time.sleep(3.0)
        resumed = time.monotonic()
    assert wait_until(emu.heater_on, WAIT), rig.recorder.events
    after = ages[stalled:]
    assert after and max(after) <= 40, f'stale samples published: {sorted(after)[-5:]} ms'
    health = hardware.health()
    assert health.stale_feedback > 0 and health.link_losses == 1
    assert health.outage_watchdog_trips == 1
    # Heat again only after a fresh FEEDBACK showed the heater ready, with a command after it.
    first_on = emu.first_change_after(resumed, on=True)
    ready = emu.ready_after(resumed)
    assert ready is not None and first_on > ready
    heater.stop()


def test_mcu_reset_restarts_the_session(rig):
    emu = rig.start()
    hardware = rig.link()
    heater = heating(rig, hardware)
    t = time.monotonic()
    emu.reset()
    assert wait_until(lambda: not emu.heater_on(), 0.1)
    assert wait_until(emu.heater_on), rig.recorder.events
    assert emu.first_change_after(t, on=True) > emu.ready_after(t)
    health = hardware.health()
    assert health.mcu_resets == 1 and health.reconnects == 1
    assert hardware.hello.reset_cause_flags.name == 'BROWN_OUT'
    heater.stop()


def test_unplug_and_replug_reconnects_within_a_second(rig):
    emu = rig.start()
    hardware = rig.link()
    heater = heating(rig, hardware)
    t = time.monotonic()
    emu.unplug()
    emu.wait_unplugged(WAIT)
    assert wait_until(lambda: not emu.heater_on(), 0.05)
    rig.recorder.wait(lambda s: s.fault_flags & FaultFlags.LINK_LOST, since=t)
    assert wait_until(lambda: hardware.state == LinkState.WAITING_FOR_PORT)
    time.sleep(1.2)   # the backoff reaches its maximum
    replugged = time.monotonic()
    emu.replug()
    assert wait_until(emu.heater_on, 1.5), rig.recorder.events
    assert emu.first_change_after(replugged, on=True) - replugged < 1.0
    assert emu.first_change_after(replugged, on=True) > emu.ready_after(replugged)
    health = hardware.health()
    assert health.port_failures == 1 and health.reconnects == 1
    heater.stop()


def test_another_protocol_version_fails_open(rig):
    rig.start(protocol_version=PROTOCOL_VERSION + 1)
    hardware = rig.link(open_now=False, handshake_timeout=1.0)
    with pytest.raises(VersionMismatchError, match=f'host speaks {PROTOCOL_VERSION}, '
                       f'firmware .* speaks {PROTOCOL_VERSION + 1}'):
        hardware.open()
    assert hardware.state == LinkState.CLOSED


def test_no_port_fails_open(tmp_path):
    hardware = HardwareLink(HardwareLinkConfig(port=str(tmp_path / 'none')))
    with pytest.raises(OSError, match='is down'):
        hardware.open()
    hardware.close()


def test_corrupted_bytes_never_reach_the_samples(rig):
    emu = rig.start(record=True)
    hardware = rig.link()
    heater = heating(rig, hardware, duty=0.2)
    # The noise starts once enabled: at 1 % of bytes either way, three tries of SET_ENABLE and
    # its ACK (about 20 % lost each) all fail about once in a hundred runs, and the samples are
    # what this test is about.
    emu.call(lambda: setattr(emu, 'byte_error_rate', 0.01))
    time.sleep(2.0)
    heater.stop()
    samples = [s for s in rig.recorder.samples if s.feedback is not None]
    # Frames sent over the stretch the samples cover (the emulator goes on sending after).
    first, last = samples[0].feedback.seq, samples[-1].feedback.seq
    sent = [seq for seq in list(emu.sent) if first <= seq <= last]
    assert emu.bytes_corrupted > 50
    assert all(emu.sent[s.feedback.seq] == s.feedback for s in samples)
    health = hardware.health()
    assert health.crc_errors + health.framing_errors > 0
    assert health.link_losses == 0 and health.sessions == 1, rig.recorder.events
    # Three copies of each 24-byte frame, 1 % of bytes hit: 1 - (1 - 0.99 ** 24) ** 3 = 99 %
    # arrive (one copy: 79 %); the floor is 95 %.
    assert len(samples) / len(sent) >= 0.95, (len(samples), len(sent))


def test_position_limit_and_live_config(rig):
    emu = rig.start()
    hardware = rig.link()
    heater = heating(rig, hardware)
    angle = rig.recorder.samples[-1].position
    hardware.set_config(dataclasses.replace(hardware.config, position_min=-1.5,
                                            position_max=angle - 0.05))
    assert wait_until(lambda: not emu.heater_on(), 0.1)
    hardware.set_config(dataclasses.replace(hardware.config, position_max=0.87, duty_max=0.2))
    s = rig.recorder.wait(lambda s: s.duty_applied > 0)
    assert s.duty_applied == 0.2 and s.fault_flags & FaultFlags.DUTY_CAPPED
    assert emu.call(lambda: emu.safety.config.duty_cap_counts) == 2000
    heater.stop()


def test_close_turns_the_heater_off_first(rig):
    emu = rig.start()
    hardware = rig.link()
    heater = heating(rig, hardware)
    assert hardware.close()
    assert wait_until(lambda: not emu.heater_on(), 0.05)
    assert not emu.call(lambda: emu.safety.enabled)
    assert hardware.state == LinkState.CLOSED
    heater.stop()
    health = hardware.health()
    assert health.latency_samples > 0 and 0.0 < health.latency_median < 0.01


def test_diagnostics_assessment(rig):
    from bowden_servo_ros.core.link.link_health import assess
    rig.start()
    hardware = rig.link()
    rig.recorder.wait(lambda s: True)
    health = hardware.health()
    assert assess(health, hardware.config) == ('ok', 'link connected')
    uncalibrated = dataclasses.replace(hardware.config, calibration=Calibration())
    assert assess(health, uncalibrated)[0] == 'warn'
    faulted = dataclasses.replace(health, fault_flags=int(FaultFlags.POT_OPEN))
    assert assess(faulted, hardware.config) == ('error', 'MCU faults: POT_OPEN: heater off')
    down = dataclasses.replace(health, state=LinkState.WAITING_FOR_PORT)
    assert assess(down, hardware.config)[0] == 'error'
    far = dataclasses.replace(health, position=1.2)
    assert 'check the calibration' in assess(far, hardware.config)[1]


# ---- several channels on one board (protocol version 4)


@pytest.fixture
def no_gc_pauses():
    """No full garbage collection while the test runs, then one.

    The emulated MCU shares this process: a full collection over the samples a test keeps
    stops it and the host together (128 ms measured here for 60 000 objects on a loaded
    machine), a stall no real MCU has, which the host rightly takes for a lost link.
    """
    gc.disable()
    yield
    gc.enable()
    gc.collect()

JOINTS = ('j0', 'j1', 'j2', 'j3', 'j4', 'j5')
DUTIES = {i: 0.1 + 0.05 * i for i in range(len(JOINTS))}   # 0.10 .. 0.35, one per channel


def channels_config(joints=JOINTS, **own):
    """`ChannelConfig` per joint, the emulator's calibration; ``own`` {joint: {field: value}}."""
    return tuple(ChannelConfig(joint=j, **{'calibration': EMULATOR_CALIBRATION,
                                           **own.get(j, {})}) for j in joints)


class Heaters:
    """Sends each channel's heater command at 200 Hz from a thread, like the controller."""

    def __init__(self, hardware, duties=DUTIES):
        self.hardware = hardware
        self.duties = dict(duties)
        self.running = True
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while self.running:
            if self.duties:
                self.hardware.command_channels(dict(self.duties))
            time.sleep(0.005)

    def stop(self):
        self.running = False
        self._thread.join()


def heating_channels(rig, hardware, duties=DUTIES):
    """Enable and command ``duties`` until every channel heats at the MCU; the `Heaters`."""
    hardware.enable()
    heaters = Heaters(hardware, duties)
    assert wait_until(lambda: all(rig.emulator.channel_output(i) > 0 for i in duties)), \
        rig.recorder.events
    return heaters


def test_channel_config_is_validated_per_joint():
    with pytest.raises(ParameterError, match='command_timeout.*ceiling'):
        ChannelConfig(joint='a', command_timeout=1.0)
    with pytest.raises(ParameterError, match='duty_max'):
        ChannelConfig(joint='a', duty_max=2.0)
    with pytest.raises(ParameterError, match='name of its own'):
        HardwareLinkConfig(joints=channels_config(('a', 'a')))
    with pytest.raises(ParameterError, match='at most 6'):
        HardwareLinkConfig(joints=channels_config(tuple('abcdefg')))
    cfg = HardwareLinkConfig(joints=channels_config(j1={'duty_max': 0.5,
                                                        'watchdog_timeout': 0.05}))
    assert [c.joint for c in cfg.channels] == list(JOINTS)
    assert cfg.channel_mcu[1].duty_cap_counts == 5000 and cfg.mcu.duty_cap_counts == 10000
    assert cfg.watchdog_shortest == 0.05
    assert HardwareLinkConfig().channels[0].joint == ''   # the single form: one channel


def test_six_channels_track_their_commands_with_their_own_calibration_and_limits(rig, no_gc_pauses):
    emu = rig.start(channels=6)
    shifted = dataclasses.replace(EMULATOR_CALIBRATION,
                                  zero_counts=EMULATOR_CALIBRATION.zero_counts + 100.0)
    hardware = rig.link(joints=channels_config(j1={'duty_max': 0.12},
                                               j2={'calibration': shifted}))
    assert hardware.hello.channels == 6
    heaters = heating_channels(rig, hardware)
    want = [1200 if i == 1 else round(DUTIES[i] * 10000) for i in range(6)]
    assert wait_until(lambda: [emu.channel_output(i) for i in range(6)] == want), \
        [emu.channel_output(i) for i in range(6)]
    samples = rig.recorder.wait(lambda s: [round(x.duty_applied * 10000) for x in s] == want)
    assert [s.channel for s in samples] == list(range(6))
    assert all(s.heater_enabled for s in samples)
    assert samples[1].fault_flags & FaultFlags.DUTY_CAPPED, 'j1 capped by its own duty_max'
    assert not any(s.fault_flags for i, s in enumerate(samples) if i != 1)
    assert [s.duty_commanded for s in samples] == [DUTIES[i] for i in range(6)]
    # Each channel reads its own potentiometer through its own calibration.
    assert samples[2].position == pytest.approx(shifted.angle(samples[2].pot_counts))
    first = samples[0]
    assert first.position == pytest.approx(EMULATOR_CALIBRATION.angle(first.pot_counts))
    health = hardware.health()
    assert health.mcu_channels == 6 and [c.joint for c in health.channels] == list(JOINTS)
    assert health.lost_frames == 0 and health.crc_errors == 0
    heaters.stop()


def test_a_stale_command_of_one_joint_turns_its_heater_off_only(rig, no_gc_pauses):
    emu = rig.start(channels=6)
    hardware = rig.link(joints=channels_config(j4={'command_timeout': 0.05}))
    heaters = heating_channels(rig, hardware)
    t = time.monotonic()
    heaters.duties.pop(4)          # j4's commands stop; the others' go on
    assert wait_until(lambda: emu.channel_output(4) == 0, 1.0)
    off = emu.first_change_after(t, on=False, channel=4)
    assert 0.04 <= off - t < 0.3, off - t     # not before its timeout (the time: a benchmark)
    samples = rig.recorder.wait(lambda s: s[4].duty_applied == 0.0)
    assert samples[4].fault_flags & FaultFlags.WATCHDOG_TRIPPED   # the host's stale mark
    time.sleep(0.2)
    assert all(emu.channel_output(i) > 0 for i in (0, 1, 2, 3, 5))
    assert all(emu.first_change_after(t, on=False, channel=i) is None for i in (0, 1, 2, 3, 5))
    assert hardware.health().channels[4].command_timeouts == 1
    heaters.stop()


def test_an_open_pot_on_one_channel_cuts_that_channel_and_the_others_keep_heating(rig,
                                                                                  no_gc_pauses):
    emu = rig.start(channels=6)
    hardware = rig.link(joints=channels_config())
    heaters = heating_channels(rig, hardware)
    t = time.monotonic()
    emu.set_pot_fault('open', channel=3)
    assert wait_until(lambda: emu.channel_output(3) == 0, 0.1)
    samples = rig.recorder.wait(lambda s: s[3].fault_flags & FaultFlags.POT_OPEN, since=t)
    assert not samples[3].heater_enabled and samples[3].duty_applied == 0.0
    assert all(s.heater_enabled and s.duty_applied > 0 for i, s in enumerate(samples) if i != 3)
    time.sleep(0.3)
    assert all(emu.first_change_after(t, on=False, channel=i) is None for i in (0, 1, 2, 4, 5))
    health = hardware.health()
    assert health.channels[3].fault_flags & FaultFlags.POT_OPEN
    assert not any(c.fault_flags & FaultFlags.POT_OPEN for c in health.channels if c.index != 3)
    assert health.link_losses == 0 and health.sessions == 1
    assert any("joint 'j3'" in text and 'POT_OPEN' in text for _, text in rig.recorder.events)
    # Repaired, it stays cut until the heater is enabled again (the node's activate).
    emu.set_pot_fault(None, channel=3)
    time.sleep(0.2)
    assert emu.channel_output(3) == 0
    hardware.enable()
    assert wait_until(lambda: emu.channel_output(3) > 0), rig.recorder.events
    heaters.stop()


def test_a_spent_thermal_budget_cuts_its_channel_and_heals_by_itself(rig, no_gc_pauses):
    emu = rig.start(channels=6)
    # j2's budget is 2 K of modelled rise: its heater trips in milliseconds, then cools.
    hardware = rig.link(joints=channels_config(j2={'thermal_limit': 2.0}))
    t = time.monotonic()
    hardware.enable()
    heaters = Heaters(hardware)
    samples = rig.recorder.wait(lambda s: s[2].fault_flags & FaultFlags.THERMAL_BUDGET_SPENT)
    assert not samples[2].heater_enabled
    assert emu.call(lambda: emu.board.channels[2].config.thermal_limit_dk) == 20
    assert emu.call(lambda: emu.board.channels[0].config.thermal_limit_dk) == 1000
    # Cleared by CLEAR_FAULT_N once the wire has cooled: it heats again, the others never
    # stopped and none of them was cleared or tripped.
    cut = emu.first_change_after(t, on=False, channel=2)
    assert wait_until(lambda: (emu.first_change_after(cut, on=True, channel=2) or 0) > cut, 4.0)
    assert all(emu.first_change_after(cut, on=False, channel=i) is None for i in (0, 1, 3, 4, 5))
    health = hardware.health()
    assert health.link_losses == 0 and health.sessions == 1
    assert not any(c.fault_flags & FaultFlags.THERMAL_BUDGET_SPENT for c in health.channels
                   if c.index != 2)
    heaters.stop()


def test_link_loss_turns_every_channel_off_then_all_heat_again(rig, no_gc_pauses):
    emu = rig.start(channels=6)
    hardware = rig.link(joints=channels_config())
    heaters = heating_channels(rig, hardware)
    t = time.monotonic()
    emu.set_faults(drop_rate=1.0)   # the MCU's transmissions are lost; it still listens
    assert wait_until(lambda: all(emu.channel_output(i) == 0 for i in range(6)), 0.2)
    assert max(emu.first_change_after(t, on=False, channel=i) for i in range(6)) - t < 0.1
    lost = rig.recorder.wait(lambda s: s[0].fault_flags & FaultFlags.LINK_LOST, since=t)
    assert all(s.fault_flags & FaultFlags.LINK_LOST and not s.heater_enabled for s in lost)
    emu.set_faults(drop_rate=0.0)
    assert wait_until(lambda: all(emu.channel_output(i) > 0 for i in range(6))), \
        rig.recorder.events
    # A frozen MCU: its one watchdog for the link cuts every channel at once.
    t = time.monotonic()
    emu.freeze(0.4)
    # (The bounds are the watchdog ceiling's, not the 100 ms timeout's: the machine is shared;
    # bench_hardware_interface.py measures the times. All six go off in the same pass.)
    assert wait_until(lambda: all(emu.channel_output(i) == 0 for i in range(6)), 1.0)
    offs = [emu.first_change_after(t, on=False, channel=i) - t for i in range(6)]
    assert max(offs) <= 0.3 and max(offs) - min(offs) < 0.005, offs
    assert wait_until(lambda: all(emu.channel_output(i) > 0 for i in range(6))), \
        rig.recorder.events
    heaters.stop()


def test_a_board_with_fewer_channels_than_joints_fails_open(rig):
    rig.start(channels=2)
    hardware = rig.link(joints=channels_config(('a', 'b', 'c')), open_now=False)
    with pytest.raises(ChannelCountError, match=r"drives 2 heater channel\(s\), but 3 joints"):
        hardware.open()
    assert hardware.state == LinkState.CLOSED


def test_the_single_form_drives_channel_0_of_a_larger_board(rig):
    emu = rig.start(channels=3)
    hardware = rig.link()
    heater = heating(rig, hardware)
    s = rig.recorder.wait(lambda s: s.duty_applied > 0)
    assert isinstance(s, ServoSample) and s.duty_applied == 0.3
    assert [emu.channel_output(i) for i in (1, 2)] == [0, 0]
    heater.stop()


def test_corrupted_bytes_on_six_channels_never_reach_the_samples(rig, no_gc_pauses):
    emu = rig.start(channels=6, record=True)
    hardware = rig.link(joints=channels_config())
    heaters = heating_channels(rig, hardware)
    emu.call(lambda: setattr(emu, 'byte_error_rate', 0.01))
    time.sleep(2.0)
    heaters.stop()
    frames = [s[0].feedback for s in rig.recorder.samples if s[0].feedback is not None]
    first, last = frames[0].seq, frames[-1].seq
    sent = [seq for seq in list(emu.sent) if first <= seq <= last]
    assert emu.bytes_corrupted > 50
    assert all(emu.sent[f.seq] == f for f in frames)
    health = hardware.health()
    assert health.fec_corrected > 0, 'the parity corrected some FEEDBACK_N frames'
    assert health.link_losses == 0 and health.sessions == 1, rig.recorder.events
    # One 60-byte FEEDBACK_N with 6 parity bytes; the spec's estimate is about 97 %.
    assert len(frames) / len(sent) >= 0.95, (len(frames), len(sent))
