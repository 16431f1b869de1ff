"""The filter's posterior against a brute-force posterior, the stopping rule against closed forms, and
registration-level behaviour (outliers, calibration) over fixed seeds."""

from __future__ import annotations

import numpy as np
import pytest
from test_filter import heightfield_solid
from touchreg.core.estimate import (
    contact_residuals,
    estimate_pose,
    posterior_samples,
    reference_in_robot,
    true_errors,
    uncertainty,
)
from touchreg.core.filter import FilterConfig, MeasurementModel
from touchreg.core.geometry import MeshModel
from touchreg.core.prior import auto_prior, initialize, sample_region
from touchreg.core.rotations import exp_so3, log_so3
from touchreg.core.simulation import RandomSelector, Scenario, TrialSettings, draw_world, run_trial, summarize


@pytest.fixture(scope="module")
def model() -> MeshModel:
    return MeshModel(heightfield_solid(11, 10.0, seed=1))


def _log_lik(model, meas, anchor, R, U):
    """Exact robust log-likelihood of all contacts for many poses (no linearization)."""
    total = np.zeros(len(anchor))
    var = meas.variance
    for u in U:
        d = model.query(anchor + R @ u).distance
        log_in = np.log1p(-meas.outlier_prob) - 0.5 * (np.log(2 * np.pi * var) + d * d / var)
        total += np.logaddexp(log_in, meas.log_outlier_density)
    return total


def test_posterior_matches_brute_force_importance_sampling(model):
    """Six contacts, a +-2 unit / 3 deg prior: the filter's posterior of (reference point, rotation)
    has the mean and spread of an exact importance-sampling posterior over 300 000 prior draws
    (tolerance: means within 0.5 posterior std, stds within a factor 1.35). Measured when written:
    reference point within 0.03 std and std ratios 1.02-1.06; rotation within 0.4 std (yaw, which
    the contacts barely constrain: its likelihood spans several facets and the per-particle Gaussian
    is a Laplace approximation of it) and std ratios 0.87-1.04."""
    rng = np.random.default_rng(2)
    std_deg = 3.0
    prior = auto_prior((50.0, 50.0), halfwidth=2.0, std_deg=std_deg)
    R_true = exp_so3(rng.normal(0, np.radians(2.0), 3))
    q = model.raycast(np.array([[50.5, 49.0, 30.0]]), np.array([[0.0, 0.0, -1.0]]))
    p0_true = q.points[0]
    c0_true = np.array([10.0, -20.0, 5.0])
    b_true = p0_true - R_true @ c0_true
    contacts = [c0_true + rng.normal(0, 0.1, 3)]
    for xy in [(-30, -25), (28, -20), (25, 30), (-25, 28), (0, 35), (35, 5)]:
        o = R_true @ np.array([c0_true[0] + xy[0], c0_true[1] + xy[1], c0_true[2] + 40]) + b_true
        hit = model.raycast(o[None], (R_true @ np.array([0, 0, -1.0]))[None])
        contacts.append((hit.points[0] - b_true) @ R_true + rng.normal(0, 0.1, 3))

    meas = MeasurementModel()
    filt = initialize(model, prior, contacts[0], FilterConfig(), np.random.default_rng(5))
    for c in contacts[1:]:
        filt.update(c)
    R_f, b_f = posterior_samples(filt, 20000, np.random.default_rng(1))
    ref = model.reference_point
    f_ref = reference_in_robot(R_f, b_f, ref)
    R_mean = estimate_pose(filt).rotation
    f_rot = log_so3(R_f @ R_mean.T)

    n = 300_000
    brng = np.random.default_rng(9)
    pts, faces = sample_region(model, prior, n, brng)
    anchor = pts + model.face_normals[faces] * (np.sqrt(meas.variance) * brng.standard_normal(n))[:, None]
    R = exp_so3(brng.normal(0, np.radians(std_deg), (n, 3)))
    U = np.asarray(contacts[1:]) - contacts[0]
    logw = _log_lik(model, meas, anchor, R, U)
    w = np.exp(logw - logw.max())
    w /= w.sum()
    ess = 1.0 / np.sum(w * w)
    assert ess > 200, f"brute-force posterior too degenerate (ESS {ess:.0f})"
    b_ref = reference_in_robot(R, anchor - R @ contacts[0], ref)
    b_rot = log_so3(R @ R_mean.T)

    for f_x, b_x in [(f_ref, b_ref), (f_rot, b_rot)]:
        b_mean = w @ b_x
        b_std = np.sqrt(w @ (b_x - b_mean) ** 2)
        f_mean, f_std = f_x.mean(0), f_x.std(0)
        assert np.all(np.abs(f_mean - b_mean) < 0.5 * b_std + 1e-4), (f_mean, b_mean, b_std)
        assert np.all((f_std / b_std > 1 / 1.35) & (f_std / b_std < 1.35)), (f_std, b_std)


