"""A fake Universal Robots controller on loopback sockets, driving a :class:`~touchreg.hardware.sim.SimulatedWorld`.

It serves what :mod:`touchreg.hardware.ur` uses, byte for byte:

* **RTDE** (a TCP port): protocol version request (only version 2 accepted), controller version, output
  setup (the types of the known names, ``NOT_FOUND`` for others — ``safety_status`` too on a CB3), start,
  pause, and then data packages at the recipe frequency; unknown request types get a text message.
* **URScript** (a second TCP port, like the secondary interface): programs ``def NAME(): ... end`` or
  single lines.  The statements it runs: ``movel(POSE, a=, v=)`` with ``POSE`` either ``p[...]`` or
  ``pose_add(get_actual_tcp_pose(), p[...])``, ``speedl([...], a, t)``, ``stopl(a)``, ``set_tcp(p[...])``,
  ``textmsg(...)``, ``sleep(t)``, ``sync()``; ``thread NAME(): ... end`` (at the program's top level),
  ``h = run NAME()``, ``kill h``, ``while COND: ... end``, ``global x = EXPR`` and ``x = EXPR``, with
  expressions of numbers, ``True``/``False``, variables, ``not``, ``and``, ``<`` and ``force()`` (the magnitude
  of the TCP force reading).  Anything else is a program error: the program does not start (and is recorded
  in ``errors``), as a real controller refuses a program that does not compile.  A new program replaces the
  running one.  Programs start ``program_start_delay`` after they arrive and run on the controller's frames
  (2 ms; 8 ms for a CB3) of the world's clock: at each frame every thread runs until it uses time (``sync``,
  ``sleep``, a motion still running) or ends; the program ends with its main thread.

The simulated world's arm carries the probe **ball centre**; the fake reports the controller's TCP
``ball - R tcp_offset`` (metres, fixed orientation ``rotvec``), ``actual_TCP_speed`` from the arm's
velocity, ``actual_TCP_force`` = the world's contact force on the ball (base frame) + a small bias + noise
(from the world's sensor configuration), and stops itself with a protective stop when that force exceeds
``protective_stop_force`` (as a cobot does).  A physics thread steps the world to ``time.monotonic()`` frame by
frame, running the program at each frame, so a thread that runs late on a loaded machine changes nothing a
program sees (a ``force()`` condition stops the arm at the frame it was first true).

Fault injection: :meth:`protective_stop`, :meth:`emergency_stop`, :meth:`stop_program` (the pendant's stop
button), :meth:`pause_program`, :meth:`drop_connections` (RTDE clients cut; ``script=True`` cuts the script
clients too, ``refuse=`` refuses new connections for a while), :meth:`delay_packets` (the stream holds its
packages for a while, then sends them in a burst), :meth:`send_raw` (bytes that are not RTDE).
"""

from __future__ import annotations

import dataclasses
import re
import select
import socket
import struct
import sys
import threading
import time

import numpy as np
from scipy.spatial.transform import Rotation

from .sim import SimulatedWorld
from .ur import (
    MM_PER_M,
    FrameReader,
    PackageType,
    RobotMode,
    RTDEProtocolError,
    RuntimeState,
    SafetyMode,
    encode_text_message,
    encode_values,
    pack_package,
)

__all__ = ["FakeURController", "OUTPUT_TYPES", "parse_statement", "ScriptError"]

OUTPUT_TYPES = {
    "timestamp": "DOUBLE", "actual_TCP_pose": "VECTOR6D", "actual_TCP_speed": "VECTOR6D",
    "actual_TCP_force": "VECTOR6D", "target_TCP_pose": "VECTOR6D", "robot_mode": "INT32",
    "safety_mode": "INT32", "safety_status": "INT32", "runtime_state": "UINT32", "speed_scaling": "DOUBLE",
    "robot_status_bits": "UINT32", "safety_status_bits": "UINT32",
}
E_SERIES_ONLY = {"safety_status"}


# -- a small URScript subset ---------------------------------------------------------------------------------
class ScriptError(Exception):
    pass


_TOKEN = re.compile(r"\s*(?:(?P<num>[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)|(?P<name>[A-Za-z_]\w*)"
                    r"|(?P<op>[()\[\],=<:])|(?P<str>\"[^\"]*\"))")
_KEYWORDS = {"and", "not", "run", "kill", "global", "thread", "while", "end", "def", "True", "False"}


def _tokens(text: str) -> list[tuple[str, str]]:
    out, i = [], 0
    text = text.strip()
    while i < len(text):
        m = _TOKEN.match(text, i)
        if not m or m.end() == i:
            raise ScriptError(f"syntax error at {text[i:i + 20]!r}")
        kind = m.lastgroup
        out.append((kind, m.group(kind)))  # type: ignore[arg-type]
        i = m.end()
        while i < len(text) and text[i].isspace():
            i += 1
    return out


