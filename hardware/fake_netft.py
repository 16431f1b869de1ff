"""A fake ATI Net F/T on loopback: the RDT protocol over UDP plus ``/netftapi2.xml`` over HTTP.

The fake answers the 8-byte requests (start real-time / buffered, stop, bias) from any client on its UDP port
and streams 36-byte records to the client that sent the last start request, at ``rate_hz`` records per
second (``records_per_packet`` per datagram in buffered mode).  Counts are the signal (N, N·m) in
``force_unit`` / ``torque_unit`` times counts-per-unit, rounded.  A tiny HTTP server serves the
configuration (``cfgcpf``, ``cfgcpt``, ``scfgfu``, ``scfgtu``, ``comrdtrate``) as the real device's web
server does.

Signals: ``"demo"`` (tool weight, noise and a press every 4 s), ``"counter"`` (fx carries the record index,
for exact delivery checks), a constant (6,) array, any callable ``(i, t) -> (6,)`` in N / N·m, or
:func:`world_signal` (the contact force of a :class:`~touchreg.hardware.sim.SimulatedWorld`).

Fault knobs (per datagram): ``loss_fraction`` (never sent), ``duplicate_fraction`` (sent twice),
``reorder_fraction`` (held back and sent after the next one), ``garbage_fraction`` (an extra datagram of
random bytes, random length), ``status`` (the status word of every record), ``pause()`` (silence: nothing
sent, requests still read), ``forget()`` (the device drops its client, as after a reboot: it streams again
only after a new start request), ``restart_sequence()`` (the RDT count starts again at 1).

Run ``python -m touchreg.hardware.fake_netft`` to serve one for ``touchreg sensor``.
"""

from __future__ import annotations

import argparse
import http.server
import select
import socket
import sys
import threading
import time
from collections.abc import Callable

import numpy as np

from .netft import RECORD_SIZE, NetFTCalibration, RDTCommand, pack_records, unpack_request

__all__ = ["FakeNetFT", "world_signal", "counter_signal", "counter_index", "netftapi2_xml"]


def counter_signal(i: int, t: float) -> np.ndarray:
    """Record ``i`` carries its own index in fx (N), so tests can check order and loss exactly."""
    return np.array([float(i), 0.0, 1.0, 0.0, 0.0, 0.0])


def counter_index(values: np.ndarray) -> np.ndarray:
    return np.rint(np.atleast_2d(values)[:, 0]).astype(int)


def _demo_signal(rng: np.random.Generator) -> Callable[[int, float], np.ndarray]:
    def f(i: int, t: float) -> np.ndarray:
        phase = t % 4.0
        press = 8.0 * np.sin(np.pi * (phase - 2.0)) ** 2 if 2.0 <= phase < 3.0 else 0.0
        force = np.array([0.3, -0.2, 2.0 + press]) + rng.normal(0.0, 0.05, 3)
        torque = np.cross([0.0, 0.0, -0.15], force) + rng.normal(0.0, 0.002, 3)
        return np.concatenate([force, torque])
    return f


def world_signal(world) -> Callable[[int, float], np.ndarray]:
    """The spring force of a :class:`~touchreg.hardware.sim.SimulatedWorld` at its arm's true tip (robot frame,
    N; torques from the simulated probe length), read at the moment each record is sent."""
    lever = np.array([0.0, 0.0, -world.sensor_config.probe_length_m])

    def f(i: int, t: float) -> np.ndarray:
        with world._lock:
            force = world.contact_force(world.arm.true_tip_position())[0]
        return np.concatenate([force, np.cross(lever, force)])
    return f


def netftapi2_xml(cpf: float, cpt: float, force_unit: str = "N", torque_unit: str = "N-m",
                  rdt_rate: float = 1000.0) -> str:
    """A configuration document with the fields the driver reads (the real one has many more)."""
    return (f"<?xml version=\"1.0\" encoding=\"utf-8\"?>\n<netft>\n<setcfgsel>0</setcfgsel>\n"
            f"<cfgnam>touchreg fake</cfgnam>\n<cfgcpf>{cpf:g}</cfgcpf>\n<cfgcpt>{cpt:g}</cfgcpt>\n"
            f"<scfgfu>{force_unit}</scfgfu>\n<scfgtu>{torque_unit}</scfgtu>\n"
            f"<comrdtrate>{rdt_rate:g}</comrdtrate>\n<runstat>0</runstat>\n</netft>\n")


