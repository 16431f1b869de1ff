"""The stopping rule's noise from the residuals (:class:`touchreg.core.noise.ResidualNoise`, docs/design.md,
"Stopping rule: the noise from the residuals"), against independent computations: the joint posterior of a linear
problem integrated on a grid, the scaled-inverse-chi-square quantiles, and the filter's own rule."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats
from test_lost import _with_outliers, converged, model  # noqa: F401 (fixtures)
from touchreg.core.estimate import estimate_pose, inlier_residuals, uncertainty
from touchreg.core.filter import FilterConfig
from touchreg.core.noise import ResidualNoise, residual_noise


def _grid_posterior_within(y, h, sigma_m, prior_dof, tols) -> list[float]:
    """``P(|theta - theta_hat| <= tol | y)`` for ``y_t = h_t theta + e_t``, ``e_t ~ N(0, sigma^2)``, a flat prior on
    ``theta`` and ``sigma^2 ~ Scaled-Inv-chi2(prior_dof, sigma_m^2)``: the joint density integrated by the
    trapezoid rule on a grid over ``(theta, log sigma^2)`` (every tolerance a grid point), no conjugacy used."""
    unit = sigma_m / np.sqrt(h @ h)
    theta_hat = float(h @ y / (h @ h))
    u = np.linspace(-40.0, 40.0, 8001)  # theta = theta_hat + u unit; step 0.01
    theta = theta_hat + u * unit
    log_v = np.linspace(np.log(sigma_m**2) - 12.0, np.log(sigma_m**2) + 8.0, 2001)
    v = np.exp(log_v)
    ss = np.sum((y[None, :] - theta[:, None] * h[None, :]) ** 2, axis=1)  # (theta,)
    prior = stats.invgamma(prior_dof / 2.0, scale=prior_dof * sigma_m**2 / 2.0)  # the scaled inverse chi-square
    log_prior = prior.logpdf(v) + log_v  # (its density in log sigma^2)
    log_joint = -0.5 * len(y) * log_v[None, :] - 0.5 * ss[:, None] / v[None, :] + log_prior[None, :]
    marginal = np.trapezoid(np.exp(log_joint - log_joint.max()), log_v, axis=1)  # (theta,)
    total = np.trapezoid(marginal, u)
    out = []
    for tol in tols:
        inside = np.abs(u) <= tol + 1e-9
        out.append(float(np.trapezoid(marginal[inside], u[inside]) / total))
    return out


@pytest.mark.parametrize("true_sigma, n", [(0.1, 8), (0.1, 20), (0.6, 12), (0.32, 7)])
def test_the_scaled_fixed_model_posterior_is_the_noise_marginal_posterior(true_sigma, n):
    """A linear problem with one parameter: the fixed model's posterior at ``sigma_m`` (a normal), each draw scaled
    by :meth:`ResidualNoise.draw_ratio`, gives the same probability of lying within a tolerance as the joint
    posterior over the parameter and the noise integrated on a grid, with contacts cleaner than the model, noisier,
    as noisy, and few."""
    rng = np.random.default_rng(int(true_sigma * 1000) + n)
    sigma_m, prior_dof = 0.32, 2.0
    h = rng.uniform(0.5, 1.5, n)
    y = h * 0.7 + rng.normal(0.0, true_sigma, n)
    theta_hat = h @ y / (h @ h)
    r = y - h * theta_hat
    noise = residual_noise(r, sigma_m, prior_dof, n_params=1)
    assert noise.dof == prior_dof + n - 1
    draws = 400_000
    fixed = rng.normal(0.0, sigma_m / np.sqrt(h @ h), draws)  # the posterior at the model's noise, about theta_hat
    scaled = fixed * noise.draw_ratio(draws, rng)
    tols = (0.5, 1.0, 2.0)  # in units of the fixed model's posterior std
    for tol, p_grid in zip(tols, _grid_posterior_within(y, h, sigma_m, prior_dof, tols), strict=True):
        p_mc = float(np.mean(np.abs(scaled) <= tol * sigma_m / np.sqrt(h @ h)))
        assert p_mc == pytest.approx(p_grid, abs=4.0 * np.sqrt(p_grid * (1 - p_grid) / draws))


def test_the_noise_posterior_quantiles_and_limits():
    """``quantile`` against the draws and scipy's inverse gamma; the prior alone with no more residuals than
    parameters; bad input refused."""
    rng = np.random.default_rng(3)
    noise = residual_noise(rng.normal(0, 0.1, 15), 0.32, 2.0)
    s = noise.draw_ratio(200_000, rng) * noise.model_sigma
    ref = stats.invgamma(noise.dof / 2.0, scale=noise.dof * noise.scale**2 / 2.0)
    for q in (0.05, 0.5, 0.95):
        assert noise.quantile(q) == pytest.approx(np.sqrt(ref.ppf(q)), rel=1e-9)
        assert np.quantile(s, q) == pytest.approx(noise.quantile(q), rel=0.01)
    prior_only = residual_noise([0.05, -0.02, 0.01], 0.32, 2.0)
    assert prior_only == ResidualNoise(2.0, 0.32, 0.32, 2.0, 3, 0.32)
    for bad in (dict(residuals=[np.nan]), dict(model_sigma=0.0), dict(prior_dof=0.0), dict(prior_dof=np.inf),
                dict(working_sigma=-1.0)):
        args = {"residuals": [0.1] * 8, "model_sigma": 0.32, "prior_dof": 2.0, **bad}
        with pytest.raises(ValueError):
            residual_noise(**args)


def _scaled(filt, dof=2.0, min_ratio=None, cap=None, rms_ratio=None):
    out = filt.snapshot()
    floor = {} if min_ratio is None else {"residual_noise_min_ratio": min_ratio}
    floor |= {} if cap is None else {"residual_noise_clean_max_ratio": cap}
    floor |= {} if rms_ratio is None else {"residual_noise_clean_rms_ratio": rms_ratio}
    out.config = FilterConfig(**{**filt.config.__dict__, "residual_noise_dof": dof, **floor})
    return out


def test_while_the_residuals_read_cleaner_the_rule_widens_the_filters_posterior_at_most_to_its_cap(
        converged, model):  # noqa: F811
    """``FilterConfig.residual_noise_clean_max_ratio``: while the residuals' posterior scale ``s`` lies below the
    working noise, each draw's factor ``sigma / sigma_w`` is at most the cap, so every draw's errors are at most the
    cap times the fixed rule's (the same posterior samples): its 95% bounds at most the cap times the fixed rule's,
    its probability within tolerance at least the fixed rule's at the tolerances over the cap. A cap at the floor
    (0.5) is the fixed rule at twice the tolerances, exactly. With ``residual_noise_clean_rms_ratio`` the cap binds
    only while the residuals' own rms lies below that fraction of the working noise too. Residuals noisier than the
    working noise: the cap changes nothing."""
    filt, _, _ = converged
    est = estimate_pose(filt)
    fixed = uncertainty(filt, est)
    free, capped = uncertainty(_scaled(filt, cap=0.0), est), uncertainty(_scaled(filt), est)
    assert capped.residual_noise.scale < capped.residual_noise.working_sigma
    assert filt.config.residual_noise_clean_max_ratio == 1.0  # (the default: _scaled(filt) is capped at 1)
    assert capped.translation_95 <= fixed.translation_95 and capped.rotation_95_deg <= fixed.rotation_95_deg
    assert capped.p_within >= max(fixed.p_within, free.p_within)
    for cap in (0.9, 0.7):
        u = uncertainty(_scaled(filt, cap=cap), est)
        assert u.translation_95 <= cap * fixed.translation_95 + 1e-12
        assert u.rotation_95_deg <= cap * fixed.rotation_95_deg + 1e-12
        assert u.p_within >= uncertainty(filt, est, 1.0 / cap, 1.0 / cap).p_within
    at_floor = uncertainty(_scaled(filt, min_ratio=0.5, cap=0.5), est)
    assert at_floor.p_within == uncertainty(filt, est, 2.0, 2.0).p_within
    assert at_floor.translation_95 == pytest.approx(0.5 * fixed.translation_95, rel=1e-12)

    # FilterConfig.residual_noise_clean_rms_ratio: the cap binds only while the residuals' own rms over their n - 6
    # degrees of freedom is below that fraction of the working noise as well. (A prior just below the working noise
    # and heavy, as a cell's can be, so that the posterior's scale lies below it and some draws above 1.)
    r = inlier_residuals(filt, est)
    own = np.sqrt(np.sum(r**2) / (len(r) - 6)) / capped.residual_noise.working_sigma
    assert 0.1 < own < 0.9

    def cell(**kw):
        out = _scaled(filt, dof=100.0, **kw)
        out.config = FilterConfig(**{**out.config.__dict__, "residual_noise_sigma": 0.3})
        return uncertainty(out, est)

    capped, free = cell(), cell(cap=0.0)
    assert capped.residual_noise.scale < capped.residual_noise.working_sigma and capped != free
    assert cell(rms_ratio=own * 1.01) == capped
    assert cell(rms_ratio=own * 0.99) == free

    noisy, _ = _with_outliers(converged, [0.8, -0.8] * 8, recover=False)
    est = estimate_pose(noisy)
    capped = uncertainty(_scaled(noisy, cap=0.7), est)
    assert capped.residual_noise.scale > capped.residual_noise.working_sigma
    assert capped == uncertainty(_scaled(noisy, cap=0.0), est)


def test_the_rule_narrows_the_filters_posterior_at_most_to_its_floor(converged, model):  # noqa: F811
    """``FilterConfig.residual_noise_min_ratio``: each draw's factor ``sigma / sigma_w`` is at least the floor. With
    the floor at 1 the clean contacts of ``test_lost``'s registration give the fixed rule, exactly; at 0.5 the rule
    lies between the fixed rule at the tolerances and at twice them (the same posterior samples), and below the
    rule without a floor."""
    filt, _, _ = converged
    est = estimate_pose(filt)
    fixed, fixed2 = uncertainty(filt, est), uncertainty(filt, est, 2.0, 2.0)
    assert uncertainty(_scaled(filt), est).residual_noise.scale < 0.5 * np.sqrt(filt.config.measurement.variance)
    one = uncertainty(_scaled(filt, min_ratio=1.0), est)
    assert (one.p_within, one.translation_95, one.rotation_95_deg) == (
        fixed.p_within, fixed.translation_95, fixed.rotation_95_deg)
    half, free = uncertainty(_scaled(filt, min_ratio=0.5), est), uncertainty(_scaled(filt, min_ratio=0.0), est)
    assert fixed.p_within < half.p_within <= fixed2.p_within
    assert half.p_within < free.p_within or free.p_within == 1.0
    assert half.translation_95 >= 0.5 * fixed.translation_95 - 1e-12 > free.translation_95


def test_the_rule_narrows_with_clean_contacts_and_widens_with_noisy_ones(converged, model):  # noqa: F811
    """The registration of ``test_lost`` (random touches, contacts of noise 0.1 against the model's 0.32): with the
    noise from its residuals the rule's posterior probability within tolerance rises; sixteen more contacts 0.8
    off the surface, up or down (none an outlier), make it fall below the fixed model's, and the noise it shows
    is that of the residuals. Off (0) is the fixed rule."""
    filt, _, _ = converged
    est = estimate_pose(filt)
    fixed = uncertainty(filt, est)
    scaled = uncertainty(_scaled(filt), est)
    assert fixed.residual_noise is None
    r = inlier_residuals(filt, est)
    assert scaled.residual_noise == residual_noise(r, np.sqrt(filt.config.measurement.variance), 2.0)
    assert scaled.residual_noise.scale < 0.6 * np.sqrt(filt.config.measurement.variance)
    assert scaled.p_within > fixed.p_within and scaled.converged
    assert scaled.translation_95 < fixed.translation_95 and scaled.rotation_95_deg < fixed.rotation_95_deg

    noisy, _ = _with_outliers(converged, [0.8, -0.8] * 8, recover=False)
    est = estimate_pose(noisy)
    fixed, scaled = uncertainty(noisy, est), uncertainty(_scaled(noisy), est)
    assert scaled.residual_noise.scale > np.sqrt(noisy.config.measurement.variance)
    assert scaled.p_within < fixed.p_within
    assert scaled.translation_95 > fixed.translation_95
    assert uncertainty(_scaled(noisy, 0.0), est) == fixed


def test_contacts_noisier_than_the_model_re_run_the_registration_at_their_noise():
    """Object A, human-guided, contacts of noise 0.6 against the model's 0.32, trial seeds 11-13: the fixed model
    declares falsely in all three (at 10-15 contacts); with the scaled noise each registration, where it would have
    declared, is re-run at the noise its residuals show (at most ``max_noise_reruns`` times; here once or twice, to
    0.43-0.54), ends above the model's noise and below twice the truth, and declares within tolerance (at 17-26).
    The re-run is the same registration from the prior: every contact, approach and miss, under the new model.
    With the cap at any rms (``residual_noise_clean_rms_ratio`` 0) seed 11 declares falsely at 9 contacts, before any
    re-run, its three residual degrees of freedom reading these contacts as cleaner than the model's noise; the
    default's rms condition (below half the working noise) leaves it uncapped (docs/results/noise.md, "The cap")."""
    from dataclasses import replace

    from test_lost import object_a
    from touchreg.core.prior import initialize, rerun
    from touchreg.core.selection import make_selector
    from touchreg.core.simulation import TrialSettings, draw_world, run_trial

    part, sc = object_a("human")
    sc = replace(sc, noise=0.6)
    sel = make_selector("weight-targeted")
    scaled_config = FilterConfig(residual_noise_dof=2.0)
    for seed in (11, 12, 13):
        fixed = run_trial(part, sc, sel, TrialSettings(max_contacts=40), seed)
        scaled = run_trial(part, sc, sel, TrialSettings(max_contacts=40, config=scaled_config), seed)
        assert fixed["declared"] and fixed["false_convergence"], seed
        assert 1 <= len(scaled["noise_reruns_at"]) <= scaled_config.max_noise_reruns
        assert 1.2 * np.sqrt(scaled_config.measurement.variance) <= scaled["noise_sigma"] <= 2.0 * 0.6
        assert scaled["declared"] and not scaled["false_convergence"], seed

    # rerun: the same evidence, the new config, from the prior
    rng = np.random.default_rng(2)
    world, prior, c0 = draw_world(part, sc, rng)
    filt = initialize(part, prior, c0, FilterConfig(), rng, first_approach=world.first_approach)
    for _ in range(5):
        touch = sel.select(filt, sc, rng)
        c = world.touch(touch)
        if c is not None:
            filt.update(c, world.approach(touch))
    filt.miss(np.array([0.0, 0.0, 50.0]), np.array([0.0, 0.0, -1.0]), 1.0)
    wide = FilterConfig(measurement=replace(filt.config.measurement, noise_scale=2.0))
    again = rerun(filt, prior, wide, np.random.default_rng(3))
    assert again.config is wide and again.n_contacts == filt.n_contacts and len(again.missed) == 1
    for a, b in zip(again.missed[0], filt.missed[0], strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(np.asarray(again.contacts), np.asarray(filt.contacts))
    np.testing.assert_allclose(np.asarray(again.approaches), np.asarray(filt.approaches), rtol=1e-12)  # (normalized)
    V = filt.config.measurement.variance  # (each contact's effective variance: R / its inlier responsibility >= R)
    assert np.all(again.particles.noise >= 4.0 * V * (1 - 1e-9))
    assert np.median(again.particles.noise) == pytest.approx(4.0 * V, rel=0.05)
    assert np.median(filt.particles.noise) == pytest.approx(V, rel=0.05)
