"""What a session holds: its settings (validated), the logged contact records, and the immutable pictures
of the state that displays read (:class:`View`, :class:`Derived`, :class:`Suggestion`).

Lengths are in mesh units, millimetres for the shipped parts; angles in degrees.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from numbers import Integral, Real
from typing import Any

import numpy as np

from ...core.estimate import PoseEstimate, Residuals, Uncertainty
from ...core.filter import FilterConfig, MeasurementModel, ParticleSchedule
from ...core.noise import RESIDUAL_NOISE_PRIOR_DOF, NoiseGrid
from ...core.selection import DEFAULT_METHOD
from ...core.simulation import APPROACHES, Touch


class SessionError(RuntimeError):
    """An operator action that cannot be done now. The message says why and what to do instead."""


class SettingsError(SessionError, ValueError):
    """A setting out of its range (a :class:`SessionError` for the operator, a ``ValueError`` for callers
    that build settings from command-line flags)."""


@dataclass(frozen=True)
class Limit:
    """The accepted values of a numeric setting: ``lo <= value <= hi`` (finite), in ``unit``."""

    lo: float
    hi: float
    unit: str = ""
    integer: bool = False

    def describe(self) -> str:
        kind = "an integer" if self.integer else "a finite number"
        unit = f" {self.unit}" if self.unit else ""
        lo, hi = (f"{int(v)}" if self.integer else f"{v:g}" for v in (self.lo, self.hi))
        return f"{kind} in [{lo}, {hi}]{unit}"


# Every numeric setting and its range (checked on the server, whatever the browser sends).
LIMITS: dict[str, Limit] = {
    "particles": Limit(10, 100_000, "particles", integer=True),
    "particle_floor": Limit(10, 100_000, "particles", integer=True),  # or None: the initial count throughout
    "seed": Limit(0, 2**32 - 1, integer=True),
    "tol_translation": Limit(0.05, 50.0, "mm"),
    "tol_rotation_deg": Limit(0.05, 45.0, "degrees"),
    "confidence": Limit(0.5, 0.999),
    "probe_radius": Limit(0.0, 50.0, "mm"),
    "sigma_f": Limit(0.01, 10.0, "mm"),
    "sigma_f_human": Limit(0.01, 10.0, "mm"),  # or None: sigma_f
    "sigma_z": Limit(0.0, 10.0, "mm"),
    "max_contacts": Limit(2, 1000, "contacts", integer=True),
    "friction": Limit(0.0, 1.5),
    "noise_prior_dof": Limit(0.1, 100_000, "residuals"),
    "noise_prior_sigma": Limit(0.01, 10.0, "mm"),  # or None: the model's
    "noise_min_ratio": Limit(0.0, 1.0),
    "noise_clean_max_ratio": Limit(0.0, 10.0),
    "noise_clean_rms_ratio": Limit(0.0, 10.0),
}
MODES = ("human", "auto")
# The smallest contact force (N) whose direction the force-normal term reads. A guarded move settles at ~1.1 N on the
# simulated rig (its detector fires at ~0.5-0.7 N); at 0.05 N of noise per axis that direction is within ~4 degrees,
# well inside the friction cone (25 degrees at the default friction 0.4).
FORCE_DIRECTION_MIN_N = 0.75
NOISE_MODELS = ("fixed", "learned", "scaled")


def mode_feature_sigma(mode: str | None, sigma_f, sigma_f_human):
    """The feature noise a registration in ``mode`` runs its filter with: ``sigma_f_human`` in the human-guided mode
    when set (``serve --noise-from``), else ``sigma_f``."""
    return sigma_f_human if mode == "human" and sigma_f_human is not None else sigma_f


def _checked(name: str, value: Any, limit: Limit) -> float | int:
    """``value`` as a number within ``limit``, or a :class:`SettingsError` naming the field and the range."""
    ok = isinstance(value, Real) and not isinstance(value, bool) and math.isfinite(float(value))
    if ok and limit.integer:
        ok = isinstance(value, Integral) or float(value).is_integer()
    if not ok or not limit.lo <= float(value) <= limit.hi:
        raise SettingsError(f"{name} must be {limit.describe()}, got {value!r}")
    return int(value) if limit.integer else float(value)


def _finite_option(name: str, value: Any) -> None:
    if isinstance(value, Real) and not isinstance(value, bool) and not math.isfinite(float(value)):
        raise SettingsError(f"selector option {name} must be finite, got {value!r}")


@dataclass(frozen=True)
class SessionSettings:
    """Everything a registration depends on besides the contacts (logged; replay can override).

    Frozen and validated on construction (ranges in ``LIMITS``): a session never holds a setting it
    refused. Change one with :meth:`Session.update_settings` (or :func:`dataclasses.replace`)."""

    object: str = "demo"
    mode: str = "human"  # "human" (operator-guided) | "auto" (guarded descents, paper Sec. IV-B)
    method: str = DEFAULT_METHOD  # touch selection: a name of touchreg.app.catalogue.METHODS
    selector_options: dict = field(default_factory=dict)
    particles: int = 3200  # J0
    particle_floor: int | None = None  # None: J0 throughout (docs/design.md, "Stopping rule": calibrated)
    seed: int = 0
    tol_translation: float = 1.0  # mm (mesh units)
    tol_rotation_deg: float = 1.0
    confidence: float = 0.95
    probe_radius: float = 0.0  # probe ball radius (mm); contacts are ball centres
    sigma_f: float = 0.3
    sigma_z: float = 0.1
    # the feature noise of human-guided registrations where it differs from sigma_f (`serve --noise-from`: the cell's
    # pooled upper bound). The automatic mode keeps sigma_f: a filter that narrow lost the true pose now and then in
    # that mode's wide prior, declaring up to 24 degrees off (docs/results/noise.md, "A cell's prior")
    sigma_f_human: float | None = None
    max_contacts: int = 100
    units: str | None = None  # the mesh file's unit (--units mm|cm|m|in); the model is in mm. None: taken as mm
    # "fixed" (sigma_f, sigma_z as given) | "learned" (docs/design.md, Learned noise) | "scaled" (the fixed model's
    # filter; its stopping rule with the noise the residuals show, docs/design.md, Stopping rule)
    noise_model: str = "scaled"
    # with "scaled": the weight of the model's noise, in residuals, as the prior on the contacts' noise (a cell's
    # pooled residuals: their degrees of freedom, `touchreg serve --noise-from`)
    noise_prior_dof: float = RESIDUAL_NOISE_PRIOR_DOF
    # ... and that prior's noise (total, mm); None: the model's (sigma_f, sigma_z). The filter keeps the model's.
    noise_prior_sigma: float | None = None
    # ... and the least factor by which its stopping rule narrows the filter's posterior (FilterConfig)
    noise_min_ratio: float = FilterConfig().residual_noise_min_ratio
    # ... and the most it widens it by while the residuals read cleaner than the filter's noise (FilterConfig; 0: none)
    noise_clean_max_ratio: float = FilterConfig().residual_noise_clean_max_ratio
    # ... only while the residuals' own rms is also below this fraction of the filter's noise (FilterConfig; 0: any)
    noise_clean_rms_ratio: float = FilterConfig().residual_noise_clean_rms_ratio
    # automatic touches: along the inward surface normal to any accessible point (normal-wide, a 6-axis arm's guarded
    # move takes any direction; the demo part declared in 7-9 contacts, docs/results/approach.md), only within the
    # descents' touch region (normal), or the paper's vertical descents; the human-guided mode ignores it
    approach: str = "normal-wide"
    # free-space evidence (docs/design.md, "Free space"): the path of every guarded move, to its contact or the whole
    # way when it found nothing, weighs the poses whose part it would have crossed. Without it a guarded move that
    # finds nothing tells the filter nothing, and an automatic registration planned under a wrong pose can ask for the
    # same empty approach again and again.
    free_space: bool = True
    # force-normal evidence (docs/design.md, "Estimator: force normal"): the direction of each contact's force says
    # which way the touched face looks. Off by default: it is only as good as the friction cone, and a cone narrower
    # than the real friction gave false declarations in simulation (docs/results/force-normal.md).
    force_normal: bool = False
    # the Coulomb coefficient between probe and part (the cone's half-angle is atan(friction)); set it no lower than
    # the real one
    friction: float = 0.4

    def __post_init__(self) -> None:
        from ..catalogue import METHODS, make_selector
        from ..meshes import MESH_UNITS

        if not isinstance(self.object, str) or not self.object.strip():
            raise SettingsError(f"object must be a shipped name (A, B, C, demo) or a mesh file, got {self.object!r}")
        if self.mode not in MODES:
            raise SettingsError(f"mode must be 'human' or 'auto', got {self.mode!r}")
        if self.method not in METHODS:
            raise SettingsError(f"method must be one of {', '.join(METHODS)}, got {self.method!r}")
        if self.units is not None and self.units not in MESH_UNITS:
            raise SettingsError(f"units must be one of {', '.join(MESH_UNITS)} (or unset: mm), got {self.units!r}")
        for name, limit in LIMITS.items():
            value = getattr(self, name)
            if name in ("particle_floor", "noise_prior_sigma", "sigma_f_human") and value is None:
                continue
            object.__setattr__(self, name, _checked(name, value, limit))
        if self.approach not in APPROACHES:
            raise SettingsError(f"approach must be one of {', '.join(APPROACHES)}, got {self.approach!r}")
        for name in ("free_space", "force_normal"):
            if not isinstance(getattr(self, name), bool):
                raise SettingsError(f"{name} must be true or false, got {getattr(self, name)!r}")
        if self.noise_model not in NOISE_MODELS:
            raise SettingsError(f"noise_model must be one of {', '.join(NOISE_MODELS)}, got {self.noise_model!r}")
        if not isinstance(self.selector_options, dict):
            raise SettingsError(f"selector_options must be a mapping of option names, got {self.selector_options!r}")
        for k, v in self.selector_options.items():
            _finite_option(k, v)
        if self.method != "random":
            try:
                make_selector(self.method, dict(self.selector_options))
            except (TypeError, ValueError) as exc:
                raise SettingsError(f"selector_options for {self.method}: {exc}") from exc

    @property
    def feature_sigma(self) -> float:
        """The filter's feature noise in this mode (:func:`mode_feature_sigma`)."""
        return mode_feature_sigma(self.mode, self.sigma_f, self.sigma_f_human)

    @property
    def model_sigma(self) -> float:
        """The filter's total contact noise in this mode, ``sqrt(feature_sigma^2 + sigma_z^2)`` (mm)."""
        return float(np.hypot(self.feature_sigma, self.sigma_z))

    def filter_config(self) -> FilterConfig:
        floor = self.particles if self.particle_floor is None else min(self.particle_floor, self.particles)
        return FilterConfig(measurement=MeasurementModel(sigma_f=self.feature_sigma, sigma_z=self.sigma_z,
                                                         force_normal_friction=self.friction),
                            schedule=ParticleSchedule(initial=self.particles, floor=floor),
                            noise=NoiseGrid() if self.noise_model == "learned" else None, free_space=self.free_space,
                            force_normal=self.force_normal,
                            residual_noise_dof=self.noise_prior_dof if self.noise_model == "scaled" else 0.0,
                            residual_noise_sigma=self.noise_prior_sigma or 0.0,
                            residual_noise_min_ratio=self.noise_min_ratio,
                            residual_noise_clean_max_ratio=self.noise_clean_max_ratio,
                            residual_noise_clean_rms_ratio=self.noise_clean_rms_ratio)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))

    @classmethod
    def from_dict(cls, d: dict) -> SessionSettings:
        """Settings from a dict (a log's): unknown keys are ignored (older or newer logs); a log from before the
        noise model was a setting ran with the fixed one (and a scaled one from before its floor or cap without them),
        from before the approach with vertical descents, from before free space without it (and without the force
        normal, which is off by default)."""
        names = set(cls.names())
        return cls(**{"noise_model": "fixed", "noise_min_ratio": 0.0, "noise_clean_max_ratio": 0.0,
                      "noise_clean_rms_ratio": 0.0, "approach": "vertical", "free_space": False,
                      **{k: v for k, v in d.items() if k in names}})

    def changed(self, **changes) -> SessionSettings:
        """A validated copy with ``changes``; an unknown name is an error."""
        unknown = sorted(set(changes) - set(self.names()))
        if unknown:
            raise SettingsError(f"unknown setting {unknown[0]!r}; settings are {', '.join(self.names())}")
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True)
class ContactRecord:
    """One contact as logged: ``id`` is unique within the log (never reused, also after undo)."""

    id: int
    position: np.ndarray  # (3,) probe ball centre, robot frame
    source: str = "operator"  # operator | scripted | auto | guarded | resume
    wrench: tuple[float, ...] | None = None  # (6,) bias-subtracted wrench at detection, if known
    t: float = 0.0  # wall-clock time (s since the epoch)
    # unit direction the probe approached along (robot frame; a guarded move's), None where unknown (a jog, a
    # typed position): the filter's facing term (core.filter.MeasurementModel.log_facing) uses it
    approach: np.ndarray | None = None
    # where that guarded move began (robot frame), None where unknown: the free path before the contact
    start: np.ndarray | None = None

    def force_direction(self) -> np.ndarray | None:
        """The contact force's unit direction from the logged wrench (:func:`force_direction`)."""
        return force_direction(self.wrench)

    def to_json(self) -> dict:
        out = {"id": self.id, "position": [float(v) for v in self.position], "source": self.source,
               "wrench": None if self.wrench is None else [float(v) for v in self.wrench]}
        if self.approach is not None:
            out["approach"] = [float(v) for v in self.approach]
        if self.start is not None:
            out["start"] = [float(v) for v in self.start]
        return out

    @classmethod
    def from_json(cls, d: dict) -> ContactRecord:
        w, a, s = d.get("wrench"), d.get("approach"), d.get("start")
        return cls(int(d["id"]), np.asarray(d["position"], float), d.get("source", "operator"),
                   None if w is None else tuple(float(v) for v in w), float(d.get("t", 0.0)),
                   None if a is None else np.asarray(a, float), None if s is None else np.asarray(s, float))


