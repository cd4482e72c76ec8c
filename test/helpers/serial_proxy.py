"""A pty-to-pty man in the middle of the serial link: corrupt, drop, freeze and replay frames.

    proxy = SerialProxy(upstream='/tmp/x/ttyMCU', link_path='/tmp/x/ttyHOST', seed=1)
    proxy.start()                     # the host opens /tmp/x/ttyHOST instead of the MCU's port

``upstream`` is the MCU's port (the emulator's ``link_path`` symlink, so that an unplug and
replug of the emulator is followed); downstream the proxy opens a pty of its own, the port
the host opens. Bytes are cut into frames at the protocol's 0x00 delimiter and forwarded frame
by frame, each direction with its own faults (all seeded, thread-safe to change at run time):

- ``corrupt(direction, rate)``: each byte replaced with probability ``rate``;
- ``drop(direction, rate)``: each frame lost with probability ``rate``;
- ``freeze(direction, seconds, hold=False)``: nothing forwarded for ``seconds``; the frames
  meanwhile are lost, or with ``hold`` delivered in one burst at the end (a stalled bridge);
- ``record(direction)`` keeps every frame (time, bytes as received) until
  ``record(direction, False)``, and ``replay(direction, frames)`` sends old ones again;
- ``unplug(seconds=None)`` / ``replug()``: the host's port vanishes (the MCU stays powered).

Writes that do not fit the destination pty are dropped and counted, as a USB bridge with
nobody reading does. ROS-free; the proxy runs in a thread of the test's process.
"""

from dataclasses import dataclass
import errno
import os
import queue
import random
import select
import termios
import threading
import time
import tty

TO_MCU = 'host->mcu'
TO_HOST = 'mcu->host'
DIRECTIONS = (TO_MCU, TO_HOST)
DELIMITER = b'\x00'
MAX_PENDING = 256        # bytes without a delimiter forwarded as they are (not a frame)
POLL_S = 0.002           # longest wait of the loop: the resolution of freezes and replugs


@dataclass
class DirectionStats:
    """What happened to one direction's traffic."""

    frames_in: int = 0
    frames_out: int = 0
    dropped: int = 0          # lost to drop()
    frozen_lost: int = 0      # lost during a freeze without hold
    held: int = 0             # delivered late after a freeze with hold
    bytes_corrupted: int = 0
    replayed: int = 0
    bytes_lost: int = 0       # the destination pty was full, or unplugged


def corrupt_bytes(data, rate, rng):
    """Replace each byte (delimiters too) with probability ``rate`` by another value.

    Returns ``(bytes, how many changed)``. The proxy corrupts with it, and the seeded
    delivery tests (test_protocol.py) and bench_protocol.py feed the decoder its output.
    """
    out = bytearray(data)
    changed = 0
    for i in range(len(out)):
        if rng.random() < rate:
            out[i] = (out[i] + rng.randrange(1, 256)) & 0xFF
            changed += 1
    return bytes(out), changed


class _Direction:
    def __init__(self):
        self.pending = bytearray()
        self.corrupt_rate = 0.0
        self.drop_rate = 0.0
        self.frozen_until = None
        self.hold = False
        self.held = []
        self.recording = False
        self.recorded = []       # (time, frame bytes as received)
        self.stats = DirectionStats()


