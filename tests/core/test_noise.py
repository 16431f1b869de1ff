"""The learned contact noise (touchreg.core.noise) against independent computations: a brute-force posterior over
the noise scale on a plane, the compiled filter's own Laplace evidence, and the fixed-noise filter it reduces to
with one hypothesis."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from test_filter import heightfield_solid
from touchreg.core.estimate import estimate_pose, true_errors
from touchreg.core.filter import FilterConfig, MeasurementModel, ParticleSchedule, ParticleSet, refine_rotations
from touchreg.core.geometry import MeshModel
from touchreg.core.noise import (
    Hypotheses,
    NoiseGrid,
    history_terms,
    hypotheses,
    noise_posterior,
    pooled_noise,
    pooled_noise_of,
)
from touchreg.core.prior import auto_prior, initialize
from touchreg.core.rotations import exp_so3, log_so3
from touchreg.core.simulation import RandomSelector, Scenario, TrialSettings, draw_world, run_trial


def test_noise_grid_checks_its_scales_and_normalizes_its_prior():
    g = NoiseGrid()
    assert g.scales[g.index_one] == 1.0
    p = np.exp(g.log_prior)
    assert p.sum() == pytest.approx(1.0)
    assert np.argmax(p) == g.index_one
    s = np.asarray(g.scales)
    for i in range(len(s)):  # symmetric in log2 s about 1: p(s) = p(1/s) where both are on the grid
        mirror = np.flatnonzero(np.isclose(s, 1.0 / s[i]))
        if len(mirror):
            assert p[i] == pytest.approx(p[mirror[0]])
    for bad in [(0.5, 2.0), (1.0, 0.5), (-1.0, 1.0), (1.0, float("nan"))]:
        with pytest.raises(ValueError):
            NoiseGrid(scales=bad)


def _plane_problem(sigma_true: float, n_contacts: int, seed: int):
    """One particle with its anchor on the top face (z = 0) of a large box, rotation prior N(0, (3 deg)^2 I), and
    contacts at lever arms up to 40 units whose heights carry N(0, sigma_true^2) noise."""
    box = trimesh.creation.box(extents=(400, 400, 20))
    box.apply_translation((0, 0, -10))
    model = MeshModel(box)
    rng = np.random.default_rng(seed)
    R_true = exp_so3(rng.normal(0, np.radians(3.0), 3))
    U = [np.zeros(3)]
    for _ in range(n_contacts - 1):
        p = np.array([*rng.uniform(-40, 40, 2), sigma_true * rng.standard_normal()])
        U.append(R_true.T @ p)
    U = np.array(U)
    P0 = np.eye(3) / np.radians(3.0) ** 2
    T = len(U)
    ps = ParticleSet(np.zeros((1, 3)), np.eye(3)[None].copy(), np.linalg.inv(P0)[None].copy(), np.zeros(1),
                     np.zeros((1, 6, 6)), np.eye(3)[None].copy(), np.tile([0.0, 0.0, 1.0], (1, T, 1)),
                     np.zeros((1, T)), np.zeros((1, T, 3)), np.ones((1, T)), np.zeros(1))
    return model, ps, U, P0


def _brute_force_log_evidence(U, P0, variance, meas, n_grid=41):
    """log of the integral over delta of N(delta; 0, P0^-1) prod_t L(z | p0, delta) on a grid (a plane's distance
    is exact: d = z of p0 + Exp(delta) u), spanning +-7 posterior sd about the mode."""
    A = P0.copy()
    for u in U:
        H = np.cross(u, [0.0, 0.0, 1.0])
        A += np.outer(H, H) / variance
    sd = np.sqrt(np.diag(np.linalg.inv(A)))
    # mode by a few Gauss-Newton steps on the exact model
    d_hat = np.zeros(3)
    for _ in range(8):
        R = exp_so3(d_hat)
        v = U @ R.T
        r = v[:, 2]
        H = np.cross(v, [0.0, 0.0, 1.0])
        g = P0 @ d_hat + H.T @ r / variance
        A = P0 + H.T @ H / variance
        d_hat = d_hat - np.linalg.solve(A, g)
    axes = [np.linspace(-7 * s, 7 * s, n_grid) + m for s, m in zip(sd, d_hat, strict=True)]
    D = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    R = exp_so3(D)
    z = np.einsum("nab,tb->nta", R, U)[..., 2]  # (N,T) distances to the plane
    log_in = np.log1p(-meas.outlier_prob) - 0.5 * (np.log(2 * np.pi * variance) + z * z / variance)
    log_f = np.logaddexp(log_in, meas.log_outlier_density).sum(1)
    log_f += -0.5 * np.einsum("na,ab,nb->n", D, P0, D) - 0.5 * (3 * np.log(2 * np.pi) - np.linalg.slogdet(P0)[1])
    cell = np.prod([a[1] - a[0] for a in axes])
    m = log_f.max()
    return float(np.log(np.exp(log_f - m).sum() * cell) + m)


@pytest.mark.parametrize("sigma_true", [0.05, 0.3, 0.8])
def test_noise_posterior_matches_a_brute_force_posterior_on_a_plane(sigma_true):
    """p(k | z) from one particle's Laplace evidences against numerical integration over the rotation, for
    every hypothesis of the grid: the posterior over the noise scale agrees to 0.02 in every entry."""
    meas = MeasurementModel()
    grid = NoiseGrid()
    V = np.asarray(grid.scales) ** 2 * meas.prior_variance
    model, ps, U, P0 = _plane_problem(sigma_true, 7, seed=int(100 * sigma_true))
    refine_rotations(ps, U, P0, np.zeros((3, 3)), meas, model, iterations=4)
    terms = history_terms(ps.anchor, ps.rotation, ps.prior_rotation, ps.plane_n, ps.plane_o, U)
    hyp = hypotheses(terms, P0, V, meas.outlier_prob, meas.log_outlier_density)
    post = noise_posterior(np.ones(1), hyp.log_evidence, grid.log_prior, grid.index_one, ps.cov, hyp,
                           np.sqrt(V))
    brute = np.array([_brute_force_log_evidence(U, P0, v, meas) for v in V]) + grid.log_prior
    brute = np.exp(brute - brute.max())
    brute /= brute.sum()
    assert np.abs(post.prob - brute).max() < 0.02, (post.prob.round(3), brute.round(3))
    # and the evidence differences themselves where the posterior has mass (relative to its mode: far from the
    # truth the robust likelihood's Laplace approximation is poor, and those hypotheses carry no weight)
    mode = int(np.argmax(brute))
    ell = hyp.log_evidence[0] - hyp.log_evidence[0, mode]
    ref = np.log(brute) - grid.log_prior
    ref -= ref[mode]
    heavy = brute > 0.01
    assert np.abs(ell[heavy] - ref[heavy]).max() < 0.2


def test_working_hypothesis_evidence_is_the_compiled_filters_laplace_evidence():
    """At the working variance l_jk* is the batch re-linearization's Laplace evidence (no facing term: no approach),
    computed independently in numpy from the stored planes, and its Gaussian is the particle's."""
    model = MeshModel(heightfield_solid())
    rng = np.random.default_rng(2)
    n, T = 60, 6
    # contacts on the surface near the first one (object frame = robot frame), 0.1 noise along the normal;
    # particles about that anchor with rotations off by ~3 deg
    surf, faces = model.sample_surface(400, rng)
    c0 = surf[0]
    near = surf[np.argsort(np.linalg.norm(surf - c0, axis=1))[1:T]]
    U = np.concatenate([np.zeros((1, 3)), near - c0 + 0.1 * rng.standard_normal((T - 1, 1))
                        * model.face_normals[faces[np.argsort(np.linalg.norm(surf - c0, axis=1))[1:T]]]])
    anchor = c0 + 0.2 * rng.standard_normal((n, 3))
    meas = MeasurementModel()
    P0 = np.eye(3) / np.radians(5.0) ** 2
    rot = exp_so3(rng.normal(0, np.radians(3.0), (n, 3)))
    q = [model.query(anchor + rot @ u) for u in U]
    pts = np.stack([anchor + rot @ u for u in U], 1)
    plane_n = np.stack([x.normal for x in q], 1)
    plane_o = np.einsum("jta,jta->jt", plane_n, pts) - np.stack([x.distance for x in q], 1)
    ps = ParticleSet(anchor, rot.copy(), np.zeros((n, 3, 3)), np.zeros(n), np.zeros((n, 6, 6)), rot.copy(),
                     plane_n, plane_o, pts, np.ones((n, T)), np.zeros(n))
    refine_rotations(ps, U, P0, np.zeros((3, 3)), meas, model, iterations=12)
    terms = history_terms(ps.anchor, ps.rotation, ps.prior_rotation, ps.plane_n, ps.plane_o, U)
    hyp = hypotheses(terms, P0, np.array([meas.variance]), meas.outlier_prob, meas.log_outlier_density)
    ok = np.abs(log_so3(ps.rotation) - log_so3(rot)).max(axis=1) < 0.2  # converged (not re-associated far away)
    assert ok.mean() > 0.8
    assert np.ptp(ps.log_evidence[ok]) > 1.0  # the particles differ: the comparison is not of one number
    np.testing.assert_allclose(hyp.log_evidence[ok, 0], ps.log_evidence[ok], atol=1e-3)
    np.testing.assert_allclose(hyp.cov[ok, 0], ps.cov[ok], rtol=1e-3, atol=1e-12)
    assert np.abs(hyp.delta[ok, 0]).max() < 1e-4


