"""Frames: a wrist-mounted sensor's wrench in robot coordinates, its tare, and the probe's weight.

A wrist sensor measures in its own frame, which turns with the wrist.  With ``R_rf(t)`` the arm's current
orientation (robot-from-flange, ``arm.tcp_rotation()``) and ``R_fs`` the fixed mount rotation
(flange-from-sensor, ``--ft-mount``):

    R_rs(t)  = R_rf(t) · R_fs                                     (robot-from-sensor)
    f_s'     = f_s − b_s − m R_rs(t)ᵀ g                           (tare b_s, tool weight, sensor frame)
    tau_s'   = tau_s − b_tau − c × (m R_rs(t)ᵀ g)                 (c: the tool's centre of mass, sensor frame)
    f_robot  = R_rs(t) f_s',   tau_robot = R_rs(t) tau_s'

The torque stays about the **sensor origin**, only its axes are robot axes: nothing in touchreg uses
torques (the contact detector projects the force), so the lever arm to the ball centre is not applied.

Tare.  The bias ``(b_s, b_tau)`` is a sensor-frame quantity (electrical offset, preload of the mount): the
tare averages rest samples in the current orientation, removes the modelled tool weight there, and stores
the rest in the sensor frame.  Turning the wrist after the tare then creates no fake force — as far as the
tool weight is modelled (:class:`ToolLoad`).  Without a tool model the weight is part of the tare, which is
then right only in the orientation where it was taken: a turn of the wrist by θ moves the reading by up to
``2 m g sin(θ/2)`` (0.5 kg and 60°: 4.9 N).  The contact detector re-takes its own rest bias before every
approach, so this matters only for a wrist turned while the detector is armed.

Timing.  The orientation is read when samples are converted (each poll), not per sample: right for
guarded moves (pure translations) and slow wrist turns; a fast turn mixes orientations over one poll.
"""

from __future__ import annotations

import dataclasses
import math
import re
import threading
from collections.abc import Callable, Sequence

import numpy as np

from .wrench import ForceSensor, SensorHealth, SensorState, Wrench, wrenches_to_array

__all__ = ["parse_rotation", "rotation_about", "is_rotation", "ToolLoad", "RobotFrameSensor", "STANDARD_GRAVITY"]

STANDARD_GRAVITY = 9.80665  # m/s², robot frame -z


def rotation_about(axis: str | Sequence[float], degrees: float) -> np.ndarray:
    """(3,3) rotation by ``degrees`` about ``axis`` ('x', 'y', 'z' or a vector), right hand."""
    if isinstance(axis, str):
        a = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}[axis.lower()]
        v = np.array(a)
    else:
        v = np.asarray(axis, dtype=float).reshape(3)
        v = v / np.linalg.norm(v)
    th = math.radians(float(degrees))
    K = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + math.sin(th) * K + (1.0 - math.cos(th)) * (K @ K)


def is_rotation(R: np.ndarray, tol: float = 1e-6) -> bool:
    R = np.asarray(R, dtype=float)
    return R.shape == (3, 3) and bool(np.all(np.isfinite(R))) and \
        np.allclose(R.T @ R, np.eye(3), atol=tol) and abs(np.linalg.det(R) - 1.0) < tol


_NUM = r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?"