class _Parser:
    """expr := conj;  conj := neg (and neg)*;  neg := not neg | cmp;  cmp := atom [< atom];
    atom := number | string | True | False | (expr) | [expr, ...] | p[expr, ...] | name(args) | name;
    args := (expr | name=expr), ..."""

    def __init__(self, tokens: list[tuple[str, str]]) -> None:
        self.t, self.i = tokens, 0

    def peek(self) -> tuple[str, str] | None:
        return self.t[self.i] if self.i < len(self.t) else None

    def at(self, value: str) -> bool:
        tok = self.peek()
        return tok is not None and tok[1] == value

    def take(self, value: str | None = None) -> tuple[str, str]:
        tok = self.peek()
        if tok is None or (value is not None and tok[1] != value):
            raise ScriptError(f"expected {value or 'more'} at token {self.i}")
        self.i += 1
        return tok

    def done(self) -> None:
        if self.peek() is not None:
            raise ScriptError(f"unexpected {self.peek()[1]!r} at token {self.i}")

    def list_(self) -> list:
        self.take("[")
        items = []
        while self.peek() and self.peek()[1] != "]":
            items.append(self.expr())
            if self.peek() and self.peek()[1] == ",":
                self.take(",")
        self.take("]")
        return items

    def expr(self):
        e = self.neg()
        while self.at("and"):
            self.take()
            e = ("and", e, self.neg())
        return e

    def neg(self):
        if self.at("not"):
            self.take()
            return ("not", self.neg())
        e = self.atom()
        if self.at("<"):
            self.take()
            e = ("lt", e, self.atom())
        return e

    def atom(self):
        kind, val = self.peek() or ("", "")
        if kind == "num":
            self.take()
            return float(val)
        if kind == "str":
            self.take()
            return val[1:-1]
        if val == "[":
            return self.list_()
        if val == "(":
            self.take("(")
            e = self.expr()
            self.take(")")
            return e
        if kind == "name" and val in ("True", "False"):
            self.take()
            return val == "True"
        if kind == "name" and val not in _KEYWORDS:
            self.take()
            if val == "p" and self.at("["):
                return ("pose", self.list_())
            if self.at("("):
                return ("call", val, *self.args())
            return ("var", val)
        raise ScriptError(f"unexpected {val!r}")

    def args(self) -> tuple[list, dict]:
        self.take("(")
        pos, kw = [], {}
        while self.peek() and self.peek()[1] != ")":
            if self.peek()[0] == "name" and self.i + 1 < len(self.t) and self.t[self.i + 1][1] == "=":
                name = self.take()[1]
                self.take("=")
                kw[name] = self.expr()
            else:
                pos.append(self.expr())
            if self.peek() and self.peek()[1] == ",":
                self.take(",")
        self.take(")")
        return pos, kw

    def name(self) -> str:
        kind, val = self.take()
        if kind != "name" or val in _KEYWORDS:
            raise ScriptError(f"expected a name, not {val!r}")
        return val


def parse_statement(line: str) -> tuple[str, list, dict]:
    """``name(args)`` -> (name, positional, keyword); nested calls stay as ("call", name, pos, kw) tuples."""
    p = _Parser(_tokens(line))
    e = p.expr()
    if p.peek() is not None or not (isinstance(e, tuple) and e[0] == "call"):
        raise ScriptError(f"not a function call: {line!r}")
    return e[1], e[2], e[3]


KNOWN_STATEMENTS = {"movel", "speedl", "stopl", "set_tcp", "textmsg", "sleep", "sync"}
KNOWN_FUNCTIONS = {"get_actual_tcp_pose", "pose_add", "force"}  # inside expressions


def _opens_block(line: str) -> bool:
    return line.endswith(":") and not line.startswith(("else", "elif"))


def split_program(text: str) -> list[list[str]]:
    """Complete programs in ``text``: each ``def ...: ... end`` block's body (nested blocks kept, with their
    ``end`` lines), or one bare line."""
    progs: list[list[str]] = []
    body: list[str] | None = None
    depth = 0
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        if body is None:
            if line.startswith("def ") and line.endswith(":"):
                body, depth = [], 0
            else:
                progs.append([line])
        elif line == "end" and depth == 0:
            progs.append(body)
            body = None
        else:
            depth += 1 if _opens_block(line) else -1 if line == "end" else 0
            body.append(line)
    if body is not None:
        raise ScriptError("a def block without end")
    return progs


def program_complete(text: str) -> bool:
    """Whether every ``def`` block in ``text`` has its closing ``end`` (a program may arrive in pieces)."""
    try:
        split_program(text)
    except ScriptError:
        return False
    return True


def _check_calls(e) -> None:
    """Refuse an expression that calls a function the fake does not know (a real controller's compiler would)."""
    if isinstance(e, tuple):
        if e[0] == "call":
            if e[1] not in KNOWN_FUNCTIONS:
                raise ScriptError(f"unknown function {e[1]}")
            for x in (*e[2], *e[3].values()):
                _check_calls(x)
        elif e[0] in ("pose",):
            for x in e[1]:
                _check_calls(x)
        else:
            for x in e[1:]:
                _check_calls(x)
    elif isinstance(e, list):
        for x in e:
            _check_calls(x)


