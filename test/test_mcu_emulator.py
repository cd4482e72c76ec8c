"""Tests of the MCU emulator over a real pty with pyserial, and of its `FirmwareSafety`."""

import os
from pathlib import Path
import signal
import subprocess
import sys
import time

from bowden_servo_ros.core.errors import LinkError, ParameterError
from bowden_servo_ros.core.link.mcu_emulator import (
    BoardSafety, EmulatorFaults, FirmwareSafety, McuEmulator, POWER_CEILING_UNITS,
    POWER_FRACTION_BITS, SUPPLY_FULL_SCALE_MV,
)
from bowden_servo_ros.core.link.mcu_link import McuLink
from bowden_servo_ros.core.link.framing import cobs_encode, crc16
from bowden_servo_ros.core.link.protocol import (
    Ack, ADC_FULL_SCALE, AckResult, ALL_CHANNELS, BAUD_RATE, ClearFaultN, DUTY_KEEP,
    FeedbackN, FrameDecoder, Hello, HelloAck, MCU_TO_HOST, PROTOCOL_VERSION, SET_DUTY_COPIES,
    SetConfigN, SetDutyN, SetEnable, ClearFault, CommandRefusedError,
    DEVICE_AMBIENT_CONDUCTANCE_UW_PER_K, DEVICE_RESISTANCE_MOHM,
    DEVICE_TUBE_HEAT_CAPACITY_UJ_PER_K, DEVICE_WIRE_HEAT_CAPACITY_UJ_PER_K,
    DEVICE_WIRE_TUBE_CONDUCTANCE_UW_PER_K, DUTY_FULL_SCALE, FaultFlags, LinkDownError,
    LinkTimeoutError, McuConfig, POWER_CEILING_MW, ResetCause, SetConfig, SetDuty, StatusFlags,
    THERMAL_LIMIT_CEILING_DK,
)
from hypothesis import given, settings, strategies as st
import pytest
import serial

REPO = Path(__file__).resolve().parents[1]
WAIT = 2.0   # s, the longest any event below may take