class FakeNetFT:
    """See the module docstring.  ``spec`` is the string to give ``touchreg sensor`` / ``--ft``."""

    def __init__(self, *, signal: str | np.ndarray | Callable[[int, float], np.ndarray] = "demo",
                 rate_hz: float = 500.0, records_per_packet: int = 4, cpf: float = 1_000_000.0,
                 cpt: float = 1_000_000.0, force_unit: str = "N", torque_unit: str = "N-m", http: bool = True,
                 loss_fraction: float = 0.0, duplicate_fraction: float = 0.0, reorder_fraction: float = 0.0,
                 garbage_fraction: float = 0.0, status: int = 0, ft_step: int = 7, host: str = "127.0.0.1",
                 seed: int = 0) -> None:
        if isinstance(signal, str):
            if signal == "demo":
                signal = _demo_signal(np.random.default_rng(seed + 1))
            elif signal == "counter":
                signal = counter_signal
            else:
                raise ValueError(f"unknown signal {signal!r}")
        elif not callable(signal):
            const = np.asarray(signal, dtype=float).reshape(6).copy()
            signal = lambda i, t: const  # noqa: E731
        self.signal: Callable[[int, float], np.ndarray] = signal
        self.rate_hz = float(rate_hz)
        self.records_per_packet = int(records_per_packet)
        self.cpf, self.cpt = float(cpf), float(cpt)
        self.force_unit, self.torque_unit = force_unit, torque_unit
        # N, N·m per count, as the driver should decode them (the signal is in N and N·m)
        self._per_count = NetFTCalibration(self.cpf, self.cpt, force_unit, torque_unit).scale()
        self.loss_fraction = loss_fraction
        self.duplicate_fraction = duplicate_fraction
        self.reorder_fraction = reorder_fraction
        self.garbage_fraction = garbage_fraction
        self.status = int(status)
        self.ft_step = int(ft_step)
        self.rng = np.random.default_rng(seed)
        self.host = host
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((host, 0))
        self._sock.setblocking(False)
        self.port = self._sock.getsockname()[1]
        self.serve_config = True  # False: the web server answers 404 (not a Net F/T, old firmware)
        self._http: http.server.ThreadingHTTPServer | None = None
        self._http_thread: threading.Thread | None = None
        if http:
            self._http = self._make_http()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._paused = threading.Event()
        self._thread: threading.Thread | None = None
        self.client: tuple[str, int] | None = None
        self.streaming = False
        self.buffered = False
        self._remaining: int | None = None
        self.rdt_sequence = 0  # of the last record sent
        self.ft_sequence = 0
        self.index = 0  # signal sample index
        self.bias_counts = np.zeros(6, dtype=np.int64)
        self._held: bytes | None = None
        self.t0 = time.monotonic()
        # bookkeeping for tests
        self.sent: dict[int, np.ndarray] = {}  # rdt_sequence -> values (N, N·m) as encoded, every record sent
        self.dropped: list[int] = []  # rdt_sequence of records never sent (loss)
        self.n_duplicated = self.n_reordered = self.n_garbage = 0
        self.starts = self.stops = self.biases = self.bad_requests = 0

    # -- addresses -----------------------------------------------------------------------------------------
    @property
    def http_port(self) -> int | None:
        return None if self._http is None else self._http.server_address[1]

    @property
    def address(self) -> str:
        """``127.0.0.1:PORT``, the UDP address."""
        return f"{self.host}:{self.port}"

    @property
    def url(self) -> str:
        """What follows ``netft:`` in a spec: ``127.0.0.1:PORT?http=HTTPPORT`` (or with the counts when there is
        no HTTP server), as ``url`` of the other fakes is what follows ``robotiq:``."""
        if self._http is not None:
            return f"{self.address}?http={self.http_port}"
        def num(x: float) -> str:  # no exponent: '+' would read as a space in a query
            return str(int(x)) if float(x).is_integer() else repr(float(x))
        return f"{self.address}?cpf={num(self.cpf)}&cpt={num(self.cpt)}&fu={self.force_unit}&tu={self.torque_unit}"

    @property
    def spec(self) -> str:
        return f"netft:{self.url}"

    def _make_http(self) -> http.server.ThreadingHTTPServer:
        fake = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_GET(self) -> None:  # noqa: N802 - http.server's name
                if self.path.split("?")[0] != "/netftapi2.xml" or not fake.serve_config:
                    self.send_error(404)
                    return
                body = netftapi2_xml(fake.cpf, fake.cpt, fake.force_unit, fake.torque_unit, fake.rate_hz).encode()
                self.send_response(200)
                self.send_header("Content-Type", "text/xml")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, *args: object) -> None:
                pass

        return http.server.ThreadingHTTPServer((self.host, 0), Handler)

    # -- lifecycle -----------------------------------------------------------------------------------------
    def start(self) -> FakeNetFT:
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="FakeNetFT", daemon=True)
        self._thread.start()
        if self._http is not None:
            self._http_thread = threading.Thread(target=self._http.serve_forever, kwargs={"poll_interval": 0.1},
                                                 name="FakeNetFT http", daemon=True)
            self._http_thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        if self._http is not None:
            self._http.shutdown()
            self._http.server_close()
        self._sock.close()

    def __enter__(self) -> FakeNetFT:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- faults --------------------------------------------------------------------------------------------
    def pause(self) -> None:
        """Silence (a stall): nothing is sent; requests are still read."""
        self._paused.set()

    def resume(self) -> None:
        self._paused.clear()

    def forget(self) -> None:
        """The device loses its client (reboot, another program's stop): it waits for a new start request."""
        with self._lock:
            self.streaming = False
            self.client = None

    def restart_sequence(self) -> None:
        """The RDT count starts again at 1 (as after a reboot)."""
        with self._lock:
            self.rdt_sequence = 0

    # -- device ---------------------------------------------------------------------------------------------
    def _handle_requests(self) -> None:
        while True:
            try:
                data, addr = self._sock.recvfrom(2048)
            except (BlockingIOError, OSError):
                return
            try:
                cmd, count = unpack_request(data)
            except ValueError:
                self.bad_requests += 1
                continue
            with self._lock:
                if cmd in (RDTCommand.START_REALTIME, RDTCommand.START_BUFFERED):
                    self.client, self.streaming = addr, True
                    self.buffered = cmd == RDTCommand.START_BUFFERED
                    self._remaining = count or None
                    self.starts += 1
                elif cmd == RDTCommand.STOP:
                    self.streaming = False
                    self.stops += 1
                elif cmd == RDTCommand.SET_BIAS:
                    self.bias_counts = self._counts(self.signal(self.index, time.monotonic() - self.t0))
                    self.biases += 1
                else:
                    self.bad_requests += 1

    def _counts(self, values: np.ndarray) -> np.ndarray:
        v = np.asarray(values, dtype=float).reshape(6)
        return np.rint(v / self._per_count).astype(np.int64)

    def _send(self, data: bytes) -> None:
        try:
            self._sock.sendto(data, self.client)  # type: ignore[arg-type]
        except OSError:
            pass  # nobody listens (the client went away): UDP does not care

    def _tick(self, t: float) -> None:
        """One datagram's worth of records (one in real-time mode)."""
        with self._lock:
            if not self.streaming or self.client is None or self._paused.is_set():
                return
            k = self.records_per_packet if self.buffered else 1
            if self._remaining is not None:
                k = min(k, self._remaining)
            seqs, fts, counts = [], [], []
            for _ in range(k):
                self.rdt_sequence = (self.rdt_sequence + 1) % (1 << 32)
                self.ft_sequence = (self.ft_sequence + self.ft_step) % (1 << 32)
                c = self._counts(self.signal(self.index, t)) - self.bias_counts
                self.index += 1
                seqs.append(self.rdt_sequence)
                fts.append(self.ft_sequence)
                counts.append(c)
            if self._remaining is not None:
                self._remaining -= k
                if self._remaining <= 0:
                    self.streaming = False
            data = pack_records(seqs, fts, [self.status] * k, np.array(counts))
        rng = self.rng
        if rng.random() < self.garbage_fraction:
            n = int(rng.integers(1, 100))
            if n % RECORD_SIZE == 0:
                n += 1
            self._send(rng.integers(0, 256, n, dtype=np.uint8).tobytes())
            self.n_garbage += 1
        if rng.random() < self.loss_fraction:
            self.dropped.extend(seqs)
            return
        for s, c in zip(seqs, counts, strict=True):
            self.sent[s] = c * self._per_count
        if self._held is not None:  # the reordered one goes out after this one
            held, self._held = self._held, None
            self._send(data)
            self._send(held)
            self.n_reordered += 1  # counted once delivered late (one still held when sending stops never arrives)
            return
        if rng.random() < self.reorder_fraction:
            self._held = data
            return
        self._send(data)
        if rng.random() < self.duplicate_fraction:
            self._send(data)
            self.n_duplicated += 1

    def _run(self) -> None:
        period = (self.records_per_packet if self.records_per_packet > 1 else 1) / self.rate_hz
        next_t = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            wait = next_t - now
            if wait > 0:
                try:
                    select.select([self._sock], [], [], wait)
                except (OSError, ValueError):
                    return
                self._handle_requests()
                continue
            self._handle_requests()
            # packet period follows the mode: one record per datagram in real time
            p = period if self.buffered else 1.0 / self.rate_hz
            next_t = next_t + p if now - next_t < 5 * p else now + p  # no bursts after a hiccup
            try:
                self._tick(now - self.t0)
            except Exception as exc:  # noqa: BLE001 - a fake must not die silently in a test
                print(f"FakeNetFT: {exc!r}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    """Serve a fake Net F/T on 127.0.0.1 until Ctrl-C, printing the spec to give ``touchreg sensor``."""
    ap = argparse.ArgumentParser(prog="python -m touchreg.hardware.fake_netft", description=main.__doc__)
    ap.add_argument("--rate", type=float, default=500.0, help="records per second (default 500)")
    ap.add_argument("--loss", type=float, default=0.0, help="fraction of datagrams lost")
    ap.add_argument("--duplicate", type=float, default=0.0, help="fraction of datagrams sent twice")
    ap.add_argument("--reorder", type=float, default=0.0, help="fraction of datagrams delivered late")
    ap.add_argument("--garbage", type=float, default=0.0, help="fraction of datagrams followed by junk")
    args = ap.parse_args(argv)
    dev = FakeNetFT(rate_hz=args.rate, loss_fraction=args.loss, duplicate_fraction=args.duplicate,
                    reorder_fraction=args.reorder, garbage_fraction=args.garbage).start()
    print(f"fake Net F/T at {dev.address} (configuration on http://{dev.host}:{dev.http_port}/netftapi2.xml)\n"
          f"  try: touchreg sensor {dev.spec}\n  Ctrl-C to stop", flush=True)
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
