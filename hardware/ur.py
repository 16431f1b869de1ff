"""Universal Robots arms (CB3 and e-Series): state over RTDE, motion as URScript, the wrist F/T as a sensor.

Two TCP connections to the controller, both opened by :class:`URConnection` and shared by the arm and the
force sensor of one host:

* **RTDE** (port 30004) — the documented binary protocol, client side: every package is
  ``uint16 size`` (whole package, big-endian) + ``uint8 type`` + payload.  Handshake: request protocol
  version 2 (``V``), read the controller version (``v``), set up one output recipe (``O``: frequency as a
  double, then the comma-separated variable names; the reply is the recipe id and the types, ``NOT_FOUND``
  for a name this controller lacks), start (``S``).  Then data packages (``U``: recipe id + the values in
  recipe order) stream at the recipe frequency; text messages (``M``) may come at any time.
* **URScript** (secondary interface, port 30002) — each motion is a small program the controller runs:
  ``movel(pose_add(get_actual_tcp_pose(), p[dx, dy, dz, 0, 0, 0]), a=..., v=...)`` for a relative move (a
  pure translation in the base frame, computed by the controller from where the TCP is when it starts),
  ``movel(p[...])`` for an absolute one, ``stopl(a)`` to stop.  A move with a stop on force (e-Series,
  :func:`guarded_program`) runs that ``movel`` in a thread while the program's main loop checks the TCP force
  on the controller every frame.  Bytes the controller sends back on this socket (its state messages) are read
  and discarded.

Units: the wire is metres, m/s and rotation vectors; everything this module returns or accepts is in
millimetres (``MM_PER_M``), converted here and nowhere else.  Positions are the probe **ball centre**:
the controller's TCP plus ``tcp`` (metres, in the TCP frame), so either set the TCP on the pendant to the
ball centre and leave ``tcp`` at zero, or leave the TCP at the flange and give the ball's offset.

Faults come from the streamed state and become :class:`ArmState` values and :class:`HardwareError` s
that say what to do: protective stop, emergency stop, safeguard stop, robot not running (power off,
brakes), a motion program that stopped before its target (stop or pause on the pendant, another client),
a motion program that never started (remote control off, program error), connection lost (no data
package within ``deadline``; the adapter then sends ``stopl`` over the script connection and reconnects
by itself), and a byte stream that is not RTDE (``GARBAGE``).  While faulted, ``tip_position`` and
``is_moving`` raise, so a stale position is never taken for a contact and a guarded move ends with the
reason instead of "no contact".
"""

from __future__ import annotations

import dataclasses
import enum
import select
import socket
import struct
import threading
import time
from collections.abc import Callable, Sequence
from urllib.parse import parse_qsl

import numpy as np
from scipy.spatial.transform import Rotation

from .errors import ErrorKind, HardwareError
from .wrench import BufferedSensor, SensorState

__all__ = [
    "MM_PER_M",
    "RTDE_PORT",
    "SCRIPT_PORT",
    "PackageType",
    "RTDEProtocolError",
    "FrameReader",
    "pack_package",
    "encode_values",
    "decode_values",
    "RobotMode",
    "SafetyMode",
    "RuntimeState",
    "ArmState",
    "URState",
    "URConfig",
    "parse_ur_spec",
    "URConnection",
    "URArm",
    "URForceSensor",
    "connect",
    "guarded_program",
]

MM_PER_M = 1000.0
RTDE_PORT = 30004
SCRIPT_PORT = 30002  # secondary interface: URScript in, robot state messages (10 Hz) out
PROTOCOL_VERSION = 2
CB3_MAJOR = 3


# -- the RTDE wire format ---------------------------------------------------------------------------------
class PackageType(enum.IntEnum):
    REQUEST_PROTOCOL_VERSION = 86  # 'V'
    GET_URCONTROL_VERSION = 118  # 'v'
    TEXT_MESSAGE = 77  # 'M'
    DATA_PACKAGE = 85  # 'U'
    SETUP_OUTPUTS = 79  # 'O'
    SETUP_INPUTS = 73  # 'I'
    START = 83  # 'S'
    PAUSE = 80  # 'P'


_KNOWN_TYPES = frozenset(int(t) for t in PackageType)
_HEADER = struct.Struct(">HB")
MAX_PACKAGE = 4096  # far above any recipe this client asks for; a bigger size field means lost sync

# RTDE data types -> big-endian struct codes
TYPE_CODES = {"BOOL": "?", "UINT8": "B", "UINT32": "I", "UINT64": "Q", "INT32": "i", "DOUBLE": "d",
              "VECTOR3D": "3d", "VECTOR6D": "6d", "VECTOR6INT32": "6i", "VECTOR6UINT32": "6I"}

# what the client asks for; the optional ones are dropped if the controller says NOT_FOUND
REQUIRED_OUTPUTS = ("timestamp", "actual_TCP_pose", "actual_TCP_speed", "robot_mode", "safety_mode",
                    "runtime_state")
OPTIONAL_OUTPUTS = ("actual_TCP_force", "safety_status")  # safety_status: e-Series 5.x only


class RTDEProtocolError(Exception):
    """The byte stream does not follow the RTDE framing (or a reply is not the expected one)."""


def pack_package(ptype: int, payload: bytes = b"") -> bytes:
    """One RTDE package: ``uint16 size`` (header included) + ``uint8 type`` + payload."""
    return _HEADER.pack(_HEADER.size + len(payload), int(ptype)) + payload


class FrameReader:
    """Incremental splitter of an RTDE byte stream into (type, payload); raises on a broken stream.

    There is no resynchronization: RTDE runs over TCP, so a size smaller than the header, larger than
    :data:`MAX_PACKAGE`, or an unknown type byte means the peer is not an RTDE server (or the stream is
    corrupt) and the connection must be re-established.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.packages = 0

    def feed(self, data: bytes) -> list[tuple[int, bytes]]:
        self._buf += data
        out: list[tuple[int, bytes]] = []
        buf = self._buf
        while len(buf) >= _HEADER.size:
            size, ptype = _HEADER.unpack_from(buf)
            if size < _HEADER.size or size > MAX_PACKAGE or ptype not in _KNOWN_TYPES:
                head = bytes(buf[:8]).hex(" ")
                raise RTDEProtocolError(f"not an RTDE package (size {size}, type {ptype}; bytes {head})")
            if len(buf) < size:
                break
            out.append((ptype, bytes(buf[_HEADER.size:size])))
            del buf[:size]
        self.packages += len(out)
        return out

    @property
    def pending(self) -> int:
        return len(self._buf)


def recipe_struct(types: Sequence[str]) -> struct.Struct:
    """The struct of a data package's values (after the recipe id) for RTDE type names."""
    try:
        return struct.Struct(">" + "".join(TYPE_CODES[t] for t in types))
    except KeyError as exc:
        raise RTDEProtocolError(f"unsupported RTDE type {exc.args[0]!r}") from exc


