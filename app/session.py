"""One registration: the operator's actions as methods, an event log, resume and replay.

Everything the operator can do in the web app is a method of :class:`Session` (DESIGN.md 5): load a
mesh, start from the first touch, add a contact (probe ball centre in robot coordinates), suggest the
next touch, undo the last contact, reject a contact as an outlier, reset, export. The web app, the
scripted operator and the tests all drive this same class.

Event log. Every state-changing action is appended to a JSON-lines file *before* it is computed, then
flushed and fsynced, so a crash (even ``kill -9`` in the middle of a filter update) loses no contact:
``Session.resume(log)`` rebuilds the state from the log and continues appending to it. Derived results
(the estimate, its uncertainty, the suggestion) are logged too, as ``status`` / ``suggestion`` events,
so ``touchreg replay`` can compare a re-run with other settings against what the operator saw.

Determinism. The filter after contacts ``c_0..c_t`` is a function of the settings and that sequence
only: the random generator of every filter update is seeded from ``(seed, contact id)`` and that of
every suggestion from ``(seed, last contact id, skips)``. So resuming reproduces the crashed session
exactly (same particles, same estimate), a rejected contact is removed by re-running the filter
without it, and undo pops a saved filter that equals the re-run.

Speculation. A filter update plus the next suggestion takes a few hundred milliseconds. The web app
calls :meth:`Session.prepare` as soon as the sensor *detects* a contact (the tip position at detection
is what will be confirmed), in a worker thread; when the operator confirms the same position,
:meth:`Session.add_contact` commits the prepared result in about a millisecond. A different position,
or any other change in between, falls back to computing it then.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..core.estimate import PoseEstimate, Residuals, Uncertainty, contact_residuals, estimate_pose, uncertainty
from ..core.filter import RBPF, FilterConfig, MeasurementModel, ParticleSchedule
from ..core.geometry import FEATURE_NAMES
from ..core.prior import Prior, PriorRegionError, auto_prior, human_prior, initialize
from ..core.selection import DEFAULT_METHOD
from ..core.simulation import Scenario, Touch

LOG_FORMAT = 1
# Events that change the registration state (everything else in the log is informational).
STATE_EVENTS = ("session", "settings", "mesh", "start", "contact", "undo", "reject", "reset")


class SessionError(RuntimeError):
    """An operator action that cannot be done now. The message says why and what to do instead."""


def software_version() -> str:
    try:
        from importlib.metadata import version

        return version("touchreg")
    except Exception:  # pragma: no cover - not installed (running from a checkout)
        return "unknown"


@dataclass
class SessionSettings:
    """Everything a registration depends on besides the contacts (logged; replay can override)."""

    object: str = "demo"
    mode: str = "human"  # "human" (operator-guided) | "auto" (guarded descents, paper Sec. IV-B)
    method: str = DEFAULT_METHOD  # touch selection: random or a core.selection method
    selector_options: dict = field(default_factory=dict)
    particles: int = 3200  # J0
    particle_floor: int | None = None  # None: J0 throughout (DESIGN.md 2.6: calibrated)
    seed: int = 0
    tol_translation: float = 1.0  # mesh units
    tol_rotation_deg: float = 1.0
    confidence: float = 0.95
    probe_radius: float = 0.0  # probe ball radius (mesh units); contacts are ball centres
    sigma_f: float = 0.3
    sigma_z: float = 0.1
    max_contacts: int = 100

    def __post_init__(self) -> None:
        if self.mode not in ("human", "auto"):
            raise ValueError(f"mode must be 'human' or 'auto', not {self.mode!r}")
        if self.particles < 10:
            raise ValueError("need at least 10 particles")

    def filter_config(self) -> FilterConfig:
        floor = self.particles if self.particle_floor is None else min(self.particle_floor, self.particles)
        return FilterConfig(measurement=MeasurementModel(sigma_f=self.sigma_f, sigma_z=self.sigma_z),
                            schedule=ParticleSchedule(initial=self.particles, floor=floor))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> SessionSettings:
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


@dataclass(frozen=True)
class ContactRecord:
    """One contact as logged: ``id`` is unique within the log (never reused, also after undo)."""

    id: int
    position: np.ndarray  # (3,) probe ball centre, robot frame
    source: str = "operator"  # operator | scripted | auto | guarded | resume
    wrench: tuple[float, ...] | None = None  # (6,) bias-subtracted wrench at detection, if known
    t: float = 0.0  # wall-clock time (s since the epoch)

    def to_json(self) -> dict:
        return {"id": self.id, "position": [float(v) for v in self.position], "source": self.source,
                "wrench": None if self.wrench is None else [float(v) for v in self.wrench]}


@dataclass(frozen=True)
class Suggestion:
    """The next touch to make, ready to draw.

    ``point``/``normal``: the surface point to touch and its outward normal, object frame (human mode:
    the selected candidate; auto mode: where the descent at ``robot_xy`` is expected to hit under the
    current estimate). ``candidates``: the points Algorithm 1 scored (object frame), ``scores`` their
    expected entropies (eq. 2), or None when the selector does not report them.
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
        return {"key": list(self.key), "point": _floats(self.point), "normal": _floats(self.normal),
                "robot_xy": None if self.robot_xy is None else _floats(self.robot_xy),
                "surface_point": None if self.touch.surface_point is None else _floats(self.touch.surface_point),
                "xy_offset": None if self.touch.xy_offset is None else _floats(self.touch.xy_offset),
                "method": self.method, "ms": round(1000 * self.seconds, 2)}


