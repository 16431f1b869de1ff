"""Arms: the ``Arm`` protocol, a manual (teach-pendant) arm, and the guarded two-speed move.

Frames and units: every position is the probe **ball centre** (the TCP) in robot coordinates, in the
mesh's length unit (mm for real parts); speeds in that unit per second.  An arm that knows its wrist
orientation exposes ``tcp_rotation()`` (:class:`OrientedArm`, robot-from-flange); the app then turns the
F/T sensor's wrench into robot coordinates with it (:mod:`touchreg.hardware.frames`), so the contact
detector projects on a robot-frame approach direction at any wrist angle.

Adding an adapter for a real arm (see ``hardware/README.md``): implement :class:`Arm` (``tip_position``)
for human-guided registration; for automatic registration also :class:`MotionArm` — a blocking
``move_relative``, a non-blocking ``start_move`` with ``is_moving`` and ``stop``.  :func:`guarded_move`
then works unchanged: it only talks to these methods, the :class:`ForceSensor` and a clock.
"""

from __future__ import annotations

import dataclasses
import re
from typing import Protocol, runtime_checkable

import numpy as np

from .contact import ContactConfig, ContactDetector, ContactEvent, ContactEventKind, DetectorState
from .errors import ErrorKind, HardwareError
from .wrench import REAL_CLOCK, Clock, ForceSensor

__all__ = [
    "Arm",
    "OrientedArm",
    "MotionArm",
    "ManualArm",
    "parse_position",
    "GuardedMoveConfig",
    "GuardedMoveResult",
    "guarded_move",
]


@runtime_checkable
class Arm(Protocol):
    """Anything that can tell where the probe tip is."""

    def tip_position(self) -> np.ndarray:
        """(3,) ball-centre position, robot frame."""
        ...


@runtime_checkable
class OrientedArm(Arm, Protocol):
    """An arm that reports its wrist orientation (a UR over RTDE, the simulated arm)."""

    def tcp_rotation(self) -> np.ndarray:
        """(3,3) robot-from-flange rotation now (the F/T sensor's mount rotation is applied on top)."""
        ...


@runtime_checkable
class MotionArm(Arm, Protocol):
    """An arm the program may move (automatic registration)."""

    def move_relative(self, delta: np.ndarray, speed: float) -> None:
        """Move the tip by ``delta`` (robot frame) at ``speed`` and return when the motion is done."""
        ...

    def start_move(self, delta: np.ndarray, speed: float) -> None:
        """Start the same motion and return at once."""
        ...

    def is_moving(self) -> bool: ...

    def stop(self) -> None:
        """Stop now (the guarded move calls this on contact)."""
        ...


# -- manual arm --------------------------------------------------------------------------------
_NUM = r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?"
_LABELLED = re.compile(rf"X\W*({_NUM})\W*?Y\W*?({_NUM})\W*?Z\W*?({_NUM})", re.IGNORECASE)


def parse_position(text: str) -> np.ndarray:
    """A tip position typed by the operator -> (3,).

    Accepts ``535.2 -0.03 779.8``, ``535.2, -0.03, 779.8``, ``X 535.2 Y -0.03 Z 779.8``, six numbers
    as a pendant shows them (``X Y Z A B C``: the angles are ignored) and a MELFA ``PPOSF`` reply
    (``QoKX;535.21;Y;-0.03;Z;779.78;A;...``).
    """
    m = _LABELLED.search(text)
    if m:
        return np.array([float(g) for g in m.groups()])
    nums = re.findall(_NUM, text)
    if len(nums) in (3, 6) and not re.sub(rf"{_NUM}|[\s,;()\[\]]", "", text):
        return np.array([float(v) for v in nums[:3]])
    raise HardwareError(
        f"could not read a tip position from {text!r} — type the three numbers X Y Z of the tool (ball "
        f"centre) from the teach pendant, e.g. 535.2 -0.03 779.8", ErrorKind.ARM)


class ManualArm:
    """The operator jogs the robot and types the tip position read off the teach pendant.

    ``tip_position()`` returns the last position entered; it raises a :class:`HardwareError` that says what
    to do when none was entered since the last contact (``require_fresh``), so a stale position is never
    silently re-used for a new touch.
    """

    supports_motion = False

    def __init__(self, require_fresh: bool = False) -> None:
        self.require_fresh = require_fresh
        self._pos: np.ndarray | None = None
        self._fresh = False

    def set_tip_position(self, position: str | np.ndarray) -> np.ndarray:
        p = parse_position(position) if isinstance(position, str) else np.asarray(position, float).reshape(3)
        if not np.all(np.isfinite(p)):
            raise HardwareError(f"tip position {p} is not finite — retype it", ErrorKind.ARM)
        self._pos, self._fresh = p.copy(), True
        return p

    def tip_position(self) -> np.ndarray:
        if self._pos is None or (self.require_fresh and not self._fresh):
            raise HardwareError(
                "no tip position entered for this touch — read X Y Z of the tool (ball centre) off the "
                "teach pendant and type it in", ErrorKind.ARM)
        if self.require_fresh:
            self._fresh = False
        return self._pos.copy()

    def tcp_rotation(self) -> np.ndarray:
        """Identity: the operator types positions only, so the wrist orientation is unknown and taken as fixed
        (flange axes = robot axes, the sensor's mount rotation on top).  Caveat: if the operator turns the
        wrist, the wrench is no longer in robot axes — the app's monitor uses the force magnitude, which does
        not depend on the orientation, but a tare taken before the turn then shows the tool's weight change."""
        return np.eye(3)