def encode_values(types: Sequence[str], values: Sequence) -> bytes:
    """Values in recipe order -> bytes (vectors as sequences)."""
    flat: list = []
    for t, v in zip(types, values, strict=True):
        if t.startswith("VECTOR"):
            flat.extend(float(x) if t.endswith("D") else int(x) for x in v)
        elif t == "DOUBLE":
            flat.append(float(v))
        elif t == "BOOL":
            flat.append(bool(v))
        else:
            flat.append(int(v))
    return recipe_struct(types).pack(*flat)


def decode_values(types: Sequence[str], data: bytes) -> list:
    """Bytes -> values in recipe order (vectors as tuples); raises on a wrong length."""
    st = recipe_struct(types)
    if len(data) != st.size:
        raise RTDEProtocolError(f"data package of {len(data)} bytes where the recipe needs {st.size}")
    flat = st.unpack(data)
    out, i = [], 0
    for t in types:
        n = 6 if t.startswith("VECTOR6") else 3 if t == "VECTOR3D" else 1
        out.append(tuple(flat[i:i + n]) if n > 1 else flat[i])
        i += n
    return out


def _string(payload: bytes, i: int) -> tuple[str, int]:
    n = payload[i]
    return payload[i + 1:i + 1 + n].decode("utf-8", "replace"), i + 1 + n


def decode_text_message(payload: bytes) -> tuple[int, str, str]:
    """(level, message, source) of a v2 text message; level 0 exception, 1 error, 2 warning, 3 info."""
    try:
        msg, i = _string(payload, 0)
        src, i = _string(payload, i)
        return int(payload[i]), msg, src
    except IndexError:
        return 1, payload.decode("utf-8", "replace"), "?"


def encode_text_message(level: int, message: str, source: str) -> bytes:
    m, s = message.encode()[:255], source.encode()[:255]
    return bytes([len(m)]) + m + bytes([len(s)]) + s + bytes([level])


# -- controller state ---------------------------------------------------------------------------------------
class RobotMode(enum.IntEnum):
    NO_CONTROLLER = -1
    DISCONNECTED = 0
    CONFIRM_SAFETY = 1
    BOOTING = 2
    POWER_OFF = 3
    POWER_ON = 4
    IDLE = 5
    BACKDRIVE = 6
    RUNNING = 7
    UPDATING_FIRMWARE = 8


class SafetyMode(enum.IntEnum):
    NORMAL = 1
    REDUCED = 2
    PROTECTIVE_STOP = 3
    RECOVERY = 4
    SAFEGUARD_STOP = 5
    SYSTEM_EMERGENCY_STOP = 6
    ROBOT_EMERGENCY_STOP = 7
    VIOLATION = 8
    FAULT = 9
    VALIDATE_JOINT_ID = 10
    UNDEFINED_SAFETY_MODE = 11
    AUTOMATIC_MODE_SAFEGUARD_STOP = 12
    SYSTEM_THREE_POSITION_ENABLING_STOP = 13


class RuntimeState(enum.IntEnum):
    STOPPING = 0
    STOPPED = 1
    PLAYING = 2
    PAUSING = 3
    PAUSED = 4
    RESUMING = 5


class ArmState(enum.Enum):
    """What the app shows for the arm."""

    CONNECTING = "connecting"
    READY = "ready"
    MOVING = "moving"
    PROTECTIVE_STOP = "protective stop"
    EMERGENCY_STOP = "emergency stop"
    SAFEGUARD_STOP = "safeguard stop"
    SAFETY_FAULT = "safety fault"
    NOT_RUNNING = "not running"  # powered off, brakes on, booting
    PROGRAM_STOPPED = "program stopped"  # our motion program stopped or paused before its target
    PROGRAM_NOT_STARTED = "program not started"
    CONNECTION_LOST = "connection lost"
    STOPPED = "stopped"  # closed by the user


@dataclasses.dataclass(frozen=True)
class URState:
    """One data package as the adapter keeps it (wire units: m, m/s, rad, N)."""

    t: float  # time.monotonic() at receipt
    seq: int  # packages received since start (all connections)
    timestamp: float  # controller time [s]
    tcp_pose: np.ndarray  # (6,) x, y, z [m], rotation vector [rad], base frame
    tcp_speed: np.ndarray  # (6,) m/s, rad/s
    tcp_force: np.ndarray | None  # (6,) N, N·m, base frame (None if the controller lacks it)
    robot_mode: int
    safety_mode: int
    safety_status: int | None
    runtime_state: int


_SAFETY_FAULTS = {
    SafetyMode.PROTECTIVE_STOP: (ArmState.PROTECTIVE_STOP,
                                 "protective stop on the robot — remove the cause (collision, force limit), "
                                 "then unlock it on the teach pendant"),
    SafetyMode.SAFEGUARD_STOP: (ArmState.SAFEGUARD_STOP,
                                "safeguard stop — a safeguard input (light curtain, door) is open; close it"),
    SafetyMode.AUTOMATIC_MODE_SAFEGUARD_STOP: (ArmState.SAFEGUARD_STOP,
                                               "safeguard stop (automatic mode) — close the safeguard"),
    SafetyMode.SYSTEM_THREE_POSITION_ENABLING_STOP: (ArmState.SAFEGUARD_STOP,
                                                     "three-position enabling device released"),
    SafetyMode.SYSTEM_EMERGENCY_STOP: (ArmState.EMERGENCY_STOP,
                                       "emergency stop (system) — release the e-stop, then reset the robot on "
                                       "the teach pendant"),
    SafetyMode.ROBOT_EMERGENCY_STOP: (ArmState.EMERGENCY_STOP,
                                      "emergency stop — release the e-stop button, then power the robot on "
                                      "and release the brakes on the teach pendant"),
    SafetyMode.VIOLATION: (ArmState.SAFETY_FAULT, "safety violation — see the teach pendant's log"),
    SafetyMode.FAULT: (ArmState.SAFETY_FAULT, "safety fault — see the teach pendant's log and restart"),
    SafetyMode.RECOVERY: (ArmState.SAFETY_FAULT, "the robot is in recovery mode (outside a safety limit) — "
                                                 "jog it back inside on the teach pendant"),
}