def test_stopping_rule_probability_matches_chi_distribution(model):
    """All particles at the reference point (no translation error), rotation std 0.5 deg per axis: the
    probability that the rotation error is within 1 deg is the chi(3) CDF at 2 = 0.7385."""
    from scipy.stats import chi

    prior = auto_prior((50.0, 50.0), halfwidth=1.0, std_deg=0.5)
    filt = initialize(model, prior, np.zeros(3), FilterConfig(), np.random.default_rng(0), n=500)
    filt.particles.anchor[:] = model.reference_point
    filt.particles.rotation[:] = np.eye(3)
    est = estimate_pose(filt)
    # The anchors now sit inside the part, off the first contact's plane: the consistency test (one
    # outlier in one contact) is not what this tests, so it is switched off.
    unc = uncertainty(filt, est, 1.0, 1.0, n_samples=40000, consistency_alpha=0.0)
    assert abs(unc.p_within - chi.cdf(2.0, 3)) < 0.01
    assert abs(unc.rotation_95_deg - 0.5 * chi.ppf(0.95, 3)) < 0.02
    assert not unc.converged
    # Loosening the tolerance to 1.5 deg: chi(3) CDF at 3 = 0.97 >= 0.95, converged.
    assert uncertainty(filt, est, 1.0, 1.5, n_samples=40000, consistency_alpha=0.0).converged


def test_pose_estimate_transforms_are_consistent(model):
    rng = np.random.default_rng(3)
    sc = Scenario.for_model(model, "auto")
    world, prior, c0 = draw_world(model, sc, rng)
    filt = initialize(model, prior, c0, FilterConfig(), rng)
    est = estimate_pose(filt)
    p = rng.normal(size=(5, 3)) * 20
    assert np.allclose(est.to_object(est.to_robot(p)), p)
    T = est.T_robot_object
    assert np.allclose((np.c_[p, np.ones(5)] @ T.T)[:, :3], est.to_robot(p))
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3))


