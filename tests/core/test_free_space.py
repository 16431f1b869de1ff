"""Free-space evidence (docs/design.md, Estimator: free space): the kernel against a brute-force trimesh
computation, the posterior on a case the contacts alone cannot resolve, and RBPF.miss."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.stats import norm
from touchreg.core.filter import FilterConfig, MeasurementModel, ParticleSchedule
from touchreg.core.free_space import free_space_log_likelihood, path_rays, penetration
from touchreg.core.geometry import MeshModel
from touchreg.core.prior import auto_prior, initialize
from touchreg.core.rotations import euler_zyx_matrix

R_PROBE = 0.5
UP = np.array([0.0, 0.0, 1.0])


def shelf() -> trimesh.Trimesh:
    """Two 30 x 30 plates, z in [0, 2] and [10, 12], with a gap between: a descent onto the upper plate's top and
    one onto the lower plate's top (under the upper) give the same contacts up to a shift of 10 in z."""
    lower = trimesh.creation.box(extents=(30.0, 30.0, 2.0), transform=trimesh.transformations.translation_matrix(
        (0.0, 0.0, 1.0)))
    upper = trimesh.creation.box(extents=(30.0, 30.0, 2.0), transform=trimesh.transformations.translation_matrix(
        (0.0, 0.0, 11.0)))
    return trimesh.util.concatenate([lower, upper])


@pytest.fixture(scope="module")
def mesh() -> trimesh.Trimesh:
    return shelf()


@pytest.fixture(scope="module")
def model(mesh) -> MeshModel:
    return MeshModel(mesh, probe_radius=R_PROBE)


def brute_force(mesh: trimesh.Trimesh, origin: np.ndarray, u: np.ndarray, L: np.ndarray, samples: int = 2001):
    """First touch and depth of rays (N,3) along unit u (N,3) within L (N,), by trimesh alone: the segment sampled
    densely, the ball touching where the centre's clearance (minus trimesh's signed distance, positive outside) is
    at most the probe radius, the first such sample refined by bisection; the normal at the touch from trimesh's
    closest point. Returns (tau (inf: none), eta (inf: the ball overlaps the part at the start), min clearance - r)."""
    n = len(origin)
    s = np.linspace(0.0, 1.0, samples)
    pts = origin[:, None, :] + (s[None, :, None] * L[:, None, None]) * u[:, None, :]
    clear = -trimesh.proximity.signed_distance(mesh, pts.reshape(-1, 3)).reshape(n, samples) - R_PROBE
    touching = clear <= 0.0
    hit = touching.any(axis=1)
    first = np.argmax(touching, axis=1)
    tau = np.full(n, np.inf)
    eta = np.zeros(n)
    i = np.flatnonzero(hit & (first > 0))
    lo, hi = (first[i] - 1) / (samples - 1) * L[i], first[i] / (samples - 1) * L[i]
    for _ in range(50):  # bisection on the clearance: lo free, hi touching
        mid = 0.5 * (lo + hi)
        c = -trimesh.proximity.signed_distance(mesh, origin[i] + mid[:, None] * u[i]) - R_PROBE
        lo, hi = np.where(c > 0.0, mid, lo), np.where(c > 0.0, hi, mid)
    tau[i] = hi
    x = origin[i] + hi[:, None] * u[i]
    closest, _, _ = trimesh.proximity.closest_point(mesh, x)
    normal = (x - closest) / np.linalg.norm(x - closest, axis=1, keepdims=True)
    eta[i] = (L[i] - hi) * np.maximum(-np.einsum("ia,ia->i", normal, u[i]), 0.0)
    start = np.flatnonzero(hit & (first == 0))  # touching at the start: inside the part, or overlapping it
    tau[start] = 0.0
    eta[start] = np.inf
    return tau, eta, clear.min(axis=1)


