"""Tests of core/geometry.py against independent computations (trimesh.proximity, brute-force numpy)."""

from __future__ import annotations

import copy

import numba
import numpy as np
import pytest
import trimesh
from touchreg.core.geometry import MeshError, MeshModel

# ----------------------------------------------------------------------------------------------------------
# meshes
# ----------------------------------------------------------------------------------------------------------


def heightfield(cells: int = 10, spacing: float = 10.0, zmax: float = 10.0, seed: int = 0,
                closed: bool = True, base: float = -10.0, fan: bool = False) -> trimesh.Trimesh:
    """Random heightfield (z ~ U[0, zmax]) on a grid; closed with vertical walls and a flat base, gridded
    or (``fan``) a fan of long thin triangles around its centre, as object A in core/objects.py."""
    rng = np.random.default_rng(seed)
    m = cells + 1
    x = np.arange(m) * spacing
    X, Y = np.meshgrid(x, x, indexing="ij")
    top = np.stack([X.ravel(), Y.ravel(), rng.uniform(0.0, zmax, X.size)], 1)
    idx = np.arange(m * m).reshape(m, m)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    f_top = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    if not closed:
        return trimesh.Trimesh(top, f_top, process=False)
    bot = top.copy()
    bot[:, 2] = base
    ring = np.concatenate([idx[:, 0], idx[-1, 1:], idx[::-1, -1][1:], idx[0, ::-1][1:-1]])
    r0, r1 = ring, np.roll(ring, -1)
    f_wall = np.concatenate([np.stack([r0, r1 + m * m, r1], 1), np.stack([r0, r0 + m * m, r1 + m * m], 1)])
    if not fan:
        faces = np.concatenate([f_top, f_top[:, ::-1] + m * m, f_wall])
        return trimesh.Trimesh(np.concatenate([top, bot]), faces, process=False)
    centre = 2 * m * m  # an extra vertex at the centre of the base
    f_base = np.stack([np.full(len(ring), centre), r1 + m * m, r0 + m * m], 1)
    vertices = np.concatenate([top, bot, [[x[-1] / 2, x[-1] / 2, base]]])
    mesh = trimesh.Trimesh(vertices, np.concatenate([f_top, f_wall, f_base]), process=False)
    mesh.remove_unreferenced_vertices()
    return mesh


@pytest.fixture(scope="module")
def solid() -> trimesh.Trimesh:
    mesh = heightfield()
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    return mesh


@pytest.fixture(scope="module")
def fan() -> trimesh.Trimesh:
    mesh = heightfield(cells=20, spacing=5.0, fan=True, seed=1)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    return mesh


@pytest.fixture(scope="module")
def fan_model(fan) -> MeshModel:
    m = MeshModel(fan)
    assert len(m._prim_face) > m.n_faces  # the fan's slivers are split into several BVH references
    return m


@pytest.fixture(scope="module")
def sphere() -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=2, radius=20.0)


@pytest.fixture(scope="module")
def solid_model(solid) -> MeshModel:
    return MeshModel(solid)


@pytest.fixture(scope="module")
def sphere_model(sphere) -> MeshModel:
    return MeshModel(sphere)


def near_and_far(model: MeshModel, rng: np.random.Generator, n_near: int = 600, n_far: int = 300
                 ) -> np.ndarray:
    p, f = model.sample_surface(n_near, rng)
    near = p + rng.normal(0.0, 2.0, (n_near, 1)) * model.face_normals[f] + rng.normal(0.0, 0.5, (n_near, 3))
    lo, hi = model.bounds
    span = hi - lo
    far = rng.uniform(lo - 1.5 * span, hi + 1.5 * span, (n_far, 3))
    return np.concatenate([near, far])


