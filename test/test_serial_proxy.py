"""The fault-injecting serial proxy (test/helpers/serial_proxy.py) on real ptys.

The "MCU" is a pty of the test's own behind a symlink, the "host" opens the proxy's port:
with no fault set every byte crosses unchanged both ways, and each fault does what it says.
"""

import os
import pathlib
import random
import select
import sys
import termios
import time
import tty

from bowden_servo_ros.core.link.protocol import (
    FeedbackN, FrameDecoder, HOST_TO_MCU, MCU_TO_HOST, SET_DUTY_COPIES, SetDutyN,
)
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent / 'helpers'))
from serial_proxy import SerialProxy, TO_HOST, TO_MCU  # noqa: E402

WAIT = 3.0   # s, the longest any transfer below may take


class End:
    """One end of the link: a raw, non-blocking fd with a receive buffer."""

    def __init__(self, fd):
        self.fd = fd
        self.received = bytearray()

    def send(self, data):
        view = memoryview(data)
        while view:
            select.select([], [self.fd], [], WAIT)
            n = os.write(self.fd, view)
            view = view[n:]

    def pump(self, seconds):
        """Read whatever arrives for ``seconds``."""
        deadline = time.monotonic() + seconds
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return bytes(self.received)
            if select.select([self.fd], [], [], left)[0]:
                try:
                    self.received += os.read(self.fd, 4096)
                except (BlockingIOError, OSError):
                    return bytes(self.received)

    def wait_for(self, size, timeout=WAIT):
        """Read until ``size`` bytes have arrived (or ``timeout``); return all received."""
        deadline = time.monotonic() + timeout
        while len(self.received) < size and time.monotonic() < deadline:
            if select.select([self.fd], [], [], 0.05)[0]:
                self.received += os.read(self.fd, 4096)
        return bytes(self.received)


def frames(rng, n, size=24):
    """``n`` frames of random non-zero bytes, each ending in the 0x00 delimiter."""
    return [bytes(rng.randrange(1, 256) for _ in range(size)) + b'\x00' for _ in range(n)]


def open_raw(path):
    fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    tty.setraw(fd, termios.TCSANOW)
    return fd


class Rig:
    def __init__(self, tmp_path):
        self.tmp = tmp_path
        self.mcu_link = str(tmp_path / 'ttyMCU')
        self.host_link = str(tmp_path / 'ttyHOST')
        self._plug_mcu()
        self.proxy = SerialProxy(self.mcu_link, link_path=self.host_link, seed=3)
        self.proxy.start()
        self.host = End(open_raw(self.host_link))

    def _plug_mcu(self):
        master, slave = os.openpty()
        tty.setraw(slave, termios.TCSANOW)
        os.set_blocking(master, False)
        self.mcu_slave = slave
        self.mcu = End(master)
        if os.path.lexists(self.mcu_link):
            os.unlink(self.mcu_link)
        os.symlink(os.ttyname(slave), self.mcu_link)

    def unplug_mcu(self):
        os.unlink(self.mcu_link)
        os.close(self.mcu.fd)
        os.close(self.mcu_slave)

    def reopen_host(self):
        os.close(self.host.fd)
        assert self.proxy.wait_plugged(WAIT)
        self.host = End(open_raw(self.host_link))

    def close(self):
        self.proxy.stop()
        for fd in (self.host.fd, self.mcu.fd, self.mcu_slave):
            try:
                os.close(fd)
            except OSError:
                pass


@pytest.fixture
def rig(tmp_path):
    r = Rig(tmp_path)
    yield r
    r.close()


def test_without_faults_every_byte_crosses_unchanged_both_ways(rig):
    rng = random.Random(1)
    down = b''.join(frames(rng, 300))
    up = b''.join(frames(rng, 300, size=7))
    rig.mcu.send(down)
    rig.host.send(up)
    assert rig.host.wait_for(len(down)) == down
    assert rig.mcu.wait_for(len(up)) == up
    # Bytes that never see a delimiter are not held for ever either.
    rig.mcu.send(bytes(range(1, 256)) * 2)
    assert rig.host.wait_for(len(down) + 510)[len(down):] == bytes(range(1, 256)) * 2


