"""Protocol version 4: FEC cost, and delivery at 1 % byte corruption with 6 channels at 200 Hz.

    .ci/ros python test/benchmarks/bench_protocol.py [--seconds S] [--seeds N] [--no-pty]

1. **Cost** of the Reed-Solomon decoder and of the frame decoder per FEEDBACK_N of 6 channels
   (CPython, this machine): clean, and with 1, 2 and 3 byte errors; and of the encoder.
2. **Delivery, seeded streams:** the frame decoder fed streams of FEEDBACK_N (once, with FEC)
   and SET_DUTY_N (SET_DUTY_COPIES = 3 copies) whose bytes, delimiters included, were each
   replaced with probability 1 % (`serial_proxy.corrupt_bytes`); version 3's FEEDBACK in 3
   copies and one copy without parity beside them. test_protocol.py holds >= 95 % on one such
   stream.
3. **Delivery, real link:** the emulator with 6 channels on a pty, the fault-injecting proxy
   (test/helpers/serial_proxy.py) corrupting 1 % of the bytes both ways, and a host sending
   SET_DUTY_N at 200 Hz and reading FEEDBACK_N for ``--seconds``: FEEDBACK_N delivered of
   those the emulator sent, SET_DUTY_N taken by the emulator of those the host sent.
"""

import argparse
import os
import random
import statistics
import sys
import time

from _common import conftest  # noqa: F401  (the test directory on the path)
from bowden_servo_ros.core.link import fec
from bowden_servo_ros.core.link.mcu_emulator import McuEmulator
from bowden_servo_ros.core.link.protocol import (
    Feedback, FEEDBACK_COPIES, FeedbackN, FrameDecoder, Hello, HOST_TO_MCU, MCU_TO_HOST,
    SET_DUTY_COPIES, SetDutyN,
)
from helpers.serial_proxy import corrupt_bytes, SerialProxy, TO_HOST, TO_MCU

RATE = 0.01
CHANNELS = 6


def feedback_n(seq):
    return FeedbackN(seq & 0xFFFF, 5000 * seq & 0xFFFFFFFF, 1437, 7, 0, seq & 0xFFFF,
                     [((seq * 7 + 300 * i) % 4096, (seq * 13 + 1000 * i) % 10001, 0,
                       (seq + i) % 251) for i in range(CHANNELS)])


def timed(function, repeat):
    """Median over 7 runs of the mean CPU time per call (process time: the machine is
    shared, and wall time would count the other processes' turns), in us."""
    runs = []
    for _ in range(7):
        t0 = time.process_time()
        for _ in range(repeat):
            function()
        runs.append((time.process_time() - t0) / repeat * 1e6)
    return statistics.median(runs)


def with_errors(wire, count, rng):
    """``count`` byte errors in C (the COBS part), none making a 0x00."""
    data = bytearray(wire)
    code = len(wire) - 1 - 7
    for i in rng.sample(range(code), count):
        data[i] = rng.choice([v for v in range(1, 256) if v != data[i]])
    return bytes(data)


def cost():
    print(f'1. cost per FEEDBACK_N of {CHANNELS} channels (60 B on the wire; the RS codeword '
          'is C|P, 58 B), us of CPU per frame')
    rng = random.Random(1)
    frame = feedback_n(1234)
    wire = frame.encode()
    code = wire[:-8]
    print(f'   encode (frame -> wire, parity included) {timed(frame.encode, 2000):8.1f}')
    parity = timed(lambda: fec.rs_parity(code), 2000)
    print(f'   rs_parity (58 B)                         {parity:8.1f}')
    print('   errors  rs_correct  frame decoder (FrameDecoder.feed of one wire frame)')
    whole_by_errors = []
    for errors in range(0, fec.MAX_ERRORS + 1):
        words = []
        wires = []
        for _ in range(50):
            bad = with_errors(wire, errors, rng)
            wires.append(bad)
            words.append(bad[:-8] + fec.rs_parity(code))
        words_iter = iter(words * 100000)
        wires_iter = iter(wires * 100000)
        rs = timed(lambda: fec.rs_correct(next(words_iter)), 500)
        decoder = FrameDecoder(MCU_TO_HOST, channels=CHANNELS)
        whole = timed(lambda: decoder.feed(next(wires_iter)), 500)
        assert decoder.stats.errors == 0
        whole_by_errors.append(whole)
        print(f'   {errors:6d}  {rs:10.1f}  {whole:8.1f}')
    print(f'   at 200 Hz: {200 * whole_by_errors[0] * 1e-4:.2f} % of a core clean, '
          f'{200 * whole_by_errors[-1] * 1e-4:.2f} % with 3 errors in every frame')