def test_pair_weights_are_prior_times_weight_times_evidence_ratio():
    """P_jk = p(k|z) w_j e^(l_jk - l_jk*) / c_k is, after normalization, pi_k w_j e^(l_jk - l_jk*)."""
    rng = np.random.default_rng(0)
    J, K = 50, 5
    w = rng.dirichlet(np.ones(J))
    ell = rng.normal(0, 2, (J, K))
    lp = np.log(rng.dirichlet(np.ones(K)))
    cov = np.broadcast_to(np.eye(3), (J, 3, 3))
    hyp = Hypotheses(ell, rng.normal(size=(J, K, 3)), np.broadcast_to(np.eye(3), (J, K, 3, 3)).copy())
    post = noise_posterior(w, ell, lp, 2, cov, hyp, np.arange(1, K + 1, dtype=float))
    ref = np.exp(lp)[None] * w[:, None] * np.exp(ell - ell[:, [2]])
    np.testing.assert_allclose(post.pair_weight, ref / ref.sum(), rtol=1e-12)
    np.testing.assert_allclose(post.prob, ref.sum(0) / ref.sum(), rtol=1e-12)
    assert np.all(post.delta[:, 2] == 0) and np.all(post.delta[:, 0] == hyp.delta[:, 0])


@pytest.fixture(scope="module")
def small():
    model = MeshModel(heightfield_solid(11, 10.0, seed=1))
    return model, Scenario.for_model(model, "human")


