"""Tests of the MCU emulator over a real pty with pyserial, and of its `FirmwareSafety`."""

import os
from pathlib import Path
import signal
import subprocess
import sys
import time

from bowden_servo_ros.core.errors import LinkError, ParameterError
from bowden_servo_ros.core.link.mcu_emulator import (
    EmulatorFaults, FirmwareSafety, McuEmulator, POWER_CEILING_UNITS, POWER_FRACTION_BITS,
    SUPPLY_FULL_SCALE_MV,
)
from bowden_servo_ros.core.link.mcu_link import McuLink
from bowden_servo_ros.core.link.protocol import (
    ADC_FULL_SCALE, AckResult, ClearFault, CommandRefusedError,
    DEVICE_AMBIENT_CONDUCTANCE_UW_PER_K, DEVICE_RESISTANCE_MOHM,
    DEVICE_TUBE_HEAT_CAPACITY_UJ_PER_K, DEVICE_WIRE_HEAT_CAPACITY_UJ_PER_K,
    DEVICE_WIRE_TUBE_CONDUCTANCE_UW_PER_K, DUTY_FULL_SCALE, FaultFlags, LinkDownError,
    LinkTimeoutError, McuConfig, POWER_CEILING_MW, ResetCause, SetConfig, SetDuty, StatusFlags,
    THERMAL_LIMIT_CEILING_DK,
)
from hypothesis import given, settings, strategies as st
import pytest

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
    assert hello.firmware_name == 'bsv-emu' and hello.firmware == 'bsv-emu 3.0'
    assert hello.reset_cause == ResetCause.POWER_ON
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