@dataclass(frozen=True)
class Derived:
    """What the filter state implies: estimate, uncertainty, per-contact residuals, next suggestion."""

    estimate: PoseEstimate
    uncertainty: Uncertainty
    residuals: Residuals
    suggestion: Suggestion | None  # None once converged
    seconds: float  # time to compute the update and all of this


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


def _floats(a) -> list[float]:
    return [float(v) for v in np.asarray(a, float).ravel()]


def _json_default(o: Any):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serializable: {type(o).__name__}")


class EventLog:
    """Append-only JSON-lines file; every line is flushed and fsynced before ``append`` returns."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path).expanduser()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        new = not self.path.exists()
        self._f = open(self.path, "a+b")  # noqa: SIM115 - kept open for the session's lifetime
        self._lock = threading.Lock()
        self.seq = 0
        if not new:
            # A crash mid-write can leave a partial last line: start on a fresh line so it stays the only
            # unreadable one (read_log skips it).
            self._f.seek(0, os.SEEK_END)
            if self._f.tell() > 0:
                self._f.seek(-1, os.SEEK_END)
                if self._f.read(1) != b"\n":
                    self._f.write(b"\n")
            self.seq = sum(1 for _ in read_log(self.path))
        else:
            _fsync_dir(self.path.parent)

    def append(self, event: str, **data) -> dict:
        with self._lock:
            self.seq += 1
            rec = {"event": event, "seq": self.seq, "t": round(time.time(), 6), **data}
            line = json.dumps(rec, default=_json_default, separators=(",", ":")) + "\n"
            self._f.write(line.encode())
            self._f.flush()
            os.fsync(self._f.fileno())
            return rec

    def close(self) -> None:
        with self._lock:
            if not self._f.closed:
                self._f.close()


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover - e.g. platforms without directory fds
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


def read_log(path: str | Path) -> Iterable[dict]:
    """The events of a log, in order. Unreadable lines (a write cut by a crash) are skipped."""
    with open(Path(path).expanduser(), encoding="utf-8", errors="replace") as f:
        for line in f:
            line = line.strip()
            if not line:
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(rec, dict) and "event" in rec:
                yield rec


@dataclass
class LoggedState:
    """The registration state a log describes (after its last mesh / reset)."""

    settings: SessionSettings
    mesh_spec: str | None
    indicated_point: np.ndarray | None
    contacts: list[ContactRecord]
    rejected: list[ContactRecord]
    next_id: int
    statuses: list[dict]  # the status events of the current registration, in order
    suggestions: list[dict]
    events: int


def parse_log(path: str | Path) -> LoggedState:
    """Fold a log's state-changing events into the current registration (see module docstring)."""
    settings = SessionSettings()
    mesh_spec = None
    indicated = None
    contacts: list[ContactRecord] = []
    rejected: list[ContactRecord] = []
    statuses: list[dict] = []
    suggestions: list[dict] = []
    next_id = 0
    n = 0
    for ev in read_log(path):
        n += 1
        kind = ev["event"]
        if kind == "session":
            settings = SessionSettings.from_dict(ev.get("settings", {}))
        elif kind == "settings":
            settings = SessionSettings.from_dict({**settings.to_dict(), **ev.get("changes", {})})
        elif kind in ("mesh", "reset"):
            if kind == "mesh":
                mesh_spec = ev["spec"]
                settings.object = ev["spec"]
            indicated, contacts, rejected, statuses, suggestions = None, [], [], [], []
        elif kind == "start":
            c = ev["contact"]
            indicated = None if ev.get("indicated_point") is None else np.asarray(ev["indicated_point"], float)
            contacts = [_record(c)]
            rejected, statuses, suggestions = [], [], []
            next_id = max(next_id, c["id"] + 1)
        elif kind == "contact":
            contacts.append(_record(ev))
            next_id = max(next_id, ev["id"] + 1)
        elif kind == "undo":
            if contacts and contacts[-1].id == ev["id"]:
                contacts.pop()
                if not contacts:
                    indicated = None
                statuses = [s for s in statuses if s.get("last_id") != ev["id"]]
        elif kind == "reject":
            keep = [c for c in contacts if c.id != ev["id"]]
            rejected += [c for c in contacts if c.id == ev["id"]]
            contacts = keep
        elif kind == "status":
            statuses.append(ev)
        elif kind == "suggestion":
            suggestions.append(ev)
    return LoggedState(settings, mesh_spec, indicated, contacts, rejected, next_id, statuses, suggestions, n)