def wait_feedback(link, predicate, timeout=WAIT):
    """Return the first feedback that satisfies ``predicate``; fail after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        frame = link.read_feedback(timeout=0.05)
        if frame is not None and predicate(frame):
            return frame
    pytest.fail(f'no matching feedback within {timeout} s (last {link.latest_feedback})')


def start_session(link, config=None, duty=None):
    """Handshake, configure, clear the boot fault and enable, as the node will."""
    hello = link.handshake(timeout=WAIT)
    link.configure(config or McuConfig(duty_cap_counts=8000))
    link.clear_fault()
    link.set_enabled(True)
    if duty is not None:
        link.send_duty(duty)
    return hello


@pytest.fixture
def emulator():
    emu = McuEmulator(seed=1)
    emu.start()
    yield emu
    emu.stop()


@pytest.fixture
def link(emulator):
    with McuLink.open(emulator.port) as link:
        yield link


def make(faults=None, **kwargs):
    """Start an emulator with faults and open a link to it; the caller stops both."""
    emu = McuEmulator(faults=faults, seed=2, **kwargs)
    emu.start()
    return emu, McuLink.open(emu.port)


# ---- protocol behaviour


def test_handshake(link):
    hello = link.handshake(timeout=WAIT)
    assert hello.firmware_name == 'bsv-emu' and hello.firmware == 'bsv-emu 4.0'
    assert hello.reset_cause == ResetCause.POWER_ON and hello.channels == 1
    assert hello.supply_full_scale_mv == SUPPLY_FULL_SCALE_MV == 28488
    frame = wait_feedback(link, lambda f: f.status & StatusFlags.CONNECTED)
    assert frame.fault_flags == FaultFlags.RESET_BROWN_OUT
    assert link.supply_volts() == pytest.approx(10.0, abs=0.05)


def test_feedback_rate_is_200_hz(link):
    first = link.read_feedback(timeout=WAIT)
    t0 = time.monotonic()
    frames = [first]
    while time.monotonic() - t0 < 1.0:
        frame = link.read_feedback(timeout=0.1)
        if frame is not None:
            frames.append(frame)
    span_us = frames[-1].mcu_time_us - frames[0].mcu_time_us
    intervals = sorted(b.mcu_time_us - a.mcu_time_us for a, b in zip(frames, frames[1:]))
    # The MCU schedules one every 5000 us. As the firmware's loop, an emulator thread that ran
    # late sends the one sample due, stamped when sent, and skips any it missed: no burst.
    assert intervals[len(intervals) // 2] == 5000
    assert (len(frames) - 1) / (span_us * 1e-6) == pytest.approx(200.0, rel=0.1)
    assert len(frames) / (time.monotonic() - t0) == pytest.approx(200.0, rel=0.15)
    assert link.stats.lost_frames == 0


def test_heater_command_shows_up_in_feedback(emulator, link):
    start_session(link)
    temperature = emulator.plant.state.temperature
    seq = link.send_duty(0.3)
    frame = wait_feedback(link, lambda f: f.last_duty_seq == seq)
    assert frame.duty_counts == 3000 and frame.duty == 0.3
    assert frame.status_flags == (StatusFlags.CONNECTED | StatusFlags.ENABLED
                                  | StatusFlags.HEATER_ON)
    assert link.stats.latency_samples == 1
    assert 0.0 < link.stats.latency_last < 0.05
    for _ in range(20):   # keep feeding the watchdog while the wire warms
        link.send_duty(0.3)
        link.read_feedback(timeout=0.05)
    assert emulator.call(lambda: emulator.plant.state.temperature) > temperature
    assert link.latest_feedback.thermal_load > 0


def test_duty_cap(link):
    start_session(link, McuConfig(duty_cap_counts=2000))
    seq = link.send_duty(0.5)
    frame = wait_feedback(link, lambda f: f.last_duty_seq == seq)
    assert frame.duty_counts == 2000
    assert frame.fault_flags == FaultFlags.DUTY_CAPPED


def test_watchdog_latches_until_clear_fault(link):
    start_session(link, McuConfig(watchdog_timeout_ms=50, duty_cap_counts=8000), duty=0.4)
    wait_feedback(link, lambda f: f.duty_counts == 4000)
    t0 = time.monotonic()
    frame = wait_feedback(link, lambda f: f.faults & FaultFlags.WATCHDOG_TRIPPED)
    assert time.monotonic() - t0 < 0.2
    assert frame.duty_counts == 0
    # Commands after the trip do not bring the heater back: the fault is latched.
    for _ in range(10):
        seq = link.send_duty(0.4)
        frame = link.read_feedback(timeout=0.05)
    frame = wait_feedback(link, lambda f: f.last_duty_seq == seq)
    assert frame.duty_counts == 0 and frame.faults & FaultFlags.WATCHDOG_TRIPPED
    assert link.clear_fault().ok
    seq = link.send_duty(0.4)
    frame = wait_feedback(link, lambda f: f.last_duty_seq == seq)
    assert frame.duty_counts == 4000 and not frame.faults & FaultFlags.WATCHDOG_TRIPPED


def test_commands_refused_before_handshake_and_with_faults(link):
    with pytest.raises(CommandRefusedError, match='NOT_CONNECTED'):
        link.configure(McuConfig())
    link.handshake(timeout=WAIT)
    # RESET_BROWN_OUT is latched at boot: enabling is refused until it is cleared.
    assert link.set_enabled(True, check=False).result == AckResult.FAULT_ACTIVE
    ack = link.request(SetConfig, watchdog_timeout_ms=1, check=False)
    assert ack.result == AckResult.INVALID_VALUE
    # Looser than the firmware's ceilings: refused with a result of its own.
    # A pot threshold at its rail would never trip: as loose as a long watchdog.
    for loose in ({'watchdog_timeout_ms': 5000}, {'thermal_limit_dk': 65535},
                  {'pot_open_below': 0}, {'pot_shorted_above': 4095}):
        assert link.request(SetConfig, check=False, **loose).result == AckResult.ABOVE_CEILING
    assert link.request(ClearFault, mask=0x3D).ok
    assert link.set_enabled(True).ok


def test_thermal_budget_cuts_and_clears_after_leaking(link):
    # 2 K of the wire's rise, 0.106 J in its 0.053 J/K: full duty at the emulator's 10 V
    # (24.5 W on R_A) reaches it in about 5 ms.
    config = McuConfig(thermal_limit_dk=20)
    start_session(link, config)
    t0 = time.monotonic()
    while time.monotonic() - t0 < WAIT:
        link.send_duty(1.0)
        frame = link.read_feedback(timeout=0.05)
        if frame is not None and frame.faults & FaultFlags.THERMAL_BUDGET_SPENT:
            break
    assert frame.faults & FaultFlags.THERMAL_BUDGET_SPENT and frame.duty_counts == 0
    assert frame.thermal_load > 9000   # it leaks from the moment of the trip
    assert link.clear_fault(check=False).result == AckResult.FAULT_PERSISTS
    # Once the wire has shed half of it into the tube (C_w / G_wt = 0.18 s): then it clears.
    deadline = time.monotonic() + 3 * WAIT + 1.0
    while link.clear_fault(check=False).result != AckResult.OK:
        link.send_duty(0.0)
        assert time.monotonic() < deadline


def test_a_replayed_or_reordered_set_duty_is_dropped_and_counted(emulator, link):
    start_session(link, McuConfig(watchdog_timeout_ms=50))
    seq = link.send_duty(0.3)
    frame = wait_feedback(link, lambda f: f.last_duty_seq == seq and f.duty_counts == 3000)
    errors = frame.rx_errors
    # Replays of the last frame and of an older one, with another duty, for 0.3 s: the duty
    # stays, and the watchdog, fed by none of them, trips 50 ms after the last fresh one.
    deadline = time.monotonic() + 0.3
    while time.monotonic() < deadline:
        link.stream.write(SetDuty(seq, 6000).encode() + SetDuty((seq - 3) & 0xFFFF,
                                                                7000).encode())
        frame = link.read_feedback(timeout=0.01)
        assert frame is None or frame.duty_counts in (0, 3000)
    frame = wait_feedback(link, lambda f: f.faults & FaultFlags.WATCHDOG_TRIPPED)
    assert frame.duty_counts == 0 and frame.last_duty_seq == seq
    assert emulator.call(lambda: emulator.stale_commands) >= 4
    assert (frame.rx_errors - errors) & 0xFF >= 4
    # A new session (HELLO) starts the count again: only commands after it are taken.
    start_session(link, McuConfig(), duty=0.2)
    wait_feedback(link, lambda f: f.duty_counts == 2000)


@pytest.mark.parametrize('kind, flag', [('open', FaultFlags.POT_OPEN),
                                        ('shorted', FaultFlags.POT_SHORTED)])
def test_potentiometer_fault_cuts_the_heater(emulator, link, kind, flag):
    start_session(link, duty=0.3)
    emulator.set_pot_fault(kind)
    frame = wait_feedback(link, lambda f: f.faults & flag)
    assert frame.duty_counts == 0
    assert (frame.pot_counts < 16) if kind == 'open' else (frame.pot_counts > 4079)
    assert link.clear_fault(check=False).result == AckResult.FAULT_PERSISTS
    emulator.set_pot_fault(None)
    wait_feedback(link, lambda f: 16 <= f.pot_counts <= 4079)
    assert link.clear_fault().ok


# ---- fault injection


def test_garbage_is_survived():
    emu, link = make(EmulatorFaults(garbage_rate=0.1))
    try:
        start_session(link)
        stats = link.stats.decoder
        deadline = time.monotonic() + 5 * WAIT
        while stats.resyncs < 5 or link.stats.feedback_frames < 100:
            assert time.monotonic() < deadline
            link.read_feedback(timeout=0.1)
        assert emu.stats.garbage_bursts >= 5 and stats.errors >= 5
    finally:
        link.close()
        emu.stop()


def test_dropped_frames_are_counted():
    emu, link = make(EmulatorFaults(drop_rate=0.2))
    try:
        n = 0
        while n < 100:
            n += link.read_feedback(timeout=0.5) is not None
        assert emu.stats.dropped > 0
        assert link.stats.lost_frames == pytest.approx(0.25 * n, rel=0.5)
        assert link.stats.decoder.errors == 0
    finally:
        link.close()
        emu.stop()


def test_corrupted_frames_are_rejected():
    emu, link = make(EmulatorFaults(corrupt_rate=0.2))
    try:
        frames = []
        while len(frames) < 100:
            frame = link.read_feedback(timeout=0.5)
            if frame is not None:
                frames.append(frame)
        assert emu.stats.corrupted > 0
        assert link.stats.decoder.errors >= emu.stats.corrupted * 0.5
        # Whatever got through is intact: the clock steps on by whole ms, about 5 ms per seq
        # (a sample sent late is stamped late; the firmware's loop does the same).
        for a, b in zip(frames, frames[1:]):
            steps = (b.seq - a.seq) & 0xFFFF
            assert b.mcu_time_us % 1000 == 0
            assert 5000 * (steps - 1) < b.mcu_time_us - a.mcu_time_us < 5000 * steps + 100_000
    finally:
        link.close()
        emu.stop()


def test_lost_commands_time_out():
    emu, link = make(EmulatorFaults(rx_drop_rate=1.0))
    try:
        with pytest.raises(LinkTimeoutError):
            link.handshake(timeout=0.3)
        assert emu.stats.rx_dropped > 0
    finally:
        link.close()
        emu.stop()


def test_frozen_mcu_stops_sending_and_its_watchdog_cuts(emulator, link):
    start_session(link, duty=0.3)
    wait_feedback(link, lambda f: f.duty_counts == 3000)
    emulator.freeze()
    link.poll(timeout=0.05)
    assert link.read_feedback(timeout=0.3) is None
    assert emulator.call(lambda: emulator.safety.output()) == 0   # its own watchdog tripped
    emulator.unfreeze()
    frame = wait_feedback(link, lambda f: True)
    assert frame.faults & FaultFlags.WATCHDOG_TRIPPED and frame.duty_counts == 0


def test_scheduled_freeze_resumes():
    emu, link = make(EmulatorFaults(freeze_after=0.3, freeze_for=0.3))
    try:
        wait_feedback(link, lambda f: True)
        gaps = []
        last = time.monotonic()
        while time.monotonic() - last < 1.0 and not gaps:
            if link.read_feedback(timeout=0.5) is not None:
                now = time.monotonic()
                if now - last > 0.2:
                    gaps.append(now - last)
                last = now
        assert gaps and gaps[0] == pytest.approx(0.3, abs=0.1)
    finally:
        link.close()
        emu.stop()


def test_reset_mid_run(emulator, link):
    start_session(link, duty=0.3)
    wait_feedback(link, lambda f: f.duty_counts == 3000)
    emulator.reset()
    frame = wait_feedback(link, lambda f: f.faults & FaultFlags.RESET_BROWN_OUT)
    assert frame.duty_counts == 0 and not frame.status & StatusFlags.CONNECTED
    assert link.stats.mcu_resets == 1
    assert link.handshake(timeout=WAIT).reset_cause == ResetCause.BROWN_OUT


def test_unplug_and_replug(tmp_path):
    port_link = tmp_path / 'ttyBSV0'
    emu = McuEmulator(link_path=str(port_link), seed=3)
    emu.start()
    try:
        assert os.path.realpath(port_link) == emu.port
        link = McuLink.open(str(port_link))
        start_session(link)
        emu.unplug()
        with pytest.raises(LinkDownError):
            deadline = time.monotonic() + WAIT
            while time.monotonic() < deadline:
                link.read_feedback(timeout=0.05)
        link.close()
        emu.wait_unplugged(WAIT)
        assert not port_link.exists()
        emu.replug()
        emu.wait_plugged(WAIT)
        assert port_link.exists()
        with McuLink.open(str(port_link)) as link:
            hello = link.handshake(timeout=WAIT)
            assert hello.reset_cause == ResetCause.POWER_ON
        assert emu.stats.unplugs == 1 and emu.stats.boots == 2
    finally:
        emu.stop()
    assert not port_link.exists()


def test_scheduled_unplug_replug(tmp_path):
    port_link = tmp_path / 'ttyBSV1'
    emu = McuEmulator(faults=EmulatorFaults(unplug_after=0.2, replug_after=0.2),
                      link_path=str(port_link))
    emu.start()
    try:
        emu.wait_unplugged(WAIT)
        with pytest.raises(LinkError):
            emu.wait_plugged(0.05)
        emu.wait_plugged(WAIT)
        with McuLink.open(str(port_link)) as link:
            assert link.handshake(timeout=WAIT).firmware_name == 'bsv-emu'
    finally:
        emu.stop()


def test_fault_parameters_are_validated():
    with pytest.raises(ParameterError, match='drop_rate'):
        EmulatorFaults(drop_rate=1.5)
    with pytest.raises(ParameterError, match='replug_after'):
        EmulatorFaults(replug_after=1.0)
    with pytest.raises(ParameterError, match='pot_fault'):
        EmulatorFaults(pot_fault='melted')


# ---- the executable


def run_tool(*args):
    env = dict(os.environ, PYTHONPATH=str(REPO / 'src' / 'bowden_servo_ros'))
    return subprocess.Popen([sys.executable, '-m', 'bowden_servo_ros.tools.mcu_emulator', *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM])
def test_executable_prints_port_and_exits_cleanly(tmp_path, sig):
    port_link = tmp_path / 'ttyBSV2'
    proc = run_tool('--link', str(port_link), '--supply-voltage', '5', '--seed', '4')
    try:
        port = proc.stdout.readline().strip()
        assert port.startswith('/dev/pts/')
        assert os.path.realpath(port_link) == port
        with McuLink.open(str(port_link)) as link:
            link.handshake(timeout=WAIT)
            assert link.supply_volts(wait_feedback(link, lambda f: True)) == pytest.approx(
                5.0, abs=0.05)
        proc.send_signal(sig)
        assert proc.wait(timeout=WAIT) == 0
        assert not port_link.exists()
    finally:
        proc.kill()
        proc.wait()


def test_executable_restart_is_unplug_and_replug(tmp_path):
    port_link = str(tmp_path / 'ttyBSV3')
    proc = run_tool('--link', port_link)
    try:
        proc.stdout.readline()
        link = McuLink.open(port_link)
        link.handshake(timeout=WAIT)
        proc.terminate()
        proc.wait(timeout=WAIT)
        with pytest.raises(LinkDownError):
            for _ in range(100):
                link.read_feedback(timeout=0.05)
        link.close()
    finally:
        proc.kill()
        proc.wait()
    proc = run_tool('--link', port_link, '--reset-after', '0.3')
    try:
        proc.stdout.readline()
        with McuLink.open(port_link) as link:
            link.handshake(timeout=WAIT)
            wait_feedback(link, lambda f: link.stats.mcu_resets == 1)
        proc.terminate()
        assert proc.wait(timeout=WAIT) == 0
    finally:
        proc.kill()
        proc.wait()


def test_executable_rejects_bad_options():
    proc = run_tool('--drop-rate', '2')
    assert proc.wait(timeout=WAIT) == 2
    assert 'probability' in proc.stderr.read()
    proc = run_tool('--replug-after', '1')
    assert proc.wait(timeout=WAIT) == 2


# ---- FirmwareSafety on its own


SUPPLY_COUNTS = {5.0: 719, 7.0: 1006, 10.0: 1437, 12.0: 1725}   # V -> counts, 47k/10k divider


def test_safety_boot_state_and_enable():
    s = FirmwareSafety()
    assert s.fault_flags == FaultFlags.RESET_BROWN_OUT and not s.enabled
    assert s.config.thermal_limit_dk == THERMAL_LIMIT_CEILING_DK
    assert s.config.duty_cap_counts == DUTY_FULL_SCALE
    assert s.set_enabled(True, 0) == AckResult.FAULT_ACTIVE
    assert s.clear(0xFF, 0) == AckResult.OK
    assert s.set_enabled(True, 0) == AckResult.OK
    # Until the ADC has measured the supply, it is taken at full scale (28.5 V): the power
    # ceiling then allows 20.8 % duty (ceiling / (V^2 / R_A), less the fixed point's rounding).
    allowed = (DUTY_FULL_SCALE * POWER_CEILING_MW * DEVICE_RESISTANCE_MOHM
               / SUPPLY_FULL_SCALE_MV ** 2)
    assert s.command(4000, 1) and 0 <= allowed - s.output() < 3, (s.output(), allowed)
    assert s.faults & FaultFlags.DUTY_CAPPED
    s.supply_sample(SUPPLY_COUNTS[10.0])
    assert s.output() == 4000 and not s.faults & FaultFlags.DUTY_CAPPED
    assert not s.command(DUTY_FULL_SCALE + 1, 2) and s.output() == 4000
    s.configure(McuConfig(duty_cap_counts=5000))
    assert s.command(9000, 3) and s.output() == 5000 and s.faults & FaultFlags.DUTY_CAPPED


def held_full_power(volts, seconds):
    """Full duty from cold at ``volts``: ms to the thermal trip (None) and the peak load."""
    s = FirmwareSafety(after_reset=False)
    s.supply_sample(SUPPLY_COUNTS[volts])
    s.set_enabled(True, 0)
    peak = 0
    for now in range(1, int(seconds * 1000) + 1):
        s.command(DUTY_FULL_SCALE, now)
        s.tick(now)
        peak = max(peak, s.thermal_load())
        if s.faults & FaultFlags.THERMAL_BUDGET_SPENT:
            return now, peak
    return None, peak


def two_node_rise(volts, duration, dt=1e-4):
    """The wire's rise (K) under full power, the budget's model in floats at a tenth of its
    step: (time of reaching the ceiling or None, peak rise)."""
    c_w, c_t = DEVICE_WIRE_HEAT_CAPACITY_UJ_PER_K * 1e-6, DEVICE_TUBE_HEAT_CAPACITY_UJ_PER_K * 1e-6
    g_wt = DEVICE_WIRE_TUBE_CONDUCTANCE_UW_PER_K * 1e-6
    g_ta = DEVICE_AMBIENT_CONDUCTANCE_UW_PER_K * 1e-6
    power = volts ** 2 / (DEVICE_RESISTANCE_MOHM * 1e-3)
    limit = THERMAL_LIMIT_CEILING_DK / 10.0
    wire = tube = 0.0
    for n in range(int(duration / dt)):
        flow = g_wt * (wire - tube)
        wire, tube = wire + (power - flow) * dt / c_w, tube + (flow - g_ta * tube) * dt / c_t
        if wire >= limit:
            return (n + 1) * dt, wire
    return None, wire


@pytest.mark.parametrize('volts', [7.0, 10.0, 12.0])
def test_full_power_held_trips_the_budget_as_the_wire_heats(volts):
    # The integer budget against its model in floats: the fixed point costs under 2 %.
    trip_ms, _ = held_full_power(volts, 30.0)
    expected, _ = two_node_rise(volts, 30.0)
    assert trip_ms is not None and expected is not None
    assert abs(trip_ms / 1000.0 - expected) <= 0.02 * expected + 0.002, (trip_ms, expected)


def test_full_power_at_5_v_is_shed_and_never_trips():
    # 6.1 W on R_A: the wire settles at P (1/G_wt + 1/G_ta) = 71 K of rise, under the limit.
    trip_ms, peak = held_full_power(5.0, 60.0)
    _, rise = two_node_rise(5.0, 60.0)
    assert trip_ms is None
    assert abs(peak - 100.0 * rise / (THERMAL_LIMIT_CEILING_DK / 10.0) * 100.0) < 100, peak


def test_the_power_ceiling_lowers_the_duty_above_13_v():
    s = FirmwareSafety(after_reset=False)
    s.set_enabled(True, 0)
    s.command(DUTY_FULL_SCALE, 0)
    s.supply_sample(SUPPLY_COUNTS[12.0])
    assert s.output() == DUTY_FULL_SCALE           # 5-12 V: full duty
    s.supply_sample(2500)                          # 17.4 V
    assert 5500 < s.output() < 5800 and s.faults & FaultFlags.DUTY_CAPPED
    assert s.output() * s.power_full <= POWER_CEILING_UNITS * DUTY_FULL_SCALE


def test_safety_watchdog_in_ms():
    s = FirmwareSafety(after_reset=False)
    s.supply_sample(SUPPLY_COUNTS[10.0])
    s.set_enabled(True, 1000)
    s.command(3000, 1000)
    for now in range(1001, 1101):
        s.tick(now)
    assert s.output() == 3000            # exactly the timeout: still fine
    s.tick(1101)
    assert s.output() == 0 and s.faults & FaultFlags.WATCHDOG_TRIPPED


def test_safety_clock_wraps():
    s = FirmwareSafety(after_reset=False)
    start = 0xFFFFFFFF - 10
    s.set_enabled(True, start)
    s.command(1000, start)
    for now in range(start + 1, start + 90):
        s.tick(now & 0xFFFFFFFF)
    assert s.output() == 1000


# The wire's rise from one tick at the power ceiling, mK.
TICK_RISE_MK = -(-(POWER_CEILING_UNITS * DUTY_FULL_SCALE >> POWER_FRACTION_BITS) * 1000
                 // DEVICE_WIRE_HEAT_CAPACITY_UJ_PER_K)
operations = st.lists(st.one_of(
    st.tuples(st.just('command'), st.integers(0, 11000)),
    st.tuples(st.just('tick'), st.integers(1, 300)),
    st.tuples(st.just('pot'), st.sampled_from([0, 10, 2048, 4090, 4095])),
    st.tuples(st.just('enable'), st.booleans()),
    st.tuples(st.just('clear'), st.integers(0, 255)),
    st.tuples(st.just('cap'), st.integers(0, 10000)),
    st.tuples(st.just('supply'), st.integers(0, ADC_FULL_SCALE)),
    st.tuples(st.just('limit'), st.integers(10, THERMAL_LIMIT_CEILING_DK)),
), max_size=60)


@settings(derandomize=True, max_examples=200, deadline=None)
@given(operations)
def test_safety_duty_never_exceeds_cap_and_budget_holds(ops):
    s = FirmwareSafety()
    now = 0
    for op, value in ops:
        if op == 'command':
            s.command(value, now)
        elif op == 'tick':
            for _ in range(value):
                now += 1
                before = s.wire_rise_mk
                s.tick(now)
                # The heater takes the wire at most one tick past the limit (or past where it
                # was, if the limit was lowered under it), whatever the supply.
                assert s.wire_rise_mk <= max(before, s.rise_limit_mk) + TICK_RISE_MK + 1
        elif op == 'pot':
            s.pot_sample(value)
        elif op == 'enable':
            s.set_enabled(value, now)
        elif op == 'clear':
            s.clear(value, now)
        elif op == 'supply':
            s.supply_sample(value)
        elif op == 'limit':
            s.configure(McuConfig(thermal_limit_dk=value))
        else:
            s.configure(McuConfig(duty_cap_counts=value))
        assert 0 <= s.output() <= min(s.config.duty_cap_counts, s.duty_ceiling)
        assert s.output() * s.power_full <= POWER_CEILING_UNITS * DUTY_FULL_SCALE
        if s.faults & 0x3D or not s.enabled:
            assert s.output() == 0


# ---- many channels (protocol version 4)


class Board:
    """A bare host for an N-channel board: the codec over pyserial on the emulator's pty."""

    def __init__(self, port):
        self.serial = serial.Serial(port, baudrate=BAUD_RATE, timeout=0.01)
        self.decoder = FrameDecoder(MCU_TO_HOST)
        self.seq = 0
        self.feedback = []          # every FeedbackN received
        self.acks = {}              # acked seq -> Ack
        self.hello = None

    def close(self):
        self.serial.close()

    def send(self, frame_type, copies=1, **values):
        frame = frame_type(self.seq, **values)
        self.seq = (self.seq + 1) & 0xFFFF
        self.serial.write(frame.encode() * copies)
        return frame.seq

    def duty(self, counts):
        """SET_DUTY_N in its copies; the seq."""
        return self.send(SetDutyN, copies=SET_DUTY_COPIES, duty_counts=tuple(counts))

    def poll(self):
        for frame in self.decoder.feed(self.serial.read(4096)):
            if isinstance(frame, FeedbackN):
                self.feedback.append(frame)
            elif isinstance(frame, Ack):
                self.acks[frame.acked_seq] = frame
            elif isinstance(frame, HelloAck):
                self.hello = frame

    def wait(self, predicate, timeout=WAIT, keep=None):
        """The first new FeedbackN satisfying ``predicate``; ``keep()`` runs every 10 ms."""
        deadline = time.monotonic() + timeout
        seen = len(self.feedback)
        while time.monotonic() < deadline:
            if keep is not None:
                keep()
            self.poll()
            for frame in self.feedback[seen:]:
                if predicate(frame):
                    return frame
            seen = len(self.feedback)
        pytest.fail(f'no matching FEEDBACK_N within {timeout} s '
                    f'(last {self.feedback[-1] if self.feedback else None})')

    def request(self, frame_type, **values):
        seq = self.send(frame_type, **values)
        deadline = time.monotonic() + WAIT
        while time.monotonic() < deadline:
            self.poll()
            if seq in self.acks:
                return self.acks[seq].result
        pytest.fail(f'no ACK to {frame_type.__name__}')

    def handshake(self):
        deadline = time.monotonic() + WAIT
        while self.hello is None and time.monotonic() < deadline:
            self.send(Hello)
            end = time.monotonic() + 0.1
            while self.hello is None and time.monotonic() < end:
                self.poll()
        assert self.hello is not None, 'no HELLO_ACK'
        self.decoder.channels = self.hello.channels
        return self.hello

    def start(self, **config):
        """Handshake, configure every channel, clear the boot faults and enable."""
        hello = self.handshake()
        if config:
            assert self.request(SetConfigN, channel=ALL_CHANNELS, **config) == AckResult.OK
        assert self.request(ClearFaultN, channel=ALL_CHANNELS, mask=0x3D) == AckResult.OK
        assert self.request(SetEnable, enable=1) == AckResult.OK
        return hello