def delivery_streams(seeds, frames):
    print(f'2. delivery at {100 * RATE:.0f} % byte corruption, seeded streams of {frames} '
          f'frames x {seeds} seeds (decoder fed the corrupted stream)')
    rows = []
    fb_n = [feedback_n(seq) for seq in range(frames)]
    duty_n = [SetDutyN(seq, [(seq * 17 + 1000 * i) % 10001 for i in range(CHANNELS)])
              for seq in range(frames)]
    fb_v3 = [Feedback(seq, 5000 * seq, 2048, 1437, 3000, 7, 0, seq, 1234, 0)
             for seq in range(frames)]
    cases = [
        ('FEEDBACK_N, 6 ch, once + FEC (60 B)', fb_n, [f.encode() for f in fb_n],
         MCU_TO_HOST, 6),
        ('FEEDBACK_N, 6 ch, once, no FEC (52 B)', fb_n,
         [f.encode()[:-8] + b'\x00' for f in fb_n], MCU_TO_HOST, 6),
        (f'SET_DUTY_N, 6 ch, {SET_DUTY_COPIES} copies ({SET_DUTY_COPIES} x 19 B)', duty_n,
         [f.encode() * SET_DUTY_COPIES for f in duty_n], HOST_TO_MCU, None),
        ('SET_DUTY_N, 6 ch, 1 copy (19 B)', duty_n, [f.encode() for f in duty_n],
         HOST_TO_MCU, None),
        ('FEEDBACK (v3), 1 ch, 3 copies (3 x 24 B)', fb_v3,
         [f.encode() * FEEDBACK_COPIES for f in fb_v3], MCU_TO_HOST, 1),
    ]
    for name, sent, wires, opcodes, channels in cases:
        fractions, corrected, tails, wrong = [], 0, 0, 0
        for seed in range(seeds):
            stream, _ = corrupt_bytes(b''.join(wires), RATE, random.Random(1000 + seed))
            decoder = FrameDecoder(opcodes, channels=channels)
            got = []
            for start in range(0, len(stream), 64):
                got += decoder.feed(stream[start:start + 64])
            fractions.append(len({f.seq for f in got}) / frames)
            corrected += decoder.stats.fec_corrected
            tails += decoder.stats.tail_recovered
            wrong += sum(1 for f in got if f != sent[f.seq])   # corrupted yet accepted
        rows.append((name, statistics.mean(fractions), min(fractions), corrected, tails, wrong))
    print(f'   {"frames":42s} {"delivered":>9s} {"worst seed":>10s} {"FEC-corrected":>13s} '
          f'{"from a tail":>11s} {"wrong":>5s}')
    for name, mean, worst, corrected, tails, wrong in rows:
        print(f'   {name:42s} {100 * mean:8.2f} % {100 * worst:8.2f} % {corrected:13d} '
              f'{tails:11d} {wrong:5d}')
    return rows


