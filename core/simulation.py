"""Simulated registration trials (paper Sec. V-A): ground truth, simulated contacts, the trial loop.

Pure: a trial is a function of the mesh model, the scenario, the selector and a seed.

Robot frame. The simulated robot reports ball-centre positions ``c`` in its own frame; the hidden truth
is object-from-robot ``x_O = R* x_R + b*``. In the automatic mode the probe descends along the robot's
-z axis (``Scenario.approach = "vertical"``, the paper's set-up) or, with ``approach = "normal"``, moves along
the inward surface normal of a candidate point from a stand-off on its accessible side (:func:`normal_candidates`);
in the human-guided mode the operator touches a chosen surface point from any direction.
Every simulated contact carries isotropic Gaussian noise (``Scenario.noise``, 0.1 in the paper) and, optionally, a
constant offset ``Scenario.bias`` along the approach (a contact detector with latency reports the probe that far
past the true contact).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Protocol

import numpy as np

from .estimate import contact_residuals, true_errors
from .filter import RBPF, FilterConfig
from .pose import Pose
from .prior import Prior, auto_prior, human_prior, initialize, stopping_rule
from .rotations import euler_zyx_matrix


@dataclass(frozen=True)
class Truth(Pose):
    """Hidden object-from-robot pose ``x_O = R x_R + b``."""

    @property
    def R(self) -> np.ndarray:
        return self.rotation

    @property
    def b(self) -> np.ndarray:
        return self.translation

    def to_robot(self, p_object: np.ndarray) -> np.ndarray:
        return self.apply_inverse(p_object)

    def to_object(self, c_robot: np.ndarray) -> np.ndarray:
        return self.apply(c_robot)


# "normal-wide": normal approaches to any accessible point of the part, not only within the descents' touch region
APPROACHES = ("vertical", "normal", "normal-wide")


@dataclass(frozen=True)
class Scenario:
    """Everything about a simulated experiment except the touch-selection method."""

    mode: str  # "auto" | "human"
    center_xy: np.ndarray  # automatic prior centre (object x, y); the probe descends along -z
    auto_faces: np.ndarray  # faces a downward probe can touch
    human_faces: np.ndarray  # faces an operator can touch
    prior_halfwidth: float = 15.0  # 15 (auto) or 3 (human) per the paper
    touch_halfwidth: float = 30.0  # automatic touches: x-y offsets within +- this of the first contact
    noise: float = 0.1
    bias: float = 0.0  # constant offset of every contact along its approach direction (robot frame)
    auto_angle_deg: float = 10.0  # truth angles uniform in +- this (auto)
    human_angle_deg: tuple[float, float, float] = (20.0, 20.0, 180.0)
    human_z_halfwidth: float = 10.0
    approach: str = "vertical"  # automatic touches: "vertical" descents (the paper) | "normal" (normal_candidates)
    approach_standoff: float | None = None  # normal approaches start this far out (None: the part's diagonal)
    # (2,3) robot-frame box [lo, hi] a normal approach's start must lie in (the rig's workspace: the arm is not sent
    # where it would refuse to go); None: anywhere
    reach: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.approach not in APPROACHES:
            raise ValueError(f"unknown approach {self.approach!r}; choose from {', '.join(APPROACHES)}")

    @staticmethod
    def for_model(model, mode: str, center_xy=None, auto_faces=None, human_faces=None, **kw) -> Scenario:
        """Defaults for any mesh: centre = bounding-box centre, accessible faces from the normals."""
        lo, hi = model.bounds
        center = np.asarray(center_xy if center_xy is not None else 0.5 * (lo[:2] + hi[:2]), float)
        if auto_faces is None:
            auto_faces = model.face_normals[:, 2] > 0.2
        if human_faces is None:
            human_faces = model.face_normals[:, 2] > -0.3
        prior_hw = kw.pop("prior_halfwidth", 15.0 if mode == "auto" else 3.0)
        if "touch_halfwidth" not in kw:
            half = 0.5 * float(np.min(hi[:2] - lo[:2]))
            kw["touch_halfwidth"] = max(5.0, half - 15.0 - 5.0)
        return Scenario(mode, center, np.asarray(auto_faces), np.asarray(human_faces), prior_hw, **kw)


@dataclass(frozen=True)
class Touch:
    """A touch to make: an automatic x-y offset (robot frame, from the first contact; a vertical descent), an
    automatic straight approach (``start`` and unit ``direction``, robot frame; ``target`` the object-frame ball
    centre it aims at under the pose it was planned with), or a surface point (object frame) for the operator."""

    xy_offset: np.ndarray | None = None
    surface_point: np.ndarray | None = None
    start: np.ndarray | None = None
    direction: np.ndarray | None = None
    target: np.ndarray | None = None


class Selector(Protocol):
    name: str

    def select(self, filt: RBPF, scenario: Scenario, rng: np.random.Generator) -> Touch: ...


def random_candidates(model, scenario: Scenario, m: int, rng: np.random.Generator) -> list[Touch]:
    """``m`` random candidate touches of the scenario's mode (paper Sec. IV-B/C)."""
    if scenario.mode == "auto":
        offs = rng.uniform(-scenario.touch_halfwidth, scenario.touch_halfwidth, (m, 2))
        return [Touch(xy_offset=o) for o in offs]
    pts, _ = model.sample_surface(m, rng, face_mask=scenario.human_faces)
    return [Touch(surface_point=p) for p in pts]