@dataclass(frozen=True)
class MissRecord:
    """A guarded move that found no contact, as logged: the probe's ball centre went ``length`` from ``start`` along
    the unit ``direction`` (robot frame) without touching anything. ``id`` comes from the contacts' counter, so the
    contacts and misses of a session are ordered by it."""

    id: int
    start: np.ndarray
    direction: np.ndarray
    length: float
    source: str = "auto"
    t: float = 0.0

    def to_json(self) -> dict:
        return {"id": self.id, "start": [float(v) for v in self.start],
                "direction": [float(v) for v in self.direction], "length": float(self.length), "source": self.source}

    @classmethod
    def from_json(cls, d: dict) -> MissRecord:
        return cls(int(d["id"]), np.asarray(d["start"], float), np.asarray(d["direction"], float), float(d["length"]),
                   d.get("source", "auto"), float(d.get("t", 0.0)))


@dataclass(frozen=True)
class Suggestion:
    """The next touch to make, ready to draw.

    ``point``/``normal``: the surface point to touch and its outward normal, object frame (human mode:
    the selected candidate; auto mode: where the descent at ``robot_xy``, or the straight approach of
    ``touch.start`` / ``touch.direction`` (robot frame), is expected to hit under the current estimate).
    ``candidates``: the points Algorithm 1 scored (object frame), ``scores`` their expected entropies (eq. 2), or
    None when the selector does not report them.
    """

    touch: Touch
    point: np.ndarray
    normal: np.ndarray
    robot_xy: np.ndarray | None
    candidates: np.ndarray | None
    scores: np.ndarray | None
    method: str
    seconds: float
    key: tuple[int, int]  # (last contact id, skips): identifies the suggestion

    def to_json(self) -> dict:
        return {"key": list(self.key), "point": floats(self.point), "normal": floats(self.normal),
                "robot_xy": None if self.robot_xy is None else floats(self.robot_xy),
                "surface_point": None if self.touch.surface_point is None else floats(self.touch.surface_point),
                "xy_offset": None if self.touch.xy_offset is None else floats(self.touch.xy_offset),
                "start": None if self.touch.start is None else floats(self.touch.start),
                "direction": None if self.touch.direction is None else floats(self.touch.direction),
                "method": self.method, "ms": round(1000 * self.seconds, 2)}