def _settings(noise, **kw):
    return TrialSettings(max_contacts=7, stop="cap",
                         config=FilterConfig(schedule=ParticleSchedule(initial=300, floor=300), noise=noise), **kw)


def test_one_hypothesis_is_exactly_the_fixed_noise_filter(small):
    """NoiseGrid(scales=(1,)) runs the whole learned-noise path (hypotheses, pair weights, mixture sampling) and
    must give the fixed filter's trial bit for bit."""
    model, scen = small
    fixed = run_trial(model, scen, RandomSelector(), _settings(None), seed=5)
    one = run_trial(model, scen, RandomSelector(), _settings(NoiseGrid(scales=(1.0,))), seed=5)
    for key in ("errors_translation", "errors_rotation_deg", "p_within", "n_particles", "measurements_to_truth"):
        assert fixed[key] == one[key], key
    assert one["noise_sigma_mean"] == pytest.approx(np.sqrt(MeasurementModel().variance))


@pytest.mark.parametrize("sigma_true", [0.05, 0.6])
def test_learned_noise_finds_the_contact_noise(small, sigma_true):
    """Contacts with 0.05 or 0.6 noise against the default model's 0.32: after 20 contacts the posterior mean of
    sigma is within a factor 1.6 of the truth and the filter runs with the hypothesis nearest it. (A narrow
    rotation prior, so that 400 particles find the pose: the test is of the noise, not of the global search.)"""
    model, scen = small
    scen = Scenario.for_model(model, "human", noise=sigma_true, human_angle_deg=(5.0, 5.0, 5.0))
    rng = np.random.default_rng(3)
    world, prior, c0 = draw_world(model, scen, rng)
    config = FilterConfig(schedule=ParticleSchedule(initial=400, floor=400), noise=NoiseGrid())
    filt = initialize(model, prior, c0, config, rng, first_approach=world.first_approach)
    sel = RandomSelector()
    while filt.n_contacts < 20:
        t = sel.select(filt, scen, rng)
        filt.update(world.touch(t), world.approach(t))
    post = filt.noise_posterior()
    assert true_errors(estimate_pose(filt), world.truth.R, world.truth.b, model.reference_point)[0] < 3.0
    assert sigma_true / 1.6 < post.sigma_mean < sigma_true * 1.6, post.to_dict()
    assert filt.config.measurement.noise_scale == NoiseGrid().scales[filt.noise_index]
    assert abs(np.log(post.sigma[filt.noise_index] / post.sigma_mean)) < np.log(2.0)
    assert post.pair_weight.sum() == pytest.approx(1.0)


