"""Initial particle sets for the automatic and the human-guided priors (docs/design.md, "Priors"; paper Sec. V-A).

* Automatic: the probe's first x, y lies within +-``halfwidth`` (15) of the object centre; angles are
  small. Particles: anchors uniform (area-weighted) on the probe-accessible surface inside that square,
  rotation Gaussian with mean identity and covariance ``(10 deg)^2 I``.
* Human-guided: the operator indicates the first touch; the true one lies within +-``halfwidth`` (3)
  in x, y. Anchors uniform on the surface in that square (and within ``z_halfwidth`` of the indicated
  height, so a part with overhangs does not put particles on its underside); per-particle rotation
  mean uniform in (+-20, +-20, +-180) deg, covariance ``(20 deg)^2 I``.

Anchors are ball centres: a surface sample ``s`` with outward normal ``n`` becomes ``s + r n`` plus
Gaussian noise along ``n`` with the measurement variance (the first contact is itself a noisy
measurement of the surface).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .estimate import PoseEstimate, Uncertainty, estimate_pose, uncertainty
from .filter import RBPF, FilterConfig, ParticleSet, refine_rotations
from .rotations import euler_zyx_matrix


@dataclass(frozen=True)
class Prior:
    """Where the first contact can be and how the rotation is distributed before any update."""

    mode: str  # "auto" | "human"
    center: np.ndarray  # (3,) object coords: region centre (z used only for the human z window)
    halfwidth: float  # half side of the x-y square
    z_halfwidth: float  # half height of the window (inf: any height)
    mean_range_deg: tuple[float, float, float]  # rotation means uniform in +-range about (x, y, z)
    std_deg: float  # rotation error standard deviation per axis
    face_mask: np.ndarray | None = None  # faces the probe can touch

    def contains(self, points: np.ndarray) -> np.ndarray:
        d = np.abs(np.asarray(points) - self.center)
        return (d[..., 0] <= self.halfwidth) & (d[..., 1] <= self.halfwidth) & (d[..., 2] <= self.z_halfwidth)

    def to_dict(self) -> dict:
        return {
            "mode": self.mode,
            "center": np.asarray(self.center).tolist(),
            "halfwidth": self.halfwidth,
            "z_halfwidth": self.z_halfwidth if np.isfinite(self.z_halfwidth) else None,
            "mean_range_deg": list(self.mean_range_deg),
            "std_deg": self.std_deg,
        }


def auto_prior(center_xy, halfwidth: float = 15.0, std_deg: float = 10.0, face_mask=None) -> Prior:
    c = np.array([center_xy[0], center_xy[1], 0.0])
    return Prior("auto", c, halfwidth, np.inf, (0.0, 0.0, 0.0), std_deg, face_mask)


def human_prior(
    indicated_point, halfwidth: float = 3.0, z_halfwidth: float = 10.0, std_deg: float = 20.0, face_mask=None
) -> Prior:
    return Prior("human", np.asarray(indicated_point, float), halfwidth, z_halfwidth, (20.0, 20.0, 180.0), std_deg,
                 face_mask)


class PriorRegionError(ValueError):
    """The prior region contains no touchable surface."""


def sample_region(model, prior: Prior, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``n`` area-uniform surface points inside the prior region, and their faces (rejection sampling)."""
    tri = model.vertices[model.faces]
    lo, hi = tri.min(axis=1), tri.max(axis=1)
    box_lo = prior.center - np.array([prior.halfwidth, prior.halfwidth, prior.z_halfwidth])
    box_hi = prior.center + np.array([prior.halfwidth, prior.halfwidth, prior.z_halfwidth])
    mask = np.all(hi >= box_lo, axis=1) & np.all(lo <= box_hi, axis=1) & (model.face_areas > 0)
    if prior.face_mask is not None:
        mask &= prior.face_mask
    if not mask.any():
        raise PriorRegionError(
            f"no touchable surface within +-{prior.halfwidth:g} of ({prior.center[0]:.3g}, {prior.center[1]:.3g})"
        )
    pts_all, faces_all, got = [], [], 0
    for _ in range(200):
        pts, faces = model.sample_surface(max(2 * n, 1000), rng, face_mask=mask)
        keep = prior.contains(pts)
        pts_all.append(pts[keep])
        faces_all.append(faces[keep])
        got += int(keep.sum())
        if got >= n:
            break
    if got == 0:
        raise PriorRegionError("the prior region's surface area is too small to sample")
    pts = np.concatenate(pts_all)
    faces = np.concatenate(faces_all)
    if got < n:  # tiny region: reuse samples rather than fail
        sel = rng.integers(0, got, n)
        pts, faces = pts[sel], faces[sel]
    return pts[:n], faces[:n]