def controller_fault(st: URState) -> tuple[ArmState, str] | None:
    """The fault a state package shows, if any (safety first, then whether the arm can run)."""
    try:
        sm = SafetyMode(st.safety_mode)
    except ValueError:
        return ArmState.SAFETY_FAULT, f"unknown safety mode {st.safety_mode}"
    if sm in _SAFETY_FAULTS:
        return _SAFETY_FAULTS[sm]
    if st.robot_mode != RobotMode.RUNNING:
        try:
            name = RobotMode(st.robot_mode).name.lower().replace("_", " ")
        except ValueError:
            name = str(st.robot_mode)
        return ArmState.NOT_RUNNING, (f"the robot is not running ({name}) — power it on and release the "
                                      f"brakes on the teach pendant")
    return None


# -- configuration ------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class URConfig:
    """Connection and adapter settings; see :func:`parse_ur_spec` for the ``ur:HOST?...`` form."""

    host: str
    rtde_port: int = RTDE_PORT
    script_port: int = SCRIPT_PORT
    tcp: tuple[float, float, float] = (0.0, 0.0, 0.0)  # ball centre in the controller's TCP frame [m]
    frequency: float = 125.0  # RTDE output rate [Hz]; e-Series allow up to 500
    deadline: float = 0.5  # no data package for this long = connection lost [s]
    connect_timeout: float = 2.0
    retry_interval: float = 0.5
    max_speed: float = 100.0  # mm/s: faster requests are clamped (bounded motion)
    max_step: float = 1000.0  # mm: longer single moves are refused (a unit mistake; UR5e reach 850 mm)
    accel: float = 0.5  # m/s^2 for movel / stopl
    stop_force_accel: float = 2.0  # m/s^2 for the stop on force: 0.1 mm (2 N at 20 N/mm) from 20 mm/s, not 0.4 mm
    start_timeout: float = 1.0  # a sent program must show up as running within this [s]
    target_tolerance: float = 0.5  # mm: a movel that ends farther from its target was stopped
    force_sign: float = 1.0  # -1 if the controller reports the force the tool exerts (check: README)

    @property
    def label(self) -> str:
        return f"UR controller at {self.host}:{self.rtde_port}"


_SPEC_KEYS = {"tcp", "hz", "rtde_port", "script_port", "deadline", "max_speed", "max_step", "accel", "stop_accel",
              "fsign"}


def parse_ur_spec(spec: str) -> tuple[str, dict]:
    """``ur:HOST[?tcp=x,y,z&hz=125&deadline=0.5&max_speed=100&fsign=1&rtde_port=..&script_port=..]`` ->
    (host, URConfig keyword arguments).  ``HOST`` may be ``fake`` (the caller starts a fake controller).
    ``tcp`` is the ball centre in the controller's TCP frame, in metres, like the pendant's TCP setting."""
    s = spec.strip()
    if s.lower().startswith("ur:"):
        s = s[3:]
    host, _, query = s.partition("?")
    host = host.strip().strip("[]")
    if not host:
        raise HardwareError(f"{spec!r}: no host — use ur:IP, e.g. ur:192.168.1.10", ErrorKind.BAD_URL)
    kw: dict = {}
    for key, val in parse_qsl(query, keep_blank_values=True):
        key = key.strip().lower()
        if key not in _SPEC_KEYS:
            raise HardwareError(f"{spec!r}: unknown option {key!r} — known: {', '.join(sorted(_SPEC_KEYS))}",
                                ErrorKind.BAD_URL)
        try:
            if key == "tcp":
                v = tuple(float(x) for x in val.replace(" ", "").split(","))
                if len(v) != 3:
                    raise ValueError("three numbers")
                if max(abs(x) for x in v) > 2.0:
                    raise ValueError("metres, not millimetres (e.g. tcp=0,0,0.12)")
                kw["tcp"] = v
            elif key in ("rtde_port", "script_port"):
                kw[key] = int(val)
            else:
                x = float(val)
                if not np.isfinite(x) or (key != "fsign" and x <= 0):
                    raise ValueError("a positive number")
                kw[{"hz": "frequency", "fsign": "force_sign", "stop_accel": "stop_force_accel"}.get(key, key)] = x
        except ValueError as exc:
            raise HardwareError(f"{spec!r}: bad {key}={val!r} ({exc})", ErrorKind.BAD_URL) from exc
    if "force_sign" in kw and kw["force_sign"] not in (1.0, -1.0):
        raise HardwareError(f"{spec!r}: fsign must be 1 or -1", ErrorKind.BAD_URL)
    return host, kw


