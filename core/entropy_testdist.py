"""The test distributions and sampling methods of the paper's Fig. 2 (Sec. III-D).

A mixture of four radially symmetric 2D Gaussians, std ``eps`` in each dimension, centred at the
corners ``(+-l/2, +-l/2)`` of a square of side ``l``. Two ways to turn it into a particle set:

- method I: positions uniform in a fixed box, weights proportional to the density there;
- method II: positions drawn from the mixture, equal weights (like a freshly resampled filter).

Shared by the entropy tests and ``touchreg figure fig2``. Pure numpy/scipy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.special import logsumexp
from touchreg.core.entropy import gauss_entropy, kde_entropy, weight_entropy

# Half-width of the method-I box: covers every distribution of both Fig. 2 experiments
# (l = 10, eps <= 2.5: corners at 5, edge 4 eps beyond; l <= 20, eps = 1: edge 5 eps beyond).
# One fixed box keeps the weight estimate's offset log(N / area) the same for every distribution.
BOX_HALF_WIDTH = 15.0

# The two sweeps of Fig. 2.
SMALL_SCALE_L = 10.0  # small-scale experiment: l fixed, eps varies
SMALL_SCALE_EPS = (0.2, 2.5)
LARGE_SCALE_EPS = 1.0  # large-scale experiment: eps fixed, l varies
LARGE_SCALE_L = (0.0, 20.0)


def mixture_centres(l: float) -> np.ndarray:
    """The four component means, (4, 2): corners of the square of side ``l`` centred at 0."""
    h = 0.5 * l
    return np.array([[-h, -h], [h, -h], [-h, h], [h, h]])


def mixture_log_density(x: np.ndarray, l: float, eps: float) -> np.ndarray:
    """``log f(x)`` of the four-Gaussian mixture at points ``x`` (..., 2), computed stably."""
    x = np.asarray(x, dtype=np.float64)
    d2 = np.sum((x[..., None, :] - mixture_centres(l)) ** 2, axis=-1)  # (..., 4)
    log_comp = -0.5 * d2 / eps**2 - math.log(2.0 * math.pi * eps**2)
    return logsumexp(log_comp, axis=-1) - math.log(4.0)


def mixture_density(x: np.ndarray, l: float, eps: float) -> np.ndarray:
    """``f(x)`` of the four-Gaussian mixture."""
    return np.exp(mixture_log_density(x, l, eps))


def sample_method_one(
    rng: np.random.Generator, n: int, l: float, eps: float, half_width: float = BOX_HALF_WIDTH
) -> tuple[np.ndarray, np.ndarray]:
    """Sampling method I: ``n`` positions uniform in ``[-half_width, half_width]^2``, weights ∝ f.

    Returns ``(s, w)`` with ``w`` normalized. With a seeded ``rng`` the positions depend only on the
    seed, not on ``(l, eps)`` (common random numbers across a sweep: smooth curves).
    """
    s = rng.uniform(-half_width, half_width, size=(n, 2))
    log_f = mixture_log_density(s, l, eps)
    w = np.exp(log_f - log_f.max())
    return s, w / w.sum()


def sample_method_two(
    rng: np.random.Generator, n: int, l: float, eps: float
) -> tuple[np.ndarray, np.ndarray]:
    """Sampling method II: ``n`` positions drawn from the mixture, equal weights.

    Component labels and standard-normal offsets come from ``rng`` independently of ``(l, eps)``, so
    a sweep with the same seed moves the same particles (common random numbers).
    """
    label = rng.integers(0, 4, size=n)
    z = rng.standard_normal((n, 2))
    s = mixture_centres(l)[label] + eps * z
    return s, np.full(n, 1.0 / n)


def method_one_log_area_over_n(n: int, half_width: float = BOX_HALF_WIDTH) -> float:
    """``log(A / n)``: added to the method-I weight entropy it becomes a Monte Carlo Shannon estimate.

    With uniform samples in a box of area ``A``, ``sum_j f(s_j) ~ n / A``, so
    ``-sum w log w = -sum w log f(s_j) + log sum f ~ H(f) + log(n / A)``.
    """
    return math.log((2.0 * half_width) ** 2 / n)


def shannon_entropy_quadrature(l: float, eps: float, h: float | None = None) -> float:
    """True Shannon entropy ``-integral f log f`` of the mixture by 2D midpoint quadrature.

    The grid covers ``[-(l/2 + 10 eps), l/2 + 10 eps]^2`` (mass outside < 1e-20) with spacing ``h``
    (default ``eps / 6``); the integrand is smooth and decays like a Gaussian, for which the
    midpoint rule converges spectrally: already at ``h = eps/3`` H is within 1e-8 nats of ``h = eps/16``
    (tested); the default ``eps/6`` is at round-off.
    """
    return cross_entropy_quadrature(l, eps, eps, h)


def cross_entropy_quadrature(l: float, eps: float, eps_model: float, h: float | None = None) -> float:
    """``-integral f_eps log f_eps_model`` (both four-Gaussian mixtures with side ``l``), 2D quadrature.

    With ``eps_model = eps`` this is the Shannon entropy. With ``eps_model = sqrt(eps^2 + sigma^2)``
    it is the large-sample limit of the Gaussian-kernel resubstitution estimate (eq. 9, proper
    constant): that estimate averages ``-log (f * k)`` over samples of ``f``, and ``f * k`` is the
    mixture with component std ``sqrt(eps^2 + sigma^2)``.
    """
    if h is None:
        h = eps / 6.0
    half = 0.5 * l + 10.0 * eps
    m = int(math.ceil(2.0 * half / h))
    g = -half + (np.arange(m) + 0.5) * (2.0 * half / m)
    cell = (2.0 * half / m) ** 2
    H = 0.0
    # Row blocks bound the temporary (rows, m, 4) arrays.
    rows = max(1, (1 << 19) // m)
    for r0 in range(0, m, rows):
        X, Y = np.meshgrid(g, g[r0 : r0 + rows], indexing="xy")
        xy = np.stack([X, Y], axis=-1)
        log_f = mixture_log_density(xy, l, eps)
        log_q = log_f if eps_model == eps else mixture_log_density(xy, l, eps_model)
        H -= float(np.sum(np.exp(log_f) * log_q)) * cell
    return H


def kde_limit_eps(eps: float, sigma: float) -> float:
    """Component std of the mixture convolved with the ``n = 2`` kernel: ``sqrt(eps^2 + sigma^2)``."""
    return math.sqrt(eps**2 + sigma**2)


# Fig. 2 kernels (paper Sec. III-D): Gaussian n = 2 and heavy-tailed n = 0.5, both sigma = 0.25.
FIG2_SIGMA = 0.25
FIG2_N_HEAVY = 0.5


@dataclass
class Fig2Sweep:
    """Every estimate of one Fig. 2 experiment: one value per sweep point, per sampling method."""

    x: np.ndarray  # the varied parameter (eps or l)
    true: np.ndarray  # Shannon entropy by quadrature
    kde_limit: np.ndarray  # large-sample limit of the n = 2 KDE estimate, -int f log(f * k)
    est: dict[str, dict[str, np.ndarray]]  # est[estimator]["I" | "II"]


def fig2_sweep(
    ls: np.ndarray, epss: np.ndarray, seed: int = 0, n_samples: tuple[int, int] = (10000, 4000)
) -> Fig2Sweep:
    """Estimate the entropy of the four-Gaussian mixture at each ``(l, eps)`` with every estimator.

    Method I uses ``n_samples[0]`` uniform particles in the fixed box, method II ``n_samples[1]``
    mixture draws; the same seed at every point (common random numbers) makes the curves smooth.
    KDE values carry the proper kernel constant, so every estimate is in nats like the truth; the
    weight estimate is shifted by ``log(A / N)`` (A = box area), which makes it a Monte Carlo Shannon
    estimate under method I (``method_one_log_area_over_n``).
    """
    ls, epss = np.broadcast_arrays(np.asarray(ls, float), np.asarray(epss, float))
    n1, n2 = n_samples
    est: dict[str, dict[str, list[float]]] = {
        k: {"I": [], "II": []} for k in ("weight", "gauss", "kde", "kde-heavy")
    }
    offset = method_one_log_area_over_n(n1)
    for l, eps in zip(ls, epss, strict=True):
        for method, sampler, n in (("I", sample_method_one, n1), ("II", sample_method_two, n2)):
            s, w = sampler(np.random.default_rng(seed), n, l, eps)
            # Method II uses the same offset as method I: the same estimator, only the sampling changed.
            est["weight"][method].append(float(weight_entropy(w)) + offset)
            est["gauss"][method].append(float(gauss_entropy(s, w)))
            est["kde"][method].append(
                float(kde_entropy(s, w, n=2.0, sigma=FIG2_SIGMA, include_constant=True))
            )
            est["kde-heavy"][method].append(
                float(kde_entropy(s, w, n=FIG2_N_HEAVY, sigma=FIG2_SIGMA, include_constant=True))
            )
    true = np.array([shannon_entropy_quadrature(l, e) for l, e in zip(ls, epss, strict=True)])
    limit = np.array(
        [cross_entropy_quadrature(l, e, kde_limit_eps(e, FIG2_SIGMA)) for l, e in zip(ls, epss, strict=True)]
    )
    x = epss if np.ptp(epss) > 0 else ls
    return Fig2Sweep(x, true, limit, {k: {m: np.array(v) for m, v in d.items()} for k, d in est.items()})