def parse_rotation(text: str | None) -> np.ndarray:
    """A mount rotation (flange-from-sensor) from its text form -> (3,3).

    * ``""``, ``none``, ``0``: identity;
    * ``rz=90``, ``rx=180,rz=90``: rotations in degrees about the x / y / z axes, applied in the written
      order about the already-turned axes (``R = Rx(180) · Rz(90)``): "turn the sensor about its x, then
      about its new z";
    * ``A,B,C`` (three bare numbers, degrees): roll-pitch-yaw about the fixed axes x, then y, then z —
      ``R = Rz(C) · Ry(B) · Rx(A)``, the A B C / RPY of teach pendants;
    * ``rotvec=X,Y,Z``: a rotation vector in radians (axis × angle, as a UR pose's rx ry rz).

    ValueError with the accepted forms for anything else.
    """
    forms = ("a mount rotation is 'rz=90' (degrees about the sensor's axes, in order: 'rx=180,rz=90'), "
             "'A,B,C' (roll, pitch, yaw in degrees about fixed x, y, z) or 'rotvec=X,Y,Z' (radians)")
    t = (text or "").strip().lower().replace(" ", "")
    if t in ("", "none", "0", "identity"):
        return np.eye(3)
    if t.startswith("rotvec="):
        nums = t[len("rotvec="):].split(",")
        if len(nums) != 3 or not all(re.fullmatch(_NUM, n) for n in nums):
            raise ValueError(f"bad rotation {text!r}: {forms}")
        v = np.array([float(n) for n in nums])
        angle = float(np.linalg.norm(v))
        return np.eye(3) if angle == 0 else rotation_about(v / angle, math.degrees(angle))
    parts = t.split(",")
    if len(parts) == 3 and all(re.fullmatch(_NUM, p) for p in parts):
        a, b, c = (float(p) for p in parts)
        return rotation_about("z", c) @ rotation_about("y", b) @ rotation_about("x", a)
    R = np.eye(3)
    for p in parts:
        m = re.fullmatch(rf"r([xyz])=({_NUM})", p)
        if not m:
            raise ValueError(f"bad rotation {text!r} (at {p!r}): {forms}")
        R = R @ rotation_about(m.group(1), float(m.group(2)))
    return R


@dataclasses.dataclass(frozen=True)
class ToolLoad:
    """What hangs below the sensor (probe, adapter): mass [kg] and centre of mass [m] in the sensor frame."""

    mass_kg: float
    com_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gravity: tuple[float, float, float] = (0.0, 0.0, -STANDARD_GRAVITY)  # m/s², robot frame

    def wrench_in_sensor(self, R_rs: np.ndarray) -> np.ndarray:
        """(6,) the tool's weight as the sensor measures it (N, N·m about the sensor origin)."""
        f = self.mass_kg * (np.asarray(R_rs).T @ np.asarray(self.gravity, dtype=float))
        return np.concatenate([f, np.cross(np.asarray(self.com_m, dtype=float), f)])


