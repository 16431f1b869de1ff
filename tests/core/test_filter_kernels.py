"""The compiled filter kernels (core/_filter_kernels.py) against their numpy reference (reference_filter.py)
and against scipy's SO(3) maps, on real filter states of the paper's objects."""

from __future__ import annotations

import numpy as np
import pytest
from reference_filter import (
    contact_update_reference,
    move_anchors_reference,
    refine_rotations_reference,
    roughen_reference,
)
from scipy.spatial.transform import Rotation
from touchreg.app.catalogue import get_model, get_scenario
from touchreg.core import _filter_kernels as FK
from touchreg.core import _grid_kernels as G
from touchreg.core.filter import (
    FilterConfig,
    ParticleSchedule,
    contact_update,
    move_anchors,
    refine_rotations,
    roughen,
)
from touchreg.core.prior import initialize
from touchreg.core.simulation import RandomSelector, draw_world


def filter_after(obj: str, mode: str, contacts: int, seed: int = 3, J: int = 600):
    model = get_model(obj)
    sc = get_scenario(obj, model, mode)
    rng = np.random.default_rng(seed)
    world, prior, c0 = draw_world(model, sc, rng)
    filt = initialize(model, prior, c0, FilterConfig(schedule=ParticleSchedule(J, J)), rng,
                      first_approach=world.first_approach)
    touches = []
    while len(touches) < contacts + 1:
        t = RandomSelector().select(filt, sc, rng)
        c = world.touch(t)
        if c is not None:
            touches.append((c, world.approach(t)))
            if len(touches) <= contacts:
                filt.update(c, world.approach(t))
    return filt, touches[-1], rng


def _close(a, b, rel=1e-8, abs_=1e-9):
    a, b = np.asarray(a), np.asarray(b)
    return np.all(np.abs(a - b) <= abs_ + rel * np.maximum(np.abs(a), np.abs(b)))


@pytest.mark.parametrize("obj,mode", [("A", "auto"), ("C", "human")])
def test_contact_update_matches_numpy_reference(obj, mode):
    filt, (c, approach), _ = filter_after(obj, mode, 4)
    ps, meas = filt.particles, filt.config.measurement
    disp = np.broadcast_to(c - filt.c0, ps.anchor.shape)
    for passes in (1, 3):
        ref = contact_update_reference(ps.anchor, ps.rotation, ps.cov, disp, filt.model, meas, passes, approach)
        new = contact_update(ps.anchor, ps.rotation, ps.cov, disp, filt.model, meas, passes, approach)
        for f in ("rotation", "cov", "log_likelihood", "inlier_prob", "distance", "gradient", "noise",
                  "plane_normal", "plane_offset", "lin_point"):
            assert _close(getattr(new, f), getattr(ref, f)), (f, passes)
        expected = ps.anchor + np.einsum("jab,jb->ja", ref.rotation, disp)  # p0 + R' u
        assert _close(new.position, expected)


def test_contact_update_row_indirection_equals_broadcast_rows():
    """Selection's M*C*K rows by index arrays give exactly the rows of the broadcast (copied) form."""
    filt, (c, approach), rng = filter_after("A", "auto", 3)
    ps, meas = filt.particles, filt.config.measurement
    Y = rng.choice(len(ps), 50, replace=False)
    u = (c - filt.c0)[None] + rng.normal(0, 3, (7, 3))
    si, ui = np.tile(Y, len(u)), np.repeat(np.arange(len(u)), len(Y))
    a = np.repeat(rng.normal(size=(len(u), 3)), len(Y), axis=0)
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    by_index = contact_update(ps.anchor, ps.rotation, ps.cov, u, filt.model, meas, 3, a, si, ui)
    copied = contact_update(ps.anchor[si], ps.rotation[si], ps.cov[si], u[ui], filt.model, meas, 3, a)
    a_per_u = a[:: len(Y)]  # one approach per displacement, indexed like the displacements
    a_index = contact_update(ps.anchor, ps.rotation, ps.cov, u, filt.model, meas, 3, a_per_u, si, ui, ui)
    for f in ("rotation", "cov", "log_likelihood", "gradient", "lin_point", "position"):
        assert np.array_equal(getattr(by_index, f), getattr(copied, f)), f
        assert np.array_equal(getattr(a_index, f), getattr(copied, f)), f
    # a row whose approach is unknown (NaN) gets no facing term
    a_nan = a.copy()
    a_nan[::2] = np.nan
    part = contact_update(ps.anchor[si], ps.rotation[si], ps.cov[si], u[ui], filt.model, meas, 3, a_nan)
    none = contact_update(ps.anchor[si], ps.rotation[si], ps.cov[si], u[ui], filt.model, meas, 3)
    assert np.array_equal(part.log_likelihood[::2], none.log_likelihood[::2])
    assert np.array_equal(part.log_likelihood[1::2], copied.log_likelihood[1::2])
    with pytest.raises(ValueError):
        contact_update(ps.anchor[si], ps.rotation[si], ps.cov[si], u[ui], filt.model, meas, 3, a[:5])