# ----------------------------------------------------------------------------------------------------------
# closest point, distance, features
# ----------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("which", ["solid", "sphere", "fan"])
def test_closest_point_matches_trimesh(which, request):
    mesh = request.getfixturevalue(which)
    model = request.getfixturevalue(which + "_model")
    pts = near_and_far(model, np.random.default_rng(1))
    q = model.query(pts)
    c_ref, d_ref, _ = trimesh.proximity.closest_point(mesh, pts)
    tol = 1e-9 * model.scale
    np.testing.assert_allclose(np.abs(q.distance), d_ref, rtol=0, atol=tol)
    np.testing.assert_allclose(q.closest, c_ref, rtol=0, atol=1e-7 * model.scale)  # ties: measure zero
    # the reported face contains the closest point
    tri = mesh.triangles[q.face]
    on_face = trimesh.triangles.closest_point(tri, q.closest)
    np.testing.assert_allclose(on_face, q.closest, atol=tol)
    assert q.feature.dtype == np.int8 and q.face.dtype == np.int64


def test_constructed_vertex_edge_face_features(sphere_model, solid_model):
    m = sphere_model
    # icosphere: convex, so a point outward along the radial direction of a vertex / edge midpoint / face
    # centroid has that feature as its closest point
    v = m.vertices[7]
    e0, e1 = m.faces[3, 0], m.faces[3, 1]
    mid = 0.5 * (m.vertices[e0] + m.vertices[e1])
    cen = m.vertices[m.faces[5]].mean(axis=0)
    feats = np.array([v, mid, cen])
    radial = feats / np.linalg.norm(feats, axis=1, keepdims=True)
    radial[2] = m.face_normals[5]  # off a face interior along its normal
    pts = feats + 2.0 * radial
    q = m.query(pts)
    np.testing.assert_array_equal(q.feature, [2, 1, 0])
    np.testing.assert_allclose(q.closest, feats, atol=1e-9)
    np.testing.assert_allclose(q.distance, 2.0, atol=1e-9)
    np.testing.assert_allclose(q.normal, radial, atol=1e-12)
    assert q.face[2] == 5
    assert 7 in m.faces[q.face[0]] and {e0, e1} <= set(m.faces[q.face[1]].tolist())
    # pushed inside (a convex solid: the closest point is then on a face): negative, normal still outward
    qi = m.query(feats - 0.5 * radial)
    np.testing.assert_array_less(qi.distance, 0.0)
    assert qi.feature[2] == 0 and qi.face[2] == 5
    np.testing.assert_allclose(qi.distance[2], -0.5, atol=1e-12)
    np.testing.assert_allclose(qi.normal[2], radial[2], atol=1e-9)
    # heightfield solid: outside the base corner (0, 0, -10) and outside the base edge y = 0
    s = solid_model
    qs = s.query(np.array([[-1.0, -1.0, -11], [5.0, -1.0, -11], [-1.0, 35.0, -11], [53.0, 57.0, -12]]))
    np.testing.assert_array_equal(qs.feature, [2, 1, 1, 0])
    np.testing.assert_allclose(qs.closest, [[0, 0, -10], [5, 0, -10], [0, 35, -10], [53, 57, -10]], atol=1e-9)
    np.testing.assert_allclose(qs.distance, [np.sqrt(3), np.sqrt(2), np.sqrt(2), 2.0], atol=1e-9)
    np.testing.assert_allclose(qs.normal[3], [0, 0, -1], atol=1e-12)


def test_sign_watertight_matches_trimesh(solid, solid_model, sphere, sphere_model, fan, fan_model):
    rng = np.random.default_rng(2)
    for mesh, model in ((solid, solid_model), (sphere, sphere_model), (fan, fan_model)):
        lo, hi = model.bounds
        pts = np.concatenate([rng.uniform(lo - 5, hi + 5, (800, 3)), near_and_far(model, rng, 400, 0)])
        sd_ref = trimesh.proximity.signed_distance(mesh, pts)  # positive inside
        q = model.query(pts)
        keep = np.abs(sd_ref) > 1e-6
        np.testing.assert_array_equal(np.sign(q.distance[keep]), -np.sign(sd_ref[keep]))
        np.testing.assert_allclose(q.distance, -sd_ref, atol=1e-9 * model.scale)
    assert solid_model.watertight and sphere_model.watertight and fan_model.watertight


