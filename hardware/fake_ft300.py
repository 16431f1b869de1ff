"""Fake devices on real byte pipes, for tests and demos: an FT 300 and an ASCII line sensor.

The fakes sit on the *device* end of a transport and behave like the hardware, faults included:

* :class:`PtyTransport` — a pseudo-terminal; the driver opens the slave path (or a stable symlink to it,
  like ``/dev/serial/by-id``).  ``unplug()`` closes the master (the driver's read fails, as on a USB
  unplug) and removes the link; ``replug()`` makes a new pty and re-points the link.
* :class:`SocketTransport` — a TCP server on 127.0.0.1; the driver opens ``socket://127.0.0.1:PORT``.
* :class:`FaultyLink` — an in-process ``loop://`` cable whose host end (:class:`FaultySerial`) splits reads at
  random and can be unplugged; the driver gets ``link.open`` as its port factory.

:class:`FakeFT300` answers the start-stream write (Modbus FC16 to register 410) with the echo and then
streams frames at ``rate_hz``; the 0xFF jam stops it.  Fault knobs: ``corrupt_fraction`` (one byte of the
frame XORed), ``junk_fraction`` (random bytes, sometimes with fake headers, between frames),
``split_fraction`` (a frame written in pieces with a pause, so reads see partial frames), ``pause()``
(stall), ``reset()`` (power glitch: back to Modbus mode), ``garbage`` (wrong baud rate look-alike).
Every good frame sent is recorded in ``sent`` so tests can check delivery exactly.

Run ``python -m touchreg.hardware.fake_ft300 --help`` to serve one for ``touchreg sensor``.
"""

from __future__ import annotations

import argparse
import errno
import itertools
import os
import socket
import sys
import tempfile
import threading
import time
import tty
from collections.abc import Callable

import numpy as np
import serial

from .modbus import START_STREAM, START_STREAM_REPLY, STREAM_HEADER, encode_stream_frames

__all__ = [
    "PtyTransport",
    "SocketTransport",
    "FaultyLink",
    "FaultySerial",
    "FakeFT300",
    "FakeAsciiDevice",
    "counter_wrench",
    "counter_index",
    "demo_wrench",
    "start_fake_serial",
]


# -- transports (device side) ----------------------------------------------------------------------------
class PtyTransport:
    """Device end of a pseudo-terminal.  ``url`` is the stable link path if given, else the slave path."""

    def __init__(self, link: str | None = None) -> None:
        self.link = link
        self._lock = threading.Lock()
        self.master: int | None = None
        self._slave: int | None = None
        self.slave_path = ""
        self.replug()

    @property
    def url(self) -> str:
        return self.link or self.slave_path

    @property
    def plugged(self) -> bool:
        return self.master is not None

    def replug(self) -> None:
        with self._lock:
            if self.master is not None:
                return
            master, slave = os.openpty()
            tty.setraw(slave)  # no echo, no CR/LF translation before the driver configures the port
            os.set_blocking(master, False)
            self.master, self._slave = master, slave
            self.slave_path = os.ttyname(slave)
            if self.link:
                tmp = f"{self.link}.tmp{os.getpid()}"
                if os.path.lexists(tmp):
                    os.unlink(tmp)
                os.symlink(self.slave_path, tmp)
                os.replace(tmp, self.link)

    def unplug(self) -> None:
        with self._lock:
            if self.master is None:
                return
            if self.link and os.path.lexists(self.link):
                os.unlink(self.link)
            os.close(self.master)  # hangs up every open slave fd: the driver's next read fails
            os.close(self._slave)
            self.master = self._slave = None

    def write(self, data: bytes) -> None:
        """Like a UART with nobody listening: bytes that do not fit are lost."""
        with self._lock:
            if self.master is None:
                return
            try:
                os.write(self.master, data)
            except OSError:
                pass

    def read(self) -> bytes:
        with self._lock:
            if self.master is None:
                return b""
            try:
                return os.read(self.master, 4096)
            except OSError:  # BlockingIOError: nothing sent; EIO: no slave open
                return b""

    def close(self) -> None:
        self.unplug()


