"""A scripted operator: drives a registration and the simulated arm the way a person would.

Human-guided mode (paper Sec. IV-C). A person looks at the physical part, not at the estimate: they see
where the probe touched and they find the suggested spot on the real part by its shape. The simulated
operator therefore navigates with the simulation's hidden true pose (its "eyes") and never tells the
filter anything but what a person would:

1. first touch: a guarded descent from where the arm starts; the operator then "clicks" the spot on the
   mesh: the true first contact plus a uniform error of up to ``click_error`` (default 3, the prior's
   half-width) in x and y, projected onto the surface;
2. every suggestion: the operator goes to the suggested surface point, lands within ``miss_distance`` of
   it (a uniform offset in the tangent plane) and approaches along the surface normal with a guarded
   move from ``standoff`` outside; the contact is the tip position when the fine detector fires;
3. until the session says converged (or ``max_contacts``). A suggestion that cannot be reached (the
   approach path is blocked) is skipped and a new one asked for; an approach that found nothing is reported as a
   miss (:meth:`Session.miss`: its free path is evidence, and the next suggestion follows from it).

Every contact and miss of a guarded move carries its unit direction and where it began (the free path before it).

Automatic mode (paper Sec. IV-B): guarded descents along the robot's -z at the selected x-y positions, or, with
the session's ``approach = "normal-wide"`` or ``"normal"``, guarded moves along the selected straight approaches
(from a start reached straight down from the safe height).

The same code runs without a browser (tests: a stepped simulation, the :class:`Session` directly) and
live in the web app (``touchreg serve --scripted-operator``: real-time simulation, through the app's own
actions so the browser shows every step).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ..core.pose import Pose
from .rig import Rig
from .session import Session, SessionError, View


class Target(Protocol):
    """What the operator commands: a :class:`Session` (via :class:`SessionTarget`) or the web app."""

    def view(self) -> View: ...

    def start(self, first_contact: np.ndarray, indicated_point: np.ndarray | None,
              approach: np.ndarray | None = None, start: np.ndarray | None = None,
              wrench: np.ndarray | None = None) -> None: ...

    def confirm(self, contact: np.ndarray, approach: np.ndarray | None = None,
                start: np.ndarray | None = None, wrench: np.ndarray | None = None) -> None: ...

    def miss(self, start: np.ndarray, direction: np.ndarray, length: float) -> None: ...

    def skip(self) -> None: ...


class SessionTarget:
    """Drive a :class:`Session` directly (no web app)."""

    def __init__(self, session: Session, source: str = "scripted") -> None:
        self.session = session
        self.source = source

    def view(self) -> View:
        return self.session.view

    def start(self, first_contact, indicated_point, approach=None, start=None, wrench=None) -> None:
        self.session.start(first_contact, indicated_point, source=self.source, wrench=wrench, approach=approach,
                           start=start)

    def confirm(self, contact, approach=None, start=None, wrench=None) -> None:
        self.session.add_contact(contact, source=self.source, wrench=wrench, approach=approach, start=start)

    def miss(self, start, direction, length) -> None:
        self.session.miss(start, direction, length, source=self.source)

    def skip(self) -> None:
        self.session.skip_suggestion()


@dataclass
class OperatorStats:
    touches: int = 0
    misses: int = 0  # approaches that found no contact
    skipped: int = 0  # suggestions given up (path blocked or missed)
    click_error: np.ndarray | None = None  # (x, y) of the indicated point minus the true first contact


class ScriptedOperator:
    """See the module docstring. ``rig`` must be simulated (the operator needs the part's true pose)."""

    def __init__(self, target: Target, rig: Rig, *, seed: int = 0, click_error: float = 3.0,
                 miss_distance: float = 1.0, standoff: float | None = None, speed: float = 200.0,
                 max_contacts: int = 60, stop: threading.Event | None = None) -> None:
        if rig.world is None:
            raise ValueError("the scripted operator needs the simulated rig (it looks at the true part)")
        self.target = target
        self.rig = rig
        self.model = rig.world.model
        self.rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, 99])
        self.click_error = float(click_error)
        self.miss_distance = float(miss_distance)
        self.standoff = standoff if standoff is not None else max(5.0, 0.04 * self.model.scale)
        self.speed = speed
        self.max_contacts = max_contacts
        self.stop_event = stop or threading.Event()
        self._robot_from_object = Pose.from_matrix(rig.world.T_robot_object)  # the operator's eyes
        self.stats = OperatorStats()
        self.last_approach: np.ndarray | None = None  # unit direction of the last guarded move (robot frame)
        self.last_start: np.ndarray | None = None  # where it began
        self.last_wrench: np.ndarray | None = None  # the wrench of its contact (the rig's pending one)
        # (start, direction, free length) of the last guarded move when it found nothing on a free path, else None
        self.last_miss: tuple[np.ndarray, np.ndarray, float] | None = None

    # -- geometry through the operator's eyes --------------------------------------------------------------
    def to_robot(self, p_object) -> np.ndarray:
        return self._robot_from_object.apply(np.asarray(p_object, float))

    def to_object(self, p_robot) -> np.ndarray:
        return self._robot_from_object.apply_inverse(np.asarray(p_robot, float))

    def safe_z(self) -> float:
        """Robot z above every point of the (true) part, plus a margin."""
        v = self.to_robot(self.model.vertices)
        return float(v[:, 2].max() + self.model.probe_radius + self.standoff)

    def _clear(self, a: np.ndarray, b: np.ndarray, n: int = 40) -> bool:
        """Whether the ball can travel the segment a -> b (robot frame) without touching the part."""
        pts = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
        d = self.rig.world.true_distance(pts)
        return bool(np.all(d > 0.2 * self.standoff))

    # -- actions -------------------------------------------------------------------------------------------
    def first_touch(self) -> np.ndarray:
        """Descend from the start position until contact; returns the tip position at detection."""
        res = self._guarded([0.0, 0.0, -1.0], max_travel=3.0 * self.model.scale)
        if not res.ok:
            raise RuntimeError(f"the first descent found no contact: {res.message}")
        return res.position

    def _guarded(self, direction, max_travel: float):
        """The rig's guarded move, its unit direction kept as the contact's approach (the filter's facing term)."""
        res = self.rig.guarded(direction, max_travel=max_travel)
        self.last_approach, self.last_start = res.direction, res.start
        pending = self.rig.pending if res.ok else None  # (not rig.state(): it reads the arm, a noise draw)
        self.last_wrench = None if pending is None else pending.wrench
        self.last_miss = None if res.free_travel is None else (res.start, res.direction, res.free_travel)
        return res

    def _retrace(self, res, start: np.ndarray) -> None:
        """After a guarded move from ``start``: back along it to the start, the way the probe came (its drop from
        above and its approach were just travelled, so the next travel goes straight up from there). Up from where
        the touch ended is not that: a touch that ran under an edge of the true part (no table under a simulated one)
        has the part above it, and out along the nearest face's normal, in a concave corner, runs into the next
        face. After stale force data the arm stays (blind)."""
        if res.reason not in ("stale", "sensor"):
            self.rig.move_to(start, self.speed)

    def indicate(self, contact_robot: np.ndarray) -> np.ndarray:
        """The point the operator clicks: within +-click_error (x, y) of the true contact, on the surface."""
        p_true = self.model.query(self.to_object(contact_robot)[None]).closest[0]
        for _ in range(1000):
            guess = p_true.copy()
            guess[:2] += self.rng.uniform(-self.click_error, self.click_error, 2)
            clicked = self.model.query(guess[None]).closest[0]
            err = clicked[:2] - p_true[:2]
            if np.all(np.abs(err) <= self.click_error):
                self.stats.click_error = err
                return clicked
        self.stats.click_error = np.zeros(2)
        return p_true

    def _approach_start(self, point_robot: np.ndarray, n_robot: np.ndarray) -> np.ndarray | None:
        """A point outside the part along the normal, reachable straight down from the safe height."""
        z_safe = self.safe_z()
        for k in (1.0, 2.0, 4.0):
            start = point_robot + (self.model.probe_radius + k * self.standoff) * n_robot
            above = np.array([start[0], start[1], max(z_safe, start[2])])
            if start[2] >= z_safe or self._clear(above, start):
                return start
        return None

    def touch_surface(self, point_object, normal_object, leave: bool = True) -> np.ndarray | None:
        """Approach a surface point (object frame) along its normal, landing within ``miss_distance``.
        Returns the contact (robot frame) or None (blocked or missed). ``leave``: then go back along the approach to
        its start (False: the probe stays at the contact, for the operator to confirm it there)."""
        n_o = np.asarray(normal_object, float)
        n_o = n_o / np.linalg.norm(n_o)
        # uniform offset in the disc of radius miss_distance in the tangent plane
        a = np.cross(n_o, [1.0, 0.0, 0.0] if abs(n_o[0]) < 0.9 else [0.0, 1.0, 0.0])
        a /= np.linalg.norm(a)
        b = np.cross(n_o, a)
        r = self.miss_distance * np.sqrt(self.rng.random())
        phi = self.rng.uniform(0, 2 * np.pi)
        target_o = self.model.query((np.asarray(point_object, float) + r * (np.cos(phi) * a + np.sin(phi) * b))[None])
        p_o, n_o = target_o.closest[0], target_o.normal[0]
        p_r, n_r = self.to_robot(p_o), self._robot_from_object.rotation @ n_o
        start = self._approach_start(p_r, n_r)
        if start is None:
            return None
        self.travel_to(start)
        self.stats.touches += 1
        res = self._guarded(-n_r, max_travel=float(np.linalg.norm(start - p_r)) + 2.0 * self.standoff)
        if leave:
            self._retrace(res, start)
        if not res.ok:
            self.stats.misses += 1
            return None
        return res.position

    def auto_height(self, first_contact: np.ndarray) -> float:
        """Automatic mode: a start height above the whole part from prior knowledge only (no true pose):
        the first contact plus the part's height, the +-10 deg tilt over its size, and the standoff."""
        return float(first_contact[2] + self.auto_lift(self.model, self.standoff))

    @staticmethod
    def auto_lift(model, standoff: float) -> float:
        """:meth:`auto_height` above the first contact."""
        lo, hi = model.bounds
        return float((hi[2] - lo[2]) + np.sin(np.radians(12.0)) * model.scale + model.probe_radius + standoff)

    def descend_at(self, robot_xy, z_start: float) -> np.ndarray | None:
        """Automatic mode: a guarded descent along -z at robot ``(x, y)`` from height ``z_start``."""
        start = np.array([robot_xy[0], robot_xy[1], z_start])
        self.travel_to(start, z_safe=z_start)
        self.stats.touches += 1
        res = self._guarded([0.0, 0.0, -1.0], max_travel=2.0 * self.model.scale)
        if not res.ok:
            self.stats.misses += 1
            return None
        return res.position

    def approach_along(self, start, direction, z_safe: float) -> np.ndarray | None:
        """Automatic mode, ``--approach normal``: travel to the planned ``start`` (up to ``z_safe``, across, straight
        down: the selection checked that drop and the path under its planning pose) and make a guarded move along
        ``direction`` (robot frame), up to twice the part's diagonal (the app's start is ``APPROACH_STANDOFF`` of it
        out)."""
        start = np.asarray(start, float)
        z = max(z_safe, float(start[2]))
        # the start, the safe height and the corner above the start (up, across, down): a move outside the workspace
        # would be refused half-way, so skip to the next suggestion before the arm moves
        ws = self.rig.workspace
        if ws is not None and not (ws.contains(start) and ws.contains(np.array([start[0], start[1], z]))):
            return None
        self.travel_to(start, z_safe=z)
        self.stats.touches += 1
        res = self._guarded(direction, max_travel=2.0 * self.model.scale)
        self._retrace(res, start)
        if not res.ok:
            self.stats.misses += 1
            return None
        return res.position

    def travel_to(self, target: np.ndarray, z_safe: float | None = None) -> None:
        """Back off from the surface, up to the safe height, across, and down to ``target`` (free moves).

        Human mode (``z_safe`` None): the operator sees the part, so the probe first leaves the surface
        along its true normal (after a touch on a wall, straight up in the robot frame can run into the
        part: the part is tilted). Automatic mode: the last move was a descent; up is the way out."""
        tip = self.rig.arm.tip_position()
        # back at the start of the last guarded move (_retrace): straight up is clear from there
        at_start = self.last_start is not None and np.linalg.norm(tip - self.last_start) < 0.1
        if z_safe is None and not at_start:
            q = self.model.query(self.to_object(tip)[None])
            if q.distance[0] < self.standoff:  # out along the distance's gradient (MeshModel.query's normal)
                out = tip + (self.standoff - q.distance[0]) * (self._robot_from_object.rotation @ q.normal[0])
                self.rig.move_to(out, self.speed)
                tip = out
        z_safe = max(self.safe_z() if z_safe is None else z_safe, target[2])
        if tip[2] < z_safe:
            up = np.array([tip[0], tip[1], z_safe])
            if self.rig.workspace is not None:  # a guarded move clipped at a wall leaves the tip on it (+- its noise)
                up[:2] = np.clip(up[:2], self.rig.workspace.lo[:2], self.rig.workspace.hi[:2])
            self.rig.move_to(up, self.speed)
        self.rig.move_to([target[0], target[1], z_safe], self.speed)
        if target[2] < z_safe:
            self.rig.move_to(target, self.speed)

    # -- the loop ------------------------------------------------------------------------------------------
    def run(self) -> View:
        """Register from the first touch to convergence (or ``max_contacts``); returns the final view."""
        view = self.target.view()
        mode = view.settings.mode
        if view.phase == "ready":
            c0 = self.first_touch()
            self.target.start(c0, self.indicate(c0) if mode == "human" else None, self.last_approach, self.last_start,
                              self.last_wrench)
        skips = 0
        z_auto = None
        while not self.stop_event.is_set():
            view = self.target.view()
            if view.phase != "running" or view.n_contacts >= self.max_contacts:
                break
            sug = view.suggestion
            if sug is None:
                break
            self.last_miss = None
            if mode == "human":
                contact = self.touch_surface(sug.point, sug.normal)
            else:
                if z_auto is None:
                    z_auto = self.auto_height(view.contacts[0].position)
                if sug.touch.direction is not None:
                    contact = self.approach_along(sug.touch.start, sug.touch.direction, z_auto)
                else:
                    contact = self.descend_at(sug.robot_xy, z_auto)
            if self.stop_event.is_set():
                break
            if contact is None:
                self.stats.skipped += 1
                skips += 1
                if skips > 50:
                    raise RuntimeError("50 suggestions in a row could not be touched: check the scenario")
                if self.last_miss is not None and self._report_miss(*self.last_miss):
                    continue
                self.target.skip()
                continue
            skips = 0
            self.target.confirm(contact, self.last_approach, self.last_start, self.last_wrench)
        return self.target.view()

    def _report_miss(self, start, direction, length) -> bool:
        """Tell the target about a guarded move that found nothing; False when it refused (the miss limit): then
        the suggestion is skipped instead."""
        try:
            self.target.miss(start, direction, length)
        except SessionError:
            return False
        return True


def register(session: Session, rig: Rig, **operator_kw) -> tuple[View, ScriptedOperator]:
    """Run a whole scripted registration on a session (convenience for tests and the benchmark). As the web app
    does, the session's automatic approaches start inside the rig's workspace."""
    if rig.can_move and rig.workspace is not None:
        session.set_reach(rig.workspace.lo, rig.workspace.hi)
    op = ScriptedOperator(SessionTarget(session), rig, seed=session.settings.seed, **operator_kw)
    return op.run(), op
