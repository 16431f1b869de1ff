"""The hardware the app talks to: a force/torque sensor, an arm and a contact detector.

``--ft sim --arm sim`` (the default) builds a :class:`touchreg.hardware.sim.SimulatedWorld` with a hidden
true pose of the object drawn as in the paper's simulations (``core.simulation.draw_world``: the
human-guided prior, yaw anywhere in +-180 deg, or the automatic one); its arm starts above the part.
``--ft robotiq:URL|ascii:URL|netft:HOST --arm manual`` is the human-guided set-up with real hardware: the
operator jogs the robot with its teach pendant and types the tip position.

Frames: the sensor is always wrapped in :class:`touchreg.hardware.frames.RobotFrameSensor` (:func:`frame_sensor`),
so every wrench the rig, its detector and the guarded moves see is in robot axes: the arm's
``tcp_rotation()`` (identity for the manual arm) times the mount rotation (``ft_mount``, ``--ft-mount``).

A monitor thread (``realtime``) polls the contact detector every 5 ms. The detector works on the force
magnitude (in the human-guided mode the approach direction is whatever the operator chose). At an onset it
stops a running jog and records the *pending contact*: the tip position at detection, which is what the
operator confirms. A pending contact stays valid until it is confirmed, replaced by a new onset, or the
tip moves more than ``pending_radius`` away from it. Guarded moves (the automatic mode, the simulated
operator) run their own two-speed detector and report the fine-phase position, as the paper's robot did.

Without ``realtime`` (tests) nothing runs in the background: the caller steps the simulated world (a
guarded move steps it itself) and calls :meth:`Rig.poll`.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, replace

import numpy as np

from ..hardware.arm import GuardedMoveConfig, GuardedMoveResult, ManualArm, guarded_move
from ..hardware.contact import ContactConfig, ContactDetector, ContactEvent, ContactEventKind, DetectorState
from ..hardware.errors import ErrorKind, HardwareError
from ..hardware.frames import RobotFrameSensor, ToolLoad, parse_rotation
from ..hardware.sim import SimArmConfig, SimSensorConfig, SimulatedWorld
from ..hardware.wrench import SensorState

# Guarded moves for the app: the coarse phase faster than the hardware default (20 units/s; its
# overtravel, ~0.7, stays below the 1.0 retract), the fine phase at the default 1 unit/s: the reported
# contact then lies ~0.06 inside the surface (hardware/README.md). At 3 units/s that bias was ~0.12 and
# a declared convergence on object B came out 1.06 deg off (tolerance 1 deg).
APP_GUARDED = GuardedMoveConfig(coarse_speed=20.0, fine_speed=1.0, retract=1.0, max_travel=60.0, back_off=0.5)
DEFAULT_MAX_SPEED = 100.0  # length units (mm) per second: every motion the app commands is clamped to this


@dataclass(frozen=True)
class Workspace:
    """An axis-aligned box in robot coordinates that no commanded motion leaves (see :class:`Rig`)."""

    lo: np.ndarray
    hi: np.ndarray

    @classmethod
    def parse(cls, text: str) -> Workspace:
        """``xmin,xmax,ymin,ymax,zmin,zmax`` (the ``--workspace`` flag)."""
        try:
            v = [float(x) for x in str(text).replace(" ", "").split(",")]
        except ValueError:
            v = []
        if len(v) != 6 or not np.all(np.isfinite(v)) or v[0] >= v[1] or v[2] >= v[3] or v[4] >= v[5]:
            raise HardwareError(f"--workspace {text!r}: give xmin,xmax,ymin,ymax,zmin,zmax (robot frame, mesh "
                                "units) with each min below its max, e.g. -150,150,-150,150,0,200")
        return cls(np.array(v[0::2]), np.array(v[1::2]))

    def contains(self, p, tol: float = 1e-9) -> bool:
        p = np.asarray(p, float)
        return bool(np.all(p >= self.lo - tol) and np.all(p <= self.hi + tol))

    def reach(self, p, delta) -> float:
        """Largest t in [0, 1] with ``p + t delta`` inside the box (0 if ``p`` is outside)."""
        p, d = np.asarray(p, float), np.asarray(delta, float)
        if not self.contains(p):
            return 0.0
        t = 1.0
        for k in range(3):
            if d[k] > 0:
                t = min(t, (self.hi[k] - p[k]) / d[k])
            elif d[k] < 0:
                t = min(t, (self.lo[k] - p[k]) / d[k])
        return max(0.0, t)

    def describe(self) -> str:
        return ", ".join(f"{a} in [{lo:.1f}, {hi:.1f}]" for a, lo, hi in zip("xyz", self.lo, self.hi, strict=True))

    def text(self) -> str:
        return ",".join(f"{v:g}" for pair in zip(self.lo, self.hi, strict=True) for v in pair)


class _LimitedArm:
    """The arm as a guarded move sees it: every move clipped to the workspace and the speed limit, and
    refused once Stop was pressed (the rig's motion generation changed) — so Stop ends a guarded move in
    any phase (approach, retract, fine approach, back-off), not only its current segment."""

    def __init__(self, rig: Rig, generation: int) -> None:
        self._rig, self._gen, self.clipped = rig, generation, False

    def __getattr__(self, name):
        return getattr(self._rig.arm, name)

    @property
    def clock(self) -> _LimitedArm:
        return self  # guarded_move waits through this clock: every wait sees Stop (e.g. the rest-bias wait)

    def now(self) -> float:
        c = getattr(self._rig.arm, "clock", None)
        return c.now() if c is not None else time.monotonic()

    def sleep(self, dt: float) -> None:
        self._check()
        c = getattr(self._rig.arm, "clock", None)
        c.sleep(dt) if c is not None else time.sleep(dt)
        self._check()

    def _check(self) -> None:
        if self._rig._generation != self._gen:
            raise HardwareError("stopped by the operator (Stop motion)")

    def _limit(self, delta, speed) -> tuple[np.ndarray, float]:
        delta = np.asarray(delta, float)
        ws = self._rig.workspace
        if ws is not None:
            t = ws.reach(self._rig.arm.tip_position(), delta)
            if t < 1.0:
                self.clipped = True
                delta = delta * t
        return delta, min(float(speed), self._rig.max_speed)

    def start_move(self, delta, speed, stop_force: float | None = None) -> None:
        d, v = self._limit(delta, speed)
        with self._rig._motion_lock:
            self._check()
            if stop_force is None:
                self._rig.arm.start_move(d, v)
            else:  # only offered when the arm has it (supports_stop_force, read through __getattr__)
                self._rig.arm.start_move(d, v, stop_force=stop_force)

    def move_relative(self, delta, speed) -> None:
        self.start_move(delta, speed)
        arm = self._rig.arm
        while arm.is_moving():
            self.sleep(0.002)
        self._check()


@dataclass(frozen=True)
class PendingContact:
    """A detected, not yet confirmed contact."""

    serial: int  # increments with every detection
    position: np.ndarray | None  # tip (ball centre) at detection, robot frame; None: manual arm, not typed
    # (6,) bias-subtracted, robot axes: of the peak-force sample (a guarded move's, the probe pressed and settled; a
    # monitor detection's, followed while the contact lasts), the contact force whose direction the force-normal
    # term reads
    wrench: np.ndarray
    t: float  # time.monotonic() of the detection
    source: str  # "detector" (monitor onset) | "guarded" (guarded move) | "manual"
    approach: np.ndarray | None = None  # unit direction of the guarded move that found it (robot frame), else None
    start: np.ndarray | None = None  # where that guarded move began (robot frame): its path to here was free


@dataclass(frozen=True)
class RigState:
    """What the force and contact panels show (a snapshot; cheap to build)."""

    sensor_state: SensorState
    sensor_error: str | None
    rate_hz: float
    wrench: np.ndarray | None  # (6,) bias-subtracted (detector rest bias), N and N m
    contact: str  # "biasing" | "free" | "touching" | "contact detected" | "over-force" | "sensor fault"
    signal: float  # |F - F0| (N)
    threshold: float  # F_on (N)
    detector: DetectorState
    pending: PendingContact | None
    tip: np.ndarray | None  # robot frame
    moving: bool
    busy: str | None  # name of a running motion ("guarded move", ...)
    steady: float  # seconds the contact force has been steady (auto-confirm)


class Rig:
    """Sensor + arm (+ simulated world) + the monitor's contact detector; see the module docstring."""

    def __init__(self, sensor, arm, world: SimulatedWorld | None = None, *, realtime: bool = True,
                 detector: ContactConfig | None = None, guarded: GuardedMoveConfig = APP_GUARDED,
                 jog_speed: float = 10.0, pending_radius: float = 2.0, description: str = "",
                 workspace: Workspace | None = None, max_speed: float = DEFAULT_MAX_SPEED) -> None:
        self.sensor = sensor
        self.workspace = workspace
        self.max_speed = float(max_speed)
        self._generation = 0  # bumped by halt(): a running guarded move sees it and stops
        self._motion_lock = threading.Lock()  # a move starts either before halt() (and is stopped) or is refused
        self.arm = arm
        self.world = world
        self.realtime = realtime
        self.guarded_config = guarded
        self.jog_speed = jog_speed
        self.pending_radius = pending_radius
        self.description = description
        self.detector_config = detector or ContactConfig(direction=None, f_max=40.0, stale_timeout=0.3)
        self.detector = ContactDetector(self.detector_config)
        self.lock = threading.RLock()
        self.pending: PendingContact | None = None
        self._serial = 0
        self._monitor_onset: tuple[int, object] = (-1, None)  # (pending serial, the monitor's onset event) it came from
        self._busy: str | None = None
        self._jogging = False
        self._abort_kind: ContactEventKind | None = None
        self._abort_baseline = np.zeros(6)
        self._monitor_stops = 0  # aborts on which the monitor stopped the arm (a free move's), the last one kept
        self._monitor_stop: ContactEvent | None = None
        self._last_seq_for_state = 0
        self._steady_since: float | None = None
        self._history: deque = deque(maxlen=2000)  # (t, fx, fy, fz) bias-subtracted, for the plot
        self._tips: deque = deque(maxlen=200)  # (t, tip) arm readings of the last ~second (monitor polls)
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.faults: list[tuple[float, str, str | None]] = []  # (time, state, message): shown and logged
        self._last_state: SensorState | None = None

    # -- construction --------------------------------------------------------------------------------------
    @property
    def simulated(self) -> bool:
        return self.world is not None

    @property
    def can_move(self) -> bool:
        return bool(getattr(self.arm, "supports_motion", False))

    @property
    def truth_T(self) -> np.ndarray | None:
        """Simulation only: the hidden object-in-robot transform (for the simulated operator's eyes)."""
        return None if self.world is None else self.world.T_robot_object

    # -- lifecycle -----------------------------------------------------------------------------------------
    def start(self) -> Rig:
        self.sensor.start()
        if self.realtime and self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="touchreg-rig", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        self.halt()  # a guarded move still running on this rig ends (its clock may stop with the world)
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        try:
            if self.can_move:
                self.arm.stop()
            self.sensor.stop()
        finally:
            if self.world is not None and self.world.realtime:
                self.world.stop()
            fake = getattr(self, "fake_device", None)
            if fake is not None:
                fake.stop()

    def _run(self) -> None:
        while not self._stop.wait(0.005):
            try:
                self.poll()
            except Exception as exc:  # noqa: BLE001 - the monitor must survive any driver hiccup
                self.faults.append((time.time(), "error", f"contact monitor: {exc}"))

    # -- monitor -------------------------------------------------------------------------------------------
    def poll(self) -> None:
        """Feed the detector every new sample; handle onsets, aborts, re-bias and the pending contact."""
        with self.lock:
            st = self.sensor.state
            if st is not self._last_state:
                self._last_state = st
                self.faults.append((time.time(), st.value, self.sensor.health().last_error))
            det = self.detector
            now = self._now()
            if self.can_move:  # a live position reading (a manual arm only has what was typed)
                tip = self._tip()
                if tip is not None:
                    self._tips.append((now, tip))
            for ev in det.poll(self.sensor, now=now):
                if ev.kind is ContactEventKind.ONSET and self._busy is None:
                    if self._jogging and self.can_move:
                        self.arm.stop()  # a jog into the part stops at the contact, like a guarded jog
                    pend = self._set_pending(ev.wrench, "detector", self._tip_at(ev.t))
                    self._monitor_onset = (pend.serial, ev)
                elif ev.is_abort:
                    self._abort_kind = ev.kind
                    self._abort_baseline = det.baseline.copy()
                    if self.can_move and self._busy is None:
                        self._monitor_stop, self._monitor_stops = ev, self._monitor_stops + 1  # before the stop
                        self.arm.stop()
            if det.state is DetectorState.ABORTED:
                self._maybe_rebias()
            p = self.pending
            if (p is not None and det.state is DetectorState.CONTACT and self._monitor_onset[0] == p.serial
                    and self._monitor_onset[1] is det.onset and not np.array_equal(p.wrench, det.peak_wrench)):
                self.pending = p = replace(p, wrench=det.peak_wrench.copy())  # pressed harder: a clearer direction
            if p is not None and p.position is not None and det.state is not DetectorState.CONTACT:
                tip = self._tip()
                if tip is not None and np.linalg.norm(tip - self.pending.position) > self.pending_radius:
                    self.pending = None  # the probe left: that contact was not confirmed
            w = self.sensor.latest(raw=True)
            if w is not None and w.seq != self._last_seq_for_state:
                self._last_seq_for_state = w.seq
                f = w.force - det.baseline[:3]
                self._history.append((w.t, f[0], f[1], f[2]))
                self._track_steady(w.t, f)

    def _tip_at(self, t: float) -> np.ndarray | None:
        """The tip position at time ``t`` (the detector's interpolated threshold crossing), linearly
        interpolated in the monitor's 5 ms history of arm readings: a jog detected ~30 ms late at
        10 units/s would otherwise report a contact ~0.3 inside the surface."""
        if len(self._tips) < 2:
            return None
        ts = np.array([a for a, _ in self._tips])
        ps = np.array([b for _, b in self._tips])
        if t <= ts[0]:
            return ps[0]
        if t >= ts[-1]:
            return ps[-1]
        return np.array([np.interp(t, ts, ps[:, k]) for k in range(3)])

    def _now(self) -> float:
        return self.world.now() if self.world is not None else time.monotonic()

    def _track_steady(self, t: float, f: np.ndarray) -> None:
        """How long the force has stayed within 10% (or 0.2 N) of its value: auto-confirm waits for this."""
        if self.detector.state is not DetectorState.CONTACT or self.pending is None:
            self._steady_since = None
            self._steady_ref = None
            return
        ref = getattr(self, "_steady_ref", None)
        if ref is None or np.linalg.norm(f - ref) > max(0.2, 0.1 * np.linalg.norm(ref)):
            self._steady_ref, self._steady_since = f.copy(), t
        self._steady_t = t

    def _maybe_rebias(self) -> None:
        """After a stale-data abort, re-tare once the stream is back; after an over-force, once the probe is
        unloaded (force back near the old rest bias)."""
        if self.sensor.state is not SensorState.STREAMING:
            return
        w = self.sensor.latest(raw=True)
        if w is None or (self._now() - w.t) > 0.05:
            return
        if self._abort_kind is ContactEventKind.OVERFORCE:
            if np.linalg.norm(w.force - self._abort_baseline[:3]) > max(1.0, self.detector_config.f_min):
                return
        if self.can_move and self.arm.is_moving():
            return
        self.rebias()

    def rebias(self) -> None:
        """Re-tare the contact detector from the next rest samples (keep the probe still and free)."""
        with self.lock:
            self.detector.rebias()
            self.detector.skip_to(self.sensor.last_seq)
            self._abort_kind = None

    def _tip(self) -> np.ndarray | None:
        try:
            return np.asarray(self.arm.tip_position(), float)
        except HardwareError:
            return None

    def _set_pending(self, wrench: np.ndarray, source: str, position: np.ndarray | None = None,
                     approach: np.ndarray | None = None, start: np.ndarray | None = None) -> PendingContact:
        """Record a detection. With a manual arm the position stays empty until the operator types the
        tip position for this contact (a position typed before the touch must not be reused)."""
        self._serial += 1
        if isinstance(self.arm, ManualArm):
            pos = None
        else:
            pos = position if position is not None else self._tip()
        self.pending = PendingContact(self._serial, None if pos is None else np.asarray(pos, float).copy(),
                                      np.asarray(wrench, float).copy(), time.monotonic(),
                                      "manual" if isinstance(self.arm, ManualArm) else source,
                                      None if approach is None else np.asarray(approach, float).copy(),
                                      None if start is None else np.asarray(start, float).copy())
        return self.pending

    def clear_pending(self) -> None:
        with self.lock:
            self.pending = None

    def state(self) -> RigState:
        with self.lock:
            det = self.detector
            h = self.sensor.health()
            w = self.sensor.latest(raw=True)
            wr = None if w is None else w.vector - det.baseline
            sig = 0.0 if wr is None else float(np.linalg.norm(wr[:3]))
            if h.state in (SensorState.DISCONNECTED, SensorState.STALLED, SensorState.ERROR):
                contact = "sensor fault"
            elif self.pending is not None:
                contact = "contact detected"
            elif det.state is DetectorState.ABORTED:
                contact = "over-force" if self._abort_kind is ContactEventKind.OVERFORCE else "sensor fault"
            elif det.state is DetectorState.BIASING:
                contact = "biasing"
            elif det.state is DetectorState.CONTACT or (np.isfinite(det.f_off) and sig > det.f_off):
                contact = "touching"
            else:
                contact = "free"
            steady = 0.0
            if self._steady_since is not None:
                steady = max(0.0, getattr(self, "_steady_t", self._steady_since) - self._steady_since)
            return RigState(h.state, h.last_error, h.rate_hz, wr, contact, sig, float(det.f_on), det.state,
                            self.pending, self._tip(), self.can_move and self.arm.is_moving(), self._busy, steady)

    def force_history(self, seconds: float = 10.0) -> np.ndarray:
        """(N,4) rows (t, fx, fy, fz) of the last ``seconds`` (bias-subtracted), oldest first."""
        with self.lock:
            if not self._history:
                return np.zeros((0, 4))
            h = np.asarray(self._history)
        return h[h[:, 0] >= h[-1, 0] - seconds]

    # -- motion --------------------------------------------------------------------------------------------
    def _require_motion(self) -> None:
        if not self.can_move:
            raise HardwareError("this arm cannot be moved by touchreg (manual arm): jog it with the pendant")
        if self._busy is not None:
            raise HardwareError(f"the arm is busy ({self._busy}): wait for it or press Stop")

    def _check_target(self, target: np.ndarray, what: str) -> None:
        if not np.all(np.isfinite(target)):
            raise HardwareError(f"{what} refused: the target {target} is not finite")
        if self.workspace is not None and not self.workspace.contains(target):
            raise HardwareError(f"{what} refused: the target ({', '.join(f'{v:.1f}' for v in target)}) is outside the "
                                f"workspace ({self.workspace.describe()}); the arm did not move")

    def jog(self, delta, speed: float | None = None) -> None:
        """Start a relative move (robot frame); it stops by itself at a detected contact. A jog whose target
        lies outside the workspace is refused (HardwareError) before anything moves."""
        with self.lock:
            self._require_motion()
            delta = np.asarray(delta, float).reshape(3)
            tip = self._tip()
            if tip is None:
                raise HardwareError("jog refused: the arm does not report its position")
            self._check_target(tip + delta, "jog")
            self._jogging = True
            self.arm.start_move(delta, min(float(speed or self.jog_speed), self.max_speed))

    def move_to(self, target, speed: float = 60.0) -> None:
        """Free move to ``target`` (blocking). Use only through free space. Refused outside the workspace."""
        self._require_motion()
        target = np.asarray(target, float).reshape(3)
        self._check_target(target, "move")
        gen, stops = self._generation, self._monitor_stops
        self._jogging = False
        try:
            self.arm.move_to(target, min(float(speed), self.max_speed))
        except HardwareError as exc:  # the monitor's stop, said as what it was (the arm says "stopped short")
            if self._monitor_stops != stops:
                raise HardwareError(self._monitor_stop_message(), ErrorKind.ARM) from exc
            raise
        if self._monitor_stops != stops:  # an arm that does not check its target returns quietly
            raise HardwareError(self._monitor_stop_message(), ErrorKind.ARM)
        if self._generation != gen:
            raise HardwareError("stopped by the operator (Stop motion)")
        if getattr(self.arm, "protective_stop", False):  # (the simulated arm's: it ends the move and says nothing)
            raise HardwareError("the arm stopped itself (protective stop: the contact force passed its limit) — the "
                                "probe ran into something on the way; jog it clear and check the path", ErrorKind.ARM)

    def _monitor_stop_message(self) -> str:
        ev = self._monitor_stop
        if ev is not None and ev.kind is ContactEventKind.OVERFORCE:
            f = float(np.linalg.norm(ev.wrench[:3]))
            return (f"the contact monitor stopped the move: the force reached {f:.0f} N (limit "
                    f"{self.detector_config.f_max:g} N) — the probe ran into something; check the path and the part")
        return "the contact monitor stopped the move: the force data went stale — check the sensor"

    def halt(self) -> None:
        """Stop now, and make any running guarded move or free move give up (it sees the new generation)."""
        with self._motion_lock:
            self._generation += 1
            if self.can_move:
                self.arm.stop()

    def guarded(self, direction, max_travel: float | None = None, name: str = "guarded move") -> GuardedMoveResult:
        """A two-speed guarded move along ``direction`` from where the tip is (blocking). On contact the
        fine-phase position becomes the pending contact. Every segment is clipped at the workspace boundary
        (an approach that would leave it stops there and reports no contact) and to ``max_speed``; Stop
        (:meth:`halt`) ends it in any phase with a HardwareError."""
        with self.lock:
            self._require_motion()
            self._busy = name
            self._jogging = False
            arm = _LimitedArm(self, self._generation)
        try:
            cfg = self.guarded_config if max_travel is None else replace(self.guarded_config, max_travel=max_travel)
            res = guarded_move(arm, self.sensor, np.asarray(direction, float), cfg)
        finally:
            with self.lock:
                self._busy = None
                # the guarded move's own detector saw this contact; the monitor's must not re-report it
                self.detector.skip_to(self.sensor.last_seq)
        if arm.clipped and res.reason == "no_contact" and self.workspace is not None:
            res = replace(res, message="stopped at the workspace boundary without contact "
                                       f"({self.workspace.describe()})")
        if res.ok:
            with self.lock:
                wr = (res.peak_wrench if res.peak_wrench is not None
                      else res.onset.wrench if res.onset is not None else np.zeros(6))
                self._set_pending(wr, "guarded", res.position, res.direction, res.start)
        return res

    def set_manual_position(self, text: str) -> np.ndarray:
        """Manual arm: the tip position typed from the pendant (also fills a pending contact that waits
        for it)."""
        if not isinstance(self.arm, ManualArm):
            raise HardwareError("this arm reports its own position; typing one is for --arm manual")
        p = self.arm.set_tip_position(text)
        with self.lock:
            if self.pending is not None and self.pending.position is None:
                self.pending = replace(self.pending, position=p.copy())
        return p


# -- factories -------------------------------------------------------------------------------------------------
def frame_sensor(sensor, arm, mount: str | np.ndarray | None = None, tool: ToolLoad | None = None) -> RobotFrameSensor:
    """The sensor with its wrenches in robot axes (``f_robot = R_robot_flange · R_flange_sensor · f_sensor``).

    ``mount`` is the ``--ft-mount`` text (``rz=90``, ``A,B,C`` degrees, ``rotvec=X,Y,Z``) or a (3,3) matrix."""
    try:
        R = parse_rotation(mount) if mount is None or isinstance(mount, str) else np.asarray(mount, float)
        return RobotFrameSensor.for_arm(sensor, arm, R, tool)
    except ValueError as exc:
        raise HardwareError(f"--ft-mount: {exc}", ErrorKind.OTHER) from exc


def default_workspace(model, T_robot_object: np.ndarray, start, margin: float | None = None) -> Workspace:
    """The part's box in robot coordinates (where the prior puts it) plus ``margin`` (default max(20, 35% of the
    part's size): the standoffs and start heights of the touches), and the start position."""
    m = max(20.0, 0.35 * model.scale) if margin is None else float(margin)
    v = model.vertices @ T_robot_object[:3, :3].T + T_robot_object[:3, 3]
    lo = np.minimum(v.min(axis=0), start) - m
    hi = np.maximum(v.max(axis=0), start) + m
    return Workspace(lo, hi)


def simulated_rig(model, scenario, seed: int = 0, realtime: bool = True, *, arm_noise: float = 0.01,
                  sensor: SimSensorConfig | None = None, clearance: float | None = None,
                  guarded: GuardedMoveConfig = APP_GUARDED, workspace: Workspace | None = None,
                  max_speed: float = DEFAULT_MAX_SPEED, core_world=None) -> Rig:
    """A simulated sensor + arm around a hidden pose drawn like the paper's trials (``draw_world``).

    The tip starts ``clearance`` (default 5% of the part's diagonal, >= 5) above the part: in the
    automatic mode straight above the true first contact of the paper's protocol (a descent from there
    hits it), in the human-guided mode above a random spot of the part's top, higher than the whole part.
    ``core_world``: a :class:`touchreg.core.simulation.World` already drawn (a table trial's hidden pose and
    first contact) instead of one drawn from ``seed``.
    """
    from ..core.simulation import draw_world

    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, 77])
    if core_world is None:
        core_world, _, _ = draw_world(model, scenario, rng)
    truth = core_world.truth  # object-from-robot, x_O = R x_R + b
    T = truth.inverse().matrix  # the object in robot coordinates
    lift = clearance if clearance is not None else max(5.0, 0.05 * model.scale)
    if scenario.mode == "auto":
        start = core_world.c0_true + np.array([0.0, 0.0, lift])
    else:
        p, _ = model.sample_surface(1, rng, face_mask=scenario.auto_faces)  # a spot a descent can reach
        top = float(truth.apply_inverse(model.vertices)[:, 2].max())  # highest robot z of the true part
        start = np.array([*truth.apply_inverse(p[0])[:2], top + model.probe_radius + lift])
    # The protective stop acts in the simulation's own thread: on a loaded machine the guarded move's
    # thread can be late by ~0.1 s (2 units at the coarse speed, 40 N); a cobot stops itself at ~45 N.
    arm_cfg = SimArmConfig(position_noise=arm_noise, protective_stop_force=45.0)
    world = SimulatedWorld(model, T, sensor=sensor or SimSensorConfig(), arm=arm_cfg,
                           start_position=start, seed=int(seed) & 0xFFFFFFFF, realtime=realtime)
    cfg = world.sensor_config
    tool = ToolLoad(cfg.tool_mass_kg, cfg.tool_com_m) if cfg.tool_mass_kg else None
    if workspace is None:
        high = start
        if scenario.mode == "auto":  # the box reaches the automatic mode's start height above the first contact
            from .operator import ScriptedOperator  # (operator imports this module)

            standoff = max(5.0, 0.04 * model.scale)  # ScriptedOperator's default
            high = np.maximum(start, core_world.c0_true + [0.0, 0.0, ScriptedOperator.auto_lift(model, standoff) + 5.0])
        workspace = default_workspace(model, T, high)
    ws = workspace
    return Rig(frame_sensor(world.sensor, world.arm, cfg.mount(), tool), world.arm, world, realtime=realtime,
               guarded=guarded, jog_speed=max(5.0, 0.05 * model.scale), workspace=ws, max_speed=max_speed,
               description=f"simulated F/T sensor and arm ({scenario.mode} prior)")