@pytest.mark.parametrize("obj,mode", [("A", "auto"), ("B", "human"), ("C", "human")])
def test_refine_rotations_matches_numpy_reference(obj, mode):
    filt, _, rng = filter_after(obj, mode, 6)
    a = filt.approach_array
    a[2] = np.nan  # a contact whose approach is unknown gets no facing term
    ps = filt.particles
    jitter = rng.normal(0, 0.5, ps.anchor.shape)  # moved anchors: many planes get re-queried
    p_ref, p_new = ps.take(np.arange(len(ps))), ps.take(np.arange(len(ps)))
    p_ref.anchor += jitter
    p_new.anchor += jitter
    args = (filt.displacements, filt.prior_info_rotation, filt.prior_info_anchor, filt.config.measurement,
            filt.model, 3, filt.reassociate_distance, a)
    n_ref = refine_rotations_reference(p_ref, *args)
    n_new = refine_rotations(p_new, *args)
    assert n_ref == n_new > 0
    for f in ("rotation", "cov", "log_evidence", "plane_n", "plane_o", "lin_point"):
        assert _close(getattr(p_new, f), getattr(p_ref, f), rel=1e-7, abs_=1e-7), f
    # noise and information carry 1/r for outlier-like residuals (up to 1e12 R): compare relatively
    assert _close(p_new.noise, p_ref.noise, rel=1e-6, abs_=0)
    assert _close(p_new.info, p_ref.info, rel=1e-6, abs_=1e-6)


@pytest.mark.parametrize("obj,mode", [("A", "auto"), ("C", "human")])
def test_roughen_matches_numpy_reference(obj, mode):
    filt, _, _ = filter_after(obj, mode, 6)
    filt._refine(filt.particles)  # the joint information a move reads (an update that does not resample leaves it out)
    ps = filt.particles
    jitter = np.arange(len(ps)) % 3 != 1  # a subset of rows: the others must not move
    p_ref, p_new = ps.take(np.arange(len(ps))), ps.take(np.arange(len(ps)))
    roughen_reference(p_ref, jitter, 0.7, np.random.default_rng(4))
    roughen(p_new, jitter, 0.7, np.random.default_rng(4))  # the same normal draws
    assert _close(p_new.anchor, p_ref.anchor, rel=1e-10, abs_=1e-10)
    assert _close(p_new.rotation, p_ref.rotation, rel=1e-10, abs_=1e-10)
    assert np.array_equal(p_new.anchor[~jitter], ps.anchor[~jitter])
    assert not np.allclose(p_new.anchor[jitter], ps.anchor[jitter])
    broken = ps.take(np.arange(len(ps)))
    broken.info[5] = -np.eye(6)  # not positive definite: an error, not a nan anchor
    before = broken.anchor.copy()
    with pytest.raises(np.linalg.LinAlgError):
        roughen(broken, np.ones(len(ps), bool), 0.7, np.random.default_rng(4))
    assert np.array_equal(broken.anchor, before)  # nothing half-moved


