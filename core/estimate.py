"""Pose estimate, its uncertainty, the stopping rule and per-contact residuals (docs/design.md, "Stopping rule").

Conventions. The filter estimates object-from-robot ``x_O = R x_R + b``. What a user wants is the
object in robot coordinates, ``T_robot_object = [[R^T, -R^T b], [0, 1]]``. Errors are measured on the
object's reference point (the centre of its bounding box) expressed in robot coordinates,
``ref_R = R^T (ref_O - b)``, and on the rotation angle of ``R_hat R*^T``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from ._filter_kernels import mode_kernel
from .filter import RBPF, MeasurementModel
from .noise import ResidualNoise, residual_noise
from .pose import Pose
from .rotations import exp_so3, relative_angle, weighted_chordal_mean


@dataclass(frozen=True)
class PoseEstimate(Pose):
    """The estimated object-from-robot pose (``rotation`` R, ``translation`` b) and what it was taken from."""

    reference_robot: np.ndarray  # (3,) reference point in robot coordinates
    mode_weight: float  # posterior mass of the mode the estimate was taken from

    @property
    def T_robot_object(self) -> np.ndarray:
        """The object in robot coordinates, ``x_R = T [x_O, 1]``: the inverse of object-from-robot."""
        return self.inverse().matrix

    def to_robot(self, points_object: np.ndarray) -> np.ndarray:
        return self.apply_inverse(points_object)

    def to_object(self, points_robot: np.ndarray) -> np.ndarray:
        return self.apply(points_robot)


@dataclass(frozen=True)
class Uncertainty:
    translation_95: float  # 95% bound on the reference-point position error (mesh units)
    rotation_95_deg: float  # 95% bound on the rotation error (deg)
    p_within: float  # posterior probability that both errors are within the tolerances
    converged: bool  # p_within >= confidence, consistent and fit_ok
    tol_translation: float
    tol_rotation_deg: float
    angle_std_deg: float  # mean per-particle rotation std (deg), for display
    n_outliers: int = 0  # contacts the posterior explains with the outlier term
    outlier_p_value: float = 1.0  # P(Binomial(T, eps) >= n_outliers)
    consistent: bool = True  # outlier_p_value >= the test level: the posterior is not a lost mode
    fit_p_value: float = 1.0  # P(chi2(n - 6) >= the inlier residuals' chi-square at the estimate) (fit_test)
    fit_rms: float = 0.0  # those residuals' rms (mesh units)
    fit_ok: bool = True  # fit_p_value >= FilterConfig.fit_alpha: a declaration needs it too
    confidence: float = 0.95  # the confidence the rule was evaluated at
    # the contacts' noise the rule marginalized out (FilterConfig.residual_noise_dof > 0), else None
    residual_noise: ResidualNoise | None = None
    # the rule's draws were capped: the residuals read cleaner than the working noise (FilterConfig.
    # residual_noise_clean_max_ratio, residual_noise_clean_rms_ratio)
    noise_capped: bool = False

    @property
    def fit_blocks(self) -> bool:
        """The residual fit test is what keeps the rule from declaring (the app warns then, not before: early in a
        registration the estimate is not yet the fit and the test fails now and then on healthy contacts)."""
        return not self.fit_ok and self.consistent and self.p_within >= self.confidence


def reference_in_robot(rotation: np.ndarray, translation: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """``R^T (ref - b)`` for (...,3,3) rotations and (...,3) translations."""
    return np.einsum("...ba,...b->...a", rotation, ref - translation)


def estimate_pose(
    filt: RBPF, tol_translation: float = 1.0, tol_rotation_deg: float = 1.0, n_centres: int = 64
) -> PoseEstimate:
    """Estimate from the dominant mode: the weighted chordal mean of ``R_bar`` and mean of ``b`` over the
    particles near the densest of the top-weighted particles (a kernel density over reference-point
    position and rotation, bandwidth twice the tolerances)."""
    ps = filt.particles
    w = filt.posterior_weights()
    b = ps.translations(filt.c0)
    ref = filt.model.reference_point
    refs = reference_in_robot(ps.rotation, b, ref)
    quats = Rotation.from_matrix(ps.rotation).as_quat()
    bw_t = 2.0 * tol_translation
    bw_r = np.radians(2.0 * tol_rotation_deg)
    top = np.argsort(w)[::-1][: min(n_centres, len(w))]
    # Squared distances as matrix products; squared angles from quaternion dots,
    # theta^2 ~ 4 (1 - (q_i . q_c)^2) = 4 sin^2(theta / 2), exact enough inside the kernel's reach.
    sq = np.einsum("ja,ja->j", refs, refs)
    # kernel exp(max(-0.5 d2 / bw_t^2 - 0.5 a2 / bw_r^2, -60)) with d2 = max(sq_c + sq_j - 2 refs_c . refs_j, 0) and
    # a2 = 4 max(1 - (q_c . q_j)^2, 0), compiled in one pass (clamped: denormal results of exp() are very slow)
    kernel = mode_kernel(sq, top, refs[top] @ refs.T, quats[top] @ quats.T, bw_t**2, bw_r**2)
    dens = kernel @ w
    c = top[int(np.argmax(dens))]
    near = (np.sum((refs - refs[c]) ** 2, axis=-1) <= (3 * bw_t) ** 2) & (
        4.0 * (1.0 - (quats @ quats[c]) ** 2) <= (3 * bw_r) ** 2
    )
    wn = w * near
    R_hat = weighted_chordal_mean(ps.rotation[near], wn[near])
    b_hat = np.einsum("j,ja->a", wn, b) / wn.sum()
    return PoseEstimate(R_hat, b_hat, reference_in_robot(R_hat, b_hat, ref), float(wn.sum()))


def posterior_samples(
    filt: RBPF, n: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Draw (rotation, translation) samples from the filter's own posterior: a particle by weight,
    then its rotation Gaussian. (The anchor is the particle's; the roughening kernel's spread is
    covered by the particle cloud itself.) With a learned noise model, a (particle, noise hypothesis) pair
    by its weight ``P_jk``, then that pair's rotation Gaussian (:mod:`touchreg.core.noise`): the noise
    marginalized out."""
    ps = filt.particles
    post = filt.noise_posterior()
    if post is None:
        j = rng.choice(len(ps), size=n, p=ps.weights)
        mean = None
    else:
        K = post.pair_weight.shape[1]
        jk = rng.choice(len(ps) * K, size=n, p=post.pair_weight.ravel())
        j, k = jk // K, jk % K
        mean = post.delta[j, k]
    # one factorization per distinct (particle, hypothesis) drawn, not per sample (the same factors)
    if post is None:
        u, inv = np.unique(j, return_inverse=True)
        L = np.linalg.cholesky(ps.cov[u] + 1e-15 * np.eye(3))[inv]
    else:
        u, inv = np.unique(jk, return_inverse=True)
        L = np.linalg.cholesky(post.cov.reshape(-1, 3, 3)[u] + 1e-15 * np.eye(3))[inv]
    delta = np.einsum("nab,nb->na", L, rng.standard_normal((n, 3)))
    if mean is not None:
        delta = delta + mean
    R = exp_so3(delta) @ ps.rotation[j]
    b = ps.anchor[j] - np.einsum("nab,b->na", R, filt.c0)
    return R, b


