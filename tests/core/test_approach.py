"""Automatic touches along the inward surface normal (``Scenario.approach = "normal"``): the straight approach
hits the face it targets, the accessibility rule, and the vertical descents left as they were."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from test_filter import heightfield_solid
from touchreg.core.filter import FilterConfig, ParticleSchedule
from touchreg.core.geometry import MeshModel
from touchreg.core.prior import initialize
from touchreg.core.rotations import euler_zyx_matrix
from touchreg.core.selection import expected_approaches, expected_displacements, make_selector
from touchreg.core.simulation import (
    RandomSelector,
    Scenario,
    Touch,
    Truth,
    World,
    accessible_approaches,
    draw_world,
    normal_candidates,
    random_candidates,
    reference_pose,
    touch_candidates,
)

BOX = (40.0, 30.0, 20.0)  # a box centred at the origin: faces at x = +-20, y = +-15, z = +-10


@pytest.fixture(scope="module", params=[0.0, 2.0], ids=["point", "ball"])
def box(request) -> MeshModel:
    return MeshModel(trimesh.creation.box(extents=BOX), probe_radius=request.param)


def _truth(yaw_deg=25.0, b=(5.0, -3.0, 12.0)) -> Truth:
    """A part standing on its base (rotated about the vertical only): its side faces are vertical."""
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return Truth(R, np.asarray(b, float))


def _world(model, truth, noise=0.0) -> World:
    sc = Scenario.for_model(model, "auto", noise=noise, approach="normal")
    return World(model, sc, truth, np.zeros(3), np.random.default_rng(0))


@pytest.mark.parametrize("face", [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1)])
def test_a_normal_approach_hits_the_face_it_targets_under_the_truth(box, face):
    """Closed form on a box: the approach planned under the truth to a point of a face meets that face at the
    point, ball centre one radius out along the face normal."""
    n = np.asarray(face, float)
    half = 0.5 * np.asarray(BOX)
    rng = np.random.default_rng(1)
    # points on the face, away from its edges (so the ball meets no other face first)
    p = half * n + (1 - np.abs(n)) * rng.uniform(-0.6, 0.6, (8, 3)) * half
    target = p + box.probe_radius * n
    truth = _truth()
    start, direction, ok = accessible_approaches(box, truth.R, truth.b, target, np.broadcast_to(n, (8, 3)),
                                                 box.scale)
    assert ok.all()  # the sides (a horizontal approach) and the top
    np.testing.assert_allclose(direction, -np.broadcast_to(n @ truth.R, (8, 3)), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(start - truth.to_robot(target), axis=1), box.scale, rtol=1e-12)
    world = _world(box, truth)
    for i in range(8):
        c = world.touch(Touch(start=start[i], direction=direction[i], target=target[i]))
        np.testing.assert_allclose(truth.to_object(c), target[i], atol=1e-9 * box.scale)
        np.testing.assert_allclose(world.approach(Touch(start=start[i], direction=direction[i])), direction[i])


def test_the_accessibility_rule_refuses_the_support_side_and_a_blocked_path():
    """The base (the face on the table) is refused: its approach would move upward from below the support plane.
    A face whose outward path runs through the part (here under a second block resting on it) is refused; the
    open part of the same face is accessible."""
    base = trimesh.creation.box(extents=(40.0, 40.0, 10.0))  # top face at z = 5
    block = trimesh.creation.box(extents=(10.0, 10.0, 10.0))
    block.apply_translation((-10.0, 0.0, 10.0))  # rests on the top face over x in [-15, -5]
    model = MeshModel(trimesh.util.concatenate([base, block]))
    R, b = np.eye(3), np.zeros(3)
    up, down = np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, -1.0])
    targets = np.array([[5.0, 3.0, 5.0], [-10.0, 2.0, 5.0], [5.0, 3.0, -5.0], [20.0, 0.0, 0.0]])
    normals = np.array([up, up, down, [1.0, 0.0, 0.0]])
    _, direction, ok = accessible_approaches(model, R, b, targets, normals, model.scale)
    assert ok.tolist() == [True, False, False, True]
    assert direction[2, 2] > 0  # the base would be approached upward, through the table
    # a roof over the part (a plate held high above it): the path to the side face is free, but its start cannot
    # be reached from above
    roof = trimesh.creation.box(extents=(600.0, 600.0, 2.0))
    roof.apply_translation((0.0, 0.0, 80.0))
    roofed = MeshModel(trimesh.util.concatenate([base, roof]))
    _, _, ok = accessible_approaches(roofed, R, b, targets[3:], normals[3:], model.scale)
    assert not ok[0]
    # tilted: the support plane follows the part (its lowest vertex), and a side face that now looks down is
    # refused while the one that looks up stays accessible
    R = euler_zyx_matrix(np.radians([0.0, 10.0, 0.0]))  # rotation about y
    sides = np.array([[20.0, 0.0, 0.0], [-20.0, 0.0, 0.0]])
    n_sides = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    _, d, ok = accessible_approaches(MeshModel(base), R, b, sides, n_sides, 100.0)
    assert ok.tolist() == [(n_sides[0] @ R)[2] >= 0, (n_sides[1] @ R)[2] >= 0] and ok.sum() == 1
    assert d[ok][0, 2] <= 0  # never upward


def _small_filter(model, approach, seed=0, n=200):
    sc = Scenario.for_model(model, "auto", prior_halfwidth=8.0, touch_halfwidth=15.0, approach=approach)
    rng = np.random.default_rng(seed)
    world, prior, c0 = draw_world(model, sc, rng)
    cfg = FilterConfig(schedule=ParticleSchedule(initial=n, floor=n))
    filt = initialize(model, prior, c0, cfg, rng, first_approach=world.first_approach)
    return filt, sc, world, rng


def test_normal_candidates_are_accessible_and_the_truth_particle_expects_the_real_contact():
    """Plant the truth as the most probable particle: every normal candidate is planned under it, is accessible
    there and lies in the touch region; the expected contact of the truth particle is the world's (noise-free)
    contact, the expected approach the planned direction."""
    model = MeshModel(heightfield_solid(n=6, spacing=10.0, seed=3))
    filt, sc, world, rng = _small_filter(model, "normal")
    sc = Scenario(**{**sc.__dict__, "noise": 0.0})
    world = World(model, sc, world.truth, world.c0_true, rng)
    ps = filt.particles
    j = 7
    ps.anchor[j] = world.truth.to_object(filt.c0)
    ps.rotation[j] = world.truth.R
    ps.log_weight[j] = ps.log_weight.max() + 1.0
    R, b = reference_pose(filt)
    np.testing.assert_allclose(R, world.truth.R)
    cands = normal_candidates(filt, sc, 30, rng)
    assert len(cands) == 30 and all(t.direction is not None for t in cands)
    target = np.array([t.target for t in cands])
    q = model.query(target)
    _, _, ok = accessible_approaches(model, R, b, target, q.normal, model.scale)
    assert ok.all()
    g = (target - b) @ R
    assert np.all(np.abs(g - filt.c0)[:, :2] <= sc.touch_halfwidth + 1e-9)
    draws = np.full((30, 2), j)
    u, hit, pts = expected_displacements(filt, sc, cands, draws)
    assert hit.all()
    for m, t in enumerate(cands):
        c = world.touch(t)
        np.testing.assert_allclose(u[m, 0], c - filt.c0, atol=1e-9 * model.scale)
        np.testing.assert_allclose(pts[m, 0], t.target, atol=1e-9 * model.scale)
    a = expected_approaches(filt, sc, cands, draws)
    np.testing.assert_allclose(a[:, 1], np.array([t.direction for t in cands]))
    assert np.all(a[..., 2] <= 0)


def test_vertical_descents_are_unchanged_by_the_straight_approach_path():
    """The default stays the paper's: the same candidates from the same random stream, and a vertical descent
    computed through the straight-approach path (a list that mixes in a normal approach) gives the expected
    contacts of the descent code."""
    model = MeshModel(heightfield_solid(n=6, spacing=10.0, seed=3))
    filt, sc, world, rng = _small_filter(model, "vertical")
    assert sc.approach == "vertical"
    a = touch_candidates(filt, sc, 12, np.random.default_rng(5))
    b = random_candidates(model, sc, 12, np.random.default_rng(5))
    assert all(np.array_equal(x.xy_offset, y.xy_offset) and x.direction is None for x, y in zip(a, b, strict=True))
    draws = np.random.default_rng(6).integers(0, len(filt.particles), (12, 5))
    u, hit, pts = expected_displacements(filt, sc, a, draws)
    normal = normal_candidates(filt, Scenario(**{**sc.__dict__, "approach": "normal"}), 1, rng)
    u2, hit2, pts2 = expected_displacements(filt, sc, a + normal, np.vstack([draws, draws[:1]]))
    assert np.array_equal(hit, hit2[:12])
    np.testing.assert_allclose(u2[:12], u, atol=1e-9 * model.scale)
    np.testing.assert_allclose(pts2[:12][hit], pts[hit], atol=1e-9 * model.scale)
    np.testing.assert_allclose(expected_approaches(filt, sc, a + normal, np.vstack([draws, draws[:1]]))[:12],
                               expected_approaches(filt, sc, a, draws))
    with pytest.raises(ValueError, match="unknown approach"):
        Scenario.for_model(model, "auto", approach="sideways")


@pytest.mark.parametrize("selector", [RandomSelector(), make_selector("weight-targeted", M=4, C=2)],
                         ids=["random", "weight-targeted"])
def test_a_registration_with_normal_approaches_makes_contacts_on_the_surface(selector):
    """Selection picks normal approaches and the world's contacts along them are on the true surface."""
    model = MeshModel(heightfield_solid(n=6, spacing=10.0, seed=3))
    filt, sc, world, rng = _small_filter(model, "normal", seed=2)
    sc = Scenario(**{**sc.__dict__, "noise": 0.0})
    world = World(model, sc, world.truth, world.c0_true, rng)
    normals = 0
    for _ in range(4):
        t = selector.select(filt, sc, rng)
        c = world.touch(t)
        if c is None:
            continue
        normals += t.direction is not None
        assert abs(model.query(world.truth.to_object(c)[None]).distance[0]) < 1e-9 * model.scale
        filt.update(c, world.approach(t))
    assert normals >= 3


def test_normal_wide_candidates_reach_beyond_the_descents_touch_region():
    model = MeshModel(heightfield_solid(n=6, spacing=10.0, seed=3))
    filt, sc, _, rng = _small_filter(model, "normal-wide")
    cands = normal_candidates(filt, sc, 60, rng)
    assert all(t.direction is not None for t in cands)
    R, b = reference_pose(filt)
    target = np.array([t.target for t in cands])
    g = (target - b) @ R
    outside = np.any(np.abs(g - filt.c0)[:, :2] > sc.touch_halfwidth, axis=1)
    assert outside.any() and not outside.all()
    _, _, ok = accessible_approaches(model, R, b, target, model.query(target).normal, model.scale)
    assert ok.all()
