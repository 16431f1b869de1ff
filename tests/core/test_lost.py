"""A filter that lost the true mode must not declare convergence (never confidently wrong:
docs/design.md, "Stopping rule").

A particle set that resampled onto a wrong mode can stay confident by explaining every contradicting
contact with the outlier term of the measurement model. Under the model the number of such contacts is
``~ Binomial(T, eps)``: the stopping rule refuses to declare while the posterior's count is improbable
(:meth:`RBPF.consistency`), and the filter re-runs itself from its prior when it finds itself lost
(:meth:`RBPF.restart`)."""

from __future__ import annotations

from math import comb

import numpy as np
import pytest
from test_filter import heightfield_solid
from touchreg.core import objects
from touchreg.core.estimate import contact_residuals, estimate_pose, true_errors, uncertainty
from touchreg.core.filter import FilterConfig, MeasurementModel, inlier_responsibility, outlier_count_pvalue
from touchreg.core.geometry import MeshModel
from touchreg.core.prior import initialize
from touchreg.core.rotations import exp_so3
from touchreg.core.simulation import (
    RandomSelector,
    Scenario,
    TrialSettings,
    draw_world,
    random_candidates,
    run_trial,
)


@pytest.fixture(scope="module")
def model() -> MeshModel:
    return MeshModel(heightfield_solid(11, 10.0, seed=1))


@pytest.fixture(scope="module")
def converged(model):
    """A registration with random touches run until the stopping rule declares, correctly."""
    rng = np.random.default_rng(21)
    sc = Scenario.for_model(model, "auto")
    world, prior, c0 = draw_world(model, sc, rng)
    filt = initialize(model, prior, c0, FilterConfig(), rng)
    sel = RandomSelector()
    while not uncertainty(filt, estimate_pose(filt)).converged and filt.n_contacts < 60:
        c = world.touch(sel.select(filt, sc, rng))
        if c is not None:
            filt.update(c)
    est = estimate_pose(filt)
    assert uncertainty(filt, est).converged
    et, er = true_errors(est, world.truth.R, world.truth.b, model.reference_point)
    assert et < 1.0 and er < 1.0
    return filt, world, sc


def _true_touches(world, sc, rng, n: int) -> list[np.ndarray]:
    """``n`` random automatic touches of the true object (misses skipped)."""
    out = []
    while len(out) < n:
        c = world.touch(random_candidates(world.model, sc, 1, rng)[0])
        if c is not None:
            out.append(c)
    return out


def test_outlier_count_pvalue_is_the_binomial_tail():
    eps = MeasurementModel().outlier_prob
    for k, T in [(0, 10), (1, 3), (2, 18), (3, 24), (3, 41), (5, 100)]:
        direct = sum(comb(T, i) * eps**i * (1 - eps) ** (T - i) for i in range(k, T + 1))
        assert outlier_count_pvalue(k, T, eps) == pytest.approx(direct, rel=1e-9)
    # The levels the stopping rule's docstring quotes (alpha = 0.05).
    assert outlier_count_pvalue(1, 3, eps) > 0.05
    assert outlier_count_pvalue(2, 18, eps) < 0.05 < outlier_count_pvalue(2, 19, eps)
    assert outlier_count_pvalue(3, 41, eps) < 0.05 < outlier_count_pvalue(3, 42, eps)


def test_outlier_probabilities_match_exact_residuals(converged, model):
    """The posterior outlier probability of each contact from the stored planes and the rank-one downdate
    equals a brute-force leave-one-out computation from exact closest-point residuals: per particle and
    contact, the rotation information without the contact (``inv(Sigma) - h h^T / N``), the cavity mean it
    implies at the fitted rotation, the residual predicted there and its variance ``R + h Sigma_-t h^T``
    (tolerance 1e-3: planes are re-queried once a point moves by one noise sigma, so the linearized residual
    is off by at most ~curvature x sigma^2)."""
    filt = converged[0]
    ps = filt.particles
    R = filt.config.measurement.variance
    x = ps.anchor[:, None, :] + filt.displacements[None] @ np.swapaxes(ps.rotation, 1, 2)
    q = model.query(x.reshape(-1, 3))
    d = q.distance.reshape(x.shape[:2])
    v = filt.displacements[None] @ np.swapaxes(ps.rotation, 1, 2)  # (J,T,3) R_bar u_t
    h = np.cross(v, ps.plane_n)
    resp = np.empty_like(d)
    for j in range(len(ps)):
        info = np.linalg.inv(ps.cov[j])
        for t in range(filt.n_contacts):
            cav = np.linalg.inv(info - np.outer(h[j, t], h[j, t]) / ps.noise[j, t])
            m = cav @ h[j, t] * d[j, t] / ps.noise[j, t]
            resp[j, t] = inlier_responsibility(d[j, t] + h[j, t] @ m, filt.config.measurement,
                                               R + h[j, t] @ cav @ h[j, t])
    exact = 1.0 - ps.weights @ resp
    np.testing.assert_allclose(filt.outlier_probabilities(), exact, atol=1e-3)
    assert filt.consistency() == (0, 1.0)


