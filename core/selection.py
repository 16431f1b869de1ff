"""Entropy-based motion selection (paper Sec. IV, Algorithm 1; docs/design.md, "Selection").

Algorithm 1. Keep ``Y``, the ``K`` highest-weight particles (``K = K_fraction * J``, paper 1/10; ties,
e.g. right after resampling, broken at random so ``Y`` is not biased towards low particle indices).
Propose ``M`` random candidates ``Gamma_m``; for each, draw ``C`` particles ``q ~ Y`` by weight, compute
the motion ``u_hat`` that ``Gamma_m`` would produce if ``q`` were the truth, update all ``K`` particles
of ``Y`` with it (the filter's one-contact iterated EKF, :func:`touchreg.core.filter.contact_update`)
and take the entropy of the updated set. ``H_m`` is the mean over the ``C`` draws; the touch is
``argmin_m H_m``.

Entropy of a (hypothetical) particle set, eq. 2: position term (an estimator of
:mod:`touchreg.core.entropy` on the positions ``s_k = p0_k + R_k u_hat`` of the ``K`` particles at the
hypothetical contact, with their weights after the hypothetical update, ``w_k L_k``) + angular term
(eq. 3-4: ``sum_k w_k 1/2 log((2 pi e)^3 |Sigma_k|)`` with the updated covariances).

Expected motion (anchor form: ``contact_update`` takes the displacement ``u = c - c_0`` of the
hypothetical contact ``c`` from the FIRST contact ``c_0``, robot frame). For a particle ``q`` with anchor
``p0_q`` and mean rotation ``R_q`` (object-from-robot), ``b_q = p0_q - R_q c_0``:

* automatic (Sec. IV-B): ``Gamma_m`` is an x-y offset ``o`` from the first contact, robot frame; the
  probe starts at ``a = (c_0,x + o_x, c_0,y + o_y, c_0,z + h)`` (``h`` = the model's diagonal, above
  everything) and descends along ``-z_R``. Under ``q`` that is the object-frame ray
  ``origin = R_q a + b_q = p0_q + R_q (a - c_0)``, ``direction = R_q (0, 0, -1)``; its first hit ``x``
  (ball centre) at distance ``t`` is the expected contact, ``c = a - t z_R``, so
  ``u = (o_x, o_y, h - t)``.
* automatic along the normal (``Scenario.approach = "normal"``, beyond the paper): ``Gamma_m`` is a straight
  approach planned under the most probable particle (:func:`touchreg.core.simulation.normal_candidates`): start
  ``a`` (robot frame, a stand-off ``h`` out along the outward normal of a sampled surface point) and unit direction
  ``d`` (the inward normal). Under ``q`` the ray is ``origin = p0_q + R_q (a - c_0)``, ``direction = R_q d``; its
  first hit at distance ``t`` gives ``c = a + t d``, ``u = (a - c_0) + t d``, and the approach is ``d`` for every
  ``q``. A vertical descent is the special case ``a - c_0 = (o_x, o_y, h)``, ``d = -z_R``
  (:func:`straight_approaches`; an all-vertical candidate list keeps the descent code as it was).
* human-guided (Sec. IV-C): ``Gamma_m`` is a point on the probe-accessible surface (object frame); the
  operator's ball centre is ``g = closest(Gamma_m) + r n``. If ``q`` is right, the robot-frame contact is
  ``c = R_q^T (g - b_q)``; the paper's "motion from the current position" is
  ``c - c_last = R_q^T (g - p_q,last)`` with ``p_q,last = p0_q + R_q (c_last - c_0)`` q's current position,
  so ``u = (c_last - c_0) + R_q^T (g - p_q,last) = R_q^T (g - p0_q)``.

A ray that misses the object under ``q`` is a "no contact" outcome: the filter would not be updated,
so that draw contributes the entropy of ``Y`` as it is now (positions at the latest contact, current
weights and covariances). A candidate whose every draw misses is excluded (score ``+inf``) unless
every candidate is in that case, when the scores are all the current entropy and the first (random)
candidate is taken. Misses never reach ``contact_update``.

All ``M * C`` hypothetical updates go through ``contact_update`` in one call of ``M*C*K`` rows and the
entropies through one batched estimator call (rows of missed draws are left out of both). When the
filter is told approach directions, the hypothetical contacts carry theirs too (``-z_R`` for a descent, ``d``
for a straight approach, ``-R_q^T n(Gamma_m)`` for the operator), so the facing term weighs them as it will
weigh the real one.

Kernel width. ``sigma`` defaults to the measurement scale ``sqrt(sigma_f^2 + sigma_z^2)`` (0.32 with the
paper's noise). Measured (24-48 paired trials, ``--stop truth``): on B auto 0.5x-4x gave 29-35 contacts
(flat within noise), 10x 38; on C auto 0.1x 9.5, 0.3x 12.5, 1x 11.6, 3x 14.7 - smaller is better
there, tending to the weight estimator, which is the ``sigma -> 0`` limit of eq. 9.

Beyond the paper (options of :class:`EntropySelector`; method names in ``METHODS``):

* ``eig``: no hypothetical updates at all. ``pool * M`` = 80 random candidates are scored by a one-pass
  Gaussian approximation of the information the contact carries (:meth:`EntropySelector.information_gain`):
  for each of ``C`` draws ``q``, the signed distances ``d_k`` of q's expected contact under a weighted
  subsample of 64 particles of ``Y`` (one closest-point query per row), predictive variance
  ``Var_w(d) + E_w[H Sigma H^T]`` (disagreement between particles + each particle's own rotation
  spread), ``I = 1/2 log(1 + var / R)``; the touch is the argmax of ``I`` averaged over the draws (a
  miss counts 0). Searching 8x more candidates is what pays on objects whose informative regions are
  rare (object B); the one-pass score is what makes that affordable.
* ``weight-targeted`` / ``kde-targeted``: a cheap score prescreens ``pool * M`` = 80 candidates and the
  best ``M`` = 10 go through the full Algorithm 1 (weight / kde estimator). The prescreen score
  (``proxy="weight"``) is the one-pass change of eq. 2 under the weight estimator: the robust
  likelihoods of q's contact under the subsample (with the facing term) reweight it,
  ``H(w) - H(w')``, plus the angular term by the determinant lemma,
  ``sum_k w'_k 1/2 log(1 + H_k Sigma_k H_k^T / R)``.
Two more variants, the position term on the anchors ``p0`` (``kde-anchor``) and on the reference point
with an angular floor (``kde-pose``), were tried and removed: no gain over ``kde``
(docs/results/selection-variants.md).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from . import _filter_kernels as FK
from .entropy import rbpf_entropy
from .filter import RBPF, contact_update
from .simulation import Scenario, Touch, touch_candidates

# Position estimators of the paper (Table I columns) and the variants beyond it. "random" lives in
# simulation.RandomSelector.
PAPER_METHODS = ("weight", "gauss", "kde", "kde-heavy")
METHODS = (*PAPER_METHODS, "eig", "weight-targeted", "kde-targeted")
# What the app and the operator use unless told otherwise: fewest contacts in every cell of the 100-trial
# Table I run (docs/results/table1/); its selection costs 8-10 ms more per touch than the weight estimator's at
# J = 3200 with two threads (12-16 ms with one; docs/results/bench*.json).
DEFAULT_METHOD = "weight-targeted"


@dataclass(frozen=True)
class SelectionResult:
    """Everything Algorithm 1 computed for one touch (the app draws ``points`` green, ``chosen`` yellow)."""

    candidates: list[Touch]
    expected_entropy: np.ndarray  # (M,) H_m; +inf for a candidate excluded because every draw missed
    draw_entropy: np.ndarray  # (M, C) H_m^[c]
    hit: np.ndarray  # (M, C) bool: the draw's ray hits the object (always True in the human mode)
    draws: np.ndarray  # (M, C) indices of q into the particle set
    chosen: int
    current_entropy: float  # entropy of Y now (what a missed draw contributes)
    points: np.ndarray  # (M, 3) object-frame expected contact of each candidate (nan if it misses)
    K: int
    subset: np.ndarray  # (K,) indices of Y, the particles the hypothetical updates were run on
    seconds: float
    proxy: np.ndarray | None = None  # (pool*M,) prescreen scores (-information) of the pool, else None

    @property
    def touch(self) -> Touch:
        return self.candidates[self.chosen]


@dataclass
class EntropySelector:
    """Algorithm 1 with a position-entropy estimator (``weight``, ``gauss``, ``kde``, ``kde-heavy``).

    ``M, C, K_fraction`` as in the paper (10, 5, 1/10). The kernel width ``sigma`` of the kde estimators
    is ``sigma_scale * sqrt(sigma_f^2 + sigma_z^2)`` of the filter's measurement model unless given
    absolutely; ``n`` is the kernel exponent of eq. 10 (2 for ``kde``, 0.5 for ``kde-heavy``).
    ``angular=False`` drops the eq. 3-4 term. ``pool``, ``proxy``, ``proxy_within``, ``proxy_only``: the
    variants beyond the paper (module docstring).
    """

    estimator: str = "kde"
    name: str = ""
    M: int = 10
    C: int = 5
    K_fraction: float = 0.1
    K_min: int = 10
    sigma: float | None = None
    sigma_scale: float = 1.0
    n: float | None = None
    angular: bool = True
    pool: int = 1  # prescreen pool = pool * M candidates (1: no prescreen, the paper)
    proxy_particles: int = 64
    proxy_only: bool = False  # the information-gain proxy is the whole score (no hypothetical updates)
    proxy_within: bool = False  # include the within-particle rotation spread in the proxy
    proxy: str = "mi"  # cheap score: "mi" (Gaussian mutual information) | "weight" (one-pass eq. 2, weight)
    # IEKF passes of the hypothetical updates (None: the filter's). One: each hypothetical contact is linearized once,
    # at the particle's prediction. Against the filter's three: half the time of the updates, the same candidate
    # in 80-100% of selections, scores correlated > 0.97, and the same contacts to truth in paired trials
    # (docs/performance.md, "Fewer passes in the selection").
    passes: int | None = 1
    last: SelectionResult | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.estimator not in ("weight", "gauss", "kde", "kde-heavy"):
            raise ValueError(f"unknown entropy estimator {self.estimator!r}")
        if self.M < 1 or self.C < 1 or not 0 < self.K_fraction <= 1 or self.pool < 1:
            raise ValueError("need M >= 1, C >= 1, 0 < K_fraction <= 1, pool >= 1")
        if not self.name:
            self.name = self.estimator

    # -- Selector protocol ------------------------------------------------------------------------------
    def select(self, filt: RBPF, scenario: Scenario, rng: np.random.Generator) -> Touch:
        return self.select_with_scores(filt, scenario, rng).touch

    def select_with_scores(self, filt: RBPF, scenario: Scenario, rng: np.random.Generator) -> SelectionResult:
        """Algorithm 1: random candidates of the scenario's mode, scored; the result keeps the scores."""
        t0 = time.perf_counter()
        candidates = touch_candidates(filt, scenario, self.M * self.pool, rng)
        proxy = None
        if self.pool > 1 or self.proxy_only:
            pre = self.information_gain(filt, scenario, candidates, rng)
            proxy = pre.expected_entropy
            if self.proxy_only:  # the information-gain proxy is the whole score
                res = SelectionResult(**{**pre.__dict__, "seconds": time.perf_counter() - t0, "proxy": proxy})
                self.last = res
                return res
            keep = np.argsort(proxy, kind="stable")[: self.M]
            candidates = [candidates[i] for i in keep]
        res = self.score(filt, scenario, candidates, rng)
        res = SelectionResult(**{**res.__dict__, "seconds": time.perf_counter() - t0, "proxy": proxy})
        self.last = res
        return res

    # -- Algorithm 1 ------------------------------------------------------------------------------------
    def K(self, filt: RBPF) -> int:
        J = len(filt.particles)
        return int(min(J, max(self.K_min, round(self.K_fraction * J))))

    def entropy_options(self, filt: RBPF) -> dict:
        if self.estimator not in ("kde", "kde-heavy"):
            return {}
        sigma = self.sigma if self.sigma is not None else self.sigma_scale * float(
            np.sqrt(filt.config.measurement.variance))
        opts = {"sigma": sigma}
        if self.n is not None:
            opts["n"] = self.n
        return opts

    def _top_set(self, filt: RBPF, rng: np.random.Generator) -> tuple[int, np.ndarray, np.ndarray]:
        """Algorithm 1's Y: the K highest-weight particles, and their renormalized weights."""
        K = self.K(filt)
        Y = top_particles(filt, K, rng)
        wY = filt.particles.weights[Y]
        return K, Y, wY / wY.sum()

    def score(
        self, filt: RBPF, scenario: Scenario, candidates: list[Touch], rng: np.random.Generator
    ) -> SelectionResult:
        """Expected entropy of every candidate (Algorithm 1's inner loops, batched) and the argmin."""
        t0 = time.perf_counter()
        ps = filt.particles
        K, Y, wY = self._top_set(filt, rng)
        M, C = len(candidates), self.C
        draws_local = _draw(wY, (M, C), rng)
        u, hit, pts = expected_displacements(filt, scenario, candidates, Y[draws_local])
        passes = self.passes if self.passes is not None else filt.config.iekf_passes
        opts = self.entropy_options(filt)
        # The facing term of the filter's weights (a probe only touches faces that look at it) applies to
        # the hypothetical contacts too, whenever the filter is told approach directions.
        approach = None
        if _uses_approaches(filt):
            approach = expected_approaches(filt, scenario, candidates, Y[draws_local])[hit]

        anchor, rotation, cov = ps.anchor[Y], ps.rotation[Y], ps.cov[Y]
        H_hit = hypothetical_entropies(
            anchor, rotation, cov, wY, u[hit], filt.model, filt.config.measurement, passes,
            self.estimator, self.angular, approach, **opts,
        )
        # What a missed draw contributes: the entropy of Y as it is (no update), positions at the latest contact.
        u_now = (filt.contacts[-1] - filt.c0)[None]
        now = (anchor[None] + np.einsum("bkac,bc->bka", rotation[None], u_now))[0]
        Sigma_now = cov[None] if self.angular else None
        H_now = float(rbpf_entropy(now[None], wY[None], Sigma_now, self.estimator, **opts)[0])
        H_draw = np.full((M, C), H_now)
        H_draw[hit] = H_hit
        H_m = H_draw.mean(axis=1)
        any_hit = hit.any(axis=1)
        if any_hit.any():
            H_m = np.where(any_hit, H_m, np.inf)
        chosen = int(np.argmin(H_m))
        first = np.argmax(hit, axis=1)  # display point: the first draw that hits
        points = np.where(any_hit[:, None], pts[np.arange(M), first], np.nan)
        return SelectionResult(candidates, H_m, H_draw, hit, Y[draws_local], chosen, H_now, points, K, Y,
                               time.perf_counter() - t0)

    def information_gain(
        self, filt: RBPF, scenario: Scenario, candidates: list[Touch], rng: np.random.Generator
    ) -> SelectionResult:
        """The cheap score: Gaussian approximation of the information a contact carries about the state.

        For each candidate and each of ``C`` draws ``q ~ Y`` (the same expected contact as Algorithm 1),
        the signed distances ``d_k`` of that contact under a subsample of ``L = proxy_particles``
        particles of ``Y`` (their prior prediction: one closest-point query per row, no update, no
        entropy). The predictive variance of the measurement is the disagreement between particles,
        ``Var_w(d)``, plus (``proxy_within``) the spread each particle's own rotation Gaussian gives it,
        ``E_w[H Sigma H^T]`` with ``H = (R u) x n``; the score is the mutual information of a Gaussian
        measurement with noise ``R``, ``I = 1/2 log(1 + (Var_w(d) + E_w[H Sigma H^T]) / R)``, averaged over
        the draws (0 for a miss: no contact, no information). Returned as a :class:`SelectionResult`
        whose ``expected_entropy`` is ``-I`` (lower is better, like an entropy) and ``draw_entropy`` the
        per-draw ``-I``.
        """
        t0 = time.perf_counter()
        ps = filt.particles
        K, Y, wY = self._top_set(filt, rng)
        P, C = len(candidates), self.C
        L = min(self.proxy_particles, K)
        if L < K:  # a subsample drawn by weight, then equally weighted
            sub, w_sub = Y[_draw(wY, (L,), rng)], np.full(L, 1.0 / L)
        else:
            sub, w_sub = Y, wY
        draws = Y[_draw(wY, (P, C), rng)]
        u, hit, pts = expected_displacements(filt, scenario, candidates, draws)
        R = filt.config.measurement.variance
        info = np.zeros((P, C))
        if hit.any():
            uh = np.ascontiguousarray(u[hit])  # (B,3)
            meas = filt.config.measurement
            a = np.zeros((0, 3))
            if self.proxy == "weight" and _uses_approaches(filt):  # the filter's facing term, as in contact_update
                a = np.ascontiguousarray(expected_approaches(filt, scenario, candidates, draws)[hit])  # (B,3) robot
            # per row (b, k): d_k of q's contact p0_k + R_k u_b, H Sigma_k H^T with H = (R_k u_b) x n, and the robust
            # likelihood log[(1-eps) N(d; 0, H Sigma H^T + R) + eps/V] (+ facing), compiled in one pass
            d, HSH, log_lik = np.empty((3, len(uh), L))
            kernel = filt.model.pick_kernel(FK.prescreen_rows, FK.prescreen_rows_serial, len(uh) * L)
            kernel(np.ascontiguousarray(ps.anchor[sub]), np.ascontiguousarray(ps.rotation[sub]),
                   np.ascontiguousarray(ps.cov[sub]), uh, a, R, float(np.log1p(-meas.outlier_prob)),
                   meas.log_outlier_density, meas.facing_floor, meas.facing_width, *filt.model.kernel_args(), d, HSH,
                   log_lik)
            if self.proxy == "weight":
                lw = np.log(w_sub)[None] + log_lik
                w_new = np.exp(lw - lw.max(axis=1, keepdims=True))
                w_new /= w_new.sum(axis=1, keepdims=True)
                H_w0 = -np.sum(w_sub * np.log(w_sub))
                H_w1 = -np.sum(np.where(w_new > 0, w_new * np.log(np.maximum(w_new, 1e-300)), 0.0), axis=1)
                # eq. 2 change under the weight estimator: weight entropy + angular term (eq. 3-4 with the
                # determinant lemma, log|Sigma'| = log|Sigma| - log(1 + H Sigma H^T / R))
                info[hit] = (H_w0 - H_w1) + np.sum(w_new * 0.5 * np.log1p(HSH / R), axis=1)
            else:
                mean = d @ w_sub
                var = ((d - mean[:, None]) ** 2) @ w_sub
                if self.proxy_within:
                    var = var + HSH @ w_sub
                info[hit] = 0.5 * np.log1p(var / R)
        score = -info.mean(axis=1)
        any_hit = hit.any(axis=1)
        first = np.argmax(hit, axis=1)
        points = np.where(any_hit[:, None], pts[np.arange(P), first], np.nan)
        chosen = int(np.argmin(score))
        return SelectionResult(candidates, score, -info, hit, draws, chosen, 0.0, points, K, Y,
                               time.perf_counter() - t0)