@pytest.fixture
def board4():
    emu = McuEmulator(seed=3, channels=4)
    emu.start()
    board = Board(emu.port)
    yield emu, board
    board.close()
    emu.stop()


def test_a_four_channel_board_announces_its_channels_and_streams_feedback_n(board4):
    emu, board = board4
    hello = board.handshake()
    assert hello.channels == 4 and hello.protocol_version == PROTOCOL_VERSION
    first = board.wait(lambda f: f.status & StatusFlags.CONNECTED)
    assert first.channel_count == 4
    # RESET_BROWN_OUT is set in every channel after boot.
    assert all(c.faults == FaultFlags.RESET_BROWN_OUT for c in first.channels)
    t0, count = time.monotonic(), len(board.feedback)
    board.wait(lambda f: time.monotonic() - t0 > 1.0, timeout=2.0)
    rate = (len(board.feedback) - count) / (time.monotonic() - t0)
    assert rate == pytest.approx(200.0, rel=0.15)
    # Four pots of four plants alike at rest: the same angle, each pot with its own noise.
    pots = [c.pot_counts for c in board.feedback[-1].channels]
    assert max(pots) - min(pots) <= 6
    assert any(f.channels[0].pot_counts != f.channels[1].pot_counts for f in board.feedback)


def test_each_channel_takes_its_own_entry_and_keep_leaves_it(board4):
    emu, board = board4
    board.start(duty_cap_counts=8000)
    seq = board.duty((3000, 0, 9000, 1500))
    frame = board.wait(lambda f: f.last_duty_seq == seq)
    assert [c.duty_counts for c in frame.channels] == [3000, 0, 8000, 1500]
    assert [c.faults for c in frame.channels] == [0, 0, int(FaultFlags.DUTY_CAPPED), 0]
    assert frame.status_flags == (StatusFlags.CONNECTED | StatusFlags.ENABLED
                                  | StatusFlags.HEATER_ON)
    seq = board.duty((DUTY_KEEP, 2000, DUTY_KEEP, 0))
    frame = board.wait(lambda f: f.last_duty_seq == seq)
    assert [c.duty_counts for c in frame.channels] == [3000, 2000, 8000, 0]
    # The other copies of each SET_DUTY_N are duplicates, not errors.
    stats = emu.call(lambda: (emu.stats.duty_taken, emu.stats.duty_duplicates))
    assert stats == (2, 2 * (SET_DUTY_COPIES - 1)) and frame.rx_errors == 0
    # An older seq is refused and counted; so is an entry out of range (the whole frame).
    board.serial.write(SetDutyN(seq - 1, (5000,) * 4).encode())
    bad = SetDutyN(board.seq, (1000,) * 4).to_payload()
    board.seq += 1
    bad = bad[:3] + bytes([0x11, 0x27]) + bad[5:-2]          # channel 0: 10001
    board.serial.write(cobs_encode(bad + crc16(bad).to_bytes(2, 'little')) + b'\x00')
    frame = board.wait(lambda f: f.rx_errors == 2)
    assert [c.duty_counts for c in frame.channels] == [3000, 2000, 8000, 0]
    # The plants heat by their own channel's duty only.
    temperatures = emu.call(lambda: [p.state.temperature for p in emu.plants])
    assert temperatures[2] > temperatures[3]


