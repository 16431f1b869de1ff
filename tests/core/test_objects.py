"""Tests of the simulated objects (paper Fig. 3), the demo part (Fig. 1) and probe accessibility.

Geometry is checked against independent computations: trimesh's own ray caster (rtree-backed, a
test dependency) for holes and occlusion, volumes from the height field integral, planarity from
the plane equations.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from touchreg.core import objects
from touchreg.core.objects import (
    DEFAULT_SEEDS,
    OBJECTS,
    accessible_faces,
    make_demo_part,
    make_object_a,
    make_object_b,
    make_object_c,
)
from trimesh.ray.ray_triangle import RayMeshIntersector

BUILDERS = {
    "A": make_object_a,
    "B": make_object_b,
    "C": make_object_c,
    "demo": lambda s: make_demo_part(s)[0],
}


@pytest.fixture(scope="module")
def built() -> dict[str, trimesh.Trimesh]:
    return {name: OBJECTS[name].make() for name in OBJECTS}


@pytest.fixture(scope="module")
def demo() -> tuple[trimesh.Trimesh, dict]:
    return make_demo_part()


def first_hits(mesh: trimesh.Trimesh, origins: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Distance to the first hit of each ray (inf if none), by trimesh's reference ray caster."""
    dirs = np.broadcast_to(direction, origins.shape)
    loc, ray, _ = RayMeshIntersector(mesh).intersects_location(origins, dirs, multiple_hits=True)
    t = np.einsum("ij,ij->i", loc - origins[ray], dirs[ray])
    ahead = t > 1e-9  # trimesh also reports the face the ray starts on, slightly behind it
    out = np.full(len(origins), np.inf)
    np.minimum.at(out, ray[ahead], t[ahead])
    return out


# ------------------------------------------------------------------ determinism, seeds, watertightness


@pytest.mark.parametrize("name", list(OBJECTS))
def test_deterministic_for_a_seed_and_watertight(name: str) -> None:
    a, b = BUILDERS[name](7), BUILDERS[name](7)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)
    assert a.is_watertight and a.is_winding_consistent
    assert a.volume > 0  # outward normals
    assert (a.area_faces > 1e-9).all()  # no degenerate faces


@pytest.mark.parametrize("name", ["A", "B", "C"])
def test_different_seeds_differ(name: str) -> None:
    a, b = BUILDERS[name](1), BUILDERS[name](2)
    assert a.vertices.shape != b.vertices.shape or not np.allclose(a.vertices, b.vertices)


def test_registry(built: dict[str, trimesh.Trimesh]) -> None:
    assert set(OBJECTS) == {"A", "B", "C", "demo"} == set(DEFAULT_SEEDS)
    for name, spec in OBJECTS.items():
        mesh = built[name]
        ref = BUILDERS[name](DEFAULT_SEEDS[name])
        np.testing.assert_array_equal(mesh.vertices, ref.vertices)
        assert spec.probe_direction == (0.0, 0.0, -1.0)
        lo, hi = mesh.bounds
        # the automatic prior is +-15 around the centre (paper Sec. V-A): it must lie on the object
        c = np.asarray(spec.prior_centre)
        assert (c - 15 >= lo[:2]).all() and (c + 15 <= hi[:2]).all()
        np.testing.assert_allclose(c, (lo[:2] + hi[:2]) / 2, atol=1.0)
    assert OBJECTS["demo"].units == "mm"
    assert objects.make_object("A").faces.shape == built["A"].faces.shape


# ------------------------------------------------------------------ object A


