"""Entropy estimators (paper eq. 2-11) against independent computations, and the findings of Fig. 2.

Tolerances are stated where each test draws samples; fixed seeds make every run identical, the
tolerances were chosen with margin over seeds 0-5.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate, stats
from scipy.special import logsumexp
from touchreg.core.entropy import (
    ESTIMATORS,
    angular_entropy,
    gauss_entropy,
    gaussian_entropy_from_cov,
    kde_entropy,
    kde_log_normalizer,
    rbpf_entropy,
    weight_entropy,
)
from touchreg.core.entropy_testdist import (
    cross_entropy_quadrature,
    fig2_sweep,
    kde_limit_eps,
    method_one_log_area_over_n,
    mixture_density,
    sample_method_one,
    sample_method_two,
    shannon_entropy_quadrature,
)


def random_spd(rng: np.random.Generator, shape: tuple[int, ...], d: int, scale: float = 1.0) -> np.ndarray:
    A = rng.normal(size=shape + (d, d))
    return scale * (A @ np.swapaxes(A, -1, -2) + 0.1 * np.eye(d))


def naive_kde_entropy(s: np.ndarray, w: np.ndarray, n: float, sigma: float) -> float:
    """Eq. 9 by a plain double loop in float64 (log-domain inner sum), constant omitted."""
    w = w / w.sum()
    H = 0.0
    for j in range(len(s)):
        if w[j] == 0:
            continue
        terms = [
            math.log(w[i]) - 0.5 * (np.linalg.norm(s[j] - s[i]) / sigma) ** n
            for i in range(len(s))
            if w[i] > 0
        ]
        H -= w[j] * logsumexp(terms)
    return H


def realistic_batch(rng: np.random.Generator, B: int = 6, K: int = 320) -> tuple[np.ndarray, np.ndarray]:
    """Hypothetical motion-selection sets: a few modes of std 0.5 in object coordinates ~50 units away."""
    modes = rng.uniform(40, 60, size=(B, 3, 3))
    lab = rng.integers(0, 3, size=(B, K))
    s = np.take_along_axis(modes, lab[..., None], axis=1) + rng.normal(0, 0.5, (B, K, 3))
    return s, np.exp(rng.normal(0, 2.0, (B, K)))


# --- eq. 4 and the single-Gaussian estimator (eq. 6) -------------------------------------------------


@pytest.mark.parametrize("d", [1, 2, 3, 5])
def test_eq4_matches_scipy(d):
    rng = np.random.default_rng(d)
    Sigma = random_spd(rng, (4,), d, scale=0.3)
    ref = [stats.multivariate_normal(np.zeros(d), S).entropy() for S in Sigma]
    np.testing.assert_allclose(gaussian_entropy_from_cov(Sigma), ref, rtol=0, atol=1e-12)


def test_gauss_estimator_equals_weighted_cov_of_numpy():
    # eq. 6's 1 - sum w^2 correction is exactly numpy's reliability-weights cov with ddof=1.
    rng = np.random.default_rng(1)
    s = rng.normal(size=(50, 3)) * [1.0, 3.0, 0.2] + 7.0
    w = rng.uniform(0, 1, 50) ** 3
    cov = np.cov(s.T, aweights=w, ddof=1)
    ref = stats.multivariate_normal(np.zeros(3), cov).entropy()
    assert gauss_entropy(s, w) == pytest.approx(ref, abs=1e-9)


def test_gauss_estimator_on_samples_of_a_known_gaussian():
    # Method II (equal weights), N = 20000 draws of a 3D Gaussian: the log-det of the sample covariance
    # has sd ~ sqrt(2 d / N) = 0.017, i.e. 0.009 nats in H; tolerance 0.04 (> 4 sd).
    rng = np.random.default_rng(2)
    cov = random_spd(rng, (), 3)
    s = rng.multivariate_normal([1.0, -2.0, 30.0], cov, size=20000)
    truth = stats.multivariate_normal(np.zeros(3), cov).entropy()
    assert gauss_entropy(s) == pytest.approx(truth, abs=0.04)
    # Method I (uniform positions, weights ∝ density) of a 2D Gaussian, 40000 samples in a +-6 sd box:
    # ESS ~ N / (A * int f^2) ~ 1700; tolerance 0.1.
    s = rng.uniform(-6, 6, size=(40000, 2))
    target = stats.multivariate_normal([0, 0], np.diag([1.0, 0.5]))
    assert gauss_entropy(s, target.pdf(s)) == pytest.approx(target.entropy(), abs=0.1)


def test_gauss_degenerate_sets_are_finite_and_low():
    rng = np.random.default_rng(3)
    flat = np.c_[rng.normal(size=(100, 2)), np.zeros(100)]  # coplanar
    thick = flat + np.c_[np.zeros((100, 2)), 1e-3 * rng.normal(size=100)]
    H_flat, H_thick = gauss_entropy(flat), gauss_entropy(thick)
    assert np.isfinite(H_flat) and H_flat < H_thick - 5.0
    assert np.isfinite(gauss_entropy(np.tile([[1.0, 2.0, 3.0]], (10, 1))))  # all on one point
    one = gauss_entropy(rng.normal(size=(5, 3)), [0, 0, 1.0, 0, 0])  # 1 - sum w^2 = 0
    assert np.isfinite(one)
    # The relative ridge keeps the scaling law H(a s) = H(s) + d log a, even for a degenerate set.
    assert gauss_entropy(10.0 * flat) == pytest.approx(H_flat + 3 * math.log(10.0), abs=1e-9)


# --- eq. 11 -----------------------------------------------------------------------------------------


def test_weight_entropy_uniform_is_log_J_and_zero_weights_are_ignored():
    assert weight_entropy(np.ones(320)) == pytest.approx(math.log(320), abs=1e-12)
    w = np.r_[np.ones(50), np.zeros(30)]
    assert weight_entropy(w) == pytest.approx(math.log(50), abs=1e-12)
    p = np.random.default_rng(4).dirichlet(np.ones(20))
    assert weight_entropy(7.0 * p) == pytest.approx(stats.entropy(p), abs=1e-12)


# --- eq. 9-10 ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("n", [2.0, 0.5, 1.0, 1.3])
def test_kde_compiled_sums_equal_naive_double_loop(n):
    rng = np.random.default_rng(5)
    s = rng.normal(size=(40, 3)) * 0.4 + 1000.0  # far from the origin: the centring must hold
    w = rng.uniform(size=40) ** 4
    w[[3, 17]] = 0.0  # zero weights
    w[5] = 1e-200  # below the weight floor: dropped from the inner sums, its own term still counted
    ref = naive_kde_entropy(s, w, n, 0.25)
    assert kde_entropy(s, w, n=n, sigma=0.25) == pytest.approx(ref, abs=1e-12)
    lz = kde_log_normalizer(3, n, 0.25)
    assert kde_entropy(s, w, n=n, sigma=0.25, include_constant=True) == pytest.approx(ref + lz, abs=1e-12)


@pytest.mark.parametrize("d", [1, 2, 3])
def test_kde_batch_parallel_and_serial_kernels_agree_with_naive(d):
    import numba

    rng = np.random.default_rng(6)
    s, w = rng.normal(size=(5, 60, d)), rng.uniform(size=(5, 60))
    ref = [naive_kde_entropy(s[b], w[b], 2.0, 0.3) for b in range(5)]
    threads = numba.get_num_threads()
    try:
        for t in {1, threads}:  # 1: the serial twin
            numba.set_num_threads(t)
            np.testing.assert_allclose(kde_entropy(s, w, sigma=0.3), ref, atol=1e-12)
    finally:
        numba.set_num_threads(threads)


def test_kde_rejects_non_finite_positions():
    s = np.random.default_rng(0).normal(size=(2, 30, 3))
    s[1, 4, 2] = np.nan
    with pytest.raises(ValueError, match="finite"):
        kde_entropy(s)
    s[1, 4, 2] = np.inf
    with pytest.raises(ValueError, match="finite"):
        kde_entropy(s, n=0.5)


def test_kde_kernel_exp_is_exact_to_round_off_over_its_range():
    from touchreg.core import _entropy_kernels as EK

    e = np.r_[-np.logspace(-12, np.log10(-EK.E_FLOOR), 20001), 0.0, -0.5 * np.log(2.0) * np.arange(40)]
    e = np.maximum(e, EK.E_FLOOR)  # logspace's last point rounds to just below the floor
    out = np.empty_like(e)
    EK.exp_nonpositive(e, out)
    # a few ulps (the polynomial's own rounding; measured 1.7e-14 at |e| ~ 300, 9e-15 below 10)
    assert np.max(np.abs(out / np.exp(e) - 1)) < 5e-14
    assert out[-40] == 1.0  # k(0) exactly 1: the diagonal term
    below = np.array([-301.0, -1e4])
    EK.exp_nonpositive(below, out[:2])
    np.testing.assert_allclose(out[:2], np.exp(EK.E_FLOOR), rtol=5e-14)  # floored, never subnormal


@pytest.mark.parametrize("d", [1, 2, 3])
@pytest.mark.parametrize("n", [0.5, 1.0, 2.0, 3.0])
def test_kernel_normalizer_against_radial_quadrature(d, n):
    sigma = 0.7
    surface = 2 * math.pi ** (d / 2) / math.gamma(d / 2)
    Z, _ = integrate.quad(lambda r: surface * r ** (d - 1) * math.exp(-0.5 * (r / sigma) ** n), 0, np.inf)
    assert kde_log_normalizer(d, n, sigma) == pytest.approx(math.log(Z), abs=1e-8)
    if n == 2.0:
        assert kde_log_normalizer(d, n, sigma) == pytest.approx(0.5 * d * math.log(2 * math.pi * sigma**2))


# --- eq. 3-4 and eq. 2 ------------------------------------------------------------------------------


def test_angular_entropy_against_closed_form():
    rng = np.random.default_rng(8)
    Sigma = random_spd(rng, (30,), 3, scale=(np.pi / 18) ** 2)
    w = rng.uniform(size=30)
    each = np.array([stats.multivariate_normal(np.zeros(3), S).entropy() for S in Sigma])
    ref = float(w @ each / w.sum())
    assert angular_entropy(Sigma, w) == pytest.approx(ref, abs=1e-10)
    # Zero-weight particles are not looked at, a non-PD Sigma with weight is an error.
    bad = Sigma.copy()
    bad[4] = -np.eye(3)
    w0 = w.copy()
    w0[4] = 0.0
    assert np.isfinite(angular_entropy(bad, w0))
    with pytest.raises(ValueError):
        angular_entropy(bad, w)


def test_rbpf_entropy_is_position_plus_angular_term():
    rng = np.random.default_rng(9)
    s, w = realistic_batch(rng, B=2, K=50)
    Sigma = random_spd(rng, (2, 50), 3, scale=1e-3)
    for method in ESTIMATORS:
        got = rbpf_entropy(s, w, Sigma, method)
        np.testing.assert_allclose(got, ESTIMATORS[method](s, w) + angular_entropy(Sigma, w), atol=1e-12)
    np.testing.assert_allclose(rbpf_entropy(s, w, None, "kde", sigma=0.3), kde_entropy(s, w, sigma=0.3))
    np.testing.assert_allclose(ESTIMATORS["kde-heavy"](s, w), kde_entropy(s, w, n=0.5))
    with pytest.raises(ValueError, match="unknown entropy estimator"):
        rbpf_entropy(s, w, Sigma, "random")


# --- properties of every estimator ------------------------------------------------------------------

ALL = [
    ("weight", lambda s, w, S: ESTIMATORS["weight"](s, w)),
    ("gauss", lambda s, w, S: gauss_entropy(s, w)),
    ("kde", lambda s, w, S: kde_entropy(s, w)),
    ("kde-heavy", lambda s, w, S: kde_entropy(s, w, n=0.5)),
    ("kde-proper", lambda s, w, S: kde_entropy(s, w, n=0.8, sigma=0.4, include_constant=True)),
    ("angular", lambda s, w, S: angular_entropy(S, w)),
    ("rbpf", lambda s, w, S: rbpf_entropy(s, w, S, "kde")),
]


@pytest.fixture(scope="module")
def batch():
    rng = np.random.default_rng(10)
    s = rng.normal(size=(2, 3, 60, 3)) * [1.0, 2.0, 0.5]
    w = rng.uniform(size=(2, 3, 60)) ** 2
    w[0, 1, :10] = 0.0
    return s, w, random_spd(rng, (2, 3, 60), 3, scale=1e-3)


@pytest.mark.parametrize("name,f", ALL, ids=[a for a, _ in ALL])
def test_batched_equals_loop(batch, name, f):
    s, w, S = batch
    got = f(s, w, S)
    assert got.shape == (2, 3)
    loop = np.array([[f(s[a, b], w[a, b], S[a, b]) for b in range(3)] for a in range(2)])
    np.testing.assert_allclose(got, loop, rtol=0, atol=1e-6)


@pytest.mark.parametrize("name,f", ALL, ids=[a for a, _ in ALL])
def test_permutation_invariance(batch, name, f):
    s, w, S = (x[0, 0] for x in batch)
    perm = np.random.default_rng(11).permutation(len(w))
    assert f(s[perm], w[perm], S[perm]) == pytest.approx(f(s, w, S), abs=1e-6)


@pytest.mark.parametrize("name,f", ALL, ids=[a for a, _ in ALL])
def test_zero_weight_particles_are_ignored(batch, name, f):
    s, w, S = (x[0, 2] for x in batch)
    rng = np.random.default_rng(12)
    s2 = np.concatenate([s, rng.normal(size=(15, 3)) * 5.0])
    w2 = np.concatenate([w, np.zeros(15)])
    S2 = np.concatenate([S, random_spd(rng, (15,), 3)])
    assert f(s2, w2, S2) == pytest.approx(f(s, w, S), abs=1e-6)


@pytest.mark.parametrize("w", [[1.0, -0.1, 0.5], [0.0, 0.0, 0.0], [1.0, np.nan, 1.0]])
def test_invalid_weights_raise(w):
    with pytest.raises(ValueError):
        kde_entropy(np.zeros((3, 2)), w)


# --- the test distributions and the true entropy by quadrature --------------------------------------


def test_quadrature_converges_and_matches_closed_forms():
    for l, eps in [(10.0, 0.2), (10.0, 2.5), (3.0, 1.0)]:
        fine = shannon_entropy_quadrature(l, eps, h=eps / 16)
        assert shannon_entropy_quadrature(l, eps, h=eps / 3) == pytest.approx(fine, abs=1e-8)
        assert shannon_entropy_quadrature(l, eps) == pytest.approx(fine, abs=1e-12)
    gauss_h = lambda e: math.log(2 * math.pi * math.e * e**2)
    assert shannon_entropy_quadrature(0.0, 0.7) == pytest.approx(gauss_h(0.7), abs=1e-10)  # one Gaussian
    assert shannon_entropy_quadrature(20.0, 1.0) == pytest.approx(math.log(4) + gauss_h(1.0), abs=1e-10)


def test_quadrature_matches_separable_1d_integral():
    # The mixture factorizes, f(x, y) = g(x) g(y) with g a two-component 1D mixture, so H(f) = 2 H(g);
    # H(g) by adaptive 1D quadrature is an independent check of the 2D grid.
    for l, eps in [(2.0, 1.0), (10.0, 2.5)]:

        def minus_g_log_g(x: float, l: float = l, eps: float = eps) -> float:
            g = 0.5 * (stats.norm.pdf(x, -l / 2, eps) + stats.norm.pdf(x, l / 2, eps))
            return -g * math.log(g) if g > 0 else 0.0

        Hg, _ = integrate.quad(minus_g_log_g, -l - 20 * eps, l + 20 * eps, limit=200)
        assert shannon_entropy_quadrature(l, eps) == pytest.approx(2 * Hg, abs=1e-7)
        # and the density integrates to 1
        x = np.linspace(-l - 10 * eps, l + 10 * eps, 801)
        f = mixture_density(np.stack(np.meshgrid(x, x), -1), l, eps)
        assert integrate.trapezoid(integrate.trapezoid(f, x), x) == pytest.approx(1.0, abs=1e-6)


def test_sampling_methods():
    rng = np.random.default_rng(13)
    s, w = sample_method_two(rng, 40000, 10.0, 0.5)
    assert np.allclose(w, 1 / 40000)
    np.testing.assert_allclose(np.sort(np.abs(s.mean(axis=0))), [0, 0], atol=0.1)
    np.testing.assert_allclose(np.cov(s.T), (25 + 0.25) * np.eye(2), atol=0.5)  # var = (l/2)^2 + eps^2
    s, w = sample_method_one(rng, 40000, 10.0, 0.5)
    assert np.all(np.abs(s) <= 15.0)
    np.testing.assert_allclose(s.mean(axis=0), [0, 0], atol=0.15)  # uniform in the box: sd 8.7/200
    f = mixture_density(s, 10.0, 0.5)
    np.testing.assert_allclose(w, f / f.sum(), rtol=1e-9, atol=1e-300)  # weights ∝ density


# --- the findings of Fig. 2 (Sec. III-D) --------------------------------------------------------------

EPS_SWEEP = np.linspace(0.2, 2.5, 8)  # small-scale experiment, l = 10
L_SWEEP = np.linspace(0.0, 20.0, 6)  # large-scale experiment, eps = 1
N_FIG2 = (4000, 2000)  # particles for sampling methods I and II


@pytest.fixture(scope="module")
def sweeps():
    return fig2_sweep(10.0, EPS_SWEEP, 0, N_FIG2), fig2_sweep(L_SWEEP, 1.0, 0, N_FIG2)


def centred(y):
    return y - y.mean()


def test_fig2a_weight_entropy_is_a_shannon_estimate_under_sampling_I():
    # Weight-based estimate, method I, plus the known offset log(A/N). The weight entropy is O(N), so
    # use N = 60000: ESS >= 60000 * 16 pi eps^2 / A = 130 at eps = 0.2. Tolerances: correlation with
    # the truth > 0.98 (measured >= 0.999 over seeds 0-5) and |estimate - truth| < 0.2 (measured <= 0.12).
    n = 60000
    for ls, epss in [(10.0, EPS_SWEEP), (L_SWEEP, 1.0)]:
        ls, epss = np.broadcast_arrays(ls, epss)
        pts = list(zip(ls, epss, strict=True))
        rng = lambda: np.random.default_rng(0)  # the same positions at every point
        est = np.array([weight_entropy(sample_method_one(rng(), n, l, e)[1]) for l, e in pts])
        est += method_one_log_area_over_n(n)
        true = np.array([shannon_entropy_quadrature(l, e) for l, e in pts])
        assert np.corrcoef(est, true)[0, 1] > 0.98
        assert np.max(np.abs(est - true)) < 0.2


def test_fig2a_e_weight_entropy_under_sampling_II_is_constant(sweeps):
    for sw in sweeps:
        const = math.log(N_FIG2[1]) + method_one_log_area_over_n(N_FIG2[0])  # log N_II + the shift of (a)
        np.testing.assert_allclose(sw.est["weight"]["II"], const, atol=1e-10)
        assert np.ptp(sw.true) > 1.0  # while the true entropy does change


def test_fig2c_small_gaussian_kernel_tracks_shannon_under_both_methods(sweeps):
    # Correlation with the truth > 0.98 for both sampling methods and both sweeps (measured >= 0.993), and
    # the shape matches once the constant offset is removed: max deviation < 0.6 nats (measured <= 0.49;
    # the Gaussian kernel's resubstitution estimate is compressed where eps < sigma and is biased low by
    # its self term ~ k(0) / (N f) for sparse samples).
    for sw in sweeps:
        for m in ("I", "II"):
            y = sw.est["kde"][m]
            assert np.corrcoef(y, sw.true)[0, 1] > 0.98
            assert np.max(np.abs(centred(y) - centred(sw.true))) < 0.6


def test_kde_converges_to_its_large_sample_limit():
    # Sampling II at l = 10, eps = 1: the estimate approaches -int f log(f * k) (2D quadrature) like 1/N
    # (self term). Tolerances: error(N=4000) < 0.1 and < 0.5 * error(N=1000).
    limit = cross_entropy_quadrature(10.0, 1.0, kde_limit_eps(1.0, 0.25))
    err = {}
    for n in (1000, 4000):
        s, w = sample_method_two(np.random.default_rng(0), n, 10.0, 1.0)
        err[n] = abs(float(kde_entropy(s, w, sigma=0.25, include_constant=True)) - limit)
    assert err[4000] < 0.1 and err[4000] < 0.5 * err[1000]


def test_fig2b_single_gaussian_ignores_small_scale_and_grows_with_large_scale(sweeps):
    small, large = sweeps
    for m, ratio in (("II", 0.08), ("I", 0.15)):  # measured <= 0.053 (II), <= 0.095 (I) over seeds 0-5
        assert np.ptp(small.est["gauss"][m]) < ratio * np.ptp(large.est["gauss"][m])
    assert np.all(np.diff(large.est["gauss"]["II"]) > 0)
    # It is the entropy of the moment-matched Gaussian, var = (l/2)^2 + eps^2 per axis; tolerance 0.1.
    closed = np.log(2 * math.pi * math.e * ((L_SWEEP / 2) ** 2 + 1.0))
    np.testing.assert_allclose(large.est["gauss"]["II"], closed, atol=0.1)
    # Shannon entropy is the other way round at l = 10: strongly sensitive to eps.
    assert np.ptp(small.true) > np.ptp(large.true)


def test_fig2d_heavy_tailed_kernel_responds_to_both_scales(sweeps):
    small, large = sweeps
    for m in ("I", "II"):
        for sw in (small, large):
            y = sw.est["kde-heavy"][m]
            assert np.ptp(y) > 0.5  # measured >= 0.90
            # monotone increasing; method II by >= 0.02 per step (measured >= 0.054), method I allowed a
            # sampling wiggle of 0.05 (measured min step 0.004)
            assert np.min(np.diff(y)) > (0.02 if m == "II" else -0.05)
    # Where the four Gaussians no longer overlap (l = 12 -> 20) the Shannon entropy is flat but the
    # heavy-tailed estimate still rises; tolerances: truth changes < 1e-3, estimate rises > 0.1.
    far = L_SWEEP >= 12
    assert np.ptp(large.true[far]) < 1e-3
    assert large.est["kde-heavy"]["II"][far][-1] - large.est["kde-heavy"]["II"][far][0] > 0.1
