"""Force-normal evidence (docs/design.md, Estimator: force normal): the term against a brute-force computation on a
box, the posterior on a case the contacts alone cannot resolve, the simulated friction cone, and the term off."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.stats import norm
from touchreg.core.filter import FilterConfig, MeasurementModel, ParticleSchedule
from touchreg.core.force_normal import contact_angles, force_normal_log_likelihood, log_force_normal
from touchreg.core.geometry import MeshModel
from touchreg.core.prior import auto_prior, initialize
from touchreg.core.rotations import euler_zyx_matrix

R_PROBE = 0.5
UP = np.array([0.0, 0.0, 1.0])
HALF = np.array([5.0, 3.0, 2.0])  # the box's half extents, centred at the origin


@pytest.fixture(scope="module")
def box_model() -> MeshModel:
    return MeshModel(trimesh.creation.box(extents=2.0 * HALF), probe_radius=R_PROBE)


def box_normal(x: np.ndarray, half: np.ndarray = HALF) -> np.ndarray:
    """Outward normal of the surface closest to each point (N,3) of the axis-aligned box, by hand: outside, the
    direction from the clamped point (the closest point on the box) to it; inside, the axis of the nearest of
    the six faces, enumerated."""
    out = np.empty_like(x)
    for i, p in enumerate(x):
        if np.any(np.abs(p) > half):
            d = p - np.clip(p, -half, half)
            out[i] = d / np.linalg.norm(d)
        else:
            faces = [(half[a] - s * p[a], s * np.eye(3)[a]) for a in range(3) for s in (1.0, -1.0)]
            out[i] = min(faces, key=lambda f: f[0])[1]
    return out


def test_term_matches_brute_force(box_model):
    """The angles and the summed log-likelihood of 60 particles x 6 contacts (ball centres inside and outside the
    box, near faces, edges and corners) against the box's normals by hand; a contact without a force counts
    nothing."""
    rng = np.random.default_rng(4)
    J, K = 60, 6
    c0 = np.array([10.0, -4.0, 30.0])
    anchor = rng.uniform(-1.3, 1.3, (J, 3)) * (HALF + R_PROBE)
    rotation = euler_zyx_matrix(rng.uniform(-1, 1, (J, 3)) * np.radians([30.0, 30.0, 180.0]))
    contact = c0 + rng.normal(0.0, 3.0, (K, 3))
    force = rng.normal(size=(K, 3))
    force /= np.linalg.norm(force, axis=1, keepdims=True)
    theta = contact_angles(box_model, anchor, rotation, c0, contact, force)
    x = anchor[:, None, :] + np.einsum("jab,kb->jka", rotation, contact - c0)
    n = box_normal(x.reshape(-1, 3)).reshape(J, K, 3)
    # (away from the ties between two faces inside the box, where the nearest face is ambiguous)
    inside_gap = np.sort(np.concatenate([HALF - x, HALF + x], axis=2), axis=2)
    clear = ~np.all(np.abs(x) <= HALF, axis=2) | (inside_gap[..., 1] - inside_gap[..., 0] > 1e-6)
    assert clear.mean() > 0.9 and (~np.all(np.abs(x) <= HALF, axis=2)).sum() > 50
    assert np.all(np.abs(x) <= HALF, axis=2).sum() > 20
    f_obj = np.einsum("jab,kb->jka", rotation, force)
    expected = np.degrees(np.arccos(np.clip(np.einsum("jka,jka->jk", n, f_obj), -1.0, 1.0)))
    np.testing.assert_allclose(np.degrees(theta)[clear], expected[clear], atol=1e-6)
    m = MeasurementModel()
    theta_c = np.arctan(m.force_normal_friction) + m.force_normal_margin
    g = m.force_normal_floor + (1.0 - m.force_normal_floor) * norm.sf((np.radians(expected) - theta_c)
                                                                     / m.force_normal_width)
    force_nan = force.copy()
    force_nan[2] = np.nan
    total = force_normal_log_likelihood(box_model, anchor, rotation, c0, contact, force_nan, m)
    keep = np.arange(K) != 2
    rows = clear.all(axis=1)
    assert rows.sum() > 30
    np.testing.assert_allclose(total[rows], np.log(g[:, keep]).sum(axis=1)[rows], atol=1e-9)
    # inside the cone the factor is 1, far outside it the floor, at the cone's edge halfway
    w = m.force_normal_width
    edge = log_force_normal(np.array([0.0, theta_c - 4 * w, theta_c, theta_c + 4 * w, np.pi]), m)
    np.testing.assert_allclose(edge[[0, 1]], 0.0, atol=1e-4)
    np.testing.assert_allclose(edge[2], np.log(m.force_normal_floor + 0.5 * (1 - m.force_normal_floor)), atol=1e-12)
    np.testing.assert_allclose(edge[[3, 4]], np.log(m.force_normal_floor), atol=1e-3)


@pytest.fixture(scope="module")
def plate_model() -> MeshModel:
    """A 30 x 30 x 2 plate, z in [0, 2]: descents onto its top and touches of its underside give the same contacts
    up to a shift of 2 + 2r along z."""
    return MeshModel(trimesh.creation.box(extents=(30.0, 30.0, 2.0),
                                          transform=trimesh.transformations.translation_matrix((0.0, 0.0, 1.0))),
                     probe_radius=R_PROBE)


def plate_filter(model, seed: int, force_normal: bool, n: int = 600):
    """The first contact on the plate's top or its underside (the prior covers both, equal areas; no approach is
    given, so the facing term cannot tell them apart); five contacts in the top's plane; each force +z."""
    flat = np.abs(model.face_normals[:, 2]) > 0.9
    prior = auto_prior((0.0, 0.0), halfwidth=8.0, std_deg=2.0, face_mask=flat)
    config = FilterConfig(schedule=ParticleSchedule(initial=n, floor=n), force_normal=force_normal)
    rng = np.random.default_rng(seed)
    shift = np.array([5.0, -3.0, 40.0])  # robot = object + shift (identity rotation)
    top = 2.0 + R_PROBE
    c0_obj = np.array([rng.uniform(-6, 6), rng.uniform(-6, 6), top])
    c0 = c0_obj + shift + rng.normal(0.0, 0.1, 3)
    filt = initialize(model, prior, c0, config, rng, first_force=UP)
    for _ in range(5):
        xy = c0_obj[:2] + rng.uniform(-6, 6, 2)
        contact = np.array([xy[0], xy[1], top]) + shift
        f = UP + rng.normal(0.0, 0.02, 3)
        filt.update(contact + rng.normal(0.0, 0.1, 3), None, None, f / np.linalg.norm(f))
    return filt