def test_object_a_grid_bounds_and_faces() -> None:
    mesh = make_object_a(5)
    v = mesh.vertices
    top = v[v[:, 2] > -10]
    assert len(top) == 121  # 11 x 11 grid
    np.testing.assert_array_equal(np.unique(top[:, 0]), np.arange(0, 101, 10))
    np.testing.assert_array_equal(np.unique(top[:, 1]), np.arange(0, 101, 10))
    assert len(np.unique(top[:, :2], axis=0)) == 121  # one height per grid vertex
    assert top[:, 2].min() >= 0 and top[:, 2].max() <= 10
    # U[0, 10]: the mean of 121 draws is 5 +- 0.26 (1 sigma); allow 4 sigma
    assert abs(top[:, 2].mean() - 5) < 1.05
    np.testing.assert_allclose(mesh.bounds[0], [0, 0, -10])
    assert mesh.bounds[1][0] == 100 and mesh.bounds[1][1] == 100
    # 200 top triangles, 4 x 10 wall quads, a 40-triangle base fan
    assert len(mesh.faces) == 320
    base = mesh.face_normals[:, 2] < -0.999
    np.testing.assert_allclose(mesh.triangles[base][:, :, 2], -10)
    assert mesh.area_faces[base].sum() == pytest.approx(1e4)
    # the solid is the region between the height field and z = -10: volume by the prism formula
    up = mesh.face_normals[:, 2] > 0.1
    t = mesh.triangles[up]
    e1, e2 = t[:, 1, :2] - t[:, 0, :2], t[:, 2, :2] - t[:, 0, :2]
    area_xy = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    assert area_xy.sum() == pytest.approx(1e4)
    assert mesh.volume == pytest.approx((area_xy * (t[:, :, 2].mean(1) + 10)).sum(), rel=1e-9)


# ------------------------------------------------------------------ object B


