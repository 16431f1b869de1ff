"""The registration session: every operator action as a method of :class:`Session`.

Each action either happens completely, and is in the log, or is refused or fails, and leaves the state
and the log's meaning as they were (see :mod:`touchreg.app.session`).
"""

from __future__ import annotations

import hashlib
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import numpy as np

from ...core.estimate import PoseEstimate, Uncertainty, contact_residuals, estimate_pose, uncertainty
from ...core.filter import RBPF
from ...core.prior import Prior, PriorRegionError, auto_prior, human_prior, initialize, stopping_rule
from ..meshes import MeshLoadError, load_features
from .export import document, software_version, write_json
from .log import LOG_FORMAT, EventLog, parse_log
from .model import (
    ContactRecord,
    Derived,
    MissRecord,
    SessionError,
    SessionSettings,
    Suggestion,
    View,
    floats,
    status_record,
    wrench_tuple,
)

# What an action may change, saved before it and put back if it fails.
_STATE = ("settings", "model", "mesh_spec", "scenario", "features", "_selector", "filt", "prior", "indicated_point",
          "contacts", "rejected", "misses", "_history", "derived", "_skips")


def _scenario(spec: str, model, settings: SessionSettings, reach: np.ndarray | None = None):
    """The simulation scenario of ``spec``'s model in the settings' mode and approach (the app's stand-off), its
    automatic approaches starting inside ``reach`` (the rig's workspace, (2,3) robot-frame box) when given."""
    from ..catalogue import APPROACH_STANDOFF, get_scenario

    return replace(get_scenario(spec, model, settings.mode, settings.approach, APPROACH_STANDOFF * model.scale),
                   reach=reach)