class SerialProxy:
    """Forwards the serial link between ``upstream`` (MCU) and a pty of its own (host)."""

    def __init__(self, upstream, link_path=None, seed=0, clock=time.monotonic):
        self.upstream = upstream
        self.link_path = link_path
        self.clock = clock
        self.port = None               # downstream slave path while plugged
        self._random = random.Random(seed)
        self._dirs = {d: _Direction() for d in DIRECTIONS}
        self._actions = queue.SimpleQueue()
        self._stop = threading.Event()
        self._thread = None
        self._up = None
        self._master = self._slave = None
        self._unplugged_until = None   # own unplug: None = plugged, inf = until replug()
        self._lock = threading.Lock()
        self._plugged = threading.Condition()

    # ---- life cycle

    def start(self, timeout=5.0):
        """Open both ends and forward in a thread; return the host's port path."""
        self._open_upstream(timeout)
        self._plug()
        self._thread = threading.Thread(target=self._loop, name='serial-proxy', daemon=True)
        self._thread.start()
        return self.port

    def stop(self):
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        self._unplug_port()
        if self._up is not None:
            os.close(self._up)
            self._up = None

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.stop()

    def wait_plugged(self, timeout):
        """Block until the host's port exists; return whether it does."""
        with self._plugged:
            return self._plugged.wait_for(lambda: self.port is not None, timeout)

    # ---- faults (thread-safe)

    def corrupt(self, direction, rate):
        self._dir(direction).corrupt_rate = float(rate)

    def drop(self, direction, rate):
        self._dir(direction).drop_rate = float(rate)

    def freeze(self, direction, seconds, hold=False):
        """Forward nothing ``direction`` for ``seconds``; ``hold``: deliver it all at the end."""
        d = self._dir(direction)
        with self._lock:
            d.hold = hold
            d.frozen_until = self.clock() + seconds

    def frozen(self, direction):
        return self._dir(direction).frozen_until is not None

    def record(self, direction, on=True):
        """Start (a new recording: the old one is dropped) or stop recording ``direction``."""
        d = self._dir(direction)
        with self._lock:
            if on and not d.recording:
                d.recorded = []
            d.recording = on

    def recorded(self, direction):
        """[(time, frame bytes)] recorded so far in ``direction``, as received."""
        with self._lock:
            return list(self._dir(direction).recorded)

    def replay(self, direction, frames):
        """Send ``frames`` (bytes, each ending in 0x00) on, as if the sender sent them now."""
        frames = [bytes(f) for f in frames]
        self._actions.put(lambda: self._replay(direction, frames))

    def unplug(self, seconds=None):
        """The host's port vanishes (for ``seconds``, or until `replug`)."""
        until = float('inf') if seconds is None else self.clock() + seconds
        self._actions.put(lambda: self._do_unplug(until))

    def replug(self):
        self._actions.put(self._do_replug)

    def stats(self, direction):
        return self._dir(direction).stats

    def _dir(self, direction):
        if direction not in self._dirs:
            raise ValueError(f'direction must be one of {DIRECTIONS}, not {direction!r}')
        return self._dirs[direction]

    # ---- ports

    def _open_upstream(self, timeout):
        deadline = self.clock() + timeout
        while True:
            try:
                fd = os.open(self.upstream, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
                break
            except OSError:
                if self.clock() > deadline:
                    raise
                time.sleep(0.01)
        try:
            tty.setraw(fd, termios.TCSANOW)
        except termios.error:
            pass   # not a tty (a test's pipe): nothing to set
        self._up = fd

    def _plug(self):
        master, slave = os.openpty()
        tty.setraw(slave, termios.TCSANOW)   # no echo of the host's bytes back to it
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
        for d in self._dirs.values():
            d.pending.clear()
        with self._plugged:
            self.port = None
            self._plugged.notify_all()

    def _do_unplug(self, until):
        self._unplugged_until = until
        if self.port is not None:
            self._unplug_port()

    def _do_replug(self):
        self._unplugged_until = None
        if self.port is None and self._up is not None:
            self._plug()

    # ---- forwarding

    def _loop(self):
        while not self._stop.is_set():
            while True:
                try:
                    self._actions.get_nowait()()
                except queue.Empty:
                    break
            now = self.clock()
            if self._unplugged_until is not None and now >= self._unplugged_until:
                self._do_replug()
            self._release_freezes(now)
            if self._up is None:
                self._follow_upstream()
                continue
            fds = [self._up] + ([self._master] if self._master is not None else [])
            readable, _, _ = select.select(fds, [], [], POLL_S)
            if self._up in readable:
                data = self._read(self._up)
                if data is None:          # the MCU's port is gone: so is the host's
                    os.close(self._up)
                    self._up = None
                    self._unplug_port()
                    continue
                if self._master is not None:
                    self._feed(TO_HOST, data)
            if self._master is not None and self._master in readable:
                data = self._read(self._master)
                if data:
                    self._feed(TO_MCU, data)

    def _follow_upstream(self):
        """Wait for the MCU's port to come back, then plug the host's in again."""
        try:
            self._open_upstream(0.0)
        except OSError:
            time.sleep(0.01)
            return
        if self._unplugged_until is None:
            self._plug()

    @staticmethod
    def _read(fd):
        """Bytes available on ``fd``; b'' if none; None if the other end is gone."""
        try:
            data = os.read(fd, 4096)
        except BlockingIOError:
            return b''
        except OSError as exc:
            if exc.errno == errno.EIO:
                return None
            raise
        return data if data else None

    def _feed(self, direction, data):
        d = self._dirs[direction]
        d.pending += data
        while True:
            end = d.pending.find(DELIMITER)
            if end < 0:
                break
            frame = bytes(d.pending[:end + 1])
            del d.pending[:end + 1]
            self._frame(direction, d, frame)
        if len(d.pending) > MAX_PENDING:
            junk = bytes(d.pending)
            d.pending.clear()
            self._frame(direction, d, junk)

    def _frame(self, direction, d, frame):
        d.stats.frames_in += 1
        with self._lock:
            if d.recording:
                d.recorded.append((self.clock(), frame))
            if d.frozen_until is not None:
                if d.hold:
                    d.held.append(frame)
                else:
                    d.stats.frozen_lost += 1
                return
        if d.drop_rate and self._random.random() < d.drop_rate:
            d.stats.dropped += 1
            return
        if d.corrupt_rate:
            frame, changed = corrupt_bytes(frame, d.corrupt_rate, self._random)
            d.stats.bytes_corrupted += changed
        self._write(direction, frame)
        d.stats.frames_out += 1

    def _release_freezes(self, now):
        for direction, d in self._dirs.items():
            with self._lock:
                if d.frozen_until is None or now < d.frozen_until:
                    continue
                held, d.held, d.frozen_until = d.held, [], None
            for frame in held:
                self._write(direction, frame)
                d.stats.held += 1

    def _replay(self, direction, frames):
        d = self._dirs[direction]
        for frame in frames:
            self._write(direction, frame)
            d.stats.replayed += 1

    def _write(self, direction, data):
        fd = self._up if direction == TO_MCU else self._master
        d = self._dirs[direction]
        if fd is None:
            d.stats.bytes_lost += len(data)
            return
        try:
            written = os.write(fd, data)
        except BlockingIOError:
            written = 0
        except OSError as exc:
            if exc.errno != errno.EIO:
                raise
            written = 0
        d.stats.bytes_lost += len(data) - written