@dataclass(frozen=True)
class Derived:
    """What the filter state implies: estimate, uncertainty, per-contact residuals, next suggestion."""

    estimate: PoseEstimate
    uncertainty: Uncertainty
    residuals: Residuals
    suggestion: Suggestion | None  # None once converged
    seconds: float  # time to compute the update and all of this
    noise: dict | None = None  # the learned noise's posterior (NoisePosterior.to_dict()), None with a fixed model


def status_record(derived: Derived, contacts: list[ContactRecord], restarts: int, n_particles: int,
                  n_misses: int = 0) -> dict:
    """The ``status`` event of a state: what the operator saw after an action (``touchreg replay``
    compares against it)."""
    u = derived.uncertainty
    return {"n_contacts": len(contacts), "last_id": contacts[-1].id, "n_misses": int(n_misses),
            "T_robot_object": derived.estimate.T_robot_object.tolist(),
            "translation_95": u.translation_95, "rotation_95_deg": u.rotation_95_deg, "p_within": u.p_within,
            "converged": u.converged, "n_outliers": u.n_outliers, "consistent": u.consistent,
            "fit_p_value": u.fit_p_value,
            "restarts": restarts, "n_particles": n_particles, "ms": round(1000 * derived.seconds, 2)}


@dataclass(frozen=True)
class View:
    """An immutable picture of the session for displays (replaced after every change)."""

    phase: str  # "empty" (no mesh) | "ready" (waiting for the first touch) | "running" | "converged"
    settings: SessionSettings
    contacts: tuple[ContactRecord, ...]
    rejected: tuple[ContactRecord, ...]
    indicated_point: np.ndarray | None
    derived: Derived | None
    n_particles: int
    version: int
    misses: tuple[MissRecord, ...] = ()

    @property
    def n_contacts(self) -> int:
        return len(self.contacts)

    @property
    def estimate(self) -> PoseEstimate | None:
        return None if self.derived is None else self.derived.estimate

    @property
    def suggestion(self) -> Suggestion | None:
        return None if self.derived is None else self.derived.suggestion

    @property
    def converged(self) -> bool:
        return self.phase == "converged"