@dataclasses.dataclass
class Program:
    """A compiled program: the main body and its threads (``thread NAME(): ... end`` at the top level)."""

    main: list
    threads: dict[str, list]


def _statement(line: str):
    """One simple statement -> a node: ("call", name, pos, kw), ("assign", name, expr, is_global),
    ("run", name, thread, is_global) or ("kill", name)."""
    p = _Parser(_tokens(line))
    first = p.peek() or ("", "")
    if first[1] == "kill":
        p.take()
        node = ("kill", p.name())
        p.done()
        return node
    is_global = first[1] == "global"
    if is_global:
        p.take()
    if p.i + 1 < len(p.t) and p.t[p.i][0] == "name" and p.t[p.i + 1][1] == "=":
        name = p.name()
        p.take("=")
        if p.at("run"):
            p.take()
            thread = p.name()
            p.take("(")
            p.take(")")
            p.done()
            return ("run", name, thread, is_global)
        e = p.expr()
        p.done()
        _check_calls(e)
        return ("assign", name, e, is_global)
    if is_global:
        raise ScriptError(f"global without an assignment: {line!r}")
    name, pos, kw = parse_statement(line)
    if name not in KNOWN_STATEMENTS:
        raise ScriptError(f"unknown function {name}")
    for x in (*pos, *kw.values()):
        _check_calls(x)
    return ("call", name, pos, kw)


def compile_program(lines: list[str]) -> Program:
    """A program body (from :func:`split_program`) -> :class:`Program`; :class:`ScriptError` on anything outside
    the subset: blocks are ``thread NAME():`` (top level only) and ``while EXPR:``, each closed by ``end``."""
    threads: dict[str, list] = {}

    def block(i: int, top: bool) -> tuple[list, int]:
        out: list = []
        while i < len(lines):
            line = lines[i]
            if line == "end":
                return out, i + 1
            m_thread = re.fullmatch(r"thread\s+([A-Za-z_]\w*)\s*\(\s*\)\s*:", line)
            if m_thread:
                if not top:
                    raise ScriptError(f"a thread must be defined at the top level of the program: {line!r}")
                body, i = block(i + 1, False)
                threads[m_thread.group(1)] = body
                continue
            if line.startswith("while ") and line.endswith(":"):
                p = _Parser(_tokens(line[len("while "):-1]))
                cond = p.expr()
                p.done()
                _check_calls(cond)
                body, i = block(i + 1, False)
                out.append(("while", cond, body))
                continue
            if _opens_block(line):
                raise ScriptError(f"unknown block {line!r}")
            out.append(_statement(line))
            i += 1
        if not top:
            raise ScriptError("a block without end")
        return out, i

    main, _ = block(0, True)
    for node in _walk(main, threads):
        if node[0] == "run" and node[2] not in threads:
            raise ScriptError(f"run of an undefined thread {node[2]}")
    return Program(main, threads)


def _walk(main: list, threads: dict[str, list]):
    stack = [main, *threads.values()]
    while stack:
        for node in stack.pop():
            yield node
            if node[0] == "while":
                stack.append(node[2])


@dataclasses.dataclass
class _Frame:
    body: list  # the thread's body, or a while loop's (its while node stays current in the frame below)
    i: int = 0


@dataclasses.dataclass
class _ScriptThread:
    """One running URScript thread of the fake controller: a stack of blocks and what it waits for."""

    name: str
    frames: list[_Frame]
    handle: int = 0
    locals: dict = dataclasses.field(default_factory=dict)
    wait_motion: bool = False  # a movel/speedl of this thread runs until the arm stops
    wake: float = -np.inf  # sleep() until this controller time


MAX_STEPS_PER_FRAME = 1000  # a thread that runs this many statements without using time "used too much time"


# -- the controller ------------------------------------------------------------------------------------------
@dataclasses.dataclass
class _Client:
    sock: socket.socket
    kind: str  # "rtde" | "script"
    reader: FrameReader | None = None
    recipe: tuple[tuple[str, ...], tuple[str, ...], int] | None = None  # names, types, id
    period: float = 0.008
    streaming: bool = False
    next_t: float = 0.0
    held: list | None = None
    version: int | None = None
    rx: bytearray = dataclasses.field(default_factory=bytearray)


