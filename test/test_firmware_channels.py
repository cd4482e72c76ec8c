"""The multi-channel firmware (CHANNELS=3 and 6) under simavr, through its real frames.

Protocol version 4 (firmware/PROTOCOL.md): SET_DUTY_N (sent in SET_DUTY_COPIES copies under
one seq), FEEDBACK_N with Reed-Solomon parity, SET_CONFIG_N, CLEAR_FAULT_N. The host side is
the codec of core/link/protocol.py on a pty, as the hardware interface will use it. The
channel -> pin map is firmware/README.md's; the harness reads each pin's compare unit by the
datasheet.

Skipped with the reason when avr-gcc or libsimavr-dev is missing (a failure with
BOWDEN_REQUIRE_FIRMWARE_TESTS=1, as in CI).
"""

import os
from pathlib import Path
import random
import re
import shutil
import subprocess
import time

from bowden_servo_ros.core.link.protocol import (
    Ack, AckResult, BAUD_RATE, ClearFault, ClearFaultN, DUTY_KEEP, FaultFlags, FeedbackN,
    FrameDecoder, Hello, HelloAck, LATCHED_FAULTS, MCU_TO_HOST, ResetCause, SetConfig,
    SET_DUTY_COPIES, SetConfigN, SetDuty, SetDutyN, SetEnable, StatusFlags,
)
from bowden_servo_ros.core.link.framing import cobs_encode, crc16
import pytest
import serial

REPO = Path(__file__).resolve().parents[1]
FIRMWARE = REPO / 'firmware'
REQUIRE = os.environ.get('BOWDEN_REQUIRE_FIRMWARE_TESTS') == '1'
FLASH_LIMIT = 16384   # bytes (firmware/Makefile): half the ATmega328P's 32768
RAM_LIMIT = 1024      # bytes of .data + .bss: half its 2048
WAIT = 2.0            # s
# firmware/README.md, "Six channels": the PWM pin and the pot's ADC input of each channel.
PWM_PINS = ('PB1', 'PB2', 'PD6', 'PD5', 'PD3', 'PB3')
POT_INPUTS = (0, 2, 3, 4, 5, 6)
SUPPLY_INPUT = 1
POT_MV = 2500
KEEPALIVE = 0.02      # s between SET_DUTY_N while a test streams duties


def need(condition, reason):
    if not condition:
        if REQUIRE:
            pytest.fail(f'{reason} (BOWDEN_REQUIRE_FIRMWARE_TESTS=1)')
        pytest.skip(reason)


def make(build, channels, *targets):
    return subprocess.run(['make', '-C', str(FIRMWARE), f'BUILD={build}',
                           f'CHANNELS={channels}', *targets],
                          capture_output=True, text=True, check=True)


def sizes(output):
    flash = int(re.search(r'^flash: (\d+) bytes', output, re.MULTILINE).group(1))
    ram = int(re.search(r'^ram: (\d+) bytes', output, re.MULTILINE).group(1))
    return flash, ram


@pytest.fixture(scope='module')
def tools():
    need(shutil.which('avr-gcc') and shutil.which('avr-size'),
         'avr-gcc not installed (apt-get install gcc-avr avr-libc)')
    need(Path('/usr/include/simavr/sim_avr.h').exists(),
         'libsimavr-dev not installed (apt-get install simavr libsimavr-dev)')


@pytest.fixture(scope='module')
def builds(tools, tmp_path_factory):
    """builds(n): a directory with the CHANNELS=n release and sim builds (each made once)."""
    made = {}

    def get(channels):
        if channels not in made:
            build = tmp_path_factory.mktemp(f'channels{channels}')
            made[channels] = (build, make(build, channels, 'all', 'sim').stdout)
        return made[channels]
    return get


