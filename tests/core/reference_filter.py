"""Numpy reference of the filter's two compiled hot paths (the implementation before they were fused into
numba kernels, core/_filter_kernels.py). Tests compare the kernels against it row by row: same equations,
written with whole-array operations, so an indexing or algebra slip in the kernels shows up as a mismatch.
"""

from __future__ import annotations

import numpy as np
from touchreg.core.filter import LOG_2PI, ContactUpdate, MeasurementModel, ParticleSet
from touchreg.core.rotations import exp_so3, log_so3


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.cross`` for (..., 3) arrays."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


def robust_noise(residual: np.ndarray, measurement: MeasurementModel) -> np.ndarray:
    """IRLS variance ``R / r`` with ``r`` the inlier responsibility of each residual (given the pose)."""
    R = measurement.variance
    log_in = np.log1p(-measurement.outlier_prob) - 0.5 * (LOG_2PI + np.log(R) + residual * residual / R)
    r = np.exp(log_in - np.logaddexp(log_in, measurement.log_outlier_density))
    return R / np.maximum(r, 1e-12)


def contact_update_reference(
    anchor: np.ndarray,
    rotation: np.ndarray,
    cov: np.ndarray,
    displacement: np.ndarray,
    model,
    measurement: MeasurementModel,
    passes: int = 3,
    approach: np.ndarray | None = None,
) -> ContactUpdate:
    """Numpy form of :func:`touchreg.core.filter.contact_update` (same arguments, no row indirection)."""
    R_noise = measurement.variance
    log_eps_in = float(np.log1p(-measurement.outlier_prob))
    log_out = measurement.log_outlier_density
    n_rows = len(anchor)
    delta = np.zeros((n_rows, 3))
    R_i = rotation
    d0 = None
    for i in range(max(1, passes)):
        v = np.einsum("nab,nb->na", R_i, displacement)
        m = anchor + v
        q = model.query(m)
        d, normal = q.distance, q.normal
        if d0 is None:
            d0 = d
        H = _cross(v, normal)  # n^T(-[v]x) = (v x n)^T
        PHt = np.einsum("nab,nb->na", cov, H)
        HPHt = np.einsum("na,na->n", H, PHt)
        S = HPHt + R_noise
        y = -d + np.einsum("na,na->n", H, delta)  # IEKF innovation at the current linearization point
        log_in = log_eps_in - 0.5 * (LOG_2PI + np.log(S) + y * y / S)
        log_lik = np.logaddexp(log_in, log_out)
        r = np.exp(log_in - log_lik)
        noise = R_noise / np.maximum(r, 1e-12)
        K = PHt / (HPHt + noise)[:, None]
        delta_new = K * y[:, None]
        if i < passes - 1:
            R_i = exp_so3(delta_new) @ rotation
        delta = delta_new
    # Joseph form keeps Sigma symmetric positive definite.
    A = np.eye(3)[None] - K[:, :, None] * H[:, None, :]
    cov_new = A @ cov @ np.swapaxes(A, 1, 2) + noise[:, None, None] * (K[:, :, None] * K[:, None, :])
    cov_new = 0.5 * (cov_new + np.swapaxes(cov_new, 1, 2))
    rotation_new = exp_so3(delta) @ rotation
    gradient = np.concatenate([normal, H], axis=1)
    offset = np.einsum("na,na->n", normal, m) - d
    if approach is not None:
        a_obj = np.einsum("nab,nb->na", rotation_new, np.broadcast_to(approach, (n_rows, 3)))
        log_lik = log_lik + measurement.log_facing(np.einsum("na,na->n", normal, a_obj))
    return ContactUpdate(rotation_new, cov_new, log_lik, r, d0, gradient, noise, normal, offset, m)



def refine_rotations_reference(
    ps: ParticleSet,
    displacements: np.ndarray,
    prior_info_rotation: np.ndarray,
    prior_info_anchor: np.ndarray,
    measurement: MeasurementModel,
    model,
    iterations: int = 2,
    reassociate: float = np.inf,
    approaches: np.ndarray | None = None,
) -> int:
    """Numpy form of :func:`touchreg.core.filter.refine_rotations` (same arguments and effects)."""
    U = np.asarray(displacements, float)
    requeried = 0
    R_t = np.swapaxes(ps.rotation, 1, 2)
    for _ in range(max(1, iterations)):
        v = U[None] @ R_t  # (J,T,3): R u_t
        x = ps.anchor[:, None, :] + v
        requeried += _reassociate(ps, x, model, reassociate)
        n = ps.plane_n
        r = (n * x).sum(axis=2) - ps.plane_o
        H = _cross(v, n)  # d r / d delta = (R u x n)^T
        W = 1.0 / robust_noise(r, measurement)
        WH_T = np.swapaxes(H * W[:, :, None], 1, 2)
        A = prior_info_rotation[None] + WH_T @ H  # H^T W H as batched matmul
        e = log_so3(ps.rotation @ np.swapaxes(ps.prior_rotation, 1, 2))
        g = e @ prior_info_rotation.T + (WH_T @ r[:, :, None])[:, :, 0]
        delta = -np.linalg.solve(A, g[:, :, None])[:, :, 0]
        ps.rotation = exp_so3(delta) @ ps.rotation
        R_t = np.swapaxes(ps.rotation, 1, 2)
    # Covariance and information from the last linearization (Gauss-Newton); residuals and prior
    # error at the solution predicted linearly from it.
    cov = np.linalg.inv(A)
    ps.cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    ps.noise = 1.0 / W
    Wn_T = np.swapaxes(n * W[:, :, None], 1, 2)
    ps.info[:, :3, :3] = prior_info_anchor[None] + Wn_T @ n
    ps.info[:, :3, 3:] = Wn_T @ H
    ps.info[:, 3:, :3] = np.swapaxes(ps.info[:, :3, 3:], 1, 2)
    ps.info[:, 3:, 3:] = A
    r = r + (H @ delta[:, :, None])[:, :, 0]
    e = e + delta
    var = measurement.variance
    log_in = np.log1p(-measurement.outlier_prob) - 0.5 * (LOG_2PI + np.log(var) + r * r / var)
    log_lik = np.logaddexp(log_in, measurement.log_outlier_density).sum(axis=1)
    if approaches is not None:  # facing term of every contact whose approach direction is known
        a_obj = np.asarray(approaches, float)[None] @ np.swapaxes(ps.rotation, 1, 2)  # (J,T,3)
        log_lik = log_lik + measurement.log_facing((n * a_obj).sum(axis=2)).sum(axis=1)
    _, logdet_A = np.linalg.slogdet(A)
    _, logdet_0 = np.linalg.slogdet(prior_info_rotation)
    ps.log_evidence = (
        log_lik - 0.5 * np.einsum("ja,ab,jb->j", e, prior_info_rotation, e) - 0.5 * (logdet_A - logdet_0)
    )
    return requeried