class Host:
    """Reads FEEDBACK_N and sends SET_DUTY_N at 200 Hz on a port, counting what arrives."""

    def __init__(self, port):
        import serial
        self.serial = serial.Serial(port, baudrate=250000, timeout=0)
        self.decoder = FrameDecoder(MCU_TO_HOST, channels=CHANNELS)
        self.seq = 1
        self.seqs = set()
        self.sent = 0

    def run(self, seconds):
        period = 1 / 200
        t_next = time.monotonic()
        end = t_next + seconds
        while time.monotonic() < end:
            now = time.monotonic()
            if now >= t_next:
                frame = SetDutyN(self.seq, (0,) * CHANNELS)
                self.seq = (self.seq + 1) & 0xFFFF
                self.serial.write(frame.encode() * SET_DUTY_COPIES)
                self.sent += 1
                t_next += period
            for frame in self.decoder.feed(self.serial.read(4096)):
                if isinstance(frame, FeedbackN):
                    self.seqs.add(frame.seq)
            time.sleep(0.001)


def delivery_pty(seconds, tmp):
    print(f'3. delivery at {100 * RATE:.0f} % byte corruption on the real link: mcu_emulator '
          f'6 channels (200 Hz) -> serial_proxy -> host (SET_DUTY_N at 200 Hz), {seconds:.0f} s')
    emu = McuEmulator(seed=8, channels=CHANNELS, link_path=os.path.join(tmp, 'ttyMCU'))
    emu.start()
    proxy = SerialProxy(os.path.join(tmp, 'ttyMCU'), link_path=os.path.join(tmp, 'ttyHOST'),
                        seed=9)
    proxy.start()
    proxy.corrupt(TO_HOST, RATE)
    proxy.corrupt(TO_MCU, RATE)
    host = Host(proxy.port)
    try:
        # The handshake is not needed for delivery: FEEDBACK_N streams from boot, and the
        # emulator's decoder counts SET_DUTY_N arriving whole; connect so it takes them.
        for _ in range(20):
            host.serial.write(Hello(0).encode())
            time.sleep(0.05)
            if emu.call(lambda: emu.connected):
                break
        first_tx = emu.call(lambda: emu.tx_seq)
        host.run(seconds)
        last_tx = emu.call(lambda: emu.tx_seq)
        taken = emu.call(lambda: (emu.stats.duty_taken, emu.stats.duty_duplicates,
                                  emu.stale_commands, emu.invalid_commands,
                                  emu.decoder.stats.errors))
        up = proxy.stats(TO_HOST)
        down = proxy.stats(TO_MCU)
    finally:
        host.serial.close()
        proxy.stop()
        emu.stop()
    fb_sent = (last_tx - first_tx) & 0xFFFF
    fb_got = len([s for s in host.seqs if 0 <= (s - first_tx) & 0xFFFF < fb_sent])
    print(f'   FEEDBACK_N: {fb_got} of {fb_sent} delivered, {100 * fb_got / fb_sent:.2f} % '
          f'({host.decoder.stats.fec_corrected} after correction, '
          f'{host.decoder.stats.tail_recovered} from the end of a merged run; '
          f'{up.bytes_corrupted} bytes corrupted, lost to a full pty {up.bytes_lost} B)')
    print(f'   SET_DUTY_N: {taken[0]} of {host.sent} taken, {100 * taken[0] / host.sent:.2f} % '
          f'({taken[1]} second copies dropped as duplicates, {taken[2]} stale, '
          f'{taken[3] - taken[2]} refused, {taken[4]} bad runs; {down.bytes_corrupted} bytes '
          f'corrupted, lost to a full pty {down.bytes_lost} B)')
    return fb_got / fb_sent, taken[0] / host.sent


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--seconds', type=float, default=20.0, help='real-link run (s)')
    parser.add_argument('--seeds', type=int, default=10, help='seeded streams per case')
    parser.add_argument('--frames', type=int, default=4000, help='frames per stream')
    parser.add_argument('--no-pty', action='store_true', help='skip the real-link run')
    args = parser.parse_args(argv)
    cost()
    delivery_streams(args.seeds, args.frames)
    if not args.no_pty:
        import tempfile
        with tempfile.TemporaryDirectory() as tmp:
            delivery_pty(args.seconds, tmp)
    return 0


if __name__ == '__main__':
    sys.exit(main())