class SocketTransport:
    """Device end of ``socket://127.0.0.1:PORT`` (one client at a time, like a serial port)."""

    def __init__(self, port: int = 0, host: str = "127.0.0.1") -> None:
        self.host = host
        self.port = port
        self._lock = threading.Lock()
        self._server: socket.socket | None = None
        self._client: socket.socket | None = None
        self.replug()

    @property
    def url(self) -> str:
        return f"socket://{self.host}:{self.port}"

    @property
    def plugged(self) -> bool:
        return self._server is not None

    def replug(self) -> None:
        with self._lock:
            if self._server is not None:
                return
            srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            srv.bind((self.host, self.port))
            srv.listen(1)
            srv.setblocking(False)
            self.port = srv.getsockname()[1]
            self._server = srv

    def unplug(self) -> None:
        with self._lock:
            for s in (self._server, self._client):  # server first: no reconnect into its backlog
                if s is not None:
                    s.close()
            self._client = self._server = None

    def _accept(self) -> socket.socket | None:
        if self._client is None and self._server is not None:
            try:
                c, _ = self._server.accept()
            except (BlockingIOError, OSError):
                return None
            c.setblocking(False)
            c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._client = c
        return self._client

    def _drop_client(self) -> None:
        if self._client is not None:
            self._client.close()
        self._client = None

    def write(self, data: bytes) -> None:
        with self._lock:
            c = self._accept()
            if c is None:
                return
            try:
                c.sendall(data)
            except BlockingIOError:
                pass
            except OSError:
                self._drop_client()

    def read(self) -> bytes:
        with self._lock:
            c = self._accept()
            if c is None:
                return b""
            try:
                data = c.recv(4096)
            except BlockingIOError:
                return b""
            except OSError:
                self._drop_client()
                return b""
            if not data:  # the driver closed its end
                self._drop_client()
            return data

    def close(self) -> None:
        self.unplug()


class FaultySerial:
    """Host end of a :class:`FaultyLink`: the pyserial calls the drivers use, with split reads and unplugs."""

    def __init__(self, link: FaultyLink, timeout: float) -> None:
        self._link = link
        self._loop = serial.serial_for_url("loop://", timeout=timeout)
        self._pending = bytearray()
        self.dead = False
        self.is_open = True
        self.portstr = "fault://"

    def _check(self, what: str) -> None:
        if self.dead:
            raise serial.SerialException(f"{what} failed: device disconnected (injected fault)")
        if not self.is_open:
            raise serial.PortNotOpenError()

    @property
    def timeout(self) -> float | None:
        return self._loop.timeout

    @timeout.setter
    def timeout(self, value: float | None) -> None:
        self._loop.timeout = value

    @property
    def in_waiting(self) -> int:
        self._check("in_waiting")
        return len(self._pending) + self._loop.in_waiting

    def read(self, size: int = 1) -> bytes:
        self._check("read")
        if not self._pending:
            self._pending += self._loop.read(1)  # blocks up to timeout, like a port
            self._pending += self._loop.read(self._loop.in_waiting)
            self._check("read")
        n = min(size, len(self._pending))
        if n > 1 and self._link.split_reads:
            n = int(self._link.rng.integers(1, n + 1))
        out = bytes(self._pending[:n])
        del self._pending[:n]
        return out

    def write(self, data: bytes) -> int:
        self._check("write")
        self._link._from_host(bytes(data))
        return len(data)

    def flush(self) -> None:
        self._check("flush")

    def reset_input_buffer(self) -> None:
        self._pending.clear()
        self._loop.reset_input_buffer()

    def close(self) -> None:
        self.is_open = False

    def _device_write(self, data: bytes) -> None:
        if not self.dead:
            self._loop.write(data)


class FaultyLink:
    """A ``loop://`` cable with fault injection; the device side has the transport API of the fakes."""

    url = "fault://"

    def __init__(self, split_reads: bool = True, seed: int = 0, timeout: float = 0.05) -> None:
        self.split_reads = split_reads
        self.rng = np.random.default_rng(seed)
        self.timeout = timeout
        self._lock = threading.Lock()
        self._host_bytes = bytearray()
        self._port: FaultySerial | None = None
        self.plugged = True
        self.opens = 0

    def open(self) -> FaultySerial:
        """The driver's port factory: a fresh host end, or the 'no such device' error while unplugged."""
        with self._lock:
            if not self.plugged:
                raise serial.SerialException(errno.ENOENT, "could not open port fault://: [Errno 2] No such "
                                             "file or directory: 'fault://'")
            self._port = FaultySerial(self, self.timeout)
            self.opens += 1
            return self._port

    def _from_host(self, data: bytes) -> None:
        with self._lock:
            self._host_bytes += data

    def write(self, data: bytes) -> None:
        with self._lock:
            port = self._port
        if self.plugged and port is not None:
            port._device_write(data)

    def read(self) -> bytes:
        with self._lock:
            data = bytes(self._host_bytes)
            self._host_bytes.clear()
            return data

    def unplug(self) -> None:
        with self._lock:
            self.plugged = False
            if self._port is not None:
                self._port.dead = True
            self._port = None

    def replug(self) -> None:
        with self._lock:
            self.plugged = True

    def close(self) -> None:
        self.unplug()