class FakeURController:
    """See the module docstring.  ``world`` must be built with ``realtime=True`` and not started: the fake
    steps it itself."""

    def __init__(self, world: SimulatedWorld, *, series: str = "e", tcp_offset: tuple[float, float, float] = (
            0.0, 0.0, 0.12), rotvec: tuple[float, float, float] = (0.0, np.pi, 0.0),
            protective_stop_force: float | None = 150.0, program_start_delay: float = 0.02,
            decelerate: bool = False,
            force_bias: tuple[float, float, float] = (0.3, -0.2, 0.5), seed: int = 0,
            host: str = "127.0.0.1", physics_hz: float = 500.0) -> None:
        if series not in ("e", "cb3"):
            raise ValueError("series must be 'e' or 'cb3'")
        self.world = world
        self.series = series
        self.version = (5, 12, 2, 1101534) if series == "e" else (3, 15, 8, 106339)
        self.max_hz = 500.0 if series == "e" else 125.0
        self.tcp_offset = np.asarray(tcp_offset, float)
        self.rotvec = np.asarray(rotvec, float)
        self._R = Rotation.from_rotvec(self.rotvec).as_matrix()
        self.protective_stop_force = protective_stop_force
        self.program_start_delay = program_start_delay
        # a stop ramps the speed down, as a controller does (the arm moves on for v / a): stopl(a) at a, blocking
        # its program until the arm is still, and a new program that replaces a moving one at 0.5 m/s²; False: both
        # stop at once (what the tests of the contact chain were written against)
        self.decelerate = decelerate
        self.force_bias = np.asarray(force_bias, float)
        self.rng = np.random.default_rng(seed)
        self.host = host
        self.physics_period = 1.0 / physics_hz
        # the controller's frame: programs run (and force() is read) at these instants of the world's clock
        self.frame = 1.0 / (500.0 if series == "e" else 125.0)
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._clients: list[_Client] = []
        self.t0 = time.monotonic()
        self.robot_mode = RobotMode.RUNNING
        self.safety_mode = SafetyMode.NORMAL
        self.runtime_state = RuntimeState.STOPPED
        self._program: Program | None = None
        self._script_threads: list[_ScriptThread] = []  # the running program's threads, main first
        self._globals: dict = {}
        self._next_handle = 0
        self._program_at = 0.0  # when the pending program starts
        self._program_paused = False
        self._refuse_until = 0.0
        self._hold_until = 0.0
        self.programs: list[str] = []  # every program received (text)
        self.statements: list[tuple[str, list, dict]] = []  # every statement run (calls; run/kill by name)
        # every program received: (its text, the arm's speed then, mm/s): a host sends a motion while the arm is still
        self.received: list[tuple[str, float]] = []
        self.frames_run = 0  # controller frames in which a program ran
        self.errors: list[str] = []  # program errors (not started)
        self.handshakes: list[dict] = []  # per RTDE setup: protocol, names, frequency
        self.packages_sent = 0
        self.rtde_connections = 0
        self.script_connections = 0
        self.fault_log: list[tuple[float, str]] = []  # (time.monotonic(), what) of injected/own faults
        self._listen_rtde = self._listener()
        self._listen_script = self._listener()
        self.rtde_port = self._listen_rtde.getsockname()[1]
        self.script_port = self._listen_script.getsockname()[1]

    def _listener(self) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((self.host, 0))
        s.listen(4)
        s.setblocking(False)
        return s

    @property
    def spec(self) -> str:
        """The ``--arm`` / ``--ft`` spec that reaches this fake."""
        return f"ur:{self.host}?rtde_port={self.rtde_port}&script_port={self.script_port}"

    # -- lifecycle -------------------------------------------------------------------------------------
    def start(self) -> FakeURController:
        self.contact_force()  # the first mesh query compiles the kernels: not inside the served threads
        self._stop.clear()
        for fn, name in ((self._physics, "fake-ur-physics"), (self._serve, "fake-ur-net")):
            t = threading.Thread(target=fn, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(2.0)
        self._threads.clear()
        with self._lock:
            for c in self._clients:
                c.sock.close()
            self._clients.clear()
        self._listen_rtde.close()
        self._listen_script.close()

    def __enter__(self) -> FakeURController:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- what the controller reports ------------------------------------------------------------------------
    @property
    def arm(self):
        return self.world.arm

    def ball_mm(self) -> np.ndarray:
        return self.world.arm.true_tip_position()

    def tcp_pose(self) -> np.ndarray:
        """(6,) controller TCP pose: metres + rotation vector."""
        return np.concatenate([self.ball_mm() / MM_PER_M - self._R @ self.tcp_offset, self.rotvec])

    def speed_mm_s(self) -> float:
        with self.world._lock:
            return float(np.linalg.norm(self.world.arm.velocities_at(np.array(self.world.time))))

    def contact_force(self) -> np.ndarray:
        """(3,) force of the part on the ball [N], base frame, no noise."""
        with self.world._lock:
            arm = self.world.arm
            t = np.array([self.world.time])
            return self.world.contact_force(arm.positions_at(t), arm.velocities_at(t))[0]

    def _tcp_force(self, f: np.ndarray | None = None) -> np.ndarray:
        """(3,) the controller's TCP force reading [N]: the contact force + bias + noise (10x on a CB3, where it is
        estimated from the joint currents). RTDE's ``actual_TCP_force`` and URScript's ``force()`` both read it."""
        f = self.contact_force() if f is None else f
        noise = self.rng.normal(0.0, self.world.sensor_config.noise_force, 3) * (1.0 if self.series == "e" else 10.0)
        return f + self.force_bias + noise

    def _values(self, names: tuple[str, ...]) -> list:
        with self._lock, self.world._lock:
            arm, w = self.world.arm, self.world
            t = np.array([w.time])
            vel = arm.velocities_at(t)[0] / MM_PER_M
            f = self.contact_force()
            cfg = w.sensor_config
            force = self._tcp_force(f)
            torque = np.cross(self._R @ self.tcp_offset, f) + self.rng.normal(0.0, cfg.noise_torque, 3)
            vals = {"timestamp": time.monotonic() - self.t0, "actual_TCP_pose": self.tcp_pose(),
                    "target_TCP_pose": self.tcp_pose(), "actual_TCP_speed": np.concatenate([vel, np.zeros(3)]),
                    "actual_TCP_force": np.concatenate([force, torque]), "robot_mode": int(self.robot_mode),
                    "safety_mode": int(self.safety_mode), "safety_status": int(self.safety_mode),
                    "runtime_state": int(self.runtime_state), "speed_scaling": 1.0, "robot_status_bits": 0b11,
                    "safety_status_bits": 1}
            return [vals[n] for n in names]

    # -- fault injection ----------------------------------------------------------------------------------------
    def _log(self, what: str) -> None:
        self.fault_log.append((time.monotonic(), what))

    def _halt(self, runtime: RuntimeState = RuntimeState.STOPPED) -> None:
        self.world.arm.stop()
        self._program = None
        self._script_threads = []
        self._program_paused = False
        self.runtime_state = runtime

    def protective_stop(self) -> None:
        with self._lock:
            self._log("protective_stop")
            self.safety_mode = SafetyMode.PROTECTIVE_STOP
            self._halt()

    def unlock_protective_stop(self) -> None:
        with self._lock:
            self.safety_mode = SafetyMode.NORMAL

    def emergency_stop(self) -> None:
        with self._lock:
            self._log("emergency_stop")
            self.safety_mode = SafetyMode.ROBOT_EMERGENCY_STOP
            self.robot_mode = RobotMode.POWER_OFF
            self._halt()

    def release_emergency_stop(self) -> None:
        """E-stop released and the robot powered on again with its brakes released."""
        with self._lock:
            self.safety_mode = SafetyMode.NORMAL
            self.robot_mode = RobotMode.RUNNING

    def stop_program(self) -> None:
        """The pendant's stop button."""
        with self._lock:
            self._log("stop_program")
            self._halt()

    def pause_program(self) -> None:
        with self._lock:
            self._log("pause_program")
            if self._program is not None:
                self.world.arm.stop()
                self._program_paused = True
                self.runtime_state = RuntimeState.PAUSED

    def drop_connections(self, script: bool = False, refuse: float = 0.0) -> None:
        """Cut the RTDE clients (and the script clients); refuse new connections for ``refuse`` seconds."""
        with self._lock:
            self._log("drop")
            self._refuse_until = time.monotonic() + refuse
            keep = []
            for c in self._clients:
                if c.kind == "rtde" or script:
                    try:
                        c.sock.shutdown(socket.SHUT_RDWR)
                    except OSError:
                        pass
                    c.sock.close()
                else:
                    keep.append(c)
            self._clients = keep

    def delay_packets(self, seconds: float) -> None:
        """Hold every RTDE package for ``seconds``, then send the held ones at once."""
        with self._lock:
            self._log("delay")
            self._hold_until = time.monotonic() + seconds

    def send_raw(self, data: bytes) -> None:
        """Write bytes on every RTDE connection (garbage, or a hand-made package)."""
        with self._lock:
            for c in self._clients:
                if c.kind == "rtde":
                    c.sock.sendall(data)

    def wait(self, predicate, timeout: float) -> bool:
        """Poll ``predicate()`` until true or ``timeout`` (tests)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return True
            time.sleep(0.002)
        return bool(predicate())

    # -- physics and programs ----------------------------------------------------------------------------------
    def _physics(self) -> None:
        while not self._stop.wait(self.physics_period):
            try:
                with self._lock, self.world._lock:
                    self._advance(time.monotonic())
            except Exception as exc:  # noqa: BLE001 - a fake must not die silently in a test
                print(f"FakeURController physics: {exc!r}", file=sys.stderr)

    def _advance(self, now: float) -> None:
        """Step the world to ``now`` frame by frame, running the program at every frame boundary: however late
        this thread runs on a loaded machine, the program sees the arm and the force at the frame instants."""
        w = self.world
        if self._program is None and not w.arm.is_moving():
            if now > w.time:  # nothing runs and nothing moves: no frame to see (a long first step, an idle fake)
                w.step(now - w.time)
            return
        while w.time < now:
            k = np.floor(w.time / self.frame + 1e-9) + 1.0
            t_next = min(now, k * self.frame)
            w.step(t_next - w.time)
            self._check_force()
            if t_next == k * self.frame:
                self._run_program(t_next)

    def _check_force(self) -> None:
        t_prev, self._force_checked = getattr(self, "_force_checked", self.world.time), self.world.time
        if self.protective_stop_force is None or not self.world.arm.is_moving():
            return
        limit = self.protective_stop_force
        if float(np.linalg.norm(self.contact_force())) <= limit:
            return
        # A controller checks every 2 ms in real time; this thread may run late on a loaded machine. Put the
        # arm where the limit was crossed (bisection on the known trajectory), as the controller would stop it.
        arm, w = self.world.arm, self.world
        lo, hi = t_prev, w.time
        for _ in range(30):
            mid = 0.5 * (lo + hi)
            p = arm.positions_at(np.array([mid]))
            if float(np.linalg.norm(w.contact_force(p, arm.velocities_at(np.array([mid])))[0])) > limit:
                hi = mid
            else:
                lo = mid
        p_stop = arm.positions_at(np.array(hi))
        self._log("protective_stop (force limit)")
        self.safety_mode = SafetyMode.PROTECTIVE_STOP
        self._halt()
        arm.teleport(p_stop)

    def _run_program(self, t: float) -> None:
        """One controller frame at time ``t``: every thread of the program runs until it uses time (sync, sleep,
        a motion that is still running) or ends; the program ends with its main thread."""
        if self._program is None or self._program_paused or t < self._program_at:
            return
        self.runtime_state = RuntimeState.PLAYING
        self.frames_run += 1
        try:
            for th in list(self._script_threads):
                if th in self._script_threads:  # (not killed earlier in this frame)
                    self._run_thread(th, t)
                if self._program is None:
                    return  # halted by a statement (a runtime error)
        except (ScriptError, IndexError, ValueError, TypeError, KeyError) as exc:  # a runtime error stops it
            self.errors.append(f"runtime error: {exc}")
            self._halt()
            return
        if not self._script_threads or self._script_threads[0].name != "":
            self._program = None  # the main thread ended: so does the program, with any thread still running
            self._script_threads = []
            self.runtime_state = RuntimeState.STOPPED

    def _run_thread(self, th: _ScriptThread, t: float) -> None:
        arm = self.world.arm
        for _ in range(MAX_STEPS_PER_FRAME):
            if th.wait_motion:
                if arm.is_moving():
                    return
                th.wait_motion = False
            if t < th.wake:
                return
            node = self._next(th)
            if node is None:
                self._script_threads.remove(th)
                return
            if node[0] == "step":
                continue
            if self._exec(th, node, t):
                return
        raise ScriptError(f"thread {th.name or 'main'} used too much time without sync()")

    def _next(self, th: _ScriptThread):
        """The thread's next simple statement, ("step",) after a loop condition was evaluated, None at its end."""
        while th.frames:
            f = th.frames[-1]
            if f.i >= len(f.body):
                th.frames.pop()  # the thread's body: it ends; a loop's body: its while node is evaluated again
                continue
            node = f.body[f.i]
            if node[0] == "while":
                if self._truth(self._eval(node[1], th)):
                    th.frames.append(_Frame(node[2]))
                else:
                    f.i += 1
                return ("step",)
            f.i += 1
            return node
        return None

    @staticmethod
    def _truth(v) -> bool:
        if not isinstance(v, bool):
            raise ScriptError(f"a condition must be True or False, not {v!r}")
        return v

    def _exec(self, th: _ScriptThread, node: tuple, t: float) -> bool:
        """Run one statement; True if it used this frame's time."""
        kind = node[0]
        if kind == "assign":
            _, name, e, is_global = node
            value = self._eval(e, th)
            (self._globals if is_global or name in self._globals else th.locals)[name] = value
            return False
        if kind == "run":
            _, name, thread, is_global = node
            self.statements.append(("run", [thread], {}))
            self._next_handle += 1
            new = _ScriptThread(thread, [_Frame(self._program.threads[thread])], handle=self._next_handle)
            self._script_threads.append(new)
            (self._globals if is_global or name in self._globals else th.locals)[name] = new.handle
            return False
        if kind == "kill":
            handle = self._lookup(node[1], th)
            self.statements.append(("kill", [node[1]], {}))
            self._script_threads = [x for x in self._script_threads if x.handle != handle or x.name == ""]
            return False
        _, name, pos, kw = node
        self.statements.append((name, pos, kw))
        return self._execute(th, t, name, pos, kw)

    def _lookup(self, name: str, th: _ScriptThread | None):
        if th is not None and name in th.locals:
            return th.locals[name]
        if name in self._globals:
            return self._globals[name]
        raise ScriptError(f"variable {name} is not defined")

    def _eval(self, e, th: _ScriptThread | None = None):
        if isinstance(e, tuple) and e[0] == "pose":
            return np.asarray([self._eval(x, th) for x in e[1]], float)
        if isinstance(e, tuple) and e[0] == "call":
            _, name, pos, kw = e
            if name == "get_actual_tcp_pose" and not pos:
                return self.tcp_pose()
            if name == "pose_add" and len(pos) == 2:
                a, b = (np.asarray(self._eval(x, th), float) for x in pos)
                rot = Rotation.from_rotvec(a[3:]) * Rotation.from_rotvec(b[3:])
                return np.concatenate([a[:3] + b[:3], rot.as_rotvec()])
            if name == "force" and not pos and not kw:
                return float(np.linalg.norm(self._tcp_force()))  # |F| of the TCP force, read now
            raise ScriptError(f"unknown function {name}")
        if isinstance(e, tuple) and e[0] == "var":
            return self._lookup(e[1], th)
        if isinstance(e, tuple) and e[0] == "not":
            return not self._truth(self._eval(e[1], th))
        if isinstance(e, tuple) and e[0] == "and":
            return self._truth(self._eval(e[1], th)) and self._truth(self._eval(e[2], th))
        if isinstance(e, tuple) and e[0] == "lt":
            a, b = self._eval(e[1], th), self._eval(e[2], th)
            if not all(isinstance(x, float) for x in (a, b)):
                raise ScriptError(f"< compares numbers, not {a!r} and {b!r}")
            return a < b
        if isinstance(e, list):
            return np.asarray([self._eval(x, th) for x in e], float)
        return e

    def _execute(self, th: _ScriptThread, t: float, name: str, pos: list, kw: dict) -> bool:
        """Run one call statement; True if it used this frame's time (a motion then blocks its thread)."""
        arm = self.world.arm
        if name == "movel":
            pose = self._eval(pos[0])
            turn = Rotation.from_rotvec(pose[3:]).inv() * Rotation.from_rotvec(self.rotvec)
            if np.linalg.norm(turn.as_rotvec()) > 1e-4:
                raise ScriptError("movel with another orientation: the fake keeps the tool orientation fixed")
            v = float(kw.get("v", pos[3] if len(pos) > 3 else 0.25))
            target = (pose[:3] + self._R @ self.tcp_offset) * MM_PER_M
            delta = target - self.ball_mm()
            if np.linalg.norm(delta) > 0:
                arm.start_move(delta, v * MM_PER_M)
                th.wait_motion = True
                return True
        elif name == "speedl":
            xd = self._eval(pos[0])
            dur = float(kw.get("t", pos[2] if len(pos) > 2 else 0.0))
            speed = float(np.linalg.norm(xd[:3]))
            if speed > 0 and dur > 0:
                arm.start_move(xd[:3] * dur * MM_PER_M, speed * MM_PER_M)
                th.wait_motion = True
                return True
        elif name == "stopl":
            a = float(self._eval(pos[0])) if pos else 0.0
            if self.decelerate and a > 0 and arm.is_moving():
                arm.stop(a * MM_PER_M)
                th.wait_motion = True
                return True
            arm.stop()
        elif name == "set_tcp":
            self.tcp_offset = self._eval(pos[0])[:3].copy()  # the ball stays; the reported TCP moves
        elif name == "sleep":
            th.wake = t + float(pos[0])
            return True
        elif name == "sync":
            return True  # the rest of this frame
        return False  # textmsg: nothing to do

    def _receive_script(self, text: str) -> None:
        try:
            progs = split_program(text)
            compiled = [compile_program(body) for body in progs]  # all or nothing, as a controller compiles
        except ScriptError as exc:
            self.errors.append(f"{exc}: {text!r}")
            return
        with self._lock:
            for body, prog in zip(progs, compiled, strict=True):
                self.programs.append("\n".join(body))
                self.received.append((self.programs[-1], self.speed_mm_s()))
                if self.safety_mode != SafetyMode.NORMAL or self.robot_mode != RobotMode.RUNNING:
                    self.errors.append(f"program refused in {self.safety_mode.name} / {self.robot_mode.name}")
                    continue
                self.world.arm.stop(500.0 if self.decelerate else None)  # a new program replaces the running one
                self._program = prog
                self._script_threads = [_ScriptThread("", [_Frame(prog.main)])]
                self._globals = {}
                self._program_paused = False
                self._program_at = time.monotonic() + self.program_start_delay
                self.runtime_state = RuntimeState.STOPPED

    # -- network ------------------------------------------------------------------------------------------------
    def _serve(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                clients = list(self._clients)
            socks = [self._listen_rtde, self._listen_script] + [c.sock for c in clients]
            now = time.monotonic()
            waits = [max(0.0, c.next_t - now) for c in clients if c.streaming]
            timeout = min([0.01, *waits])
            try:
                ready, _, _ = select.select(socks, [], [], timeout)
            except (OSError, ValueError):  # a socket closed by a fault injection
                self._prune()
                continue
            for s in ready:
                if s is self._listen_rtde or s is self._listen_script:
                    self._accept(s)
                    continue
                c = next((c for c in clients if c.sock is s), None)
                if c is not None:
                    self._on_readable(c)
            now = time.monotonic()
            for c in clients:
                if c.streaming and now >= c.next_t:
                    self._stream(c, now)

    def _prune(self) -> None:
        with self._lock:
            self._clients = [c for c in self._clients if c.sock.fileno() >= 0]

    def _accept(self, listener: socket.socket) -> None:
        try:
            sock, _ = listener.accept()
        except (BlockingIOError, OSError):
            return
        if time.monotonic() < self._refuse_until:
            sock.close()
            return
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setblocking(True)
        sock.settimeout(1.0)
        kind = "rtde" if listener is self._listen_rtde else "script"
        c = _Client(sock, kind, FrameReader() if kind == "rtde" else None)
        with self._lock:
            self._clients.append(c)
            if kind == "rtde":
                self.rtde_connections += 1
            else:
                self.script_connections += 1

    def _drop(self, c: _Client) -> None:
        with self._lock:
            if c in self._clients:
                self._clients.remove(c)
        c.sock.close()

    def _on_readable(self, c: _Client) -> None:
        try:
            data = c.sock.recv(65536)
        except OSError:
            data = b""
        if not data:
            self._drop(c)
            return
        if c.kind == "script":
            c.rx += data
            text = c.rx.decode("ascii", "replace")
            # run only complete programs: a def block waits for its end line
            cut = text.rfind("\n")
            if cut < 0:
                return
            head, rest = text[:cut + 1], text[cut + 1:]
            if not program_complete(head):
                return
            c.rx = bytearray(rest.encode())
            self._receive_script(head)
            return
        try:
            for ptype, payload in c.reader.feed(data):  # type: ignore[union-attr]
                self._request(c, ptype, payload)
        except (RTDEProtocolError, struct.error, IndexError, UnicodeDecodeError) as exc:
            self._send(c, PackageType.TEXT_MESSAGE, encode_text_message(1, f"bad request: {exc}", "fake"))
            self._drop(c)

    def _send(self, c: _Client, ptype: int, payload: bytes = b"") -> None:
        try:
            c.sock.sendall(pack_package(ptype, payload))
        except OSError:
            self._drop(c)

    def _request(self, c: _Client, ptype: int, payload: bytes) -> None:
        if ptype == PackageType.REQUEST_PROTOCOL_VERSION:
            (ver,) = struct.unpack(">H", payload[:2])
            c.version = ver
            self._send(c, ptype, bytes([1 if ver == 2 else 0]))
        elif ptype == PackageType.GET_URCONTROL_VERSION:
            self._send(c, ptype, struct.pack(">IIII", *self.version))
        elif ptype == PackageType.SETUP_OUTPUTS:
            (hz,) = struct.unpack(">d", payload[:8])
            names = tuple(payload[8:].decode("ascii").split(","))
            types = tuple("NOT_FOUND" if n not in OUTPUT_TYPES or (n in E_SERIES_ONLY and self.series != "e")
                          else OUTPUT_TYPES[n] for n in names)
            self.handshakes.append({"protocol": c.version, "names": names, "frequency": hz})
            if "NOT_FOUND" in types or not 0 < hz <= self.max_hz:
                c.recipe = None
                rid = 0
            else:
                rid = 1 if c.recipe is None else c.recipe[2] + 1
                c.recipe = (names, types, rid)
                c.period = 1.0 / hz
            self._send(c, ptype, bytes([rid]) + ",".join(types).encode())
        elif ptype == PackageType.START:
            ok = c.recipe is not None
            self._send(c, ptype, bytes([int(ok)]))
            if ok:
                c.streaming, c.next_t = True, time.monotonic()
        elif ptype == PackageType.PAUSE:
            c.streaming = False
            self._send(c, ptype, b"\x01")
        else:
            self._send(c, PackageType.TEXT_MESSAGE,
                       encode_text_message(1, f"request type {ptype} not supported by the fake", "fake"))

    def _stream(self, c: _Client, now: float) -> None:
        names, types, rid = c.recipe  # type: ignore[misc]
        vals = self._values(names)
        if "timestamp" in names:  # the controller's clock ticks evenly, whatever this thread's jitter
            vals[names.index("timestamp")] = c.next_t - self.t0
        pkg = pack_package(PackageType.DATA_PACKAGE, bytes([rid]) + encode_values(types, vals))
        # the controller's clock does not stall with this thread: catch up on short stalls (the client sees a
        # burst with the right timestamps, as after a network hiccup); skip ahead after long ones
        c.next_t = c.next_t + c.period if now - c.next_t < 50 * c.period else now + c.period
        if now < self._hold_until:
            if c.held is None:
                c.held = []
            c.held.append(pkg)
            return
        data = b"".join(c.held or []) + pkg
        c.held = None
        try:
            c.sock.sendall(data)
            self.packages_sent += 1
        except OSError:
            self._drop(c)
