"""Entropy of a weighted particle set and of the RBPF (paper Sec. III, eq. 2-11).

Every estimator works on a *batch* of particle sets: positions ``s`` of shape ``(..., K, d)`` and
weights ``w`` of shape ``(..., K)``, and returns one entropy (nats) per set, shape ``(...)``.
Motion selection (Algorithm 1) scores ``M*C`` hypothetical sets of ``K`` particles in one call, so
the batched path is the hot one.

Weights are non-negative and need not be normalized (they are normalized here, eq. 6/9/11 all
assume ``sum w = 1``). Zero weights are allowed and a zero-weight particle is exactly ignored.
``w=None`` means equal weights. A set whose weights sum to zero has no distribution: ValueError.

Estimators of the position term (``ESTIMATORS``):

- ``weight``:    ``-sum w log w`` (eq. 11), ignores the positions.
- ``gauss``:     entropy (eq. 4) of the single Gaussian fitted with the ``1 - sum w^2`` corrected
  weighted covariance (eq. 6).
- ``kde``:       resubstitution entropy of a weighted KDE (eq. 9) with the kernel of eq. 10,
  ``n = 2`` (Gaussian kernel, "Kernel Gauss."), ``sigma = 0.25`` by default.
- ``kde-heavy``: the same with the heavy-tailed kernel ``n = 0.5``.

The RBPF entropy (eq. 2) adds the weighted angular entropy (eq. 3-4): ``rbpf_entropy``.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numba
import numpy as np
from scipy.special import entr, gammaln

from . import _entropy_kernels as EK

__all__ = [
    "ESTIMATORS",
    "angular_entropy",
    "gauss_entropy",
    "gaussian_entropy_from_cov",
    "kde_entropy",
    "kde_log_normalizer",
    "normalize_weights",
    "rbpf_entropy",
    "weight_entropy",
]

_LOG_2PIE = math.log(2.0 * math.pi * math.e)

# Relative and absolute ridge added to a fitted covariance (eq. 6) before its log-determinant: keeps a
# degenerate set (all particles on a plane or a line, or on one point) finite instead of -inf. The
# relative part (times mean variance) sits far above float64 round-off of the eigenvalues (~1e-16) and
# far below any real anisotropy (it changes log|Sigma| by < 1e-6 for condition numbers up to 1e6);
# being relative it keeps the scaling law H(a*s) = H(s) + d log a. The absolute part (units^2) only
# matters when every particle sits on the same point.
GAUSS_RIDGE_REL = 1e-12
GAUSS_RIDGE_ABS = 1e-30



def normalize_weights(w: np.ndarray | None, shape: tuple[int, ...]) -> np.ndarray:
    """Weights normalized to sum 1 over the last axis, float64, broadcast to ``shape`` = ``(..., K)``.

    ``None`` gives equal weights. Negative or non-finite weights, or a set with zero total weight,
    raise ValueError (a silent nan would poison an argmin over candidates).
    """
    if w is None:
        return np.full(shape, 1.0 / shape[-1])
    w = np.asarray(w, dtype=np.float64)
    if w.shape[-1] != shape[-1]:
        raise ValueError(f"weights have {w.shape[-1]} particles, positions {shape[-1]}")
    if not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ValueError("weights must be finite and non-negative")
    total = w.sum(axis=-1, keepdims=True)
    if np.any(total <= 0):
        raise ValueError("a particle set has zero total weight")
    return np.broadcast_to(w / total, shape)


def weight_entropy(w: np.ndarray) -> np.ndarray:
    """Discrete entropy of the normalized weights, ``-sum_j w_j log w_j`` (eq. 11); ``0 log 0 = 0``.

    Equals ``log J`` for ``J`` equal weights whatever the positions: useless right after resampling
    (paper Fig. 2e), a Monte Carlo Shannon estimate for uniformly spread particles (Fig. 2a).
    """
    w = np.asarray(w, dtype=np.float64)
    return entr(normalize_weights(w, w.shape)).sum(axis=-1)


def gaussian_entropy_from_cov(Sigma: np.ndarray) -> np.ndarray:
    """Entropy of ``N(mu, Sigma)``, ``1/2 log((2 pi e)^d |Sigma|)`` (eq. 4), for ``Sigma`` (..., d, d).

    Sigma must be positive definite (no ridge here; see ``gauss_entropy`` for fitted covariances).
    """
    Sigma = np.asarray(Sigma, dtype=np.float64)
    d = Sigma.shape[-1]
    return 0.5 * (d * _LOG_2PIE + _logdet_spd(Sigma))


def gauss_entropy(s: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    """Entropy of the single Gaussian fitted to the weighted particles (eq. 6 + eq. 4).

    Mean ``s_bar = sum w s``; covariance ``sum w (s - s_bar)(s - s_bar)^T / (1 - sum w^2)`` (eq. 6;
    with equal weights this is the unbiased ``1/(J-1)`` sample covariance). A set with a single
    non-zero weight has ``1 - sum w^2 = 0`` and a zero numerator: its covariance is taken as 0.
    Degenerate covariances are regularized by a tiny ridge, ``GAUSS_RIDGE_REL * trace/d +
    GAUSS_RIDGE_ABS`` on the diagonal, so coplanar/collinear/identical particles give a finite, very
    low entropy instead of -inf/nan.
    """
    s = np.asarray(s, dtype=np.float64)
    w = normalize_weights(w, s.shape[:-1])
    d = s.shape[-1]
    mean = np.einsum("...k,...kd->...d", w, s)
    c = s - mean[..., None, :]
    scatter = np.swapaxes(c * w[..., None], -1, -2) @ c
    denom = 1.0 - np.sum(w * w, axis=-1)
    denom = np.where(denom > 0, denom, 1.0)[..., None, None]
    cov = scatter / denom
    ridge = GAUSS_RIDGE_REL * np.trace(cov, axis1=-2, axis2=-1) / d + GAUSS_RIDGE_ABS
    eig = np.linalg.eigvalsh(cov)
    logdet = np.sum(np.log(np.maximum(eig, 0.0) + ridge[..., None]), axis=-1)
    return 0.5 * (d * _LOG_2PIE + logdet)


def kde_log_normalizer(d: int, n: float, sigma: float) -> float:
    """``log Z`` with ``Z = integral over R^d of exp(-1/2 ||x||^n / sigma^n) dx`` (the eq. 10 kernel).

    ``Z = (2 pi^(d/2) / Gamma(d/2)) * sigma^d * 2^(d/n) * Gamma(d/n) / n`` (polar coordinates and
    ``t = 1/2 (r/sigma)^n``); for ``n = 2`` this is ``(2 pi sigma^2)^(d/2)``.
    """
    if n <= 0 or sigma <= 0:
        raise ValueError("kernel exponent n and width sigma must be positive")
    return (
        math.log(2.0)
        + 0.5 * d * math.log(math.pi)
        - gammaln(0.5 * d)
        + d * math.log(sigma)
        + (d / n) * math.log(2.0)
        + gammaln(d / n)
        - math.log(n)
    )


def kde_entropy(
    s: np.ndarray,
    w: np.ndarray | None = None,
    n: float = 2.0,
    sigma: float = 0.25,
    include_constant: bool = False,
) -> np.ndarray:
    """Resubstitution entropy of the weighted kernel density estimate (eq. 7, 9, 10).

    ``H = -sum_j w_j log sum_i w_i k(s_j - s_i)`` with ``k(x) = exp(-1/2 ||x||^n / sigma^n)``.

    ``include_constant=False`` (the paper's choice, Sec. III-C) drops the kernel's normalizing
    constant: the value is off by ``+log Z`` (``kde_log_normalizer``), the same for every set scored
    with the same ``n, sigma, d``, so comparisons between candidates are unaffected.
    ``include_constant=True`` uses the proper kernel density, so the value is a differential entropy
    in nats comparable to the true Shannon entropy (and to ``gauss_entropy``).

    As in eq. 9 the inner sum includes ``i = j``: for sparse particles (few neighbours within
    ``sigma``) this self term biases the estimate low, by about ``log(1 + w_j k(0) / f_hat)``; it
    vanishes as the particle density grows (Fig. 2c, sampling I).

    The O(K^2) inner sums are one compiled pass over the pairs of each set
    (:func:`touchreg.core._entropy_kernels.kde_inner`: float64, ~1e-14 relative, no K x K matrix in
    memory, sets shared out over the numba threads). Stability, log-sum-exp style: the inner sum is
    ``w_max * sum_i (w_i / w_max) k_ij`` with the diagonal term ``w_j`` exact, so it never underflows
    for a particle of non-zero weight; relative weights below ``W_FLOOR`` (1e-150) and kernel values
    below ``exp(E_FLOOR)`` (5e-131) are dropped so nothing is subnormal - a change below ``K * 1e-130``
    relative. Only differences of positions enter the kernel, so no centring is needed.
    """
    s = np.asarray(s, dtype=np.float64)
    if s.ndim < 2:
        raise ValueError("positions must have shape (..., K, d)")
    if n <= 0 or sigma <= 0:
        raise ValueError("kernel exponent n and width sigma must be positive")
    if not np.all(np.isfinite(s)):  # the compiled sums assume finite input (fastmath)
        raise ValueError("particle positions must be finite")
    w = normalize_weights(w, s.shape[:-1])
    batch, (K, d) = s.shape[:-2], s.shape[-2:]
    sf = s.reshape(-1, K, d)
    wf = w.reshape(-1, K)
    B = sf.shape[0]

    w_max = wf.max(axis=1, keepdims=True)
    w_rel = wf / w_max  # in [0, 1], max 1
    w_rel = np.where(w_rel < EK.W_FLOOR, 0.0, w_rel)
    inner = np.zeros((B, K))  # sum_i (w_i / w_max) k_ij
    kernel = EK.kde_inner if B > 1 and numba.get_num_threads() > 1 else EK.kde_inner_serial
    kernel(np.ascontiguousarray(sf), w_rel, float(n), -0.5 / float(sigma) ** n, inner)

    inner = np.maximum(inner, w_rel)  # exact lower bound: the i = j term is w_j * 1
    pos = wf > 0
    log_f = np.log(np.where(pos, inner, 1.0)) + np.log(w_max)
    H = -np.sum(np.where(pos, wf * log_f, 0.0), axis=1)
    if include_constant:
        H = H + kde_log_normalizer(d, n, sigma)
    return H.reshape(batch)


def _logdet_spd(Sigma: np.ndarray) -> np.ndarray:
    """``log|Sigma|`` of a stack of symmetric positive-definite matrices; ValueError otherwise.

    Closed-form determinant for d <= 3 (one vectorized expression instead of a LAPACK call per
    matrix: the motion-selection batch holds M*C*K ~ 16 000 of them), ``slogdet`` above.
    """
    d = Sigma.shape[-1]
    if d == 1:
        det = Sigma[..., 0, 0]
    elif d == 2:
        det = Sigma[..., 0, 0] * Sigma[..., 1, 1] - Sigma[..., 0, 1] * Sigma[..., 1, 0]
    elif d == 3:
        a, b, c = Sigma[..., 0, 0], Sigma[..., 0, 1], Sigma[..., 0, 2]
        dd, e, f = Sigma[..., 1, 0], Sigma[..., 1, 1], Sigma[..., 1, 2]
        g, h, i = Sigma[..., 2, 0], Sigma[..., 2, 1], Sigma[..., 2, 2]
        det = a * (e * i - f * h) - b * (dd * i - f * g) + c * (dd * h - e * g)
    else:
        sign, logdet = np.linalg.slogdet(Sigma)
        if np.any(sign <= 0):
            raise ValueError("covariance is not positive definite")
        return logdet
    if np.any(~(det > 0)):
        raise ValueError("covariance is not positive definite")
    return np.log(det)


def angular_entropy(Sigma: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    """Expected entropy of the per-particle angle Gaussians, ``sum_j w_j H(N(mu_j, Sigma_j))`` (eq. 3-4).

    ``Sigma`` (..., J, 3, 3) are the particles' rotation covariances, ``w`` (..., J) their weights.
    Each Sigma_j with non-zero weight must be positive definite (the EKF keeps them so; anything else
    is a filter bug and raises ValueError). Zero-weight particles' Sigma_j are not looked at.
    """
    Sigma = np.asarray(Sigma, dtype=np.float64)
    if Sigma.ndim < 3 or Sigma.shape[-1] != Sigma.shape[-2]:
        raise ValueError("Sigma must have shape (..., J, d, d)")
    w = normalize_weights(w, Sigma.shape[:-2])
    d = Sigma.shape[-1]
    if d == 3:  # compiled: the motion-selection batch holds M*C*K ~ 16 000 of them
        batch, J = w.shape[:-1], w.shape[-1]
        wlogdet = np.empty(int(np.prod(batch, dtype=np.int64)))
        bad = EK.weighted_logdet3(np.ascontiguousarray(Sigma.reshape(-1, J, 3, 3)),
                                  np.ascontiguousarray(w.reshape(-1, J)), wlogdet)
        if bad:
            raise ValueError("covariance is not positive definite")
        return 0.5 * d * _LOG_2PIE + 0.5 * wlogdet.reshape(batch)
    pos = w > 0
    logdet = _logdet_spd(np.where(pos[..., None, None], Sigma, np.eye(d)))
    return 0.5 * d * _LOG_2PIE + 0.5 * np.sum(np.where(pos, w * logdet, 0.0), axis=-1)


def _weight_estimator(s: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    s = np.asarray(s)
    return weight_entropy(normalize_weights(w, s.shape[:-1]))


def _kde_heavy(s: np.ndarray, w: np.ndarray | None = None, **kw) -> np.ndarray:
    kw.setdefault("n", 0.5)
    return kde_entropy(s, w, **kw)


# Position-entropy estimators by name, each ``f(s, w, **kw) -> H``: the first term of eq. 2.
ESTIMATORS: dict[str, Callable[..., np.ndarray]] = {
    "weight": _weight_estimator,
    "gauss": gauss_entropy,
    "kde": kde_entropy,
    "kde-heavy": _kde_heavy,
}


def rbpf_entropy(
    positions: np.ndarray,
    weights: np.ndarray | None,
    Sigma: np.ndarray | None,
    method: str = "kde",
    **kw,
) -> np.ndarray:
    """Entropy of the RBPF posterior (eq. 2): position term by ``method`` + angular term (eq. 3-4).

    ``positions`` (..., J, 3), ``weights`` (..., J), ``Sigma`` (..., J, 3, 3) or None (position
    term only). ``kw`` go to the position estimator (``sigma``, ``n``, ``include_constant`` for the
    kde ones; ``weight`` and ``gauss`` take none and raise TypeError on any).
    """
    try:
        estimator = ESTIMATORS[method]
    except KeyError:
        raise ValueError(f"unknown entropy estimator {method!r}; choose from {sorted(ESTIMATORS)}") from None
    H = estimator(positions, weights, **kw)
    if Sigma is not None:
        H = H + angular_entropy(Sigma, weights)
    return H