def test_link_loss_turns_every_heater_off_at_once(board4):
    emu, board = board4
    board.start(watchdog_timeout_ms=50)
    seq = board.duty((2000, 3000, 4000, 5000))
    board.wait(lambda f: f.last_duty_seq == seq and all(c.duty_counts for c in f.channels))
    t0 = time.monotonic()
    frame = board.wait(lambda f: any(c.faults & FaultFlags.WATCHDOG_TRIPPED for c in f.channels))
    assert time.monotonic() - t0 < 0.2
    # All channels in the same frame: one global watchdog, not four that happen to agree.
    assert all(c.faults & FaultFlags.WATCHDOG_TRIPPED and c.duty_counts == 0
               for c in frame.channels)
    assert not frame.status & StatusFlags.HEATER_ON
    assert emu.call(lambda: emu.board.outputs()) == [0, 0, 0, 0]


def test_a_channel_never_fed_trips_alone(board4):
    emu, board = board4
    board.start(watchdog_timeout_ms=60)
    state = {'next': 0.0}

    def keep():   # a keepalive every 10 ms feeding channels 0, 2 and 3, never channel 1
        if time.monotonic() >= state['next']:
            board.duty((2000, DUTY_KEEP, 2000, 2000))
            state['next'] = time.monotonic() + 0.01

    frame = board.wait(lambda f: f.channels[1].faults & FaultFlags.WATCHDOG_TRIPPED, keep=keep)
    frame = board.wait(lambda f: True, keep=keep)
    assert [bool(c.faults & FaultFlags.WATCHDOG_TRIPPED) for c in frame.channels] == [
        False, True, False, False]
    assert [c.duty_counts for c in frame.channels] == [2000, 0, 2000, 2000]