# -- the connection ----------------------------------------------------------------------------------------
class URConnection:
    """RTDE reader thread + script socket for one controller; shared by :class:`URArm` and
    :class:`URForceSensor` (reference-counted: :meth:`acquire` / :meth:`release`)."""

    def __init__(self, config: URConfig) -> None:
        self.config = config
        self._cond = threading.Condition()
        self._send_lock = threading.Lock()
        self._rtde: socket.socket | None = None
        self._script: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._users = 0
        self.state: URState | None = None
        self.clock_offset: float | None = None  # smallest (receipt - controller timestamp) seen: generated()
        self.connected = False
        self.version: tuple[int, int, int, int] | None = None
        self.names: tuple[str, ...] = ()
        self.types: tuple[str, ...] = ()
        self.recipe_id = 0
        self.seq = 0
        self.connects = 0
        self.reconnects = 0
        self.protocol_errors = 0
        self.last_error: HardwareError | None = None
        self.last_protocol_error: HardwareError | None = None  # kept after a reconnect clears last_error
        self.lost_at: float | None = None  # time.monotonic() when the connection was declared lost
        self.messages: list[tuple[int, str, str]] = []  # text messages from the controller (bounded)
        self.script_bytes_discarded = 0
        self._listeners: list[Callable[[URState], None]] = []
        self._lost_listeners: list[Callable[[HardwareError], None]] = []

    # -- lifecycle -------------------------------------------------------------------------------------
    def acquire(self) -> URConnection:
        with self._cond:
            self._users += 1
            if self._thread is not None:
                return self
        try:
            self._connect()
        except BaseException:
            with self._cond:
                self._users -= 1
            raise
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"ur-rtde-{self.config.host}", daemon=True)
        self._thread.start()
        return self

    def release(self) -> None:
        with self._cond:
            self._users = max(0, self._users - 1)
            if self._users:
                return
        self.close()

    def close(self) -> None:
        self._stop.set()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(2.0)
        self._thread = None
        self._close_rtde()
        with self._send_lock:
            if self._script is not None:
                self._script.close()
                self._script = None
        with self._cond:
            self.connected = False
            self._cond.notify_all()

    def add_listener(self, fn: Callable[[URState], None]) -> None:
        self._listeners.append(fn)

    def add_lost_listener(self, fn: Callable[[HardwareError], None]) -> None:
        self._lost_listeners.append(fn)

    @property
    def e_series(self) -> bool:
        return self.version is not None and self.version[0] > CB3_MAJOR

    @property
    def has_force(self) -> bool:
        return "actual_TCP_force" in self.names

    # -- handshake ---------------------------------------------------------------------------------------
    def _open(self, port: int, what: str) -> socket.socket:
        cfg = self.config
        url = f"{cfg.host}:{port}"
        try:
            s = socket.create_connection((cfg.host, port), timeout=cfg.connect_timeout)
        except ConnectionRefusedError as exc:
            raise HardwareError(
                f"could not connect to the UR controller's {what} at {url}: connection refused — check the "
                f"robot's IP address, that the controller has booted, and (e-Series) that the interface is "
                f"enabled (Settings > Security > Services)", ErrorKind.REFUSED, url, exc) from exc
        except TimeoutError as exc:
            raise HardwareError(
                f"no answer from {url} within {cfg.connect_timeout:g} s — check the network cable and that "
                f"this computer and the robot are in the same subnet (ping {cfg.host})", ErrorKind.REFUSED,
                url, exc) from exc
        except OSError as exc:
            raise HardwareError(f"could not connect to {url}: {exc} — check the host name and the network",
                                ErrorKind.REFUSED, url, exc) from exc
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return s

    def _request(self, s: socket.socket, reader: FrameReader, ptype: int, payload: bytes = b"") -> bytes:
        """Send one request and return the payload of the reply of the same type (text messages noted)."""
        s.sendall(pack_package(ptype, payload))
        deadline = time.monotonic() + self.config.connect_timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise HardwareError(
                    f"{self.config.label} accepted the connection but did not answer the RTDE request "
                    f"{chr(ptype)!r} within {self.config.connect_timeout:g} s — is port {self.config.rtde_port} "
                    f"the RTDE interface?", ErrorKind.TIMEOUT, self.config.host)
            s.settimeout(left)
            try:
                data = s.recv(4096)
            except TimeoutError:
                continue
            if not data:
                raise HardwareError(f"{self.config.label} closed the connection during the RTDE handshake — "
                                    f"another RTDE client may hold it, or RTDE is disabled",
                                    ErrorKind.DISCONNECTED, self.config.host)
            for t, p in reader.feed(data):
                if t == PackageType.TEXT_MESSAGE:
                    self._note_message(p)
                elif t == ptype:
                    return p
                # a data package from a previous recipe during a re-setup: ignore

    def _handshake(self, s: socket.socket) -> tuple[FrameReader, int, tuple[str, ...], tuple[str, ...]]:
        cfg = self.config
        reader = FrameReader()
        reply = self._request(s, reader, PackageType.REQUEST_PROTOCOL_VERSION, struct.pack(">H", PROTOCOL_VERSION))
        if len(reply) < 1 or not reply[0]:
            raise HardwareError(f"{cfg.label} refused RTDE protocol version {PROTOCOL_VERSION} — the controller "
                                f"software is too old (needs CB3 3.5+ or any e-Series); update it",
                                ErrorKind.OTHER, cfg.host)
        reply = self._request(s, reader, PackageType.GET_URCONTROL_VERSION)
        if len(reply) != 16:
            raise RTDEProtocolError(f"controller version reply of {len(reply)} bytes (expected 16)")
        self.version = struct.unpack(">IIII", reply)
        hz = min(cfg.frequency, 500.0 if self.version[0] > CB3_MAJOR else 125.0)
        names = list(REQUIRED_OUTPUTS + OPTIONAL_OUTPUTS)
        for _ in range(2):  # the second round without the optional names the controller lacks
            reply = self._request(s, reader, PackageType.SETUP_OUTPUTS,
                                  struct.pack(">d", hz) + ",".join(names).encode())
            if len(reply) < 1:
                raise RTDEProtocolError("empty reply to the output setup")
            recipe, types = reply[0], reply[1:].decode("ascii", "replace").split(",")
            if len(types) != len(names):
                raise RTDEProtocolError(f"output setup: {len(types)} types for {len(names)} names")
            missing = [n for n, t in zip(names, types, strict=True) if t == "NOT_FOUND"]
            if not missing:
                break
            required = [n for n in missing if n in REQUIRED_OUTPUTS]
            if required:
                raise HardwareError(f"{cfg.label} does not know the RTDE outputs {required} — controller "
                                    f"software too old?", ErrorKind.OTHER, cfg.host)
            names = [n for n in names if n not in missing]
        else:
            raise RTDEProtocolError("output setup still reports NOT_FOUND after dropping those names")
        recipe_struct(types)  # every type must be decodable
        reply = self._request(s, reader, PackageType.START)
        if len(reply) < 1 or not reply[0]:
            raise HardwareError(f"{cfg.label} refused to start the RTDE stream — see the controller's log",
                                ErrorKind.OTHER, cfg.host)
        return reader, recipe, tuple(names), tuple(types)

    def _connect(self) -> None:
        s = self._open(self.config.rtde_port, "RTDE interface")
        try:
            reader, recipe, names, types = self._handshake(s)
        except RTDEProtocolError as exc:
            s.close()
            err = self.last_protocol_error = self._garbage_error(exc)
            self.protocol_errors += 1  # after the error is set: a reader of the count finds it
            raise err from exc
        except OSError as exc:
            s.close()
            raise HardwareError(f"{self.config.label} closed the connection during the RTDE handshake ({exc}) — "
                                f"another RTDE client may hold it, or RTDE is disabled", ErrorKind.DISCONNECTED,
                                self.config.host, exc) from exc
        except BaseException:
            s.close()
            raise
        s.settimeout(None)
        s.setblocking(False)
        with self._cond:
            self._rtde, self._reader = s, reader
            self.recipe_id, self.names, self.types = recipe, names, types
            self._values = recipe_struct(types)
            self._last_rx = time.monotonic()
            self.connects += 1
            self.connected = True
            self._cond.notify_all()

    def _garbage_error(self, exc: Exception) -> HardwareError:
        return HardwareError(f"{self.config.label} sent bytes that are not RTDE ({exc}) — is port "
                             f"{self.config.rtde_port} the RTDE interface of a UR controller?", ErrorKind.GARBAGE,
                             self.config.host, exc)

    def _note_message(self, payload: bytes) -> None:
        level, msg, src = decode_text_message(payload)
        self.messages.append((level, msg, src))
        del self.messages[:-50]

    # -- streaming ---------------------------------------------------------------------------------------
    def _close_rtde(self) -> None:
        with self._cond:
            s, self._rtde = self._rtde, None
        if s is not None:
            try:
                s.close()
            except OSError:
                pass

    def _run(self) -> None:
        cfg = self.config
        while not self._stop.is_set():
            if self._rtde is None:
                if self._stop.wait(cfg.retry_interval):
                    break
                try:
                    self._connect()
                    self.reconnects += 1
                except HardwareError as exc:
                    with self._cond:
                        self.last_error = exc
                except Exception as exc:  # noqa: BLE001 - the reader must outlive any hiccup; retried
                    with self._cond:
                        self.last_error = HardwareError(f"reconnecting to {cfg.host} failed: {exc!r}",
                                                        ErrorKind.DISCONNECTED, cfg.host, exc)
                continue
            try:
                self._read_once()
            except RTDEProtocolError as exc:
                err = self.last_protocol_error = self._garbage_error(exc)
                self.protocol_errors += 1  # after the error is set: a reader of the count finds it
                self._lost(err)
            except (OSError, _PeerClosed) as exc:
                self._lost(HardwareError(
                    f"lost the RTDE connection to {cfg.host} ({exc}) — check the network cable; reconnecting "
                    f"automatically", ErrorKind.DISCONNECTED, cfg.host, exc))
            if self._rtde is not None and time.monotonic() - self._last_rx > cfg.deadline:
                self._lost(HardwareError(
                    f"no RTDE data from {cfg.host} for {cfg.deadline:g} s — check the network cable and the "
                    f"controller; reconnecting automatically", ErrorKind.DISCONNECTED, cfg.host))

    def _read_once(self) -> None:
        rtde = self._rtde
        if rtde is None:
            return
        socks = [rtde] + ([self._script] if self._script is not None else [])
        ready, _, _ = select.select(socks, [], [], 0.02)
        for s in ready:
            if s is self._script:
                self._drain_script()
                continue
            try:
                data = s.recv(65536)
            except BlockingIOError:
                continue
            if not data:
                raise _PeerClosed("closed by the controller")
            now = time.monotonic()
            for ptype, payload in self._reader.feed(data):
                if ptype == PackageType.DATA_PACKAGE:
                    self._on_data(payload, now)
                elif ptype == PackageType.TEXT_MESSAGE:
                    self._note_message(payload)
                # replies to requests we did not send cannot come; other types are ignored

    def _on_data(self, payload: bytes, now: float) -> None:
        if not payload or payload[0] != self.recipe_id:
            raise RTDEProtocolError(f"data package for recipe {payload[:1].hex() or '-'} (ours is "
                                    f"{self.recipe_id})")
        vals = dict(zip(self.names, decode_values(self.types, payload[1:]), strict=True))
        force = vals.get("actual_TCP_force")
        with self._cond:
            self.seq += 1
            offset = now - float(vals["timestamp"])
            prev = self.state
            if self.clock_offset is None or offset < self.clock_offset or (
                    prev is not None and float(vals["timestamp"]) < prev.timestamp):  # (a controller restart)
                self.clock_offset = offset
            st = URState(now, self.seq, float(vals["timestamp"]), np.array(vals["actual_TCP_pose"]),
                         np.array(vals["actual_TCP_speed"]), None if force is None else np.array(force),
                         int(vals["robot_mode"]), int(vals["safety_mode"]), vals.get("safety_status"),
                         int(vals["runtime_state"]))
            self.state = st
            self._last_rx = now
            if self.lost_at is not None:
                self.lost_at = None
                self.last_error = None
            self._cond.notify_all()
        for fn in self._listeners:
            fn(st)

    def generated(self, st: URState) -> float:
        """When the controller made package ``st``, on this host's clock (``time.monotonic()``): its timestamp plus
        the smallest receipt delay seen. Not the receipt time: a reader thread that ran late on a busy host receives
        a backlog of old packages at once, and an old "stopped, still" received after a command is no news of it."""
        return st.timestamp + (self.clock_offset if self.clock_offset is not None else st.t - st.timestamp)

    def _lost(self, err: HardwareError) -> None:
        """Connection lost or corrupt: stop the arm through the script socket, drop RTDE, reconnect later."""
        self._close_rtde()
        with self._cond:
            self.connected = False
            self.last_error = err
            if self.lost_at is None:
                self.lost_at = time.monotonic()
            self._cond.notify_all()
        try:  # the controller keeps running a movel without us: stop it while we cannot see it
            self.send_script(f"stopl({self.config.accel:g})\n", reconnect=True)
        except HardwareError:
            pass
        for fn in self._lost_listeners:
            fn(err)

    def wait_for(self, predicate: Callable[[], bool], timeout: float) -> bool:
        with self._cond:
            return self._cond.wait_for(predicate, timeout)

    # -- URScript ----------------------------------------------------------------------------------------
    def _drain_script(self) -> None:
        """Read (and drop) what the controller sends on the script socket, so its buffer never fills."""
        with self._send_lock:
            s = self._script
            if s is None:
                return
            try:
                data = s.recv(65536)
            except BlockingIOError:
                return
            except OSError:
                data = b""
            if not data:
                s.close()
                self._script = None
                return
            self.script_bytes_discarded += len(data)

    def send_script(self, program: str, reconnect: bool = True) -> None:
        """Send URScript to the secondary interface (reconnecting once if that socket went away)."""
        data = program.encode("ascii")
        with self._send_lock:
            for attempt in range(2):
                if self._script is None:
                    s = self._open(self.config.script_port, "script interface")
                    s.setblocking(False)
                    self._script = s
                try:
                    self._script.setblocking(True)
                    self._script.settimeout(self.config.connect_timeout)
                    self._script.sendall(data)
                    self._script.setblocking(False)
                    return
                except OSError as exc:
                    self._script.close()
                    self._script = None
                    if attempt or not reconnect:
                        raise HardwareError(f"could not send a command to {self.config.host}:"
                                            f"{self.config.script_port} ({exc}) — check the network",
                                            ErrorKind.DISCONNECTED, self.config.host, exc) from exc