def test_kernel_matches_brute_force(mesh, model):
    """tau, eta and the summed log-likelihood of 40 particles x 5 paths against the trimesh brute force."""
    rng = np.random.default_rng(3)
    J = 40
    c0 = np.array([1.0, -2.0, 20.0])
    anchor = np.column_stack([rng.uniform(-12, 12, J), rng.uniform(-12, 12, J),
                              rng.choice([2.0, 12.0], J) + R_PROBE + rng.normal(0, 0.3, J)])
    rotation = euler_zyx_matrix(rng.uniform(-1, 1, (J, 3)) * np.radians([25.0, 25.0, 180.0]))
    # robot frame: two descents from above, a slanted approach, one that starts inside the plate under the first
    # contact (under most particles), and a horizontal pass
    start = c0 + np.array([[3.0, 2.0, 15.0], [-8.0, 5.0, 25.0], [20.0, 0.0, 5.0], [0.0, 0.0, -1.5],
                           [-25.0, 3.0, -13.5]])
    direction = np.array([[0.0, 0.0, -1.0], [0.1, 0.0, -1.0], [-1.0, 0.2, -0.4], [0.3, -0.2, -1.0],
                          [1.0, 0.0, 0.0]])
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    length = np.array([14.0, 40.0, 30.0, 12.0, 50.0])
    tau, eta = penetration(model, anchor, rotation, c0, start, direction, length)
    origin, u = path_rays(anchor, rotation, c0, start, direction)
    L = np.broadcast_to(length, (J, 5)).ravel()
    tau_bf, eta_bf, clearance = brute_force(mesh, origin.reshape(-1, 3), u.reshape(-1, 3), L)
    tau, eta = tau.ravel(), eta.ravel()
    # a graze shorter than the sampling step is missed by the brute force: only there may they disagree
    step = L / 2000
    clear_cut = np.abs(clearance) > 2.0 * step
    assert clear_cut.mean() > 0.9
    assert np.array_equal(np.isfinite(tau)[clear_cut], np.isfinite(tau_bf)[clear_cut])
    inside = np.isinf(eta_bf)  # the ball overlaps the part at the start: its first touch (the raycast's from
    assert inside.sum() > 3 and np.array_equal(np.isinf(eta), inside)  # inside, the brute force's 0) is moot
    both = np.isfinite(tau) & np.isfinite(tau_bf) & ~inside
    assert both.sum() > 40 and (~np.isfinite(tau)).sum() > 40  # hits and free paths both exercised
    np.testing.assert_allclose(tau[both], tau_bf[both], atol=1e-6 * model.scale)
    ok = both
    np.testing.assert_allclose(eta[ok], eta_bf[ok], atol=1e-5 * model.scale)
    # the log-likelihood of each path, rho + (1 - rho) Q((eta - g) / w), and their sum per particle
    m = MeasurementModel()
    sigma = np.sqrt(m.variance)
    g, w, rho = m.free_space_guard * sigma, m.free_space_width * sigma, m.free_space_floor
    expected = np.log(rho + (1.0 - rho) * norm.sf((eta_bf - g) / w)).reshape(J, 5)
    per_path = np.column_stack([free_space_log_likelihood(model, anchor, rotation, c0, start[k:k + 1],
                                                          direction[k:k + 1], length[k:k + 1], m) for k in range(5)])
    cut = clear_cut.reshape(J, 5)
    np.testing.assert_allclose(per_path[cut], expected[cut], atol=1e-6)
    total = free_space_log_likelihood(model, anchor, rotation, c0, start, direction, length, m)
    np.testing.assert_allclose(total, per_path.sum(axis=1), rtol=1e-12, atol=1e-12)
    forbidden = (eta_bf.reshape(J, 5) > g + 4.0 * w) & cut
    free = (eta_bf.reshape(J, 5) < g - 4.0 * w) & cut
    assert forbidden.sum() > 20 and free.sum() > 20
    np.testing.assert_allclose(per_path[forbidden], np.log(rho), atol=1e-3)
    np.testing.assert_allclose(per_path[free], 0.0, atol=1e-3)


def shelf_filter(model, seed: int, free_space: bool, n: int = 600):
    """A filter on the shelf whose prior puts the first contact on either plate's top (equal areas): the truth
    is on the upper plate at the object's origin-centred frame, the robot frame shifted by (5, -3, 40)."""
    top = model.face_normals[:, 2] > 0.9
    prior = auto_prior((0.0, 0.0), halfwidth=8.0, std_deg=2.0, face_mask=top)
    config = FilterConfig(schedule=ParticleSchedule(initial=n, floor=n), free_space=free_space)
    rng = np.random.default_rng(seed)
    shift = np.array([5.0, -3.0, 40.0])  # robot = object + shift (identity rotation)
    c0_obj = np.array([rng.uniform(-6, 6), rng.uniform(-6, 6), 12.0 + R_PROBE])
    noisy = rng.normal(0.0, 0.1, 3)
    c0 = c0_obj + shift + noisy
    descent = 30.0
    filt = initialize(model, prior, c0, config, rng, first_approach=-UP, first_start=c0_obj + shift + descent * UP)
    for _ in range(4):
        xy = c0_obj[:2] + rng.uniform(-6, 6, 2)
        contact = np.array([xy[0], xy[1], 12.0 + R_PROBE]) + shift
        start = contact + descent * UP
        filt.update(contact + rng.normal(0.0, 0.1, 3), -UP, start)
    return filt


def upper_share(filt) -> float:
    """Posterior weight of the particles that put the first contact on the upper plate."""
    return float(filt.posterior_weights() @ (filt.particles.anchor[:, 2] > 7.0))


@pytest.mark.parametrize("seed", range(4))
def test_free_space_resolves_the_hidden_plate(model, seed):
    """Contacts on the upper plate's top fit the lower plate's top shifted by 10 as well: without free space the
    weight splits (20-80% on the upper plate in every seed); the descents' paths cross the upper plate under the
    lower-plate particles, so with it at least 99% is on the upper plate."""
    without = upper_share(shelf_filter(model, seed, free_space=False))
    assert 0.2 < without < 0.8
    with_fs = shelf_filter(model, seed, free_space=True)
    assert upper_share(with_fs) >= 0.99
    # and the resample-moves kept the set out of the forbidden poses (their target includes the paths)
    assert np.mean(with_fs.particles.anchor[:, 2] > 7.0) >= 0.99