def uncertainty(
    filt: RBPF,
    estimate: PoseEstimate,
    tol_translation: float = 1.0,
    tol_rotation_deg: float = 1.0,
    confidence: float = 0.95,
    n_samples: int = 4000,
    seed: int = 12345,
    consistency_alpha: float | None = None,
) -> Uncertainty:
    """95% bounds and the stopping rule: converged when the posterior probability that the translation
    error is within ``tol_translation`` AND the rotation error within ``tol_rotation_deg`` is at least
    ``confidence``, and the posterior is consistent with the measurement model. A fixed sampling seed
    (common random numbers) keeps the rule from flickering.

    Consistency: ``p_within`` is computed under the posterior, which is only as good as the particle
    set. A set that lost the true mode can be confident about a wrong one by explaining the
    contradicting contacts as outliers (seen: 8 of 24 contacts, 16 units / 6 deg off, p_within 0.97).
    Under the model the number of outliers is ``~ Binomial(T, eps)``; the rule refuses to declare
    while ``P(K >= n_outliers) < consistency_alpha`` (default ``FilterConfig.consistency_alpha`` = 0.05: one
    outlier never blocks it (``FilterConfig.min_outliers_lost`` = 2), two block it up to 18 contacts, three up
    to 41; :meth:`RBPF.is_consistent`)."""
    rng = np.random.default_rng(seed)
    R, b = posterior_samples(filt, n_samples, rng)
    refs = reference_in_robot(R, b, filt.model.reference_point)
    et = np.linalg.norm(refs - estimate.reference_robot, axis=1)
    er = np.degrees(relative_angle(R, estimate.rotation[None]))
    r = inlier_residuals(filt, estimate)
    noise = residual_noise_of(filt, r)
    capped = False
    if noise is not None:
        # the posterior at the working noise, each sample's deviation scaled by a draw of sigma / sigma_w (at least
        # FilterConfig.residual_noise_min_ratio: the particle set's own spread is not trusted below that fraction)
        ratio = np.maximum(noise.draw_ratio(n_samples, rng), filt.config.residual_noise_min_ratio)
        # ... and, while the residuals read cleaner than the working noise, at most residual_noise_clean_max_ratio
        cap = filt.config.residual_noise_clean_max_ratio
        capped = cap > 0 and noise.reads_cleaner(filt.config.residual_noise_clean_rms_ratio)
        if capped:
            ratio = np.minimum(ratio, max(cap, filt.config.residual_noise_min_ratio))
        et, er = et * ratio, er * ratio
    p = float(np.mean((et <= tol_translation) & (er <= tol_rotation_deg)))
    ps = filt.particles
    ang_std = float(np.degrees(np.sqrt(np.einsum("jaa->j", ps.cov) / 3.0)) @ ps.weights)
    n_out, p_value = counts = filt.consistency()
    fit_p, fit_rms = fit_test(filt, estimate, r)
    fit_ok = fit_p >= filt.config.fit_alpha
    consistent = filt.is_consistent(consistency_alpha, counts)
    return Uncertainty(
        float(np.quantile(et, 0.95)),
        float(np.quantile(er, 0.95)),
        p,
        p >= confidence and consistent and fit_ok,
        tol_translation,
        tol_rotation_deg,
        ang_std,
        n_out,
        p_value,
        consistent,
        fit_p,
        fit_rms,
        fit_ok,
        confidence,
        noise,
        capped,
    )


