"""ATI Net F/T (and Axia, same protocol) over UDP: the RDT ("raw data transfer") stream.

Protocol (all fields big-endian, UDP port 49152):

* request, 8 bytes: ``uint16 0x1234``, ``uint16 command``, ``uint32 sample_count`` — command 0 stops the
  stream, 2 starts real-time streaming (one record per datagram), 3 buffered streaming (several records per
  datagram), 0x42 sets the device's own bias; ``sample_count`` 0 streams until stopped;
* record, 36 bytes: ``uint32 rdt_sequence`` (counts datagrams/records sent), ``uint32 ft_sequence`` (the
  sensor's internal sample counter), ``uint32 status`` (0 = healthy; any set bit is a sensor, calibration or
  board fault — the Net F/T manual lists the bits), then Fx Fy Fz Tx Ty Tz as ``int32`` counts.
  A datagram holds one or more records.

Counts -> units: divide by counts-per-force / counts-per-torque (``cfgcpf`` / ``cfgcpt``) and convert the
configured units (``scfgfu`` / ``scfgtu``) to N and N·m (the units of :class:`~touchreg.hardware.wrench.Wrench`).
The device serves them at ``http://HOST/netftapi2.xml``; ``cpf=``/``cpt=`` in the spec skip that request.

UDP loses, duplicates and reorders datagrams.  The driver keeps the newest accepted ``rdt_sequence``: a
record one or more ahead (up to ``max_jump``) is accepted and the gap counted as lost; a record at or behind
it is a duplicate or a late (reordered) one and is dropped, so the buffer stays in time order.  A record far
out of that window is garbage or a device that restarted its count: it is accepted only when the next
record confirms it (two consistent records), or after every (re)start request.

States: ``CONNECTING`` (start sent, no record yet), ``STREAMING``, ``STALLED`` (no record within
``stall_timeout``: the driver re-sends the start request every ``restart_interval`` — a sensor that rebooted
or lost its client resumes), ``DISCONNECTED`` (the host refuses UDP or is unreachable; retried the same
way), ``ERROR`` (records arrive with a non-zero status word: they are counted and, by default, not
delivered — a contact detector fed from them sees the gap and aborts as on stale data), ``STOPPED``.
"""

from __future__ import annotations

import dataclasses
import enum
import errno
import math
import socket
import struct
import threading
import urllib.error
import urllib.parse
import urllib.request
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from .errors import ErrorKind, HardwareError
from .wrench import REAL_CLOCK, BufferedSensor, Clock, SensorState

__all__ = [
    "RDT_PORT",
    "RDT_HEADER",
    "RECORD_SIZE",
    "RDT_RECORD_DTYPE",
    "RDTCommand",
    "RDTRecords",
    "pack_request",
    "unpack_request",
    "pack_records",
    "unpack_records",
    "NetFTCalibration",
    "FORCE_UNITS",
    "TORQUE_UNITS",
    "parse_netft_xml",
    "fetch_calibration",
    "NetFTSpec",
    "parse_netft_spec",
    "status_bits",
    "NetFT",
]

RDT_PORT = 49152
RDT_HEADER = 0x1234
RECORD_SIZE = 36
_REQUEST = struct.Struct(">HHI")
RDT_RECORD_DTYPE = np.dtype([("rdt_sequence", ">u4"), ("ft_sequence", ">u4"), ("status", ">u4"),
                             ("counts", ">i4", (6,))])
assert RDT_RECORD_DTYPE.itemsize == RECORD_SIZE
_SEQ_MOD = 1 << 32


class RDTCommand(enum.IntEnum):
    STOP = 0x0000
    START_REALTIME = 0x0002
    START_BUFFERED = 0x0003
    SET_BIAS = 0x0042


def pack_request(command: int, sample_count: int = 0) -> bytes:
    """The 8-byte RDT request: header 0x1234, command, sample count (0 = until stopped)."""
    if not 0 <= int(sample_count) < _SEQ_MOD:
        raise ValueError(f"sample count must fit in uint32, not {sample_count}")
    return _REQUEST.pack(RDT_HEADER, int(command), int(sample_count))