@pytest.fixture(scope="module")
def block() -> trimesh.Trimesh:
    """A 30 x 30 x 10 block, top at z = 10."""
    return trimesh.creation.box(extents=(30.0, 30.0, 10.0),
                                transform=trimesh.transformations.translation_matrix((0.0, 0.0, 5.0)))


@pytest.fixture(scope="module")
def block_model(block) -> MeshModel:
    return MeshModel(block, probe_radius=R_PROBE)


def box_filter(model, free_space: bool, ess_threshold: float, seed: int = 0):
    """The first contact on the block's top at the robot origin (identity pose), anchors anywhere within 8 of it."""
    top = model.face_normals[:, 2] > 0.9
    prior = auto_prior((0.0, 0.0), halfwidth=8.0, std_deg=3.0, face_mask=top)
    config = FilterConfig(schedule=ParticleSchedule(initial=800, floor=800), free_space=free_space,
                          ess_threshold=ess_threshold)
    c0 = np.array([0.0, 0.0, 10.0 + R_PROBE])
    return initialize(model, prior, c0, config, np.random.default_rng(seed), first_approach=-UP)


def test_miss_weighs_the_crossing_particles(block, block_model):
    """A descent beside the first contact that found nothing: the particles under which its swept probe crosses the
    part deeply lose a factor rho, those under which it stays clear of the part keep their weight (brute force
    with trimesh decides which is which); the filter's marginal likelihood moves by the weighted mean factor."""
    filt = box_filter(block_model, free_space=True, ess_threshold=0.0)
    start, direction, length = filt.c0 + np.array([20.0, 0.0, 8.0]), -UP, 30.0  # beside the block's edge
    before = filt.particles.log_weight.copy()
    w = filt.particles.weights
    report = filt.miss(start, direction, length)
    assert report is not None and not report.resampled
    dl = filt.particles.log_weight - before
    dl -= dl.max()
    ps = filt.particles
    origin, u = path_rays(ps.anchor, ps.rotation, filt.c0, start[None], direction[None])
    s = np.linspace(0.0, length, 1501)
    pts = origin[:, 0, None, :] + s[None, :, None] * u[:, 0, None, :]
    sd = trimesh.proximity.signed_distance(block, pts.reshape(-1, 3)).reshape(len(ps), -1)  # positive inside
    clear = (-sd).min(axis=1) > R_PROBE + 0.05
    deep = sd.max(axis=1) > 1.0
    assert clear.sum() > 50 and deep.sum() > 50
    rho = filt.config.measurement.free_space_floor
    np.testing.assert_allclose(dl[clear], 0.0, atol=1e-6)
    np.testing.assert_allclose(dl[deep], np.log(rho), atol=1e-3)
    f = np.exp(dl)
    assert report.log_marginal == pytest.approx(np.log(np.sum(w * f)), abs=1e-9)
    assert len(filt.missed) == 1


def test_miss_resamples_and_moves_keep_out(block_model):
    """With resampling on, a miss that forbids most of the particles resamples the set and moves it; the moves'
    target includes the miss, so the set stays out of the forbidden poses; with the term off, a miss is only
    recorded."""
    off = box_filter(block_model, free_space=False, ess_threshold=0.5)
    lw = off.particles.log_weight.copy()
    start, direction, length = off.c0 + np.array([14.0, 0.0, 8.0]), -UP, 30.0  # crosses the block for x0 < 1.5
    assert off.miss(start, direction, length) is None
    assert np.array_equal(off.particles.log_weight, lw) and len(off.missed) == 1
    filt = box_filter(block_model, free_space=True, ess_threshold=0.5)
    ps = filt.particles
    forbidden_before = np.mean(free_space_log_likelihood(block_model, ps.anchor, ps.rotation, filt.c0, start[None],
                                                         direction[None], np.array([length]),
                                                         filt.config.measurement) < np.log(0.5))
    assert forbidden_before > 0.5
    report = filt.miss(start, direction, length)
    assert report.resampled
    ps = filt.particles
    log_f = free_space_log_likelihood(block_model, ps.anchor, ps.rotation, filt.c0, start[None], direction[None],
                                      np.array([length]), filt.config.measurement)
    assert np.mean(log_f < np.log(0.5)) < 0.05


def test_a_restart_keeps_the_free_space_evidence(model):
    """A restart re-runs the filter from its prior over every contact, its paths with them: the merged set still
    puts at least 99% on the upper plate (without the paths the re-run would split, as above)."""
    filt = shelf_filter(model, 0, free_space=True)
    filt.restart()
    assert filt.restarts == 1
    assert upper_share(filt) >= 0.99
