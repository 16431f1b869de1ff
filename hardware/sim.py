"""Simulated hardware: an arm and an F/T sensor that share a hidden true pose of the object.

The world holds ``T_robot_object`` (4x4, object coords -> robot coords) and the object as a
:class:`touchreg.core.geometry.MeshModel` whose ``probe_radius`` is the probe ball's radius, so
``distance = 0`` is where the ball centre touches.  With the tip (ball centre) at robot position ``x``:

    x_O = T^-1 x,  q = model.query(x_O),  p = max(0, -q.distance)            (penetration)
    F   = k p (R n_O)  +  friction                                           (force on the probe, robot frame)
    F_s = R_rsᵀ F  +  m R_rsᵀ g  +  b(t)  +  noise                           (what the sensor measures, N)
    tau = r_probe x R_rsᵀ F  +  c x m R_rsᵀ g  +  b_tau(t)  +  noise         (N·m, sensor frame, lever in m)

with ``R`` the rotation of ``T``, ``k`` the contact stiffness (arm + sensor + probe compliance, N per
length unit), ``b(t) = b0 + drift_rate t + random walk`` the slowly drifting bias, white Gaussian noise,
samples at a fixed ``rate_hz`` that reach the driver ``latency`` (+ uniform ``latency_jitter``) seconds
later and are stamped then, as the serial drivers stamp on receipt.
**The sensor measures in its own frame**: ``R_rs = R_rf · R_fs`` with the arm's wrist orientation ``R_rf``
(``arm.tcp_rotation()``, identity until ``arm.set_tcp_rotation``) and the mount rotation ``R_fs``
(``SimSensorConfig.mount_rotation``); the bias ``b`` is a sensor-frame offset and ``m``, ``c`` the tool's
mass and centre of mass (``tool_mass_kg``, ``tool_com_m``; 0 by default).  With both rotations identity
the sensor frame is the robot frame.  Readers that want robot-frame wrenches wrap the sensor in
:class:`touchreg.hardware.frames.RobotFrameSensor`.

The arm moves the tip along straight segments at a finite speed; ``stop()`` is instant.  Its
``tip_position()`` is what the controller reports: the true position plus ``position_noise``.

Clock: ``realtime=False`` (tests, experiments) — nothing happens until ``world.step(dt)`` or
``world.sleep(dt)`` (which steps), and every blocking call (``move_relative``, ``sensor.bias``,
``sensor.read``) advances the simulated clock instead of sleeping, so runs are faster than real time and
deterministic.  ``realtime=True`` (the app) — a daemon thread steps the world to ``time.monotonic()``.

A guarded move therefore sees the contact late, exactly as with real hardware: the reported contact
position lies ``overtravel = F_on / (k cos θ) + v cos θ · (T/2 + (debounce-1) T + latency + poll/2)``
inside the surface on average, latency meaning its mean (see :func:`expected_overtravel`).
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Callable, Sequence

import numpy as np
from touchreg.core.geometry import MeshModel

from .contact import ContactConfig
from .errors import ErrorKind, HardwareError
from .wrench import BufferedSensor, SensorState

__all__ = [
    "SimSensorConfig",
    "SimArmConfig",
    "SimulatedWorld",
    "SimulatedArm",
    "SimulatedForceSensor",
    "expected_overtravel",
]


@dataclasses.dataclass(frozen=True)
class SimSensorConfig:
    """Simulated F/T sensor.  Defaults: an FT 300-like sensor on a fairly stiff arm, units mm."""

    rate_hz: float = 100.0
    stiffness: float = 20.0  # N per length unit of penetration
    noise_force: float = 0.05  # N, sigma per axis
    noise_torque: float = 0.002  # N·m, sigma per axis
    bias_force: tuple[float, float, float] = (0.4, -0.3, 2.0)  # N at t = 0 (tool weight, preload)
    bias_torque: tuple[float, float, float] = (0.02, -0.01, 0.0)  # N·m
    drift_rate: tuple[float, float, float] = (0.002, -0.001, 0.003)  # N/s, thermal drift
    drift_walk: float = 0.002  # N/sqrt(s), random-walk part of the drift
    latency: float = 0.01  # s from measurement to the driver's buffer (minimum)
    latency_jitter: float = 0.004  # s, uniform extra latency (USB adapters deliver in bursts)
    friction: float = 0.0  # Coulomb coefficient against sliding
    probe_length_m: float = 0.15  # sensor origin to ball centre, along the sensor's -z [m]
    force_resolution: float = 0.0  # output quantum (FT 300 streams 0.01 N); 0 = none
    mount_rotation: tuple[tuple[float, float, float], ...] | None = None  # R_flange_sensor; None = identity
    tool_mass_kg: float = 0.0  # probe + adapter below the sensor (its weight turns with the wrist)
    tool_com_m: tuple[float, float, float] = (0.0, 0.0, -0.075)  # its centre of mass, sensor frame [m]

    def mount(self) -> np.ndarray:
        return np.eye(3) if self.mount_rotation is None else np.asarray(self.mount_rotation, dtype=float)


@dataclasses.dataclass(frozen=True)
class SimArmConfig:
    max_speed: float = 250.0  # length units per second
    position_noise: float = 0.0  # sigma per axis of the reported tip position (repeatability)
    protective_stop_force: float | None = 150.0  # N: the controller stops the arm (like a cobot)


def expected_overtravel(sensor: SimSensorConfig, contact: ContactConfig, speed: float, poll_period: float,
                        cos_theta: float = 1.0, f_on: float | None = None) -> tuple[float, float]:
    """Predicted mean depth of the reported contact position below the surface, and its spread.

    Depth along the normal: F_on / (k cos θ) (force needed) + v cos θ · delay, with the mean delay
    T/2 (sample phase) + (debounce - 1) T + latency + jitter/2 + poll/2 (poll phase).  Spread (1 sigma):
    the uniform phases (v cos θ)·sqrt((T² + jitter² + poll²)/12) and the force noise at the crossing; the
    arm's position noise is *not* included (add it in quadrature).
    """
    T = 1.0 / sensor.rate_hz
    f_on = f_on if f_on is not None else max(contact.k_sigma * sensor.noise_force, contact.f_min)
    v = speed * cos_theta
    delay = T / 2 + (contact.debounce - 1) * T + sensor.latency + sensor.latency_jitter / 2 + poll_period / 2
    mean = f_on / (sensor.stiffness * cos_theta) + v * delay
    spread = float(np.hypot(v * np.sqrt((T ** 2 + sensor.latency_jitter ** 2 + poll_period ** 2) / 12.0),
                            sensor.noise_force / (sensor.stiffness * cos_theta)))
    return float(mean), spread


class SimulatedWorld:
    """The hidden truth (object pose) plus the simulated arm and sensor; see the module docstring."""

    def __init__(self, model: MeshModel, T_robot_object: np.ndarray, *,
                 sensor: SimSensorConfig | None = None, arm: SimArmConfig | None = None,
                 start_position: Sequence[float] = (0.0, 0.0, 100.0), seed: int = 0, realtime: bool = False,
                 step_period: float = 0.002) -> None:
        T = np.asarray(T_robot_object, dtype=float)
        if T.shape != (4, 4):
            raise ValueError("T_robot_object must be 4x4")
        self.model = model
        self.T_robot_object = T.copy()
        self._R = T[:3, :3].copy()
        self._T_inv = np.linalg.inv(T)
        self.rng = np.random.default_rng(seed)
        self.realtime = realtime
        self.step_period = step_period
        self._lock = threading.RLock()
        self.time = time.monotonic() if realtime else 0.0
        self.t_start = self.time
        self.sensor_config = sensor or SimSensorConfig()
        self._safe_point, self._safe_dist = np.zeros(3), -np.inf  # no distance known yet
        # last queried point/force/normal: reused while the arm rests in contact
        self._still_point = np.full(3, np.nan)
        self._still_force, self._still_normal = np.zeros(3), np.zeros(3)
        self.arm = SimulatedArm(self, np.asarray(start_position, float), arm or SimArmConfig())
        self.sensor = SimulatedForceSensor(self)
        self._thread: threading.Thread | None = None
        self._stop_evt = threading.Event()

    # -- clock -----------------------------------------------------------------------------------------
    @property
    def clock(self) -> SimulatedWorld:
        return self

    def now(self) -> float:
        return self.time

    def sleep(self, dt: float) -> None:
        """Let ``dt`` seconds pass: steps the world (manual clock) or sleeps (real time)."""
        if dt <= 0:
            return
        if self.realtime:
            time.sleep(dt)
        else:
            self.step(dt)

    def step(self, dt: float) -> None:
        """Advance the simulated time by ``dt``: arm motion, sensor samples, delivery after the latency."""
        with self._lock:
            t1 = self.time + float(dt)
            self.sensor._generate(t1)
            self.time = t1

    def start(self) -> None:
        """Real-time mode: step the world to ``time.monotonic()`` from a daemon thread."""
        if not self.realtime:
            raise RuntimeError("start() is for realtime=True worlds; call step()/sleep() otherwise")
        if self._thread is not None and self._thread.is_alive():
            return
        self._stop_evt.clear()

        def run() -> None:
            while not self._stop_evt.wait(self.step_period):
                try:
                    with self._lock:
                        dt = time.monotonic() - self.time
                        if dt > 0:
                            self.step(dt)
                except Exception:  # noqa: BLE001 - keep the world alive; the next step retries
                    pass

        self._thread = threading.Thread(target=run, name="SimulatedWorld", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop_evt.set()
        if self._thread is not None:
            self._thread.join(2.0)
        self._thread = None

    # -- physics ---------------------------------------------------------------------------------------
    def to_object(self, points_robot: np.ndarray) -> np.ndarray:
        p = np.atleast_2d(np.asarray(points_robot, dtype=float))
        return p @ self._T_inv[:3, :3].T + self._T_inv[:3, 3]

    def true_distance(self, points_robot: np.ndarray) -> np.ndarray:
        """Hidden truth for evaluation: signed ball-centre distance to the surface (negative = inside)."""
        return self.model.signed_distance(self.to_object(points_robot))

    def contact_force(self, points_robot: np.ndarray, velocities: np.ndarray | None = None) -> np.ndarray:
        """(N,3) spring force on the probe (robot frame, N): k·penetration along the outward normal."""
        p = np.atleast_2d(np.asarray(points_robot, dtype=float))
        # Conservative advancement: d is 1-Lipschitz, so d(x) >= d(y) - |x - y| > 0 means no contact
        # without a query.  Free motion then costs no mesh query at all.
        bound = self._safe_dist - np.linalg.norm(p - self._safe_point, axis=1)
        if np.all(bound > 0):
            return np.zeros_like(p)
        return self._contact_force_query(p, velocities)

    def _contact_force_query(self, p: np.ndarray, velocities: np.ndarray | None) -> np.ndarray:
        cfg = self.sensor_config
        if np.all(p == self._still_point):  # arm at rest in contact: same spring force, no query
            f = np.broadcast_to(self._still_force, p.shape).copy()
            n = np.broadcast_to(self._still_normal, p.shape)
        else:
            q = self.model.query(self.to_object(p))
            self._safe_point, self._safe_dist = p[-1].copy(), float(q.distance[-1])
            pen = np.maximum(0.0, -q.distance)
            n = q.normal @ self._R.T  # outward normal, robot frame
            f = (cfg.stiffness * pen)[:, None] * n
            self._still_point, self._still_force = p[-1].copy(), f[-1].copy()
            self._still_normal = n[-1].copy()
        if cfg.friction > 0 and velocities is not None:
            v = np.atleast_2d(velocities)
            vt = v - np.sum(v * n, axis=1, keepdims=True) * n
            speed = np.linalg.norm(vt, axis=1, keepdims=True)
            f = f - cfg.friction * np.linalg.norm(f, axis=1, keepdims=True) * np.divide(
                vt, speed, out=np.zeros_like(vt), where=speed > 1e-12)
        return f


class SimulatedArm:
    """A motion-capable arm in the simulated world (implements :class:`~touchreg.hardware.arm.MotionArm`)."""

    supports_motion = True
    supports_stop_force = True  # start_move(..., stop_force=F): the controller ends the move at |F| (no host poll)

    def __init__(self, world: SimulatedWorld, start: np.ndarray, config: SimArmConfig) -> None:
        self.world = world
        self.config = config
        self._p0 = start.astype(float).copy()
        self._vel = np.zeros(3)
        self._t0 = world.time
        self._t1 = world.time
        self.protective_stop = False
        self._stop_force: float | None = None  # this move's own stop on force (start_move(stop_force=...))
        self.force_stopped = False  # the last move ended on it
        self._R = np.eye(3)  # robot-from-flange: the wrist orientation

    @property
    def clock(self) -> SimulatedWorld:
        return self.world

    def tcp_rotation(self) -> np.ndarray:
        """(3,3) robot-from-flange: the current wrist orientation."""
        with self.world._lock:
            return self._R.copy()

    def set_tcp_rotation(self, R: np.ndarray) -> None:
        """Turn the wrist about the TCP (the ball centre stays put) instantly — test set-up, like teleport."""
        R = np.asarray(R, dtype=float)
        if R.shape != (3, 3) or not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise HardwareError(f"not a rotation matrix: {R.tolist()}", ErrorKind.ARM)
        with self.world._lock:
            self._R = R.copy()

    # trajectory: p(t) = p0 + vel * (clip(t, t0, t1) - t0)
    def positions_at(self, t: np.ndarray) -> np.ndarray:
        tt = np.clip(np.asarray(t, dtype=float), self._t0, self._t1) - self._t0
        return self._p0 + tt[..., None] * self._vel

    def velocities_at(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        moving = (t >= self._t0) & (t < self._t1)
        return moving[..., None] * self._vel

    def true_tip_position(self) -> np.ndarray:
        with self.world._lock:
            return self.positions_at(np.array(self.world.time))

    def tip_position(self) -> np.ndarray:
        """What the controller reports: true position + ``position_noise``."""
        p = self.true_tip_position()
        s = self.config.position_noise
        return p + self.world.rng.normal(0.0, s, 3) if s > 0 else p

    def is_moving(self) -> bool:
        return self.world.time < self._t1

    def start_move(self, delta: np.ndarray, speed: float, stop_force: float | None = None) -> None:
        """Move by ``delta`` at ``speed``; with ``stop_force`` the arm ends the move itself at the first sample
        whose contact force exceeds it (a controller-side guard, on the simulated clock: however late the
        host polls, the probe is not pushed further)."""
        delta = np.asarray(delta, dtype=float).reshape(3)
        speed = float(speed)
        if not (speed > 0 and np.all(np.isfinite(delta))):
            raise HardwareError(f"bad move: delta {delta}, speed {speed}", ErrorKind.ARM)
        speed = min(speed, self.config.max_speed)
        with self.world._lock:
            now = self.world.time
            p = self.positions_at(np.array(now))
            dist = float(np.linalg.norm(delta))
            self._p0, self._t0 = p, now
            if dist == 0:
                self._vel, self._t1 = np.zeros(3), now
            else:
                self._vel, self._t1 = delta / dist * speed, now + dist / speed
            self.protective_stop = False
            self._stop_force = None if stop_force is None else float(stop_force)
            self.force_stopped = False

    def _halt_at(self, t: float) -> None:
        """End the current move at time ``t`` (under the world lock): positions after ``t`` stay at p(t)."""
        if t < self._t1:
            self._t1 = max(float(t), self._t0)

    def move_to(self, target: np.ndarray, speed: float) -> None:
        self.move_relative(np.asarray(target, float) - self.true_tip_position(), speed)

    def move_relative(self, delta: np.ndarray, speed: float) -> None:
        """:meth:`start_move`, then wait until the motion is done; raises :class:`HardwareError` when the controller
        ended it with a protective stop (as the UR driver does), the arm left where it stopped."""
        self.start_move(delta, speed)
        while self.is_moving():
            self.world.sleep(min(0.01, max(1e-4, self._t1 - self.world.time)))
        if self.protective_stop:
            raise HardwareError(f"the simulated arm stopped itself (protective stop: the contact force passed "
                                f"{self.config.protective_stop_force:g} N) — the probe ran into something",
                                ErrorKind.ARM)

    def stop(self, deceleration: float | None = None) -> None:
        """Stop the move: at once, or (``deceleration``, mm/s²) as a controller's ramp does — the arm goes on for
        ``v / a`` seconds and ``v² / 2a`` further along its path (modelled at the ramp's mean speed ``v / 2``)."""
        with self.world._lock:
            now = self.world.time
            if now < self._t1:
                p = self.positions_at(np.array(now))
                v = float(np.linalg.norm(self._vel))
                if deceleration is not None and deceleration > 0 and v > 0:
                    ramp = min(v / float(deceleration), self._t1 - now)  # (a move that ends sooner ends as planned)
                    self._p0, self._t0, self._t1 = p, now, now + ramp
                    self._vel = 0.5 * self._vel
                else:
                    self._p0 = p
                    self._t0 = self._t1 = now

    def teleport(self, position: np.ndarray) -> None:
        """Put the tip somewhere instantly (test set-up; a real arm cannot do this)."""
        with self.world._lock:
            self._p0 = np.asarray(position, float).reshape(3).copy()
            self._t0 = self._t1 = self.world.time


class SimulatedForceSensor(BufferedSensor):
    """The simulated F/T sensor, behind the same :class:`~touchreg.hardware.wrench.ForceSensor` interface."""

    device_name = "simulated sensor"

    def __init__(self, world: SimulatedWorld) -> None:
        super().__init__(capacity=1 << 15, clock=world)
        self.world = world
        cfg = world.sensor_config
        self._period = 1.0 / cfg.rate_hz
        self._next_t = world.time + self._period
        self._walk = np.zeros(3)
        self._pending_t = np.empty(0)
        self._pending_v = np.empty((0, 6))
        self._last_arrival = -np.inf
        self.fault: str | None = None

    # -- control ---------------------------------------------------------------------------------------
    def start(self) -> None:
        with self.world._lock:
            self._next_t = self.world.time + self._period
        self._set_state(SensorState.STREAMING, clear_error=True)
        if self.world.realtime:
            self.world.start()

    def stop(self) -> None:
        self._set_state(SensorState.STOPPED)

    def inject_fault(self, fault: str | None) -> None:
        """``"stall"`` (no samples, port open), ``"disconnect"``, or ``None`` to recover — for app tests."""
        if fault not in (None, "stall", "disconnect"):
            raise ValueError(f"unknown fault {fault!r}")
        self.fault = fault
        if fault == "stall":
            self._set_state(SensorState.STALLED, HardwareError(
                "simulated sensor stalled: no data — (injected fault)", ErrorKind.SILENT))
        elif fault == "disconnect":
            self._set_state(SensorState.DISCONNECTED, HardwareError(
                "simulated sensor disconnected — (injected fault); reconnecting automatically",
                ErrorKind.DISCONNECTED))
        elif self._state is not SensorState.STOPPED:
            self._set_state(SensorState.STREAMING, clear_error=True)

    def _wait(self, predicate: Callable[[], bool], timeout: float) -> bool:
        if self.world.realtime:
            return super()._wait(predicate, timeout)
        deadline = self.world.time + timeout
        while not predicate():
            if self.world.time >= deadline or self._state is SensorState.STOPPED:
                return predicate()
            self.world.step(self._period / 2)
        return True

    # -- sample generation (called by world.step under the world lock) ---------------------------------
    def _generate(self, t1: float) -> None:
        """Samples measured in (now, t1], published once their latency has passed."""
        cfg = self.world.sensor_config
        n = int(np.floor((t1 - self._next_t) / self._period + 1e-9)) + 1 if t1 >= self._next_t else 0
        if n > 0:
            ts = self._next_t + self._period * np.arange(n)
            self._next_t = ts[-1] + self._period
            if self._state is SensorState.STOPPED or self.fault is not None:
                pass  # the sensor is off or cut off: these samples never arrive
            else:
                arrive = ts + cfg.latency + self.world.rng.uniform(0.0, cfg.latency_jitter, n)
                last = self._pending_t[-1] if len(self._pending_t) else self._last_arrival
                arrive = np.maximum.accumulate(np.maximum(arrive, last))  # a serial stream stays in order
                self._last_arrival = float(arrive[-1])
                self._pending_t = np.concatenate([self._pending_t, arrive])
                self._pending_v = np.concatenate([self._pending_v, self._measure(ts)])
        if len(self._pending_t):
            ready = self._pending_t <= t1 + 1e-12
            if ready.any():
                self._publish(self._pending_t[ready], self._pending_v[ready])
                self._pending_t, self._pending_v = self._pending_t[~ready], self._pending_v[~ready]

    def _measure(self, ts: np.ndarray) -> np.ndarray:
        """(n,6) raw sensor output at measurement times ``ts`` (vectorized over the samples)."""
        w, cfg, rng = self.world, self.world.sensor_config, self.world.rng
        arm = w.arm
        f = w.contact_force(arm.positions_at(ts), arm.velocities_at(ts))
        if arm._stop_force is not None and arm.is_moving():
            over = np.linalg.norm(f, axis=1) > arm._stop_force
            if over.any():
                arm._halt_at(float(ts[int(np.argmax(over))]))
                arm.force_stopped = True
                f = w.contact_force(arm.positions_at(ts), arm.velocities_at(ts))
        if arm.config.protective_stop_force is not None:
            over = np.linalg.norm(f, axis=1) > arm.config.protective_stop_force
            if over.any() and arm.is_moving():
                arm.stop()
                arm.protective_stop = True
        n = len(ts)
        steps = rng.normal(0.0, cfg.drift_walk * np.sqrt(self._period), (n, 3))
        walk = self._walk + np.cumsum(steps, axis=0)
        self._walk = walk[-1]
        bias_f = np.asarray(cfg.bias_force) + np.outer(ts - w.t_start, cfg.drift_rate) + walk
        R_rs = arm._R @ cfg.mount()
        f_s = f @ R_rs  # rows: R_rsᵀ f, the contact force in the sensor frame
        force = f_s + bias_f + rng.normal(0.0, cfg.noise_force, (n, 3))  # (draw order kept: same seeds, same runs)
        lever = np.array([0.0, 0.0, -cfg.probe_length_m])
        torque = np.cross(lever, f_s) + np.asarray(cfg.bias_torque) + rng.normal(0.0, cfg.noise_torque, (n, 3))
        if cfg.tool_mass_kg:
            g_s = cfg.tool_mass_kg * (R_rs.T @ np.array([0.0, 0.0, -9.80665]))
            force = force + g_s
            torque = torque + np.cross(np.asarray(cfg.tool_com_m, dtype=float), g_s)
        if cfg.force_resolution > 0:
            force = np.round(force / cfg.force_resolution) * cfg.force_resolution
        return np.concatenate([force, torque], axis=1)