FIT_INLIER_SIGMAS = 4.0  # residuals beyond this many model sigmas are the outlier test's, not the fit test's


def inlier_residuals(filt: RBPF, estimate: PoseEstimate) -> np.ndarray:
    """The signed distances of the contacts to the surface under the estimate, those within
    ``FIT_INLIER_SIGMAS`` sigmas of the filter's noise (the others are the outlier test's)."""
    sigma = float(np.sqrt(filt.config.measurement.variance))
    if filt.n_contacts == 0:
        return np.zeros(0)
    r = filt.model.query(estimate.to_object(np.asarray(filt.contacts))).distance
    return r[np.abs(r) <= FIT_INLIER_SIGMAS * sigma]


def residual_noise_of(filt: RBPF, inliers: np.ndarray) -> ResidualNoise | None:
    """The contacts' noise from their inlier residuals (:func:`inlier_residuals`) with the scaled noise model
    (``FilterConfig.residual_noise_dof`` > 0): the model's noise its prior (or ``FilterConfig.residual_noise_sigma``),
    the filter's noise (the model's, or another after a re-run) what its draws are scaled from; else None."""
    if filt.config.residual_noise_dof <= 0 or filt.config.noise is not None:
        return None
    m, cfg = filt.config.measurement, filt.config
    prior_sigma = cfg.residual_noise_sigma if cfg.residual_noise_sigma > 0 else np.sqrt(m.prior_variance)
    return residual_noise(inliers, prior_sigma, cfg.residual_noise_dof, working_sigma=np.sqrt(m.variance))