def test_corruption_changes_about_the_set_fraction_of_bytes_in_that_direction_only(rig):
    rng = random.Random(2)
    sent = frames(rng, 200)
    data = b''.join(sent)
    rig.proxy.corrupt(TO_HOST, 0.05)
    rig.mcu.send(data)
    rig.host.send(data)
    got = rig.host.wait_for(len(data))
    assert len(got) == len(data)
    changed = sum(a != b for a, b in zip(got, data))
    assert changed == rig.proxy.stats(TO_HOST).bytes_corrupted
    assert 0.03 * len(data) < changed < 0.07 * len(data)
    assert rig.mcu.wait_for(len(data)) == data      # the other direction untouched


def test_dropped_frames_vanish_whole_and_the_rest_arrive_intact(rig):
    rng = random.Random(3)
    sent = frames(rng, 400)
    rig.proxy.drop(TO_MCU, 0.25)
    rig.host.send(b''.join(sent))
    stats = rig.proxy.stats(TO_MCU)
    deadline = time.monotonic() + WAIT
    while stats.frames_in < len(sent) and time.monotonic() < deadline:
        time.sleep(0.01)
    got = rig.mcu.pump(0.2)
    arrived = [f + b'\x00' for f in got.split(b'\x00')[:-1]]
    assert set(arrived) <= set(sent)
    assert len(arrived) == len(sent) - stats.dropped
    assert 0.15 * len(sent) < stats.dropped < 0.35 * len(sent)


@pytest.mark.parametrize('hold', [False, True])
def test_a_freeze_forwards_nothing_for_its_time_and_holds_or_loses_the_frames(rig, hold):
    rng = random.Random(4)
    during, after = frames(rng, 20), frames(rng, 5)
    rig.proxy.freeze(TO_HOST, 0.5, hold=hold)
    start = time.monotonic()
    rig.mcu.send(b''.join(during))
    assert rig.host.pump(0.35) == b''
    first = rig.host.wait_for(1, timeout=WAIT) if hold else b''
    if hold:
        assert time.monotonic() - start >= 0.5
    while rig.proxy.frozen(TO_HOST):
        time.sleep(0.01)
    rig.mcu.send(b''.join(after))
    expected = (b''.join(during) if hold else b'') + b''.join(after)
    assert rig.host.wait_for(len(expected)) == expected
    assert first == expected[:len(first)]
    stats = rig.proxy.stats(TO_HOST)
    assert (stats.held, stats.frozen_lost) == ((20, 0) if hold else (0, 20))


def test_recorded_frames_are_replayed_to_the_other_side_as_recorded(rig):
    rng = random.Random(5)
    old_up, old_down = frames(rng, 10, size=7), frames(rng, 10)
    rig.proxy.record(TO_MCU)
    rig.proxy.record(TO_HOST)
    rig.host.send(b''.join(old_up))
    rig.mcu.send(b''.join(old_down))
    n_up, n_down = sum(map(len, old_up)), sum(map(len, old_down))
    rig.mcu.wait_for(n_up)
    rig.host.wait_for(n_down)
    assert [f for _, f in rig.proxy.recorded(TO_MCU)] == old_up
    assert [f for _, f in rig.proxy.recorded(TO_HOST)] == old_down
    rig.proxy.replay(TO_MCU, [f for _, f in rig.proxy.recorded(TO_MCU)][2:5])
    rig.proxy.replay(TO_HOST, [old_down[7]])
    assert rig.mcu.wait_for(n_up + sum(map(len, old_up[2:5])))[n_up:] == b''.join(old_up[2:5])
    assert rig.host.wait_for(n_down + len(old_down[7]))[n_down:] == old_down[7]
    # Replayed frames are not recorded again; a new recording starts empty.
    assert len(rig.proxy.recorded(TO_HOST)) == len(old_down)
    rig.proxy.record(TO_HOST, False)
    rig.proxy.record(TO_HOST)
    assert rig.proxy.recorded(TO_HOST) == []