def test_sign_open_heightfield_follows_local_normal():
    sheet = heightfield(closed=False)
    m = MeshModel(sheet)
    assert not m.watertight
    rng = np.random.default_rng(3)
    xy = rng.uniform(20, 80, (300, 2))
    above = m.query(np.column_stack([xy, np.full(300, 25.0)]))
    below = m.query(np.column_stack([xy, np.full(300, -8.0)]))
    assert np.all(above.distance > 0) and np.all(below.distance < 0)
    # beyond the open rim x = 0 the closest point is mostly on a boundary edge, whose pseudonormal is its one
    # face normal (or in a face interior: the face normal as well); the sign follows that normal
    pts = np.column_stack([np.full(300, -3.0), rng.uniform(5, 95, 300), rng.uniform(-10, 20, 300)])
    q = m.query(pts)
    on_rim_edge = (q.feature == 1) & (np.abs(q.closest[:, 0]) < 1e-12)
    local = on_rim_edge | (q.feature == 0)
    assert on_rim_edge.mean() > 0.5 and local.mean() > 0.8
    expected = np.sign(np.einsum("ij,ij->i", pts - q.closest, m.face_normals[q.face]))
    np.testing.assert_array_equal(np.sign(q.distance[local]), expected[local])
    assert (expected[local] > 0).any() and (expected[local] < 0).any()


def test_unmerged_vertices_give_same_signed_distance(solid, solid_model):
    soup = trimesh.Trimesh(solid.triangles.reshape(-1, 3), np.arange(3 * len(solid.faces)).reshape(-1, 3),
                           process=False)
    m = MeshModel(soup)
    assert m.watertight
    pts = near_and_far(solid_model, np.random.default_rng(4), 400, 200)
    np.testing.assert_allclose(m.signed_distance(pts), solid_model.signed_distance(pts), atol=1e-12)


@pytest.mark.parametrize("which", ["solid", "sphere"])
def test_normal_is_finite_difference_gradient(which, request):
    model = request.getfixturevalue(which + "_model")
    rng = np.random.default_rng(5)
    pts = near_and_far(model, rng, 400, 100)
    q = model.query(pts)
    pts, normal = pts[np.abs(q.distance) > 0.05], q.normal[np.abs(q.distance) > 0.05]
    h = 1e-6
    grad = np.stack(
        [(model.signed_distance(pts + h * e) - model.signed_distance(pts - h * e)) / (2 * h)
         for e in np.eye(3)],
        axis=1,
    )
    smooth = np.abs(np.linalg.norm(grad, axis=1) - 1) < 1e-4  # off the medial axis, d is differentiable
    assert smooth.mean() > 0.9
    np.testing.assert_allclose(grad[smooth], normal[smooth], atol=1e-4)
    np.testing.assert_allclose(np.linalg.norm(q.normal, axis=1), 1.0, atol=1e-12)


def test_normal_on_surface_is_pseudonormal(sphere_model):
    m = sphere_model
    f = np.arange(10)
    on_face = m.vertices[m.faces[f]].mean(axis=1)
    q = m.query(on_face)
    np.testing.assert_allclose(q.distance, 0.0, atol=1e-12)
    np.testing.assert_allclose(q.normal, m.face_normals[f], atol=1e-12)
    qv = m.query(m.vertices[:10])
    np.testing.assert_array_equal(qv.feature, 2)
    radial = m.vertices[:10] / np.linalg.norm(m.vertices[:10], axis=1, keepdims=True)
    assert np.all(np.einsum("ij,ij->i", qv.normal, radial) > 0.99)  # angle-weighted average of face normals


def test_probe_radius_shifts_distance(solid, solid_model):
    pts = near_and_far(solid_model, np.random.default_rng(6), 200, 50)
    r = 1.25
    q0 = solid_model.query(pts)
    for m in (MeshModel(solid, probe_radius=r), solid_model.with_probe_radius(r)):
        q = m.query(pts)
        np.testing.assert_allclose(q.distance, q0.distance - r, atol=1e-12)
        np.testing.assert_array_equal(q.closest, q0.closest)
        np.testing.assert_array_equal(q.normal, q0.normal)
    assert solid_model.probe_radius == 0.0