class Session:
    """One registration (see :mod:`touchreg.app.session`). Thread-safe: every method takes ``self.lock``.

    ``log``: a path for the event log (None: no log, e.g. offline replay). The mesh is loaded with
    :meth:`load_mesh` (or given by ``settings.object`` and loaded on construction when ``load=True``).
    """

    def __init__(self, settings: SessionSettings | None = None, log: str | Path | None = None,
                 load: bool = True) -> None:
        self.settings = settings or SessionSettings()
        self.lock = threading.RLock()
        self.log = EventLog(log) if log is not None else None
        self.model = None
        self.mesh_spec: str | None = None
        self.scenario = None
        self.features: dict | None = None
        self._selector = None
        self.reach: np.ndarray | None = None  # where automatic approaches may start (set_reach)
        self._reset_state()
        self._next_id = 0  # contact ids are never reused, also not those of undone or failed contacts
        self.version = 0
        self._prepared: tuple[tuple, RBPF, Derived] | None = None
        self._log("session", format=LOG_FORMAT, software=software_version(), settings=self.settings.to_dict())
        if load and self.settings.object:
            self.load_mesh(self.settings.object)
        self._publish()

    # -- internals -----------------------------------------------------------------------------------------
    def _reset_state(self) -> None:
        self.filt: RBPF | None = None
        self.prior: Prior | None = None
        self.indicated_point: np.ndarray | None = None
        self.contacts: list[ContactRecord] = []
        self.rejected: list[ContactRecord] = []
        self.misses: list[MissRecord] = []  # guarded moves that found nothing, since the first contact
        self._history: list[RBPF] = []  # filter before each contact after the first (for undo)
        self.derived: Derived | None = None
        self._skips = 0

    def _log(self, event: str, **data) -> dict | None:
        if self.log is not None:
            return self.log.append(event, **data)
        return None

    @contextmanager
    def _logged(self, event: str, **data) -> Iterator[None]:
        """Log ``event``, then run the action. If it fails, the state goes back to what it was before and a
        ``failed`` event marks the logged one as not done (the log resumes to what the operator saw). The
        event is logged first so that a crash in the middle of the computation loses no contact."""
        saved = {k: getattr(self, k) for k in _STATE}
        saved["contacts"], saved["rejected"], saved["misses"], saved["_history"] = (
            list(self.contacts), list(self.rejected), list(self.misses), list(self._history))
        rec = self._log(event, **data)
        try:
            yield
        except BaseException as exc:
            for k, v in saved.items():
                setattr(self, k, v)
            if rec is not None:
                self._log("failed", failed_seq=rec["seq"], action=event, error=f"{type(exc).__name__}: {exc}")
            self._changed()
            raise

    def _rng(self, *key: int) -> np.random.Generator:
        return np.random.default_rng([int(self.settings.seed) & 0xFFFFFFFF, *[int(k) for k in key]])

    def _changed(self) -> None:
        self.version += 1
        self._prepared = None
        self._publish()

    def _publish(self) -> None:
        if self.model is None:
            phase = "empty"
        elif self.filt is None:
            phase = "ready"
        elif self.derived is not None and self.derived.uncertainty.converged:
            phase = "converged"
        else:
            phase = "running"
        self.view = View(phase, self.settings, tuple(self.contacts), tuple(self.rejected),
                         None if self.indicated_point is None else self.indicated_point.copy(), self.derived,
                         0 if self.filt is None else len(self.filt.particles), self.version, tuple(self.misses))

    def _selector_obj(self):
        if self._selector is None:
            from ..catalogue import make_selector

            self._selector = make_selector(self.settings.method, dict(self.settings.selector_options))
        return self._selector

    # -- mesh and settings ---------------------------------------------------------------------------------
    def load_mesh(self, spec: str) -> None:
        """Load the object model (a shipped name or a mesh file). Raises ``MeshLoadError`` with a one-line
        message on bad input, leaving the session as it was."""
        from ..catalogue import get_model

        spec = str(spec).strip()
        try:
            model = get_model(spec, self.settings.probe_radius, self.settings.units)
            scenario = _scenario(spec, model, self.settings, self.reach)
        except MeshLoadError:
            raise
        except ValueError as exc:  # core.geometry.MeshError and friends
            raise MeshLoadError(spec, str(exc)) from exc
        try:
            features = load_features("demo") if spec.lower() == "demo" else None
        except MeshLoadError:
            features = None
        with self.lock:
            digest = hashlib.sha256(model.vertices.tobytes() + model.faces.tobytes()).hexdigest()[:16]
            with self._logged("mesh", spec=spec, faces=int(model.n_faces), sha256=digest, bounds=model.bounds.tolist()):
                self.model, self.mesh_spec, self.scenario, self.features = model, spec, scenario, features
                self.settings = self.settings.changed(object=spec)
                self._reset_state()
            self._changed()

    def update_settings(self, **changes) -> None:
        """Change settings (validated: :data:`touchreg.app.session.LIMITS`). Mode, method and tolerances can
        change at any time (the mode and the probe radius only before the first touch); a new particle
        count, seed or noise model re-runs the filter over the contacts. A refused change raises
        :class:`SessionError` and is not logged."""
        with self.lock:
            if not changes:
                return
            new = self.settings.changed(**changes)
            started = self.filt is not None
            if new.mode != self.settings.mode and started:
                raise SessionError("the mode can only change before the first touch: reset first")
            if new.probe_radius != self.settings.probe_radius and started:
                raise SessionError("the probe radius can only change before the first touch: reset first")
            if new.units != self.settings.units and started:
                raise SessionError("the mesh units can only change before the first touch: reset first")
            refilter = any(getattr(new, k) != getattr(self.settings, k)
                           for k in ("particles", "particle_floor", "seed", "sigma_f", "sigma_f_human", "sigma_z",
                                     "noise_model", "noise_prior_dof", "noise_prior_sigma", "noise_min_ratio",
                                     "noise_clean_max_ratio", "noise_clean_rms_ratio",
                                     "probe_radius", "free_space", "force_normal", "friction"))
            with self._logged("settings", changes={k: getattr(new, k) for k in changes}):
                if (new.mode, new.probe_radius, new.units, new.approach) != (
                        self.settings.mode, self.settings.probe_radius, self.settings.units, self.settings.approach):
                    if self.mesh_spec is not None:
                        from ..catalogue import get_model

                        self.model = get_model(self.mesh_spec, new.probe_radius, new.units)
                        self.scenario = _scenario(self.mesh_spec, self.model, new, self.reach)
                if new.method != self.settings.method or new.selector_options != self.settings.selector_options:
                    self._selector = None
                self.settings = new
                if started:
                    if refilter:
                        self._rebuild(self.contacts)
                    else:
                        self.derived = self._derive(self.filt, self._last_id)
                    self._log_status()
            self._changed()

    def set_reach(self, lo, hi) -> None:
        """Automatic approaches start inside the robot-frame box ``[lo, hi]`` (the rig's workspace; None, None:
        anywhere), so that no suggestion sends the arm where the rig refuses to go. A property of the cell, not a
        setting: not logged as one; the current suggestion is planned again."""
        with self.lock:
            box = None if lo is None else np.array([np.asarray(lo, float).reshape(3), np.asarray(hi, float).reshape(3)])
            if box is not None and not (np.all(np.isfinite(box)) and np.all(box[0] < box[1])):
                raise SessionError(f"the reach box must be finite with lo < hi, got {box.tolist()}")
            self.reach = box
            if self.model is not None:
                self.scenario = _scenario(self.mesh_spec, self.model, self.settings, box)
            self._log("reach", box=None if box is None else box.tolist())
            if self.filt is not None:
                self.derived = self._derive(self.filt, self._last_id)
                self._log_status()
            self._changed()

    # -- the registration ----------------------------------------------------------------------------------
    def start(self, first_contact, indicated_point=None, source: str = "operator", wrench=None,
              approach=None, start=None) -> Derived:
        """Start the registration at the first touch (probe ball centre, robot frame; ``approach``: the unit
        direction the probe came from, when a guarded move made the touch, and ``start`` where that move began).

        Human mode: ``indicated_point`` is the point on the mesh the operator clicked (object frame);
        the prior puts the true first contact within +-3 of it in x, y (docs/design.md, "Priors"). Auto
        mode: the prior is the +-15 square about the object's centre and ``indicated_point`` is ignored.
        """
        with self.lock:
            if self.model is None:
                raise SessionError("load a mesh first")
            if self.filt is not None:
                raise SessionError("the registration has already started: reset to start again")
            c0 = self._check_position(first_contact)
            if self.settings.mode == "human":
                if indicated_point is None:
                    raise SessionError("click the spot on the part where the probe touched, then start")
                try:
                    indicated = np.asarray(indicated_point, float).reshape(3)
                except (TypeError, ValueError) as exc:
                    raise SessionError(f"the indicated point is three numbers, not {indicated_point!r}") from exc
                if not np.all(np.isfinite(indicated)):
                    raise SessionError("the indicated point is not on the part: click on the part's surface")
            else:
                indicated = None
            rec = ContactRecord(self._next_id, c0, source, wrench_tuple(wrench), time.time(),
                                self._check_approach(approach), self._check_start(start))
            prior = self._prior(indicated)
            try:
                filt = self._initialize(prior, rec)
            except PriorRegionError as exc:
                raise SessionError(f"cannot start there: {exc}; click a spot on the part's top or sides") from exc
            self._next_id += 1
            with self._logged("start", contact=rec.to_json(),
                              indicated_point=None if indicated is None else floats(indicated),
                              mode=self.settings.mode, prior=prior.to_dict()):
                self.prior, self.indicated_point, self.filt = prior, indicated, filt
                self.contacts = [rec]
                self.derived = self._derive(filt, rec.id)
                self._log_status()
            self._changed()
            return self.derived

    def _prior(self, indicated: np.ndarray | None) -> Prior:
        sc = self.scenario
        if self.settings.mode == "human":
            return human_prior(indicated, sc.prior_halfwidth, sc.human_z_halfwidth, face_mask=sc.human_faces)
        return auto_prior(sc.center_xy, sc.prior_halfwidth, sc.auto_angle_deg, sc.auto_faces)

    def _initialize(self, prior: Prior, first: ContactRecord) -> RBPF:
        return initialize(self.model, prior, first.position, self.settings.filter_config(), rng=self._rng(1, first.id),
                          first_approach=first.approach, first_start=first.start, first_force=self._force(first))

    def _force(self, rec: ContactRecord) -> np.ndarray | None:
        """The force direction the filter reads for ``rec``: None unless the force-normal setting is on."""
        return rec.force_direction() if self.settings.force_normal else None

    def _check_position(self, position) -> np.ndarray:
        try:
            p = np.asarray(position, float).reshape(3)
        except (TypeError, ValueError) as exc:
            raise SessionError(f"a contact position is three numbers (x, y, z), not {position!r}") from exc
        if not np.all(np.isfinite(p)):
            raise SessionError(f"the contact position {p.tolist()} is not finite: check the arm's reading")
        return p

    def _check_start(self, start) -> np.ndarray | None:
        if start is None:
            return None
        try:
            return self._check_position(start)
        except SessionError as exc:
            raise SessionError(f"the start of a guarded move: {exc}") from exc

    @staticmethod
    def _check_approach(approach) -> np.ndarray | None:
        if approach is None:
            return None
        try:
            a = np.asarray(approach, float).reshape(3)
        except (TypeError, ValueError) as exc:
            raise SessionError(f"an approach direction is three numbers, not {approach!r}") from exc
        n = float(np.linalg.norm(a))
        if not np.isfinite(n) or n == 0.0:
            raise SessionError(f"the approach direction {a.tolist()} is not a finite non-zero vector")
        return a / n

    def _updated(self, filt: RBPF, rec: ContactRecord) -> RBPF:
        new = filt.snapshot()
        new.rng = self._rng(2, rec.id)
        new.update(rec.position, rec.approach, rec.start, force_direction=self._force(rec))
        return new

    def _missed(self, filt: RBPF, rec: MissRecord) -> RBPF:
        new = filt.snapshot()
        new.rng = self._rng(4, rec.id)
        new.miss(rec.start, rec.direction, rec.length)
        return new

    def _rule(self, filt: RBPF, last_id: int) -> tuple[RBPF, tuple[PoseEstimate, Uncertainty]]:
        """The stopping rule on ``filt`` after the contact or miss ``last_id``: ``(filt, (estimate, uncertainty))``;
        with the scaled noise model the registration is first re-run at the noise its residuals show where the rule
        would declare (``core.prior.stopping_rule``). A function of the contacts, so a rebuild, a resume
        and a replay re-run it alike."""
        s = self.settings
        filt, est, unc = stopping_rule(filt, self.prior, self._rng(5, last_id, filt.noise_reruns), s.tol_translation,
                                       s.tol_rotation_deg, s.confidence)
        return filt, (est, unc)

    def _advanced(self, filt: RBPF, last_id: int, t0: float) -> tuple[RBPF, Derived]:
        """``filt`` after the stopping rule's re-run (:meth:`_rule`) and what it implies (:meth:`_derive`)."""
        filt, rule = self._rule(filt, last_id)
        return filt, self._derive(filt, last_id, t0=t0, rule=rule)

    @property
    def _last_id(self) -> int:
        """The id of the newest contact or miss: it keys the next suggestion."""
        return max([self.contacts[-1].id, *(m.id for m in self.misses[-1:])])

    def prepare(self, position, source: str = "operator", approach=None, start=None, wrench=None) -> bool:
        """Speculatively compute what confirming a contact at ``position`` would give (see
        :mod:`touchreg.app.session`). Returns True if a result was prepared. Nothing is logged or committed."""
        with self.lock:
            if self.filt is None or self.model is None:
                return False
            p = self._check_position(position)
            a, s0 = self._check_approach(approach), self._check_start(start)
            rec = ContactRecord(self._next_id, p, source, wrench_tuple(wrench), approach=a, start=s0)
            key = self._prepared_key(rec)
            if self._prepared is not None and self._prepared[0] == key:
                return True
            filt = self.filt.snapshot()  # computed outside the lock: the UI keeps reading the session
        t0 = time.perf_counter()
        new, derived = self._advanced(self._updated(filt, rec), rec.id, t0)
        with self.lock:
            if self.version != key[0]:
                return False
            self._prepared = (key, new, derived)
            return True

    def _prepared_key(self, rec: ContactRecord) -> tuple:
        """What a prepared update depends on besides the state: the contact as the filter reads it."""
        return (self.version, self._next_id, *(None if v is None else np.asarray(v, float).tobytes()
                                               for v in (rec.position, rec.approach, rec.start, self._force(rec))))

    def add_contact(self, position, source: str = "operator", wrench=None, approach=None, start=None) -> Derived:
        """Absorb a contact (probe ball centre, robot frame; ``approach``: the unit direction the probe came
        from, when known, and ``start`` where its guarded move began; ``wrench``: the bias-subtracted F/T reading in
        robot axes, whose force direction the force-normal term reads when that setting is on): logged first, then
        the filter update, the estimate and the next suggestion. Returns the new :class:`Derived`."""
        with self.lock:
            if self.filt is None:
                raise SessionError("start the registration first (touch the part, click that spot, start)")
            p = self._check_position(position)
            if len(self.contacts) >= self.settings.max_contacts:
                raise SessionError(f"contact limit ({self.settings.max_contacts}) reached: export or reset")
            a, s0 = self._check_approach(approach), self._check_start(start)
            rec = ContactRecord(self._next_id, p, source, wrench_tuple(wrench), time.time(), a, s0)
            key = self._prepared_key(rec)
            self._next_id += 1
            t0 = time.perf_counter()
            with self._logged("contact", **rec.to_json()):
                if self._prepared is not None and self._prepared[0] == key:
                    _, new, derived = self._prepared
                else:
                    new, derived = self._advanced(self._updated(self.filt, rec), rec.id, t0)
                self._history.append(self.filt)
                self.filt = new
                self.contacts.append(rec)
                self.derived = derived
                self._skips = 0
                self._log_status()
            self._changed()
            return derived

    def miss(self, start, direction, length, source: str = "auto") -> Derived:
        """A guarded move that found nothing: from ``start`` (robot frame) the probe's ball centre went ``length``
        along ``direction`` without a contact. Logged first; with ``free_space`` on, the filter weighs the poses whose
        part that path would have crossed (:meth:`RBPF.miss`), then the estimate and the next suggestion follow the
        new weights. Off, it is only recorded, and the suggestion is a new one, as after a skip. Misses are kept by
        undo and reject (the path was free whatever a contact turned out to be) and cleared by reset."""
        with self.lock:
            if self.filt is None:
                raise SessionError("start the registration first: a miss before the first contact is not used")
            s0 = self._check_start(start)
            try:
                d = self._check_approach(direction)
            except SessionError as exc:
                raise SessionError(f"a miss's direction: {exc}") from exc
            cap = 10.0 * float(self.model.scale)
            try:
                length = float(length)
            except (TypeError, ValueError) as exc:
                raise SessionError(f"a miss's length is a number, not {length!r}") from exc
            if not (np.isfinite(length) and 0.0 <= length <= cap):
                raise SessionError(f"a miss's length must be finite, in [0, {cap:g}] (10 part diagonals), "
                                   f"got {length!r}")
            if len(self.misses) >= self.settings.max_contacts:
                raise SessionError(f"miss limit ({self.settings.max_contacts}) reached: the part is not where the "
                                   "filter looks; check the set-up, then reset")
            rec = MissRecord(self._next_id, s0, d, length, str(source), time.time())
            self._next_id += 1
            t0 = time.perf_counter()
            with self._logged("miss", **rec.to_json()):
                new, derived = self._advanced(self._missed(self.filt, rec), rec.id, t0)
                self.filt = new
                self.misses.append(rec)
                self.derived = derived
                self._skips = 0
                self._log_status()
            self._changed()
            return derived

    def undo(self) -> ContactRecord:
        """Remove the last contact (the first one too: then the session waits for a first touch again)."""
        with self.lock:
            if not self.contacts:
                raise SessionError("nothing to undo: no contact yet")
            rec = self.contacts[-1]
            with self._logged("undo", id=rec.id):
                if len(self.contacts) == 1:
                    self._reset_state()
                else:
                    self.contacts.pop()
                    self._skips = 0
                    later_misses = any(m.id > rec.id for m in self.misses)  # the saved filter lacks them
                    if self._history and not later_misses:
                        self.filt = self._history.pop()
                        self.derived = self._derive(self.filt, self._last_id)
                    else:
                        self._rebuild(self.contacts)
                    self._log_status()
            self._changed()
            return rec

    def reject(self, contact_id: int | None = None) -> ContactRecord:
        """Drop a contact as an outlier (default: the one with the largest normalized residual) and re-run
        the filter without it."""
        with self.lock:
            if self.filt is None or len(self.contacts) < 2:
                raise SessionError("nothing to reject: only the first touch so far (undo or reset to redo it)")
            if contact_id is None:
                res = self.derived.residuals
                contact_id = self.contacts[1 + int(np.argmax(np.abs(res.normalized[1:])))].id
            ids = [c.id for c in self.contacts]
            if contact_id not in ids:
                raise SessionError(f"no contact #{contact_id}: contacts are {', '.join(f'#{i}' for i in ids)}")
            if contact_id == ids[0]:
                raise SessionError("the first touch anchors the registration and cannot be rejected: reset to redo it")
            rec = self.contacts[ids.index(contact_id)]
            with self._logged("reject", id=contact_id):
                self.rejected.append(rec)
                self._rebuild([c for c in self.contacts if c.id != contact_id])
                self._log_status()
            self._changed()
            return rec

    def skip_suggestion(self) -> Suggestion | None:
        """Another suggestion for the same state (the current one cannot be reached, or missed the part)."""
        with self.lock:
            if self.filt is None or self.derived is None:
                raise SessionError("no suggestion yet: start the registration first")
            sug = self._suggest(self.filt, self.derived.estimate, self._last_id, self._skips + 1)
            self._skips += 1
            self.derived = replace(self.derived, suggestion=sug)
            self._log("suggestion", skipped=True, **sug.to_json())
            self._changed()
            return sug

    def reset(self) -> None:
        """Forget the contacts and wait for a new first touch (the log keeps everything)."""
        with self.lock:
            with self._logged("reset", contacts=len(self.contacts)):
                self._reset_state()
            self._changed()

    def _rebuild(self, contacts: list[ContactRecord], misses: list[MissRecord] | None = None) -> None:
        """Re-run the filter over ``contacts`` (first = the start) and ``misses`` (default: the session's), in the
        order of their ids, with the current settings."""
        misses = list(self.misses if misses is None else misses)
        first = contacts[0]
        self.prior = self._prior(self.indicated_point)
        filt = self._initialize(self.prior, first)
        history = []
        rule = None
        for rec in sorted([*contacts[1:], *misses], key=lambda r: r.id):
            if isinstance(rec, MissRecord):
                filt = self._missed(filt, rec)
            else:
                history.append(filt)
                filt = self._updated(filt, rec)
            if filt.config.residual_noise_dof > 0:  # (where the live session evaluated the rule: its re-runs)
                filt, rule = self._rule(filt, rec.id)
        self.filt, self._history, self.contacts, self.misses = filt, history, list(contacts), misses
        self._skips = 0
        self.derived = self._derive(filt, self._last_id, rule=rule)

    # -- derived results -----------------------------------------------------------------------------------
    def _derive(self, filt: RBPF, last_id: int, t0: float | None = None,
                rule: tuple[PoseEstimate, Uncertainty] | None = None) -> Derived:
        """Estimate, uncertainty, residuals and (until converged) the next suggestion for ``filt``, whose
        newest contact has id ``last_id`` (``rule``: the estimate and uncertainty already evaluated on ``filt``)."""
        t0 = time.perf_counter() if t0 is None else t0
        s = self.settings
        if rule is None:
            est = estimate_pose(filt, s.tol_translation, s.tol_rotation_deg)
            unc = uncertainty(filt, est, s.tol_translation, s.tol_rotation_deg, s.confidence)
        else:
            est, unc = rule
        res = contact_residuals(filt, est)
        sug = None if unc.converged else self._suggest(filt, est, last_id, 0)
        noise = filt.noise_posterior()
        return Derived(est, unc, res, sug, time.perf_counter() - t0, None if noise is None else noise.to_dict())

    def _suggest(self, filt: RBPF, est: PoseEstimate, last_id: int, skips: int) -> Suggestion:
        """The selector's next touch (Algorithm 1), with its scored candidates when it reports them."""
        t0 = time.perf_counter()
        key = (int(last_id), int(skips))
        rng = self._rng(3, *key)
        sel = self._selector_obj()
        sc = self.scenario
        cands = scores = None
        if hasattr(sel, "select_with_scores"):
            res = sel.select_with_scores(filt, sc, rng)
            touch = res.touch
            pts = np.asarray(res.points, float)
            cands = pts[np.all(np.isfinite(pts), axis=1)]
            scores = np.asarray(res.expected_entropy, float)[np.all(np.isfinite(pts), axis=1)]
        else:
            touch = sel.select(filt, sc, rng)
        model = self.model
        if touch.surface_point is not None:
            q = model.query(np.asarray(touch.surface_point, float)[None])
            point, normal, robot_xy = q.closest[0], q.normal[0], None
        elif touch.direction is not None:  # a straight approach: where it meets the part under the estimate
            robot_xy = None
            origin = est.to_object(np.asarray(touch.start, float))
            hit = model.raycast(origin[None], (est.rotation @ np.asarray(touch.direction, float))[None])
            # (expected to miss under the estimate: show the point it was planned for)
            q = model.query(hit.points[:1] if hit.hit[0] else np.asarray(touch.target, float)[None])
            point, normal = q.closest[0], q.normal[0]
        else:
            c0 = filt.c0
            robot_xy = c0[:2] + np.asarray(touch.xy_offset, float)
            origin = est.to_object(np.array([robot_xy[0], robot_xy[1], c0[2] + model.scale]))
            hit = model.raycast(origin[None], (est.rotation @ np.array([0.0, 0.0, -1.0]))[None])
            if hit.hit[0]:
                q = model.query(hit.points[:1])
                point, normal = q.closest[0], q.normal[0]
            else:  # expected to miss under the estimate: show where the descent line meets the top
                point, normal = origin - est.rotation[:, 2] * model.scale * 0.5, est.rotation[:, 2]
        if cands is not None and len(cands) and self.settings.probe_radius > 0:
            cands = model.query(cands).closest  # draw on the surface, not at the ball centres
        return Suggestion(touch, point, normal, robot_xy, cands, scores, self.settings.method,
                          time.perf_counter() - t0, key)

    def _log_status(self) -> None:
        d = self.derived
        if d is None:
            return
        self._log("status", **status_record(d, self.contacts, self.filt.restarts, len(self.filt.particles),
                                            len(self.misses)))
        if d.suggestion is not None:
            self._log("suggestion", **d.suggestion.to_json())

    # -- reading -------------------------------------------------------------------------------------------
    def particles_for_display(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The ``n`` highest-weight particles: probe positions at the latest contact (object frame), the
        probe axis (the robot's +z, i.e. up the probe shaft, mapped by each particle's rotation), and the
        weights normalized to the largest."""
        with self.lock:
            f = self.filt
            if f is None or n <= 0:
                return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0)
            w = f.particles.weights
            idx = np.argsort(-w, kind="stable")[: max(0, int(n))]
            pos = f.particles.positions(f.contacts[-1] - f.c0)[idx]
            axis = f.particles.rotation[idx][:, :, 2]
            return pos, axis, w[idx] / w[idx].max()

    def holes_in_robot(self) -> list[dict]:
        """The demo part's validation holes in robot coordinates under the current estimate."""
        with self.lock:
            if not self.features or self.derived is None:
                return []
            est = self.derived.estimate
            out = []
            for h in self.features.get("holes", []):
                p = np.asarray(h["position"], float)
                out.append({"name": h["name"], "object": p, "robot": est.to_robot(p)})
            return out

    # -- export --------------------------------------------------------------------------------------------
    def export_dict(self) -> dict:
        """The registration document (:func:`touchreg.app.session.export.document`)."""
        with self.lock:
            if self.derived is None:
                raise SessionError("nothing to export yet: start the registration first")
            return document(self.settings, self.derived, self.contacts, self.rejected, self.indicated_point,
                            self.mesh_spec, self.model, self.holes_in_robot(),
                            None if self.log is None else self.log.path, self.misses)

    def export(self, path: str | Path) -> Path:
        """Write the registration as JSON, atomically. A failure raises :class:`ExportError` naming the path
        (nothing written, nothing logged)."""
        data = self.export_dict()
        out = write_json(data, path)
        self._log("export", path=str(out))
        return out

    # -- resume --------------------------------------------------------------------------------------------
    @classmethod
    def resume(cls, log: str | Path, **overrides) -> Session:
        """Continue a session from its log: the same settings (unless overridden), the same mesh and every
        contact, re-run deterministically; new events are appended to the same log."""
        state = parse_log(log)
        settings = state.settings.changed(**overrides)
        if state.mesh_spec is not None:
            settings = settings.changed(object=state.mesh_spec)
        sess = cls(settings, log=None, load=False)  # nothing logged until the state is rebuilt
        sess._next_id = state.next_id
        if state.mesh_spec is not None:
            sess.load_mesh(state.mesh_spec)
        if state.contacts:
            sess.indicated_point = state.indicated_point
            sess._rebuild(state.contacts, state.misses)
            sess.rejected = list(state.rejected)
        sess.log = EventLog(log)
        sess._log("resume", contacts=len(sess.contacts), rejected=len(sess.rejected), misses=len(sess.misses),
                  settings=settings.to_dict(), software=software_version())
        if sess.mesh_spec is not None:
            sess._log("settings", changes=settings.to_dict())
        if sess.filt is not None:
            sess._log_status()
        sess._changed()
        return sess

    def close(self) -> None:
        if self.log is not None:
            self.log.close()