# -- guarded move -------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class GuardedMoveConfig:
    """Two-speed guarded approach (the paper's robot: coarse step, retract, fine step).

    ``retract`` must exceed the coarse overtravel (``coarse_speed`` x latency + F_on / stiffness); the move
    retracts further, in steps of ``retract``, until the coarse detector sees the release.
    """

    coarse_speed: float = 10.0
    fine_speed: float = 1.0
    max_travel: float = 50.0
    retract: float = 1.0
    fine_travel: float | None = None  # default: 3 x retract
    two_speed: bool = True
    poll_period: float = 0.005
    settle_time: float = 0.05
    back_off: float | None = 0.5  # after the final contact, unload the probe by this much (None: stay)
    bias_timeout: float = 2.0
    contact: ContactConfig = ContactConfig()
    # The arm's own stop on force during an approach, where it has one (``supports_stop_force``: the simulated
    # arm). A host that polls late (a busy computer) cannot then push the probe past the detector's f_max; at
    # the app's coarse speed the detector stops the arm at ~12-16 N, so this never ends a timely approach onto
    # a face. It does end one whose force is not against the approach (an edge, a glancing face: the detector
    # projects on the direction, this stop takes the magnitude): that approach ends as an overforce, and the probe
    # retraces it until unloaded.
    controller_stop_force: float | None = 30.0


@dataclasses.dataclass(frozen=True)
class GuardedMoveResult:
    ok: bool
    reason: str  # "contact", "no_contact", "overforce", "stale", "sensor", "no_release"
    message: str
    direction: np.ndarray
    position: np.ndarray | None = None  # tip when the (fine) detector fired
    coarse_position: np.ndarray | None = None
    onset: ContactEvent | None = None
    peak_force: float = 0.0
    # the bias-subtracted wrench (robot axes as the sensor gives them) of the peak-force sample: the probe pressed and
    # settled, so its force direction is the contact's (the onset's, at the threshold, is mostly noise)
    peak_wrench: np.ndarray | None = None
    threshold: float = float("nan")  # F_on of the final approach
    sigma: float = float("nan")
    start: np.ndarray | None = None  # tip where the move began
    # a move that found nothing: how far along ``direction`` the tip went with the probe free the whole way (the arm's
    # own positions: a move clipped short counts what it did); None when that is not known to be free space (the probe
    # ended pressed across the approach, or a failure other than ``no_contact``)
    free_travel: float | None = None


class _Abort(Exception):
    def __init__(self, reason: str, message: str, event: ContactEvent | None = None) -> None:
        super().__init__(message)
        self.reason, self.message, self.event = reason, message, event


def _bias(sensor: ForceSensor, det: ContactDetector, clock: Clock, cfg: GuardedMoveConfig) -> None:
    """Rest bias for ``det`` from the next samples (the arm is still)."""
    det.rebias()
    det.skip_to(sensor.last_seq)
    deadline = clock.now() + cfg.bias_timeout
    while det.state is DetectorState.BIASING:
        if clock.now() > deadline:
            raise _Abort("sensor", f"no force samples for the rest bias within {cfg.bias_timeout:g} s "
                                   f"(sensor {sensor.state.value}) — check the sensor")
        clock.sleep(cfg.poll_period)
        det.poll(sensor)