def initialize(
    model,
    prior: Prior,
    first_contact: np.ndarray,
    config: FilterConfig | None = None,
    rng: np.random.Generator | None = None,
    n: int | None = None,
    first_approach: np.ndarray | None = None,
    first_start: np.ndarray | None = None,
    first_force: np.ndarray | None = None,
) -> RBPF:
    """An RBPF whose particles follow ``prior``, anchored at ``first_contact`` (robot coordinates);
    ``first_approach`` is the direction the probe approached it from (robot frame), if known, and ``first_start``
    where that straight approach began (:meth:`RBPF.set_first_start`: the free-space term), ``first_force`` the force
    direction measured at it (:meth:`RBPF.set_first_force`: the force-normal term)."""
    config = config or FilterConfig()
    rng = rng if rng is not None else np.random.default_rng()
    n = n or config.schedule.initial
    pts, faces = sample_region(model, prior, n, rng)
    normals = model.face_normals[faces]
    s_meas = np.sqrt(config.measurement.variance)
    anchor = pts + normals * (model.probe_radius + s_meas * rng.standard_normal(n))[:, None]

    rng_deg = np.radians(np.asarray(prior.mean_range_deg))
    means = rng.uniform(-1.0, 1.0, (n, 3)) * rng_deg
    rotation = euler_zyx_matrix(means)
    var = np.radians(prior.std_deg) ** 2
    cov = np.broadcast_to(np.eye(3) * var, (n, 3, 3)).copy()

    # The first contact's plane (its rotation Jacobian is zero: it only pins p0 along the normal).
    q = model.query(anchor)
    offset = np.einsum("ja,ja->j", q.normal, anchor) - q.distance
    info_anchor = np.eye(3) / (prior.halfwidth**2 / 3.0)  # uniform square: variance a^2/3
    info_rotation = np.eye(3) / var
    info = np.zeros((n, 6, 6))
    info[:, :3, :3] = info_anchor + q.normal[:, :, None] * q.normal[:, None, :] / config.measurement.variance
    info[:, 3:, 3:] = info_rotation
    particles = ParticleSet(
        anchor, rotation, cov, np.zeros(n), info, rotation.copy(),
        q.normal[:, None, :].copy(), offset[:, None].copy(), anchor[:, None, :].copy(),
        np.full((n, 1), config.measurement.variance), np.zeros(n),
    )
    filt = RBPF(model, particles, first_contact, config, rng, info_rotation, info_anchor, prior.contains)
    if first_approach is not None:
        a = np.asarray(first_approach, float)
        filt.approaches[0] = a / np.linalg.norm(a)
    refine_rotations(particles, filt.displacements, info_rotation, info_anchor, config.measurement, model, 1,
                     approaches=filt.approach_array)
    if first_start is not None:
        filt.set_first_start(first_start)
    if first_force is not None:
        filt.set_first_force(first_force)
    return filt