class _PeerClosed(Exception):
    pass


_CONNECTIONS: dict[tuple[str, int], URConnection] = {}
_CONNECTIONS_LOCK = threading.Lock()


def connect(config: URConfig) -> URConnection:
    """The shared (not yet acquired) connection for ``config``'s host and RTDE port: the arm and the force
    sensor of one robot use one RTDE stream.  A new config for the same address replaces an idle one."""
    key = (config.host, config.rtde_port)
    with _CONNECTIONS_LOCK:
        conn = _CONNECTIONS.get(key)
        if conn is None or (conn._users == 0 and conn.config != config):
            conn = _CONNECTIONS[key] = URConnection(config)
        return conn


# -- the arm ------------------------------------------------------------------------------------------------
def _fmt(v: Sequence[float]) -> str:
    return ",".join(f"{float(x):.6f}" for x in v)


def guarded_program(movel: str, stop_force: float, stop_accel: float) -> str:
    """The URScript of a move that the controller ends on force.

    The ``movel`` runs in a thread, which flags its end in a global; the main thread checks, once per controller
    frame (``sync()`` gives up the rest of the frame), that the move still runs and that the TCP force magnitude
    (``force()``) is below ``stop_force``. Whichever way that loop ends, it kills the motion thread and stops
    (``stopl``): the program never leaves the arm moving, and it moves no farther than the ``movel``'s target."""
    return (f"def touchreg_guarded_move():\n"
            f"  global touchreg_move_done = False\n"
            f"  thread touchreg_move_thread():\n"
            f"    {movel}\n"
            f"    touchreg_move_done = True\n"
            f"  end\n"
            f"  touchreg_move_handle = run touchreg_move_thread()\n"
            f"  while (not touchreg_move_done) and (force() < {float(stop_force):.6f}):\n"
            f"    sync()\n"
            f"  end\n"
            f"  kill touchreg_move_handle\n"
            f"  stopl({float(stop_accel):g})\n"
            f"end\n")