def test_compiled_outlier_probabilities_equal_the_numpy_form(converged):
    """The compiled leave-one-out pass (one thread and two) gives the numpy form's probabilities to round-off, on
    the converged filter and with two contacts lifted off the surface (outliers: probabilities near 1)."""
    import numba
    from reference_filter import outlier_probabilities_reference

    lifted, _ = _with_outliers(converged, [3.0, 6.0], recover=False)
    for filt in (converged[0], lifted):
        ref = outlier_probabilities_reference(filt)
        for threads in (1, min(2, numba.config.NUMBA_NUM_THREADS)):
            before = numba.get_num_threads()
            numba.set_num_threads(threads)
            try:
                got = filt.outlier_probabilities()
            finally:
                numba.set_num_threads(before)
            np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-13)
    assert np.sum(outlier_probabilities_reference(lifted) > 0.5) == 2


def _with_outliers(converged, offsets: list[float], recover: bool):
    """The converged filter plus one true touch per offset, moved that far up (off the surface)."""
    filt0, world, sc = converged
    filt = filt0.snapshot()
    filt.recover = recover
    touches = _true_touches(world, sc, np.random.default_rng(5), len(offsets))
    for c, dz in zip(touches, offsets, strict=True):
        filt.update(c + np.array([0.0, 0.0, dz]))
    return filt, world


def test_one_outlier_still_allows_declaration(converged, model):
    filt, world = _with_outliers(converged, [5.0], recover=True)
    est = estimate_pose(filt)
    unc = uncertainty(filt, est)
    assert unc.n_outliers == 1 and unc.consistent and unc.converged
    assert contact_residuals(filt, est).outlier.sum() == 1
    assert not any(h.restarted for h in filt.history)


@pytest.mark.parametrize("recover", [False, True])
def test_three_outliers_block_declaration(converged, model, recover):
    """A posterior that explains 3 of ~30 contacts with the outlier term (P = 0.03 under the model) is
    not declared, although without recovery it is as concentrated as before (p_within >= 0.95: only the
    consistency test blocks it). With recovery on, the restart cannot explain them either (they are
    3-6 units off any pose that fits the rest) and the merged posterior still calls them outliers."""
    filt, world = _with_outliers(converged, [3.0, 4.0, 6.0], recover=recover)
    unc = uncertainty(filt, estimate_pose(filt))
    assert filt.n_contacts <= 41  # the binomial test rejects 3 outliers up to 41 contacts
    if not recover:
        assert unc.p_within >= 0.95
    assert unc.n_outliers == 3 and not unc.consistent and not unc.converged
    assert (filt.restarts > 0) == recover


def test_lost_filter_restarts_and_finds_the_true_pose(converged, model):
    """Move every particle's anchor 8 units along x (a wrong mode: the rotations re-fit to it, the MH
    moves are local) and keep touching: the contacts it cannot explain are flagged, the stopping rule
    refuses, and the restart from the prior recovers the true pose. Without recovery the filter stays
    lost and never declares."""
    filt0, world, sc = converged
    touches = _true_touches(world, sc, np.random.default_rng(8), 12)
    results = {}
    for recover in (False, True):
        filt = filt0.snapshot()
        filt.recover = recover
        filt.particles.anchor[:, 0] += 8.0
        filt.particles.rotation = exp_so3(np.array([0.0, 0.0, np.radians(2.0)])) @ filt.particles.rotation
        declared = None
        for c in touches:
            filt.update(c)
            est = estimate_pose(filt)
            if uncertainty(filt, est).converged:
                declared = true_errors(est, world.truth.R, world.truth.b, model.reference_point)
                break
        results[recover] = (filt, declared)
    lost, declared = results[False]
    assert declared is None or (declared[0] <= 1.0 and declared[1] <= 1.0)
    assert not uncertainty(lost, estimate_pose(lost)).consistent and lost.restarts == 0
    filt, declared = results[True]
    assert filt.restarts >= 1 and any(h.restarted for h in filt.history)
    assert declared is not None and declared[0] <= 1.0 and declared[1] <= 1.0, declared


def object_a(mode: str) -> tuple[MeshModel, Scenario]:
    """Object A as ``core.objects`` builds it, with its prior centre and touchable faces, in ``mode``."""
    mesh = objects.make_object("A")
    model = MeshModel(mesh)
    spec = objects.OBJECTS["A"]
    return model, Scenario.for_model(model, mode, center_xy=spec.prior_centre,
                                     auto_faces=objects.accessible_faces(mesh, "automatic"),
                                     human_faces=spec.accessible(mesh, "human"))


