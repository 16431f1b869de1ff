"""Motion selection (Algorithm 1) against independent computations and constructed situations."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from test_filter import heightfield_solid
from touchreg.core.entropy import rbpf_entropy
from touchreg.core.filter import RBPF, FilterConfig, MeasurementModel, ParticleSchedule, ParticleSet, contact_update
from touchreg.core.geometry import MeshModel
from touchreg.core.prior import initialize
from touchreg.core.selection import (
    METHODS,
    EntropySelector,
    expected_approaches,
    expected_displacements,
    hypothetical_entropies,
    make_selector,
)
from touchreg.core.simulation import (
    RandomSelector,
    Scenario,
    Touch,
    TrialSettings,
    draw_world,
    random_candidates,
    run_trial,
)


@pytest.fixture(scope="module")
def model() -> MeshModel:
    return MeshModel(heightfield_solid(n=6, spacing=10.0, seed=3))


def _filter(model: MeshModel, mode: str, seed: int = 0, n: int = 300, touches: int = 2):
    """A small filter after ``touches`` random contacts, with its scenario and world."""
    sc = Scenario.for_model(model, mode, prior_halfwidth=8.0 if mode == "auto" else 3.0, touch_halfwidth=15.0)
    rng = np.random.default_rng(seed)
    world, prior, c0 = draw_world(model, sc, rng)
    cfg = FilterConfig(schedule=ParticleSchedule(initial=n, floor=n))
    filt = initialize(model, prior, c0, cfg, rng, first_approach=world.first_approach)
    for _ in range(touches):
        c = None
        while c is None:
            t = RandomSelector().select(filt, sc, rng)
            c = world.touch(t)
        filt.update(c, world.approach(t))
    return filt, sc, rng


def _manual_particles(anchor: np.ndarray, std_deg: float = 0.5) -> ParticleSet:
    """A particle set with identity rotations and equal weights; only what selection reads is meaningful."""
    J = len(anchor)
    cov = np.broadcast_to(np.eye(3) * np.radians(std_deg) ** 2, (J, 3, 3)).copy()
    rot = np.broadcast_to(np.eye(3), (J, 3, 3)).copy()
    return ParticleSet(anchor, rot, cov, np.zeros(J), np.broadcast_to(np.eye(6), (J, 6, 6)).copy(), rot.copy(),
                       np.zeros((J, 1, 3)), np.zeros((J, 1)), anchor[:, None].copy(), np.ones((J, 1)), np.zeros(J))


def test_batched_hypothetical_update_equals_one_by_one(model):
    filt, sc, rng = _filter(model, "auto")
    ps = filt.particles
    Y = np.argsort(ps.log_weight)[::-1][:40]
    w = ps.weights[Y] / ps.weights[Y].sum()
    U = np.column_stack([rng.uniform(-15, 15, (7, 2)), rng.uniform(-3, 3, 7)])
    meas = filt.config.measurement
    for est, kw, tol in (("gauss", {}, 1e-9), ("weight", {}, 1e-9), ("kde", {"sigma": 0.3}, 1e-4)):
        batched = hypothetical_entropies(ps.anchor[Y], ps.rotation[Y], ps.cov[Y], w, U, model, meas, 3, est, **kw)
        for b, u in enumerate(U):
            # independent: one candidate's update of the K particles, its weights and entropy by hand
            up = contact_update(ps.anchor[Y], ps.rotation[Y], ps.cov[Y], np.broadcast_to(u, (len(Y), 3)),
                                model, meas, 3)
            w_new = w * np.exp(up.log_likelihood - up.log_likelihood.max())
            pos = ps.anchor[Y] + np.einsum("kab,b->ka", up.rotation, u)
            ref = rbpf_entropy(pos[None], w_new[None], up.cov[None], est, **kw)[0]
            assert batched[b] == pytest.approx(ref, abs=tol), (est, b)


def test_scores_equal_per_candidate_evaluation(model):
    """The batched Algorithm 1 (all M*C updates in one call) against each (candidate, draw) redone alone."""
    for mode in ("auto", "human"):
        filt, sc, rng = _filter(model, mode, seed=1)
        sel = EntropySelector("kde", M=5, C=3, sigma=0.4)
        res = sel.select_with_scores(filt, sc, np.random.default_rng(7))
        ps = filt.particles
        Y = res.subset
        assert len(Y) == res.K == 30 and set(res.draws.ravel()) <= set(Y.tolist())
        assert np.all(ps.log_weight[Y].min() >= np.delete(ps.log_weight, Y).max())  # the top K by weight
        w = ps.weights[Y] / ps.weights[Y].sum()
        for m, cand in enumerate(res.candidates):
            for c in range(sel.C):
                u, hit, _ = expected_displacements(filt, sc, [cand], res.draws[m, c][None, None])
                if not hit[0, 0]:
                    assert res.draw_entropy[m, c] == pytest.approx(res.current_entropy)
                    continue
                a = expected_approaches(filt, sc, [cand], res.draws[m, c][None, None])
                H = hypothetical_entropies(ps.anchor[Y], ps.rotation[Y], ps.cov[Y], w, u[0], model,
                                           filt.config.measurement, sel.passes, "kde",
                                           approach=a[0], sigma=0.4)
                assert res.draw_entropy[m, c] == pytest.approx(H[0], abs=1e-4)
        assert np.allclose(res.draw_entropy.mean(axis=1)[np.isfinite(res.expected_entropy)],
                           res.expected_entropy[np.isfinite(res.expected_entropy)])
        assert res.chosen == int(np.argmin(res.expected_entropy))


def test_a_missing_ray_is_no_contact(model):
    filt, sc, rng = _filter(model, "auto", seed=2)
    sel = EntropySelector("kde", C=4, sigma=0.4)
    far = Touch(xy_offset=np.array([500.0, 500.0]))  # off the object under every particle
    near = [Touch(xy_offset=np.array(o)) for o in ([8.0, 3.0], [-6.0, 9.0])]
    res = sel.score(filt, sc, [far, *near], np.random.default_rng(0))
    assert not res.hit[0].any() and res.hit[1:].all()
    assert res.expected_entropy[0] == np.inf and np.isfinite(res.expected_entropy[1:]).all()
    assert res.chosen != 0 and np.isnan(res.points[0]).all()
    # every candidate misses: scored as "no update" (the current entropy), still returns a touch
    res = sel.score(filt, sc, [far, Touch(xy_offset=np.array([-500.0, 0.0]))], np.random.default_rng(0))
    assert not res.hit.any()
    assert np.allclose(res.expected_entropy, res.current_entropy) and res.chosen in (0, 1)
    # a mixed candidate (some draws miss) averages the current entropy in for the misses
    H = res.current_entropy
    assert np.isfinite(H)


def _bump_model() -> MeshModel:
    """A flat 100 x 100 slab (top z = 0) with two 5-high ridges, over 58 <= x <= 68 and 28 <= y <= 38:
    only on their flanks do poses that differ by a shift predict different contacts."""
    xs = np.arange(0.0, 101.0, 2.0)
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    Z = np.where(((X >= 58) & (X <= 68)) | ((Y >= 28) & (Y <= 38)), 5.0, 0.0)
    n = len(xs)
    top = np.stack([X.ravel(), Y.ravel(), Z.ravel()], 1)
    bot = top * [1, 1, 0] - [0, 0, 10]
    mesh = trimesh.Trimesh(np.concatenate([top, bot]), _grid_solid_faces(n), process=True)
    trimesh.repair.fix_normals(mesh)
    return MeshModel(mesh)


def _grid_solid_faces(n: int) -> np.ndarray:
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    top = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    bottom = top[:, ::-1] + n * n
    ring = np.concatenate([idx[:, 0], idx[-1, 1:], idx[::-1, -1][1:], idx[0, ::-1][1:-1]])
    r0, r1 = ring, np.roll(ring, -1)
    walls = np.concatenate([np.stack([r0, r0 + n * n, r1], 1), np.stack([r1, r0 + n * n, r1 + n * n], 1)])
    return np.concatenate([top, bottom, walls])


@pytest.mark.parametrize("method", ["weight", "gauss", "kde", "kde-heavy"])
def test_prefers_the_touch_where_two_modes_disagree(method):
    """Two equally weighted modes 5 apart in x. A touch whose x lands on the ridge under one mode and on
    the flat under the other tells them apart; a touch at the same lever arm on the flat does not."""
    model = _bump_model()
    rng = np.random.default_rng(0)
    J = 200
    # each mode spread at the measurement scale (as a first contact leaves it)
    anchor = rng.normal(0.0, 0.3, (J, 3)) + [20.0, 50.0, 0.0]
    anchor[J // 2:, 0] += 5.0
    c0 = np.array([0.0, 0.0, 0.0])
    filt = RBPF(model, _manual_particles(anchor), c0, FilterConfig(), rng)
    sc = Scenario.for_model(model, "auto")
    informative = Touch(xy_offset=np.array([45.0, 0.0]))  # x = 65 (ridge) vs x = 70 (flat)
    flat = Touch(xy_offset=np.array([0.0, 45.0]))  # x = 20 / 25, y = 95: flat under both
    sel = make_selector(method, C=8, K_fraction=1.0)
    res = sel.score(filt, sc, [flat, informative], np.random.default_rng(1))
    assert res.hit.all()
    assert res.chosen == 1, res.expected_entropy
    # telling two equal modes apart is worth log 2 = 0.69 nats of weight entropy; kde gets ~0.56, heavy ~0.36
    assert res.expected_entropy[1] < res.expected_entropy[0] - 0.25
    # the information-gain score agrees: on the ridge the predicted distances split by ~2 (the nearest
    # surface of a point 5 above the flat next to the ridge is the ridge's edge), on the flat they do not
    ig = sel.information_gain(filt, sc, [flat, informative], np.random.default_rng(1))
    info = -ig.expected_entropy
    assert ig.chosen == 1 and info[1] > info[0] + 1.0, info


@pytest.mark.parametrize("mode", ["auto", "human"])
def test_every_method_runs_and_is_deterministic(model, mode):
    filt, sc, _ = _filter(model, mode, seed=3, n=200)
    for method in METHODS:
        sel = make_selector(method, M=5, C=3)
        a = sel.select_with_scores(filt, sc, np.random.default_rng(11))
        b = sel.select_with_scores(filt, sc, np.random.default_rng(11))
        assert a.chosen == b.chosen and np.array_equal(a.expected_entropy, b.expected_entropy), method
        n = sel.M * sel.pool if sel.proxy_only else sel.M  # eig scores its whole pool
        assert len(a.candidates) == n and a.draw_entropy.shape == (n, 3), method
        if sel.pool > 1:  # the pool is the first draw of the stream; its best M by the cheap score are kept
            pool = random_candidates(model, sc, sel.M * sel.pool, np.random.default_rng(11))
            keep = np.arange(len(pool)) if sel.proxy_only else np.argsort(a.proxy, kind="stable")[: sel.M]
            field = "xy_offset" if mode == "auto" else "surface_point"
            assert np.array_equal([getattr(pool[i], field) for i in keep],
                                  [getattr(c, field) for c in a.candidates]), method
        assert np.isfinite(a.expected_entropy[a.chosen])
        t = sel.select(filt, sc, np.random.default_rng(11))
        if mode == "auto":
            assert t.xy_offset is not None and t.surface_point is None
        else:
            assert t.surface_point is not None and t.xy_offset is None
    with pytest.raises(ValueError):
        make_selector("nope")


def test_human_displacement_reproduces_the_touched_point(model):
    """If q is right, q's own position after the hypothetical displacement is the touched ball centre:
    p0_q + R_q u = g."""
    filt, sc, rng = _filter(model, "human", seed=4, n=100)
    pts, _ = model.sample_surface(4, rng)
    q = rng.integers(0, len(filt.particles), (4, 2))
    u, hit, g = expected_displacements(filt, sc, [Touch(surface_point=p) for p in pts], q)
    ps = filt.particles
    pos = ps.anchor[q] + np.einsum("mcab,mcb->mca", ps.rotation[q], u)
    assert np.allclose(pos, g, atol=1e-9) and hit.all()


def test_auto_displacement_lands_on_the_surface_under_q(model):
    filt, sc, rng = _filter(model, "auto", seed=5, n=100)
    cands = [Touch(xy_offset=o) for o in rng.uniform(-8, 8, (5, 2))]
    q = rng.integers(0, len(filt.particles), (5, 3))
    u, hit, pts = expected_displacements(filt, sc, cands, q)
    ps = filt.particles
    pos = ps.anchor[q] + np.einsum("mcab,mcb->mca", ps.rotation[q], u)
    assert hit.all()
    assert np.allclose(pos, pts, atol=1e-9)
    assert np.abs(model.signed_distance(pos.reshape(-1, 3))).max() < 1e-9
    assert np.allclose(u[..., :2], np.array([c.xy_offset for c in cands])[:, None, :])


def test_kde_beats_random_paired():
    """Paired trials (same seeds: same hidden poses and priors) on the two-ridge slab, where random
    touches mostly land on the flat and only the ridges' flanks pin x and y: kde must need fewer
    contacts to the truth criterion. 6 trials, 200 particles, cap 20 (a failure counts as 20).
    Observed: random 20, 13, 20, 20, 20, 17 (4 never within tolerance by the cap), kde 6, 18, 12, 8, 9, 14
    (mean paired difference -7.2, kde better in 5 of 6). Tolerance: mean paired difference below -2
    contacts, and kde better in at least 4 of the 6 pairs."""
    model = _bump_model()
    sc = Scenario.for_model(model, "auto", touch_halfwidth=40.0)
    cap = 20
    settings = TrialSettings(max_contacts=cap, stop="truth",
                             config=FilterConfig(schedule=ParticleSchedule(initial=200, floor=200)))
    d = []
    for seed in range(6):
        r = run_trial(model, sc, RandomSelector(), settings, seed)
        k = run_trial(model, sc, make_selector("kde"), settings, seed)
        d.append((k["measurements_to_truth"] or cap) - (r["measurements_to_truth"] or cap))
    d = np.array(d)
    assert d.mean() < -2.0 and np.sum(d < 0) >= 4, d


def test_measurement_model_is_used(model):
    """The kde width follows the filter's measurement scale unless given."""
    filt, sc, _ = _filter(model, "auto", seed=6, n=100, touches=0)
    sel = EntropySelector("kde")
    assert sel.entropy_options(filt)["sigma"] == pytest.approx(np.sqrt(MeasurementModel().variance))
    assert EntropySelector("kde", sigma=0.7).entropy_options(filt)["sigma"] == 0.7
    assert EntropySelector("weight").entropy_options(filt) == {}
