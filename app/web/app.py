"""The web app: composes the panels and the scene layers over one :class:`Session` and one :class:`Rig`,
and routes every input through the gate to a command. ``refresh()`` is "update each layer and panel".
"""

from __future__ import annotations

import threading
from concurrent.futures import Future
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import viser

from ..catalogue import METHODS
from ..rig import Rig
from ..session import Session
from .clients import Clients, Gate
from .commands import Commands
from .layers import (
    CandidatesLayer,
    ContactsLayer,
    HolesLayer,
    IndicatedLayer,
    MissesLayer,
    ObjectLayer,
    ParticlesLayer,
    PointerLayer,
    ProbeLayer,
    Stage,
    SuggestionLayer,
)
from .panels import DisplayPanel, ForcePanel, ModePanel, ProbePanel, RegistrationPanel, SessionPanel


@dataclass
class Panels:
    """The GUI folders, top to bottom."""

    registration: RegistrationPanel
    force: ForcePanel
    probe: ProbePanel
    mode: ModePanel
    display: DisplayPanel
    session: SessionPanel


@dataclass
class Layers:
    """The scene, one layer per element (built for one mesh)."""

    object: ObjectLayer
    particles: ParticlesLayer
    candidates: CandidatesLayer
    suggestion: SuggestionLayer
    contacts: ContactsLayer
    misses: MissesLayer
    indicated: IndicatedLayer
    holes: HolesLayer
    probe: ProbeLayer

    def __iter__(self):
        return (getattr(self, f.name) for f in fields(self))


def _keep(client_id, value) -> None:
    """An input that an action reads later (through :meth:`Gate.value`): nothing to do now."""