def test_an_open_pot_cuts_its_channel_and_the_others_keep_heating(board4):
    emu, board = board4
    board.start(watchdog_timeout_ms=100)
    state = {'next': 0.0}

    def keep():
        if time.monotonic() >= state['next']:
            board.duty((2500,) * 4)
            state['next'] = time.monotonic() + 0.01

    board.wait(lambda f: all(c.duty_counts == 2500 for c in f.channels), keep=keep)
    emu.set_pot_fault('open', channel=2)
    frame = board.wait(lambda f: f.channels[2].faults & FaultFlags.POT_OPEN, keep=keep)
    assert frame.channels[2].duty_counts == 0 and frame.channels[2].pot_counts < 16
    frame = board.wait(lambda f: True, keep=keep)
    assert [c.duty_counts for c in frame.channels] == [2500, 2500, 0, 2500]
    assert [c.faults for c in frame.channels] == [0, 0, int(FaultFlags.POT_OPEN), 0]
    # Clearing it while the pot is still open fails; once repaired, the channel comes back.
    assert board.request(ClearFaultN, channel=2, mask=0x3D) == AckResult.FAULT_PERSISTS
    emu.set_pot_fault(None, channel=2)
    board.wait(lambda f: f.channels[2].pot_counts > 1000, keep=keep)
    assert board.request(ClearFaultN, channel=2, mask=0x3D) == AckResult.OK
    frame = board.wait(lambda f: f.channels[2].duty_counts == 2500, keep=keep)
    assert all(c.faults == 0 for c in frame.channels)