def test_object_b_is_hierarchical() -> None:
    mesh = make_object_b(4)
    assert mesh.is_watertight and len(mesh.faces) < 3000
    lo, hi = mesh.bounds
    np.testing.assert_allclose([lo[0], lo[1], lo[2], hi[0], hi[1]], [0, 0, -10, 100, 100])
    v = mesh.vertices
    top = v[v[:, 2] > -10]
    assert top[:, 2].min() >= -1.5 and top[:, 2].max() <= 11.5
    # patch vertices: on the 2-unit grid strictly inside a 20-unit cell
    on_fine = np.all(np.isclose(top[:, :2] % 2, 0) | np.isclose(top[:, :2] % 2, 2), axis=1)
    inner = np.all((top[:, :2] % 20 > 0.5) & (top[:, :2] % 20 < 19.5), axis=1)
    cells = {tuple(c) for c in (top[on_fine & inner, :2] // 20).astype(int)}
    assert len(cells) == 3 and (2, 2) not in cells  # three patches, none in the central cell
    cl = list(cells)
    assert all(max(abs(a[0] - b[0]), abs(a[1] - b[1])) >= 2 for i, a in enumerate(cl) for b in cl[i + 1 :])
    # outside the patches the surface is a few large planar facets: at most 5 x 5 x 2 distinct planes
    up = mesh.face_normals[:, 2] > 0.1
    cen = mesh.triangles_center[up]
    in_patch = np.array([tuple(c) in cells for c in (cen[:, :2] // 20).astype(int)])
    n, pts = mesh.face_normals[up][~in_patch], cen[~in_patch]
    # (rounded coarsely: coplanar faces agree to ~1e-13, distinct random facets differ by far more)
    planes = np.unique(np.round(np.c_[n * 1e4, np.einsum("ij,ij->i", n, pts) * 1e2]), axis=0)
    assert len(planes) <= 50 - 2 * 3
    # ... whereas the patches are rough: 200 faces each, with widely spread normals
    assert in_patch.sum() == 600
    assert mesh.face_normals[up][in_patch, 2].std() > 3 * mesh.face_normals[up][~in_patch, 2].std()


# ------------------------------------------------------------------ object C


def test_object_c_stamped_part(built: dict[str, trimesh.Trimesh]) -> None:
    mesh = built["C"]
    assert 2000 <= len(mesh.faces) <= 6000
    lo, hi = mesh.bounds
    assert 95 <= hi[0] - lo[0] <= 105 and 75 <= hi[1] - lo[1] <= 85
    design = objects._stamped_design(DEFAULT_SEEDS["C"])
    # sheet thickness 1.5: a vertical ray through flat plate regions crosses the sheet in 1.5 units
    xy = np.array([[5.0, 40.0], [20.0, 70.0], [80.0, 20.0], [90.0, 50.0]])
    o = np.c_[xy, np.full(len(xy), 50.0)]
    down = np.array([0.0, 0.0, -1.0])
    t_top = first_hits(mesh, o, down)
    np.testing.assert_allclose(50 - t_top, 0.75, atol=1e-6)
    t_bottom = first_hits(mesh, o - [0, 0, 50 - 0.75 + 1e-3], down)
    np.testing.assert_allclose(t_bottom, 1.5 - 1e-3, atol=1e-6)
    # the boss: flat top at its height, sloped walls at atan(height / run)
    t_boss = first_hits(mesh, np.array([[40.0, 50.0, 50.0]]), down)
    assert 50 - t_boss[0] == pytest.approx(design.boss_height + 0.75, abs=1e-6)
    slope = np.degrees(np.arccos(mesh.face_normals[:, 2]))
    wall = np.degrees(np.arctan(design.boss_height / design.boss_run))
    assert mesh.area_faces[np.abs(slope - wall) < 0.5].sum() > 4 * 30 * 8  # four walls, ~30+ long each
    # dimples: the surface at a dimple centre is lower than the surrounding flat by its depth
    for (cx, cy), depth in zip(design.dimples, design.dimple_depth, strict=True):
        z = 50 - first_hits(mesh, np.array([[cx, cy, 50.0], [cx + 8, cy, 50.0]]), down)
        assert z[1] - z[0] == pytest.approx(depth, abs=0.1)
    # the flange: a vertical outward face along x = max, reaching down to z = -15
    flange = mesh.face_normals[:, 0] > 0.999
    assert mesh.area_faces[flange].sum() == pytest.approx(80 * design.flange, rel=0.01)
    assert lo[2] == pytest.approx(-design.bend_radius - design.flange)


# ------------------------------------------------------------------ demo part


def test_demo_part_block_and_features(demo: tuple[trimesh.Trimesh, dict]) -> None:
    mesh, feat = demo
    assert mesh.is_watertight
    np.testing.assert_allclose(mesh.bounds[0], [0, 0, 0])
    assert mesh.bounds[1][:2].tolist() == [160, 120]
    assert feat["units"] == "mm"
    holes = feat["holes"]
    assert 6 <= len(holes) <= 8 and [h["name"] for h in holes] == [f"H{k + 1}" for k in range(len(holes))]
    box_lo, box_hi = (
        np.array(feat["registration_region"]["bbox_min"]),
        feat["registration_region"]["bbox_max"],
    )
    size = np.array(box_hi) - box_lo
    assert 40 <= size[0] <= 80 and 30 <= size[1] <= 80
    for h in holes:
        assert h["axis"] == [0.0, 0.0, -1.0] and h["diameter"] == 6.0 and h["depth"] == 10.0
        p = np.array(h["position"])
        assert p[2] == 30.0 and (p[:2] > 5).all() and (p[:2] < [155, 115]).all()
        # around the registration region, not in it
        assert ((p[:2] < box_lo[:2] - 5) | (p[:2] > np.array(box_hi[:2]) + 5)).any()
    # an independent copy of the seedless design
    assert make_demo_part(123)[1] == feat


def test_demo_holes_are_real_holes(demo: tuple[trimesh.Trimesh, dict]) -> None:
    mesh, feat = demo
    down = np.array([0.0, 0.0, -1.0])
    for h in feat["holes"]:
        p = np.array(h["position"])
        r = h["diameter"] / 2
        # downward rays inside the mouth reach the floor at the hole depth; just outside, the top face
        inside = p + [[0.5, 0.3, 20.0], [-1.5, 1.0, 20.0], [0.0, -2.5, 20.0]]
        outside = p + [[r + 0.5, 0.0, 20.0], [0.0, -(r + 1.0), 20.0]]
        np.testing.assert_allclose(first_hits(mesh, inside, down) - 20, h["depth"], atol=1e-6)
        np.testing.assert_allclose(first_hits(mesh, outside, down) - 20, 0.0, atol=1e-6)
        # the wall is a cylinder of the nominal radius (24-gon: between r cos(pi/24) and r)
        ang = np.linspace(0, 2 * np.pi, 7, endpoint=False)
        d = np.c_[np.cos(ang), np.sin(ang), np.zeros(7)]
        t = first_hits(mesh, np.tile(p - [0, 0, 5], (7, 1)), d)
        assert (t <= r + 1e-9).all() and (t >= r * np.cos(np.pi / 24) - 1e-9).all()


def test_demo_registration_planes(demo: tuple[trimesh.Trimesh, dict]) -> None:
    mesh, feat = demo
    planes = feat["registration_region"]["planes"]
    normals = np.array([p["normal"] for p in planes])
    assert len(planes) >= 6
    # every listed plane exists in the mesh with a real area, and its point lies on it
    top = mesh.triangles_center[:, 2] > 30 + 1e-6
    for p in planes:
        n = np.array(p["normal"])
        same = top & (mesh.face_normals @ n > 1 - 1e-5)  # listed normals are rounded to 1e-6
        assert mesh.area_faces[same].sum() > 20.0, p["name"]
        offsets = mesh.triangles_center[same] @ n
        np.testing.assert_allclose(offsets, np.dot(p["point"], n), atol=1e-3)
    # every face above the block top lies in one of the listed planes (flat, exactly)
    best = (mesh.face_normals[top] @ normals.T).max(1)
    assert (best > 1 - 1e-5).all()
    # 6-DOF observable from touches on them: normals span 3-D; the pyramid is not rotationally
    # symmetric (its five slopes are all different), so even a +-180 deg yaw prior has one answer
    assert np.linalg.matrix_rank(normals, tol=1e-3) == 3
    slopes = [np.degrees(np.arccos(p["normal"][2])) for p in planes if p["name"].startswith("P")]
    sloped = [s for s in slopes if s > 1]
    assert len(sloped) == 5 and len(np.unique(np.round(sloped, 3))) == 5


# ------------------------------------------------------------------ probe accessibility


def test_accessible_faces_a(built: dict[str, trimesh.Trimesh]) -> None:
    mesh = built["A"]
    auto = accessible_faces(mesh, "automatic")
    human = accessible_faces(mesh, "human")
    nz = mesh.face_normals[:, 2]
    # a height field: nothing occludes its top, whose slopes are all < 60 degrees
    np.testing.assert_array_equal(auto, nz > 0.2)
    assert auto.sum() == 200 and human.sum() == 280  # + the walls, not the base
    assert not human[nz < -0.99].any()
    with pytest.raises(ValueError, match="mode"):
        accessible_faces(mesh, "sideways")


def test_accessible_faces_occlusion_against_trimesh_rays(built: dict[str, trimesh.Trimesh]) -> None:
    # an overhang: a floating slab above the middle of a block occludes part of the block's top
    block = trimesh.creation.box([100, 100, 10])
    slab = trimesh.creation.box(
        [30, 40, 2], transform=trimesh.transformations.translation_matrix([10, 0, 20])
    )
    scene = trimesh.util.concatenate([block.subdivide().subdivide().subdivide(), slab])
    for mesh in (scene, built["C"], built["demo"]):
        auto = accessible_faces(mesh, "automatic")
        up = mesh.face_normals[:, 2] > 0.2
        o = mesh.triangles_center[up] + [0, 0, 1e-6]
        blocked = np.isfinite(first_hits(mesh, o, np.array([0.0, 0.0, 1.0])))
        np.testing.assert_array_equal(auto[up], ~blocked)
        assert not auto[~up].any()
    auto = accessible_faces(scene, "automatic")
    c = scene.triangles_center
    under = (np.abs(c[:, 0] - 10) < 15) & (np.abs(c[:, 1]) < 20) & (np.abs(c[:, 2] - 5) < 1e-9)
    assert under.sum() > 5 and not auto[under].any()
    assert auto[(np.abs(c[:, 2] - 5) < 1e-9) & ~under].sum() > 80


def test_accessible_faces_human_c(built: dict[str, trimesh.Trimesh]) -> None:
    mesh = built["C"]
    human = accessible_faces(mesh, "human")
    nz = mesh.face_normals[:, 2]
    np.testing.assert_array_equal(human, nz >= -0.3)
    # the underside of the sheet is not touchable, the flange's outer face is
    assert not human[nz < -0.99].any() and human[mesh.face_normals[:, 0] > 0.999].all()
    auto = accessible_faces(mesh, "automatic")
    assert auto.sum() < human.sum() and (auto <= human).all()


def test_accessible_faces_convex_sphere() -> None:
    # convex: every face that faces up is touchable from above, whatever the mesh size
    sphere = trimesh.creation.icosphere(subdivisions=4)
    np.testing.assert_array_equal(accessible_faces(sphere, "automatic"), sphere.face_normals[:, 2] > 0.2)
    # a second sphere floating above the first hides the first one's cap from the probe
    pair = trimesh.util.concatenate([sphere, sphere.copy().apply_translation([0, 0, 3])])
    auto = accessible_faces(pair, "automatic")
    lower_top = (pair.triangles_center[:, 2] > 0.9) & (pair.triangles_center[:, 2] < 1.5)
    assert lower_top.sum() > 20 and not auto[lower_top].any()
    upper_up = (pair.triangles_center[:, 2] > 2) & (pair.face_normals[:, 2] > 0.2)
    assert auto[upper_up].all()