def floats(a) -> list[float]:
    return [float(v) for v in np.asarray(a, float).ravel()]


def force_direction(wrench) -> np.ndarray | None:
    """The unit direction of a contact's force (the part's push on the probe, robot frame) from its bias-subtracted
    wrench, or None where it says little: no wrench, or a force below :data:`FORCE_DIRECTION_MIN_N`, whose direction
    the sensor's noise blurs."""
    if wrench is None:
        return None
    f = np.asarray(wrench, float).ravel()[:3]
    n = float(np.linalg.norm(f))
    return f / n if n >= FORCE_DIRECTION_MIN_N else None


def wrench_tuple(w) -> tuple[float, ...] | None:
    """A contact's wrench as six finite numbers (N, N m), None for none; anything else is a :class:`SessionError`
    (a sensor reading that cannot be logged as it is must not reach the log or the filter)."""
    if w is None:
        return None
    try:
        a = np.asarray(w, float).ravel()
    except (TypeError, ValueError) as exc:
        raise SessionError(f"a contact's wrench is six numbers (Fx, Fy, Fz, Tx, Ty, Tz), not {w!r}") from exc
    if a.size != 6 or not np.all(np.isfinite(a)):
        raise SessionError(f"a contact's wrench is six finite numbers (Fx, Fy, Fz, Tx, Ty, Tz), got {a.tolist()}")
    return tuple(float(v) for v in a)