def test_per_channel_config_and_refusals(board4):
    emu, board = board4
    board.handshake()
    assert board.request(SetConfigN, channel=1, duty_cap_counts=1000) == AckResult.OK
    assert board.request(SetConfigN, channel=4) == AckResult.INVALID_VALUE
    assert board.request(SetConfigN, channel=0, watchdog_timeout_ms=5000) == \
        AckResult.ABOVE_CEILING
    assert board.request(ClearFaultN, channel=7, mask=0x3D) == AckResult.INVALID_VALUE
    caps = emu.call(lambda: [s.config.duty_cap_counts for s in emu.board.channels])
    assert caps == [DUTY_FULL_SCALE, 1000, DUTY_FULL_SCALE, DUTY_FULL_SCALE]
    # SET_ENABLE is board-wide and refused while any channel still shows the reset.
    assert board.request(ClearFaultN, channel=0, mask=0x3D) == AckResult.OK
    assert board.request(SetEnable, enable=1) == AckResult.FAULT_ACTIVE
    assert board.request(ClearFault, mask=0x3D) == AckResult.OK     # every channel
    assert board.request(SetEnable, enable=1) == AckResult.OK
    seq = board.duty((5000,) * 4)
    frame = board.wait(lambda f: f.last_duty_seq == seq)
    assert [c.duty_counts for c in frame.channels] == [5000, 1000, 5000, 5000]
    # SET_CONFIG applies to every channel; the board's one-channel frames are refused.
    assert board.request(SetConfig, duty_cap_counts=4000) == AckResult.OK
    board.serial.write(SetDuty(board.seq, 100).encode())
    board.seq += 1
    seq = board.duty((5000,) * 4)
    frame = board.wait(lambda f: f.last_duty_seq == seq)
    assert [c.duty_counts for c in frame.channels] == [4000] * 4 and frame.rx_errors == 1


