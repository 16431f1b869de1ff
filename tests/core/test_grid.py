"""The narrow-band grid (core/_grid_kernels.py) against the BVH alone and trimesh: the same nearest primitive, bit
for bit, for points near the surface, in the band, outside it and outside the grid, on every shipped object and
on a degenerate mesh; and the filter kernels give identical results with and without it."""

from __future__ import annotations

from dataclasses import fields

import numpy as np
import pytest
import trimesh
from numba import njit
from touchreg.app.simulate import get_model, get_scenario
from touchreg.core import _grid_kernels as G
from touchreg.core import _kernels as _kern
from touchreg.core.filter import FilterConfig, MeasurementModel, contact_update, refine_rotations
from touchreg.core.geometry import MeshModel
from touchreg.core.prior import initialize
from touchreg.core.simulation import RandomSelector, draw_world


@njit(cache=False)
def _both(pts, grid, box, child, count, tri, stack_size, want_second):
    """(k, d2, v, w, region, second2) of the BVH alone (row 0) and through the grid (row 1) for every point."""
    out = np.empty((pts.shape[0], 2, 6))
    st_node = np.empty(stack_size, np.int64)
    st_d = np.empty(stack_size)
    for i in range(pts.shape[0]):
        a = _kern._nearest(pts[i, 0], pts[i, 1], pts[i, 2], box, child, count, tri, st_node, st_d, np.inf, want_second)
        b = G.nearest(pts[i, 0], pts[i, 1], pts[i, 2], grid, box, child, count, tri, st_node, st_d, want_second)
        out[i, 0, 0], out[i, 0, 1], out[i, 0, 2], out[i, 0, 3], out[i, 0, 4], out[i, 0, 5] = a
        out[i, 1, 0], out[i, 1, 1], out[i, 1, 2], out[i, 1, 3], out[i, 1, 4], out[i, 1, 5] = b
    return out


@njit(cache=False)
def _answered_by_grid(pts, grid):
    """How many points land in a band cell (a list to answer from)."""
    lo, inv_s, s, dims, start, cand, guard_rel, guard_abs, margin = grid
    n = 0
    for i in range(pts.shape[0]):
        f = (pts[i] - lo) * inv_s
        if 0.0 <= f[0] < dims[0] and 0.0 <= f[1] < dims[1] and 0.0 <= f[2] < dims[2]:
            n += start[(int(f[0]) * dims[1] + int(f[1])) * dims[2] + int(f[2])] >= 0
    return n


def degenerate_mesh() -> trimesh.Trimesh:
    """A closed box with a zero-area triangle (three collinear vertices), a needle, a duplicated face and a long
    diagonal sliver (split into several BVH references), unmerged vertices."""
    box = trimesh.creation.box([40.0, 30.0, 20.0])
    v = np.array(box.vertices)[box.faces].reshape(-1, 3)  # unmerged: 3 vertices per face
    f = np.arange(len(v)).reshape(-1, 3)
    extra_v = np.array([[-20.0, -15.0, 10.0], [0.0, -15.0, 10.0], [20.0, -15.0, 10.0],  # collinear: zero area
                        [-20.0, 15.0, 10.0], [20.0, 15.0, 10.0 + 1e-12], [20.0, 15.0, 10.0],  # needle
                        [-20.0, -15.0, -10.0], [20.0, 15.0, -10.0], [20.0, 15.0, -9.9]])  # sliver
    n = len(v)
    faces = np.concatenate([f, f[:1], np.arange(n, n + 9).reshape(3, 3)])
    return trimesh.Trimesh(np.concatenate([v, extra_v]), faces, process=False)