def _reassociate(ps: ParticleSet, x: np.ndarray, model, tol: float) -> int:
    """Re-query the planes of (particle, contact) pairs whose predicted point ``x`` (J,T,3) moved more
    than ``tol`` from where their plane was taken."""
    if not np.isfinite(tol):
        return 0
    dx = x - ps.lin_point
    moved = (dx * dx).sum(axis=2) > tol * tol
    if not moved.any():
        return 0
    jj, tt = np.nonzero(moved)
    q = model.query(x[jj, tt])
    ps.plane_n[jj, tt] = q.normal
    ps.plane_o[jj, tt] = np.einsum("na,na->n", q.normal, x[jj, tt]) - q.distance
    ps.lin_point[jj, tt] = x[jj, tt]
    return len(jj)


def roughen_reference(particles: ParticleSet, jitter: np.ndarray, h: float, rng: np.random.Generator) -> None:
    """numpy form of :func:`touchreg.core.filter.roughen` (batched LU solves, scipy's Exp)."""
    idx = np.flatnonzero(jitter)
    if len(idx) == 0 or h <= 0:
        return
    L = particles.info[idx]
    L_pp, L_pr, L_rr = L[:, :3, :3], L[:, :3, 3:], L[:, 3:, 3:]
    L_rp = np.swapaxes(L_pr, 1, 2)
    L_rr_inv_L_rp = np.linalg.solve(L_rr, L_rp)
    marg = L_pp - L_pr @ L_rr_inv_L_rp
    marg = 0.5 * (marg + np.swapaxes(marg, 1, 2)) + 1e-9 * np.eye(3)
    chol = np.linalg.cholesky(marg)  # marg = L L^T; N(0, marg^-1) is L^-T z
    z = rng.standard_normal((len(idx), 3))
    dp = np.linalg.solve(np.swapaxes(chol, 1, 2), z[:, :, None])[:, :, 0] * h
    d_delta = -np.einsum("nab,nb->na", L_rr_inv_L_rp, dp)
    particles.anchor[idx] += dp
    particles.rotation[idx] = exp_so3(d_delta) @ particles.rotation[idx]


def move_anchors_reference(ps: ParticleSet, displacements, prior_info_rotation, prior_info_anchor, measurement, model,
                           rng, scale=1.0, iterations=2, reassociate=np.inf, anchor_region=None,
                           approaches=None) -> float:
    """numpy form of :func:`touchreg.core.filter.move_anchors`: roughen a copy, re-solve it over all contacts,
    Metropolis-Hastings on the evidences, merge the accepted rows."""
    prop = ps.take(np.arange(len(ps)))
    roughen_reference(prop, np.ones(len(ps), bool), scale, rng)
    refine_rotations_reference(prop, displacements, prior_info_rotation, prior_info_anchor, measurement, model,
                               iterations, reassociate, approaches)
    accept = np.log(rng.random(len(ps))) < prop.log_evidence - ps.log_evidence
    if anchor_region is not None:
        accept &= anchor_region(prop.anchor)
    for name in ("anchor", "rotation", "plane_n", "plane_o", "lin_point", "cov", "noise", "info", "log_evidence"):
        getattr(ps, name)[accept] = getattr(prop, name)[accept]
    return float(accept.mean())


def outlier_probabilities_reference(filt) -> np.ndarray:
    """``RBPF.outlier_probabilities`` as whole-array numpy (the form before it was compiled): ``1 - sum_j w_j
    r_jt`` with ``r_jt`` the inlier responsibility of contact ``t``'s residual on its stored plane under particle
    ``j``'s leave-one-out predictive (residual ``r N / (N - q)``, variance ``R + q N / (N - q)``)."""
    from touchreg.core.filter import inlier_responsibility

    ps = filt.particles
    R = filt.config.measurement.variance
    v = (ps.rotation.reshape(-1, 3) @ filt.displacements.T).reshape(len(ps), 3, -1)  # (J,3,T) R_bar u_t
    n = ps.plane_n.transpose(0, 2, 1)  # (J,3,T)
    r = np.einsum("jat,jat->jt", n, v + ps.anchor[:, :, None]) - ps.plane_o
    h = np.cross(v, n, axis=1)  # (J,3,T): d r / d delta
    q = np.einsum("jat,jab,jbt->jt", h, ps.cov, h)
    N = ps.noise
    gain = N / np.maximum(N - q, 1e-12 * N)
    r_loo, S = r * gain, R + q * gain
    return 1.0 - ps.weights @ inlier_responsibility(r_loo, filt.config.measurement, S)