def unpack_request(data: bytes) -> tuple[int, int]:
    """(command, sample_count) of an 8-byte request; ValueError on a wrong size or header."""
    if len(data) != _REQUEST.size:
        raise ValueError(f"RDT request must be {_REQUEST.size} bytes, not {len(data)}")
    header, command, count = _REQUEST.unpack(data)
    if header != RDT_HEADER:
        raise ValueError(f"bad RDT header 0x{header:04X}")
    return command, count


class RDTRecords(NamedTuple):
    rdt_sequence: np.ndarray  # (k,) uint32
    ft_sequence: np.ndarray  # (k,) uint32
    status: np.ndarray  # (k,) uint32
    counts: np.ndarray  # (k, 6) int64: Fx Fy Fz Tx Ty Tz


def pack_records(rdt_sequence: Sequence[int], ft_sequence: Sequence[int], status: Sequence[int],
                 counts: np.ndarray) -> bytes:
    """Records as the device sends them (the fake uses this; one datagram)."""
    counts = np.atleast_2d(np.asarray(counts, dtype=np.int64))
    rec = np.zeros(len(counts), RDT_RECORD_DTYPE)
    rec["rdt_sequence"] = np.asarray(rdt_sequence, dtype=np.uint64) % _SEQ_MOD
    rec["ft_sequence"] = np.asarray(ft_sequence, dtype=np.uint64) % _SEQ_MOD
    rec["status"] = np.asarray(status, dtype=np.uint64) % _SEQ_MOD
    rec["counts"] = np.clip(counts, -(1 << 31), (1 << 31) - 1)
    return rec.tobytes()


def unpack_records(data: bytes) -> RDTRecords:
    """Decode a datagram of one or more 36-byte records; ValueError if its size is not a multiple of 36."""
    if not data or len(data) % RECORD_SIZE:
        raise ValueError(f"a datagram of {len(data)} bytes is not a whole number of {RECORD_SIZE}-byte RDT records")
    rec = np.frombuffer(data, RDT_RECORD_DTYPE)
    return RDTRecords(rec["rdt_sequence"].astype(np.uint32), rec["ft_sequence"].astype(np.uint32),
                      rec["status"].astype(np.uint32), rec["counts"].astype(np.int64))


def status_bits(status: int) -> list[int]:
    """Indices of the set bits of a status word (for the message)."""
    return [b for b in range(31, -1, -1) if status >> b & 1]


# -- counts per unit ---------------------------------------------------------------------------------------
# Force units the Net F/T configuration offers, in newtons; torque units in newton-metres.  Keys are
# lower-case with separators removed ("N-m", "N·m", "Nm" -> "nm").
FORCE_UNITS = {"n": 1.0, "kn": 1000.0, "lbf": 4.4482216152605, "klbf": 4448.2216152605, "kgf": 9.80665,
               "gf": 0.00980665}
TORQUE_UNITS = {"nm": 1.0, "nmm": 1e-3, "knm": 1000.0, "lbfin": 0.1129848290276167, "lbfft": 1.3558179483314004,
                "klbfin": 112.9848290276167, "kgfcm": 0.0980665, "kgfm": 9.80665, "gfcm": 9.80665e-5}


def _unit_key(unit: str) -> str:
    return "".join(ch for ch in unit.strip().lower() if ch.isalnum())