@pytest.mark.parametrize("obj,mode", [("A", "auto"), ("B", "human"), ("C", "auto")])
def test_move_step_matches_numpy_reference(obj, mode):
    """The fused resample-move step (roughen, re-solve on a copy of the planes, accept, write back) against
    roughen + refine + merge in numpy, from the same random draws; with an anchor region that rejects some."""
    filt, _, _ = filter_after(obj, mode, 6)
    filt._refine(filt.particles)  # the evidence a move reads (an update that does not resample leaves it out)
    ps = filt.particles
    p_ref, p_new = ps.take(np.arange(len(ps))), ps.take(np.arange(len(ps)))
    cut = float(np.median(ps.anchor[:, 0]))

    def region(x):
        return x[:, 0] < cut + 0.2  # rejects about half of the proposals

    args = (filt.displacements, filt.prior_info_rotation, filt.prior_info_anchor, filt.config.measurement,
            filt.model)
    kw = dict(scale=1.0, iterations=3, reassociate=filt.reassociate_distance, anchor_region=region,
              approaches=filt.approach_array)
    acc_ref = move_anchors_reference(p_ref, *args, np.random.default_rng(8), **kw)
    acc_new = move_anchors(p_new, *args, np.random.default_rng(8), **kw)
    assert acc_new == acc_ref and 0.05 < acc_new < 0.95
    moved = np.any(p_new.anchor != ps.anchor, axis=1)
    assert np.all(region(p_new.anchor[moved]))
    for f in ("anchor", "rotation", "cov", "log_evidence", "plane_n", "plane_o", "lin_point"):
        assert _close(getattr(p_new, f), getattr(p_ref, f), rel=1e-7, abs_=1e-7), f
    assert _close(p_new.noise, p_ref.noise, rel=1e-6, abs_=0)
    assert _close(p_new.info, p_ref.info, rel=1e-6, abs_=1e-6)
    assert np.array_equal(p_new.log_weight, ps.log_weight) and np.array_equal(p_new.prior_rotation, ps.prior_rotation)