def test_shapes_dtypes_and_threads(solid_model):
    rng = np.random.default_rng(7)
    pts = near_and_far(solid_model, rng, 3000, 0).reshape(10, 300, 3)
    q = solid_model.query(pts)
    assert q.distance.shape == (10, 300) and q.closest.shape == (10, 300, 3) and q.face.shape == (10, 300)
    p32 = pts.astype(np.float32)
    d32 = solid_model.query(p32).distance
    np.testing.assert_array_equal(d32, solid_model.signed_distance(p32.astype(np.float64)))
    assert solid_model.query(pts[0, 0]).distance.shape == ()
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        q1 = solid_model.query(pts)
    finally:
        numba.set_num_threads(before)
    np.testing.assert_array_equal(q1.distance, q.distance)
    np.testing.assert_array_equal(q1.face, q.face)
    assert solid_model.query(np.zeros((0, 3))).distance.shape == (0,)
    assert solid_model.build_time > 0


def test_unsigned_distance_and_bad_points(solid, solid_model):
    pts = near_and_far(solid_model, np.random.default_rng(14), 300, 100)
    _, d_ref, _ = trimesh.proximity.closest_point(solid, pts)
    np.testing.assert_allclose(solid_model.unsigned_distance(pts), d_ref, atol=1e-9)
    bounded = solid_model.unsigned_distance(pts, max_distance=2.0)
    np.testing.assert_allclose(bounded[d_ref <= 2.0], d_ref[d_ref <= 2.0], atol=1e-9)
    assert np.all(np.isinf(bounded[d_ref > 2.0 + 1e-9])) and (d_ref > 2.0).any() and (d_ref <= 2.0).any()
    with pytest.raises(ValueError, match="finite"):
        solid_model.query(np.array([[0.0, np.nan, 0.0]]))
    with pytest.raises(ValueError, match="shape"):
        solid_model.query(np.zeros((4, 2)))


def test_small_traversal_stack_falls_back_exactly(fan, fan_model):
    """With a stack barely deeper than the tree, best-first traversal overflows (for ~1/4 of these
    queries, checked by hand) and restarts as plain depth-first search: results must not change."""
    tiny = copy.copy(fan_model)
    tiny._stack_size = fan_model._tree_depth + 2
    pts = near_and_far(fan_model, np.random.default_rng(15), 400, 400)
    q, qt = fan_model.query(pts), tiny.query(pts)  # (ties may pick another face: equal up to rounding)
    np.testing.assert_allclose(qt.distance, q.distance, rtol=0, atol=1e-12)
    np.testing.assert_allclose(qt.closest, q.closest, rtol=0, atol=1e-12)
    o, d = random_rays(fan_model, np.random.default_rng(16), 300)
    h, ht = fan_model.raycast(o, d), tiny.raycast(o, d)
    np.testing.assert_array_equal(ht.hit, h.hit)
    np.testing.assert_allclose(ht.t[h.hit], h.t[h.hit], rtol=0, atol=1e-12)
    ball, ball_t = fan_model.with_probe_radius(2.0), tiny.with_probe_radius(2.0)
    hb, hbt = ball.raycast(o, d), ball_t.raycast(o, d)
    np.testing.assert_array_equal(hbt.hit, hb.hit)
    np.testing.assert_allclose(hbt.t[hb.hit], hb.t[hb.hit], rtol=0, atol=1e-12)


# ----------------------------------------------------------------------------------------------------------
# rays
# ----------------------------------------------------------------------------------------------------------