def touch_candidates(filt: RBPF, scenario: Scenario, m: int, rng: np.random.Generator) -> list[Touch]:
    """``m`` random candidate touches of the scenario's mode and approach (automatic normal approaches need the
    filter: they are planned under its most probable particle)."""
    if scenario.mode == "auto" and scenario.approach != "vertical":
        return normal_candidates(filt, scenario, m, rng)
    return random_candidates(filt.model, scenario, m, rng)


def reference_pose(filt: RBPF) -> tuple[np.ndarray, np.ndarray]:
    """``(R, b)`` of the highest-weight particle (object-from-robot, ``x_O = R x_R + b``): the pose a normal
    approach is planned and checked under."""
    ps = filt.particles
    j = int(np.argmax(ps.log_weight))
    R = ps.rotation[j]
    return R, ps.anchor[j] - R @ filt.c0


def accessible_approaches(model, R: np.ndarray, b: np.ndarray, target: np.ndarray, normal: np.ndarray,
                          standoff: float, tol: float | None = None,
                          reach: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Straight approaches along the inward normal to object-frame ball centres ``target`` (N,3) with outward
    normals ``normal`` (N,3), planned under the pose ``(R, b)``: the robot-frame start ``target_R + standoff n_R``,
    the direction ``-n_R``, and whether the approach is accessible (N,) bool. Accessible means, under that pose:

    * the probe never moves upward (``n_R,z >= 0``): an approach from below cannot come through the table;
    * the ball centre at the target is at least the probe radius above the support plane (the table the part
      sits on: the plane through its lowest vertex), so the whole path, which descends, is above it too;
    * the straight path from the start to the target is free: the probe ball cast from the start along the
      direction first touches the part at the target (within ``tol``), not through another face or the part;
    * the start is reachable straight down from above the part (the travel an arm makes: up to a safe height,
      across, down to the start): the ball cast upward from the start touches nothing;
    * the start is inside ``reach`` (a (2,3) robot-frame box ``[lo, hi]``), when given.

    The trials use the part's diagonal as ``standoff``, the same as a vertical descent's start height, so the start
    is outside the part under any pose near this one. The app uses a quarter of it, to stay inside the rig's
    workspace."""
    target, normal = np.atleast_2d(target), np.atleast_2d(normal)
    tol = 1e-4 * model.scale if tol is None else tol
    g = (target - b) @ R  # R^T (x_O - b): ball centre, robot frame
    n_R = normal @ R
    start = g + standoff * n_R
    direction = -n_R
    support = float(np.min((model.vertices @ R)[:, 2] - (b @ R)[2]))
    ok = (n_R[:, 2] >= 0.0) & (g[:, 2] >= support + model.probe_radius)
    if reach is not None:
        lo, hi = np.asarray(reach, float)
        ok &= np.all((start >= lo) & (start <= hi), axis=1)
    if ok.any():  # the ray stops at the target's distance: no farther hit matters
        start_o = target[ok] + standoff * normal[ok]  # the start, object frame
        rays = model.raycast(start_o, -normal[ok], standoff + tol)
        up = model.raycast(start_o, R[:, 2], 2.0 * model.scale)  # robot +z, object frame
        ok[ok] = rays.hit & (np.abs(rays.t - standoff) <= tol) & ~up.hit
    return start, direction, ok


def normal_candidates(filt: RBPF, scenario: Scenario, m: int, rng: np.random.Generator,
                      rounds: int = 20) -> list[Touch]:
    """``m`` automatic touches along the inward surface normal: points uniform on the scenario's ``human_faces``
    (everything but the faces that look down), kept if, under the most probable particle, their robot-frame ball
    centre lies in the automatic touch region (x-y within ``touch_halfwidth`` of the first contact, as the
    vertical descents; anywhere on the part for ``approach = "normal-wide"``) and the approach is accessible
    (:func:`accessible_approaches`). Should too few be found in ``rounds`` batches, vertical descents fill the list
    (always accessible)."""
    model = filt.model
    R, b = reference_pose(filt)
    standoff = model.scale if scenario.approach_standoff is None else scenario.approach_standoff
    out: list[Touch] = []
    for _ in range(rounds):
        pts, faces = model.sample_surface(2 * m, rng, face_mask=scenario.human_faces)
        n = model.face_normals[faces]
        target = pts + model.probe_radius * n
        if scenario.approach == "normal":  # the region first: the path check casts a ray per point
            near = np.all(np.abs((target - b) @ R - filt.c0)[:, :2] <= scenario.touch_halfwidth, axis=1)
            target, n = target[near], n[near]
        start, direction, ok = accessible_approaches(model, R, b, target, n, standoff, reach=scenario.reach)
        for i in np.flatnonzero(ok)[: m - len(out)]:
            out.append(Touch(start=start[i], direction=direction[i], target=target[i]))
        if len(out) == m:
            return out
    return out + random_candidates(model, replace(scenario, approach="vertical"), m - len(out), rng)


@dataclass
class RandomSelector:
    """The baseline of every table: a uniformly random touch."""

    name: str = "random"

    def select(self, filt: RBPF, scenario: Scenario, rng: np.random.Generator) -> Touch:
        return touch_candidates(filt, scenario, 1, rng)[0]


class World:
    """The simulated physical world of one trial: the truth and how touches turn into contacts."""

    def __init__(self, model, scenario: Scenario, truth: Truth, c0_true: np.ndarray, rng: np.random.Generator):
        self.model = model
        self.scenario = scenario
        self.truth = truth
        self.c0_true = c0_true
        self.rng = rng
        self.first_approach: np.ndarray | None = None
        self.first_start: np.ndarray | None = None  # where the first contact's descent began (automatic mode)
        # The measured contact force direction (robot frame, unit), simulated only once ``force_rng`` is set (its own
        # generator: with it unset the world draws exactly the numbers it always did): the true outward normal
        # at the true contact, tilted against the approach's tangential part by a friction angle drawn uniformly
        # in [0, atan(friction)], plus isotropic sensor noise of force_noise (rad) per component.
        self.force_rng: np.random.Generator | None = None
        self.friction = 0.3
        self.force_noise = float(np.radians(1.0))
        self.first_force: np.ndarray | None = None
        self.last_force: np.ndarray | None = None  # of the latest contact made by ``touch``

    def _noisy(self, c: np.ndarray, approach: np.ndarray | None = None) -> np.ndarray:
        c = c + self.scenario.noise * self.rng.standard_normal(3)
        if self.scenario.bias != 0.0:  # (skipped at 0: the default trials stay bit for bit as they were)
            c = c + self.scenario.bias * approach
        return c

    def measure_force(self, ball_robot: np.ndarray, approach: np.ndarray) -> np.ndarray:
        """The measured force direction (robot frame) of a contact whose exact ball centre is ``ball_robot`` and whose
        probe moved along ``approach`` (robot frame) into it (class docstring; needs ``force_rng``)."""
        g = self.force_rng
        n = self.model.query(self.truth.to_object(ball_robot)[None]).normal[0] @ self.truth.R  # outward, robot
        a = np.asarray(approach, float) / np.linalg.norm(approach)
        a_t = a - (a @ n) * n
        if np.linalg.norm(a_t) < 1e-6:  # straight in along the normal: friction can lean any way
            a_t = np.cross(n, g.standard_normal(3))
        t = -a_t / np.linalg.norm(a_t)  # friction opposes the tip's tangential motion
        phi = g.uniform(0.0, np.arctan(self.friction))
        f = np.cos(phi) * n + np.sin(phi) * t + self.force_noise * g.standard_normal(3)
        return f / np.linalg.norm(f)

    def descent_start(self, xy_robot: np.ndarray) -> np.ndarray:
        """Where a descent at robot x-y begins: one part diagonal above the first contact."""
        return np.array([xy_robot[0], xy_robot[1], self.c0_true[2] + self.model.scale])

    def descend(self, xy_robot: np.ndarray) -> np.ndarray | None:
        """Exact ball-centre contact of a descent along robot -z at robot x-y, or None if it misses."""
        o = self.truth.to_object(self.descent_start(xy_robot))
        d = self.truth.R @ np.array([0.0, 0.0, -1.0])
        hit = self.model.raycast(o[None], d[None])
        if not hit.hit[0]:
            return None
        return self.truth.to_robot(hit.points[0])

    def straight(self, start: np.ndarray, direction: np.ndarray) -> np.ndarray | None:
        """Exact ball-centre contact of a straight approach from robot-frame ``start`` along ``direction``."""
        hit = self.model.raycast(self.truth.to_object(start)[None], (self.truth.R @ direction)[None])
        if not hit.hit[0]:
            return None
        return self.truth.to_robot(hit.points[0])

    def start(self, t: Touch) -> np.ndarray | None:
        """Where the straight approach of a touch begins (robot frame): a descent's start above the part, a
        straight approach's planned start; None for the operator's touches (no straight path is simulated)."""
        if t.direction is not None:
            return np.asarray(t.start, float)
        if t.xy_offset is not None:
            return self.descent_start(self.c0_true[:2] + t.xy_offset)
        return None

    def miss_length(self, t: Touch) -> float:
        """How far a guarded move that finds nothing travels: twice the part's diagonal from its start, which lies
        at most one diagonal out (past the whole part under the poses it was planned for)."""
        return 2.0 * self.model.scale

    def approach(self, t: Touch) -> np.ndarray:
        """Direction the probe moves into the contact (robot frame): -z for a descent, the planned direction of a
        straight approach; for the operator, into the surface along its normal (what the F/T force direction
        tells the app)."""
        if t.direction is not None:
            return np.asarray(t.direction, float)
        if t.xy_offset is not None:
            return np.array([0.0, 0.0, -1.0])
        q = self.model.query(np.asarray(t.surface_point)[None])
        return -(q.normal[0] @ self.truth.R)  # object-frame inward normal, in robot coordinates

    def touch(self, t: Touch) -> np.ndarray | None:
        """The measured contact (robot frame, with noise) for a touch, or None for no contact."""
        if t.direction is not None:
            d = np.asarray(t.direction, float)
            c = self.straight(np.asarray(t.start, float), d)
        elif t.xy_offset is not None:
            d = np.array([0.0, 0.0, -1.0])
            c = self.descend(self.c0_true[:2] + t.xy_offset)
        else:
            q = self.model.query(np.asarray(t.surface_point)[None])
            c = self.truth.to_robot(q.closest[0] + self.model.probe_radius * q.normal[0])
            d = -(q.normal[0] @ self.truth.R)
        if c is None:
            return None
        self.last_force = None if self.force_rng is None else self.measure_force(c, d)
        return self._noisy(c, d)


def draw_world(model, scenario: Scenario, rng: np.random.Generator) -> tuple[World, Prior, np.ndarray]:
    """Ground truth as in docs/design.md, "Priors", the prior the filter starts from, and the measured first contact."""
    c0_true = rng.uniform([-100.0, -100.0, 0.0], [100.0, 100.0, 100.0])
    for _ in range(1000):
        if scenario.mode == "auto":
            R = euler_zyx_matrix(rng.uniform(-1, 1, 3) * np.radians(scenario.auto_angle_deg))
            xy = scenario.center_xy + rng.uniform(-scenario.prior_halfwidth, scenario.prior_halfwidth, 2)
            top = model.bounds[1, 2] + 1.0
            q = model.raycast(np.array([[xy[0], xy[1], top]]), np.array([[0.0, 0.0, -1.0]]))
            if not q.hit[0]:
                continue
            d = R @ np.array([0.0, 0.0, -1.0])
            hit = model.raycast((q.points[0] - model.scale * d)[None], d[None])
            if not hit.hit[0] or not scenario.auto_faces[hit.face[0]]:
                continue
            p0 = hit.points[0]
            prior = auto_prior(scenario.center_xy, scenario.prior_halfwidth, scenario.auto_angle_deg,
                               scenario.auto_faces)
            if not prior.contains(p0):
                continue
        else:
            R = euler_zyx_matrix(rng.uniform(-1, 1, 3) * np.radians(scenario.human_angle_deg))
            s, f = model.sample_surface(1, rng, face_mask=scenario.human_faces)
            p0 = s[0] + model.probe_radius * model.face_normals[f[0]]
            guess = p0.copy()
            guess[:2] += rng.uniform(-scenario.prior_halfwidth, scenario.prior_halfwidth, 2)
            indicated = model.query(guess[None]).closest[0]  # the operator clicks on the model surface
            prior = human_prior(
                indicated, scenario.prior_halfwidth, scenario.human_z_halfwidth, face_mask=scenario.human_faces
            )
            if not prior.contains(p0):
                continue
        truth = Truth(R, p0 - R @ c0_true)
        world = World(model, scenario, truth, c0_true, rng)
        if scenario.mode == "auto":
            world.first_approach = np.array([0.0, 0.0, -1.0])
            world.first_start = c0_true + hit.t[0] * np.array([0.0, 0.0, 1.0])  # the descent that found p0
        else:
            world.first_approach = -(model.query(p0[None]).normal[0] @ R)
        return world, prior, world._noisy(c0_true, world.first_approach)
    raise RuntimeError("could not draw a ground-truth pose for this scenario (is the prior region on the mesh?)")


@dataclass
class TrialSettings:
    max_contacts: int = 100
    tol_translation: float = 1.0
    tol_rotation_deg: float = 1.0
    confidence: float = 0.95
    stop: str = "declared"  # "declared" | "truth" | "cap"
    max_misses: int = 50
    config: FilterConfig = field(default_factory=FilterConfig)


def run_trial(model, scenario: Scenario, selector: Selector, settings: TrialSettings, seed: int,
              world_factory=None) -> dict:
    """One registration from the prior to the stopping rule (or the cap). Returns a JSON-able record.

    ``world_factory(model, scenario, rng) -> (world, prior, c0)`` replaces :func:`draw_world` (the default): a
    world whose ``touch`` makes the contacts some other way (``touchreg table --hardware``: through a simulated
    arm, F/T sensor and contact detector), with the same ``truth``, ``first_approach`` and ``approach``."""
    rng = np.random.default_rng(seed)
    world, prior, c0 = (world_factory or draw_world)(model, scenario, rng)
    force_normal = settings.config.force_normal
    if force_normal and not getattr(world, "measures_force", False):  # (a cell's sensor measures its own)
        # (its own stream: the world's draws stay as they are without the term)
        if not hasattr(world, "measure_force"):
            raise ValueError("the force-normal term needs a world that simulates the force direction")
        world.force_rng = np.random.default_rng([seed, 0xF0])
        world.first_force = world.measure_force(world.c0_true, world.first_approach)
    filt = initialize(model, prior, c0, settings.config, rng, first_approach=world.first_approach,
                      first_start=getattr(world, "first_start", None),
                      first_force=world.first_force if force_normal else None)
    start_of = getattr(world, "start", None)  # where each touch's straight path began (None: no free path known)
    t_start = time.perf_counter()
    tol_t, tol_r = settings.tol_translation, settings.tol_rotation_deg
    errors_t, errors_r, p_within, n_particles = [], [], [], []
    m_truth = m_declared = None
    declared_errors = None
    misses = 0
    select_s = update_s = 0.0
    noise = None
    warned_at = []  # contact counts at which the posterior failed the outlier-consistency test (the app's warning)
    fit_blocked_at = []  # ... at which only the residual fit test kept the rule from declaring (its warning)
    noise_reruns_at = []  # contact counts at which the registration was re-run at another noise (scaled noise)
    while True:
        if filt.config.noise is not None:
            noise = filt.noise_posterior()
        reruns = filt.noise_reruns
        filt, est, unc = stopping_rule(filt, prior, np.random.default_rng([seed, 0x5CA1ED, reruns]), tol_t, tol_r,
                                       settings.confidence)
        if filt.noise_reruns != reruns:
            noise_reruns_at.append(filt.n_contacts)
        et, er = true_errors(est, world.truth.R, world.truth.b, model.reference_point)
        errors_t.append(et)
        errors_r.append(er)
        p_within.append(unc.p_within)
        n_particles.append(len(filt.particles))
        n = filt.n_contacts
        if not unc.consistent:
            warned_at.append(n)
        if unc.fit_blocks:
            fit_blocked_at.append(n)
        if m_truth is None and et <= tol_t and er <= tol_r:
            m_truth = n
        if m_declared is None and unc.converged:
            m_declared = n
            declared_errors = (et, er)
        if settings.stop == "declared" and m_declared is not None:
            break
        if settings.stop == "truth" and m_truth is not None:
            break
        if n >= settings.max_contacts:
            break
        contact = None
        while contact is None:
            t0 = time.perf_counter()
            touch = selector.select(filt, scenario, rng)
            select_s += time.perf_counter() - t0
            contact = world.touch(touch)
            start = None if start_of is None else start_of(touch)
            if contact is None:
                misses += 1
                if misses > settings.max_misses:
                    raise RuntimeError("too many touches missed the object; check the scenario's touch region")
                if start is not None:  # the free-space evidence of the miss (recorded only, with the term off)
                    filt.miss(start, world.approach(touch), world.miss_length(touch))
        t0 = time.perf_counter()
        filt.update(contact, world.approach(touch), start, world.last_force if force_normal else None)
        update_s += time.perf_counter() - t0
    false_conv = None
    if m_declared is not None:
        false_conv = bool(declared_errors[0] > tol_t or declared_errors[1] > tol_r)
    n_up = max(filt.n_contacts - 1, 1)
    # the residuals at the final estimate: what a cell's noise is pooled from (core.noise.pooled_noise_of)
    res = contact_residuals(filt, est)
    record = {
        "seed": int(seed),
        "mode": scenario.mode,
        "method": selector.name,
        "measurements_to_truth": m_truth,
        "measurements_declared": m_declared,
        "success": m_truth is not None,
        "declared": m_declared is not None,
        "false_convergence": false_conv,
        "declared_translation_error": None if declared_errors is None else declared_errors[0],
        "declared_rotation_error_deg": None if declared_errors is None else declared_errors[1],
        "final_translation_error": errors_t[-1],
        "final_rotation_error_deg": errors_r[-1],
        "n_contacts": filt.n_contacts,
        "misses": misses,
        "errors_translation": errors_t,
        "errors_rotation_deg": errors_r,
        "p_within": p_within,
        "n_particles": n_particles,
        "warned_at": warned_at,
        "restarts": filt.restarts,
        "seconds": time.perf_counter() - t_start,
        "update_ms_mean": 1000.0 * update_s / n_up,
        "select_ms_mean": 1000.0 * select_s / n_up,
        "residuals": res.distance.tolist(),
    } | ({} if noise is None else {"noise_sigma_mean": noise.sigma_mean, "noise_sigma_std": noise.sigma_std,
                                   "noise_sigma_working": float(noise.sigma[noise.working])})
    if fit_blocked_at:  # (absent when never: the records stay as they were)
        record["fit_blocked_at"] = fit_blocked_at
    if noise_reruns_at:  # (likewise)
        record["noise_reruns_at"] = noise_reruns_at
        record["noise_sigma"] = float(np.sqrt(filt.config.measurement.variance))
    return record


def summarize(trials: list[dict], max_contacts: int = 100) -> dict:
    """Table statistics over trials (docs/design.md, "Stopping rule": the counts). A failed trial counts as the cap."""
    n = len(trials)
    m = np.array([t["measurements_to_truth"] if t["success"] else max_contacts for t in trials], float)
    declared = [t for t in trials if t["declared"]]
    md = np.array([t["measurements_declared"] for t in declared], float)
    false = [t for t in declared if t["false_convergence"]]
    fin_t = [t["declared_translation_error"] if t["declared"] else t["final_translation_error"] for t in trials]
    fin_r = [t["declared_rotation_error_deg"] if t["declared"] else t["final_rotation_error_deg"] for t in trials]
    return {
        "trials": n,
        "success_rate": float(np.mean([t["success"] for t in trials])) if n else 0.0,
        "declared_rate": len(declared) / n if n else 0.0,
        "false_convergence_rate": len(false) / len(declared) if declared else 0.0,
        "mean_measurements": float(m.mean()) if n else float("nan"),
        "se_measurements": float(m.std(ddof=1) / np.sqrt(n)) if n > 1 else float("nan"),
        "mean_measurements_declared": float(md.mean()) if len(md) else None,
        "se_measurements_declared": float(md.std(ddof=1) / np.sqrt(len(md))) if len(md) > 1 else None,
        "median_translation_error": float(np.median(fin_t)) if n else float("nan"),
        "median_rotation_error_deg": float(np.median(fin_r)) if n else float("nan"),
        "mean_seconds_per_trial": float(np.mean([t["seconds"] for t in trials])) if n else float("nan"),
    }