@dataclasses.dataclass(frozen=True)
class NetFTCalibration:
    """Counts per force / torque unit and those units (``cfgcpf``, ``cfgcpt``, ``scfgfu``, ``scfgtu``)."""

    counts_per_force: float
    counts_per_torque: float
    force_unit: str = "N"
    torque_unit: str = "N-m"
    rdt_rate: float | None = None  # records per second (``comrdtrate``), if known
    source: str = "flags"

    def __post_init__(self) -> None:
        for name in ("counts_per_force", "counts_per_torque"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, not {v!r}")
        if _unit_key(self.force_unit) not in FORCE_UNITS:
            raise ValueError(f"unknown force unit {self.force_unit!r} (known: N, kN, lbf, klbf, kgf, gf)")
        if _unit_key(self.torque_unit) not in TORQUE_UNITS:
            raise ValueError(f"unknown torque unit {self.torque_unit!r} (known: N-m, N-mm, kN-m, lbf-in, lbf-ft, "
                             f"klbf-in, kgf-cm, kgf-m, gf-cm)")

    def scale(self) -> np.ndarray:
        """(6,) factors: counts x scale = [N, N, N, N·m, N·m, N·m]."""
        f = FORCE_UNITS[_unit_key(self.force_unit)] / self.counts_per_force
        t = TORQUE_UNITS[_unit_key(self.torque_unit)] / self.counts_per_torque
        return np.array([f, f, f, t, t, t])


def parse_netft_xml(text: str | bytes, source: str = "netftapi2.xml") -> NetFTCalibration:
    """Counts per unit and units from the Net F/T's ``/netftapi2.xml``; ValueError naming what is missing."""
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise ValueError(f"{source} is not XML ({exc})") from exc

    def field(tag: str, required: bool = True) -> str | None:
        el = root.find(f".//{tag}")
        if el is None or el.text is None or not el.text.strip():
            if required:
                raise ValueError(f"{source} has no <{tag}>")
            return None
        return el.text.strip()

    try:
        cpf, cpt = float(field("cfgcpf")), float(field("cfgcpt"))  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{source}: counts per force/torque are not numbers ({exc})") from exc
    rate = field("comrdtrate", required=False)
    return NetFTCalibration(cpf, cpt, field("scfgfu") or "N", field("scfgtu") or "N-m",
                            float(rate) if rate else None, source=source)


def fetch_calibration(host: str, http_port: int = 80, timeout: float = 2.0) -> NetFTCalibration:
    """GET ``http://HOST[:PORT]/netftapi2.xml`` and parse it; HardwareError with what to check."""
    h = f"[{host}]" if ":" in host else host
    url = f"http://{h}:{int(http_port)}/netftapi2.xml"
    hint = ("check the IP address (the sensor's web page should open in a browser) — or give the counts "
            "in the spec: netft:HOST?cpf=1000000&cpt=1000000")
    try:
        with urllib.request.urlopen(url, timeout=timeout) as resp:  # noqa: S310 - http only, user-given host
            body = resp.read(1 << 20)  # the real file is a few kB
    except urllib.error.HTTPError as exc:
        raise HardwareError(f"could not read the Net F/T configuration from {url}: HTTP {exc.code} — is this "
                            f"a Net F/T? {hint}", ErrorKind.NOT_FOUND, url, exc) from exc
    except (urllib.error.URLError, OSError) as exc:
        reason = getattr(exc, "reason", exc)
        kind = ErrorKind.REFUSED if "refused" in str(reason).lower() else ErrorKind.NOT_FOUND
        raise HardwareError(f"could not read the Net F/T configuration from {url} ({reason}) — {hint}",
                            kind, url, exc) from exc
    try:
        return parse_netft_xml(body, source=url)
    except ValueError as exc:
        raise HardwareError(f"the Net F/T configuration at {url} is not usable ({exc}) — {hint}",
                            ErrorKind.GARBAGE, url, exc) from exc


# -- spec --------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class NetFTSpec:
    """``HOST[:PORT][?cpf=..&cpt=..&fu=N&tu=N-m&http=80&rate=..&mode=realtime|buffered]``."""

    host: str
    port: int = RDT_PORT
    cpf: float | None = None
    cpt: float | None = None
    force_unit: str = "N"
    torque_unit: str = "N-m"
    http_port: int = 80
    rate: float | None = None
    mode: str = "realtime"

    def calibration(self) -> NetFTCalibration | None:
        """From the flags when both counts are given, else None (read it from the device)."""
        if self.cpf is None or self.cpt is None:
            return None
        return NetFTCalibration(self.cpf, self.cpt, self.force_unit, self.torque_unit, self.rate, "flags")


_SPEC_KEYS = {"cpf", "cpt", "fu", "tu", "http", "rate", "mode"}


def parse_netft_spec(text: str) -> NetFTSpec:
    """Parse the part after ``netft:``; ValueError with the expected form."""
    form = ("expected netft:HOST[:PORT][?cpf=COUNTS&cpt=COUNTS&fu=N&tu=N-m&http=80&rate=HZ&mode=buffered], "
            "e.g. netft:192.168.1.1 or netft:192.168.1.1?cpf=1000000&cpt=1000000")
    parts = urllib.parse.urlsplit("//" + text.strip())
    try:
        host, port = parts.hostname, parts.port
    except ValueError as exc:
        raise ValueError(f"bad Net F/T address {text!r} ({exc}); {form}") from exc
    if not host or parts.path or parts.username:
        raise ValueError(f"bad Net F/T address {text!r}; {form}")
    query = urllib.parse.parse_qs(parts.query, keep_blank_values=True, strict_parsing=False)
    unknown = set(query) - _SPEC_KEYS
    if unknown:
        raise ValueError(f"unknown Net F/T option(s) {', '.join(sorted(unknown))}; {form}")
    opts = {k: v[-1] for k, v in query.items()}

    def number(key: str) -> float | None:
        if key not in opts:
            return None
        try:
            v = float(opts[key])
        except ValueError:
            raise ValueError(f"Net F/T option {key}={opts[key]!r} is not a number; {form}") from None
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"Net F/T option {key} must be positive, not {opts[key]!r}")
        return v

    mode = opts.get("mode", "realtime").lower()
    if mode not in ("realtime", "buffered"):
        raise ValueError(f"Net F/T mode must be realtime or buffered, not {mode!r}")
    http = number("http")
    spec = NetFTSpec(host, port or RDT_PORT, number("cpf"), number("cpt"), opts.get("fu", "N"),
                     opts.get("tu", "N-m"), int(http) if http else 80, number("rate"), mode)
    if (spec.cpf is None) != (spec.cpt is None):
        raise ValueError("give both cpf= and cpt= (or neither, to read them from the sensor)")
    spec.calibration()  # validates units
    return spec


