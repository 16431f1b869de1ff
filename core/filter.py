"""The Rao-Blackwellized particle filter for touch registration (docs/design.md, Estimator: anchor form).

State. The unknown is the rigid map object-from-robot, ``x_O = R x_R + b``. A particle ``j`` holds

* ``anchor[j]`` = ``p0``: the first contact point in object coordinates (the "position" particle),
* ``rotation[j]`` = ``R_bar``: the nominal rotation, and ``cov[j]`` = ``Sigma``: the covariance of the
  rotation error ``delta`` with ``R = Exp([delta]x) R_bar`` (error-state EKF),
* ``log_weight[j]``.

Given a particle, the translation follows: ``b = p0 - R c_0``. The probe position at contact ``t`` is
``p_t(delta) = p0 + Exp([delta]x) R_bar (c_t - c_0)``: the whole path is re-rotated with the rotation
estimate so positions never drift out of step with it.

Measurement. Each contact is one scalar observation of the rotation: the ball centre lies on the model
surface offset by the probe radius, ``h(delta) = d(p_t(delta)) = 0``, with noise variance
``sigma_f^2 + sigma_z^2`` (feature and contact noise) and an outlier term (robust likelihood, 2.2).

One update (2.3 (i)), vectorized over rows:

1. predict ``v = R_i (c_t - c_0)``, ``m = p0 + v``; closest point gives ``d, n``;
   ``H = n^T (-[v]x) = (v x n)^T``;
2. iterated EKF (Gauss-Newton on the manifold): ``y_i = -d_i + H_i delta_i``, ``S_i = H_i Sigma H_i^T + R``,
   ``K_i = Sigma H_i^T / S_i``, ``delta_{i+1} = K_i y_i``;
3. weight: marginal likelihood at the final linearization, ``l += log[(1-eps) N(y; 0, S) + eps/V]``;
4. covariance in Joseph form, ``Sigma <- (I - K H) Sigma (I - K H)^T + K R K^T``; fold ``delta`` into ``R_bar``.

A contact that the outlier term explains (inlier responsibility ``r`` small) updates the rotation with
an inflated noise ``R / r``, so a touch on a fixture cannot drag the estimate. After each contact every
particle's rotation is re-linearized over its whole history (:func:`refine_rotations`).

Resample-move: systematic resampling when the effective sample size falls below a threshold, then
Metropolis-Hastings moves of the anchors with a proposal shaped like each particle's local posterior
over ``p0`` (the marginal of its joint information), the rotation mean carried along by
``E[delta | p0]`` and re-solved, accepted on the Laplace evidence (:func:`move_anchors`). After a
collapse onto a few ancestors this spreads the particles over the true local posterior instead of a
kernel of guessed width.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

import numpy as np

from . import _filter_kernels as FK
from .force_normal import force_normal_log_likelihood
from .free_space import free_space_log_likelihood
from .noise import NoiseGrid, NoisePosterior, history_terms, hypotheses, noise_posterior

LOG_2PI = float(np.log(2.0 * np.pi))


@dataclass(frozen=True)
class MeasurementModel:
    """Contact measurement model (docs/design.md, Estimator).

    ``sigma_f`` is the Gaussian position uncertainty of the mesh features, ``sigma_z`` the contact
    measurement noise; ``outlier_prob`` is the mixture weight ``eps`` of the outlier term, spread
    uniformly over signed distances in ``[-outlier_halfwidth, outlier_halfwidth]``. ``noise_scale`` ``s``
    scales the noise std: the variance is ``s^2 (sigma_f^2 + sigma_z^2)`` (the learned noise's working
    hypothesis, :mod:`touchreg.core.noise`; 1 with a fixed noise model).
    """

    sigma_f: float = 0.3
    sigma_z: float = 0.1
    outlier_prob: float = 0.02
    outlier_halfwidth: float = 20.0

    @property
    def variance(self) -> float:
        return self.noise_scale**2 * self.prior_variance

    @property
    def prior_variance(self) -> float:
        """``V_0 = sigma_f^2 + sigma_z^2``, the variance the model was given."""
        return self.sigma_f**2 + self.sigma_z**2

    # Facing term: a probe approaching along ``a`` can only touch a surface whose outward normal ``n``
    # faces it. Without it a thin sheet is ambiguous: the ball centre on the top face is also "on" the
    # bottom face one thickness lower (seen on object C: confident 1.5-unit z errors).
    facing_floor: float = 0.02
    facing_width: float = 0.15
    noise_scale: float = 1.0
    # Free-space term (touchreg.core.free_space; on with FilterConfig.free_space): a path whose probe would have
    # pushed eta into the first surface it touches has likelihood rho + (1 - rho) Q((eta - g) / w). The floor rho,
    # like eps, is the chance that an approach passes where the model has material (a missed trigger, a part that
    # lacks what the mesh has); the guard g (in noise std) lets a contact lie up to ~3 std past the first surface
    # (noise, detector latency) before the path counts as having gone through it: that much misfit is the
    # point-to-surface term's to score, not counted twice.
    free_space_floor: float = 0.02
    free_space_guard: float = 3.0
    free_space_width: float = 0.5
    # Force-normal term (touchreg.core.force_normal; on with FilterConfig.force_normal): the measured contact force
    # lies within the friction cone, half-angle atan(mu), around the outward normal of the touched surface; past
    # atan(mu) + margin its likelihood falls off over width (rad), to the floor: the chance that a force is no
    # contact normal (a slipping tip, a snag on an edge). mu = 0.4 covers the trials' 0.3 and dry steel on steel.
    force_normal_friction: float = 0.4
    force_normal_margin: float = 0.05
    force_normal_width: float = 0.035
    force_normal_floor: float = 0.05

    @property
    def log_outlier_density(self) -> float:
        return float(np.log(self.outlier_prob / (2.0 * self.outlier_halfwidth)))

    def log_facing(self, cos_normal_approach: np.ndarray) -> np.ndarray:
        """``log[floor + (1 - floor) sigmoid(-cos / width)]`` with ``cos = n . a`` (NaN: no approach known)."""
        c = np.nan_to_num(cos_normal_approach, nan=-np.inf)
        sig = 0.5 * (1.0 + np.tanh(-0.5 * c / self.facing_width))
        return np.log(self.facing_floor + (1.0 - self.facing_floor) * sig)


@dataclass(frozen=True)
class ParticleSchedule:
    """Particle count as contacts accumulate: ``max(floor, initial * decay**(t-1))`` after contact t.

    The count only changes when the filter resamples. The floor is measured, not guessed (30 paired
    trials, random touches, objects A and C): with a floor of 1000 the contacts to truth and the
    false-convergence rate match 3200 throughout (0/90 false) at about half the update time; 400
    needed more contacts on C (19.7 vs 15.4) with 1/30 false declarations, 200 gave 2/30.
    """

    initial: int = 3200
    floor: int = 1000
    decay: float = 0.7

    def count(self, n_contacts: int) -> int:
        n = self.initial * self.decay ** max(n_contacts - 1, 0)
        return int(max(self.floor, min(self.initial, round(n))))


@dataclass(frozen=True)
class FilterConfig:
    measurement: MeasurementModel = field(default_factory=MeasurementModel)
    iekf_passes: int = 3
    ess_threshold: float = 0.5
    # Metropolis-Hastings moves of the anchors after each resampling: log2(J / ESS) of them, at least
    # one and at most ``move_steps``, so a collapse onto few ancestors gets enough moves to spread over
    # the local posterior again (one move left C's translation over-confident in 4/100 trials).
    move_steps: int = 4
    move_scale: float = 1.0  # proposal std in units of the local posterior std of p0
    refine_iterations: int = 3  # batch Gauss-Newton passes over the contact history per update
    # ... of which a particle stops early once its step |delta| falls below this (rad): the next pass would move
    # its rotation by less still (measured: after a contact ~90% of the particles stop after 2 of the 3 passes;
    # 1e-9 rad is 1e-7 mm at a 100 mm lever arm, far below the noise); 0: always all passes
    refine_tol: float = 1e-9
    reassociate: float = 1.0  # re-query a contact's plane when its point moved this many noise sigmas
    schedule: ParticleSchedule = field(default_factory=ParticleSchedule)
    # Lost filter (RBPF docstring): level of the outlier-count test that triggers a restart and blocks
    # the stopping rule, and at most this many restarts per registration (each re-runs every contact).
    consistency_alpha: float = 0.05
    max_restarts: int = 5
    # The fewest contacts explained as outliers that can mark the filter lost (restart, warning, no declaring):
    # one alone fails the test at the 2nd contact (p = 0.04 < 0.05), which is no evidence of a lost mode (the
    # restart already required two).
    min_outliers_lost: int = 2
    # The residual fit test of the stopping rule (core.estimate.fit_test): no declaring while the inlier residuals at
    # the estimate have a chi-square against the model's noise above its 1 - fit_alpha quantile: a pose that fits
    # every contact a little (no outlier) but all of them worse than the noise allows. 0: off.
    fit_alpha: float = 1e-3
    # The stopping rule's noise from the residuals (core.noise.ResidualNoise): the weight, in residuals, of the
    # model's noise as the prior on the contacts' noise; the rule marginalizes the noise its residuals show out of
    # the posterior it tests (a Student-t). 0: off, the model's noise taken at its word.
    residual_noise_dof: float = 0.0
    # ... and that prior's noise (total, mesh units): 0 for the measurement model's; a cell's pooled noise
    # (`touchreg serve --noise-from`) enters the rule here
    residual_noise_sigma: float = 0.0
    # ... and the least the rule narrows the filter's posterior by: its draws' factor sigma / sigma_w is at least
    # this. The particle set approximates the posterior at its working noise; scaled down further it under-covered
    # (contacts of 0.1 against the model's 0.316, declarations at 30-90 contacts: 88-94% within tolerance where 95%
    # was asked; docs/results/noise.md, "The floor"). 0: no floor.
    residual_noise_min_ratio: float = 0.5
    # ... and the most it widens it by while the residuals read cleaner than the working noise (their posterior scale
    # s < sigma_w): its draws' factor is then at most this. With few residuals (the demo part declares at 7-9
    # contacts: 1-3 residual degrees of freedom) the noise posterior is mostly its prior, 63% of it above the model's
    # noise, and draws above 1 made the rule declare later than the fixed model although every residual said the
    # contacts were cleaner (docs/results/noise.md, "The cap"). Residuals noisier than the working noise leave the
    # draws as they are: there the wide draws keep the rule calibrated until a re-run. 0: no cap.
    residual_noise_clean_max_ratio: float = 1.0
    # ... and, above 0, the cap binds only while the residuals' own rms (their sum of squares over n - 6, without the
    # prior) is also below this fraction of the working noise: with few residuals, contacts noisier than the model
    # read cleaner than it now and then, and a cap on every such registration declared falsely where the wide draws
    # would have waited (at contact noise 0.5: 13 of 400 fewer within tolerance; at half the working noise, 1 of
    # 400; docs/results/noise.md, "The cap"). 0: the posterior's scale alone decides.
    residual_noise_clean_rms_ratio: float = 0.5
    # ... and at most this many re-runs of the registration at the noise the residuals show when it lies outside a
    # band about the working noise (core.noise.ResidualNoise.rerun_sigma; the caller, who holds the prior, re-runs)
    max_noise_reruns: int = 4
    # The contact noise learned from the contacts (touchreg.core.noise): noise-scale hypotheses, or None for the
    # measurement model's fixed noise.
    noise: NoiseGrid | None = None
    # Free-space evidence (docs/design.md, Estimator: free space): weigh particles by the paths the probe travelled
    # without a contact (the approach before each contact whose start is known, and guarded moves that missed).
    free_space: bool = False
    # Force-normal evidence (docs/design.md, Estimator: force normal): weigh particles by the angle between each
    # contact's measured force direction and the normal of the surface they put it on.
    force_normal: bool = False

    def to_dict(self) -> dict:
        from dataclasses import asdict

        return asdict(self)


@dataclass
class ParticleSet:
    """Weighted particles, stored as arrays (never one Python object per particle).

    Besides the state, each particle keeps the local plane of every contact it has absorbed
    (``d(x) ~ n . x - o`` linearized at ``lin_point``), so the rotation can be re-linearized over the
    whole history without new mesh queries (:func:`refine_rotations`).
    """

    anchor: np.ndarray  # (J,3) first-contact position p0 in object coordinates
    rotation: np.ndarray  # (J,3,3) nominal rotation R_bar (object-from-robot)
    cov: np.ndarray  # (J,3,3) covariance of the rotation error (rad^2)
    log_weight: np.ndarray  # (J,)
    info: np.ndarray  # (J,6,6) information about (p0, delta) from prior and contacts (move proposals)
    prior_rotation: np.ndarray  # (J,3,3) mean of the particle's rotation prior
    plane_n: np.ndarray  # (J,T,3) contact planes: normal ...
    plane_o: np.ndarray  # (J,T)   ... and offset
    lin_point: np.ndarray  # (J,T,3) where each plane was linearized (object frame)
    noise: np.ndarray  # (J,T) effective variance of each contact (R / inlier responsibility)
    log_evidence: np.ndarray  # (J,) Laplace log p(z_0:t | p0) of each particle's anchor

    def __len__(self) -> int:
        return len(self.log_weight)

    @property
    def weights(self) -> np.ndarray:
        lw = self.log_weight - self.log_weight.max()
        w = np.exp(lw)
        return w / w.sum()

    def ess(self) -> float:
        w = self.weights
        return float(1.0 / np.sum(w * w))

    def take(self, idx: np.ndarray) -> ParticleSet:
        return ParticleSet(*(np.array(getattr(self, f.name)[idx]) for f in fields(self)))

    def positions(self, displacement: np.ndarray) -> np.ndarray:
        """Probe positions in object coordinates for a robot-frame displacement from the first contact."""
        return self.anchor + np.einsum("jab,b->ja", self.rotation, displacement)

    def translations(self, c0: np.ndarray) -> np.ndarray:
        """``b = p0 - R_bar c_0`` per particle."""
        return self.anchor - np.einsum("jab,b->ja", self.rotation, c0)

    def append_plane(self, normal: np.ndarray, offset: np.ndarray, point: np.ndarray, noise: np.ndarray) -> None:
        self.plane_n = np.concatenate([self.plane_n, normal[:, None]], axis=1)
        self.plane_o = np.concatenate([self.plane_o, offset[:, None]], axis=1)
        self.lin_point = np.concatenate([self.lin_point, point[:, None]], axis=1)
        self.noise = np.concatenate([self.noise, noise[:, None]], axis=1)


@dataclass(frozen=True)
class ContactUpdate:
    """Per-row result of :func:`contact_update`."""

    rotation: np.ndarray  # (N,3,3) posterior nominal rotation
    cov: np.ndarray  # (N,3,3) posterior rotation covariance
    log_likelihood: np.ndarray  # (N,) robust marginal log-likelihood of the contact
    inlier_prob: np.ndarray  # (N,) responsibility of the inlier term
    distance: np.ndarray  # (N,) signed distance at the prior prediction (the residual before update)
    gradient: np.ndarray  # (N,6) d(distance)/d(p0, delta) at the final linearization
    noise: np.ndarray  # (N,) effective measurement variance used (R / r)
    plane_normal: np.ndarray  # (N,3) local plane of the contact at the final linearization point ...
    plane_offset: np.ndarray  # (N,)  ... d(x) ~ n . x - o
    lin_point: np.ndarray  # (N,3)
    position: np.ndarray | None = None  # (N,3) probe position under the posterior rotation, p0 + R' u


def contact_update(
    anchor: np.ndarray,
    rotation: np.ndarray,
    cov: np.ndarray,
    displacement: np.ndarray,
    model,
    measurement: MeasurementModel,
    passes: int = 3,
    approach: np.ndarray | None = None,
    state_index: np.ndarray | None = None,
    displacement_index: np.ndarray | None = None,
    approach_index: np.ndarray | None = None,
) -> ContactUpdate:
    """One contact's iterated-EKF rotation update and marginal weight, for N rows at once.

    Per row (steps 1-4 of the module docstring): ``v = R_i u``, ``m = p0 + v``, ``d, n`` at ``m``,
    ``H = (v x n)^T``, ``y = -d + H delta_i``, ``S = H Sigma H^T + R``, robust responsibility ``r``,
    ``K = Sigma H^T / (H Sigma H^T + R / r)``, ``delta_{i+1} = K y``; Joseph-form covariance; the weight
    ``log[(1-eps) N(y; 0, S) + eps/V]`` at the final linearization.

    ``displacement`` (N,3) is ``c_t - c_0`` in robot coordinates, one per row. ``model`` is a
    :class:`touchreg.core.geometry.MeshModel` (signed distance to the probe-offset surface).
    ``approach`` ((3,) or (N,3), robot frame, unit; optional) is the direction the probe moved into the
    contact; the weight then includes the facing term of :meth:`MeasurementModel.log_facing`.

    Row indirection (motion selection's ``M*C*K`` hypothetical updates, without copying the states):
    with ``state_index`` (N,), row ``i`` is state ``state_index[i]`` of ``anchor, rotation, cov``; with
    ``displacement_index`` (N,), its displacement is ``displacement[displacement_index[i]]``; with
    ``approach_index`` (N,), its approach is ``approach[approach_index[i]]`` (``approach`` then (A,3)).

    Compiled (``_filter_kernels.iekf_rows``; the numpy reference is ``tests/core/reference_filter.py``);
    a pass whose point moved less than its previous query's certified radius reuses that nearest
    primitive without a tree traversal (exact).
    """
    anchor = np.ascontiguousarray(anchor, dtype=float)
    rotation = np.ascontiguousarray(rotation, dtype=float)
    cov = np.ascontiguousarray(cov, dtype=float)
    displacement = np.ascontiguousarray(np.asarray(displacement, float).reshape(-1, 3))
    si = np.arange(len(anchor)) if state_index is None else np.ascontiguousarray(state_index, dtype=np.int64)
    n_rows = len(si)
    if displacement_index is None:
        if len(displacement) != n_rows:
            raise ValueError(f"need one displacement per row ({n_rows}), got {len(displacement)}")
        ui = np.arange(n_rows)
    else:
        ui = np.ascontiguousarray(displacement_index, dtype=np.int64)
    rot_new = np.empty((n_rows, 3, 3))
    cov_new = np.empty((n_rows, 3, 3))
    log_lik = np.empty(n_rows)
    r = np.empty(n_rows)
    d0 = np.empty(n_rows)
    gradient = np.empty((n_rows, 6))
    noise = np.empty(n_rows)
    offset = np.empty(n_rows)
    m = np.empty((n_rows, 3))
    pos = np.empty((n_rows, 3))
    if approach is None:
        a, ai = np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    else:
        a = np.ascontiguousarray(np.asarray(approach, float).reshape(-1, 3))
        if approach_index is not None:
            ai = np.ascontiguousarray(approach_index, dtype=np.int64)
        elif len(a) == 1:
            ai = np.zeros(n_rows, dtype=np.int64)
        elif len(a) == n_rows:
            ai = np.arange(n_rows)
        else:
            raise ValueError(f"need one approach, or one per row ({n_rows}), got {len(a)}")
    if n_rows:
        kernel = model.pick_kernel(FK.iekf_rows, FK.iekf_rows_serial, n_rows)
        # by the Morton code of the first-pass points, as MeshModel.query_order
        order = model.order_by_code(FK.first_pass_codes(anchor, rotation, si, displacement, ui, model.bounds[0],
                                                        model.morton_inv_cell))
        kernel(order, anchor, rotation, cov, si, displacement, ui, a, ai, int(passes),
               measurement.variance, float(np.log1p(-measurement.outlier_prob)), measurement.log_outlier_density,
               measurement.facing_floor, measurement.facing_width, *model.kernel_args(), rot_new, cov_new,
               log_lik, r, d0, gradient, noise, offset, m, pos)
    return ContactUpdate(rot_new, cov_new, log_lik, r, d0, gradient, noise, gradient[:, :3], offset, m, pos)


def refine_rotations(
    ps: ParticleSet,
    displacements: np.ndarray,
    prior_info_rotation: np.ndarray,
    prior_info_anchor: np.ndarray,
    measurement: MeasurementModel,
    model,
    iterations: int = 2,
    reassociate: float = np.inf,
    approaches: np.ndarray | None = None,
    step_tol: float = 0.0,
    evidence: bool = True,
) -> int:
    """Batch Gauss-Newton re-linearization of every particle's rotation over all its contacts.

    A sequential EKF freezes each contact's information at the linearization point of its time; with
    10-20 deg of initial uncertainty and long lever arms those early points are wrong, and the filter
    ends up confident about a biased rotation. Here each particle's rotation Gaussian is recomputed as
    the Laplace approximation of ``p(delta | p0, contacts)``: minimize
    ``e^T S0^-1 e + sum_t (n_t . (p0 + R u_t) - o_t)^2 / R_t`` with ``e = Log(R R0^T)`` (prior) over
    the stored contact planes (robust weights ``R_t`` by IRLS), then
    ``Sigma = (S0^-1 + sum_t H_t^T H_t / R_t)^-1``. Contacts whose predicted point moved more than
    ``reassociate`` from where their plane was taken are re-queried (another facet may now be
    nearest). A particle stops iterating once its Gauss-Newton step ``|delta|`` is below ``step_tol``
    (at most ``iterations``; the covariance and evidence then come from its last linearization, as after
    the last iteration). Also sets the joint information of (p0, delta) and the Laplace log-evidence
    ``log p(z_0:t | p0)`` of every particle (used by the move step); without ``evidence`` those two are left
    NaN (the move step refuses them): an update that does not resample never reads them before the next
    re-linearization overwrites them, and they are a third of the cost (a log-mixture and a facing term per
    contact). Returns the number of re-queried (particle, contact) pairs.
    """
    J, T = len(ps), len(displacements)
    _writable(ps, ("anchor", "rotation", "prior_rotation", "plane_n", "plane_o", "lin_point"))
    cov = np.empty((J, 3, 3))
    noise = np.empty((J, T))
    info = np.empty((J, 6, 6)) if evidence else np.full((J, 6, 6), np.nan)
    log_ev = np.empty(J)
    requeried = np.zeros(J, dtype=np.int64)
    kernel = model.pick_kernel(FK.refine, FK.refine_serial, J * max(T, 1))
    kernel(ps.anchor, ps.rotation, ps.prior_rotation,
           *_history_args(ps, displacements, prior_info_rotation, prior_info_anchor, measurement, model, iterations,
                          reassociate, approaches, step_tol),
           cov, noise, info, log_ev, requeried, bool(evidence))
    ps.cov, ps.noise, ps.info, ps.log_evidence = cov, noise, info, log_ev
    return int(requeried.sum())


def _writable(ps: ParticleSet, names: tuple[str, ...]) -> None:
    """Make the named fields C-contiguous writable float64 arrays (the kernels write into them)."""
    for name in names:
        a = getattr(ps, name)
        if not (a.flags.c_contiguous and a.flags.writeable and a.dtype == np.float64):
            setattr(ps, name, np.array(a, dtype=np.float64, order="C"))


def _history_args(ps, displacements, prior_info_rotation, prior_info_anchor, measurement, model, iterations,
                  reassociate, approaches, step_tol=0.0) -> tuple:
    """The arguments the batch Gauss-Newton kernels (refine, move) share, from ``U`` to the geometry."""
    U = np.ascontiguousarray(np.asarray(displacements, float).reshape(-1, 3))
    T = len(U)
    if ps.plane_n.shape[1] != T:
        raise ValueError(f"particles hold {ps.plane_n.shape[1]} contact planes for {T} displacements")
    if approaches is None:
        approaches = np.full((T, 3), np.nan)
    approaches = np.ascontiguousarray(np.asarray(approaches, float).reshape(T, 3))
    has_approach = np.isfinite(approaches).all(axis=1)
    P0 = np.ascontiguousarray(prior_info_rotation, dtype=float)
    P0_anchor = np.ascontiguousarray(prior_info_anchor, dtype=float)
    tol2 = float(reassociate) ** 2 if np.isfinite(reassociate) else np.inf
    return (U, approaches, has_approach, ps.plane_n, ps.plane_o, ps.lin_point, P0, P0_anchor,
            float(np.linalg.slogdet(P0)[1]), int(iterations), tol2, float(step_tol) ** 2, measurement.variance,
            float(np.log1p(-measurement.outlier_prob)), measurement.log_outlier_density, measurement.facing_floor,
            measurement.facing_width, *model.kernel_args())


def move_anchors(
    ps: ParticleSet,
    displacements: np.ndarray,
    prior_info_rotation: np.ndarray,
    prior_info_anchor: np.ndarray,
    measurement: MeasurementModel,
    model,
    rng: np.random.Generator,
    scale: float = 1.0,
    iterations: int = 2,
    reassociate: float = np.inf,
    anchor_region=None,
    approaches: np.ndarray | None = None,
    step_tol: float = 0.0,
    log_extra=None,
    extra: np.ndarray | None = None,
) -> float:
    """Metropolis-Hastings move of every anchor (resample-move; Gilks & Berzuini 2001).

    Proposal ``p0' = p0 + N(0, scale^2 C)`` with ``C`` the local marginal posterior covariance of p0
    (from the joint information), the rotation mean carried along by ``E[delta | p0]`` and then
    re-solved (the batch Gauss-Newton of :func:`refine_rotations`, on a copy of the particle's contact
    planes); accepted with probability ``min(1, p(z | p0') / p(z | p0))`` using the Laplace evidence.
    The move leaves the posterior invariant, so after a collapse onto a few ancestors the particles
    spread over the true local posterior instead of a kernel of guessed width. ``anchor_region``
    (points -> bool), the support of the uniform anchor prior, rejects proposals that leave it.
    Compiled as one step per particle (``_filter_kernels.move``: re-solve, accept, write back in place);
    ``step_tol`` as in :func:`refine_rotations`. ``log_extra(anchor, rotation) -> (J,)``: a further log-likelihood
    factor of the target, evaluated at the re-solved state (the free-space terms of the past paths): the
    proposals are then re-solved on a copy and accepted on ``p(z | p0') f(p0') / (p(z | p0) f(p0))``; ``extra``
    (J,), if given, holds ``log_extra`` of the current states and is kept up to date (steps share it).
    Returns the acceptance rate.
    """
    J = len(ps)
    if np.isnan(ps.log_evidence).any():
        raise ValueError("the particles' evidence was not computed (refine_rotations(..., evidence=False)): "
                         "re-linearize them with it before a move")
    _writable(ps, ("anchor", "rotation", "prior_rotation", "plane_n", "plane_o", "lin_point", "cov", "noise",
                   "info", "log_evidence"))
    prop = replace(ps)  # roughen replaces prop's anchor and rotation, ps keeps its own
    roughen(prop, np.ones(J, bool), scale, rng)
    log_u = np.log(rng.random(J))
    allowed = np.ones(J, bool) if anchor_region is None else np.asarray(anchor_region(prop.anchor), bool)
    accepted = np.zeros(J, bool)
    kernel = model.pick_kernel(FK.move, FK.move_serial, J * max(len(displacements), 1))
    # with a further factor the kernel re-solves every allowed proposal into a copy (log u = -inf: it keeps them
    # all), and the Metropolis-Hastings test on the whole target is made here
    into = ps if log_extra is None else ps.take(np.arange(J))
    kernel(prop.anchor, prop.rotation, allowed, log_u if log_extra is None else np.full(J, -np.inf), into.anchor,
           into.rotation, into.prior_rotation,
           *_history_args(into, displacements, prior_info_rotation, prior_info_anchor, measurement, model,
                          iterations, reassociate, approaches, step_tol),
           into.cov, into.noise, into.info, into.log_evidence, accepted)
    if log_extra is not None and accepted.any():
        i = np.flatnonzero(accepted)
        extra_new = log_extra(into.anchor[i], into.rotation[i])
        extra_old = log_extra(ps.anchor[i], ps.rotation[i]) if extra is None else extra[i]
        log_ratio = into.log_evidence[i] + extra_new - ps.log_evidence[i] - extra_old
        accepted[i] = log_u[i] < log_ratio
        for name in _MOVED:
            getattr(ps, name)[accepted] = getattr(into, name)[accepted]
        if extra is not None:
            extra[i[accepted[i]]] = extra_new[accepted[i]]
    return float(accepted.mean())


# what a move writes into an accepted particle
_MOVED = ("anchor", "rotation", "plane_n", "plane_o", "lin_point", "cov", "noise", "info", "log_evidence")


def systematic_resample(weights: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Systematic resampling: ``n`` ancestor indices, unbiased (E[count_j] = n w_j), low variance."""
    positions = (rng.random() + np.arange(n)) / n
    cdf = np.cumsum(weights)
    cdf[-1] = 1.0
    return np.searchsorted(cdf, positions, side="right").clip(0, len(weights) - 1)


def residual_resample(weights: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Residual resampling: ``floor(n w)`` copies deterministically, the rest multinomially."""
    counts = np.floor(n * weights).astype(int)
    rest = n - counts.sum()
    if rest > 0:
        resid = n * weights - counts
        counts += rng.multinomial(rest, resid / resid.sum())
    return np.repeat(np.arange(len(weights)), counts)


def roughen(particles: ParticleSet, jitter: np.ndarray, h: float, rng: np.random.Generator) -> None:
    """Move the anchors of rows ``jitter`` (bool mask) by ``N(0, h^2 C)`` with ``C`` the local
    marginal posterior covariance of ``p0``, and shift their rotation means by ``E[delta | p0]``.

    With the joint information ``[[L_pp, L_pr], [L_rp, L_rr]]`` of (p0, delta), the marginal
    information of p0 is ``L_pp - L_pr L_rr^-1 L_rp`` and the conditional mean of delta moves by
    ``-L_rr^-1 L_rp dp0`` (Gaussian conditioning).
    """
    idx = np.flatnonzero(jitter)
    if len(idx) == 0 or h <= 0:
        return
    z = rng.standard_normal((len(idx), 3))
    # Compiled (3x3 Cholesky solves per row; the numpy form is tests/core/reference_filter.py), on copies so
    # that a failure leaves the particles as they were.
    anchor = np.array(particles.anchor, dtype=np.float64, order="C")
    rotation = np.array(particles.rotation, dtype=np.float64, order="C")
    bad = FK.roughen_rows(idx, np.ascontiguousarray(particles.info, dtype=float), z, float(h), anchor, rotation)
    if bad:
        raise np.linalg.LinAlgError(f"{bad} particles have a joint information that is not positive definite")
    particles.anchor, particles.rotation = anchor, rotation


@dataclass(frozen=True)
class UpdateReport:
    """What one contact did to the filter."""

    n_contacts: int
    log_marginal: float  # log p(z_t | z_0:t-1), robust
    inlier_prob: float  # posterior probability that this contact is an inlier
    ess: float  # effective sample size before resampling
    resampled: bool
    n_particles: int
    restarted: bool = False  # the filter was found lost and re-run from its prior (:meth:`RBPF.restart`)


class RBPF:
    """The registration filter: a particle set plus the contacts it has absorbed (robot frame).

    Pure computation: no I/O. ``update`` absorbs one contact; ``particles`` and ``contacts`` are the
    state (``snapshot`` copies them). Initialization lives in :mod:`touchreg.core.prior`.

    Lost filter. A particle set can lose the true mode (resampling onto a wrong one early) and then
    explain every contradicting contact with the outlier term: the filter ends up confident and wrong.
    Under the measurement model the number of contacts the outlier term explains is
    ``~ Binomial(T, eps)``; :meth:`consistency` tests the posterior's count against it. When the test
    fails on a new outlier, ``update`` re-runs the filter from its prior particles over all contacts and
    merges the two particle sets by their marginal likelihoods (:meth:`restart`); the stopping rule
    refuses to declare while the test fails (:func:`touchreg.core.estimate.uncertainty`).
    """

    def __init__(
        self,
        model,
        particles: ParticleSet,
        first_contact: np.ndarray,
        config: FilterConfig | None = None,
        rng: np.random.Generator | None = None,
        prior_info_rotation: np.ndarray | None = None,
        prior_info_anchor: np.ndarray | None = None,
        anchor_region=None,
    ):
        self.model = model
        self.config = config or FilterConfig()
        self.rng = rng if rng is not None else np.random.default_rng()
        self.particles = particles
        self.contacts: list[np.ndarray] = [np.asarray(first_contact, dtype=float).copy()]
        # approach direction of each contact (robot frame, unit), NaN where unknown
        self.approaches: list[np.ndarray] = [np.full(3, np.nan)]
        # where the straight approach to each contact began (robot frame), NaN where unknown, and the guarded moves
        # that found no contact, (start, unit direction, length): the free paths (docs/design.md, free space)
        self.starts: list[np.ndarray] = [np.full(3, np.nan)]
        self.missed: list[tuple[np.ndarray, np.ndarray, float]] = []
        # the measured force direction at each contact (robot frame, unit: the part's push on the tip), NaN where
        # unknown (docs/design.md, force normal)
        self.forces: list[np.ndarray] = [np.full(3, np.nan)]
        self.history: list[UpdateReport] = []
        self.prior_info_rotation = (
            np.linalg.inv(particles.cov[0]) if prior_info_rotation is None else prior_info_rotation
        )
        self.prior_info_anchor = np.zeros((3, 3)) if prior_info_anchor is None else prior_info_anchor
        self.anchor_region = anchor_region  # support of the anchor prior (points -> bool), or None
        # The prior sample (shared by snapshots, never modified) and the running estimate of the
        # marginal likelihood log p(z_1:t | z_0): what a restart starts from and is weighed by.
        self.prior_particles = particles.take(np.arange(len(particles)))
        self.log_likelihood = 0.0
        self.recover = True  # restart when lost (off inside a restart's own run)
        self.restarts = 0
        self.noise_reruns = 0  # re-runs at another noise behind this filter (core.prior.rerun_if_noise_differs)
        self._outliers_at_restart = self.config.min_outliers_lost - 1  # restart only when the count exceeds this
        # learned noise: the index of the working hypothesis k* (its scale is config.measurement.noise_scale)
        self.noise_index = None if self.config.noise is None else self.config.noise.index_one
        if self.config.noise is not None and self.config.measurement.noise_scale != 1.0:
            raise ValueError("a filter with a learned noise model starts at noise_scale 1 (the model as given)")

    @property
    def c0(self) -> np.ndarray:
        return self.contacts[0]

    @property
    def n_contacts(self) -> int:
        return len(self.contacts)

    @property
    def approach_array(self) -> np.ndarray | None:
        """(T,3) approach directions, or None when none is known (skips the facing term)."""
        a = np.asarray(self.approaches)
        return None if np.isnan(a).all() else a

    @property
    def displacements(self) -> np.ndarray:
        """(T,3) robot-frame displacements ``c_t - c_0`` of all contacts (the first is zero)."""
        return np.asarray(self.contacts) - self.c0

    def free_paths(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(start (K,3), direction (K,3), length (K,))``, robot frame: every stretch the probe travelled without a
        contact — the approach to each contact whose start is known (to the contact, along its approach direction,
        or straight from the start when none was given) and each guarded move that missed."""
        S, U, L = [], [], []
        for c, a, s in zip(self.contacts, self.approaches, self.starts, strict=True):
            if np.isnan(s).any():
                continue
            u, length = _approach_path(c, a, s)
            S.append(s)
            U.append(u)
            L.append(length)
        for s, u, length in self.missed:
            S.append(s)
            U.append(u)
            L.append(length)
        return np.reshape(S, (-1, 3)), np.reshape(U, (-1, 3)), np.asarray(L, float)

    def log_free_space(self, anchor: np.ndarray, rotation: np.ndarray, paths=None) -> np.ndarray:
        """(J,) free-space log-likelihood of the states ``(anchor, rotation)`` over ``paths`` (default: every free
        path, :meth:`free_paths`) (:func:`touchreg.core.free_space.free_space_log_likelihood`)."""
        S, U, L = self.free_paths() if paths is None else paths
        return free_space_log_likelihood(self.model, anchor, rotation, self.c0, S, U, L, self.config.measurement)

    @property
    def uses_free_space(self) -> bool:
        """The free-space term is on and some path is known (the move step's target then includes it)."""
        return self.config.free_space and (not np.isnan(np.asarray(self.starts)).all() or bool(self.missed))

    def log_force_normal(self, anchor: np.ndarray, rotation: np.ndarray, contacts=None) -> np.ndarray:
        """(J,) force-normal log-likelihood of the states ``(anchor, rotation)`` over the contacts with indices
        ``contacts`` (default: all; those without a force direction count nothing)
        (:func:`touchreg.core.force_normal.force_normal_log_likelihood`)."""
        c, f = np.asarray(self.contacts), np.asarray(self.forces)
        if contacts is not None:
            c, f = c[contacts], f[contacts]
        return force_normal_log_likelihood(self.model, anchor, rotation, self.c0, c, f, self.config.measurement)

    @property
    def uses_force_normal(self) -> bool:
        """The force-normal term is on and some contact's force direction is known."""
        return self.config.force_normal and not np.isnan(np.asarray(self.forces)).all()

    def _log_extra(self, anchor: np.ndarray, rotation: np.ndarray) -> np.ndarray:
        """The terms beyond the contacts' distances that the resample-move target includes: free space and force
        normal, where on and known."""
        out = np.zeros(len(anchor))
        if self.uses_free_space:
            out = out + self.log_free_space(anchor, rotation)
        if self.uses_force_normal:
            out = out + self.log_force_normal(anchor, rotation)
        return out

    def _reweigh_free(self, path) -> tuple[float, float]:
        """``w_j <- w_j f_j`` for one free path (no resampling); returns (log mean f under the previous weights,
        the effective sample size after)."""
        ps = self.particles
        return self._reweigh(self.log_free_space(ps.anchor, ps.rotation, tuple(np.reshape(x, (1, -1)) for x in path)))

    def _reweigh(self, log_f: np.ndarray) -> tuple[float, float]:
        """``w_j <- w_j exp(log_f_j)`` (no resampling); returns (log mean of ``exp(log_f)`` under the previous
        weights, the effective sample size after)."""
        ps = self.particles
        w_prev = ps.weights
        top = float(log_f.max())
        log_marg = float(np.log(np.sum(w_prev * np.exp(log_f - top)))) + top
        ps.log_weight = ps.log_weight + log_f
        ps.log_weight -= ps.log_weight.max()
        self.log_likelihood += log_marg
        return log_marg, ps.ess()

    def set_first_start(self, start: np.ndarray) -> None:
        """Where the approach to the first contact began (robot frame): with the free-space term on, the particles
        are weighed by its free path (the first contact's own approach direction, or straight from the start)."""
        start = _finite3(start, "start")
        self.starts[0] = start
        if self.config.free_space:
            u, length = _approach_path(self.contacts[0], self.approaches[0], start)
            self._reweigh_free((start, u, np.array([length])))

    def set_first_force(self, direction: np.ndarray) -> None:
        """The force direction measured at the first contact (robot frame): with the force-normal term on, the
        particles are weighed by it."""
        self.forces[0] = _unit(_finite3(direction, "force direction"), "a force direction")
        if self.config.force_normal:
            ps = self.particles
            self._reweigh(self.log_force_normal(ps.anchor, ps.rotation, [0]))

    def miss(self, start: np.ndarray, direction: np.ndarray, length: float) -> UpdateReport | None:
        """A guarded move from ``start`` (robot frame) along ``direction`` that travelled ``length`` without a
        contact. With the free-space term on (``FilterConfig.free_space``) every particle is weighed by it,
        ``w_j <- w_j f(eta_j)`` (particles whose part the swept probe crosses lose weight), and the set is
        resampled and moved when its effective sample size falls as after a contact; returns what that did (no
        inlier probability: NaN). Off, the path is only recorded (None)."""
        start, direction = _finite3(start, "start"), _unit(_finite3(direction, "direction"))
        length = float(length)
        if not (np.isfinite(length) and length >= 0.0):
            raise ValueError(f"miss length must be finite and >= 0, got {length}")
        self.missed.append((start, direction, length))
        if not self.config.free_space:
            return None
        log_marg, ess = self._reweigh_free((start, direction, np.array([length])))
        target = self.config.schedule.count(self.n_contacts)
        resampled = ess < self.config.ess_threshold * len(self.particles) or target < len(self.particles)
        if resampled:
            self._resample(target)
        return UpdateReport(self.n_contacts, log_marg, float("nan"), ess, resampled, len(self.particles))

    def current_positions(self) -> np.ndarray:
        """Probe positions at the latest contact, object frame: ``p0 + R_bar (c_t - c_0)``."""
        return self.particles.positions(self.contacts[-1] - self.c0)

    def update(self, contact: np.ndarray, approach: np.ndarray | None = None,
               start: np.ndarray | None = None, force_direction: np.ndarray | None = None) -> UpdateReport:
        """Absorb one contact (ball-centre position in robot coordinates), optionally with the direction
        the probe approached it from (robot frame; e.g. -z for a descending probe, or minus the
        measured contact force direction) and the point ``start`` (robot frame) where its straight approach
        began: with ``FilterConfig.free_space`` the weight then includes the free-space term of that path,
        evaluated at the updated rotation (None: unknown, no term). ``force_direction``: the measured contact force
        (robot frame, the part's push on the tip); with ``FilterConfig.force_normal`` the weight then includes the
        force-normal term of this contact at the updated rotation (None: unknown, no term).

        The new contact is weighed and associated by the iterated EKF (:func:`contact_update`); then
        every particle's rotation is re-linearized over its whole history (:func:`refine_rotations`).
        """
        contact = np.asarray(contact, dtype=float).reshape(3)
        if not np.all(np.isfinite(contact)):
            raise ValueError(f"contact position must be finite, got {contact}")
        ps = self.particles
        cfg = self.config
        disp = np.broadcast_to(contact - self.c0, ps.anchor.shape)
        if approach is not None:
            approach = np.asarray(approach, float).reshape(3)
            approach = approach / np.linalg.norm(approach)
        start = np.full(3, np.nan) if start is None else _finite3(start, "start")
        force = (np.full(3, np.nan) if force_direction is None
                 else _unit(_finite3(force_direction, "force direction"), "a force direction"))
        up = contact_update(ps.anchor, ps.rotation, ps.cov, disp, self.model, cfg.measurement, cfg.iekf_passes,
                            approach)
        log_lik = up.log_likelihood
        if cfg.free_space and not np.isnan(start).any():  # times f(eta_j) of the approach, at the updated rotation
            u, length = _approach_path(contact, approach, start)
            log_lik = log_lik + self.log_free_space(ps.anchor, up.rotation, (start[None], u[None], np.array([length])))
        if cfg.force_normal and force_direction is not None:  # times g(theta_j) of this contact's force
            log_lik = log_lik + force_normal_log_likelihood(self.model, ps.anchor, up.rotation, self.c0, contact[None],
                                                            force[None], cfg.measurement)
        w_prev = ps.weights
        lmax = float(log_lik.max())
        lik = np.exp(log_lik - lmax)
        log_marg = float(np.log(np.sum(w_prev * lik))) + lmax
        inlier = float(np.sum(w_prev * lik * up.inlier_prob) / np.sum(w_prev * lik))
        ps.rotation = up.rotation
        ps.cov = up.cov
        ps.log_weight = ps.log_weight + log_lik
        ps.log_weight -= ps.log_weight.max()
        ps.append_plane(up.plane_normal, up.plane_offset, up.lin_point, up.noise)
        self.contacts.append(contact)
        self.approaches.append(np.full(3, np.nan) if approach is None else approach)
        self.starts.append(start)
        self.forces.append(force)
        self.log_likelihood += log_marg
        grid = cfg.noise
        target = cfg.schedule.count(self.n_contacts)
        if grid is None or len(grid.scales) == 1:
            # The batch re-linearization changes no weight and draws nothing, and each particle's is its own: so
            # whether to resample is known before it, and when the set is resampled only the ancestors need it
            # (the same numbers as re-linearizing every particle and then resampling, for fewer particles).
            ess = ps.ess()
            resampled = ess < cfg.ess_threshold * len(ps) or target < len(ps)
            if resampled:
                steps = self._move_steps(ps)
                ancestors = systematic_resample(ps.weights, target, self.rng)
                unique, copies = np.unique(ancestors, return_inverse=True)
                ps = ps.take(unique)
            # the evidence and the joint information only feed a move: now, or after a miss (free space on)
            self._refine(ps, evidence=resampled or cfg.free_space)
            if resampled:
                self._move(ps.take(copies), steps)
        else:
            self._refine(ps)
            k = self.noise_posterior().working_choice()
            wider = False
            if k != self.noise_index:
                wider = k > self.noise_index
                self.set_noise_index(k)
            ps = self.particles
            ess = ps.ess()
            # (after a move to a wider noise the set is narrower than its new target: resample-move spreads it)
            resampled = ess < cfg.ess_threshold * len(ps) or target < len(ps) or wider
            if resampled:
                self._resample(target)
        restarted = False
        # Only a contact the predictive calls an outlier can make a consistent posterior inconsistent
        # (and the count test costs a pass over every particle's contacts).
        if self.recover and inlier < 0.5 and self.restarts < self.config.max_restarts:
            counts = self.consistency()
            # (the count exceeds the one at the last restart, itself at least min_outliers_lost - 1)
            if counts[0] > self._outliers_at_restart and not self.is_consistent(counts=counts):
                self.restart()
                restarted = True
                self._outliers_at_restart = max(self.consistency()[0], self.config.min_outliers_lost - 1)
        report = UpdateReport(self.n_contacts, log_marg, inlier, ess, resampled, len(self.particles), restarted)
        self.history.append(report)
        return report

    def noise_posterior(self) -> NoisePosterior | None:
        """The posterior over the noise-scale hypotheses and the pose mixture it implies (:mod:`touchreg.core.noise`),
        or None with a fixed noise model."""
        grid = self.config.noise
        if grid is None:
            return None
        ps = self.particles
        m = self.config.measurement
        terms = history_terms(ps.anchor, ps.rotation, ps.prior_rotation, ps.plane_n, ps.plane_o, self.displacements)
        scales = np.asarray(grid.scales, float)
        hyp = hypotheses(terms, self.prior_info_rotation, scales**2 * m.prior_variance, m.outlier_prob,
                         m.log_outlier_density)
        return noise_posterior(ps.weights, hyp.log_evidence, grid.log_prior, self.noise_index, ps.cov, hyp,
                               scales * np.sqrt(m.prior_variance))

    def posterior_weights(self) -> np.ndarray:
        """(J,) particle weights of the pose posterior: the working weights, marginalized over the noise
        hypotheses when the noise is learned."""
        post = self.noise_posterior()
        return self.particles.weights if post is None else post.particle_weights

    def set_noise_index(self, k: int) -> None:
        """Run with noise hypothesis ``k`` from now on: re-solve every particle's rotation under ``V_k`` over its
        history and reweight it by the ratio of its Laplace evidences, ``w_j <- w_j p(z | p0_j, k) / p(z | p0_j,
        k*)`` (importance sampling: the set then targets ``p(p0 | z, k)``); the marginal-likelihood estimate
        moves by ``log sum_j w_j p(z | p0_j, k) / p(z | p0_j, k*)``."""
        grid = self.config.noise
        m = replace(self.config.measurement, noise_scale=float(grid.scales[k]))
        self.config = replace(self.config, measurement=m)
        ps = self.particles
        w = ps.weights
        old = np.array(ps.log_evidence, dtype=float)
        self._refine(ps)  # (under V_k: the config now holds it)
        dl = ps.log_evidence - old
        top = float(dl.max())
        self.log_likelihood += float(np.log(np.sum(w * np.exp(dl - top)))) + top
        ps.log_weight = ps.log_weight + dl
        ps.log_weight -= ps.log_weight.max()
        self.noise_index = int(k)

    @property
    def reassociate_distance(self) -> float:
        """Re-query a stored contact plane once its predicted point moved this far (mesh units)."""
        return self.config.reassociate * float(np.sqrt(self.config.measurement.variance))

    def _refine(self, ps: ParticleSet, evidence: bool = True) -> None:
        cfg = self.config
        refine_rotations(ps, self.displacements, self.prior_info_rotation, self.prior_info_anchor, cfg.measurement,
                         self.model, cfg.refine_iterations, self.reassociate_distance, self.approach_array,
                         cfg.refine_tol, evidence)

    def _move_steps(self, ps: ParticleSet) -> int:
        """Resample-move steps: ``log2(J / ESS)``, at least one, at most ``move_steps``."""
        return int(np.clip(np.round(np.log2(len(ps) / max(ps.ess(), 1.0))), 1, self.config.move_steps))

    def _resample(self, n: int) -> None:
        ps = self.particles
        steps = self._move_steps(ps)
        self._move(ps.take(systematic_resample(ps.weights, n, self.rng)), steps)

    def _move(self, new: ParticleSet, steps: int) -> None:
        """The resampled set ``new``: equal weights, then ``steps`` resample-move steps; it becomes the filter's."""
        new.log_weight[:] = 0.0
        cfg = self.config
        # the target includes the free-space terms of every past path, else moves walk back into forbidden poses,
        # and the force-normal terms of every contact (the same reason)
        log_extra = self._log_extra if self.uses_free_space or self.uses_force_normal else None
        extra = None if log_extra is None else log_extra(new.anchor, new.rotation)  # of the current states
        for _ in range(steps):
            self.acceptance = move_anchors(new, self.displacements, self.prior_info_rotation,
                                           self.prior_info_anchor, cfg.measurement, self.model, self.rng,
                                           cfg.move_scale, cfg.refine_iterations, self.reassociate_distance,
                                           self.anchor_region, self.approach_array, cfg.refine_tol, log_extra,
                                           extra)
        self.particles = new

    def outlier_probabilities(self) -> np.ndarray:
        """(T,) posterior probability that each contact is an outlier, ``1 - sum_j w_j r_jt``, with ``r_jt``
        the inlier responsibility of contact ``t`` under particle ``j``'s leave-one-out predictive: the
        particle's rotation Gaussian without that contact's information, where the contact is predicted with
        variance ``S = R + h Sigma_-t h^T`` (its residual on its stored plane, ``n . (p0 + R_bar u_t) - o``,
        taken back to that cavity; the planes are re-queried once a point moves, so they are current).

        With ``N`` the contact's effective variance in the fit (``R`` over its robust weight), ``h = (R_bar u
        x n)^T`` and ``q = h Sigma h^T``, the rank-one downdate gives ``r_-t = r N / (N - q)`` and ``h Sigma_-t
        h^T = q N / (N - q)`` (linear Gaussian algebra at the fitted rotation). Scoring the residual at the fitted
        rotation with ``R`` alone, as before, called a healthy contact an outlier while the rotation was still
        wide (10 of 20 registrations on A in human mode at their 3rd contact)."""
        ps = self.particles
        m = self.config.measurement
        # Compiled, one pass over (particle, contact) without (J, T) temporaries (the numpy form:
        # tests/core/reference_filter.py::outlier_probabilities_reference)
        U = np.ascontiguousarray(self.displacements)
        args = [np.ascontiguousarray(a, dtype=float) for a in (ps.anchor, ps.rotation, ps.cov)]
        args += [U] + [np.ascontiguousarray(a, dtype=float) for a in (ps.plane_n, ps.plane_o, ps.noise, ps.weights)]
        kernel = self.model.pick_kernel(FK.loo_inlier, FK.loo_inlier_serial, len(ps) * len(U))
        return 1.0 - kernel(*args, m.variance, float(np.log1p(-m.outlier_prob)), m.log_outlier_density)

    def consistency(self) -> tuple[int, float]:
        """(number of contacts the posterior explains as outliers, P(K >= that number) for
        ``K ~ Binomial(T, eps)``). A small p-value: the posterior needs more outliers than the model
        allows, i.e. it is most likely a wrong mode (the true pose would explain those contacts)."""
        k = int(np.sum(self.outlier_probabilities() > 0.5))
        return k, outlier_count_pvalue(k, self.n_contacts, self.config.measurement.outlier_prob)

    def is_consistent(self, alpha: float | None = None, counts: tuple[int, float] | None = None) -> bool:
        """The posterior passes the outlier-count test (:meth:`consistency`) at level ``alpha`` (default
        ``FilterConfig.consistency_alpha``), or explains fewer than ``FilterConfig.min_outliers_lost`` contacts
        as outliers. The lost-filter guard, the stopping rule and the app's warning all use it. ``counts``: the
        result of :meth:`consistency` when the caller has it already (it is a pass over every particle's
        contacts)."""
        n_out, p_value = self.consistency() if counts is None else counts
        alpha = self.config.consistency_alpha if alpha is None else alpha
        return n_out < self.config.min_outliers_lost or p_value >= alpha

    def restart(self) -> None:
        """Re-run the filter from its prior particles over all contacts and merge the result with the
        current particles, each set weighted by its own marginal-likelihood estimate.

        Two independent particle approximations of the same posterior, ``(Z_a, pi_a)`` and
        ``(Z_b, pi_b)``, combine into ``(Z_a pi_a + Z_b pi_b) / (Z_a + Z_b)`` (particle weights
        ``w_j Z_a`` and ``w_i Z_b``; the marginal likelihood estimate becomes ``(Z_a + Z_b) / 2``). If
        the current set lost the true mode, its ``Z`` carries one outlier density per contradicting
        contact (~ -7.6 nats each) and the new run, if it found the true mode, takes over; if both
        agree, nothing changes but the particle count. The new run absorbs the contacts the current
        posterior calls outliers first (after the anchoring first contact), while its prior sample
        still covers the poses that explain them; the order does not change what it estimates.
        """
        T = self.n_contacts
        later = np.arange(1, T)
        out = self.outlier_probabilities()[1:] > 0.5
        order = np.concatenate([later[out], later[~out]])
        # (a learned noise starts from the model as given, as the prior particles were drawn under it)
        config = self.config if self.config.noise is None else replace(
            self.config, measurement=replace(self.config.measurement, noise_scale=1.0))
        fresh = RBPF(self.model, self.prior_particles.take(np.arange(len(self.prior_particles))), self.c0,
                     config, np.random.default_rng(self.rng.integers(2**63)), self.prior_info_rotation,
                     self.prior_info_anchor, self.anchor_region)
        fresh.recover = False
        fresh.approaches[0] = self.approaches[0]
        if not np.isnan(self.starts[0]).any():
            fresh.set_first_start(self.starts[0])
        if not np.isnan(self.forces[0]).any():
            fresh.set_first_force(self.forces[0])
        for t in order:
            a, s, f = self.approaches[t], self.starts[t], self.forces[t]
            fresh.update(self.contacts[t], None if np.isnan(a).any() else a, None if np.isnan(s).any() else s,
                         None if np.isnan(f).any() else f)
        for m in self.missed:  # (the order of the evidence does not change the posterior)
            fresh.miss(*m)
        new = fresh.particles
        inv = np.argsort(np.concatenate([[0], order]))  # fresh's column inv[t] holds contact t
        for name in ("plane_n", "plane_o", "lin_point", "noise"):
            setattr(new, name, getattr(new, name)[:, inv])
        if fresh.noise_index != self.noise_index:  # both sets under the same noise before they are merged
            fresh.contacts = [fresh.contacts[0]] + [self.contacts[t] for t in range(1, T)]
            fresh.approaches = list(self.approaches)
            fresh.starts = list(self.starts)
            fresh.forces = list(self.forces)
            fresh.set_noise_index(self.noise_index)
            new = fresh.particles
        old = self.particles
        log_w_old = _log_normalized(old.log_weight) + self.log_likelihood
        log_w_new = _log_normalized(new.log_weight) + fresh.log_likelihood
        merged = ParticleSet(*(np.concatenate([getattr(old, f.name), getattr(new, f.name)]) for f in fields(old)))
        merged.log_weight = np.concatenate([log_w_old, log_w_new])
        merged.log_weight -= merged.log_weight.max()
        self.log_likelihood = float(np.logaddexp(self.log_likelihood, fresh.log_likelihood) - np.log(2.0))
        self.particles = merged
        self.restarts += 1

    def snapshot(self) -> RBPF:
        """A deep copy (for undo and for look-ahead)."""
        other = RBPF.__new__(RBPF)
        other.__dict__.update(self.__dict__)
        other.rng = np.random.default_rng(self.rng.integers(2**63))
        other.particles = self.particles.take(np.arange(len(self.particles)))
        other.contacts = [c.copy() for c in self.contacts]
        other.approaches = [a.copy() for a in self.approaches]
        other.starts = [s.copy() for s in self.starts]
        other.forces = [f.copy() for f in self.forces]
        other.missed = list(self.missed)
        other.history = list(self.history)
        return other


def _finite3(x, name: str) -> np.ndarray:
    x = np.asarray(x, dtype=float).reshape(3)
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{name} must be a finite 3-vector, got {x}")
    return x


def _unit(x: np.ndarray, name: str = "a path direction") -> np.ndarray:
    n = float(np.linalg.norm(x))
    if not n > 0.0:
        raise ValueError(f"{name} must be non-zero")
    return x / n


def _approach_path(contact: np.ndarray, approach: np.ndarray | None, start: np.ndarray) -> tuple[np.ndarray, float]:
    """The free path of the straight approach from ``start`` to ``contact``: its unit direction (the approach's, or
    straight from the start where none is known: None or NaN) and the length travelled to the contact along it."""
    u = approach if approach is not None and not np.isnan(approach).any() else _unit(contact - start)
    return u, max(float((contact - start) @ u), 0.0)


def _log_normalized(log_weight: np.ndarray) -> np.ndarray:
    lw = log_weight - log_weight.max()
    return lw - np.log(np.exp(lw).sum())


def inlier_responsibility(residual: np.ndarray, measurement: MeasurementModel, variance=None) -> np.ndarray:
    """Posterior probability that a contact with this residual came from the inlier term of
    ``L = (1 - eps) N(d; 0, R) + eps / V`` (0.5 at about 4 sigma with the default model). ``variance``
    (broadcast with ``residual``) replaces ``R``: a predictive variance."""
    R = measurement.variance if variance is None else variance
    log_in = np.log1p(-measurement.outlier_prob) - 0.5 * (LOG_2PI + np.log(R) + residual * residual / R)
    # in / (in + out) as a logistic: one exp instead of logaddexp's two (clipped: no overflow warning)
    return 1.0 / (1.0 + np.exp(np.minimum(measurement.log_outlier_density - log_in, 700.0)))


def outlier_count_pvalue(n_outliers: int, n_contacts: int, outlier_prob: float) -> float:
    """``P(K >= n_outliers)`` for ``K ~ Binomial(n_contacts, outlier_prob)``: the chance that the model's
    outlier term accounts for at least that many of the contacts."""
    from scipy.special import bdtrc  # P(K > k); scipy.special rather than scipy.stats: much cheaper import

    return 1.0 if n_outliers <= 0 else float(bdtrc(n_outliers - 1, n_contacts, outlier_prob))
