"""The contact noise learned from the contacts: a grid of noise-scale hypotheses (docs/design.md, Estimator:
learned noise).

Model. The measurement variance is ``V_k = s_k^2 V_0`` for one of ``K`` scales ``s_k`` (``V_0 = sigma_f^2 +
sigma_z^2`` of the measurement model), the same ``k`` for every contact, with prior ``pi_k``. The joint posterior
factors as

    p(p0, delta, k | z) = p(k | z) p(p0 | z, k) p(delta | p0, z, k).

The filter's particle set targets ``p(p0, delta | z, k*)`` for one *working* hypothesis ``k*`` (it runs with
``V_{k*}``); every other hypothesis is reached from it by importance sampling.

Per particle ``j`` and hypothesis ``k``: one IRLS Gauss-Newton step from the particle's solution under ``V_{k*}``,
over its stored contact planes, as the batch re-linearization (``_filter_kernels._refine_particle``) does:

    r_t = n_t . (p0 + R_bar u_t) - o_t,    H_t = (R_bar u_t x n_t)^T,    e = Log(R_bar R0^T)
    rho_tk = (1-eps) N(r_t; 0, V_k) / [(1-eps) N(r_t; 0, V_k) + eps/V],    W_tk = rho_tk / V_k
    A_k = P0 + sum_t W_tk H_t^T H_t,    g_k = P0 e + sum_t W_tk H_t^T r_t
    delta_k = -A_k^-1 g_k,    Sigma_k = A_k^-1
    l_jk = sum_t log[(1-eps) N(r_t + H_t delta_k; 0, V_k) + eps/V]
           - 1/2 (e + delta_k)^T P0 (e + delta_k) - 1/2 log(|A_k| / |P0|)

``l_jk`` is the Laplace approximation of ``log p(z | p0_j, k)`` (the facing term does not depend on ``k`` and is
left out: only differences over ``k`` are used). With the working weights ``w_j``:

    c_k = sum_j w_j exp(l_jk - l_jk*)                       (estimates p(z | k) / p(z | k*))
    p(k | z) = pi_k c_k / sum_i pi_i c_i
    P_jk = p(k | z) w_j exp(l_jk - l_jk*) / c_k             (posterior weight of particle j under hypothesis k)

so the pose posterior marginalized over the noise is the mixture over pairs ``(j, k)`` with weights ``P_jk`` and
rotation ``N(delta_k, Sigma_k)`` about ``R_bar_j``. For ``k = k*`` the pair is the working particle itself
(``w_j``, ``delta = 0``, ``Sigma_j``): with one hypothesis the filter is exactly the fixed-noise filter.

Pure numpy, arrays in and out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .rotations import log_so3

LOG_2PI = float(np.log(2.0 * np.pi))


def _default_scales() -> tuple[float, ...]:
    return tuple(float(2.0 ** (i / 2.0)) for i in range(-6, 5))  # 1/8 .. 4, a factor sqrt(2) apart


@dataclass(frozen=True)
class NoiseGrid:
    """Noise-scale hypotheses ``s_k`` (the measurement std is ``s_k sqrt(V_0)``) and their prior: a normal in
    ``log2 s`` about 1 (the measurement model as given) with standard deviation ``prior_sd_log2``, on the grid.

    The default grid spans 1/8 to 4 times the model's noise in steps of sqrt(2): with the default model
    (0.32) that is 0.04 to 1.26 units."""

    scales: tuple[float, ...] = _default_scales()
    prior_sd_log2: float = 1.5

    def __post_init__(self):
        s = np.asarray(self.scales, float)
        if s.ndim != 1 or len(s) == 0 or not np.all(np.isfinite(s)) or np.any(s <= 0):
            raise ValueError(f"noise scales must be positive and finite, got {self.scales}")
        if np.any(np.diff(s) <= 0):
            raise ValueError(f"noise scales must be strictly increasing, got {self.scales}")
        if not np.any(s == 1.0):
            raise ValueError("the noise scales must include 1.0 (the model as given, where the filter starts)")
        if not (self.prior_sd_log2 > 0):
            raise ValueError(f"prior_sd_log2 must be positive, got {self.prior_sd_log2}")

    @property
    def index_one(self) -> int:
        return int(np.flatnonzero(np.asarray(self.scales) == 1.0)[0])

    @property
    def log_prior(self) -> np.ndarray:
        """``log pi_k``, normalized over the grid."""
        lp = -0.5 * (np.log2(np.asarray(self.scales, float)) / self.prior_sd_log2) ** 2
        return lp - _logsumexp(lp)


def _logsumexp(a: np.ndarray, axis=None) -> np.ndarray:
    m = np.max(a, axis=axis, keepdims=True)
    out = np.log(np.sum(np.exp(a - m), axis=axis, keepdims=True)) + m
    return out.squeeze() if axis is None else np.squeeze(out, axis=axis)


@dataclass(frozen=True)
class HistoryTerms:
    """Each particle's contacts linearized at its current solution (the module docstring's ``r, H, e``)."""

    r: np.ndarray  # (J,T) residuals n . (p0 + R_bar u) - o
    H: np.ndarray  # (J,T,3) d r / d delta = (R_bar u x n)^T
    e: np.ndarray  # (J,3) prior error Log(R_bar R0^T)


def history_terms(anchor: np.ndarray, rotation: np.ndarray, prior_rotation: np.ndarray, plane_n: np.ndarray,
                  plane_o: np.ndarray, displacements: np.ndarray) -> HistoryTerms:
    """``r, H, e`` of every particle over its stored contact planes (``ParticleSet`` fields, ``U`` (T,3))."""
    U = np.asarray(displacements, float).reshape(-1, 3)
    v = np.einsum("jab,tb->jta", rotation, U)
    r = np.einsum("jta,jta->jt", plane_n, anchor[:, None, :] + v) - plane_o
    H = np.cross(v, plane_n)
    e = log_so3(np.einsum("jab,jcb->jac", rotation, prior_rotation))
    return HistoryTerms(r, H, e)


@dataclass(frozen=True)
class Hypotheses:
    """Per particle and hypothesis (module docstring): the Laplace log-evidence and the rotation Gaussian."""

    log_evidence: np.ndarray  # (J,K) l_jk
    delta: np.ndarray  # (J,K,3) delta_k, about R_bar_j
    cov: np.ndarray  # (J,K,3,3) Sigma_k


def hypotheses(terms: HistoryTerms, P0: np.ndarray, variances: np.ndarray, outlier_prob: float,
               log_outlier_density: float) -> Hypotheses:
    """``l_jk, delta_k, Sigma_k`` for the variances ``V_k`` (K,): one robust Gauss-Newton step per hypothesis."""
    r, H, e = terms.r, terms.H, terms.e
    V = np.asarray(variances, float)
    J, T = r.shape
    log_in0 = np.log1p(-outlier_prob) - 0.5 * (LOG_2PI + np.log(V))  # (K,) inlier log-density at r = 0
    log_in = log_in0 - 0.5 * r[..., None] ** 2 / V  # (J,T,K)
    rho = 1.0 / (1.0 + np.exp(np.minimum(log_outlier_density - log_in, 700.0)))
    W = np.maximum(rho, 1e-12) / V  # (J,T,K), as the kernel's IRLS weight 1 / (V / rho)
    Wt = np.ascontiguousarray(W.transpose(0, 2, 1))  # (J,K,T)
    HH = (H[:, :, :, None] * H[:, :, None, :]).reshape(J, T, 9)
    A = P0 + (Wt @ HH).reshape(J, -1, 3, 3)
    g = (e @ P0.T)[:, None, :] + Wt @ (H * r[..., None])
    cov = np.linalg.inv(A)
    cov = 0.5 * (cov + cov.transpose(0, 1, 3, 2))
    delta = -np.einsum("jkab,jkb->jka", cov, g)
    rk = r[..., None] + np.einsum("jta,jka->jtk", H, delta)
    loglik = np.logaddexp(log_in0 - 0.5 * rk**2 / V, log_outlier_density).sum(axis=1)  # (J,K)
    ek = e[:, None, :] + delta
    quad = np.einsum("jka,ab,jkb->jk", ek, P0, ek)
    logdet = np.linalg.slogdet(A)[1] - np.linalg.slogdet(P0)[1]
    return Hypotheses(loglik - 0.5 * quad - 0.5 * logdet, delta, cov)


@dataclass(frozen=True)
class NoisePosterior:
    """The posterior over the noise-scale hypotheses and the pose mixture it implies (module docstring)."""

    sigma: np.ndarray  # (K,) measurement std of each hypothesis, s_k sqrt(V_0)
    prob: np.ndarray  # (K,) p(k | z)
    working: int  # k*, the hypothesis the particle set runs with
    pair_weight: np.ndarray  # (J,K) P_jk
    delta: np.ndarray  # (J,K,3) rotation mean of each pair about R_bar_j
    cov: np.ndarray  # (J,K,3,3) its covariance

    @property
    def sigma_mean(self) -> float:
        return float(self.prob @ self.sigma)

    @property
    def sigma_std(self) -> float:
        return float(np.sqrt(max(self.prob @ self.sigma**2 - self.sigma_mean**2, 0.0)))

    def sigma_quantile(self, q: float) -> float:
        """The smallest grid sigma whose posterior CDF reaches ``q``."""
        return float(self.sigma[min(int(np.searchsorted(np.cumsum(self.prob), q)), len(self.sigma) - 1)])

    @property
    def particle_weights(self) -> np.ndarray:
        """(J,) marginal weights ``sum_k P_jk`` (the working weights with one hypothesis)."""
        return self.pair_weight.sum(axis=1)

    def working_choice(self) -> int:
        """The hypothesis the filter should run with next: one grid step from the working one toward the posterior
        median of sigma (one step per contact: while the pose is still ambiguous the noise posterior swings with
        the particle set, and a jump would re-weight the set by a large factor on little evidence)."""
        median = min(int(np.searchsorted(np.cumsum(self.prob), 0.5)), len(self.sigma) - 1)
        return self.working + int(np.sign(median - self.working))

    def to_dict(self) -> dict:
        return {"sigma": self.sigma.tolist(), "prob": self.prob.tolist(),
                "working_sigma": float(self.sigma[self.working]), "sigma_mean": self.sigma_mean,
                "sigma_std": self.sigma_std}


def noise_posterior(weights: np.ndarray, log_evidence: np.ndarray, log_prior: np.ndarray, working: int,
                    working_cov: np.ndarray, hyp: Hypotheses, sigma: np.ndarray) -> NoisePosterior:
    """``p(k | z)`` and the pair weights ``P_jk`` from the working weights ``w_j`` (J,), ``l_jk`` (J,K), ``log pi_k``
    (K,) and the working index ``k*``; the working hypothesis's pairs are the particles themselves (``w_j``,
    ``delta = 0``, ``working_cov`` (J,3,3))."""
    w = np.asarray(weights, float)
    K = log_evidence.shape[1]
    dl = log_evidence - log_evidence[:, [working]]  # l_jk - l_jk*, exactly 0 in column k*
    with np.errstate(divide="ignore"):
        log_w = np.log(w)
    log_pair = log_w[:, None] + dl
    log_c = _logsumexp(log_pair, axis=0)  # (K,) log c_k
    log_c[working] = 0.0  # c_k* = sum_j w_j = 1
    lp = log_prior + log_c
    prob = np.exp(lp - _logsumexp(lp))
    if K == 1:
        prob = np.ones(1)
    pair = prob * np.exp(log_pair - log_c)
    pair[:, working] = prob[working] * w
    delta = hyp.delta.copy()
    cov = hyp.cov.copy()
    delta[:, working] = 0.0
    cov[:, working] = working_cov
    if K > 1:
        pair /= pair.sum()
    return NoisePosterior(np.asarray(sigma, float), prob, int(working), pair, delta, cov)


@dataclass(frozen=True)
class PooledNoise:
    """A cell's contact noise from the residuals of its past registrations (docs/design.md, "Cell noise").

    Model. Registration ``i`` fitted ``p`` pose parameters (6: anchor and rotation) to ``n_i`` contacts with iid
    ``N(0, sigma^2)`` errors; locally the fit is linear least squares, so its residual sum of squares is
    ``SS_i ~ sigma^2 chi2(n_i - p)`` and, the registrations being independent, ``sum_i SS_i ~ sigma^2 chi2(nu)``
    with ``nu = sum_i (n_i - p)``. Hence ``sigma_hat^2 = sum_i SS_i / nu`` (unbiased for ``sigma^2``) and the
    one-sided upper bound ``sigma^2 <= sum_i SS_i / chi2_{1-confidence}(nu)``. The residuals are taken at the
    filter's estimate rather than at the least-squares fit; where the two differ the sum of squares is larger,
    so both numbers err on the noisy side. A registration with ``n_i <= p`` fits its contacts exactly and
    carries no information about ``sigma``: it is skipped.
    """

    sigma: float  # sigma_hat, the pooled estimate (mesh units)
    upper: float  # one-sided upper confidence bound on sigma
    lower: float  # one-sided lower confidence bound on sigma
    confidence: float
    dof: int  # nu
    n_contacts: int  # residuals pooled
    n_registrations: int  # registrations that carried information (n_i > p)

    def feature_sigma(self, sigma_z: float, sigma: float | None = None) -> float:
        """The measurement model's ``sigma_f`` that makes its total noise ``sqrt(sigma_f^2 + sigma_z^2)`` equal to
        ``sigma`` (default: the upper bound, so that a cell's model does not claim less noise than its contacts
        were shown to have); 0 when ``sigma_z`` alone already reaches it."""
        s = self.upper if sigma is None else float(sigma)
        return float(np.sqrt(max(s**2 - float(sigma_z) ** 2, 0.0)))

    def to_dict(self) -> dict:
        return {"sigma": self.sigma, "upper": self.upper, "lower": self.lower, "confidence": self.confidence,
                "dof": self.dof, "n_contacts": self.n_contacts, "n_registrations": self.n_registrations}


def pooled_noise_of(residuals, n_params: int = 6, confidence: float = 0.95, clip: float = 4.0) -> PooledNoise:
    """:func:`pooled_noise` from each registration's residuals (a sequence of 1-D arrays), leaving out those beyond
    ``clip`` times the pooled estimate, iterated to a fixed point from a robust start (the median absolute
    residual): a touch off the part (a fixture, a cable) is not contact noise. The cut is relative to the estimate,
    not to the model's noise: a cut at 4 model sigmas removes the tails of contacts noisier than the model and
    biases the estimate low (at 1.56x the model's noise the cut is at 2.6 sigma: -9% in variance), at 4 sigmas of
    their own it removes 0.006% of Gaussian residuals."""
    rs = [np.asarray(r, float).reshape(-1) for r in residuals]
    if any(not np.all(np.isfinite(r)) for r in rs):
        raise ValueError("residuals must be finite")
    # the iteration starts from a robust scale, the residuals' median absolute value (1.4826 MAD of a normal, inflated
    # by N / nu for the fitted parameters): started from the plain estimate, two large outliers among 40 residuals
    # inflate it enough to keep themselves
    flat = np.concatenate(rs) if rs else np.zeros(0)
    dof = sum(len(r) - n_params for r in rs if len(r) > n_params)
    scale = 1.4826 * float(np.median(np.abs(flat))) * np.sqrt(len(flat) / max(dof, 1)) if len(flat) else 0.0
    keep = [np.abs(r) <= clip * scale if scale > 0 else np.ones(len(r), bool) for r in rs]
    for _ in range(50):
        ss = [np.sum(r[k] ** 2) for r, k in zip(rs, keep, strict=True)]
        est = pooled_noise(ss, [int(k.sum()) for k in keep], n_params, confidence)
        new = [np.abs(r) <= clip * est.sigma for r in rs]
        if all(np.array_equal(a, b) for a, b in zip(new, keep, strict=True)):
            break
        keep = new
    return est


def pooled_noise(sum_squares, n_residuals, n_params: int = 6, confidence: float = 0.95) -> PooledNoise:
    """:class:`PooledNoise` from each registration's residual sum of squares ``SS_i`` and residual count ``n_i``
    (sequences of equal length). Raises ``ValueError`` when no registration has more than ``n_params`` residuals,
    or on negative or non-finite input."""
    from scipy.stats import chi2

    ss = np.asarray(sum_squares, float).reshape(-1)
    n = np.asarray(n_residuals).reshape(-1)
    if ss.shape != n.shape:
        raise ValueError(f"one residual count per sum of squares: got {ss.size} sums and {n.size} counts")
    if not np.all(np.isfinite(ss)) or np.any(ss < 0):
        raise ValueError("residual sums of squares must be finite and non-negative")
    if np.any(n < 0) or not np.all(n == np.round(n)):
        raise ValueError("residual counts must be non-negative integers")
    if not 0.5 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0.5, 1), got {confidence}")
    n = n.astype(np.int64)
    used = n > n_params
    dof = int(np.sum(n[used] - n_params))
    if dof < 1:
        raise ValueError(f"no registration has more than {n_params} contacts: the residuals of a {n_params}-parameter "
                         "fit to that few contacts say nothing about the noise")
    total = float(ss[used].sum())
    return PooledNoise(
        sigma=float(np.sqrt(total / dof)),
        upper=float(np.sqrt(total / chi2.ppf(1.0 - confidence, dof))),
        lower=float(np.sqrt(total / chi2.ppf(confidence, dof))),
        confidence=float(confidence),
        dof=dof,
        n_contacts=int(n[used].sum()),
        n_registrations=int(used.sum()),
    )


# The weight, in residuals, of the model's noise as the prior of ResidualNoise (FilterConfig.residual_noise_dof with
# the "scaled" noise model): two, a weak prior that the residuals outweigh from the eighth contact on.
RESIDUAL_NOISE_PRIOR_DOF = 2.0


@dataclass(frozen=True)
class ResidualNoise:
    """One registration's contact noise from its own residuals, for the stopping rule (docs/design.md, "Stopping
    rule: the noise from the residuals").

    Model. A priori ``sigma^2 ~ Scaled-Inv-chi2(nu_0, sigma_m^2)``: the measurement model's noise ``sigma_m``, worth
    ``nu_0`` residuals. Locally the fit of ``p`` pose parameters to ``n`` contacts is linear least squares, so its
    residual sum of squares is ``SS ~ sigma^2 chi2(n - p)``. The prior is conjugate:

        sigma^2 | SS ~ Scaled-Inv-chi2(nu, s^2),    nu = nu_0 + n - p,    s^2 = (nu_0 sigma_m^2 + SS) / nu.

    Given ``sigma`` the pose posterior of the linearized model with a prior flat at its scale is the filter's (run
    at its working noise ``sigma_w``: the model's, or wider after a re-run) with its spread about the mean scaled by
    ``sigma / sigma_w``; marginalized over ``sigma`` it is the filter's scaled by a random factor ``sigma / sigma_w``
    (a multivariate t with ``nu`` degrees of freedom and scale ``s``). :meth:`draw_ratio` draws that factor.
    """

    dof: float  # nu
    scale: float  # s (mesh units): the posterior's scale of sigma
    model_sigma: float  # sigma_m, the prior's
    prior_dof: float  # nu_0
    n_residuals: int
    working_sigma: float  # sigma_w, the noise the filter ran with
    sum_squares: float = 0.0  # SS, the residuals' (0 with no residual degree of freedom)

    def draw_ratio(self, size: int, rng: np.random.Generator) -> np.ndarray:
        """``size`` draws of ``sigma / sigma_w`` from the posterior: ``sigma^2 = nu s^2 / X``, ``X ~ chi2(nu)``."""
        return np.sqrt(self.dof / rng.chisquare(self.dof, size)) * (self.scale / self.working_sigma)

    def reads_cleaner(self, rms_ratio: float = 0.0) -> bool:
        """The residuals read cleaner than the working noise: the posterior's scale ``s`` below ``sigma_w`` and, with
        ``rms_ratio`` > 0, their own rms over their ``nu - nu_0`` degrees of freedom (the prior left out) below
        ``rms_ratio`` times it (never with no residual degree of freedom: such a fit is exact and shows no noise)."""
        if not self.scale < self.working_sigma:
            return False
        m = round(self.dof - self.prior_dof)  # n - p, an integer by construction
        return rms_ratio <= 0 or (m > 0 and self.sum_squares < (rms_ratio * self.working_sigma) ** 2 * m)

    def rerun_sigma(self, floor: float | None = None, band: float = 1.2) -> float | None:
        """The noise to re-run the filter with, or None: the posterior's scale ``s`` (never below ``floor``, default
        the prior's ``sigma_m``: the filter's model noise) when it lies more than a factor ``band`` from the working
        noise. The rule's scaling narrows a filter run wider than its contacts well (so a filter at the model's noise
        is not re-run narrower), but one run narrower under-covers the posterior, and scaling its draws up does not
        restore what it never sampled; one run much wider blurs the part's edges, where the scaling's linear picture
        fails. Measured at contact noise 0.5 (docs/results/noise.md, "The noise from the residuals")."""
        target = max(self.scale, self.model_sigma if floor is None else float(floor))
        if abs(np.log(target / self.working_sigma)) <= np.log(band):
            return None
        return target

    def quantile(self, q: float) -> float:
        """The ``q`` quantile of ``sigma`` under the posterior (mesh units)."""
        from scipy.stats import chi2

        return float(self.scale * np.sqrt(self.dof / chi2.ppf(1.0 - q, self.dof)))

    def to_dict(self) -> dict:
        return {"dof": self.dof, "scale": self.scale, "model_sigma": self.model_sigma, "prior_dof": self.prior_dof,
                "n_residuals": self.n_residuals, "working_sigma": self.working_sigma,
                "lower_95": self.quantile(0.05), "upper_95": self.quantile(0.95)}


def residual_noise(residuals, model_sigma: float, prior_dof: float, n_params: int = 6,
                   working_sigma: float | None = None) -> ResidualNoise:
    """:class:`ResidualNoise` from one registration's residuals (1-D, the outliers already left out) for a filter
    run at ``working_sigma`` (default: the model's). With ``n <= n_params`` residuals the fit is exact and the
    posterior is the prior. Raises ``ValueError`` on a non-positive ``model_sigma``, ``working_sigma`` or
    ``prior_dof`` or non-finite residuals."""
    r = np.asarray(residuals, float).reshape(-1)
    working_sigma = model_sigma if working_sigma is None else working_sigma
    if not np.all(np.isfinite(r)):
        raise ValueError("residuals must be finite")
    for name, v in (("the model's noise", model_sigma), ("the working noise", working_sigma)):
        if not (v > 0 and np.isfinite(v)):
            raise ValueError(f"{name} must be positive and finite, got {v}")
    if not (prior_dof > 0 and np.isfinite(prior_dof)):
        raise ValueError(f"the prior's degrees of freedom must be positive and finite, got {prior_dof}")
    m = max(len(r) - n_params, 0)
    ss = float(np.sum(r**2)) if m > 0 else 0.0
    nu = float(prior_dof) + m
    s = float(np.sqrt((prior_dof * model_sigma**2 + ss) / nu))
    return ResidualNoise(nu, s, float(model_sigma), float(prior_dof), len(r), float(working_sigma), ss)