def brute_force_rays(mesh: trimesh.Trimesh, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Moller-Trumbore of every ray against every face (numpy, both sides): first t >= 0 and its face."""
    tri = mesh.triangles
    e1 = tri[:, 1] - tri[:, 0]
    e2 = tri[:, 2] - tri[:, 0]
    pvec = np.cross(d[:, None, :], e2[None])
    det = np.einsum("fk,rfk->rf", e1, pvec)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        tvec = o[:, None, :] - tri[None, :, 0]
        u = np.einsum("rfk,rfk->rf", tvec, pvec) * inv
        qvec = np.cross(tvec, e1[None])
        v = np.einsum("rk,rfk->rf", d, qvec) * inv
        t = np.einsum("fk,rfk->rf", e2, qvec) * inv
    ok = (det != 0) & (u >= 0) & (u <= 1) & (v >= 0) & (u + v <= 1) & (t >= 0)
    t = np.where(ok, t, np.inf)
    return t.min(axis=1), t


def random_rays(model: MeshModel, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = model.bounds
    o = rng.uniform(lo - 10, hi + 10, (n, 3))
    target = rng.uniform(lo, hi, (n, 3))
    d = np.where(rng.random((n, 1)) < 0.7, target - o, rng.normal(size=(n, 3)))  # mostly aimed, some random
    return o, d


@pytest.mark.parametrize("which", ["solid", "sphere", "fan"])
def test_raycast_r0_matches_brute_force(which, request):
    mesh = request.getfixturevalue(which)
    model = request.getfixturevalue(which + "_model")
    o, d = random_rays(model, np.random.default_rng(8), 400)
    hits = model.raycast(o, 3.0 * d)  # not unit: normalized inside
    du = d / np.linalg.norm(d, axis=1, keepdims=True)
    t_ref, t_all = brute_force_rays(mesh, o, du)
    np.testing.assert_array_equal(hits.hit, np.isfinite(t_ref))
    assert 0.2 < hits.hit.mean() < 0.95  # hits and misses both exercised
    np.testing.assert_allclose(hits.t[hits.hit], t_ref[hits.hit], rtol=1e-10, atol=1e-9)
    assert np.all(np.isinf(hits.t[~hits.hit])) and np.all(np.isnan(hits.points[~hits.hit]))
    assert np.all(hits.face[~hits.hit] == -1)
    # the reported face is hit at the first t (ties on shared edges may report either face)
    hit_idx = np.flatnonzero(hits.hit)
    np.testing.assert_allclose(t_all[hit_idx, hits.face[hit_idx]], t_ref[hit_idx], rtol=1e-10, atol=1e-9)
    assert np.mean(hits.face[hit_idx] == np.argmin(t_all[hit_idx], axis=1)) > 0.97
    np.testing.assert_allclose(hits.points[hits.hit], o[hits.hit] + t_ref[hits.hit, None] * du[hits.hit],
                               atol=1e-8)
    np.testing.assert_allclose(hits.normal[hits.hit], model.face_normals[hits.face[hits.hit]])
    np.testing.assert_allclose(np.abs(model.query(hits.points[hits.hit]).distance), 0.0, atol=1e-9)
    # max_distance: hits beyond it are dropped
    cut = model.raycast(o, d, max_distance=20.0)
    np.testing.assert_array_equal(cut.hit, hits.hit & (hits.t <= 20.0))


@pytest.mark.parametrize("which", ["solid", "sphere", "fan"])
def test_raycast_ball_first_touch(which, request):
    mesh = request.getfixturevalue(which)
    r = 1.5
    model = request.getfixturevalue(which + "_model").with_probe_radius(r)
    rng = np.random.default_rng(9)
    o, d = random_rays(model, rng, 300)
    outside = model.unsigned_distance(o) > r
    inside_solid = model.signed_distance(o) < 0
    o, d = o[outside & ~inside_solid], d[outside & ~inside_solid]
    # plus vertical probes from above, as in the automatic mode
    lo, hi = model.bounds
    o_v = np.column_stack([rng.uniform(lo[0] - 2, hi[0] + 2, 100), rng.uniform(lo[1] - 2, hi[1] + 2, 100),
                           np.full(100, hi[2] + 10)])
    o = np.concatenate([o, o_v])
    d = np.concatenate([d, np.tile([0.0, 0.0, -1.0], (100, 1))])
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    hits = model.raycast(o, d)
    assert 0.2 < hits.hit.mean() < 0.95
    q = model.query(hits.points[hits.hit])
    np.testing.assert_allclose(q.distance, 0.0, atol=1e-9 * model.scale)  # the ball centre touches
    np.testing.assert_allclose(hits.normal[hits.hit], q.normal)
    assert np.all(np.einsum("ij,ij->i", hits.normal[hits.hit], d[hits.hit]) <= 1e-9)  # outward, facing ray
    # nothing earlier along the ray is within r of the surface (checked with trimesh, independent)
    t_end = np.where(hits.hit, hits.t, 3 * model.scale)
    s = np.linspace(0.0, 1.0, 60, endpoint=False)[None, :, None]
    samples = (o[:, None, :] + s * t_end[:, None, None] * d[:, None, :]).reshape(-1, 3)
    _, dist, _ = trimesh.proximity.closest_point(mesh, samples)
    assert dist.min() > r - 1e-9
    # the plain ray hit is never earlier than the ball's touch
    plain = MeshModel(mesh).raycast(o, d)
    assert np.all(hits.t[plain.hit] <= plain.t[plain.hit] + 1e-9)
    assert np.all(hits.hit[plain.hit])
    # a ball that starts within r of the surface touches at once
    start = model.raycast(q.closest[:5] + 0.5 * r * q.normal[:5], d[hits.hit][:5])
    assert np.all(start.hit) and np.all(start.t == 0.0)


def test_raycast_ball_grazing_edge_and_vertex():
    """Swept ball against a single triangle, cases whose first touch is a vertex sphere / edge cylinder."""
    tri = trimesh.Trimesh([[0, 0, 0], [10, 0, 0], [0, 10, 0]], [[0, 1, 2]], process=False)
    m = MeshModel(tri, probe_radius=1.0)
    o = np.array([[-5.0, -0.5, 0.0], [5.0, -5.0, 0.5], [-3.0, -3.0, 0.0], [20.0, 20.0, 5.0]])
    d = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, -1.0]])
    h = m.raycast(o, d)
    np.testing.assert_array_equal(h.hit, [True, True, True, False])
    # vertex sphere at (0, 0, 0): x = -sqrt(1 - 0.25)
    np.testing.assert_allclose(h.points[0], [-np.sqrt(0.75), -0.5, 0.0], atol=1e-12)
    # edge cylinder around y = 0: y = -sqrt(1 - 0.25)
    np.testing.assert_allclose(h.points[1], [5.0, -np.sqrt(0.75), 0.5], atol=1e-12)
    # diagonal into the vertex sphere
    np.testing.assert_allclose(np.linalg.norm(h.points[2]), 1.0, atol=1e-12)
    with pytest.raises(ValueError):
        m.raycast(o, np.zeros_like(d))


# ----------------------------------------------------------------------------------------------------------
# sampling
# ----------------------------------------------------------------------------------------------------------


def test_sample_surface_is_area_weighted(solid, solid_model):
    m = solid_model
    n = 40_000
    pts, face = m.sample_surface(n, np.random.default_rng(10))
    expected = n * m.face_areas / m.area
    counts = np.bincount(face, minlength=m.n_faces)
    chi2 = np.sum((counts - expected) ** 2 / expected)
    dof = m.n_faces - 1
    assert chi2 < dof + 5 * np.sqrt(2 * dof)  # ~5 sigma of the chi-square distribution
    on = trimesh.triangles.closest_point(solid.triangles[face], pts)
    np.testing.assert_allclose(on, pts, atol=1e-9)
    # uniform within a face: barycentric mean is (1/3, 1/3, 1/3), tolerance ~5 sigma
    f0 = np.flatnonzero(face == np.argmax(m.face_areas))
    bary = trimesh.triangles.points_to_barycentric(solid.triangles[face[f0]], pts[f0])
    np.testing.assert_allclose(bary.mean(axis=0), 1 / 3, atol=5 * np.sqrt(1 / 18 / len(f0)))
    # face_mask: only the top (z > -10 everywhere and upward normals), still area-weighted
    mask = m.face_normals[:, 2] > 0.1
    _, face_m = m.sample_surface(n, np.random.default_rng(11), face_mask=mask)
    assert np.all(mask[face_m])
    counts = np.bincount(face_m, minlength=m.n_faces)[mask]
    expected = n * m.face_areas[mask] / m.face_areas[mask].sum()
    dof = mask.sum() - 1
    assert np.sum((counts - expected) ** 2 / expected) < dof + 5 * np.sqrt(2 * dof)
    _, face_i = m.sample_surface(100, np.random.default_rng(12), face_mask=np.array([3, 4]))
    assert set(face_i.tolist()) <= {3, 4}
    with pytest.raises(ValueError):
        m.sample_surface(10, np.random.default_rng(0), face_mask=np.zeros(m.n_faces, bool))


# ----------------------------------------------------------------------------------------------------------
# degenerate input
# ----------------------------------------------------------------------------------------------------------


def test_degenerate_meshes_raise_mesh_error():
    good_v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    with pytest.raises(MeshError, match="no triangles"):
        MeshModel(trimesh.Trimesh(good_v, np.zeros((0, 3), int), process=False))
    with pytest.raises(MeshError, match="non-finite"):
        MeshModel(trimesh.Trimesh(np.array([[0.0, 0, 0], [1, 0, 0], [np.nan, 1, 0]]), [[0, 1, 2]],
                                  process=False))
    with pytest.raises(MeshError, match="zero total area"):
        MeshModel(trimesh.Trimesh(np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]]), [[0, 1, 2], [0, 0, 1]],
                                  process=False))
    with pytest.raises(MeshError, match="out of range"):
        MeshModel(trimesh.Trimesh(good_v, [[0, 1, 5]], process=False))
    assert issubclass(MeshError, ValueError)


def test_zero_area_triangles_do_not_crash(sphere, sphere_model):
    v = sphere.vertices
    a, b = sphere.faces[0, 0], sphere.faces[0, 1]
    extra_v = np.array([0.5 * (v[a] + v[b]), [40.0, 0.0, 0.0], [45.0, 0.0, 0.0]])
    n = len(v)
    extra_f = np.array([[a, a, b], [a, b, n], [n + 1, n + 2, n + 2], [n + 1, n + 2, n + 1]])
    mesh = trimesh.Trimesh(np.concatenate([v, extra_v]), np.concatenate([sphere.faces, extra_f]),
                           process=False)
    m = MeshModel(mesh)
    rng = np.random.default_rng(13)
    pts = near_and_far(sphere_model, rng, 300, 100)
    q, q0 = m.query(pts), sphere_model.query(pts)
    # the dangling segment from (40, 0, 0) to (45, 0, 0) is part of the surface; elsewhere nothing changes
    seg = np.clip(pts[:, 0], 40.0, 45.0)
    d_seg = np.linalg.norm(pts - np.column_stack([seg, np.zeros((len(pts), 2))]), axis=1)
    np.testing.assert_allclose(np.abs(q.distance), np.minimum(np.abs(q0.distance), d_seg), atol=1e-9)
    away = d_seg > np.abs(q0.distance) + 1e-6
    np.testing.assert_allclose(q.distance[away], q0.distance[away], atol=1e-9)
    assert np.all(np.isfinite(q.normal))
    near_seg = np.array([[42.0, 1.0, 0.0], [46.0, 0.0, 0.0]])
    qs = m.query(near_seg)
    np.testing.assert_allclose(np.abs(qs.distance), [1.0, 1.0], atol=1e-12)
    np.testing.assert_array_equal(qs.feature, [1, 2])
    o, d = random_rays(m, rng, 200)
    h, h0 = m.raycast(o, d), sphere_model.raycast(o, d)
    np.testing.assert_allclose(h.t[h0.hit], h0.t[h0.hit], atol=1e-9)
    pts_s, f_s = m.sample_surface(1000, rng)
    assert np.all(f_s < len(sphere.faces)) and np.all(np.isfinite(pts_s))
    assert m.with_probe_radius(0.5).raycast(o, d).hit.sum() >= h.hit.sum()