@dataclasses.dataclass
class _Command:
    kind: str  # "move" | "stop"
    sent: float  # time.monotonic()
    seq: int  # last package seq when sent: later packages may show it running
    target: np.ndarray | None  # ball centre, mm (moves)
    stop_force: float | None = None  # N: the program ends the move on the controller above this TCP force
    started: bool = False
    done: bool = False
    reported: bool = False  # its fault was raised to the caller


class URArm:
    """A UR arm behind :class:`~touchreg.hardware.arm.MotionArm` (tip positions in mm; see the module
    docstring for frames, motion and faults)."""

    supports_motion = True
    # a move with a stop on force that ends short of its target counts as ended on force (not "stopped short") when
    # the TCP force is still above this share of the limit at its end: the probe stays pressed after the stop, and
    # 0.8 x 30 N leaves 6 N for the reading's noise and drift
    FORCE_STOP_SHARE = 0.8

    def __init__(self, config: URConfig | URConnection) -> None:
        self.conn = config if isinstance(config, URConnection) else connect(config)
        self.config = self.conn.config
        self._tcp = np.asarray(self.config.tcp, float)
        self._lock = threading.RLock()
        self._cmd: _Command | None = None
        self._fault: tuple[ArmState, HardwareError] | None = None  # latched program faults
        self._started = False
        self.force_stopped = False  # the last move ended on its stop_force (the controller's stop)
        self.conn.add_listener(self._on_state)
        self.conn.add_lost_listener(self._on_lost)

    def start(self) -> URArm:
        if not self._started:
            self.conn.acquire()
            self._started = True
            try:
                self.conn.send_script("")  # open the script socket now: a closed port fails at start
            except HardwareError:
                self.close()
                raise
        return self

    def close(self) -> None:
        if self._started:
            self._started = False
            self.conn.release()

    @property
    def supports_stop_force(self) -> bool:
        """Whether ``start_move(..., stop_force=F)`` is offered: an e-Series controller (known once connected) with
        a TCP force reading. Not a CB3: its TCP force is estimated from the joint currents, with offsets of several
        to tens of newtons that change with the pose and the payload setting, so a stop at 30 N there would end
        free moves or come late; a CB3 cell relies on its external sensor and the safety system's force limit."""
        return self.conn.e_series and self.conn.has_force

    # -- state -------------------------------------------------------------------------------------------
    def _fresh_state(self) -> URState:
        if not self._started:
            self.start()
        st = self.conn.state
        if not self.conn.connected or st is None or time.monotonic() - st.t > self.config.deadline:
            err = self.conn.last_error
            if st is None and err is None and self.conn.wait_for(lambda: self.conn.state is not None, 2.0):
                return self._fresh_state()
            raise err or HardwareError(f"no fresh RTDE data from {self.config.host} — check the connection",
                                       ErrorKind.DISCONNECTED, self.config.host)
        return st

    @property
    def state(self) -> ArmState:
        """The arm's state for the app (never raises)."""
        if not self._started:
            return ArmState.STOPPED
        st = self.conn.state
        if not self.conn.connected or st is None or time.monotonic() - st.t > self.config.deadline:
            return ArmState.CONNECTION_LOST if self.conn.connects else ArmState.CONNECTING
        f = controller_fault(st)
        if f is not None:
            return f[0]
        if self._fault is not None:
            return self._fault[0]
        moving = st.runtime_state == RuntimeState.PLAYING or float(np.linalg.norm(st.tcp_speed[:3])) > 1e-4
        return ArmState.MOVING if moving else ArmState.READY

    @property
    def last_error(self) -> str | None:
        try:
            self._check()
        except HardwareError as exc:
            return exc.message
        return None

    def _check(self) -> URState:
        """The fresh state, or the fault as a HardwareError."""
        st = self._fresh_state()
        f = controller_fault(st)
        if f is not None:
            raise HardwareError(f"{f[1]} ({self.config.host})", ErrorKind.ARM, self.config.host)
        if self._fault is not None:
            raise self._fault[1]
        return st

    def _ball(self, st: URState) -> np.ndarray:
        R = Rotation.from_rotvec(st.tcp_pose[3:]).as_matrix()
        return (st.tcp_pose[:3] + R @ self._tcp) * MM_PER_M

    def tip_position(self) -> np.ndarray:
        """(3,) ball centre, base frame, mm (raises while the data is stale or the arm faulted)."""
        return self._ball(self._fresh_state())

    def tcp_rotation(self) -> np.ndarray:
        """(3,3) rotation base-from-TCP of the controller's TCP (the flange's orientation when the TCP set
        on the pendant has no rotation, the usual for a straight probe)."""
        return Rotation.from_rotvec(self._fresh_state().tcp_pose[3:]).as_matrix()

    # -- motion ------------------------------------------------------------------------------------------
    def _on_state(self, st: URState) -> None:
        """Follow the running command from the stream (reader thread)."""
        with self._lock:
            c = self._cmd
            if c is None or c.done:
                return
            if st.runtime_state in (RuntimeState.PLAYING, RuntimeState.PAUSING, RuntimeState.PAUSED,
                                    RuntimeState.RESUMING):
                c.started = True
                if st.runtime_state in (RuntimeState.PAUSING, RuntimeState.PAUSED) and c.kind == "move":
                    self._latch(ArmState.PROGRAM_STOPPED, "the motion was paused on the teach pendant — press "
                                                          "Stop there, then retry")
                return
            if not c.started:
                # a program stopped within one package period never shows PLAYING; the motion shows
                if c.kind == "move" and st.t > c.sent and float(np.linalg.norm(st.tcp_speed[:3])) > 1e-4:
                    c.started = True
                else:
                    return
            if float(np.linalg.norm(st.tcp_speed[:3])) > 1e-4:
                return  # still moving (decelerating)
            c.done = True  # the program ran and has ended
            if c.kind == "move" and c.target is not None and controller_fault(st) is None:
                miss = float(np.linalg.norm(self._ball(st) - c.target))
                if miss > self.config.target_tolerance and not self._ended_on_force(st, c):
                    self._latch(ArmState.PROGRAM_STOPPED,
                                f"the motion program stopped {miss:.1f} mm before its target (stopped on the "
                                f"teach pendant or by another client?) — check the robot, then retry")

    def _ended_on_force(self, st: URState, c: _Command) -> bool:
        """A move with a stop on force that ended short of its target with the TCP force still near the limit ended
        on it (noted in ``force_stopped``): the controller's stop, not someone else's."""
        if c.stop_force is None or st.tcp_force is None:
            return False
        if float(np.linalg.norm(st.tcp_force[:3])) < self.FORCE_STOP_SHARE * c.stop_force:
            return False
        self.force_stopped = True
        return True

    def _on_lost(self, err: HardwareError) -> None:
        """The connection stopped the arm itself (``stopl``): the running move is over, not 'stopped by
        someone else'; the caller saw the loss as an error from ``is_moving`` / ``tip_position``."""
        with self._lock:
            if self._cmd is not None:
                self._cmd.done = True

    def _latch(self, state: ArmState, message: str) -> None:
        self._fault = (state, HardwareError(f"{message} ({self.config.host})", ErrorKind.ARM, self.config.host))

    def _send(self, kind: str, program: str, target: np.ndarray | None, stop_force: float | None = None) -> None:
        with self._lock:  # one lock for both: the command tracked is the last one the controller got
            # a stop is followed on the stream alone (moving = speed); a move from its program's run
            self._cmd = _Command(kind, time.monotonic(), self.conn.seq, target, stop_force, done=kind == "stop")
            self.conn.send_script(program)

    def _wait_idle(self) -> None:
        """Before a new motion program: let the previous one end (stopping our own move first), so that
        the next ``PLAYING`` on the stream is the new program's."""
        def still(s: URState | None, after: float) -> bool:  # no program running (nor paused), the arm still
            # (still: a stopped program leaves the arm decelerating — stopl(0.5) from 100 mm/s for 0.2 s — and that
            # motion, seen after the next program is sent, would count as the next program running; it then "ended"
            # short of its target, planned from where the arm was not going to stop)
            return (s is not None and self.conn.generated(s) > after and s.runtime_state == RuntimeState.STOPPED
                    and float(np.linalg.norm(s.tcp_speed[:3])) <= 1e-4)

        c, st = self._cmd, self.conn.state
        if (c is None and (st is None or still(st, -np.inf))) or (c is not None and c.done and still(st, c.sent)):
            return  # still in a package since our last command (or before any: no one else's program runs)
        if c is not None and c.kind == "move" and not c.done:
            self.stop()

        since = time.monotonic()

        def idle() -> bool:  # a package received after now
            return still(self.conn.state, since)

        if not self.conn.wait_for(idle, self.config.start_timeout + self.config.deadline):
            raise HardwareError(f"a program is running on the robot ({self.config.host}) — stop it on the teach "
                                f"pendant before touchreg moves the arm", ErrorKind.ARM, self.config.host)

    def start_move(self, delta: np.ndarray, speed: float, stop_force: float | None = None) -> None:
        """Translate the ball by ``delta`` (mm, base frame) at ``speed`` (mm/s); returns at once.

        With ``stop_force`` (N; where :attr:`supports_stop_force`) the controller itself ends the move once the
        magnitude of its TCP force exceeds it, checked every controller frame (2 ms on an e-Series): the program
        runs the ``movel`` in a thread and its main loop watches ``force()``, then kills the thread and stops
        (``stopl``) whichever way the loop ended — however late this host looks at its sensor."""
        delta = np.asarray(delta, float).reshape(3)
        speed = float(speed)
        if not (np.all(np.isfinite(delta)) and np.isfinite(speed) and speed > 0):
            raise HardwareError(f"bad move: delta {delta} mm, speed {speed} mm/s", ErrorKind.ARM)
        if stop_force is not None:
            stop_force = float(stop_force)
            if not (np.isfinite(stop_force) and stop_force > 0):
                raise HardwareError(f"bad move: stop_force {stop_force} N (a positive force)", ErrorKind.ARM)
        dist = float(np.linalg.norm(delta))
        if dist > self.config.max_step:
            raise HardwareError(f"a single move of {dist:.0f} mm is refused (limit {self.config.max_step:g} mm) — "
                                f"move in shorter steps", ErrorKind.ARM)
        with self._lock:
            self._fault = None  # a new command clears the last program fault
            self.force_stopped = False
        self._check()
        if stop_force is not None and not self.supports_stop_force:
            raise HardwareError(f"{self.config.label} offers no stop on force (a CB3, or no TCP force output) — move "
                                f"without stop_force", ErrorKind.ARM, self.config.host)
        if dist == 0:
            return
        self._wait_idle()
        with self._lock:
            st = self._check()
            v = min(speed, self.config.max_speed) / MM_PER_M
            movel = (f"movel(pose_add(get_actual_tcp_pose(), p[{_fmt(delta / MM_PER_M)},0,0,0]), "
                     f"a={self.config.accel:g}, v={v:.6f})")
            if stop_force is None:
                prog = f"def touchreg_move():\n  {movel}\nend\n"
            else:
                prog = guarded_program(movel, stop_force, self.config.stop_force_accel)
            self._send("move", prog, self._ball(st) + delta, stop_force)

    def move_to(self, target: np.ndarray, speed: float) -> None:
        """Move the ball centre to ``target`` (mm, base frame) in a straight line, orientation kept (blocking)."""
        target = np.asarray(target, float).reshape(3)
        with self._lock:
            self._fault = None  # a new command clears the last program fault (as in start_move)
            st = self._check()
            here = self._ball(st)
        self.move_relative(target - here, speed)

    def move_relative(self, delta: np.ndarray, speed: float) -> None:
        """:meth:`start_move`, then wait until the motion is done (raises on a fault or a timeout)."""
        self.start_move(delta, speed)
        cmd = self._cmd
        dist = float(np.linalg.norm(delta))
        v = min(float(speed), self.config.max_speed)
        deadline = time.monotonic() + 3.0 * dist / v + 2.0 * self.config.start_timeout + 2.0
        while self.is_moving():
            if time.monotonic() > deadline:
                self.stop()
                raise HardwareError(f"a {dist:.1f} mm move did not finish in time — check the robot "
                                    f"(speed slider on the pendant?)", ErrorKind.TIMEOUT, self.config.host)
            self.conn.wait_for(lambda: False, 0.005)
        if cmd is None or cmd.kind != "move" or cmd.target is None:
            return  # nothing was sent (a zero move)
        miss = float(np.linalg.norm(self.tip_position() - cmd.target))
        if miss > self.config.target_tolerance:  # e.g. stop() from another thread (a contact monitor)
            raise HardwareError(f"the move stopped {miss:.1f} mm short of its target — it was stopped "
                                f"({self.state.value}); check the robot and the sensor, then retry", ErrorKind.ARM,
                                self.config.host)

    def is_moving(self) -> bool:
        """Whether the last command still runs.  A fault that ends our running move (safety stop, program
        stopped, connection lost) is raised once, to whoever waits on that move (a guarded move, a
        ``move_relative``); after that, and when no move of ours runs, a faulted arm is simply not moving
        (the app's status panel polls this too) and :attr:`state` tells why."""
        try:
            st = self._check()
        except HardwareError:
            with self._lock:
                c = self._cmd
                if c is not None and c.kind == "move" and not c.reported:
                    c.done = c.reported = True
                    raise
            return False
        with self._lock:
            c = self._cmd
            if self._fault is not None and c is not None and c.kind == "move" and not c.reported:
                # latched by the reader after the check above (e.g. the program stopped short as the move
                # ended): still this move's fault, not a normal end
                c.done = c.reported = True
                raise self._fault[1]
            if c is not None and not c.done and not c.started:
                if time.monotonic() - c.sent < self.config.start_timeout:
                    return True
                c.done = True  # never seen running: too short to see at this rate, or it never started
                if c.kind == "move" and c.target is not None:
                    miss = float(np.linalg.norm(self._ball(st) - c.target))
                    if miss > self.config.target_tolerance and not self._ended_on_force(st, c):
                        msgs = "; ".join(m for lvl, m, _ in self.conn.messages[-3:] if lvl <= 1)
                        self._latch(ArmState.PROGRAM_NOT_STARTED,
                                    f"the controller did not run the motion program within "
                                    f"{self.config.start_timeout:g} s — (e-Series) is the robot in remote "
                                    f"control mode?{' Controller says: ' + msgs if msgs else ''}")
                        c.reported = True
                        raise self._fault[1]  # type: ignore[index]
            if c is not None and not c.done:
                return True
        return st.runtime_state == RuntimeState.PLAYING or float(np.linalg.norm(st.tcp_speed[:3])) > 1e-4

    def stop(self) -> None:
        """Decelerate now (``stopl``); never raises — a stop that cannot be sent is recorded."""
        try:
            self._send("stop", f"stopl({self.config.accel:g})\n", None)
        except HardwareError as exc:
            with self._lock:
                self._cmd = None
            self.conn.last_error = exc

    def wait_state(self, predicate: Callable[[ArmState], bool], timeout: float) -> bool:
        """Block until ``predicate(self.state)`` (checked on every package and state change)."""
        return self.conn.wait_for(lambda: predicate(self.state), timeout)