# -- signals -------------------------------------------------------------------------------------------------
def counter_wrench(i: int, t: float) -> np.ndarray:
    """Frame ``i`` carries its own index (fx + 200·fy in 0.01 N counts), so tests can check order and loss."""
    return np.array([(i % 20000) / 100.0, (i // 20000) / 100.0, 1.0, 0.0, 0.0, 0.0])


def counter_index(values: np.ndarray) -> np.ndarray:
    """Inverse of :func:`counter_wrench` for (k,6) decoded values."""
    v = np.atleast_2d(values)
    return (np.rint(v[:, 0] * 100).astype(int) + 20000 * np.rint(v[:, 1] * 100).astype(int))


def demo_wrench(rng: np.random.Generator) -> Callable[[int, float], np.ndarray]:
    """Tool weight + noise + a press of up to 8 N along +z every 4 s (torques from a 0.15 m probe)."""
    def f(i: int, t: float) -> np.ndarray:
        phase = t % 4.0
        press = 8.0 * np.sin(np.pi * (phase - 2.0)) ** 2 if 2.0 <= phase < 3.0 else 0.0
        force = np.array([0.3, -0.2, 2.0 + press]) + rng.normal(0.0, 0.05, 3)
        torque = np.cross([0.0, 0.0, -0.15], force) + rng.normal(0.0, 0.002, 3)
        return np.concatenate([force, torque])
    return f


# -- devices --------------------------------------------------------------------------------
class _FakeDevice:
    """A device thread ticking at ``rate_hz`` on a transport."""

    def __init__(self, transport: str | PtyTransport | SocketTransport | FaultyLink, rate_hz: float,
                 seed: int, link: str | None) -> None:
        if transport == "pty":
            transport = PtyTransport(link)
        elif transport == "socket":
            transport = SocketTransport()
        self.transport = transport
        self.rate_hz = float(rate_hz)
        self.rng = np.random.default_rng(seed)
        self._stop = threading.Event()
        self._paused = threading.Event()
        self._thread: threading.Thread | None = None
        self.t0 = time.monotonic()
        self.index = 0

    @property
    def url(self) -> str:
        return self.transport.url

    def start(self) -> _FakeDevice:
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=type(self).__name__, daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        self.transport.close()

    def __enter__(self) -> _FakeDevice:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def pause(self) -> None:
        """Stop sending (a stall) but keep the port open."""
        self._paused.set()

    def resume(self) -> None:
        self._paused.clear()

    def unplug(self) -> None:
        self.transport.unplug()

    def replug(self) -> None:
        self.transport.replug()

    def _tick(self, t: float) -> None:
        raise NotImplementedError

    def _write(self, data: bytes, split: bool) -> None:
        if split and len(data) > 1:
            cut = sorted(self.rng.choice(np.arange(1, len(data)), size=min(2, len(data) - 1), replace=False))
            for a, b in itertools.pairwise([0, *cut, len(data)]):
                self.transport.write(data[a:b])
                time.sleep(0.001)  # the reader sees the frame in pieces
        else:
            self.transport.write(data)

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if now < next_t:
                self._stop.wait(next_t - now)
                continue
            # no bursts after a hiccup
            next_t = next_t + period if now - next_t < 5 * period else now + period
            try:
                self._tick(now - self.t0)
            except Exception as exc:  # noqa: BLE001 - a fake must not die silently in a test
                print(f"{type(self).__name__}: {exc!r}", file=sys.stderr)


class FakeFT300(_FakeDevice):
    """A Robotiq FT 300 look-alike (see module docstring)."""

    def __init__(self, transport: str | PtyTransport | SocketTransport | FaultyLink = "pty", *,
                 rate_hz: float = 100.0, signal: str | Callable[[int, float], np.ndarray] = "demo",
                 corrupt_fraction: float = 0.0, junk_fraction: float = 0.0, split_fraction: float = 0.0,
                 streaming: bool = False, seed: int = 0, link: str | None = None) -> None:
        super().__init__(transport, rate_hz, seed, link)
        if signal == "demo":
            signal = demo_wrench(np.random.default_rng(seed + 1))
        elif signal == "counter":
            signal = counter_wrench
        self.signal: Callable[[int, float], np.ndarray] = signal  # type: ignore[assignment]
        self.corrupt_fraction = corrupt_fraction
        self.junk_fraction = junk_fraction
        self.split_fraction = split_fraction
        self.streaming = streaming
        self.garbage = False  # True: emit random bytes, as a port at the wrong baud rate would show
        self._rx = bytearray()
        self.sent: list[tuple[int, np.ndarray]] = []  # (index, values as encoded) of every good frame
        self.n_corrupt = 0
        self.n_junk = 0
        self.starts = 0
        self.jams = 0

    def reset(self) -> None:
        """Power glitch: the sensor comes back in Modbus mode and waits for the start command."""
        self.streaming = False

    def _handle_rx(self) -> None:
        self._rx += self.transport.read()
        rx = self._rx
        if self.streaming:
            if b"\xff" * 8 in rx:  # the jam
                self.streaming = False
                self.jams += 1
                rx.clear()
        else:
            i = rx.find(START_STREAM)
            if i >= 0:
                del rx[:i + len(START_STREAM)]
                self.transport.write(START_STREAM_REPLY)
                self.streaming = True
                self.starts += 1
        del rx[:-64]

    def _tick(self, t: float) -> None:
        self._handle_rx()
        if not self.streaming or self._paused.is_set() or not self.transport.plugged:
            return
        rng = self.rng
        if self.garbage:
            self.transport.write(rng.integers(0, 256, 16, dtype=np.uint8).tobytes())
            return
        i = self.index
        self.index += 1
        values = np.asarray(self.signal(i, t), dtype=float)
        frame = bytearray(encode_stream_frames(values))
        data = bytearray()
        if rng.random() < self.junk_fraction:
            junk = rng.integers(0, 256, int(rng.integers(1, 21)), dtype=np.uint8).tobytes()
            if rng.random() < 0.5:
                junk = junk[: len(junk) // 2] + STREAM_HEADER + junk[len(junk) // 2:]  # a false header
            data += junk
            self.n_junk += 1
        if rng.random() < self.corrupt_fraction:
            frame[int(rng.integers(0, 16))] ^= int(rng.integers(1, 256))
            self.n_corrupt += 1
        else:
            decoded = np.frombuffer(bytes(frame[2:14]), "<i2") / np.array([100.0] * 3 + [1000.0] * 3)
            self.sent.append((i, decoded))
        data += frame
        self._write(bytes(data), rng.random() < self.split_fraction)


class FakeAsciiDevice(_FakeDevice):
    """A DIY load cell printing lines: six numbers (``six=True``) or one, with banners, junk and cut lines."""

    def __init__(self, transport: str | PtyTransport | SocketTransport | FaultyLink = "pty", *,
                 rate_hz: float = 50.0, signal: str | Callable[[int, float], np.ndarray] = "demo",
                 six: bool = True, checksum: bool = False, junk_fraction: float = 0.0,
                 partial_fraction: float = 0.0, corrupt_fraction: float = 0.0, banner: str = "App Init",
                 seed: int = 0, link: str | None = None) -> None:
        super().__init__(transport, rate_hz, seed, link)
        if signal == "demo":
            signal = demo_wrench(np.random.default_rng(seed + 1))
        elif signal == "counter":
            signal = lambda i, t: np.array([float(i), 0.0, 1.0, 0.0, 0.0, 0.0])  # noqa: E731
        self.signal = signal  # type: ignore[assignment]
        self.six = six
        self.checksum = checksum
        self.junk_fraction = junk_fraction
        self.partial_fraction = partial_fraction
        self.corrupt_fraction = corrupt_fraction
        self.banner = banner
        self._banner_due = True
        self._merged = False
        self.sent: list[tuple[int, np.ndarray]] = []
        self.n_junk = self.n_partial = self.n_corrupt = 0

    def replug(self) -> None:
        super().replug()
        self._banner_due = True  # an Arduino resets when the port opens

    def format_line(self, values: np.ndarray) -> str:
        body = ",".join(f"{v:.4f}" for v in values) if self.six else f"{values[2]:.4f}"
        if self.checksum:
            x = 0
            for ch in body.encode():
                x ^= ch
            body += f"*{x:02X}"
        return body

    def _tick(self, t: float) -> None:
        self.transport.read()  # a load cell ignores what it is sent
        if self._paused.is_set() or not self.transport.plugged:
            return
        rng = self.rng
        out = ""
        if self._banner_due:
            out += f"{self.banner}\r\n"
            self._banner_due = False
        if rng.random() < self.junk_fraction:
            out += "Tare complete\r\n" if rng.random() < 0.5 else "HX711 ready; calibration 1.0\r\n"
            self.n_junk += 1
        i = self.index
        self.index += 1
        values = np.asarray(self.signal(i, t), dtype=float)
        line = self.format_line(values)
        if rng.random() < self.partial_fraction:
            # A cut line (no terminator): it merges with the next one, so both are lost.
            self._write((out + line[: max(1, len(line) // 2)]).encode(), False)
            self.n_partial += 1
            self._merged = True
            return
        merged = self._merged and not out  # a cut line merges with whatever text comes next
        self._merged = False
        if merged:
            pass
        elif self.checksum and rng.random() < self.corrupt_fraction:
            pos = int(rng.integers(0, len(line) - 3))
            line = line[:pos] + ("7" if line[pos] != "7" else "3") + line[pos + 1:]
            self.n_corrupt += 1
        else:
            parsed = values if self.six else values[2] * np.array([0, 0, 1, 0, 0, 0.0])
            self.sent.append((i, np.round(parsed, 4)))
        out += line + "\r\n"
        self._write(out.encode(), False)


def start_fake_serial(kind: str) -> FakeFT300 | FakeAsciiDevice:
    """Start a fake ``robotiq`` (FT 300) or ``ascii`` device on a pseudo-terminal; its ``url`` is the port to
    open (see :func:`touchreg.hardware.fakes.start_fake`)."""
    link = os.path.join(tempfile.gettempdir(), f"touchreg-fake-{kind}-{os.getpid()}")
    dev = FakeFT300(PtyTransport(link)) if kind == "robotiq" else FakeAsciiDevice(PtyTransport(link))
    return dev.start()  # type: ignore[return-value]


def main(argv: list[str] | None = None) -> int:
    """Serve a fake device until Ctrl-C, printing the URL to give ``touchreg sensor``."""
    ap = argparse.ArgumentParser(prog="python -m touchreg.hardware.fake_ft300", description=main.__doc__)
    ap.add_argument("--ascii", action="store_true", help="an ASCII line sensor instead of an FT 300")
    ap.add_argument("--socket", action="store_true", help="serve socket://127.0.0.1:PORT instead of a pty")
    ap.add_argument("--link", default=None, help="pty: a stable symlink path (default: a temp path)")
    ap.add_argument("--rate", type=float, default=100.0, help="frames per second (default 100)")
    ap.add_argument("--corrupt", type=float, default=0.0, help="fraction of corrupted frames")
    ap.add_argument("--junk", type=float, default=0.0, help="fraction of frames preceded by junk bytes")
    args = ap.parse_args(argv)
    if args.socket:
        transport: PtyTransport | SocketTransport = SocketTransport()
    else:
        transport = PtyTransport(args.link or os.path.join(tempfile.gettempdir(), f"ttyFAKE{os.getpid()}"))
    if args.ascii:
        dev: _FakeDevice = FakeAsciiDevice(transport, rate_hz=args.rate, junk_fraction=args.junk)
        kind = "ascii"
    else:
        dev = FakeFT300(transport, rate_hz=args.rate, corrupt_fraction=args.corrupt, junk_fraction=args.junk)
        kind = "robotiq"
    dev.start()
    print(f"fake {kind} device at {dev.url}\n  try: touchreg sensor {kind}:{dev.url}\n  Ctrl-C to stop",
          flush=True)
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        dev.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