def rerun(filt: RBPF, prior: Prior, config: FilterConfig, rng: np.random.Generator) -> RBPF:
    """``filt``'s registration re-run from ``prior`` under another ``config`` (a wider noise): a fresh
    :func:`initialize` at the first contact, then every later contact and every miss with the approach, start and
    force direction it had (the order of the evidence does not change the posterior)."""
    known = [None if np.isnan(x).any() else x for x in (filt.approaches[0], filt.starts[0], filt.forces[0])]
    new = initialize(filt.model, prior, filt.c0, config, rng, first_approach=known[0], first_start=known[1],
                     first_force=known[2])
    for t in range(1, filt.n_contacts):
        a, s, f = (None if np.isnan(x).any() else x for x in (filt.approaches[t], filt.starts[t], filt.forces[t]))
        new.update(filt.contacts[t], a, s, f)
    for m in filt.missed:
        new.miss(*m)
    return new


def rerun_at_noise(filt: RBPF, prior: Prior, sigma: float, rng: np.random.Generator) -> RBPF:
    """:func:`rerun` with the measurement noise ``sigma`` (the model's ``sigma_f`` and ``sigma_z`` scaled alike:
    ``MeasurementModel.noise_scale``), e.g. ``ResidualNoise.rerun_sigma()``; its ``noise_reruns`` one more."""
    m = filt.config.measurement
    config = replace(filt.config, measurement=replace(m, noise_scale=float(sigma) / np.sqrt(m.prior_variance)))
    new = rerun(filt, prior, config, rng)
    new.noise_reruns = filt.noise_reruns + 1
    return new


def rerun_if_noise_differs(filt: RBPF, prior: Prior, unc: Uncertainty, rng: np.random.Generator) -> RBPF | None:
    """With the scaled noise model, re-runs left (``FilterConfig.max_noise_reruns``) and the stopping rule's
    posterior within its confidence (``unc``, the rule evaluated on ``filt``): the registration re-run at the noise
    its residuals show (:func:`rerun_at_noise`) when they show the contacts noisier than its working noise, or a
    re-run wider than they are (``ResidualNoise.rerun_sigma``); else None (docs/design.md, Stopping rule: the noise
    from the residuals). Only where it would declare: earlier, the residuals at an estimate still far from the fit
    overstate the noise (re-run after every contact instead, 7-69% of the Table I registrations, whose contacts
    have 0.1, were moved to a wider noise, most at the 7th contact, and back), and a re-run then changes the
    registration's course for nothing."""
    noise = unc.residual_noise
    if noise is None or unc.p_within < unc.confidence or filt.noise_reruns >= filt.config.max_noise_reruns:
        return None
    # (never below the filter's own model noise: a filter much narrower than the paper's 0.32 loses the true mode in
    # the automatic mode's wide prior; a cell's pooled noise, when narrower, enters the rule as its prior only)
    sigma = noise.rerun_sigma(floor=float(np.sqrt(filt.config.measurement.prior_variance)))
    return None if sigma is None else rerun_at_noise(filt, prior, sigma, rng)


def stopping_rule(filt: RBPF, prior: Prior, rng: np.random.Generator, tol_translation: float = 1.0,
                  tol_rotation_deg: float = 1.0, confidence: float = 0.95) -> tuple[RBPF, PoseEstimate, Uncertainty]:
    """The stopping rule on ``filt`` (:func:`estimate_pose`, :func:`uncertainty`) after the re-run
    :func:`rerun_if_noise_differs` asks for, if any (``rng`` its stream): ``(filter, estimate, uncertainty)``."""
    est = estimate_pose(filt, tol_translation, tol_rotation_deg)
    unc = uncertainty(filt, est, tol_translation, tol_rotation_deg, confidence)
    rerun = rerun_if_noise_differs(filt, prior, unc, rng)
    if rerun is None:
        return filt, est, unc
    est = estimate_pose(rerun, tol_translation, tol_rotation_deg)
    return rerun, est, uncertainty(rerun, est, tol_translation, tol_rotation_deg, confidence)