def test_unplug_removes_the_hosts_port_and_replug_brings_a_working_one_back(rig):
    first = rig.proxy.port
    rig.proxy.unplug()
    deadline = time.monotonic() + WAIT
    while os.path.lexists(rig.host_link) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not os.path.lexists(rig.host_link)
    # The host's open port is dead: reading it fails or gives end of file.
    with pytest.raises(OSError):
        select.select([rig.host.fd], [], [], WAIT)
        if not os.read(rig.host.fd, 100):
            raise OSError('end of file')
    rig.proxy.replug()
    rig.reopen_host()
    assert rig.proxy.port is not None and (rig.proxy.port != first or os.path.exists(first))
    rig.mcu.send(b'abc\x00')
    assert rig.host.wait_for(4) == b'abc\x00'


def test_an_unplug_with_a_time_replugs_by_itself(rig):
    rig.proxy.unplug(0.3)
    start = time.monotonic()
    deadline = start + WAIT
    while os.path.lexists(rig.host_link) and time.monotonic() < deadline:
        time.sleep(0.005)
    rig.reopen_host()
    assert time.monotonic() - start >= 0.25
    rig.host.send(b'xyz\x00')
    assert rig.mcu.wait_for(4) == b'xyz\x00'


def test_the_mcu_port_vanishing_takes_the_hosts_port_with_it_until_it_returns(rig):
    rig.unplug_mcu()
    deadline = time.monotonic() + WAIT
    while rig.proxy.port is not None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert rig.proxy.port is None and not os.path.lexists(rig.host_link)
    rig._plug_mcu()
    rig.reopen_host()
    rig.mcu.send(b'back\x00')
    assert rig.host.wait_for(5) == b'back\x00'


def test_protocol_4_frames_through_one_percent_corruption_are_delivered(rig):
    # FEEDBACK_N of 6 channels (FEC) towards the host and SET_DUTY_N in its two copies towards
    # the MCU, 1 % of the bytes corrupted each way by the proxy: >= 95 % of each arrive, none
    # wrong. One direction after the other, so that the proxy's seeded generator draws in the
    # same order every run; batches keep the ptys from filling (the proxy drops what does not
    # fit).
    rig.proxy.corrupt(TO_HOST, 0.01)
    rig.proxy.corrupt(TO_MCU, 0.01)
    count = 1500
    feedback = [FeedbackN(seq, 5000 * seq, 1437, 7, 0, seq,
                          [((seq + 300 * i) % 4096, (seq * 3 + 1000 * i) % 10001, 0, i)
                           for i in range(6)]) for seq in range(count)]
    duty = [SetDutyN(seq, [(seq * 7 + 1000 * i) % 10001 for i in range(6)])
            for seq in range(count)]
    got = {}
    for name, sent, sender, receiver, decoder, copies in (
            ('up', feedback, rig.mcu, rig.host, FrameDecoder(MCU_TO_HOST, channels=6), 1),
            ('down', duty, rig.host, rig.mcu, FrameDecoder(HOST_TO_MCU), SET_DUTY_COPIES)):
        frames_got, total = [], 0
        for start in range(0, count, 50):
            data = b''.join(f.encode() * copies for f in sent[start:start + 50])
            sender.send(data)
            total += len(data)
            frames_got += decoder.feed(receiver.wait_for(total)[total - len(data):])
        assert all(sent[f.seq] == f for f in frames_got), name
        got[name] = (len({f.seq for f in frames_got}) / count, decoder.stats.fec_corrected)
    assert rig.proxy.stats(TO_HOST).bytes_lost == rig.proxy.stats(TO_MCU).bytes_lost == 0
    assert rig.proxy.stats(TO_HOST).bytes_corrupted > 0.008 * 60 * count
    assert got['up'][0] >= 0.95 and got['down'][0] >= 0.95
    assert got['up'][1] > 0.3 * count    # the parity did the work