def top_share(filt) -> float:
    return float(filt.posterior_weights() @ (filt.particles.anchor[:, 2] > 1.0))


@pytest.mark.parametrize("seed", range(3))
def test_force_normal_resolves_top_from_underside(plate_model, seed):
    """Coplanar contacts fit the plate's top and its underside alike: without the force the weight splits (20-80%
    on the top in every seed); an upward force contradicts the underside's downward normal, so with the term at
    least 99% is on the top, and the resample-moves (whose target includes every contact's force) keep the set
    there."""
    without = top_share(plate_filter(plate_model, seed, force_normal=False))
    assert 0.2 < without < 0.8
    filt = plate_filter(plate_model, seed, force_normal=True)
    assert top_share(filt) >= 0.99
    assert np.mean(filt.particles.anchor[:, 2] > 1.0) >= 0.99
    assert len(filt.forces) == filt.n_contacts and not np.isnan(np.asarray(filt.forces)).any()
    # a restart re-runs every contact with its force: the merged set stays on the top
    filt.restart()
    assert top_share(filt) >= 0.99


def test_force_normal_off_only_records(plate_model):
    """With the term off the force directions are stored but change no weight: the same numbers as a filter given
    none; a contact given none stores NaN."""
    rng_a, rng_b = np.random.default_rng(1), np.random.default_rng(1)
    flat = np.abs(plate_model.face_normals[:, 2]) > 0.9
    prior = auto_prior((0.0, 0.0), halfwidth=8.0, std_deg=2.0, face_mask=flat)
    config = FilterConfig(schedule=ParticleSchedule(initial=300, floor=300))
    c0 = np.array([0.0, 0.0, 2.5])
    a = initialize(plate_model, prior, c0, config, rng_a, first_force=UP)
    b = initialize(plate_model, prior, c0, config, rng_b)
    for k in range(4):
        c = c0 + np.array([3.0 * k - 4.0, 2.0 - k, 0.05 * k])
        a.update(c, -UP, None, UP)
        b.update(c, -UP)
    np.testing.assert_array_equal(a.particles.log_weight, b.particles.log_weight)
    np.testing.assert_array_equal(a.particles.anchor, b.particles.anchor)
    assert np.isnan(np.asarray(b.forces)).all() and not np.isnan(np.asarray(a.forces)).any()
    with pytest.raises(ValueError, match="a force direction must be non-zero"):
        a.update(c0, -UP, None, np.zeros(3))
    with pytest.raises(ValueError, match="force direction must be a finite"):
        a.update(c0, -UP, None, np.array([0.0, np.nan, 1.0]))
    assert a.n_contacts == 5  # (refused before anything was absorbed)


BIG = np.array([20.0, 15.0, 10.0])  # half extents of the simulated part


@pytest.fixture(scope="module")
def big_box() -> MeshModel:
    return MeshModel(trimesh.creation.box(extents=2.0 * BIG), probe_radius=R_PROBE)


def _cone_world(model, mode: str, seed: int):
    """A world on the box without contact noise (the true contact is then the measured one)."""
    from touchreg.core.simulation import Scenario, draw_world

    sc = Scenario.for_model(model, mode, noise=0.0, prior_halfwidth=3.0, touch_halfwidth=8.0)
    return draw_world(model, sc, np.random.default_rng(seed)), sc