def hardware_rig(ft: str, arm: str, *, realtime: bool = True, model=None, scenario=None, seed: int = 0,
                 baud: int | None = None, ft_mount: str | None = None, tool: ToolLoad | None = None,
                 workspace: Workspace | None = None, max_speed: float = DEFAULT_MAX_SPEED, frame_arm=None,
                 core_world=None) -> Rig:
    """Build the rig from the ``--ft`` / ``--arm`` / ``--ft-mount`` / ``--workspace`` / ``--max-speed`` flags (see
    :func:`touchreg.app.web.server.add_parser`). ``frame_arm``: the arm whose wrist orientation turns a serial
    sensor's wrench into robot axes (a UR arm with an FT 300; default the manual arm, identity). ``core_world``:
    the hidden pose of a simulated part (``--arm sim``, ``ur:fake``) already drawn (:func:`simulated_rig`)."""
    ft = (ft or "sim").strip()
    arm = (arm or "sim").strip().lower()
    if arm.startswith("ur:") or ft.lower().startswith("ur:"):
        return ur_rig(ft, arm, realtime=realtime, model=model, scenario=scenario, seed=seed, baud=baud,
                      ft_mount=ft_mount, workspace=workspace, max_speed=max_speed, core_world=core_world)
    if ft == "sim" or arm == "sim":
        if not (ft == "sim" and arm == "sim"):
            raise HardwareError("the simulated sensor needs the simulated arm (--ft sim --arm sim); with a real "
                                "sensor use --arm manual")
        return simulated_rig(model, scenario, seed, realtime, workspace=workspace, max_speed=max_speed,
                             core_world=core_world)
    if arm != "manual":
        raise HardwareError(f"unknown arm {arm!r}: use --arm sim or --arm manual")
    from ..hardware.fakes import start_fake
    from .sensor_cli import parse_spec

    kind, url = parse_spec(ft)
    fake = None
    if url == "fake":  # a built-in fake device on a pty (touchreg sensor robotiq:fake does the same)
        fake = start_fake(kind)
        url = fake.url
    if kind == "netft":
        from ..hardware.netft import NetFT

        try:
            sensor = NetFT.from_spec(url)
        except ValueError as exc:
            raise HardwareError(f"--ft netft:{url}: {exc}", ErrorKind.BAD_URL) from exc
    elif kind == "robotiq":
        from ..hardware.robotiq import FT300_BAUD, RobotiqFT300

        sensor = RobotiqFT300(url, baudrate=baud or FT300_BAUD)
    else:
        from ..hardware.ascii_sensor import AsciiLineSensor

        sensor = AsciiLineSensor(url, baudrate=baud or 115200)
    manual = ManualArm()
    rig = Rig(frame_sensor(sensor, frame_arm if frame_arm is not None else manual, ft_mount, tool), manual, None,
              realtime=realtime, workspace=workspace, max_speed=max_speed,
              description=f"{sensor.device_name} on {url}, manual arm (type the tip position)")
    rig.fake_device = fake  # kept alive with the rig
    return rig