class Sim:
    """bsv_sim running the test build of a multi-channel firmware."""

    def __init__(self, build):
        elf = build / 'bowden_servo_sim.elf'
        symbols = subprocess.run(['avr-nm', '-S', str(elf)], capture_output=True, text=True,
                                 check=True).stdout
        start, size = (int(v, 16) for v in re.search(
            r'^(\w+) (\w+) T bsp_test_idle$', symbols, re.MULTILINE).groups())
        self.proc = subprocess.Popen(
            [str(build / 'bsv_sim'), str(elf), '--pot-mv', str(POT_MV),
             '--idle-pc', f'{start}:{start + size}'],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        self.port = self.proc.stdout.readline().strip()
        assert self.port.startswith('/dev/'), self.port

    def command(self, line):
        self.proc.stdin.write(line + '\n')
        self.proc.stdin.flush()

    def pwm(self, pin):
        self.command(f'pwm {pin}')
        reply = self.proc.stdout.readline()
        assert reply.startswith(f'pwm pin={pin} '), reply
        return {k: float(v) for k, v in re.findall(r'(\w+)=(-?[\d.]+)', reply)}

    def load(self):
        """The CPU share the firmware used since the last call (bsv_sim's "load")."""
        self.command('load')
        reply = self.proc.stdout.readline()
        return {k: float(v) for k, v in re.findall(r'(\w+)=([\d.]+)', reply)}

    def close(self):
        if self.proc.poll() is None:
            self.command('quit')
            try:
                self.proc.wait(timeout=WAIT)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


class Board:
    """The host's end: version 4 frames on the pty (SET_DUTY_N in its copies under one seq)."""

    def __init__(self, port, channels):
        self.channels = channels
        self.port = serial.Serial(port, BAUD_RATE, timeout=0.005)
        self.decoder = FrameDecoder(MCU_TO_HOST, channels)
        self.seq = 0
        self.pending = []                # frames decoded but not yet looked at
        self.last_duty = None
        self.next_keepalive = 0.0

    def close(self):
        self.port.close()

    def next_seq(self):
        self.seq = (self.seq + 1) & 0xFFFF
        return self.seq

    def write(self, data):
        self.port.write(data)

    def next_frame(self):
        """The next frame that arrived, or None; streams the last duty if asked to."""
        if self.last_duty is not None and time.monotonic() >= self.next_keepalive:
            self.duty(self.last_duty)
        if not self.pending:
            data = self.port.read(max(1, self.port.in_waiting))
            self.pending = self.decoder.feed(data) if data else []
        return self.pending.pop(0) if self.pending else None

    def wait(self, predicate, timeout=WAIT, what='frame'):
        """The first frame from now on that matches (the ones before it are dropped)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            frame = self.next_frame()
            if frame is not None and predicate(frame):
                return frame
        pytest.fail(f'no matching {what} within {timeout} s')

    def feedback(self, predicate=lambda f: True, timeout=WAIT):
        return self.wait(lambda f: isinstance(f, FeedbackN) and predicate(f), timeout,
                         'FEEDBACK_N')

    def hello(self):
        deadline = time.monotonic() + WAIT
        while time.monotonic() < deadline:
            self.write(Hello(self.next_seq()).encode())
            end = time.monotonic() + 0.1
            while time.monotonic() < end:
                frame = self.next_frame()
                if isinstance(frame, HelloAck):
                    return frame
        pytest.fail('no HELLO_ACK')

    def request(self, cls, *values):
        seq = self.next_seq()
        self.write(cls(seq, *values).encode())
        return self.wait(lambda f: isinstance(f, Ack) and f.acked_seq == seq, what='ACK')

    def duty(self, counts, stream=False):
        """Send SET_DUTY_N (SET_DUTY_COPIES copies); with stream, again every KEEPALIVE until
        stopped."""
        frame = SetDutyN(self.next_seq(), tuple(counts)).encode()
        self.write(frame * SET_DUTY_COPIES)
        self.next_keepalive = time.monotonic() + KEEPALIVE
        if stream:
            self.last_duty = tuple(counts)
        return self.seq

    def stop(self):
        self.last_duty = None

    def session(self, config=SetConfig(0)):
        """HELLO, configure every channel, clear the boot faults, enable."""
        self.hello()
        assert self.request(SetConfig, *config.config.__dict__.values()).ok
        assert self.request(ClearFault, int(LATCHED_FAULTS)).ok
        assert self.request(SetEnable, 1).ok


@pytest.fixture
def six(builds):
    build, _ = builds(6)
    sim = Sim(build)
    board = Board(sim.port, 6)
    yield sim, board
    board.close()
    sim.close()


def counts_of(mv):
    """12-bit counts of an input at mv: 16 10-bit conversions summed, >> 2."""
    return (mv * 1024 // 5000) * 4


def duties_seen(frame):
    return [c.duty_counts for c in frame.channels]


# ---- builds


def test_the_builds_fit_the_atmega328p(builds):
    """Flash and RAM of the 1-, 3-, 5- and 6-channel builds, within half of each memory."""
    found = {}
    for channels in (1, 3, 5, 6):
        build, output = builds(channels) if channels in (3, 6) else (None, None)
        if output is None:
            build = Path(builds(6)[0]).parent / f'release{channels}'
            output = make(build, channels, 'all').stdout
        flash, ram = sizes(output)
        size = subprocess.run(['avr-size', '-B', str(build / 'bowden_servo.elf')],
                              capture_output=True, text=True, check=True).stdout.split('\n')[1]
        text, data, bss = (int(v) for v in size.split()[:3])
        assert (text + data, data + bss) == (flash, ram)
        assert flash <= FLASH_LIMIT and ram <= RAM_LIMIT, channels
        found[channels] = (flash, ram)
    print('channels: flash B, RAM B', found)
    # Each channel costs RAM (its safety state, pot reading, PWM width), and N > 1 the code of
    # the _N frames and the Reed-Solomon tables.
    assert found[1][0] < found[3][0] and found[1][1] < found[3][1] < found[5][1] < found[6][1]


# ---- six channels


def test_six_channels_handshake_feedback_rate_and_pots(six):
    sim, board = six
    for i, adc in enumerate(POT_INPUTS):
        sim.command(f'adc {adc} {500 + 400 * i}')
    hello = board.hello()
    assert hello.protocol_version == 4 and hello.channels == 6
    assert hello.firmware == 'bsv-fw 4.0' and hello.reset_cause == ResetCause.POWER_ON
    assert hello.pwm_frequency_hz == 7812 and hello.supply_full_scale_mv == 28488
    first = board.feedback(lambda f: f.status & StatusFlags.CONNECTED)
    stats = board.decoder.stats
    errors, corrected = stats.errors, stats.fec_corrected
    frames = [first]
    while len(frames) < 100:
        frames.append(board.feedback())
    # From the first whole frame on, nothing is lost, rejected or in need of correction.
    assert [f.seq for f in frames] == [(first.seq + k) & 0xFFFF for k in range(100)], stats
    assert (stats.errors, stats.fec_corrected) == (errors, corrected)
    span = (frames[-1].mcu_time_us - frames[0].mcu_time_us) * 1e-6
    assert (len(frames) - 1) / span == pytest.approx(200.0, rel=0.01)
    last = frames[-1]
    assert last.supply_counts == pytest.approx(counts_of(1754), abs=8)   # 10 V at A1
    for i, channel in enumerate(last.channels):
        assert channel.pot_counts == pytest.approx(counts_of(500 + 400 * i), abs=8), i
        assert channel.faults == FaultFlags.RESET_BROWN_OUT and channel.duty_counts == 0


def test_six_channels_each_duty_reaches_its_pin(six):
    sim, board = six
    board.session()
    duties = (1000, 2500, 4000, 5500, 7000, 10000)
    seq = board.duty(duties)
    frame = board.feedback(lambda f: f.last_duty_seq == seq)
    assert duties_seen(frame) == list(duties)
    assert frame.status & StatusFlags.HEATER_ON
    for pin, duty in zip(PWM_PINS, duties):
        pwm = sim.pwm(pin)
        resolution = 1 / (pwm['top'] + 1)     # 1/2048 on Timer1, 1/256 on Timers 0 and 2
        assert pwm['connected'] == 1 and pwm['output'] == 1, pin
        assert pwm['frequency'] == pytest.approx(7812.5), pin
        assert duty / 10000 - resolution <= pwm['duty'] <= duty / 10000, pin
    # One channel off: its pin is disconnected and driven low; the others are untouched.
    seq = board.duty((1000, 2500, 0, 5500, 7000, 10000))
    board.feedback(lambda f: f.last_duty_seq == seq)
    assert sim.pwm('PD6')['connected'] == 0 and sim.pwm('PD6')['duty'] == 0.0
    assert sim.pwm('PD5')['duty'] == pytest.approx(0.55, abs=1 / 256)
    # The CPU the firmware uses with every channel heating and the host at 200 Hz: its safety
    # ticks, FEEDBACK_N's parity, the commands and the interrupts, with room to spare.
    board.duty(duties, stream=True)
    sim.load()
    deadline = time.monotonic() + 1.0
    while time.monotonic() < deadline:
        board.next_frame()
    load = sim.load()
    print(f"6 channels heating, SET_DUTY_N at 200 Hz: CPU {100 * load['busy']:.1f} % "
          f"({load['idle_passes']:.0f} idle passes of {load['pass_cycles']:.0f} cycles in "
          f"{load['cycles']:.0f})")
    assert load['idle_passes'] > 0 and 0.3 < load['busy'] < 0.95
    board.stop()
    seq = board.duty((0,) * 6)
    frame = board.feedback(lambda f: f.last_duty_seq == seq)
    assert not frame.status & StatusFlags.HEATER_ON
    assert [sim.pwm(pin)['duty'] for pin in PWM_PINS] == [0.0] * 6


def test_a_pot_fault_on_one_channel_cuts_that_channel_only(six):
    sim, board = six
    board.session()
    duties = (3000,) * 6
    board.duty(duties, stream=True)
    board.feedback(lambda f: duties_seen(f) == list(duties))
    sim.command(f'adc {POT_INPUTS[3]} 0')                # channel 3's wiper open
    frame = board.feedback(lambda f: f.channels[3].faults & FaultFlags.POT_OPEN)
    assert duties_seen(frame) == [3000, 3000, 3000, 0, 3000, 3000]
    assert [c.faults for i, c in enumerate(frame.channels) if i != 3] == [0] * 5
    assert sim.pwm(PWM_PINS[3])['duty'] == 0.0
    assert sim.pwm(PWM_PINS[2])['duty'] == pytest.approx(0.3, abs=1 / 256)
    # The fault stays while its cause does, and clearing it touches no other channel.
    assert board.request(ClearFaultN, 3, int(LATCHED_FAULTS)).result == AckResult.FAULT_PERSISTS
    sim.command(f'adc {POT_INPUTS[3]} {POT_MV}')
    board.feedback(lambda f: f.channels[3].pot_counts > 1000)
    assert board.request(ClearFaultN, 3, int(LATCHED_FAULTS)).ok
    frame = board.feedback(lambda f: duties_seen(f) == list(duties))
    assert all(c.faults == 0 for c in frame.channels)


def test_link_loss_turns_every_heater_off_at_once(six):
    sim, board = six
    board.session(SetConfig(0, watchdog_timeout_ms=50))
    duties = (2000, 3000, 4000, 5000, 6000, 7000)
    board.duty(duties, stream=True)
    running = board.feedback(lambda f: duties_seen(f) == list(duties))
    for _ in range(20):                                  # 100 ms of feedback: no trip
        assert not any(c.faults for c in board.feedback().channels)
    board.stop()                                         # the host goes silent
    frame = board.feedback(lambda f: any(c.faults for c in f.channels), timeout=0.5)
    assert all(c.faults == FaultFlags.WATCHDOG_TRIPPED for c in frame.channels)
    assert duties_seen(frame) == [0] * 6 and not frame.status & StatusFlags.HEATER_ON
    assert 50e3 <= frame.mcu_time_us - running.mcu_time_us
    assert [sim.pwm(pin)['duty'] for pin in PWM_PINS] == [0.0] * 6
    # A late SET_DUTY_N heats nothing until the trip is cleared.
    seq = board.duty(duties)
    assert duties_seen(board.feedback(lambda f: f.last_duty_seq == seq)) == [0] * 6
    assert board.request(ClearFaultN, 0xFF, int(FaultFlags.WATCHDOG_TRIPPED)).ok
    board.duty(duties, stream=True)
    board.feedback(lambda f: duties_seen(f) == list(duties))


def test_a_keep_entry_holds_its_duty_and_leaves_its_watchdog_unfed(six):
    sim, board = six
    board.session(SetConfig(0, watchdog_timeout_ms=60))
    seq = board.duty((4000,) * 6)
    board.feedback(lambda f: f.last_duty_seq == seq)
    kept = (4000, 4000, DUTY_KEEP, 4000, 4000, 4000)
    seq = board.duty(kept, stream=True)
    frame = board.feedback(lambda f: f.last_duty_seq == seq)
    assert duties_seen(frame) == [4000] * 6              # the KEEP entry kept channel 2's duty
    frame = board.feedback(lambda f: f.channels[2].faults, timeout=0.5)
    assert frame.channels[2].faults == FaultFlags.WATCHDOG_TRIPPED
    assert duties_seen(frame) == [4000, 4000, 0, 4000, 4000, 4000]
    assert sim.pwm(PWM_PINS[2])['duty'] == 0.0
    for _ in range(40):                                  # 200 ms on, the others still heat
        frame = board.feedback()
    assert duties_seen(frame) == [4000, 4000, 0, 4000, 4000, 4000]
    assert [c.faults for c in frame.channels] == [0, 0, FaultFlags.WATCHDOG_TRIPPED, 0, 0, 0]


def test_duplicate_copies_are_not_errors_but_older_and_out_of_range_frames_are(six):
    sim, board = six
    board.session()
    start = board.feedback().rx_errors
    for k in range(20):                                  # every one in its copies, at 200 Hz
        seq = board.duty((100 * k,) * 6)
        board.feedback()
    frame = board.feedback(lambda f: f.last_duty_seq == seq)
    assert frame.rx_errors == start and duties_seen(frame) == [1900] * 6
    # An older frame, and one with a duty above full scale: refused whole, one error each.
    board.write(SetDutyN((seq - 3) & 0xFFFF, (5000,) * 6).encode())
    body = SetDutyN(board.next_seq(), (5000,) * 6).to_payload()
    bad = body[:3] + (10001).to_bytes(2, 'little') + body[5:-2]    # channel 0: 10001
    board.write(cobs_encode(bad + crc16(bad).to_bytes(2, 'little')) + b'\x00')
    frame = board.feedback(lambda f: f.rx_errors == (start + 2) & 0xFF)
    assert frame.last_duty_seq == seq and duties_seen(frame) == [1900] * 6
    # SET_DUTY of one channel means nothing to this board.
    board.write(SetDuty(board.next_seq(), 5000).encode())
    frame = board.feedback(lambda f: f.rx_errors == (start + 3) & 0xFF)
    assert duties_seen(frame) == [1900] * 6
    # Input at the full line rate: 150 pairs back to back (5700 B, 0.23 s on the wire), every
    # byte taken (the simulated UART delivers them at 250000 baud whatever the host's pace).
    burst = b''.join(2 * SetDutyN(board.next_seq(), (20 * k,) * 6).encode() for k in range(150))
    board.write(burst)
    frame = board.feedback(lambda f: f.last_duty_seq == board.seq, timeout=2 * WAIT)
    assert frame.rx_errors == (start + 3) & 0xFF and duties_seen(frame) == [2980] * 6


def test_per_channel_config_clear_and_the_board_wide_enable(six):
    sim, board = six
    board.hello()
    # SET_ENABLE is refused while RESET_BROWN_OUT is latched, on any channel.
    assert board.request(SetEnable, 1).result == AckResult.FAULT_ACTIVE
    assert board.request(ClearFaultN, 0, int(LATCHED_FAULTS)).ok
    assert board.request(SetEnable, 1).result == AckResult.FAULT_ACTIVE
    assert board.request(ClearFaultN, 0xFF, int(LATCHED_FAULTS)).ok
    assert board.request(SetEnable, 1).ok
    # SET_CONFIG_N: one channel's duty cap; the ceilings and the channel index are checked.
    assert board.request(SetConfigN, 1, 100, 2000).ok
    assert board.request(SetConfigN, 6, 100, 2000).result == AckResult.INVALID_VALUE
    assert board.request(SetConfigN, 0xFF, 251).result == AckResult.ABOVE_CEILING
    assert board.request(ClearFaultN, 7, 1).result == AckResult.INVALID_VALUE
    seq = board.duty((5000,) * 6)
    frame = board.feedback(lambda f: f.last_duty_seq == seq)
    assert duties_seen(frame) == [5000, 2000, 5000, 5000, 5000, 5000]
    assert [c.faults for c in frame.channels] == [0, FaultFlags.DUTY_CAPPED, 0, 0, 0, 0]
    assert sim.pwm(PWM_PINS[1])['duty'] == pytest.approx(0.2, abs=1 / 2048)
    # feedback_rate_hz is the board's: the last one set, here through channel 4, wins.
    assert board.request(SetConfigN, 4, 100, 10000, 1000, 50).ok
    first = board.feedback()
    frames = [board.feedback() for _ in range(10)]
    period_us = (frames[-1].mcu_time_us - frames[0].mcu_time_us) / 9
    assert period_us == pytest.approx(20000, rel=0.02) and first.seq + 1 == frames[0].seq


def correctable_positions(run):
    """Indices of a FEEDBACK_N run outside COBS(parity)'s code bytes."""
    start = len(run) - 7                 # COBS of the 6 parity bytes: 7 bytes
    codes, i = set(), start
    while i < len(run):
        codes.add(i)
        i += run[i]
    return [i for i in range(len(run)) if i not in codes]


def test_the_firmwares_frames_are_corrected_after_three_byte_errors(six):
    """FEEDBACK_N runs as the simulated MCU sent them, 1 to 3 bytes corrupted: decoded whole."""
    sim, board = six
    board.hello()
    runs = bytearray()
    while runs.count(0) < 60:
        runs += board.port.read(max(1, board.port.in_waiting))
    clean = [r for r in bytes(runs).split(b'\x00')[1:-1] if len(r) == FeedbackN.wire_size(6) - 1]
    assert len(clean) >= 50
    rng = random.Random(13)
    for run in clean:
        frame = FrameDecoder(MCU_TO_HOST, 6).feed(run + b'\x00')
        assert len(frame) == 1
        bad = bytearray(run)
        # Any byte of COBS(raw) or of the parity; not the parity's own COBS code byte, whose
        # loss leaves the parity unreadable (PROTOCOL.md: then only the uncorrected try counts).
        hit = rng.sample(correctable_positions(run), rng.randint(1, 3))
        for i in hit:
            bad[i] = rng.choice([v for v in range(1, 256) if v != bad[i]])
        decoder = FrameDecoder(MCU_TO_HOST, 6)
        assert decoder.feed(bytes(bad) + b'\x00') == frame, (run.hex(), bytes(bad).hex())
        # Errors in the parity alone leave COBS(raw) whole: no correction needed.
        assert decoder.stats.fec_corrected == int(min(hit) < len(run) - 7)
    # Delivery at 1 % random byte corruption (any value, delimiters included: a 0x00 splits a
    # run, a lost delimiter merges two), the goal being 95 %.
    stream = bytearray(b''.join(run + b'\x00' for run in clean) * 40)
    for i in range(len(stream)):
        if rng.random() < 0.01:
            stream[i] = rng.choice([v for v in range(256) if v != stream[i]])
    decoder = FrameDecoder(MCU_TO_HOST, 6)
    truth = {f for run in clean for f in FrameDecoder(MCU_TO_HOST, 6).feed(run + b'\x00')}
    got = decoder.feed(bytes(stream))
    delivered = len(got) / (40 * len(clean))
    print(f'FEEDBACK_N of the simulated MCU at 1 % byte corruption: {100 * delivered:.1f} % of '
          f'{40 * len(clean)} delivered, {decoder.stats.fec_corrected} after correction')
    assert delivered >= 0.95 and all(f in truth for f in got)


# ---- three channels


def test_three_channels_duty_pins_and_pots(builds):
    build, _ = builds(3)
    sim = Sim(build)
    board = Board(sim.port, 3)
    try:
        for i, adc in enumerate(POT_INPUTS[:3]):
            sim.command(f'adc {adc} {1000 + 1000 * i}')
        hello = board.hello()
        assert hello.channels == 3 and hello.protocol_version == 4
        board.session()
        seq = board.duty((1500, 3500, 6500))
        frame = board.feedback(lambda f: f.last_duty_seq == seq and f.channels[2].pot_counts > 0)
        assert FeedbackN.wire_size(3) == 42 and duties_seen(frame) == [1500, 3500, 6500]
        for i, channel in enumerate(frame.channels):
            assert channel.pot_counts == pytest.approx(counts_of(1000 + 1000 * i), abs=8)
        for pin, duty in zip(PWM_PINS[:3], (0.15, 0.35, 0.65)):
            assert sim.pwm(pin)['duty'] == pytest.approx(duty, abs=1 / 256), pin
        # Timer2's pins belong to channels 4 and 5: unused, left as inputs.
        assert sim.pwm('PD3')['output'] == 0 and sim.pwm('PB3')['output'] == 0
    finally:
        board.close()
        sim.close()