def test_so3_maps_match_scipy_at_small_medium_and_near_pi_angles():
    rng = np.random.default_rng(1)
    axes = rng.normal(size=(60, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([[0.0, 1e-12, 1e-9, 1e-7, 1e-4, 1e-3], rng.uniform(0, np.pi, 44),
                             np.pi - np.array([1e-3, 1e-6, 1e-9, 0.0]), rng.uniform(3.1, np.pi, 6)])
    out = np.empty((3, 3))
    for axis, th in zip(axes, angles, strict=True):
        d = axis * th
        FK.exp_so3_into(d[0], d[1], d[2], out)
        R = Rotation.from_rotvec(d).as_matrix()
        assert np.allclose(out, R, atol=1e-14)
        back = np.array(FK.log_so3(R))
        ref = Rotation.from_matrix(R).as_rotvec()
        if th < np.pi - 1e-6:
            assert np.allclose(back, ref, atol=1e-9), th
        else:  # at pi, +axis and -axis are the same rotation
            assert np.allclose(Rotation.from_rotvec(back).as_matrix(), R, atol=1e-9)


def test_certified_nearest_primitive_reuse_is_exact():
    """A full search certifies its nearest primitive within half the gap to the second-nearest; every
    point within that radius gets the answer of an unbounded query from one triangle test, and points
    beyond it fall back to a search. Checked against MeshModel.query on both sides of the radius."""
    model = get_model("demo")
    geo = model.kernel_args()
    box, child, count, tri, stack_size = geo[:5]
    rest = geo[5:]
    rng = np.random.default_rng(2)
    centres = model.sample_surface(300, rng)[0] + rng.normal(0, 0.5, (300, 3))
    st_node, st_d = np.empty(stack_size, np.int64), np.empty(stack_size)
    reused = 0
    for q in centres:
        d, *_, k, qx, qy, qz, rad = G.signed_distance_point(q[0], q[1], q[2], -1, 0.0, 0.0, 0.0, 0.0, box, child,
                                                            count, tri, st_node, st_d, *rest)
        assert (qx, qy, qz) == tuple(q) and rad >= 0
        assert d == model.query(q[None]).distance[0]
        u = rng.normal(size=3)
        for f in (0.5, 0.99, 1.5):  # inside, at the edge of, and outside the certified ball
            p = q + f * min(rad, 5.0) * u / np.linalg.norm(u)
            d1, nx, ny, nz, k1, *cert = G.signed_distance_point(p[0], p[1], p[2], k, qx, qy, qz, rad, box, child,
                                                                count, tri, st_node, st_d, *rest)
            ref = model.query(p[None])
            assert abs(d1 - ref.distance[0]) < 1e-12 and np.allclose([nx, ny, nz], ref.normal[0], atol=1e-9)
            reused += f < 1 and k1 == k and tuple(cert[:3]) == (qx, qy, qz)
    assert reused > 300  # most certificates are usable (non-zero radius)


@pytest.mark.parametrize("obj,mode", [("A", "auto"), ("C", "human")])
def test_update_refines_only_the_resampled_ancestors_exactly(obj, mode):
    """A resampling update re-linearizes only the ancestors it keeps: bit for bit what re-linearizing every particle
    and then resampling gives (the order the filter had before), for the same random draws."""
    filt, (c, approach), _ = filter_after(obj, mode, 5)
    filt.config = FilterConfig(schedule=ParticleSchedule(600, 300))  # the count falls: this update resamples
    ref = filt.snapshot()
    ref.rng = np.random.default_rng(11)
    filt.rng = np.random.default_rng(11)
    report = filt.update(c, approach)
    assert report.resampled and len(filt.particles) == 300
    # the reference order: contact update, every particle re-linearized, then resample-move
    ps, cfg = ref.particles, ref.config
    up = contact_update(ps.anchor, ps.rotation, ps.cov, np.broadcast_to(c - ref.c0, ps.anchor.shape), ref.model,
                        cfg.measurement, cfg.iekf_passes, approach / np.linalg.norm(approach))
    ps.rotation, ps.cov = up.rotation, up.cov
    ps.log_weight = ps.log_weight + up.log_likelihood
    ps.log_weight -= ps.log_weight.max()
    ps.append_plane(up.plane_normal, up.plane_offset, up.lin_point, up.noise)
    ref.contacts.append(np.asarray(c, float))
    ref.approaches.append(approach / np.linalg.norm(approach))
    ref._refine(ps)
    ref._resample(300)
    for f in ("anchor", "rotation", "cov", "log_weight", "info", "plane_n", "plane_o", "lin_point", "noise",
              "log_evidence"):
        assert np.array_equal(getattr(filt.particles, f), getattr(ref.particles, f)), f


@pytest.mark.parametrize("obj,mode", [("A", "auto"), ("C", "human")])
def test_refine_stops_a_converged_particle_within_its_tolerance(obj, mode):
    """The Gauss-Newton early stop (``step_tol``): the same rotations, covariances and evidences as all the passes to
    far below the noise, and fewer passes (it is faster only if some particles stop)."""
    filt, _, rng = filter_after(obj, mode, 6)
    ps = filt.particles
    p_all, p_tol = ps.take(np.arange(len(ps))), ps.take(np.arange(len(ps)))
    args = (filt.displacements, filt.prior_info_rotation, filt.prior_info_anchor, filt.config.measurement,
            filt.model, 3, filt.reassociate_distance, filt.approach_array)
    refine_rotations(p_all, *args, step_tol=0.0)
    refine_rotations(p_tol, *args, step_tol=1e-9)
    # the rotation error between the two (rad)
    dR = np.einsum("jab,jcb->jac", p_tol.rotation, p_all.rotation)
    angle = np.arccos(np.clip((np.trace(dR, axis1=1, axis2=2) - 1) / 2, -1, 1))
    assert angle.max() < 1e-7
    assert _close(p_tol.cov, p_all.cov, rel=1e-6, abs_=1e-12)
    assert _close(p_tol.log_evidence, p_all.log_evidence, rel=1e-8, abs_=1e-6)
    assert not np.array_equal(p_tol.cov, p_all.cov)  # some particles did stop early


@pytest.mark.parametrize("obj,mode", [("A", "auto"), ("C", "human")])
def test_prescreen_kernel_matches_numpy(obj, mode):
    """``prescreen_rows`` (the selection's one-pass score) against its equations in numpy: closest-point query,
    ``H = (R u) x n``, ``H Sigma H^T``, the robust likelihood with the facing term."""
    filt, (c, approach), rng = filter_after(obj, mode, 4)
    ps, meas, model = filt.particles, filt.config.measurement, filt.model
    sub = rng.choice(len(ps), 64)
    u = np.ascontiguousarray(np.stack([c - filt.c0 + rng.normal(0, 2.0, 3) for _ in range(30)]))
    a = np.ascontiguousarray(np.broadcast_to(approach / np.linalg.norm(approach), u.shape))
    out = np.empty((3, len(u), len(sub)))
    A, R, S = (np.ascontiguousarray(x[sub]) for x in (ps.anchor, ps.rotation, ps.cov))
    FK.prescreen_rows_serial(A, R, S, u, a, meas.variance, float(np.log1p(-meas.outlier_prob)),
                             meas.log_outlier_density, meas.facing_floor, meas.facing_width, *model.kernel_args(),
                             *out)
    v = np.einsum("kab,nb->nka", R, u)
    q = model.query((A[None] + v).reshape(-1, 3))
    d = q.distance.reshape(len(u), len(sub))
    n = q.normal.reshape(len(u), len(sub), 3)
    H = np.cross(v, n)
    HSH = np.einsum("nka,kab,nkb->nk", H, S, H)
    var = HSH + meas.variance
    log_in = np.log1p(-meas.outlier_prob) - 0.5 * (np.log(2 * np.pi * var) + d * d / var)
    ll = np.logaddexp(log_in, meas.log_outlier_density) + meas.log_facing(np.einsum("nka,kab,nb->nk", n, R, a))
    # (the query points are the same sums in another order: round-off apart)
    assert _close(out[0], d, rel=1e-12, abs_=1e-12)
    assert _close(out[1], HSH, rel=1e-12, abs_=1e-15)
    assert _close(out[2], ll, rel=1e-12, abs_=1e-12)


@pytest.mark.parametrize("obj,mode", [("A", "auto"), ("C", "human")])
def test_refine_without_evidence_gives_the_same_state(obj, mode):
    """``refine_rotations(..., evidence=False)`` (an update that does not resample): the same rotations, covariances,
    noises and planes bit for bit as with the evidence, its evidence and joint information left NaN, and a move on
    such a set is refused rather than run on NaN evidences."""
    filt, _, rng = filter_after(obj, mode, 6)
    ps = filt.particles
    full, lean = ps.take(np.arange(len(ps))), ps.take(np.arange(len(ps)))
    args = (filt.displacements, filt.prior_info_rotation, filt.prior_info_anchor, filt.config.measurement,
            filt.model, 3, filt.reassociate_distance, filt.approach_array, 1e-9)
    n_full = refine_rotations(full, *args)
    n_lean = refine_rotations(lean, *args, evidence=False)
    assert n_full == n_lean
    for f in ("anchor", "rotation", "cov", "noise", "plane_n", "plane_o", "lin_point"):
        assert np.array_equal(getattr(full, f), getattr(lean, f)), f
    assert np.isfinite(full.log_evidence).all() and np.isnan(lean.log_evidence).all() and np.isnan(lean.info).all()
    with pytest.raises(ValueError, match="evidence"):
        move_anchors(lean, *args[:6], rng)


def test_an_update_without_resampling_skips_only_what_no_one_reads():
    """Two filters with the same seed, one computing the evidence at every update: after contacts with and without
    resampling, every field the filter reads (state, weights, planes, noises) is the same bit for bit; the evidence
    and information are equal whenever the last update resampled (the move needed them) and NaN otherwise."""
    filt, _, _ = filter_after("A", "auto", 2)
    other = filt.snapshot()
    other.rng = np.random.default_rng(11)
    filt.rng = np.random.default_rng(11)
    refine_all = other._refine
    other._refine = lambda ps, evidence=True: refine_all(ps, True)
    model, sc = filt.model, get_scenario("A", filt.model, "auto")
    world_rng = np.random.default_rng(5)
    world, _, _ = draw_world(model, sc, np.random.default_rng(3))
    seen = set()
    while len(seen) < 2 or filt.n_contacts < 8:
        t = RandomSelector().select(filt, sc, world_rng)
        c = world.touch(t)
        if c is None:
            continue
        r1, r2 = filt.update(c, world.approach(t)), other.update(c, world.approach(t))
        assert r1 == r2
        seen.add(r1.resampled)
        for f in ("anchor", "rotation", "cov", "log_weight", "plane_n", "plane_o", "lin_point", "noise"):
            assert np.array_equal(getattr(filt.particles, f), getattr(other.particles, f)), f
        for f in ("info", "log_evidence"):
            a, b = getattr(filt.particles, f), getattr(other.particles, f)
            assert np.array_equal(a, b) if r1.resampled else np.isnan(a).all(), f
        assert filt.n_contacts < 30