def _points(model: MeshModel, rng: np.random.Generator, n: int = 6000) -> np.ndarray:
    """Near the surface (N(0, 0.5) and N(0, 3) along the normal), uniform in a box 1.5x the mesh (in the band,
    outside it and outside the grid), and points exactly on vertices and edges (ties between faces)."""
    q = model.query(model.sample_surface(n, rng)[0])
    near = q.closest + rng.normal(0, 0.5, n)[:, None] * q.normal
    mid = q.closest + rng.normal(0, 3.0, n)[:, None] * q.normal
    c, e = model.bounds.mean(axis=0), np.ptp(model.bounds, axis=0) + 1.0
    far = rng.uniform(c - 0.75 * e - 0.1 * model.scale, c + 0.75 * e + 0.1 * model.scale, (n, 3))
    vert = model.vertices[rng.integers(0, len(model.vertices), n // 4)]
    tri = model.vertices[model.faces[rng.integers(0, model.n_faces, n // 4)]]
    edge = 0.5 * (tri[:, 0] + tri[:, 1])
    on = np.concatenate([vert, edge]) + rng.normal(0, 1e-3, (n // 2, 3)) * (rng.random((n // 2, 1)) < 0.5)
    return np.ascontiguousarray(np.concatenate([near, mid, far, on]))


def _models():
    shipped = [(name, get_model(name)) for name in ("A", "B", "C", "demo")]
    return shipped + [("degenerate", MeshModel(degenerate_mesh()))]


@pytest.mark.parametrize("name,model", _models(), ids=lambda x: x if isinstance(x, str) else "")
def test_grid_gives_the_bvh_nearest_primitive_bit_for_bit(name, model):
    rng = np.random.default_rng(7)
    pts = _points(model, rng)
    grid = model.grid
    stats = model.grid_stats
    assert stats["band_cells"] > 0 and stats["entries"] > 0
    in_band = _answered_by_grid(pts, grid)
    assert 0.3 * len(pts) < in_band < len(pts)  # both paths are exercised
    for want_second in (False, True):
        r = _both(pts, grid, model._box, model._child, model._count, model._tri, model._stack_size, want_second)
        bvh, via = r[:, 0], r[:, 1]
        np.testing.assert_array_equal(via[:, :5], bvh[:, :5])  # primitive, d2, barycentrics, region
        if want_second:
            assert np.all(via[:, 5] <= bvh[:, 5])  # a lower bound: the certificate never claims more
            assert np.mean(via[:, 5] == bvh[:, 5]) > (0.5 if name == "degenerate" else 0.8)  # usually the BVH's
        else:
            assert np.all(np.isinf(via[:, 5]))


@pytest.mark.parametrize("name,model", _models(), ids=lambda x: x if isinstance(x, str) else "")
def test_query_with_and_without_grid_identical_and_matches_trimesh(name, model):
    rng = np.random.default_rng(11)
    pts = _points(model, rng, 3000)
    bare = MeshModel(trimesh.Trimesh(model.vertices, model.faces, process=False), model.probe_radius, use_grid=False)
    a, b = model.query(pts), bare.query(pts)
    for field in ("distance", "closest", "normal", "feature", "face"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)
    if name == "degenerate":  # trimesh is off by ~1e-5 near the needle; test_geometry.py checks these by brute force
        return
    mesh = trimesh.Trimesh(model.vertices, model.faces, process=False)
    sub = pts[rng.choice(len(pts), 400, replace=False)]
    _, dist, _ = trimesh.proximity.closest_point(mesh, sub)
    assert np.max(np.abs(np.abs(model.query(sub).distance + model.probe_radius) - dist)) < 1e-9 * model.scale


def test_grid_is_built_once_and_shared_by_probe_radius_copies():
    model = MeshModel(degenerate_mesh())
    other = model.with_probe_radius(1.5)
    assert other.grid is model.grid  # built by the first use, through either
    assert model.grid_stats["bytes"] > 0
    bare = MeshModel(degenerate_mesh(), use_grid=False)
    assert bare.grid_stats["entries"] == 0


def test_filter_kernels_identical_with_and_without_grid():
    """The iterated EKF (first-pass certificates reused by later passes) and the batch re-linearization
    (re-queries) on a real filter state: every output equal bit for bit with the BVH alone."""
    name = "C"
    model = get_model(name)
    bare = MeshModel(trimesh.Trimesh(model.vertices, model.faces, process=False), model.probe_radius, use_grid=False)
    scenario = get_scenario(name, model, "auto")
    rng = np.random.default_rng(3)
    world, prior, c0 = draw_world(model, scenario, rng)
    config = FilterConfig()
    filt = initialize(model, prior, c0, config, rng, first_approach=world.first_approach)
    sel = RandomSelector()
    for _ in range(4):  # a few real contacts, so that the state has spread rotations and several planes
        touch = sel.select(filt, scenario, rng)
        contact = world.touch(touch)
        if contact is not None:
            filt.update(contact, world.approach(touch))
    ps = filt.particles
    meas = MeasurementModel()
    disp = rng.normal(0, 30.0, (len(ps), 3))
    for m in (model, bare):
        m.grid  # noqa: B018
    a = contact_update(ps.anchor, ps.rotation, ps.cov, disp, model, meas)
    b = contact_update(ps.anchor, ps.rotation, ps.cov, disp, bare, meas)
    for f in fields(a):
        np.testing.assert_array_equal(getattr(a, f.name), getattr(b, f.name), err_msg=f.name)
    T = ps.plane_n.shape[1]
    U = rng.normal(0, 30.0, (T, 3))
    U[0] = 0.0
    out = []
    for m in (model, bare):
        q = ps.take(np.arange(len(ps)))  # a copy: refine_rotations works in place
        n = refine_rotations(q, U, np.eye(3) * 100.0, np.eye(3), meas, m, reassociate=0.0)
        out.append((n, q.rotation, q.cov, q.plane_n, q.plane_o, q.log_evidence, q.info))
    assert out[0][0] == out[1][0] > 0
    for x, y in zip(out[0][1:], out[1][1:], strict=True):
        np.testing.assert_array_equal(x, y)