class _URCell:
    """What a UR rig must close with it: the arm's connection and, for ``ur:fake``, the fake controller."""

    def __init__(self, arm, fake) -> None:
        self.arm, self.fake = arm, fake

    def stop(self) -> None:
        if self.arm is not None:
            self.arm.close()
        if self.fake is not None:
            self.fake.stop()


def ur_rig(ft: str, arm: str, *, realtime: bool = True, model=None, scenario=None, seed: int = 0,
           baud: int | None = None, ft_mount: str | None = None, workspace: Workspace | None = None,
           max_speed: float = DEFAULT_MAX_SPEED, core_world=None) -> Rig:
    """``--arm ur:HOST`` and/or ``--ft ur:HOST`` (hardware/README.md, Universal Robots cell). On one host the
    arm and the wrist sensor share one RTDE connection. ``ur:fake`` (for both) starts a fake controller on
    loopback around a simulated part placed as with ``--arm sim``, so the scripted operator can run."""
    from ..hardware import ur
    from ..hardware.fake_ur import FakeURController

    arm_spec = arm if arm.startswith("ur:") else None
    ft_spec = ft if ft.lower().startswith("ur:") else None
    parsed = {spec: ur.parse_ur_spec(spec) for spec in (arm_spec, ft_spec) if spec}
    hosts = {host for host, _ in parsed.values()}
    fake = world = None
    if "fake" in hosts:
        if not (arm_spec and ft_spec and hosts == {"fake"}):
            raise HardwareError("ur:fake is one simulated robot cell: use it for both --arm and --ft (its forces "
                                "come from its simulated part)")
        world = simulated_rig(model, scenario, seed, realtime=True, core_world=core_world).world  # as --arm sim
        fake = FakeURController(world, seed=seed).start()

    def config(spec: str, **extra) -> ur.URConfig:
        host, kw = parsed[spec]
        kw = {**extra, **kw}  # the spec's own options win (the arm's tcp over the sensor's)
        if host == "fake":
            host = fake.host
            kw.update(rtde_port=fake.rtde_port, script_port=fake.script_port)
            kw.setdefault("tcp", tuple(fake.tcp_offset))
            # the fake streams from this process: compiling the filter kernels holds the GIL for seconds
            kw.setdefault("deadline", 5.0)
            kw.setdefault("start_timeout", 5.0)
        return ur.URConfig(host, **kw)

    try:
        if arm_spec and ft_spec and parsed[arm_spec][0] == parsed[ft_spec][0]:
            conn = ur.URConnection(config(arm_spec, **parsed[ft_spec][1]))  # one stream for both
            the_arm, sensor = ur.URArm(conn), ur.URForceSensor(conn)
        else:
            the_arm = ur.URArm(config(arm_spec)) if arm_spec else None
            sensor = ur.URForceSensor(config(ft_spec)) if ft_spec else None
        if the_arm is not None:
            the_arm.start()  # connect now: a wrong address fails here, with its message
    except BaseException:
        if fake is not None:
            fake.stop()
        raise
    if sensor is None:  # a UR arm with a serial sensor
        rig = hardware_rig(ft, "manual", realtime=realtime, baud=baud, ft_mount=ft_mount, workspace=workspace,
                           max_speed=max_speed, frame_arm=the_arm)  # the wrench turned with the UR's wrist
        rig.arm = the_arm
    else:
        if the_arm is None and arm != "manual":
            raise HardwareError(f"unknown arm {arm!r} with --ft {ft}: use --arm ur:HOST or --arm manual")
        rig = Rig(sensor, the_arm if the_arm is not None else ManualArm(), world, realtime=realtime,
                  workspace=workspace, max_speed=max_speed)  # a real cell's box comes from --workspace
    where = "fake controller on loopback" if fake is not None else ", ".join(sorted(hosts))
    rig.description = (f"Universal Robots ({where}): {'arm' if the_arm is not None else 'manual arm'}, "
                       f"{rig.sensor.device_name}")
    if fake is not None:
        # The fake streams from this process: while the filter's compiled kernels hold the GIL its samples
        # pause (seen: >0.3 s at load 40). Allow 2 s between samples before calling the data stale.
        rig.guarded_config = replace(rig.guarded_config,
                                     contact=replace(rig.guarded_config.contact, stale_timeout=2.0))
        rig.detector_config = replace(rig.detector_config, stale_timeout=2.0)
        rig.detector = ContactDetector(rig.detector_config)
    rig.fake_device = _URCell(the_arm, fake if fake is not None else getattr(rig, "fake_device", None))
    return rig