@pytest.mark.parametrize("bad_index", [6, 12])
def test_outlier_contact_is_flagged_and_does_not_stop_convergence(model, bad_index):
    """One contact 5 units off the surface (the probe stopped on a fixture) among random touches.
    Early (contact 6, posterior still ~20 units wide) the filter cannot yet tell it from a pose
    hypothesis and follows it for a while (seen: rejected after ~10 more contacts); later it is
    recognized at once. Either way the filter declares convergence within 60 contacts (random touches
    alone declare after ~30 on this part), correctly, with the touch flagged."""
    rng = np.random.default_rng(21)
    sc = Scenario.for_model(model, "auto")
    world, prior, c0 = draw_world(model, sc, rng)
    filt = initialize(model, prior, c0, FilterConfig(), rng)
    sel = RandomSelector()
    while True:
        est = estimate_pose(filt)
        if (filt.n_contacts > bad_index and uncertainty(filt, est).converged) or filt.n_contacts >= 60:
            break
        c = world.touch(sel.select(filt, sc, rng))
        if c is None:
            continue
        if filt.n_contacts == bad_index:
            c = c + np.array([0.0, 0.0, 5.0])  # the probe stopped 5 units early, above the part
        filt.update(c)
    assert uncertainty(filt, est).converged, filt.n_contacts
    et, er = true_errors(est, world.truth.R, world.truth.b, model.reference_point)
    assert et < 1.0 and er < 1.0
    res = contact_residuals(filt, est)
    assert res.outlier[bad_index]
    assert abs(res.distance[bad_index]) > 3.0
    assert res.outlier.sum() == 1
    # Early on (contact 6) the broad posterior could still explain the touch, but the batch
    # re-linearization now gives it (almost) no weight in every particle's rotation.
    w = filt.particles.weights
    var = filt.config.measurement.variance
    assert w @ (var / filt.particles.noise[:, bad_index]) < 0.01
    assert w @ (var / np.delete(filt.particles.noise, bad_index, axis=1)).min(axis=1) > 0.5


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["auto", "human"])
def test_declared_convergence_is_calibrated_on_fixed_seeds(model, mode):
    """Statistical claim over 12 fixed seeds per mode (object A-like part, random touches): every trial
    reaches the truth criterion and at most one declaration is false (the claim is <= 5% in the long
    run; 1/12 is the tolerance for this sample)."""
    sc = Scenario.for_model(model, mode)
    trials = [run_trial(model, sc, RandomSelector(), TrialSettings(max_contacts=60), seed=s) for s in range(12)]
    s = summarize(trials, 60)
    assert s["declared_rate"] == 1.0
    assert sum(t["false_convergence"] for t in trials) <= 1
    assert s["success_rate"] >= 11 / 12
    assert s["median_translation_error"] < 0.5 and s["median_rotation_error_deg"] < 0.5


def test_compiled_mode_kernel_equals_its_numpy_form(model):
    """``estimate_pose``'s kernel between its candidate centres and the particles (``_filter_kernels.mode_kernel``)
    equals its numpy form bit for bit, on filter states before and after the posterior concentrates, and the
    estimate's centre is the one the numpy density picks."""
    from scipy.spatial.transform import Rotation
    from touchreg.core._filter_kernels import mode_kernel

    sc = Scenario.for_model(model, "auto")
    for seed in (1, 2):
        rng = np.random.default_rng(seed)
        world, prior, c0 = draw_world(model, sc, rng)
        filt = initialize(model, prior, c0, FilterConfig(), rng)
        for _ in range(8):
            c = world.touch(RandomSelector().select(filt, sc, rng))
            if c is not None:
                filt.update(c)
            ps, w = filt.particles, filt.particles.weights
            refs = reference_in_robot(ps.rotation, ps.translations(filt.c0), model.reference_point)
            quats = Rotation.from_matrix(ps.rotation).as_quat()
            top = np.argsort(w)[::-1][:64]
            bw_t, bw_r = 2.0, np.radians(2.0)
            sq = np.einsum("ja,ja->j", refs, refs)
            d2 = np.maximum(sq[top, None] + sq[None, :] - 2.0 * refs[top] @ refs.T, 0.0)
            a2 = 4.0 * np.maximum(1.0 - (quats[top] @ quats.T) ** 2, 0.0)
            numpy_form = np.exp(np.maximum(-0.5 * d2 / bw_t**2 - 0.5 * a2 / bw_r**2, -60.0))
            compiled = mode_kernel(sq, top, refs[top] @ refs.T, quats[top] @ quats.T, bw_t**2, bw_r**2)
            assert np.array_equal(compiled, numpy_form)
            est = estimate_pose(filt)
            c_hat = top[int(np.argmax(numpy_form @ w))]
            assert np.linalg.norm(refs[c_hat] - est.reference_robot) <= 3 * bw_t