def test_seed_that_converged_falsely_on_object_a():
    """Object A, automatic mode, weight-targeted selection, trial seed 2296626681 (trial 12 of
    ``touchreg simulate --seed 0``): the filter lost the true mode by contact 12 and declared at
    contact 24 with 16 units / 6 deg of error, 8 contacts explained as outliers (after the fix:
    restart at contact 13, declared correctly at 17). Here the mesh is built by ``core.objects``
    rather than read from the shipped STL, which changes the trajectory but not the story: before
    the fix it declared at contact 19 with 34 units / 22 deg of error; after it, correctly at 16."""
    from touchreg.core.selection import make_selector

    model, sc = object_a("auto")
    rec = run_trial(model, sc, make_selector("weight-targeted"), TrialSettings(max_contacts=40), 2296626681)
    assert not rec["false_convergence"], (rec["declared_translation_error"], rec["declared_rotation_error_deg"])
    assert rec["declared"] and rec["success"]


def test_healthy_registrations_do_not_warn_early():
    """Object A, human mode, weight-targeted, simulated contacts with no outliers: over the first 4 contacts of
    12 registrations the posterior fails the outlier-consistency test (the app's "locked onto a wrong pose"
    warning) at most once in all. Scoring each contact at the fitted rotation with the measurement noise alone
    (before the leave-one-out predictive of :meth:`RBPF.outlier_probabilities`), a healthy contact's outlier
    probability was 0.5-0.9 at the 2nd and 3rd contacts, and 10 of 20 such registrations (seeds 1000-1019)
    failed the test at the 3rd."""
    from touchreg.core.selection import make_selector

    model, sc = object_a("human")
    sel = make_selector("weight-targeted")
    warned = []
    for seed in range(12):
        rng = np.random.default_rng(1000 + seed)
        world, prior, c0 = draw_world(model, sc, rng)
        filt = initialize(model, prior, c0, FilterConfig(), rng, first_approach=world.first_approach)
        while filt.n_contacts < 4:
            touch = sel.select(filt, sc, rng)
            c = world.touch(touch)
            if c is None:
                continue
            filt.update(c, world.approach(touch))
            if not filt.is_consistent():
                warned.append((seed, filt.n_contacts, filt.consistency()))
    assert len(warned) <= 1, warned


def test_the_fit_test_is_the_chi_square_tail_of_the_inlier_residuals(converged, model):
    """``fit_test`` against an independent computation: the residuals from trimesh's signed distance (not the
    model's query) and the chi-square tail as the regularized upper incomplete gamma ``Q(k/2, X/2)``."""
    import trimesh
    from scipy.special import gammaincc
    from touchreg.core.estimate import fit_test

    filt, world = _with_outliers(converged, [0.8, -0.8, 0.8, -0.8], recover=False)
    est = estimate_pose(filt)
    p, rms = fit_test(filt, est)
    mesh = trimesh.Trimesh(model.vertices, model.faces)
    r = -trimesh.proximity.signed_distance(mesh, est.to_object(np.asarray(filt.contacts)))  # (+ inside there)
    sigma = np.sqrt(filt.config.measurement.variance)
    r = r[np.abs(r) <= 4.0 * sigma]
    assert len(r) == filt.n_contacts  # every residual an inlier here
    assert rms == pytest.approx(np.sqrt(np.mean(r**2)), rel=1e-6)
    assert p == pytest.approx(gammaincc((len(r) - 6) / 2.0, np.sum((r / sigma) ** 2) / 2.0), rel=1e-5)


def test_contacts_that_all_fit_a_little_worse_than_the_noise_block_declaration(converged, model):
    """Sixteen more true touches, each 1.0 (3.2 model sigmas) off the surface, up or down: none is an outlier, but
    together their chi-square is far past what the model's noise allows, so the stopping rule does not declare
    (the Table I re-run's false declaration: a wrong pose fitting 42 descents at 0.52 rms, p = 7e-10). The same
    registration without them passes the test with room to spare."""
    filt0, _, _ = converged
    healthy = uncertainty(filt0, estimate_pose(filt0))
    assert healthy.fit_ok and healthy.fit_p_value > 0.5 and healthy.converged
    filt, world = _with_outliers(converged, [1.0, -1.0] * 8, recover=False)
    unc = uncertainty(filt, estimate_pose(filt))
    assert filt.is_consistent()  # the outlier-count test alone would let it declare
    assert not unc.fit_ok and unc.fit_p_value < 1e-3 and unc.consistent and not unc.converged
    assert unc.p_within >= 0.95 and unc.fit_blocks  # (it would have declared: the app says why it does not)
    assert unc.fit_rms > 2.0 * np.sqrt(np.mean(contact_residuals(filt0, estimate_pose(filt0)).distance ** 2))
    off = filt.snapshot()
    off.config = type(off.config)(**{**off.config.__dict__, "fit_alpha": 0.0})
    assert uncertainty(off, estimate_pose(off)).fit_ok  # fit_alpha 0: the test is off