class RobotFrameSensor:
    """A :class:`~touchreg.hardware.wrench.ForceSensor` whose wrenches are in the robot frame (module docstring).

    ``orientation()`` returns robot-from-flange (an arm's ``tcp_rotation``); ``mount`` is flange-from-sensor.
    Every sample goes through tare, tool weight and rotation; ``raw=True`` and ``raw=False`` give the same
    values, because the only tare here is the sensor-frame one and it belongs to the frame model (a tare in
    robot coordinates would turn into a fake force when the wrist turns).  The wrapped sensor's own software
    bias is not used.  The uncorrected sensor-frame samples stay available from ``.sensor``; other
    attributes (``device_name``, ``url``, ``inject_fault`` ...) are the wrapped sensor's.
    """

    def __init__(self, sensor: ForceSensor, orientation: Callable[[], np.ndarray] | None = None,
                 mount: np.ndarray | str | None = None, tool: ToolLoad | None = None) -> None:
        self.sensor = sensor
        self._orientation = orientation
        R = parse_rotation(mount) if mount is None or isinstance(mount, str) else np.asarray(mount, dtype=float)
        if not is_rotation(R):
            raise ValueError(f"mount rotation is not a rotation matrix: {R.tolist()}")
        self.mount = R.copy()
        self.tool = tool
        self._tare = np.zeros(6)
        self._lock = threading.Lock()

    @classmethod
    def for_arm(cls, sensor: ForceSensor, arm: object, mount: np.ndarray | str | None = None,
                tool: ToolLoad | None = None) -> RobotFrameSensor:
        """Orientation from ``arm.tcp_rotation()`` when the arm has one, else fixed (identity)."""
        return cls(sensor, getattr(arm, "tcp_rotation", None), mount, tool)

    def __getattr__(self, name: str):
        if name == "sensor":  # not set yet (copy, unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.sensor, name)

    # -- the transform -------------------------------------------------------------------------------------
    def robot_from_sensor(self) -> np.ndarray:
        """(3,3) R_rs = R_rf(now) · R_fs."""
        R_rf = np.eye(3) if self._orientation is None else np.asarray(self._orientation(), dtype=float)
        return R_rf @ self.mount

    def compensate(self, values_sensor: np.ndarray, R_rs: np.ndarray) -> np.ndarray:
        """(N,6) raw sensor-frame rows -> tare and tool weight removed, still in the sensor frame."""
        v = np.atleast_2d(np.asarray(values_sensor, dtype=float)) - self._tare
        if self.tool is not None:
            v = v - self.tool.wrench_in_sensor(R_rs)
        return v

    def to_robot(self, values_sensor: np.ndarray, R_rs: np.ndarray | None = None) -> np.ndarray:
        """(N,6) raw sensor-frame rows -> compensated rows in robot axes: [R f, R tau]."""
        R = self.robot_from_sensor() if R_rs is None else R_rs
        v = self.compensate(values_sensor, R)
        return np.concatenate([v[:, :3] @ R.T, v[:, 3:] @ R.T], axis=1)

    def _convert(self, samples: list[Wrench]) -> list[Wrench]:
        if not samples:
            return []
        t, seq, vals = wrenches_to_array(samples)
        out = self.to_robot(vals)
        return [Wrench(float(ti), int(si), *map(float, vi)) for ti, si, vi in zip(t, seq, out, strict=True)]

    # -- ForceSensor -----------------------------------------------------------------------------------
    @property
    def state(self) -> SensorState:
        return self.sensor.state

    @property
    def last_seq(self) -> int:
        return self.sensor.last_seq

    def start(self) -> None:
        self.sensor.start()

    def stop(self) -> None:
        self.sensor.stop()

    def health(self) -> SensorHealth:
        return self.sensor.health()

    def latest(self, raw: bool = False) -> Wrench | None:
        w = self.sensor.latest(raw=True)
        return None if w is None else self._convert([w])[0]

    def samples_since(self, seq: int, raw: bool = False) -> list[Wrench]:
        return self._convert(self.sensor.samples_since(seq, raw=True))

    def read(self, timeout: float = 1.0, raw: bool = False) -> Wrench:
        return self._convert([self.sensor.read(timeout, raw=True)])[0]

    def tare(self, n: int = 50, timeout: float = 2.0) -> np.ndarray:
        """Software tare in the current orientation (probe at rest and free): the mean of the next ``n`` raw
        samples minus the modelled tool weight, stored in the sensor frame.  Returns it (6,)."""
        start = self.sensor.last_seq
        while self.sensor.last_seq - start < n:
            self.sensor.read(timeout, raw=True)  # waits for new samples (steps a simulated world)
        _, _, vals = wrenches_to_array(self.sensor.samples_since(start, raw=True)[:n])
        R = self.robot_from_sensor()
        b = vals.mean(axis=0)
        if self.tool is not None:
            b = b - self.tool.wrench_in_sensor(R)
        with self._lock:
            self._tare = b
        return b.copy()

    def bias(self, n: int = 50, timeout: float = 2.0) -> np.ndarray:
        """The protocol's software tare: :meth:`tare` (sensor frame)."""
        return self.tare(n, timeout)

    def set_tare(self, values: Sequence[float]) -> None:
        with self._lock:
            self._tare = np.asarray(values, dtype=float).reshape(6).copy()

    def clear_bias(self) -> None:
        self.set_tare(np.zeros(6))

    @property
    def bias_values(self) -> np.ndarray:
        """The tare (sensor frame)."""
        return self._tare.copy()
