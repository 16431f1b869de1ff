"""The operator's actions over one :class:`Session` and one :class:`Rig`.

Session calls run in one worker thread (an update takes 5-51 ms, README: Performance, and must not block
viser's event loop; one thread keeps them in order); arm motions (descents, touches, the automatic and
the scripted registration) run in one motion thread, stopped by Stop motion. After each change the
display (:class:`Display`, the web app) redraws. Commands do not check who calls them: the web app's
:class:`~touchreg.app.web.clients.Gate` does, before calling them. ``client_id`` says whom to answer.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Protocol

import numpy as np

from ...core.objects import OBJECTS
from ...hardware.errors import HardwareError
from ...hardware.wrench import SensorState
from ..meshes import MeshLoadError
from ..rig import Rig, RigState
from ..session import Session, SessionError, View
from .clients import Clients
from .text import FAULT_STATES, fmt

SHIPPED = tuple(OBJECTS)  # the object names every session may load


def _plain_name(name: str) -> bool:
    return bool(name) and name not in (".", "..") and "\x00" not in name and "/" not in name and "\\" not in name


def export_target(folder: Path, name: str) -> Path:
    """Where an export named ``name`` goes: ``folder/name``, a plain ``.json`` file name (".json" added
    when it has no suffix), never a path: the browser names the file, the command line the folder."""
    name = (name or "").strip()
    if not _plain_name(name):
        raise ValueError(f"give a file name only, not a path ({name!r}): exports are written in {folder}.")
    if not Path(name).suffix:
        name += ".json"
    if Path(name).suffix.lower() != ".json":
        raise ValueError(f"{name!r}: an export is a .json file.")
    return folder / name


def _vector3(v) -> np.ndarray | None:
    """``v`` as a finite 3-vector, or None (a browser can send anything)."""
    try:
        a = np.asarray(v, float)
    except (TypeError, ValueError):
        return None
    return a if a.shape == (3,) and np.all(np.isfinite(a)) else None


def mesh_source(spec: str, mesh_dir: Path | None) -> str:
    """What the browser may load: a shipped object by name, or the name of a file in ``mesh_dir``
    (``touchreg serve --mesh-dir``); ValueError saying which otherwise."""
    spec = (spec or "").strip()
    if spec.lower() in {n.lower() for n in SHIPPED}:
        return spec
    shipped = ", ".join(SHIPPED)
    if mesh_dir is None:
        raise ValueError(f"{spec!r} is not a shipped object ({shipped}). To load your own meshes from the browser, "
                         "start touchreg serve with --mesh-dir DIR and type a file name in DIR.")
    if not _plain_name(spec):
        raise ValueError(f"type a shipped object ({shipped}) or the name of a file in {mesh_dir}, not a path "
                         f"({spec!r}).")
    return str(mesh_dir / spec)


class Display(Protocol):
    """What the commands ask of the screen."""

    def refresh(self) -> None: ...  # everything that depends on the session

    def refresh_suggestion(self) -> None: ...  # the suggestion first: what the operator waits for

    def refresh_panels(self) -> None: ...  # the text (busy, instructions)

    def rebuild(self) -> None: ...  # a new mesh or a new rig: new layers


class AppTarget:
    """Lets the scripted operator drive the web app through the same actions as the buttons; its contacts
    are logged with ``source`` ("scripted": the --scripted-operator demo, "auto": the automatic mode)."""

    def __init__(self, commands: Commands, source: str = "scripted") -> None:
        self.commands, self.source = commands, source

    def view(self) -> View:
        return self.commands.session.view

    def start(self, first_contact, indicated_point, approach=None, start=None, wrench=None) -> None:
        if indicated_point is not None:
            self.commands.set_indicated(indicated_point)
        fut = self.commands.start(None, contact=first_contact, source=self.source, approach=approach, start=start,
                                  wrench=wrench)
        if fut is not None:
            fut.result()

    def confirm(self, contact, approach=None, start=None, wrench=None) -> None:
        fut = self.commands.confirm(None, position=contact, source=self.source, approach=approach, start=start,
                                    wrench=wrench)
        if fut is not None:
            fut.result()

    def miss(self, start, direction, length) -> None:
        if self.commands.miss(None, start, direction, length, source=self.source).result() is None:
            raise SessionError("the miss was not recorded (the notice says why)")  # the operator skips instead

    def skip(self) -> None:
        fut = self.commands.skip(None)
        if fut is not None:
            fut.result()


class Commands:
    """The operator actions, the worker and the motion thread (see the module docstring).

    ``rig_factory(model, scenario, seed) -> Rig`` rebuilds the simulated rig when the mesh or the mode
    changes (None with real hardware).
    """

    def __init__(self, session: Session, rig: Rig, clients: Clients, display: Display, *,
                 rig_factory: Callable[..., Rig] | None = None, steady_seconds: float = 0.5,
                 export_path: str | Path | None = None, mesh_dir: str | Path | None = None,
                 speculate: bool = True) -> None:
        self.session, self.rig, self.rig_factory = session, rig, rig_factory
        self.clients, self.display = clients, display
        self.steady_seconds = steady_seconds
        self.export_path = Path(export_path).expanduser().resolve() if export_path else None
        self.mesh_dir = Path(mesh_dir).expanduser().resolve() if mesh_dir else None
        self.speculate = speculate
        self.worker = ThreadPoolExecutor(1, thread_name_prefix="touchreg-filter")
        self.busy: str | None = None  # the running session call, shown in the panel
        self.indicated: np.ndarray | None = None  # the clicked first-touch point, before the start
        self.latencies: list[float] = []  # confirm -> suggestion sent, seconds
        self.motion_stop = threading.Event()
        self._motion: threading.Thread | None = None
        self._motion_client: int | None = None  # the tab whose motion runs: its disconnect stops it
        self._jog_client: int | None = None  # the tab that jogged last
        self._prepared_serial = -1
        self._sensor_state: SensorState | None = None
        self._share_workspace()

    # -- running work ----------------------------------------------------------------------------------------
    def _submit(self, client_id, label: str, fn, t0: float | None = None, after=None) -> Future:
        """Run ``fn`` (a session call) in the worker; then redraw (suggestion first) and report errors."""

        def job():
            self.busy = label
            self.display.refresh_panels()
            try:
                out = fn()
                self.display.refresh_suggestion()
                if t0 is not None:
                    self.latencies.append(time.perf_counter() - t0)
                self.busy = None
                self.display.refresh()
                if after is not None:
                    after(out)
                return out
            except (SessionError, MeshLoadError, HardwareError, ValueError) as exc:
                self.busy = None
                self.clients.notify(client_id, label.capitalize() + " failed" if label else "Error", str(exc))
                self.display.refresh()
                return None
            finally:
                self.busy = None

        return self.worker.submit(job)

    def warm_up(self, methods: tuple[str, ...]) -> Future:
        """Compile the filter and selection kernels (:func:`touchreg.core.warmup.warmup`) in the worker, before
        the operator's first action: a Start or a confirm pressed meanwhile queues behind it, and the panel says
        "compiling kernels: <stage>" instead of the app stalling on numba's compiler (seconds when its cache
        is warm, tens of seconds on a fresh install)."""
        from ...core.warmup import warmup

        def stage(label: str) -> None:
            self.busy = f"compiling kernels: {label}"
            self.display.refresh_panels()

        def job():
            try:
                return warmup(methods=methods, progress=stage)
            finally:
                self.busy = None
                self.display.refresh_panels()

        return self.worker.submit(job)

    def motion_busy(self) -> bool:
        return self._motion is not None and self._motion.is_alive()

    def _run_motion(self, client_id, name: str, fn) -> threading.Thread | None:
        if self.motion_busy():
            self.clients.notify(client_id, "Busy", f"a motion is running ({self.rig.state().busy or 'moving'}): "
                                "wait or press Stop motion.", "orange")
            return None
        self.motion_stop.clear()
        self._motion_client = client_id

        def run():
            try:
                fn()
            except (HardwareError, SessionError, RuntimeError, ValueError) as exc:
                self.clients.notify(client_id, name.capitalize() + " stopped", str(exc), "orange")

        self._motion = threading.Thread(target=run, name=f"touchreg-{name}", daemon=True)
        self._motion.start()
        return self._motion

    # -- the registration --------------------------------------------------------------------------------------
    def clickable(self) -> bool:
        """A click in the 3D view means something: human mode, before the start."""
        v = self.session.view
        return self.session.model is not None and v.phase == "ready" and v.settings.mode == "human"

    def click(self, client_id, ray_origin, ray_direction) -> np.ndarray | None:
        """A click in the 3D view: before the start, it indicates where the first touch was."""
        if not self.clickable():
            return None
        o, d = _vector3(ray_origin), _vector3(ray_direction)
        hit = None
        if o is not None and d is not None and np.linalg.norm(d) > 0:
            hit = self.session.model.with_probe_radius(0.0).raycast(o[None], d[None])
        if hit is None or not hit.hit[0]:
            self.clients.notify(client_id, "Missed the part", "That click was not on the part: click on the part's "
                                "surface where the probe touched.", "orange")
            return None
        return self.set_indicated(hit.points[0])

    def set_indicated(self, point) -> np.ndarray:
        self.indicated = np.asarray(point, float).copy()
        self.display.refresh()
        return self.indicated

    def start(self, client_id, contact=None, source: str = "operator", approach=None, start=None,
              wrench=None) -> Future | None:
        v = self.session.view
        if v.phase != "ready":
            self.clients.notify(client_id, "Already started", "The registration is running: reset to start again.",
                                "orange")
            return None
        if v.settings.mode == "human" and self.indicated is None:
            self.clients.notify(client_id, "Where did it touch?", "Click the spot on the part where the probe "
                                "touched, then press Start.", "orange")
            return None
        if contact is None:
            p = self.rig.state().pending
            if p is None or p.position is None:
                self.clients.notify(client_id, "No contact detected", "Touch the part first: the contact state must "
                                    "show 'contact detected'.", "orange")
                return None
            contact, wrench, approach, start = p.position, p.wrench, p.approach, p.start
        self.rig.clear_pending()
        indicated = self.indicated
        return self._submit(client_id, "starting",
                            lambda: self.session.start(contact, indicated, source, wrench, approach, start))

    def confirm(self, client_id, position=None, source: str = "operator", t0: float | None = None,
                approach=None, start=None, wrench=None) -> Future | None:
        """Confirm the detected contact (or ``position``, ``approach``, ``start`` and ``wrench``, from the scripted
        operator).
        ``t0``: when the operator pressed Confirm (the latency is measured from there)."""
        t0 = time.perf_counter() if t0 is None else t0
        v = self.session.view
        if v.phase == "ready":
            self.clients.notify(client_id, "Not started", "Press Start for the first touch (after clicking where it "
                                "touched).", "orange")
            return None
        if v.phase == "empty":
            self.clients.notify(client_id, "No mesh", "Load a mesh first.")
            return None
        if position is None:
            p = self.rig.state().pending
            if p is None:
                self.clients.notify(client_id, "No contact detected", "Nothing to confirm: touch the part until the "
                                    "contact state shows 'contact detected', then confirm.", "orange")
                return None
            if p.position is None:
                self.clients.notify(client_id, "Tip position missing", "Type the tip position from the pendant, then "
                                    "confirm.", "orange")
                return None
            position, wrench, approach, start = p.position, p.wrench, p.approach, p.start
        self.rig.clear_pending()
        return self._submit(client_id, "updating",
                            lambda: self.session.add_contact(position, source, wrench, approach, start), t0=t0)

    def skip(self, client_id) -> Future:
        return self._submit(client_id, "new suggestion", self.session.skip_suggestion)

    def miss(self, client_id, start, direction, length, source: str = "operator") -> Future:
        """A guarded move found nothing along a free path: evidence for the filter (:meth:`Session.miss`)."""
        return self._submit(client_id, "no contact: updating",
                            lambda: self.session.miss(start, direction, length, source))

    def undo(self, client_id) -> Future:
        def done(rec):
            if rec is not None:
                self.clients.notify(client_id, "Undone", f"contact #{rec.id} removed (it stays in the log).", "blue",
                                    4.0)
                if self.session.view.phase == "ready":
                    self.indicated = None
                    self.display.refresh()

        return self._submit(client_id, "undo", self.session.undo, after=done)

    def reject(self, client_id, contact_id: int | None = None) -> Future:
        cid = None if contact_id is None or contact_id < 0 else int(contact_id)

        def done(rec):
            if rec is not None:
                self.clients.notify(client_id, "Rejected", f"contact #{rec.id} rejected as an outlier; filter re-run "
                                    "without it.", "blue", 5.0)

        return self._submit(client_id, "rejecting", lambda: self.session.reject(cid), after=done)

    def reset(self, client_id) -> Future:
        self.indicated = None
        self.rig.clear_pending()
        return self._submit(client_id, "reset", self.session.reset)

    # -- session -------------------------------------------------------------------------------------------------
    def export_default(self) -> Path:
        """``--export``, else ``<log>-registration.json`` next to the log; its folder is where exports go."""
        if self.export_path is not None:
            return self.export_path
        if self.session.log is not None:
            p = self.session.log.path.resolve()
            return p.with_name(p.stem + "-registration.json")
        return Path("registration.json").resolve()

    def export(self, client_id, name: str | None = None) -> Future | None:
        """Export the registration as ``name`` (a file name; default: :meth:`export_default`'s) in the
        export folder."""
        default = self.export_default()
        try:
            target = export_target(default.parent, name or default.name)
        except ValueError as exc:
            self.clients.notify(client_id, "Export refused", str(exc), "orange")
            return None

        def done(p):
            if p is not None:
                self.clients.notify(client_id, "Exported", f"wrote {p}", "green", 6.0)

        return self._submit(client_id, "export", lambda: self.session.export(target), after=done)

    def load_mesh(self, client_id, spec: str) -> Future | None:
        spec = (spec or "").strip()
        if not spec:
            where = f" or the name of a file in {self.mesh_dir}" if self.mesh_dir is not None else ""
            self.clients.notify(client_id, "No mesh given", f"Type {', '.join(SHIPPED)}{where}.", "orange")
            return None
        try:
            source = mesh_source(spec, self.mesh_dir)
        except ValueError as exc:
            self.clients.notify(client_id, "Mesh refused", str(exc), "orange")
            return None
        if self.motion_busy():
            self.clients.notify(client_id, "Busy", "Stop the running motion first.", "orange")
            return None

        def load():
            self.session.load_mesh(source)
            return spec

        def done(out):
            if out is None:
                return
            self.rebuild()
            self.clients.notify(client_id, "Mesh loaded", f"{spec}: {self.session.model.n_faces} faces. A new "
                                "registration starts; earlier contacts stay in the log.", "green", 6.0)

        return self._submit(client_id, "loading mesh", load, after=done)

    def set_setting(self, client_id, **changes) -> Future | None:
        """Change session settings; None (and the operator is told) when the mode may not change now."""
        if "mode" in changes and self.session.view.phase not in ("ready", "empty"):
            self.clients.notify(client_id, "Mode locked", "The mode can only change before the first touch: reset "
                                "first.", "orange")
            return None

        def done(_):
            if "mode" in changes and self.rig_factory is not None:
                self.rebuild()

        return self._submit(client_id, "settings", lambda: self.session.update_settings(**changes), after=done)

    def rebuild(self) -> None:
        """A new mesh or mode: a new simulated world, new scene layers."""
        if self.rig_factory is not None:
            self.rig.stop()
            self.rig = self.rig_factory(self.session.model, self.session.scenario, self.session.settings.seed).start()
            self._share_workspace()
        self.indicated = None
        self.display.rebuild()

    def _share_workspace(self) -> None:
        """The automatic approaches start inside the rig's workspace (the rig refuses a move out of it)."""
        ws = self.rig.workspace if self.rig.can_move else None
        if ws is not None:
            self.session.set_reach(ws.lo, ws.hi)

    # -- the sensor ------------------------------------------------------------------------------------------------
    def tare(self, client_id) -> None:
        self.rig.rebias()

    def set_tip(self, client_id, text: str) -> None:
        try:
            p = self.rig.set_manual_position(text)
        except HardwareError as exc:
            self.clients.notify(client_id, "Tip position", str(exc), "orange")
            return
        self.clients.notify(client_id, "Tip position", f"set to {fmt(p, 2)}", "blue", 3.0)

    def on_frame(self, st: RigState, *, auto_confirm: bool) -> None:
        """Each UI frame: sensor faults told and logged; speculation (the update starts the moment a contact
        is detected, see :meth:`Session.prepare`); auto-confirm of a steady contact."""
        self._sensor_notice(st)
        v = self.session.view
        p = st.pending
        if (self.speculate and p is not None and p.position is not None and p.serial != self._prepared_serial
                and v.phase in ("running", "converged") and self.busy is None):
            self._prepared_serial = p.serial
            self.worker.submit(self._prepare, p.position.copy(), None if p.approach is None else p.approach.copy(),
                               None if p.start is None else p.start.copy(), p.wrench.copy())
        if (auto_confirm and p is not None and p.position is not None and v.phase == "running" and self.busy is None
                and (st.steady >= self.steady_seconds
                     or (p.source == "guarded" and time.monotonic() - p.t >= self.steady_seconds))):
            self.confirm(None)

    def _prepare(self, position: np.ndarray, approach: np.ndarray | None = None,
                 start: np.ndarray | None = None, wrench: np.ndarray | None = None) -> None:
        try:
            self.session.prepare(position, approach=approach, start=start, wrench=wrench)
        except SessionError:
            pass

    def _sensor_notice(self, st: RigState) -> None:
        if st.sensor_state is self._sensor_state:
            return
        prev, self._sensor_state = self._sensor_state, st.sensor_state
        if st.sensor_state in FAULT_STATES:
            self.clients.notify_all("Sensor " + st.sensor_state.value, (st.sensor_error or "no data")
                                    + " — contacts so far are kept; confirming waits until the sensor is back.",
                                    "red")
            self.log_note("hardware", state=st.sensor_state.value, message=st.sensor_error)
        elif prev in FAULT_STATES and st.sensor_state is SensorState.STREAMING:
            self.clients.notify_all("Sensor back", "streaming again; the contact detector re-tares when the probe is "
                                    "still.", "green")
            self.log_note("hardware", state=st.sensor_state.value, message=None)

    def log_note(self, kind: str, **data) -> None:
        if self.session.log is not None:
            self.session.log.append(kind, **data)

    # -- motion (simulated / motion-capable arms) ----------------------------------------------------------------
    def jog_step(self, client_id, delta) -> None:
        self._jog_client = client_id
        try:
            self.rig.jog(delta)
        except HardwareError as exc:
            self.clients.notify(client_id, "Jog", str(exc), "orange")

    def drag_to(self, client_id, target: np.ndarray) -> bool:
        """The gizmo was dragged: move the tip toward ``target`` (robot frame), unless a motion runs.
        False (and the operator told) when ``target`` is not a finite point within one part size of the
        part, as the estimate (or the simulation) places it: a drag cannot send the arm away."""
        target = _vector3(target)
        est = self.session.view.estimate
        T = self.rig.truth_T
        model = self.session.model
        if target is not None and model is not None and (est is not None or T is not None):
            p = est.to_object(target) if est is not None else (target - T[:3, 3]) @ T[:3, :3]
            lo, hi = model.bounds
            if np.all(p >= lo - model.scale) and np.all(p <= hi + model.scale):
                self._jog_to(client_id, target)
                return True
        self.clients.notify(client_id, "Drag refused", "the gizmo was dragged outside the working volume (one part "
                            "size around the part); the probe stays where it is.", "orange")
        return False

    def _jog_to(self, client_id, target: np.ndarray) -> None:
        st = self.rig.state()
        if st.tip is None or st.busy is not None:
            return
        self._jog_client = client_id
        try:
            self.rig.jog(target - st.tip, speed=2.0 * self.rig.jog_speed)
        except HardwareError as exc:
            self.clients.notify(client_id, "Jog", str(exc), "orange")

    def stop_motion_of(self, client_id: int) -> None:
        """A tab that closes (or loses its connection) mid-motion stops the motion it commanded."""
        mine = self.motion_busy() and self._motion_client == client_id
        jogging = self._jog_client == client_id and self.rig.can_move and self.rig.state().moving
        if mine or jogging:
            self.motion_stop.set()
            self.rig.halt()
            self.clients.notify_all("Motion stopped", "The tab that commanded the motion disconnected; the arm was "
                                    "stopped.", "orange")
            self.log_note("safety", what="commanding tab disconnected: motion stopped", client=client_id)

    def halt(self, client_id) -> None:
        self.motion_stop.set()
        self.rig.halt()

    def descend(self, client_id) -> threading.Thread | None:
        def go():
            res = self.rig.guarded([0.0, 0.0, -1.0], max_travel=self.session.model.scale)
            if not res.ok:
                self.clients.notify(client_id, "No contact", res.message, "orange")
                started = self.session.view.phase in ("running", "converged")
                if res.free_travel is not None and started:  # (set for a no_contact on a free path only)
                    self.miss(client_id, res.start, res.direction, res.free_travel)

        return self._run_motion(client_id, "descent", go)

    def _operator(self, source: str = "scripted", **kw):
        from ..operator import ScriptedOperator

        return ScriptedOperator(AppTarget(self, source), self.rig, seed=self.session.settings.seed + 1,
                                stop=self.motion_stop, speed=kw.pop("speed", 80.0), **kw)

    def touch_suggestion(self, client_id, miss_distance: float = 1.0) -> threading.Thread | None:
        """Simulation: do what the operator would, touch the suggested spot (it is not confirmed)."""
        sug = self.session.view.suggestion
        if sug is None:
            self.clients.notify(client_id, "No suggestion", "Start the registration first.", "orange")
            return None

        def go():
            if self._operator(miss_distance=miss_distance).touch_surface(sug.point, sug.normal, leave=False) is None:
                self.clients.notify(client_id, "No contact", "The approach found no contact there: press New "
                                    "suggestion.", "orange")

        return self._run_motion(client_id, "touch", go)

    def run_auto(self, client_id) -> threading.Thread | None:
        """The paper's automatic registration with the simulated arm: guarded descents at the selected x-y."""
        if not self.rig.can_move:
            self.clients.notify(client_id, "Not available", "Automatic registration needs a motion-capable arm.")
            return None
        if self.session.settings.mode != "auto":
            if self.session.view.phase != "ready":
                self.clients.notify(client_id, "Automatic mode", "Reset first: the automatic mode starts with its own "
                                    "first touch.", "orange")
                return None
            self.set_setting(client_id, mode="auto")  # in the worker: new mode, new simulated part pose

        def go():
            self.worker.submit(lambda: None).result()  # let the mode switch (queued first) finish
            self._operator("auto", speed=120.0).run()

        return self._run_motion(client_id, "automatic registration", go)

    def run_scripted(self, miss_distance: float = 1.0) -> threading.Thread | None:
        """``--scripted-operator``: the simulated operator registers live in the browser."""
        return self._run_motion(None, "scripted operator", lambda: self._operator(miss_distance=miss_distance).run())

    # -- shutdown ----------------------------------------------------------------------------------------------
    def close(self) -> None:
        self.motion_stop.set()
        if self._motion is not None:
            self._motion.join(5.0)
        self.worker.shutdown(wait=True)
        self.rig.stop()
        self.session.close()