@pytest.mark.parametrize("mode", ["auto", "human"])
def test_simulated_forces_lie_in_the_friction_cone(big_box, mode):
    """The world's measured force directions lie within atan(mu) plus the sensor noise (4 sigma of the angle a
    per-component noise tilts a unit vector by) of the true outward normal at the true contact, lean against the
    approach's tangential part where it has one, and use the whole cone (not just its axis)."""
    from touchreg.core.simulation import RandomSelector

    (world, prior, c0), sc = _cone_world(big_box, mode, 3)
    world.force_rng = np.random.default_rng(8)
    filt = initialize(big_box, prior, c0, FilterConfig(schedule=ParticleSchedule(initial=200, floor=200)),
                      np.random.default_rng(2), first_approach=world.first_approach)
    angles, leans = [], []
    for _ in range(60):
        t = RandomSelector().select(filt, sc, np.random.default_rng(len(angles) + 100 * len(leans)))
        before = world.rng.bit_generator.state
        c = world.touch(t)
        if c is None:
            continue
        f = world.last_force
        assert world.rng.bit_generator.state != before  # (the contact noise still from the world's stream)
        x = world.truth.to_object(c)
        n = box_normal(x[None], BIG)[0] @ world.truth.R  # the true outward normal, robot frame (by hand)
        angles.append(np.degrees(np.arccos(np.clip(f @ n, -1.0, 1.0))))
        a = world.approach(t)
        a_t = a - (a @ n) * n
        if np.linalg.norm(a_t) > 0.1:
            leans.append(float(f @ a_t) / np.linalg.norm(a_t))
    angles = np.array(angles)
    assert len(angles) > 40
    cone = np.degrees(np.arctan(world.friction) + 4.0 * np.sqrt(2.0) * world.force_noise)
    assert angles.max() <= cone
    assert np.percentile(angles, 90) > 0.6 * np.degrees(np.arctan(world.friction))
    if mode == "auto":  # (tilted descents: a tangential part; an operator's touch comes in along the normal)
        assert len(leans) > 20
        assert max(leans) < np.sin(4.0 * np.sqrt(2.0) * world.force_noise)  # never with the approach


def test_the_force_needs_its_own_stream(big_box):
    """With no force generator set the world's contacts are the numbers they were (its stream advances exactly as
    without the feature: the same contacts from the same seed whether or not a force generator is set, since
    the force draws only from its own)."""
    from touchreg.core.simulation import RandomSelector

    outs = []
    for with_force in (False, True):
        (world, prior, c0), sc = _cone_world(big_box, "auto", 5)
        if with_force:
            world.force_rng = np.random.default_rng(1)
        filt = initialize(big_box, prior, c0, FilterConfig(schedule=ParticleSchedule(initial=100, floor=100)),
                          np.random.default_rng(2))
        rng = np.random.default_rng(7)
        cs = [world.touch(RandomSelector().select(filt, sc, rng)) for _ in range(10)]
        outs.append(np.array([np.full(3, np.nan) if c is None else c for c in cs]))
        assert (world.last_force is None) != with_force
    np.testing.assert_array_equal(outs[0], outs[1])


def test_the_move_target_combines_free_space_and_force_normal(plate_model):
    """With both terms on, the resample-move target's extra term is the sum of both over every stored path and
    contact; with one of them on, that one alone."""
    flat = np.abs(plate_model.face_normals[:, 2]) > 0.9
    prior = auto_prior((0.0, 0.0), halfwidth=8.0, std_deg=2.0, face_mask=flat)
    c0 = np.array([0.0, 0.0, 2.5])
    filters = {}
    for fs, fn in ((True, True), (True, False), (False, True)):
        config = FilterConfig(schedule=ParticleSchedule(initial=300, floor=300), free_space=fs, force_normal=fn)
        filt = initialize(plate_model, prior, c0, config, np.random.default_rng(3), first_approach=-UP,
                          first_start=c0 + 20.0 * UP, first_force=UP)
        for k in range(3):
            c = c0 + np.array([3.0 * k - 4.0, 2.0 - k, 0.0])
            filt.update(c, -UP, c + 20.0 * UP, UP)
        filters[fs, fn] = filt
    both = filters[True, True]
    ps = both.prior_particles  # (top and underside states: both terms vary over them)
    fs_term, fn_term = both.log_free_space(ps.anchor, ps.rotation), both.log_force_normal(ps.anchor, ps.rotation)
    assert np.ptp(fs_term) > 1.0 and np.ptp(fn_term) > 1.0
    np.testing.assert_allclose(both._log_extra(ps.anchor, ps.rotation), fs_term + fn_term, rtol=0, atol=1e-12)
    only_fs, only_fn = filters[True, False], filters[False, True]
    assert only_fs.uses_free_space and not only_fs.uses_force_normal
    assert only_fn.uses_force_normal and not only_fn.uses_free_space
    np.testing.assert_allclose(only_fs._log_extra(ps.anchor, ps.rotation), fs_term, rtol=0, atol=1e-12)
    np.testing.assert_allclose(only_fn._log_extra(ps.anchor, ps.rotation), fn_term, rtol=0, atol=1e-12)