def _approach(arm: MotionArm, sensor: ForceSensor, det: ContactDetector, d: np.ndarray, speed: float,
              travel: float, clock: Clock, cfg: GuardedMoveConfig) -> tuple[np.ndarray, ContactEvent] | None:
    """Move along ``d`` until the detector fires (returns tip position and onset) or ``travel`` is done.

    A move that the arm's own stop on force ended (``arm.force_stopped``) without an onset is no "travel done": the
    probe is pressed at that force, along a direction the detector does not look at: an overforce abort (the guarded
    move then backs the probe out, :func:`_back_out`)."""
    stop_force = cfg.controller_stop_force if getattr(arm, "supports_stop_force", False) else None
    if stop_force is not None:
        arm.start_move(d * travel, speed, stop_force=stop_force)
    else:
        arm.start_move(d * travel, speed)
    try:
        while True:
            clock.sleep(cfg.poll_period)
            moving = arm.is_moving()
            hit = _watch(arm, sensor, det, clock)
            if hit is not None:
                return hit
            if moving:
                continue
            if stop_force is None or not getattr(arm, "force_stopped", False):
                return None  # the travel is done without a contact
            # (no second look for a late onset: it would report the tip where the arm's stop left it, up to
            # stop_force / stiffness deep)
            raise _Abort("overforce", f"the arm's own stop on force ended the approach at {stop_force:g} N before "
                                      f"the contact detector fired: the force was not against the approach "
                                      f"direction (a touch on an edge or a glancing face?) — touch elsewhere")
    except BaseException:
        arm.stop()
        raise


def _watch(arm: MotionArm, sensor: ForceSensor, det: ContactDetector,
           clock: Clock) -> tuple[np.ndarray, ContactEvent] | None:
    """Feed the detector the new samples: stop the arm at an onset (returns the tip and the onset) or an abort."""
    for ev in det.poll(sensor, now=clock.now()):
        if ev.kind is ContactEventKind.ONSET:
            pos = arm.tip_position()  # where the arm is when the detector fires
            arm.stop()
            return pos, ev
        if ev.is_abort:
            arm.stop()
            what = "force above the limit" if ev.kind is ContactEventKind.OVERFORCE else "the force data went stale"
            raise _Abort(ev.kind.value, f"guarded move stopped: {what} — check the sensor ({sensor.state.value}) "
                                        f"and the setup", ev)
    return None


def _unload(arm: MotionArm, sensor: ForceSensor, det: ContactDetector, d: np.ndarray, clock: Clock,
            cfg: GuardedMoveConfig, max_steps: int = 10) -> None:
    """Back off in steps of ``retract`` until the force is back near the rest bias, then one more step of
    ``back_off`` for clearance (or give up after ``max_steps``)."""
    for _ in range(max_steps):
        arm.move_relative(-d * cfg.retract, cfg.coarse_speed)
        clock.sleep(cfg.settle_time)
        w = sensor.latest(raw=True)
        if w is None or np.linalg.norm(w.force - det.baseline[:3]) < max(det.f_on, cfg.contact.f_min):
            arm.move_relative(-d * (cfg.back_off or cfg.retract), cfg.coarse_speed)
            return


def _back_out(arm: MotionArm, sensor: ForceSensor, rest: ContactDetector, d: np.ndarray, clock: Clock,
              cfg: GuardedMoveConfig) -> float:
    """Before a guarded move returns without a contact: if the probe is still pressed against something — the force
    magnitude off ``rest``, the bias taken free at the approach's start, which the detector's projection on ``d``
    may not show (a glancing face, the underside of an edge) — retrace the approach until it is not, then back off.
    The steps double (``retract``, twice that, ...) up to the approach's length: the approach's own path is the one
    known to be free, and at a glancing angle a millimetre back eases the force by little. Returns the force found
    (0 when the probe was free)."""

    def load() -> float:
        w = sensor.latest(raw=True)
        return 0.0 if w is None else float(np.linalg.norm(w.force - rest.baseline[:3]))

    free = max(rest.f_on, cfg.contact.f_min)
    found = load()
    if found < free:
        return 0.0
    left = cfg.max_travel + (cfg.fine_travel if cfg.fine_travel is not None else 3.0 * cfg.retract)
    step = cfg.retract
    while left > 1e-9:
        s = min(step, left)
        arm.move_relative(-d * s, cfg.coarse_speed)
        left, step = left - s, 2.0 * step
        clock.sleep(cfg.settle_time)
        if load() < free:
            arm.move_relative(-d * (cfg.back_off or cfg.retract), cfg.coarse_speed)
            break
    return found


def _pressed(found: float) -> str:
    return (f" — the probe was pressed ({found:.0f} N) across the approach (an edge, a glancing face?) and backed out "
            f"along it" if found else "")


def _retract_abort(det: ContactDetector) -> _Abort:
    """What stopped the coarse detector between its contact and the end of the retract, said as it was."""
    ev = det.abort
    if ev is not None and ev.kind is ContactEventKind.OVERFORCE:
        f = float(np.linalg.norm(ev.wrench[:3]))
        return _Abort("overforce", f"the force reached {f:.0f} N (limit {det.config.f_max:g} N) before the arm "
                                   "stopped after the coarse contact — lower the coarse speed, or check what "
                                   "delays the stop (a busy computer polls the sensor late)", ev)
    return _Abort("stale", "force data went stale while retracting — check the sensor", ev)