def test_feedback_n_corrupted_on_the_way_is_corrected():
    emu = McuEmulator(seed=4, channels=6, faults=EmulatorFaults(corrupt_rate=0.5))
    emu.start()
    board = Board(emu.port)
    try:
        board.wait(lambda f: len(board.feedback) >= 100, timeout=3.0)
        corrupted = emu.call(lambda: emu.stats.corrupted)
        assert corrupted > 20
        # One byte error per corrupted frame: all of them put right by the parity.
        assert board.decoder.stats.fec_corrected >= corrupted - 2
        assert board.decoder.stats.errors <= 1
    finally:
        board.close()
        emu.stop()


def test_board_safety_global_watchdog_in_ms():
    board = BoardSafety(3, after_reset=False)
    for i in range(3):
        assert board.configure(i, McuConfig(watchdog_timeout_ms=20 + 10 * i)) == AckResult.OK
    assert board.set_enabled(True, 0) == AckResult.OK
    assert board.command((1000, DUTY_KEEP, 1000), 5)
    for now in range(6, 26):
        board.tick(now)
    # 20 ms after the last SET_DUTY_N (the shortest timeout of the live channels): all trip.
    assert [bool(s.faults & FaultFlags.WATCHDOG_TRIPPED) for s in board.channels] == [False] * 3
    board.tick(26)
    assert [bool(s.faults & FaultFlags.WATCHDOG_TRIPPED) for s in board.channels] == [True] * 3
    assert board.outputs() == [0, 0, 0]
    # A frame with one entry out of range is refused whole.
    assert board.clear(ALL_CHANNELS, 0x3D, 30) == AckResult.OK
    assert not board.command((1000, 10001, 1000), 31)
    assert not board.command((1000, 1000), 31)       # the wrong channel count
    assert board.outputs() == [0, 0, 0]