# -- the driver ----------------------------------------------------------------------------------------
class NetFT(BufferedSensor):
    """Net F/T RDT client (see the module docstring).  Implements :class:`~touchreg.hardware.wrench.ForceSensor`.

    ``calibration=None`` reads counts per unit from ``http://HOST:http_port/netftapi2.xml`` in ``start()``.
    Software tare as for every driver (``bias()``); :meth:`device_bias` sends the device's own bias command.
    """

    device_name = "Net F/T"
    unit_name = "records"

    def __init__(self, host: str, port: int = RDT_PORT, *, calibration: NetFTCalibration | None = None,
                 http_port: int = 80, mode: str = "realtime", stall_timeout: float = 0.2,
                 connect_timeout: float = 1.0, restart_interval: float = 0.5, garbage_window: float = 2.0,
                 max_jump: int = 4096, reorder_resync: int = 16, read_timeout: float = 0.02,
                 config_timeout: float = 2.0, nominal_rate: float | None = None, deliver_faulty: bool = False,
                 capacity: int = 8192, clock: Clock = REAL_CLOCK) -> None:
        super().__init__(capacity=capacity, clock=clock)
        if mode not in ("realtime", "buffered"):
            raise ValueError(f"mode must be realtime or buffered, not {mode!r}")
        self.host, self.port = host, int(port)
        self.url = f"{host}:{self.port}" if ":" not in host else f"[{host}]:{self.port}"
        self.calibration = calibration
        self.http_port = int(http_port)
        self.mode = mode
        self.stall_timeout = float(stall_timeout)
        self.connect_timeout = float(connect_timeout)
        self.restart_interval = float(restart_interval)
        self.garbage_window = float(garbage_window)
        self.max_jump = int(max_jump)
        self.reorder_resync = int(reorder_resync)
        self.read_timeout = float(read_timeout)
        self.config_timeout = float(config_timeout)
        self._nominal_rate = nominal_rate
        self.deliver_faulty = deliver_faulty
        self._scale = np.ones(6)
        self._sock: socket.socket | None = None
        self._stop_evt = threading.Event()
        self._thread: threading.Thread | None = None
        self._reset_sequence()
        self.last_status = 0
        self._last_pub_t = -np.inf

    @classmethod
    def from_spec(cls, spec: str | NetFTSpec, **kwargs) -> NetFT:
        s = parse_netft_spec(spec) if isinstance(spec, str) else spec
        kwargs.setdefault("nominal_rate", s.rate)
        return cls(s.host, s.port, calibration=s.calibration(), http_port=s.http_port, mode=s.mode, **kwargs)

    # -- sequence bookkeeping -----------------------------------------------------------------------------
    def _reset_sequence(self) -> None:
        self._last_rdt: int | None = None
        self._candidate: int | None = None
        self._stale_run = 0

    def _accept(self, seq: int) -> tuple[bool, bool]:
        """(new, in_window) for record ``seq`` (see the module docstring); updates the counters.

        ``in_window``: the record belongs to the stream being followed (new, duplicate or late), i.e. the
        device is alive; an out-of-window record is garbage until a second one confirms a restarted count."""
        c = self._counts
        last = self._last_rdt
        if last is None:
            self._last_rdt, self._candidate, self._stale_run = seq, None, 0
            return True, True
        d = (seq - last) % _SEQ_MOD
        if d == 0:
            c["duplicates"] += 1
            return False, True
        if d < _SEQ_MOD // 2 and d <= self.max_jump:
            c["lost"] += d - 1
            self._last_rdt, self._candidate, self._stale_run = seq, None, 0
            return True, True
        if d >= _SEQ_MOD // 2 and _SEQ_MOD - d <= self.max_jump:
            c["stale"] += 1  # late: reordered, or a late duplicate
            self._stale_run += 1
            if self._stale_run < self.reorder_resync:
                return False, True
            # a run of "late" records: the device restarted its count just below the old one
        else:
            c["out_of_window"] += 1
            cand = self._candidate
            if cand is None or not 0 < (seq - cand) % _SEQ_MOD <= self.max_jump:
                self._candidate = seq
                return False, False
        c["sequence_restarts"] += 1
        self._last_rdt, self._candidate, self._stale_run = seq, None, 0
        return True, True

    def rdt_counters(self) -> dict[str, int]:
        """Net F/T specific counters (cumulative since ``start()``)."""
        c = self._counts
        return {k: int(c[k]) for k in ("frames", "lost", "duplicates", "stale", "out_of_window", "garbage",
                                       "sequence_restarts", "status_errors", "restarts", "reconnects")}

    @property
    def rate(self) -> float:
        """Records per second used to back-date the records of one datagram."""
        if self._nominal_rate:
            return float(self._nominal_rate)
        if self.calibration is not None and self.calibration.rdt_rate:
            return float(self.calibration.rdt_rate)
        return 1000.0

    # -- lifecycle ------------------------------------------------------------------------------------------
    def _open(self) -> socket.socket:
        try:
            infos = socket.getaddrinfo(self.host, self.port, type=socket.SOCK_DGRAM)
        except socket.gaierror as exc:
            raise HardwareError(f"could not resolve the Net F/T address {self.host!r} ({exc.strerror}) — check the "
                                f"IP address or host name", ErrorKind.NOT_FOUND, self.url, exc) from exc
        family, _, _, _, addr = infos[0]
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            sock.connect(addr)  # the kernel then drops datagrams from any other sender
            sock.settimeout(self.read_timeout)
        except OSError as exc:
            sock.close()
            raise self._network_error(exc) from exc
        return sock

    def _network_error(self, exc: BaseException) -> HardwareError:
        code = getattr(exc, "errno", None)
        if isinstance(exc, ConnectionRefusedError) or code == errno.ECONNREFUSED:
            return HardwareError(
                f"Net F/T at {self.url}: the host answers but nothing listens on UDP port {self.port} (port "
                f"unreachable) — check the IP address, and that RDT is enabled on the sensor's web page; "
                f"retrying", ErrorKind.REFUSED, self.url, exc)
        if code in (errno.ENETUNREACH, errno.EHOSTUNREACH, errno.EADDRNOTAVAIL, errno.ENETDOWN):
            return HardwareError(
                f"cannot reach the Net F/T at {self.url} ({exc}) — check the Ethernet cable and that this PC "
                f"has an address in the sensor's subnet (factory default 192.168.1.1/24); retrying",
                ErrorKind.NOT_FOUND, self.url, exc)
        return HardwareError(f"network error talking to the Net F/T at {self.url} ({exc}) — check the cable and "
                             f"the network; retrying", ErrorKind.DISCONNECTED, self.url, exc)

    def start(self, retry: bool = False) -> None:
        """Read the configuration (unless given), open the UDP socket, send the start request, start the reader.

        A configuration that cannot be read raises :class:`HardwareError` (nothing is streamed without counts
        per unit); with ``retry=False`` so does a socket that cannot be opened."""
        if self._thread is not None and self._thread.is_alive():
            return
        self._stop_evt.clear()
        self._set_state(SensorState.CONNECTING, clear_error=True)
        try:
            if self.calibration is None:
                self.calibration = fetch_calibration(self.host, self.http_port, self.config_timeout)
            self._scale = self.calibration.scale()
        except HardwareError as err:
            self._set_state(SensorState.STOPPED, err)
            raise
        sock = None
        try:
            sock = self._open()
        except HardwareError as err:
            if not retry:
                self._set_state(SensorState.STOPPED, err)
                raise
            self._set_state(SensorState.DISCONNECTED, err)
        self._reset_sequence()
        self._thread = threading.Thread(target=self._run, args=(sock,), name="Net F/T reader", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 2.0) -> None:
        """Send the stop request, close the socket, join the reader."""
        self._stop_evt.set()
        th = self._thread
        if th is not None:
            th.join(timeout)
        self._thread = None
        self._set_state(SensorState.STOPPED)

    def __enter__(self) -> NetFT:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def device_bias(self) -> None:
        """Ask the device to bias itself (command 0x42).  Prefer the software ``bias()``: it is undone by
        ``clear_bias()`` and does not change what other clients of the sensor see."""
        sock = self._sock
        if sock is None:
            raise HardwareError(f"the Net F/T at {self.url} is not started", ErrorKind.OTHER, self.url)
        sock.send(pack_request(RDTCommand.SET_BIAS, 0))

    def _send_start(self, sock: socket.socket) -> None:
        cmd = RDTCommand.START_BUFFERED if self.mode == "buffered" else RDTCommand.START_REALTIME
        sock.send(pack_request(cmd, 0))

    # -- the reader thread -------------------------------------------------------------------------------
    def _run(self, sock: socket.socket | None) -> None:
        clock, c = self._clock, self._counts
        now = clock.now()
        last_valid_t = last_start_t = now
        bytes_since_valid = 0
        long_reported = False
        stalled_since_start = False
        last_pub_t = -np.inf
        self._sock = sock
        if sock is not None:
            try:
                self._send_start(sock)
            except OSError as exc:
                self._set_state(SensorState.DISCONNECTED, self._network_error(exc))
        while not self._stop_evt.is_set():
            try:
                if sock is None:
                    try:
                        sock = self._open()
                        self._sock = sock
                    except HardwareError as err:
                        self._set_state(SensorState.DISCONNECTED, err)
                        self._stop_evt.wait(self.restart_interval)
                        continue
                data = None
                try:
                    data = sock.recv(65536)
                except (TimeoutError, BlockingIOError):
                    pass
                except OSError as exc:  # ICMP port unreachable, network down
                    self._set_state(SensorState.DISCONNECTED, self._network_error(exc))
                    self._stop_evt.wait(min(self.restart_interval, 0.05))
                now = clock.now()
                if data is not None:
                    n_new, alive = self._handle(data, now, last_pub_t)
                    if alive:
                        if stalled_since_start and self._state is SensorState.STREAMING:
                            c["reconnects"] += 1
                        stalled_since_start = False
                        last_valid_t, bytes_since_valid, long_reported = now, 0, False
                        if n_new:
                            last_pub_t = self._last_pub_t
                    else:
                        bytes_since_valid += len(data)
                long_reported = self._supervise(now, last_valid_t, bytes_since_valid, long_reported)
                if self._state in (SensorState.STALLED, SensorState.DISCONNECTED) and \
                        now - last_start_t >= self.restart_interval:
                    last_start_t = now
                    stalled_since_start = True
                    c["restarts"] += 1
                    self._candidate = None
                    self._last_rdt = None  # a restarted stream may count from 1 again
                    try:
                        self._send_start(sock)
                    except OSError as exc:
                        self._set_state(SensorState.DISCONNECTED, self._network_error(exc))
            except Exception as exc:  # noqa: BLE001 - the reader thread must never die
                self._set_state(SensorState.ERROR, HardwareError(
                    f"internal error in the Net F/T reader ({type(exc).__name__}: {exc}) — please report it; "
                    f"restarting the connection", ErrorKind.OTHER, self.url, exc))
                if sock is not None:
                    sock.close()
                sock = self._sock = None
                self._stop_evt.wait(self.restart_interval)
        if sock is not None:
            for _ in range(2):  # UDP may drop one; the device ignores a second stop
                try:
                    sock.send(pack_request(RDTCommand.STOP, 0))
                except OSError:
                    break
            sock.close()
        self._sock = None

    def _handle(self, data: bytes, now: float, last_pub_t: float) -> tuple[int, bool]:
        """One datagram -> publish its new healthy records.  Returns (records published, any record in sequence)."""
        c = self._counts
        try:
            rec = unpack_records(data)
        except ValueError:
            c["garbage"] += 1
            c["bytes_skipped"] += len(data)
            return 0, False
        verdicts = [self._accept(int(s)) for s in rec.rdt_sequence]
        keep = np.array([v[0] for v in verdicts], dtype=bool)
        alive = any(v[1] for v in verdicts)
        if not keep.any():
            return 0, alive
        status = rec.status[keep]
        faulty = status != 0
        if faulty.any():
            c["status_errors"] += int(faulty.sum())
            word = int(status[faulty][-1])
            if word != self.last_status or self._state is not SensorState.ERROR:
                bits = ", ".join(str(b) for b in status_bits(word))
                what = "readings are delivered anyway" if self.deliver_faulty else \
                    "readings are discarded until it clears"
                self._set_state(SensorState.ERROR, HardwareError(
                    f"Net F/T at {self.url} reports a fault: status 0x{word:08X} (bits {bits}) — a sensor, "
                    f"calibration or board error (look the bits up in the Net F/T manual, 'system status "
                    f"code'; the sensor's web page shows it too); check the transducer cable and for overload; "
                    f"{what}",
                    ErrorKind.DEVICE_FAULT, self.url))
            self.last_status = word
        else:
            self.last_status = 0
        use = keep.copy()
        if not self.deliver_faulty:
            use[keep] = ~faulty
        k = int(use.sum())
        if k:
            vals = rec.counts[use] * self._scale
            # records of one datagram were measured 1/rate apart; stamps stay strictly increasing
            t = now - (k - 1 - np.arange(k)) / self.rate
            t = np.maximum(t, last_pub_t + 1e-6 * (1 + np.arange(k)))
            self._last_pub_t = float(t[-1])
            self._publish(t, vals)
            if not faulty.any() and self._state is not SensorState.STREAMING:
                self._set_state(SensorState.STREAMING, clear_error=True)
        elif not faulty.any() and self._state is not SensorState.STREAMING:
            self._set_state(SensorState.STREAMING, clear_error=True)
        return k, True

    def _supervise(self, now: float, last_valid_t: float, bytes_since_valid: int, long_reported: bool) -> bool:
        """No record in sequence for a while -> STALLED with the right hint (silence vs. garbage)."""
        quiet = now - last_valid_t
        limit = self.connect_timeout if self._state is SensorState.CONNECTING else self.stall_timeout
        if quiet < limit:
            return long_reported
        if quiet >= self.garbage_window and not long_reported:
            if bytes_since_valid:
                msg = (f"no valid RDT records from {self.url} in the last {self.garbage_window:g} s "
                       f"({bytes_since_valid} bytes of other datagrams) — check that this address is a Net F/T "
                       f"(or Axia) with RDT enabled, and its port ({self.port})")
                kind = ErrorKind.GARBAGE
            else:
                msg = (f"no data from the Net F/T at {self.url} for {self.garbage_window:g} s — check the IP "
                       f"address (ping {self.host}), the Ethernet cable and the sensor's power, that this PC is in "
                       f"the sensor's subnet, and that no firewall blocks UDP port {self.port}; re-sending the start "
                       f"request")
                kind = ErrorKind.SILENT
            if self._state is not SensorState.DISCONNECTED:
                self._set_state(SensorState.STALLED, HardwareError(msg, kind, self.url))
            return True
        if self._state in (SensorState.STREAMING, SensorState.CONNECTING, SensorState.ERROR):
            if bytes_since_valid:
                msg = (f"Net F/T on {self.url}: {bytes_since_valid} bytes but no valid RDT record for {quiet:.1f} s "
                       f"— is this a Net F/T? Still trying")
                kind = ErrorKind.GARBAGE
            else:
                msg = (f"Net F/T stream from {self.url} stalled: no data for {quiet:.1f} s — check the Ethernet "
                       f"cable and the sensor's power; re-sending the start request")
                kind = ErrorKind.SILENT
            self._set_state(SensorState.STALLED, HardwareError(msg, kind, self.url))
        return long_reported