# -- the wrist force/torque sensor ---------------------------------------------------------------------------
class URForceSensor(BufferedSensor):
    """``actual_TCP_force`` as a :class:`~touchreg.hardware.wrench.ForceSensor`: N and N·m in the robot base
    frame (already rotated by the controller, so ``frame == "base"``), one sample per RTDE package.

    On e-Series this is the wrist sensor, payload-compensated; on CB3 it is estimated from the joint
    currents (coarse: use an external sensor there).  Sample times are the controller's timestamps mapped to
    ``time.monotonic()`` with the smallest receipt offset seen (:meth:`URConnection.generated`), so a burst after a
    network hiccup keeps the controller's spacing.
    """

    device_name = "UR wrist F/T"
    frame = "base"

    def __init__(self, config: URConfig | URConnection, capacity: int = 8192) -> None:
        super().__init__(capacity=capacity)
        self.conn = config if isinstance(config, URConnection) else connect(config)
        self.url = f"ur:{self.conn.config.host}"
        self._last_t = -np.inf
        self._running = False
        self.conn.add_listener(self._on_state)
        self.conn.add_lost_listener(self._on_lost)

    def start(self) -> None:
        if self._running:
            return
        self._set_state(SensorState.CONNECTING, clear_error=True)
        try:
            self.conn.acquire()
        except HardwareError as exc:
            self._set_state(SensorState.ERROR, exc)
            raise
        self._running = True
        if not self.conn.has_force:
            self.stop()
            raise HardwareError(f"{self.conn.config.label} has no actual_TCP_force output — use an external "
                                f"force sensor", ErrorKind.OTHER, self.conn.config.host)
        if self.conn.state is not None:
            self._set_state(SensorState.STREAMING)

    def stop(self) -> None:
        if self._running:
            self._running = False
            self.conn.release()
        self._set_state(SensorState.STOPPED)

    def _on_state(self, st: URState) -> None:
        if not self._running or st.tcp_force is None:
            return
        t = max(self.conn.generated(st), self._last_t + 1e-6)
        self._last_t = t
        v = np.asarray(st.tcp_force, float) * self.conn.config.force_sign
        self._publish(np.array([t]), v[None, :])
        if self._state is not SensorState.STREAMING:
            if self._state is SensorState.DISCONNECTED:
                self._counts["reconnects"] += 1
            self._set_state(SensorState.STREAMING, clear_error=True)

    def _on_lost(self, err: HardwareError) -> None:
        if self._running:
            self._set_state(SensorState.DISCONNECTED, err)

    def _wait(self, predicate: Callable[[], bool], timeout: float) -> bool:
        with self._cond:
            return self._cond.wait_for(predicate, timeout)
