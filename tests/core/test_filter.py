"""The contact update against independent computations: finite differences, Monte-Carlo posteriors,
unbiased resampling."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from touchreg.core.filter import (
    FilterConfig,
    MeasurementModel,
    ParticleSchedule,
    ParticleSet,
    contact_update,
    residual_resample,
    roughen,
    systematic_resample,
)
from touchreg.core.geometry import MeshModel
from touchreg.core.rotations import exp_so3, hat, log_so3, relative_angle


def heightfield_solid(n: int = 6, spacing: float = 10.0, seed: int = 3) -> trimesh.Trimesh:
    """A small object-A-like solid: random heights on an n x n grid, walls, flat base."""
    rng = np.random.default_rng(seed)
    xs = np.arange(n) * spacing
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    Z = rng.uniform(0, 10, X.shape)
    top = np.stack([X.ravel(), Y.ravel(), Z.ravel()], 1)
    bot = top.copy()
    bot[:, 2] = -10.0
    V = np.concatenate([top, bot])
    idx = np.arange(n * n).reshape(n, n)
    faces = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = idx[i, j], idx[i + 1, j], idx[i + 1, j + 1], idx[i, j + 1]
            faces += [[a, b, c], [a, c, d]]
            faces += [[a + n * n, c + n * n, b + n * n], [a + n * n, d + n * n, c + n * n]]
    ring = list(idx[:, 0]) + list(idx[-1, 1:]) + list(idx[::-1, -1][1:]) + list(idx[0, ::-1][1:-1])
    for k in range(len(ring)):
        a, b = ring[k], ring[(k + 1) % len(ring)]
        faces += [[a, a + n * n, b], [b, a + n * n, b + n * n]]
    m = trimesh.Trimesh(V, np.array(faces), process=True)
    trimesh.repair.fix_normals(m)
    return m


@pytest.fixture(scope="module")
def model() -> MeshModel:
    return MeshModel(heightfield_solid())


def test_so3_helpers_roundtrip():
    rng = np.random.default_rng(0)
    d = rng.normal(0, 0.5, (50, 3))
    assert np.allclose(log_so3(exp_so3(d)), d, atol=1e-9)
    v, w = rng.normal(size=(2, 3))
    assert np.allclose(hat(v) @ w, np.cross(v, w))
    assert np.allclose(relative_angle(exp_so3(d), exp_so3(d)), 0, atol=1e-7)


def test_measurement_jacobian_matches_finite_differences(model):
    """gradient = d(distance)/d(p0, delta) at the prior linearization (single pass)."""
    rng = np.random.default_rng(1)
    n = 40
    anchor, _ = model.sample_surface(n, rng)
    anchor = anchor + rng.normal(0, 0.5, (n, 3))
    rotation = exp_so3(rng.normal(0, 0.1, (n, 3)))
    disp = rng.uniform(-15, 15, (n, 3))
    cov = np.broadcast_to(np.eye(3) * 1e-4, (n, 3, 3)).copy()
    up = contact_update(anchor, rotation, cov, disp, model, MeasurementModel(), passes=1)

    def dist(a, R):
        return model.query(a + np.einsum("nab,nb->na", R, disp)).distance

    eps = 1e-6
    fd = np.zeros((n, 6))
    for k in range(3):
        e = np.zeros(3)
        e[k] = eps
        fd[:, k] = (dist(anchor + e, rotation) - dist(anchor - e, rotation)) / (2 * eps)
        Rp = exp_so3(np.broadcast_to(e, (n, 3))) @ rotation
        Rm = exp_so3(np.broadcast_to(-e, (n, 3))) @ rotation
        fd[:, 3 + k] = (dist(anchor, Rp) - dist(anchor, Rm)) / (2 * eps)
    # Points within eps of a medial-axis kink have no derivative; all others must agree tightly.
    err = np.abs(fd - up.gradient).max(axis=1)
    assert np.mean(err < 1e-5 * (1 + np.abs(fd).max(axis=1))) >= 0.95


def _plane_model() -> MeshModel:
    box = trimesh.creation.box(extents=(400, 400, 20))
    box.apply_translation((0, 0, -10))  # top face z = 0, normal +z
    return MeshModel(box)


def _mc_rotation_posterior(anchor, Rbar, Sigma, disps, model, meas, n=400_000, seed=0):
    """Importance sampling from the rotation prior: posterior mean/cov of delta and evidence."""
    rng = np.random.default_rng(seed)
    L = np.linalg.cholesky(Sigma)
    delta = rng.standard_normal((n, 3)) @ L.T
    R = exp_so3(delta) @ Rbar
    logw = np.zeros(n)
    var = meas.variance
    for u in disps:
        d = model.query(anchor + R @ u).distance
        logw += np.logaddexp(np.log1p(-meas.outlier_prob) - 0.5 * (np.log(2 * np.pi * var) + d * d / var),
                             meas.log_outlier_density)
    m = logw.max()
    w = np.exp(logw - m)
    evidence = np.log(w.mean()) + m
    w /= w.sum()
    mean = w @ delta
    cov = (delta - mean).T @ ((delta - mean) * w[:, None])
    return mean, cov, evidence


def test_iekf_rotation_posterior_matches_monte_carlo_on_a_plane():
    """Sequential IEKF updates of one particle vs the exact posterior over the rotation (importance
    sampling), for contacts on a plane with lever arms up to 40 units and 5 deg prior std."""
    model = _plane_model()
    meas = MeasurementModel(sigma_f=0.3, sigma_z=0.1, outlier_prob=1e-6)
    rng = np.random.default_rng(4)
    anchor = np.array([[0.0, 0.0, 0.0]])
    Sigma0 = np.eye(3) * np.radians(5.0) ** 2
    Rtrue = exp_so3(rng.normal(0, np.radians(5), 3))
    disps = []
    for _ in range(4):
        xy = rng.uniform(-40, 40, 2)
        # robot-frame displacement whose true object-frame image lies on the plane (plus noise)
        p_obj = np.array([xy[0], xy[1], rng.normal(0, 0.1)])
        disps.append(Rtrue.T @ p_obj)
    R, S = np.eye(3)[None], Sigma0[None].copy()
    total_ll = 0.0
    for u in disps:
        up = contact_update(anchor, R, S, u[None], model, meas, passes=3)
        R, S = up.rotation, up.cov
        total_ll += up.log_likelihood[0]
    mean, cov, evidence = _mc_rotation_posterior(anchor, np.eye(3), Sigma0, disps, model, meas)
    # Filter mean as a rotation vector relative to the prior mean (identity)
    est = log_so3(R[0])
    sd = np.sqrt(np.diag(cov))
    # Rotation about the plane normal (z) is unobservable from a plane: compare the observable axes.
    assert np.all(np.abs(est[:2] - mean[:2]) < 0.25 * sd[:2] + 1e-5)
    assert np.allclose(np.sqrt(np.diag(S[0]))[:2], sd[:2], rtol=0.15)
    assert abs(np.sqrt(S[0][2, 2]) - sd[2]) < 0.1 * sd[2]
    # The evidence (product of marginal likelihoods) agrees with the Monte-Carlo evidence.
    assert abs(total_ll - evidence) < 0.2


def test_outlier_contact_barely_moves_the_rotation():
    model = _plane_model()
    meas = MeasurementModel()
    anchor = np.zeros((1, 3))
    # 0.5 deg rotation std at 30 units lever arm predicts the contact within ~0.4 units: 5 units off is
    # a 12-sigma outlier (with 2 deg it would be a plausible 4.5-sigma tilt).
    S0 = np.eye(3)[None] * np.radians(0.5) ** 2
    far = np.array([[30.0, 0.0, 5.0]])
    up = contact_update(anchor, np.eye(3)[None], S0, far, model, meas, passes=3)
    assert up.inlier_prob[0] < 1e-6
    assert np.degrees(relative_angle(up.rotation[0], np.eye(3))) < 0.01
    assert np.allclose(up.cov, S0, atol=1e-12)


def test_covariance_stays_symmetric_positive_definite(model):
    rng = np.random.default_rng(7)
    n = 500
    anchor, _ = model.sample_surface(n, rng)
    R = exp_so3(rng.normal(0, 0.3, (n, 3)))
    S = np.broadcast_to(np.eye(3) * np.radians(20) ** 2, (n, 3, 3)).copy()
    for _ in range(6):
        up = contact_update(anchor, R, S, rng.uniform(-30, 30, (n, 3)), model, MeasurementModel())
        R, S = up.rotation, up.cov
        assert np.allclose(S, np.swapaxes(S, 1, 2))
        assert np.all(np.linalg.eigvalsh(S) > 0)


@pytest.mark.parametrize("resample", [systematic_resample, residual_resample])
def test_resampling_is_unbiased(resample):
    """E[count_j] = n w_j: over 4000 draws the mean counts match within 4 standard errors."""
    rng = np.random.default_rng(11)
    w = rng.dirichlet(np.ones(30) * 0.5)
    n = 50
    draws = 4000
    counts = np.zeros((draws, 30))
    for k in range(draws):
        counts[k] = np.bincount(resample(w, n, rng), minlength=30)
    assert np.all(counts.sum(1) == n)
    mean = counts.mean(0)
    se = counts.std(0) / np.sqrt(draws) + 1e-3
    assert np.all(np.abs(mean - n * w) < 4 * se + 1e-9)
    # Low variance: each particle gets at least floor(n w) copies; systematic at most ceil(n w).
    assert np.all(counts >= np.floor(n * w))
    if resample is systematic_resample:
        assert np.all(counts <= np.ceil(n * w))


def test_roughening_kernel_has_the_local_marginal_covariance():
    """Jitter ~ N(0, h^2 (L_pp - L_pr L_rr^-1 L_rp)^-1), rotation mean moved by -L_rr^-1 L_rp dp."""
    rng = np.random.default_rng(5)
    A = rng.normal(size=(6, 6))
    info = A @ A.T + 6 * np.eye(6)
    n = 40000
    eye = np.broadcast_to(np.eye(3), (n, 3, 3))
    ps = ParticleSet(np.zeros((n, 3)), eye.copy(), eye.copy(), np.zeros(n), np.broadcast_to(info, (n, 6, 6)).copy(),
                     eye.copy(), np.zeros((n, 0, 3)), np.zeros((n, 0)), np.zeros((n, 0, 3)), np.zeros((n, 0)),
                     np.zeros(n))
    h = 0.5
    roughen(ps, np.ones(n, bool), h, rng)
    C = np.linalg.inv(info)[:3, :3]  # marginal covariance of p0 from the joint information
    emp = np.cov(ps.anchor.T)
    assert np.allclose(emp, h * h * C, atol=0.05 * np.abs(h * h * C).max())
    # conditional mean of delta given dp: -L_rr^-1 L_rp dp, i.e. the regression of delta on p0
    dlt = log_so3(ps.rotation)
    B = -np.linalg.solve(info[3:, 3:], info[3:, :3])
    assert np.allclose(dlt, ps.anchor @ B.T, atol=1e-6)


def test_particle_schedule():
    s = ParticleSchedule(initial=3200, floor=800, decay=0.5)
    assert [s.count(t) for t in (1, 2, 3, 4, 10)] == [3200, 1600, 800, 800, 800]
    assert FilterConfig().schedule.count(1) == 3200 and FilterConfig().schedule.count(50) == 1000


def test_facing_term_breaks_the_thin_sheet_ambiguity():
    """A ball centre on the top face of a 1.5-thick sheet is also 'on' its bottom face; only the approach
    direction tells them apart: a descending probe cannot touch a face that looks down."""
    sheet = trimesh.creation.box(extents=(100, 100, 1.5))
    model = MeshModel(sheet)
    meas = MeasurementModel()
    anchor = np.array([[0.0, 0.0, 0.75], [0.0, 0.0, -0.75]])  # on the top face / on the bottom face
    R = np.broadcast_to(np.eye(3), (2, 3, 3)).copy()
    S = np.broadcast_to(np.eye(3) * 1e-4, (2, 3, 3)).copy()
    disp = np.array([[10.0, 5.0, 0.0], [10.0, 5.0, 0.0]])
    plain = contact_update(anchor, R, S, disp, model, meas)
    assert abs(plain.log_likelihood[0] - plain.log_likelihood[1]) < 1e-9
    down = contact_update(anchor, R, S, disp, model, meas, approach=np.array([0.0, 0.0, -1.0]))
    gap = down.log_likelihood[0] - down.log_likelihood[1]
    assert gap == pytest.approx(-meas.log_facing(np.array([1.0]))[0] + meas.log_facing(np.array([-1.0]))[0])
    assert gap > 3.5  # about log(1 / facing_floor)