def guarded_move(arm: MotionArm, sensor: ForceSensor, direction: np.ndarray,
                 config: GuardedMoveConfig | None = None, clock: Clock | None = None) -> GuardedMoveResult:
    """Move the tip along ``direction`` until contact; two-speed by default (coarse, retract, fine).

    The reported ``position`` is the arm's tip position at the moment the fine-phase detector fires, so it
    carries the real detection error: overtravel ~ ``fine_speed`` x (sample phase + debounce + transport
    latency + poll phase) + F_on / contact stiffness, plus the arm's position noise.  The same
    :class:`ContactDetector` runs as with real hardware, fed every sample via ``samples_since``.
    ``clock`` defaults to ``arm.clock`` (the simulation's) or real time.

    Failures come back as ``ok=False`` with a ``reason`` and a message: ``no_contact`` (travel exhausted),
    ``overforce`` (the detector's ``f_max``, or the arm's own stop on force before the detector fired; the arm then
    backs off until the probe is unloaded), ``stale`` (sensor data stopped; the arm stays),
    ``sensor`` (no samples for the rest bias), ``no_release`` (still loaded after retracting). Whatever the reason
    (but ``stale`` and ``sensor``: blind), the move does not return with the probe pressed: :func:`_back_out`.
    """
    cfg = config or GuardedMoveConfig()
    clock = clock or getattr(arm, "clock", None) or REAL_CLOCK
    d = np.asarray(direction, dtype=float)
    d = d / np.linalg.norm(d)
    det = rest = ContactDetector(cfg.contact.with_direction(d))  # rest: the bias at the start, the probe free
    coarse_pos = None
    start = np.asarray(arm.tip_position(), float).copy()
    try:
        clock.sleep(cfg.settle_time)
        _bias(sensor, det, clock, cfg)
        speed = cfg.coarse_speed if cfg.two_speed else cfg.fine_speed
        hit = _approach(arm, sensor, det, d, speed, cfg.max_travel, clock, cfg)
        if hit is None:
            travel = max(0.0, float((np.asarray(arm.tip_position(), float) - start) @ d))
            found = _back_out(arm, sensor, rest, d, clock, cfg)
            return GuardedMoveResult(False, "no_contact", f"no contact within {cfg.max_travel:g} along "
                                     f"{np.round(d, 3).tolist()}{_pressed(found)}", d, sigma=det.sigma,
                                     threshold=det.f_on, start=start, free_travel=None if found else travel)
        if cfg.two_speed:
            coarse_pos = hit[0]
            for _ in range(4):  # retract until the coarse detector sees the release
                arm.move_relative(-d * cfg.retract, cfg.coarse_speed)
                clock.sleep(cfg.settle_time)
                det.poll(sensor, now=clock.now())
                if det.state is DetectorState.ARMED:
                    break
                if det.state is DetectorState.ABORTED:
                    raise _retract_abort(det)
            else:
                raise _Abort("no_release", "the probe stays loaded after retracting — is it stuck, or is "
                                           "the sensor drifting? Re-tare and retry")
            det = ContactDetector(cfg.contact.with_direction(d))
            _bias(sensor, det, clock, cfg)
            fine_travel = cfg.fine_travel if cfg.fine_travel is not None else 3.0 * cfg.retract
            hit = _approach(arm, sensor, det, d, cfg.fine_speed, fine_travel, clock, cfg)
            if hit is None:
                found = _back_out(arm, sensor, rest, d, clock, cfg)
                return GuardedMoveResult(False, "no_contact", "the fine approach found no contact where the "
                                         f"coarse one did — did the part move?{_pressed(found)}", d,
                                         coarse_position=coarse_pos, sigma=det.sigma, threshold=det.f_on,
                                         start=start)
        pos, onset = hit
        # let the force settle a moment to report the peak, then unload the probe
        clock.sleep(cfg.settle_time)
        det.poll(sensor)
        if cfg.back_off:
            arm.move_relative(-d * cfg.back_off, cfg.coarse_speed)
        return GuardedMoveResult(True, "contact", "contact", d, position=pos, coarse_position=coarse_pos,
                                 onset=onset, peak_force=det.peak_force, peak_wrench=det.peak_wrench.copy(),
                                 threshold=det.f_on, sigma=det.sigma, start=start)
    except _Abort as ab:
        message = ab.message
        if ab.reason == "overforce" and ab.event is not None:  # the detector's f_max: unload the probe
            _unload(arm, sensor, det, d, clock, cfg)
        if ab.reason not in ("stale", "sensor"):  # after stale data the arm stays put (blind)
            found = _back_out(arm, sensor, rest, d, clock, cfg)
            message += _pressed(found)
        return GuardedMoveResult(False, ab.reason, message, d, coarse_position=coarse_pos, onset=ab.event,
                                 peak_force=det.peak_force, threshold=det.f_on, sigma=det.sigma, start=start)