class WebApp:
    """The viser app over one :class:`Session` and one :class:`Rig` (see the package docstring).

    ``rig_factory(model, scenario, seed) -> Rig`` rebuilds the simulated rig when the mesh or the mode
    changes (None with real hardware). ``threads=False`` (tests) starts no ticker: call :meth:`tick`.
    The public methods below are the façade the tests and the scripted operator drive: each passes the
    same gate as a tab's input (``client_id`` None: a programmatic call, always allowed).
    """

    def __init__(self, server: viser.ViserServer, session: Session, rig: Rig, *, n_draw: int = 1000,
                 auto_confirm: bool = False, steady_seconds: float = 0.5, export_path: str | Path | None = None,
                 mesh_dir: str | Path | None = None, rig_factory=None, threads: bool = True, tick_hz: float = 30.0,
                 speculate: bool = True) -> None:
        self.server, self.session = server, session
        self.clients = Clients(server)
        self.gate = Gate(self.clients)
        self.commands = Commands(session, rig, self.clients, self, rig_factory=rig_factory,
                                 steady_seconds=steady_seconds, export_path=export_path, mesh_dir=mesh_dir,
                                 speculate=speculate)
        self.last_error: str | None = None
        self._pointers: dict[int, tuple[viser.ClientHandle, PointerLayer]] = {}
        self._pointer_lock = threading.Lock()
        # the layers are updated from the worker (refresh) and from the GUI's callbacks (_show): one at a time, so the
        # last update reads the latest options (an unchecked 'particles' could be redrawn by a refresh in flight)
        self._layers_lock = threading.RLock()
        server.scene.set_up_direction("+z")
        server.gui.configure_theme(show_share_button=False, dark_mode=False, control_width="large",
                                   brand_color=(30, 90, 230))
        gui = server.gui
        model = session.model
        step = round(max(0.1, 0.005 * model.scale), 1) if model is not None else 1.0
        self.panels = Panels(
            RegistrationPanel(gui, auto_confirm=auto_confirm),
            ForcePanel(gui),
            ProbePanel(gui, can_move=rig.can_move, simulated=rig.simulated, step=step),
            ModePanel(gui, session.view, methods=METHODS, can_move=rig.can_move),
            DisplayPanel(gui, n_draw=n_draw),
            SessionPanel(gui, mesh=str(session.mesh_spec or ""), export=self.commands.export_default(),
                         log=session.log.path if session.log is not None else None,
                         mesh_dir=self.commands.mesh_dir))
        self._route()
        self.stage: Stage | None = None
        self.layers: Layers | None = None
        self._build_layers()
        server.on_client_connect(self._on_connect)
        server.on_client_disconnect(self._on_disconnect)
        server.scene.on_click()(lambda ev: self.click(ev.client_id, ev.ray_origin, ev.ray_direction))
        self.refresh()
        self._stop = threading.Event()
        self._ticker: threading.Thread | None = None
        if threads:
            self._ticker = threading.Thread(target=self._tick_loop, args=(tick_hz,), name="touchreg-ui", daemon=True)
            self._ticker.start()

    @property
    def rig(self) -> Rig:
        return self.commands.rig

    @property
    def indicated(self) -> np.ndarray | None:
        return self.commands.indicated

    @property
    def latencies(self) -> list[float]:
        return self.commands.latencies

    # -- routing: every input through the gate ---------------------------------------------------------------
    def _route(self) -> None:
        g, c, p = self.gate, self.commands, self.panels
        r = p.registration
        g.on_click(r.start, c.start)
        g.on_click(r.confirm, c.confirm)
        g.on_choice(r.actions, {"Undo": c.undo, "Reject worst": lambda cid: c.reject(cid, None),
                                "New suggestion": c.skip})
        g.on_value(r.auto_confirm, _keep)
        g.on_value(r.reject_id, _keep, r.REJECT)
        g.on_click(r.reject, lambda cid: c.reject(cid, g.value(r.reject_id)))
        g.on_click(r.undo, c.undo)
        g.on_click(r.skip, c.skip)
        g.on_click(r.reset, c.reset)
        g.on_click(p.force.tare, c.tare)
        pr = p.probe
        if pr.jog is not None:
            g.on_value(pr.step, _keep, pr.STEP)
            g.on_choice(pr.jog, {k: (lambda cid, a=a: c.jog_step(cid, np.array(a, float) * g.value(pr.step)))
                                 for k, a in pr.AXES.items()})
            g.on_click(pr.descend, c.descend)
            g.on_click(pr.halt, c.halt)
            if pr.touch is not None:
                g.on_click(pr.touch, c.touch_suggestion)
        else:
            g.on_value(pr.tip, _keep)
            g.on_click(pr.set_tip, lambda cid: c.set_tip(cid, g.value(pr.tip)))
        m = p.mode
        g.on_value(m.mode, lambda cid, v: c.set_setting(cid, mode=v) is not None)  # refused: shown back
        g.on_value(m.method, lambda cid, v: c.set_setting(cid, method=v))
        g.on_value(m.tol_translation, lambda cid, v: c.set_setting(cid, tol_translation=v), m.TOL_T)
        g.on_value(m.tol_rotation, lambda cid, v: c.set_setting(cid, tol_rotation_deg=v), m.TOL_R)
        g.on_click(m.run_auto, c.run_auto)
        d = p.display
        g.on_value(d.particles, lambda cid, v: self._show("particles", show=v))
        g.on_value(d.draw, lambda cid, v: self._show("particles", n_draw=v), d.DRAW)
        g.on_value(d.candidates, lambda cid, v: self._show("candidates", show=v))
        s = p.session
        g.on_value(s.mesh, _keep)
        g.on_click(s.load, lambda cid: c.load_mesh(cid, g.value(s.mesh)))
        g.on_value(s.export_to, _keep)
        g.on_click(s.export, lambda cid: c.export(cid, g.value(s.export_to)))

    def _show(self, layer: str, **options) -> None:
        if self.layers is None:
            return
        target = getattr(self.layers, layer)
        with self._layers_lock:
            for k, v in options.items():
                setattr(target, k, v)
            target.update(self.session.view)

    def _on_drag(self, client_id, ev) -> None:
        probe = self.layers.probe
        probe.dragging = ev.phase != "end"
        if ev.phase != "update":  # start and end come at the pose of the grab / of the last update
            return
        target = probe.tip_target(self.session.view, self.rig.truth_T, ev.target.position)
        if target is not None and not self.commands.drag_to(client_id, target):
            probe.dragging = False
            probe.put_back()

    # -- tabs ------------------------------------------------------------------------------------------------
    def _on_connect(self, client: viser.ClientHandle) -> None:
        self.clients.connect(client)
        with self._pointer_lock:
            if self.stage is not None:
                self._pointers[client.client_id] = (client, PointerLayer(self.stage, client.scene))
        client.camera.on_update(lambda cam, cid=client.client_id: self._update_pointer(cid))
        self._update_pointer(client.client_id)

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        self.commands.stop_motion_of(client.client_id)
        with self._pointer_lock:
            self._pointers.pop(client.client_id, None)
        self.clients.disconnect(client)

    def _update_pointer(self, client_id: int) -> None:
        with self._pointer_lock:
            entry = self._pointers.get(client_id)
            if entry is None:
                return
            client, layer = entry
            try:
                eye, look_at = np.asarray(client.camera.position, float), np.asarray(client.camera.look_at, float)
            except Exception:  # noqa: BLE001 - no camera message from this tab yet
                return
            layer.update(self.session.view, eye, look_at)

    # -- the scene -------------------------------------------------------------------------------------------
    def _build_layers(self) -> None:
        model = self.session.model
        if model is None:
            self.stage = self.layers = None
            return
        stage = self.stage = Stage(self.server, model)
        sc = self.session.scenario
        d, g = self.panels.display, self.gate
        self.layers = Layers(
            object=ObjectLayer(stage),
            particles=ParticlesLayer(stage, self.session, g.value(d.draw), show=g.value(d.particles)),
            candidates=CandidatesLayer(stage, show=g.value(d.candidates)),
            suggestion=SuggestionLayer(stage),
            contacts=ContactsLayer(stage),
            misses=MissesLayer(stage),
            indicated=IndicatedLayer(stage, sc.prior_halfwidth if sc is not None else 3.0),
            holes=HolesLayer(stage, self.session),
            probe=ProbeLayer(stage, self.rig.can_move))
        probe = self.layers.probe
        if probe.gizmo is not None:
            self.gate.on_drag(probe.gizmo, self._on_drag, probe.put_back)
        with self._pointer_lock:
            for _, old in self._pointers.values():
                old.clear()
            self._pointers = {cid: (c, PointerLayer(stage, c.scene)) for cid, c in self.server.get_clients().items()}

    # -- Display (what the commands call) ----------------------------------------------------------------------
    def refresh(self) -> None:
        """Update each layer and panel from the session (after each operator action)."""
        self.refresh_suggestion()
        v = self.session.view
        if self.layers is not None:
            L = self.layers
            with self._layers_lock:
                for layer in (L.object, L.particles, L.contacts, L.misses, L.holes):
                    layer.update(v)
                L.indicated.update(v, self.commands.indicated)
        self.refresh_panels()

    def refresh_suggestion(self) -> None:
        v = self.session.view
        if self.layers is not None:
            self.layers.suggestion.update(v)
            self.layers.candidates.update(v)
        for cid in list(self._pointers):
            self._update_pointer(cid)

    def refresh_panels(self) -> None:
        v, c, p = self.session.view, self.commands, self.panels
        p.registration.render(v, busy=c.busy, indicated=c.indicated, can_move=self.rig.can_move,
                              holes=self.session.holes_in_robot() if v.converged else [])
        p.mode.render(v, gate=self.gate)
        p.display.render(v)
        p.session.render(v)

    def rebuild(self) -> None:
        if self.layers is not None:
            for layer in self.layers:
                layer.clear()
        self._build_layers()
        self.refresh()

    # -- the UI frame ----------------------------------------------------------------------------------------------
    def _tick_loop(self, hz: float) -> None:
        period = 1.0 / hz
        while not self._stop.wait(period):
            try:
                self.tick()
            except Exception as exc:  # noqa: BLE001 - keep the UI alive, say what happened (once per kind)
                msg = f"UI update failed: {exc}"
                if msg != self.last_error:
                    self.last_error = msg
                    self.clients.notify_all("Display error", msg)

    def tick(self) -> None:
        """One UI frame: force readout and plot, contact state, the probe, speculation, auto-confirm."""
        rig = self.rig
        if not rig.realtime:
            rig.poll()
        st = rig.state()
        v = self.session.view
        # while the worker computes an update the plot waits: the tab's next frame is the suggestion's
        self.panels.force.render(v, st, history=None if self.commands.busy else lambda: rig.force_history(10.0))
        self.panels.probe.render(v, st)
        if self.layers is not None:
            self.layers.probe.update(v, st.tip, rig.truth_T)
        self.commands.on_frame(st, auto_confirm=bool(self.gate.value(self.panels.registration.auto_confirm)))

    # -- the façade ------------------------------------------------------------------------------------------------
    def may_command(self, client_id: int | None) -> bool:
        return self.clients.may_command(client_id)

    def take_control(self, client_id: int | None) -> None:
        self.clients.take_control(client_id)

    def notify(self, client_id: int | None, title: str, body: str, color: str = "red", seconds: float = 8.0) -> None:
        self.clients.notify(client_id, title, body, color, seconds)

    def click(self, client_id, ray_origin, ray_direction) -> np.ndarray | None:
        if not self.commands.clickable():  # a click that means nothing now: no answer, not even to a watcher
            return None
        return self.gate.run(client_id, self.commands.click, ray_origin, ray_direction)

    def set_indicated(self, point) -> np.ndarray:
        return self.commands.set_indicated(point)

    def start(self, client_id, contact=None, source: str = "operator") -> Future | None:
        return self.gate.run(client_id, self.commands.start, contact=contact, source=source)

    def confirm(self, client_id, position=None, source: str = "operator") -> Future | None:
        return self.gate.run(client_id, self.commands.confirm, position=position, source=source)

    def skip(self, client_id) -> Future | None:
        return self.gate.run(client_id, self.commands.skip)

    def undo(self, client_id) -> Future | None:
        return self.gate.run(client_id, self.commands.undo)

    def reject(self, client_id, contact_id: int | None = None) -> Future | None:
        return self.gate.run(client_id, self.commands.reject, contact_id)

    def reset(self, client_id) -> Future | None:
        return self.gate.run(client_id, self.commands.reset)

    def export(self, client_id, path: str | None = None) -> Future | None:
        return self.gate.run(client_id, self.commands.export, path)

    def load_mesh(self, client_id, spec: str) -> Future | None:
        return self.gate.run(client_id, self.commands.load_mesh, spec)

    def set_setting(self, client_id, **changes) -> Future | None:
        return self.gate.run(client_id, self.commands.set_setting, **changes)

    def tare(self, client_id) -> None:
        self.gate.run(client_id, self.commands.tare)

    def set_tip(self, client_id, text: str) -> None:
        self.gate.run(client_id, self.commands.set_tip, text)

    def jog_step(self, client_id, delta) -> None:
        self.gate.run(client_id, self.commands.jog_step, delta)

    def halt(self, client_id) -> None:
        self.gate.run(client_id, self.commands.halt)

    def descend(self, client_id) -> threading.Thread | None:
        return self.gate.run(client_id, self.commands.descend)

    def touch_suggestion(self, client_id, miss_distance: float = 1.0) -> threading.Thread | None:
        return self.gate.run(client_id, self.commands.touch_suggestion, miss_distance)

    def run_auto(self, client_id) -> threading.Thread | None:
        return self.gate.run(client_id, self.commands.run_auto)

    def run_scripted(self, miss_distance: float = 1.0) -> threading.Thread | None:
        return self.commands.run_scripted(miss_distance)

    def close(self) -> None:
        self._stop.set()
        self.commands.motion_stop.set()
        if self._ticker is not None:
            self._ticker.join(2.0)
        self.commands.close()