def _exact_noise_posterior_on_a_plane(U_object: np.ndarray, variances: np.ndarray, log_prior: np.ndarray,
                                      std_rad: float, n_grid: int = 61) -> np.ndarray:
    """p(k | z) for contacts on the plane z = 0 whose object-frame displacements from the first contact are
    ``U_object`` (T,3), with the pose unknown: the anchor's height (flat prior) integrated in closed form, the tilt
    (dx, dy ~ N(0, std^2)) on a grid with the exact rotation (the yaw about the normal does not move a height)."""
    ax = np.linspace(-4 * std_rad, 4 * std_rad, n_grid)
    DX, DY = np.meshgrid(ax, ax, indexing="ij")
    D = np.stack([DX.ravel(), DY.ravel(), np.zeros(DX.size)], 1)
    a = -np.einsum("nab,tb->nta", exp_so3(D), U_object)[..., 2]  # heights the anchor must explain, per tilt
    rss = ((a - a.mean(1, keepdims=True)) ** 2).sum(1)  # after the anchor height is integrated out
    log_tilt = -0.5 * (DX.ravel() ** 2 + DY.ravel() ** 2) / std_rad**2
    T = len(U_object)
    le = np.array([np.logaddexp.reduce(-0.5 * (T - 1) * np.log(2 * np.pi * v) - 0.5 * rss / v + log_tilt)
                   for v in variances]) + log_prior
    p = np.exp(le - le.max())
    return p / p.sum()


@pytest.mark.parametrize("sigma_true,seed", [(0.3, 0), (0.3, 1), (0.6, 0), (0.6, 1)])
def test_filters_noise_posterior_matches_the_exact_one_with_the_pose_unknown(sigma_true, seed):
    """The whole filter (3200 particles, 12 contacts, the working hypothesis moving as it does in a registration)
    against the exact p(k | z) of a plane where the pose is unknown too: the anchor's height and the tilt
    integrated out. Total variation < 0.1 and the posterior mean of sigma within 10% (measured: TV 0.004-0.07
    over 8 seeds at 0.3 and 0.6). At 0.1 against the model's 0.32 the filter's posterior is further off (TV
    0.06-0.34: few of the particles, spread along the normal by the working noise, lie in the narrow posterior)."""
    box = trimesh.creation.box(extents=(400, 400, 20))
    box.apply_translation((0, 0, -10))
    model = MeshModel(box)
    grid = NoiseGrid()
    meas = MeasurementModel()
    V = np.asarray(grid.scales) ** 2 * meas.prior_variance
    std_deg, T = 3.0, 12
    rng = np.random.default_rng(seed)
    R = exp_so3(rng.normal(0, np.radians(std_deg), 3) * np.array([1.0, 1.0, 0.0]))
    x_obj = np.concatenate([rng.uniform(-40, 40, (T, 2)), sigma_true * rng.standard_normal((T, 1))], 1)
    x_obj[0, :2] = 0.0
    b = np.array([5.0, -3.0, 2.0])
    contacts = (x_obj - b) @ R  # robot frame, R^T (x_O - b)
    down = R.T @ np.array([0.0, 0.0, -1.0])
    config = FilterConfig(noise=grid, schedule=ParticleSchedule(initial=3200, floor=3200))
    filt = initialize(model, auto_prior((0.0, 0.0), 15.0, std_deg), contacts[0], config,
                      np.random.default_rng(seed + 1), first_approach=down)
    for c in contacts[1:]:
        filt.update(c, down)
    post = filt.noise_posterior()
    exact = _exact_noise_posterior_on_a_plane((contacts - contacts[0]) @ R.T, V, grid.log_prior,
                                              np.radians(std_deg))
    tv = 0.5 * np.abs(post.prob - exact).sum()
    sigma = np.sqrt(V)
    assert tv < 0.1, (post.prob.round(3), exact.round(3))
    assert abs(post.sigma_mean - exact @ sigma) < 0.1 * (exact @ sigma)