def fit_test(filt: RBPF, estimate: PoseEstimate, inliers: np.ndarray | None = None) -> tuple[float, float]:
    """(p-value, rms) of the residual fit test: the signed distances ``r_t`` of the contacts to the surface under the
    estimate, the inliers (``|r_t| <= 4 sigma``), ``X = sum_t r_t^2 / sigma^2`` against ``chi2(n - 6)`` (six pose
    parameters fitted; ``sigma`` the model's total noise). Under the model, at the least-squares fit,
    ``X ~ chi2(n - 6)``; the estimate is not that fit, which makes ``X`` larger (early in a registration the test
    fails now and then on healthy contacts: the app warns only when it blocks a declaration), and contacts cleaner
    than the model make it smaller. A small p-value says the estimate explains the contacts worse than the noise
    allows: a wrong pose that no single contact contradicts (docs/design.md, Stopping rule). Seen:
    B, vertical descents, 42 contacts 15.6 deg off at 0.52 rms, p = 7e-10, while every healthy declaration of the
    Table I re-run had p > 0.35. p = 1 with too few inliers (n <= 6) and with a learned noise (its own posterior
    says how noisy the contacts are)."""
    if filt.config.noise is not None or filt.n_contacts <= 6:
        return 1.0, 0.0
    sigma = float(np.sqrt(filt.config.measurement.variance))
    r = inlier_residuals(filt, estimate) if inliers is None else inliers
    if len(r) <= 6:
        return 1.0, 0.0
    return float(chi2.sf(np.sum((r / sigma) ** 2), len(r) - 6)), float(np.sqrt(np.mean(r**2)))


@dataclass(frozen=True)
class Residuals:
    distance: np.ndarray  # (T,) signed distance of each contact under the estimate (mesh units)
    normalized: np.ndarray  # (T,) distance / sqrt(sigma_f^2 + sigma_z^2)
    outlier: np.ndarray  # (T,) bool, |normalized| > threshold
    feature: np.ndarray  # (T,) nearest feature type (0 face, 1 edge, 2 vertex)
    closest: np.ndarray  # (T,3) closest model point (object coordinates)


def contact_residuals(
    filt: RBPF, estimate: PoseEstimate, measurement: MeasurementModel | None = None, threshold: float = 4.0
) -> Residuals:
    """Residual of every contact so far under the estimate; contacts beyond ``threshold`` sigmas are
    flagged as outliers."""
    meas = measurement or filt.config.measurement
    pts = estimate.to_object(np.asarray(filt.contacts))
    q = filt.model.query(pts)
    norm = q.distance / np.sqrt(meas.variance)
    return Residuals(q.distance, norm, np.abs(norm) > threshold, q.feature, q.closest)


def true_errors(
    estimate: PoseEstimate, R_true: np.ndarray, b_true: np.ndarray, ref: np.ndarray
) -> tuple[float, float]:
    """(translation error of the reference point in robot coordinates, rotation error in deg)."""
    ref_true = reference_in_robot(R_true, b_true, ref)
    et = float(np.linalg.norm(estimate.reference_robot - ref_true))
    er = float(np.degrees(relative_angle(estimate.rotation, R_true)))
    return et, er