def top_particles(filt: RBPF, K: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of the ``K`` highest-weight particles (``Y`` of Algorithm 1), ties broken at random."""
    lw = filt.particles.log_weight
    order = np.lexsort((rng.random(len(lw)), -lw))
    return order[:K]


def _draw(w: np.ndarray, shape: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    """Indices drawn with replacement with probabilities ``w`` (inverse CDF)."""
    cdf = np.cumsum(w)
    return np.minimum(np.searchsorted(cdf, rng.random(shape) * cdf[-1], side="right"), len(w) - 1)


def expected_displacements(
    filt: RBPF, scenario: Scenario, candidates: list[Touch], q: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Hypothetical displacements ``u = c - c_0`` (robot frame) of each candidate if particle ``q`` were
    the truth (module docstring), for ``q`` (M, C) particle indices.

    Returns ``u`` (M, C, 3) (zero where missed), ``hit`` (M, C) and the expected contact in object
    coordinates (M, C, 3) (nan where missed).
    """
    ps = filt.particles
    model = filt.model
    M, C = q.shape
    p0 = ps.anchor[q]  # (M,C,3)
    Rq = ps.rotation[q]  # (M,C,3,3)
    if scenario.mode == "auto" and any(t.direction is not None for t in candidates):
        a_minus_c0, d = straight_approaches(filt, candidates)  # (M,3) each, robot frame
        origin = p0 + np.einsum("mcab,mb->mca", Rq, a_minus_c0)
        direction = np.einsum("mcab,mb->mca", Rq, d)  # R_q d
        rays = model.raycast(origin.reshape(-1, 3), direction.reshape(-1, 3))
        hit = rays.hit.reshape(M, C)
        t = np.where(hit, rays.t.reshape(M, C), 0.0)
        u = a_minus_c0[:, None, :] + t[..., None] * d[:, None, :]  # c - c_0 = (a - c_0) + t d
        u[~hit] = 0.0
        return u, hit, rays.points.reshape(M, C, 3)
    if scenario.mode == "auto":
        offs = np.array([t.xy_offset for t in candidates], float)  # (M,2)
        h = model.scale
        a_minus_c0 = np.concatenate([offs, np.full((M, 1), h)], axis=1)  # a - c_0
        origin = p0 + np.einsum("mcab,mb->mca", Rq, a_minus_c0)
        direction = -Rq[..., :, 2]  # R_q (0, 0, -1)
        rays = model.raycast(origin.reshape(-1, 3), direction.reshape(-1, 3))
        hit = rays.hit.reshape(M, C)
        t = np.where(hit, rays.t.reshape(M, C), 0.0)
        u = np.broadcast_to(a_minus_c0[:, None, :], (M, C, 3)).copy()
        u[..., 2] -= t
        u[~hit] = 0.0
        pts = rays.points.reshape(M, C, 3)
        return u, hit, pts
    gamma = np.array([t.surface_point for t in candidates], float)  # (M,3)
    sq = model.query(gamma)
    g = sq.closest + model.probe_radius * sq.normal  # the operator's ball centre at Gamma
    u = np.einsum("mcba,mcb->mca", Rq, g[:, None, :] - p0)  # R_q^T (g - p0_q)
    hit = np.ones((M, C), bool)
    return u, hit, np.broadcast_to(g[:, None, :], (M, C, 3)).copy()


def straight_approaches(filt: RBPF, candidates: list[Touch]) -> tuple[np.ndarray, np.ndarray]:
    """Automatic candidates as straight approaches, robot frame: ``a - c_0`` (M,3) from the first contact and the
    unit direction (M,3); a vertical descent is ``a - c_0 = (o_x, o_y, h)``, ``d = -z_R``."""
    h = filt.model.scale
    a = np.array([np.asarray(t.start, float) - filt.c0 if t.direction is not None
                  else [t.xy_offset[0], t.xy_offset[1], h] for t in candidates], float)
    d = np.array([t.direction if t.direction is not None else (0.0, 0.0, -1.0) for t in candidates], float)
    return a, d


def _uses_approaches(filt: RBPF) -> bool:
    a = getattr(filt, "approaches", None)
    return a is not None and bool(np.isfinite(np.asarray(a, float)).any())


def expected_approaches(filt: RBPF, scenario: Scenario, candidates: list[Touch], q: np.ndarray) -> np.ndarray:
    """Direction the probe moves into each hypothetical contact (robot frame, unit), (M, C, 3): ``-z_R`` for
    a descent, the planned direction ``d`` of a straight approach; for the operator, into the surface at
    ``Gamma_m`` under ``q``'s rotation,
    ``-R_q^T n(Gamma_m)`` (as :meth:`touchreg.core.simulation.World.approach` does under the truth)."""
    M, C = q.shape
    if scenario.mode == "auto" and any(t.direction is not None for t in candidates):
        return np.broadcast_to(straight_approaches(filt, candidates)[1][:, None, :], (M, C, 3)).copy()
    if scenario.mode == "auto":
        return np.broadcast_to(np.array([0.0, 0.0, -1.0]), (M, C, 3)).copy()
    normal = filt.model.query(np.array([t.surface_point for t in candidates], float)).normal  # (M,3)
    return -np.einsum("mcba,mb->mca", filt.particles.rotation[q], normal)


def hypothetical_entropies(
    anchor: np.ndarray,
    rotation: np.ndarray,
    cov: np.ndarray,
    weights: np.ndarray,
    displacements: np.ndarray,
    model,
    measurement,
    passes: int = 3,
    estimator: str = "kde",
    angular: bool = True,
    approach: np.ndarray | None = None,
    **entropy_kw,
) -> np.ndarray:
    """Entropy (eq. 2) of the set ``Y`` after each of ``B`` hypothetical contacts, in one batch.

    ``anchor, rotation, cov, weights`` describe the ``K`` particles of ``Y``; ``displacements`` (B,3)
    are the hypothetical ``u = c - c_0``. Every (contact, particle) pair is one row of a single
    :func:`contact_update` call (``B*K`` rows); the ``B`` updated sets go through one batched estimator
    call. ``approach`` (B,3), optional: the robot-frame direction the probe moves into each contact
    (the filter's facing term). Returns (B,) entropies.
    """
    u = np.asarray(displacements, float).reshape(-1, 3)
    B, K = len(u), len(anchor)
    if B == 0:
        return np.zeros(0)
    # rows (b, k) by index into the K states and the B displacements: no (B*K, 3, 3) copies
    state_index = np.tile(np.arange(K), B)
    displacement_index = np.repeat(np.arange(B), K)
    if approach is not None:
        approach = np.asarray(approach, float).reshape(-1, 3)
    up = contact_update(anchor, rotation, cov, u, model, measurement, passes, approach, state_index,
                        displacement_index, None if approach is None else displacement_index)
    ll = up.log_likelihood.reshape(B, K)
    lw = np.log(np.maximum(weights, 1e-300))[None] + ll
    w_new = np.exp(lw - lw.max(axis=1, keepdims=True))
    pos = up.position.reshape(B, K, 3)  # p0 + R' u, computed by the update kernel
    Sigma = up.cov.reshape(B, K, 3, 3) if angular else None
    return rbpf_entropy(pos, w_new, Sigma, estimator, **entropy_kw)


def make_selector(method: str, **options) -> EntropySelector:
    """A selector by method name (``METHODS``); ``options`` override the :class:`EntropySelector` fields."""
    presets: dict[str, dict] = {
        "weight": dict(estimator="weight"),
        "gauss": dict(estimator="gauss"),
        "kde": dict(estimator="kde", n=2.0),
        "kde-heavy": dict(estimator="kde-heavy", n=0.5),
        "eig": dict(estimator="kde", pool=8, proxy_only=True, proxy_within=True),
        "weight-targeted": dict(estimator="weight", pool=8, proxy="weight"),
        "kde-targeted": dict(estimator="kde", n=2.0, pool=8, proxy="weight"),
    }
    if method not in presets:
        raise ValueError(f"unknown selection method {method!r}; choose from random, {', '.join(METHODS)}")
    return EntropySelector(name=method, **{**presets[method], **options})