def test_executable_emulates_six_channels(tmp_path):
    port_link = str(tmp_path / 'ttyBSV6')
    proc = run_tool('--link', port_link, '--channels', '6', '--pot-fault', 'shorted',
                    '--pot-fault-channel', '5')
    try:
        assert proc.stdout.readline().strip().startswith('/dev/pts/')
        board = Board(port_link)
        try:
            assert board.handshake().channels == 6
            frame = board.wait(lambda f: f.channels[5].faults & FaultFlags.POT_SHORTED)
            assert frame.channel_count == 6
            assert not any(c.faults & FaultFlags.POT_SHORTED for c in frame.channels[:5])
        finally:
            board.close()
        proc.terminate()
        assert proc.wait(timeout=WAIT) == 0
    finally:
        proc.kill()
        proc.wait()
    for bad in (('--channels', '7'), ('--channels', '2', '--pot-fault-channel', '2')):
        proc = run_tool(*bad)
        assert proc.wait(timeout=WAIT) == 2, bad


def test_board_safety_clearing_the_watchdog_restarts_the_link_watchdog():
    board = BoardSafety(2, after_reset=False)
    assert board.set_enabled(True, 0) == AckResult.OK
    for now in range(1, 102):
        board.tick(now)
    assert all(s.faults & FaultFlags.WATCHDOG_TRIPPED for s in board.channels)
    assert board.clear(ALL_CHANNELS, int(FaultFlags.WATCHDOG_TRIPPED), 500) == AckResult.OK
    board.supply_sample(1437)   # 10 V: below the power ceiling
    board.tick(501)   # a clear is a fresh start, as in main.c: no trip before a timeout
    assert not any(s.faults for s in board.channels)
    assert board.command((3000, 4000), 502) and board.outputs() == [3000, 4000]


def test_a_one_channel_board_refuses_the_n_channel_frames(link, emulator):
    link.handshake(timeout=WAIT)
    before = wait_feedback(link, lambda f: True).rx_errors
    link.stream.write(SetDutyN(100, (1000, 1000)).encode() + SetConfigN(101, 0).encode()
                      + ClearFaultN(102, 0, 0x3D).encode())
    frame = wait_feedback(link, lambda f: f.rx_errors == before + 3)
    assert frame.duty_counts == 0