def test_pooled_noise_is_unbiased_and_its_bounds_cover_on_linear_least_squares():
    """The closed form behind the cell's noise (PooledNoise): residuals of a 6-parameter least-squares fit with iid
    N(0, sigma^2) errors, 5 "registrations" of 8-15 contacts pooled. Over 4000 replications the mean of
    sigma_hat^2 / sigma^2 is 1 within 0.03 (its standard error is ~0.005) and each one-sided 95% bound holds in
    95% +- 1.5% of them (s.e. 0.34%)."""
    rng = np.random.default_rng(5)
    sigma, reps = 0.5, 4000
    ratio, upper_ok, lower_ok = [], 0, 0
    for _ in range(reps):
        ss, ns = [], []
        for n in rng.integers(8, 16, size=5):
            X = rng.standard_normal((n, 6))
            y = X @ rng.standard_normal(6) + sigma * rng.standard_normal(n)
            beta, *_ = np.linalg.lstsq(X, y, rcond=None)
            ss.append(float(np.sum((y - X @ beta) ** 2)))
            ns.append(int(n))
        est = pooled_noise(ss, ns)
        ratio.append(est.sigma**2 / sigma**2)
        upper_ok += est.upper >= sigma
        lower_ok += est.lower <= sigma
    assert abs(np.mean(ratio) - 1.0) < 0.03
    assert abs(upper_ok / reps - 0.95) < 0.015 and abs(lower_ok / reps - 0.95) < 0.015


def test_pooled_noise_refuses_what_says_nothing_about_the_noise():
    with pytest.raises(ValueError, match="no registration has more than 6"):
        pooled_noise([0.3, 0.1], [6, 4])
    with pytest.raises(ValueError, match="one residual count per"):
        pooled_noise([0.3, 0.1], [8])
    with pytest.raises(ValueError, match="finite and non-negative"):
        pooled_noise([np.nan], [8])
    est = pooled_noise([2.0, 5.0], [4, 11])  # the first fits its contacts exactly: skipped
    assert (est.dof, est.n_registrations, est.n_contacts) == (5, 1, 11)
    assert est.sigma == pytest.approx(1.0) and est.lower < 1.0 < est.upper
    assert est.feature_sigma(0.1) == pytest.approx(np.sqrt(est.upper**2 - 0.01))
    assert est.feature_sigma(10.0) == 0.0


def test_pooled_noise_of_residuals_leaves_out_touches_off_the_part():
    """Two far-off contacts (a fixture) among Gaussian residuals: cut at 4 sigma_hat they do not count, and the
    estimate is the one of the Gaussian residuals alone; without them nothing is cut."""
    rng = np.random.default_rng(2)
    rs = [0.5 * rng.standard_normal(n) for n in (9, 12, 11, 10)]
    clean = pooled_noise_of(rs)
    assert clean == pooled_noise([np.sum(r**2) for r in rs], [len(r) for r in rs])
    rs[1] = np.append(rs[1], 6.0)
    rs[3] = np.append(rs[3], -9.0)
    cut = pooled_noise_of(rs)
    assert (cut.dof, cut.n_contacts) == (clean.dof, clean.n_contacts)
    assert (cut.sigma, cut.upper, cut.lower) == pytest.approx((clean.sigma, clean.upper, clean.lower), rel=1e-12)
    with pytest.raises(ValueError, match="finite"):
        pooled_noise_of([np.array([0.1, np.inf])])