def _record(d: dict) -> ContactRecord:
    w = d.get("wrench")
    return ContactRecord(int(d["id"]), np.asarray(d["position"], float), d.get("source", "operator"),
                         None if w is None else tuple(float(v) for v in w), float(d.get("t", 0.0)))


class Session:
    """One registration (see the module docstring). Thread-safe: every method takes ``self.lock``.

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
        self.scenario: Scenario | None = None
        self.features: dict | None = None
        self._selector = None
        self._reset_state()
        self._next_id = 0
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
        self._history: list[RBPF] = []  # filter before each contact after the first (for undo)
        self.derived: Derived | None = None
        self._skips = 0

    def _log(self, event: str, **data) -> None:
        if self.log is not None:
            self.log.append(event, **data)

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
        self.view = View(phase, dataclasses.replace(self.settings), tuple(self.contacts), tuple(self.rejected),
                         None if self.indicated_point is None else self.indicated_point.copy(), self.derived,
                         0 if self.filt is None else len(self.filt.particles), self.version)

    def _selector_obj(self):
        if self._selector is None:
            from .catalogue import make_selector

            self._selector = make_selector(self.settings.method, dict(self.settings.selector_options))
        return self._selector

    # -- mesh and settings ---------------------------------------------------------------------------------
    def load_mesh(self, spec: str) -> None:
        """Load the object model (a shipped name or a mesh file). Raises ``MeshLoadError`` with a one-line
        message on bad input, leaving the session as it was."""
        from .catalogue import get_model, get_scenario
        from .meshes import MeshLoadError, load_features

        spec = str(spec).strip()
        try:
            model = get_model(spec, self.settings.probe_radius)
        except MeshLoadError:
            raise
        except ValueError as exc:  # core.geometry.MeshError and friends
            raise MeshLoadError(spec, str(exc)) from exc
        with self.lock:
            self.model = model
            self.mesh_spec = spec
            self.settings.object = spec
            self.scenario = get_scenario(spec, model, self.settings.mode)
            try:
                self.features = load_features("demo") if spec.lower() == "demo" else None
            except MeshLoadError:
                self.features = None
            self._reset_state()
            digest = hashlib.sha256(model.vertices.tobytes() + model.faces.tobytes()).hexdigest()[:16]
            self._log("mesh", spec=spec, faces=int(model.n_faces), sha256=digest,
                      bounds=model.bounds.tolist())
            self._changed()

    def update_settings(self, **changes) -> None:
        """Change settings. Mode, method and tolerances can change at any time (the mode only before the
        first touch); a new particle count, seed or noise model re-runs the filter over the contacts."""
        with self.lock:
            if not changes:
                return
            if "mode" in changes and changes["mode"] != self.settings.mode and self.filt is not None:
                raise SessionError("the mode can only change before the first touch: reset first")
            new = SessionSettings.from_dict({**self.settings.to_dict(), **changes})
            refilter = any(getattr(new, k) != getattr(self.settings, k)
                           for k in ("particles", "particle_floor", "seed", "sigma_f", "sigma_z", "probe_radius"))
            if new.probe_radius != self.settings.probe_radius and self.filt is not None:
                raise SessionError("the probe radius can only change before the first touch: reset first")
            self.settings = new
            self._log("settings", changes=changes)
            if "method" in changes or "selector_options" in changes:
                self._selector = None
            if "mode" in changes or "probe_radius" in changes:
                if self.mesh_spec is not None:
                    from .catalogue import get_model, get_scenario

                    self.model = get_model(self.mesh_spec, new.probe_radius)
                    self.scenario = get_scenario(self.mesh_spec, self.model, new.mode)
            if self.filt is not None:
                if refilter:
                    self._rebuild(self.contacts)
                else:
                    self.derived = self._derive(self.filt, self.contacts[-1].id)
                    self._log_status()
            self._changed()

    # -- the registration ----------------------------------------------------------------------------------
    def start(self, first_contact, indicated_point=None, source: str = "operator", wrench=None) -> Derived:
        """Start the registration at the first touch (probe ball centre, robot frame).

        Human mode: ``indicated_point`` is the point on the mesh the operator clicked (object frame);
        the prior puts the true first contact within +-3 of it in x, y (DESIGN.md 2.4). Auto mode: the
        prior is the +-15 square about the object's centre and ``indicated_point`` is ignored.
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
                indicated = np.asarray(indicated_point, float).reshape(3)
                if not np.all(np.isfinite(indicated)):
                    raise SessionError("the indicated point is not on the part: click on the part's surface")
            else:
                indicated = None
            rec = ContactRecord(self._next_id, c0, source, _wrench(wrench), time.time())
            prior = self._prior(indicated)
            try:
                filt = self._initialize(prior, rec)
            except PriorRegionError as exc:
                raise SessionError(f"cannot start there: {exc}; click a spot on the part's top or sides") from exc
            self._next_id += 1
            self._log("start", contact=rec.to_json(), indicated_point=None if indicated is None else _floats(indicated),
                      mode=self.settings.mode, prior=prior.to_dict())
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
        return initialize(self.model, prior, first.position, self.settings.filter_config(), rng=self._rng(1, first.id))

    def _check_position(self, position) -> np.ndarray:
        try:
            p = np.asarray(position, float).reshape(3)
        except (TypeError, ValueError) as exc:
            raise SessionError(f"a contact position is three numbers (x, y, z), not {position!r}") from exc
        if not np.all(np.isfinite(p)):
            raise SessionError(f"the contact position {p.tolist()} is not finite: check the arm's reading")
        return p

    def _updated(self, filt: RBPF, rec: ContactRecord) -> RBPF:
        new = filt.snapshot()
        new.rng = self._rng(2, rec.id)
        new.update(rec.position)
        return new

    def prepare(self, position, source: str = "operator") -> bool:
        """Speculatively compute what confirming a contact at ``position`` would give (see module
        docstring). Returns True if a result was prepared. Nothing is logged or committed."""
        with self.lock:
            if self.filt is None or self.model is None:
                return False
            p = self._check_position(position)
            key = (self.version, self._next_id, p.tobytes())
            if self._prepared is not None and self._prepared[0] == key:
                return True
            filt = self.filt.snapshot()  # computed outside the lock: the UI keeps reading the session
            rec = ContactRecord(self._next_id, p, source)
        t0 = time.perf_counter()
        new = self._updated(filt, rec)
        derived = self._derive(new, rec.id, t0=t0)
        with self.lock:
            if self.version != key[0]:
                return False
            self._prepared = (key, new, derived)
            return True

    def add_contact(self, position, source: str = "operator", wrench=None) -> Derived:
        """Absorb a contact (probe ball centre, robot frame): logged first, then the filter update, the
        estimate and the next suggestion. Returns the new :class:`Derived`."""
        with self.lock:
            if self.filt is None:
                raise SessionError("start the registration first (touch the part, click that spot, start)")
            p = self._check_position(position)
            if len(self.contacts) >= self.settings.max_contacts:
                raise SessionError(f"contact limit ({self.settings.max_contacts}) reached: export or reset")
            rec = ContactRecord(self._next_id, p, source, _wrench(wrench), time.time())
            key = (self.version, self._next_id, p.tobytes())
            self._next_id += 1
            self._log("contact", **rec.to_json())
            t0 = time.perf_counter()
            if self._prepared is not None and self._prepared[0] == key:
                _, new, derived = self._prepared
            else:
                new = self._updated(self.filt, rec)
                derived = self._derive(new, rec.id, t0=t0)
            self._history.append(self.filt)
            self.filt = new
            self.contacts.append(rec)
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
            self._log("undo", id=rec.id)
            if len(self.contacts) == 1:
                self._reset_state()
            else:
                self.contacts.pop()
                self._skips = 0
                if self._history:
                    self.filt = self._history.pop()
                    self.derived = self._derive(self.filt, self.contacts[-1].id)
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
            self._log("reject", id=contact_id)
            self.rejected.append(rec)
            self._rebuild([c for c in self.contacts if c.id != contact_id])
            self._log_status()
            self._changed()
            return rec

    def suggest(self) -> Suggestion | None:
        """The current suggestion for the next touch (None before the start and once converged)."""
        return self.view.suggestion

    def skip_suggestion(self) -> Suggestion | None:
        """Another suggestion for the same state (the current one cannot be reached, or missed the part)."""
        with self.lock:
            if self.filt is None or self.derived is None:
                raise SessionError("no suggestion yet: start the registration first")
            self._skips += 1
            sug = self._suggest(self.filt, self.derived.estimate, self.contacts[-1].id, self._skips)
            self.derived = dataclasses.replace(self.derived, suggestion=sug)
            self._log("suggestion", skipped=True, **sug.to_json())
            self._changed()
            return sug

    def reset(self) -> None:
        """Forget the contacts and wait for a new first touch (the log keeps everything)."""
        with self.lock:
            self._log("reset", contacts=len(self.contacts))
            self._reset_state()
            self._changed()

    def _rebuild(self, contacts: list[ContactRecord]) -> None:
        """Re-run the filter over ``contacts`` (first = the start) with the current settings."""
        first, rest = contacts[0], contacts[1:]
        self.prior = self._prior(self.indicated_point)
        filt = self._initialize(self.prior, first)
        history = []
        for rec in rest:
            history.append(filt)
            filt = self._updated(filt, rec)
        self.filt, self._history, self.contacts = filt, history, list(contacts)
        self._skips = 0
        self.derived = self._derive(filt, contacts[-1].id)

    # -- derived results -----------------------------------------------------------------------------------
    def _derive(self, filt: RBPF, last_id: int, t0: float | None = None) -> Derived:
        """Estimate, uncertainty, residuals and (until converged) the next suggestion for ``filt``, whose
        newest contact has id ``last_id``."""
        t0 = time.perf_counter() if t0 is None else t0
        s = self.settings
        est = estimate_pose(filt, s.tol_translation, s.tol_rotation_deg)
        unc = uncertainty(filt, est, s.tol_translation, s.tol_rotation_deg, s.confidence)
        res = contact_residuals(filt, est)
        sug = None if unc.converged else self._suggest(filt, est, last_id, 0)
        return Derived(est, unc, res, sug, time.perf_counter() - t0)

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
        u = d.uncertainty
        self._log("status", n_contacts=len(self.contacts), last_id=self.contacts[-1].id,
                  T_robot_object=d.estimate.T_robot_object.tolist(),
                  translation_95=u.translation_95, rotation_95_deg=u.rotation_95_deg, p_within=u.p_within,
                  converged=u.converged, n_outliers=u.n_outliers, consistent=u.consistent,
                  restarts=self.filt.restarts, n_particles=len(self.filt.particles),
                  ms=round(1000 * d.seconds, 2))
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
        with self.lock:
            if self.derived is None:
                raise SessionError("nothing to export yet: start the registration first")
            d, s = self.derived, self.settings
            u, est, res = d.uncertainty, d.estimate, d.residuals
            contacts = []
            for i, c in enumerate(self.contacts):
                contacts.append({**c.to_json(), "position_object": _floats(est.to_object(c.position)),
                                 "residual": float(res.distance[i]), "residual_sigma": float(res.normalized[i]),
                                 "outlier": bool(res.outlier[i]),
                                 "nearest_feature": FEATURE_NAMES[int(res.feature[i])]})
            out = {
                "software": {"name": "touchreg", "version": software_version(), "log_format": LOG_FORMAT},
                "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                "object": {"spec": self.mesh_spec, "faces": int(self.model.n_faces),
                           "reference_point": _floats(self.model.reference_point)},
                "T_robot_object": est.T_robot_object.tolist(),
                "convention": "x_robot = T_robot_object @ [x_object, 1]; lengths in mesh units",
                "uncertainty": {"translation_95": u.translation_95, "rotation_95_deg": u.rotation_95_deg,
                                "p_within_tolerance": u.p_within, "converged": u.converged,
                                "tol_translation": u.tol_translation, "tol_rotation_deg": u.tol_rotation_deg,
                                "angle_std_deg": u.angle_std_deg, "confidence": s.confidence,
                                "n_outliers": u.n_outliers, "outlier_p_value": u.outlier_p_value,
                                "consistent": u.consistent},
                "contacts": contacts,
                "rejected_contacts": [c.to_json() for c in self.rejected],
                "indicated_point": None if self.indicated_point is None else _floats(self.indicated_point),
                "settings": {**s.to_dict(), "filter": s.filter_config().to_dict()},
                "log": None if self.log is None else str(self.log.path),
            }
            holes = self.holes_in_robot()
            if holes:
                out["validation_holes"] = [{"name": h["name"], "object": _floats(h["object"]),
                                            "robot": _floats(h["robot"])} for h in holes]
            return out

    def export(self, path: str | Path) -> Path:
        """Write the registration as JSON (atomically: a temporary file renamed over the target)."""
        data = self.export_dict()
        path = Path(path).expanduser()
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(data, indent=1, default=_json_default) + "\n")
        os.replace(tmp, path)
        self._log("export", path=str(path))
        return path

    # -- resume --------------------------------------------------------------------------------------------
    @classmethod
    def resume(cls, log: str | Path, **overrides) -> Session:
        """Continue a session from its log: the same settings (unless overridden), the same mesh and every
        contact, re-run deterministically; new events are appended to the same log."""
        state = parse_log(log)
        settings = SessionSettings.from_dict({**state.settings.to_dict(), **overrides})
        if state.mesh_spec is not None:
            settings.object = state.mesh_spec
        sess = cls.__new__(cls)
        sess.settings = settings
        sess.lock = threading.RLock()
        sess.log = None
        sess.model = sess.scenario = sess.features = sess._selector = None
        sess.mesh_spec = None
        sess._reset_state()
        sess._next_id = state.next_id
        sess.version = 0
        sess._prepared = None
        if state.mesh_spec is not None:
            sess.load_mesh(state.mesh_spec)
        if state.contacts:
            sess.indicated_point = state.indicated_point
            sess._rebuild(state.contacts)
            sess.rejected = list(state.rejected)
        sess.log = EventLog(log)
        sess._log("resume", contacts=len(sess.contacts), rejected=len(sess.rejected),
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


def _wrench(w) -> tuple[float, ...] | None:
    if w is None:
        return None
    return tuple(float(v) for v in np.asarray(w, float).ravel()[:6])
