"""``touchreg serve``: the human-guided registration web app (viser), after the paper's Fig. 4-5.

The scene is in OBJECT coordinates (the mesh as it is): the particles as short segments along each
particle's probe axis with opacity from its weight (batched thin cylinders: viser lines have no
opacity), the scored candidate touches in green, the suggested touch as a yellow patch on the surface
with the approach direction, the contacts so far coloured by their residual, and the probe. Everything
measured in robot coordinates (contacts, the probe tip) is mapped into the object frame by the current
ESTIMATE, as it must be with real hardware; the only exception is before the first touch with the
simulated arm, when the probe is drawn where the simulation has it (a person at a real robot sees the
probe over the part at that point; the screen is the simulated operator's only view of it).

The panel shows the live force/torque (numbers and a rolling plot), the contact state, the filter
status and the controls. The web layer is a thin view over :class:`touchreg.app.session.Session`: every
button calls one method of :class:`WebApp`, which calls the session in a single worker thread (filter
updates take ~0.1-0.3 s and must not block viser's event loop) and then redraws.

Safety defaults: listens on 127.0.0.1 unless ``--host`` says otherwise; viser's public share tunnel is
disabled for real (its request handler is removed, not only the button hidden); one browser tab, the
operator, commands (the first to connect, or whoever presses "Take control"); other tabs watch and are
told so; simulated hardware unless ``--ft``/``--arm`` say otherwise.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
import warnings
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import numpy as np

from ..core.selection import DEFAULT_METHOD, METHODS
from ..hardware.errors import HardwareError
from ..hardware.wrench import SensorState
from . import security
from .meshes import MeshLoadError
from .rig import Rig, Workspace, hardware_rig, simulated_rig
from .session import Session, SessionError, SessionSettings, View

FAULT_STATES = (SensorState.DISCONNECTED, SensorState.STALLED, SensorState.ERROR)
COLORS = {
    "mesh": (150, 156, 168),
    "particles": (30, 90, 230),
    "candidates": (20, 190, 60),
    "region": (255, 176, 0),
    "arrow": (225, 100, 0),
    "probe": (70, 70, 80),
    "ball": (200, 40, 160),
    "indicated": (255, 120, 0),
    "hole": (0, 170, 200),
    "rejected": (150, 150, 150),
}


# -- small geometry helpers (pure numpy) ---------------------------------------------------------------------
def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """wxyz quaternion(s) of rotation matrices (...,3,3)."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(np.asarray(R, float).reshape(-1, 3, 3)).as_quat()  # xyzw
    return np.concatenate([q[:, 3:], q[:, :3]], axis=1).reshape(np.shape(R)[:-2] + (4,))


def quat_z_to(d: np.ndarray) -> np.ndarray:
    """(N,4) wxyz quaternions rotating +Z onto the unit directions ``d`` (N,3) (half-angle formula)."""
    d = np.asarray(d, float)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    q = np.stack([1.0 + d[:, 2], -d[:, 1], d[:, 0], np.zeros(len(d))], axis=1)  # (1 + z.d, z x d)
    flip = q[:, 0] < 1e-9  # d = -z: any half-turn about a horizontal axis
    q[flip] = (0.0, 1.0, 0.0, 0.0)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def surface_patch(model, point, normal, radius: float, lift: float, rings: int = 7, sectors: int = 32):
    """A disc of ``radius`` about ``point`` draped on the surface: a polar grid in the tangent plane cast
    onto the mesh along ``-normal``, lifted by ``lift`` to avoid z-fighting. Returns (vertices relative
    to ``point``, faces); grid points whose ray misses the part are dropped with their triangles."""
    p, n = np.asarray(point, float), np.asarray(normal, float)
    n = n / np.linalg.norm(n)
    a = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    rho = np.linspace(0.0, radius, rings + 1)[1:]
    phi = np.linspace(0.0, 2 * np.pi, sectors, endpoint=False)
    grid = (rho[:, None, None] * (np.cos(phi)[None, :, None] * a + np.sin(phi)[None, :, None] * b)).reshape(-1, 3)
    local = np.vstack([np.zeros(3), grid])
    origins = p + local + radius * n
    hits = model.raycast(origins, np.broadcast_to(-n, origins.shape), max_distance=3.0 * radius)
    verts = np.where(hits.hit[:, None], hits.points + lift * n - p, np.nan)
    if not hits.hit[0]:
        verts[0] = lift * n
    faces = []
    ring = lambda r, s: 1 + r * sectors + (s % sectors)  # noqa: E731
    for s in range(sectors):
        faces.append((0, ring(0, s), ring(0, s + 1)))
    for r in range(rings - 1):
        for s in range(sectors):
            faces.append((ring(r, s), ring(r + 1, s), ring(r + 1, s + 1)))
            faces.append((ring(r, s), ring(r + 1, s + 1), ring(r, s + 1)))
    faces = np.asarray(faces)
    ok = np.all(np.isfinite(verts[faces]).all(axis=2), axis=1)
    faces = faces[ok]
    used = np.unique(faces)
    remap = np.full(len(verts), -1)
    remap[used] = np.arange(len(used))
    return verts[used], remap[faces]


def feature_edges(model, angle_deg: float = 20.0) -> np.ndarray:
    """(E,2,3) mesh edges where the surface bends by more than ``angle_deg`` (the part's outline and the
    facets' borders: they make the shape readable in a flat-shaded view), plus open boundary edges."""
    f = model.faces
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    face = np.tile(np.arange(len(f)), 3)
    order = np.lexsort((e[:, 1], e[:, 0]))
    e, face = e[order], face[order]
    same = np.all(e[1:] == e[:-1], axis=1)
    i = np.flatnonzero(same)  # pairs (i, i+1) share an edge (manifold edges)
    n = model.face_normals
    cosang = np.einsum("ij,ij->i", n[face[i]], n[face[i + 1]])
    sharp = e[i[cosang < np.cos(np.radians(angle_deg))]]
    lone = np.ones(len(e), bool)
    lone[i] = False
    lone[i + 1] = False
    keep = np.vstack([sharp, e[lone]])
    return model.vertices[keep]


def residual_colors(normalized: np.ndarray) -> np.ndarray:
    """Green (|r| = 0) -> yellow (2 sigma) -> red (>= 4 sigma: an outlier)."""
    x = np.clip(np.abs(np.asarray(normalized, float)) / 4.0, 0.0, 1.0)[:, None]
    green, yellow, red = np.array([40, 180, 80.0]), np.array([240, 200, 40.0]), np.array([220, 40, 40.0])
    lo = green + (yellow - green) * np.clip(2 * x, 0, 1)
    return np.where(x < 0.5, lo, yellow + (red - yellow) * np.clip(2 * x - 1, 0, 1)).astype(np.uint8)


def _fmt(v, digits: int = 2) -> str:
    return "(" + ", ".join(f"{x:.{digits}f}" for x in np.asarray(v, float)) + ")"


class AppTarget:
    """Lets the scripted operator drive the web app through the same actions as the buttons."""

    def __init__(self, app: WebApp, source: str = "scripted") -> None:
        self.app, self.source = app, source

    def view(self) -> View:
        return self.app.session.view

    def start(self, first_contact, indicated_point) -> None:
        if indicated_point is not None:
            self.app.set_indicated(indicated_point)
        fut = self.app.start(None, contact=first_contact, source=self.source)
        if fut is not None:
            fut.result()

    def confirm(self, contact) -> None:
        fut = self.app.confirm(None, position=contact, source=self.source)
        if fut is not None:
            fut.result()

    def skip(self) -> None:
        fut = self.app.skip(None)
        if fut is not None:
            fut.result()


class WebApp:
    """The viser app over one :class:`Session` and one :class:`Rig` (see the module docstring).

    ``rig_factory(model, scenario, seed) -> Rig`` rebuilds the simulated rig when the mesh or the mode
    changes (None with real hardware). ``threads=False`` (tests) starts no ticker: call :meth:`tick`.
    """

    def __init__(self, server, session: Session, rig: Rig, *, n_draw: int = 1000, auto_confirm: bool = False,
                 steady_seconds: float = 0.5, export_path: str | Path | None = None, rig_factory=None,
                 threads: bool = True, tick_hz: float = 30.0, speculate: bool = True) -> None:
        import viser

        self.viser = viser
        self.server = server
        self.session = session
        self.rig = rig
        self.rig_factory = rig_factory
        self.n_draw = int(n_draw)
        self.steady_seconds = steady_seconds
        self._auto_confirm_default = bool(auto_confirm)
        self.speculate = speculate
        self.export_path = Path(export_path) if export_path else None
        self.lock = threading.RLock()
        self.worker = ThreadPoolExecutor(1, thread_name_prefix="touchreg-filter")
        self.busy: str | None = None
        self.operator_id: int | None = None
        self.indicated: np.ndarray | None = None
        self.latencies: list[float] = []  # confirm -> suggestion sent, seconds
        self.last_error: str | None = None
        self._roles: dict[int, tuple] = {}
        self._prepared_serial = -1
        self._motion: threading.Thread | None = None
        self._motion_stop = threading.Event()
        self._motion_client: int | None = None  # security (sec): the tab whose motion runs; its disconnect stops it
        self._jog_client: int | None = None
        self._last_plot = 0.0
        self._gizmo_drag = False
        self._gizmo_last = np.zeros(3)
        self._sensor_state: SensorState | None = None
        self._fault_note: str | None = None
        self._ticker: threading.Thread | None = None
        self._stop = threading.Event()
        self._disable_share()
        server.scene.set_up_direction("+z")
        self._build_gui()
        self._build_scene()
        server.on_client_connect(self._on_connect)
        server.on_client_disconnect(self._on_disconnect)
        server.scene.on_click()(lambda ev: self.click(ev.client_id, ev.ray_origin, ev.ray_direction))
        self.refresh()
        if threads:
            self._ticker = threading.Thread(target=self._tick_loop, args=(tick_hz,), name="touchreg-ui", daemon=True)
            self._ticker.start()

    # -- safety ----------------------------------------------------------------------------------------------
    def _disable_share(self) -> None:
        """No public tunnel, whatever a client sends (viser.md 7): drop the handler, neuter the method."""
        from viser import _messages

        ws = self.server._websock_server
        try:
            ws.unregister_handler(_messages.ShareUrlRequest)
        except (AssertionError, KeyError):
            pass
        self.server.request_share_url = lambda verbose=True: None
        self.server.gui.configure_theme(show_share_button=False, dark_mode=False, control_width="large",
                                        brand_color=(30, 90, 230))

    # -- GUI ---------------------------------------------------------------------------------------------------
    def _build_gui(self) -> None:
        gui, viser = self.server.gui, self.viser
        with gui.add_folder("Registration", expand_by_default=True):
            self.md_instructions = gui.add_markdown("")
            self.btn_start = gui.add_button("Start", color="blue", icon=viser.Icon.PLAYER_PLAY,
                                            hint="start at the detected first touch and the clicked spot")
            self.btn_confirm = gui.add_button("Confirm contact", color="green", icon=viser.Icon.CHECK)
            self.actions = gui.add_button_group("", ("Undo", "Reject worst", "New suggestion"))
            self.cb_auto_confirm = gui.add_checkbox("Auto-confirm steady contacts", self._auto_confirm_default,
                                                    hint="confirm once the contact force has been steady for 0.5 s")
            self.progress = gui.add_progress_bar(0.0, color="blue")
            self.md_status = gui.add_markdown("")
            gui.add_html(
                "<div style='font-size:0.8em;color:#555'>"
                "<span style='color:#1e5ae6'>▮</span> particles (probe axis; opacity = weight) · "
                "<span style='color:#14be3c'>●</span> candidate touches · "
                "<span style='color:#ffb000'>●</span> suggested touch · "
                "<span style='color:#28b450'>●</span>→<span style='color:#dc2828'>●</span> contacts by residual"
                "</div>")
            with gui.add_folder("Reject / reset", expand_by_default=False):
                self.num_reject = gui.add_number("Contact # to reject", 1, step=1, min=0)
                self.btn_reject = gui.add_button("Reject contact as outlier", icon=viser.Icon.X, color="orange")
                self.btn_undo = gui.add_button("Undo last contact", icon=viser.Icon.ARROW_BACK_UP)
                self.btn_skip = gui.add_button("New suggestion", icon=viser.Icon.REFRESH,
                                               hint="the suggested spot cannot be reached")
                self.btn_reset = gui.add_button("Reset registration", icon=viser.Icon.TRASH, color="red")
        with gui.add_folder("Force / torque", expand_by_default=True):
            self.md_contact = gui.add_html("")
            self.md_force = gui.add_markdown("")
            t0 = np.zeros(2)
            U = viser.uplot
            self.plot = gui.add_uplot(
                data=(np.array([-10.0, 0.0]), t0, t0, t0, t0),
                series=(U.Series(label="t (s)"), U.Series(label="Fx", stroke="#d62728", width=1.5),
                        U.Series(label="Fy", stroke="#2ca02c", width=1.5),
                        U.Series(label="Fz", stroke="#1f77b4", width=1.5),
                        U.Series(label="|F|", stroke="#222222", width=2)),
                scales={"x": U.Scale(time=False, auto=True), "y": U.Scale(auto=True)}, aspect=2.2)
            self.btn_tare = gui.add_button("Re-tare (probe free and still)", icon=viser.Icon.SCALE)
        with gui.add_folder("Probe", expand_by_default=True):
            self.md_probe = gui.add_markdown("")
            if self.rig.can_move:
                self.num_step = gui.add_number("Jog step", float(self._default_step()), min=0.01, max=50.0, step=0.1)
                self.jog = gui.add_button_group("Jog (robot)", ("+X", "-X", "+Y", "-Y", "+Z", "-Z"))
                self.btn_descend = gui.add_button("Descend until contact", icon=viser.Icon.ARROW_DOWN)
                if self.rig.simulated:
                    self.btn_touch = gui.add_button("Touch suggestion (simulated operator)",
                                                    icon=viser.Icon.HAND_FINGER)
                self.btn_halt = gui.add_button("Stop motion", color="red", icon=viser.Icon.PLAYER_STOP)
            else:
                self.txt_tip = gui.add_text("Tip X Y Z (pendant)", "")
                self.btn_tip = gui.add_button("Set tip position", icon=viser.Icon.CHECK)
        with gui.add_folder("Mode", expand_by_default=False):
            from .simulate import _all_methods

            s = self.session.settings
            self.dd_mode = gui.add_dropdown("Mode", ("human", "auto"), initial_value=s.mode,
                                            hint="auto: guarded descents at the selected x-y (simulated arm)")
            methods = tuple(_all_methods())
            self.dd_method = gui.add_dropdown("Touch selection", methods,
                                              initial_value=s.method if s.method in methods else methods[0])
            self.num_tol_t = gui.add_number("Tolerance (mesh units)", float(s.tol_translation), min=0.01, step=0.1)
            self.num_tol_r = gui.add_number("Tolerance (deg)", float(s.tol_rotation_deg), min=0.01, step=0.1)
            self.btn_auto = gui.add_button("Run automatic registration", icon=viser.Icon.ROBOT,
                                           disabled=not self.rig.can_move)
        with gui.add_folder("Display", expand_by_default=False):
            self.cb_particles = gui.add_checkbox("Show particles", True)
            self.num_draw = gui.add_number("Particles drawn (top by weight)", self.n_draw, min=0, max=20000, step=100)
            self.cb_candidates = gui.add_checkbox("Show candidate touches", True)
        with gui.add_folder("Session", expand_by_default=False):
            self.txt_mesh = gui.add_text("Mesh (A, B, C, demo or a file)", str(self.session.mesh_spec or ""))
            self.btn_mesh = gui.add_button("Load mesh", icon=viser.Icon.FILE_IMPORT)
            self.txt_export = gui.add_text("Export to", str(self._export_default()))
            self.btn_export = gui.add_button("Export registration (JSON)", icon=viser.Icon.DOWNLOAD)
            log = self.session.log.path if self.session.log is not None else "(none)"
            self.md_session = gui.add_markdown(f"Log: `{log}`")

        def on(handle, fn):
            handle.on_click(lambda ev: fn(ev.client_id))

        on(self.btn_start, self.start)
        on(self.btn_confirm, self.confirm)
        on(self.btn_skip, self.skip)
        on(self.btn_undo, self.undo)
        on(self.btn_reject, lambda cid: self.reject(cid, int(self.num_reject.value)))
        acts = {"Undo": self.undo, "Reject worst": lambda cid: self.reject(cid, None), "New suggestion": self.skip}
        self.actions.on_click(lambda ev: acts[ev.target.value](ev.client_id))
        on(self.btn_reset, self.reset)
        on(self.btn_tare, self.tare)
        on(self.btn_export, lambda cid: self.export(cid, self.txt_export.value))
        on(self.btn_mesh, lambda cid: self.load_mesh(cid, self.txt_mesh.value))
        on(self.btn_auto, self.run_auto)
        self.dd_mode.on_update(lambda ev: self.set_setting(ev.client_id, mode=ev.target.value))
        self.dd_method.on_update(lambda ev: self.set_setting(ev.client_id, method=ev.target.value))
        self.num_tol_t.on_update(lambda ev: self.set_setting(ev.client_id, tol_translation=float(ev.target.value)))
        self.num_tol_r.on_update(lambda ev: self.set_setting(ev.client_id, tol_rotation_deg=float(ev.target.value)))
        self.cb_particles.on_update(lambda ev: self._draw_particles())
        self.num_draw.on_update(lambda ev: self._set_n_draw(ev.target.value))
        self.cb_candidates.on_update(lambda ev: self._draw_suggestion())
        if self.rig.can_move:
            axes = {"+X": (1, 0, 0), "-X": (-1, 0, 0), "+Y": (0, 1, 0), "-Y": (0, -1, 0),
                    "+Z": (0, 0, 1), "-Z": (0, 0, -1)}
            self.jog.on_click(lambda ev: self.jog_step(ev.client_id, np.array(axes[ev.target.value], float)
                                                       * float(self.num_step.value)))
            on(self.btn_descend, self.descend)
            on(self.btn_halt, self.halt)
            if self.rig.simulated:
                on(self.btn_touch, self.touch_suggestion)
        else:
            on(self.btn_tip, lambda cid: self.set_tip(cid, self.txt_tip.value))

    def _default_step(self) -> float:
        return round(max(0.1, 0.005 * self.session.model.scale), 1) if self.session.model is not None else 1.0

    def _export_default(self) -> Path:
        if self.export_path is not None:
            return self.export_path
        if self.session.log is not None:
            p = self.session.log.path
            return p.with_name(p.stem + "-registration.json")
        return Path("registration.json").resolve()

    # -- scene -------------------------------------------------------------------------------------------------
    def _build_scene(self) -> None:
        import trimesh

        scene = self.server.scene
        model = self.session.model
        self._cyl = trimesh.creation.cylinder(radius=1.0, height=1.0, sections=6)
        self._ico = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
        self.h = {}
        if model is None:
            return
        self._ray_model = model.with_probe_radius(0.0)
        scale = model.scale
        self.unit = scale
        scene.configure_environment_map("studio", environment_intensity=0.35)
        scene.configure_default_lights(enabled=True, cast_shadow=False)
        self.h["light"] = scene.add_light_directional("/light", intensity=1.6, wxyz=tuple(quat_z_to(
            np.array([[0.35, -0.55, 0.75]]))[0]))
        self.h["mesh"] = scene.add_mesh_simple("/object", model.vertices, model.faces, color=COLORS["mesh"],
                                              flat_shading=True, side="double")
        edges = feature_edges(model)
        if len(edges):
            self.h["edges"] = scene.add_line_segments("/object_edges", edges, (60, 64, 72), thickness=1.2,
                                                      thickness_units="screen")
        lo, hi = model.bounds
        ref = model.reference_point
        cam = self.server.initial_camera
        offset = np.array([0.38, -0.72, 0.64]) * scale
        right = np.cross(-offset, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        shift = 0.17 * scale * right  # the panel covers the right of the view: show the part left of it
        cam.position = tuple(ref + offset + shift)
        cam.look_at = tuple(ref + shift)
        cam.up = (0.0, 0.0, 1.0)
        self.h["probe"] = scene.add_frame("/probe", show_axes=True, axes_length=0.04 * scale,
                                          axes_radius=0.0025 * scale, visible=False)
        r_ball = max(model.probe_radius, 0.008 * scale)
        scene.add_icosphere("/probe/ball", radius=r_ball, color=COLORS["ball"])
        scene.add_cylinder("/probe/shaft", radius=0.35 * r_ball, height=0.25 * scale, color=COLORS["probe"],
                           position=(0.0, 0.0, 0.125 * scale + r_ball))
        self.h["probe_label"] = scene.add_label("/probe/label", "probe", position=(0.0, 0.0, 0.27 * scale),
                                                font_screen_scale=0.8)
        if self.rig.can_move:
            self._grip = 0.3 * scale  # the gizmo holds the probe at the top of its shaft
            self.h["gizmo"] = scene.add_transform_controls("/gizmo", scale=0.08 * scale, disable_rotations=True,
                                                           disable_sliders=True, visible=False, depth_test=False)
            self.h["gizmo"].on_update(self._on_gizmo)
        for name in ("particles", "contacts", "candidates", "suggestion", "indicated", "holes"):
            self.h.setdefault(name, None)
        self._n_particles_drawn = -1
        self._n_contacts_drawn = -1

    def _remove(self, key: str) -> None:
        h = self.h.get(key)
        if h is not None:
            with warnings.catch_warnings():  # a child goes with its parent: removing it again is fine
                warnings.simplefilter("ignore")
                try:
                    h.remove()
                except Exception:  # noqa: BLE001 - already gone
                    pass
        self.h[key] = None

    def refresh(self) -> None:
        """Redraw everything that depends on the session (after each operator action)."""
        self._draw_suggestion()
        self._draw_particles()
        self._draw_contacts()
        self._draw_indicated()
        self._draw_holes()
        self._update_panels()

    def _display_pose(self) -> tuple[np.ndarray, np.ndarray, bool] | None:
        """(R, b, from_estimate) with x_object = R x_robot + b: the estimate once started; before that the
        simulated truth (simulation only); None with real hardware before the start."""
        est = self.session.view.estimate
        if est is not None:
            return est.rotation, est.translation, True
        T = self.rig.truth_T
        if T is not None:
            R = T[:3, :3].T
            return R, -R @ T[:3, 3], False
        return None

    def _draw_particles(self) -> None:
        scene = self.server.scene
        if self.session.model is None:
            return
        n = self.n_draw if self.cb_particles.value else 0
        pos, axis, w = self.session.particles_for_display(n)
        if len(pos) == 0:
            self._remove("particles")
            self._n_particles_drawn = 0
            return
        L = 0.05 * self.unit
        wxyz = quat_z_to(axis)
        centres = pos + 0.5 * L * axis  # each segment starts at the tip and runs up the probe shaft
        r = 0.0022 * self.unit
        scales = np.tile(np.array([r, r, L], np.float32), (len(pos), 1))
        alpha = (0.12 + 0.88 * np.sqrt(w)).astype(np.float32)
        h = self.h.get("particles")
        if h is not None and self._n_particles_drawn == len(pos):
            with self.server.atomic():
                h.batched_positions = centres.astype(np.float32)
                h.batched_wxyzs = wxyz.astype(np.float32)
                h.batched_opacities = alpha
        else:
            self._remove("particles")
            self.h["particles"] = scene.add_batched_meshes_simple(
                "/particles", self._cyl.vertices, self._cyl.faces, batched_wxyzs=wxyz.astype(np.float32),
                batched_positions=centres.astype(np.float32), batched_scales=scales, batched_colors=COLORS["particles"],
                batched_opacities=alpha, lod="off", cast_shadow=False, receive_shadow=False)
            self._n_particles_drawn = len(pos)

    def _draw_contacts(self) -> None:
        scene = self.server.scene
        v = self.session.view
        est = v.estimate
        for k in [k for k in self.h if k.startswith("label/")]:
            self._remove(k)
        if est is None or not v.contacts:
            self._remove("contacts")
            self._n_contacts_drawn = 0
            return
        pts = est.to_object(np.array([c.position for c in v.contacts]))
        colors = residual_colors(v.derived.residuals.normalized)
        if v.rejected:
            pts = np.vstack([pts, est.to_object(np.array([c.position for c in v.rejected]))])
            colors = np.vstack([colors, np.tile(COLORS["rejected"], (len(v.rejected), 1))]).astype(np.uint8)
        rad = max(self.session.model.probe_radius, 0.011 * self.unit)
        self._remove("contacts")
        self.h["contacts"] = scene.add_batched_meshes_simple(
            "/contacts", self._ico.vertices * rad, self._ico.faces,
            batched_wxyzs=np.tile([1.0, 0, 0, 0], (len(pts), 1)), batched_positions=pts.astype(np.float32),
            batched_colors=colors, lod="off", cast_shadow=False,
            receive_shadow=False)
        for i, c in enumerate(v.contacts):
            self.h[f"label/{c.id}"] = scene.add_label(f"/contact_labels/{c.id}", f"#{c.id}",
                                                      position=pts[i] + 1.6 * rad, font_screen_scale=0.7)

    def _draw_suggestion(self) -> None:
        scene = self.server.scene
        v = self.session.view
        sug = v.suggestion
        if sug is None or self.session.model is None:
            self._remove("suggestion")
            self._remove("arrow")
            self._remove("candidates")
            return
        radius = 0.045 * self.unit
        verts, faces = surface_patch(self._ray_model, sug.point, sug.normal, radius, lift=0.002 * self.unit)
        n = sug.normal / np.linalg.norm(sug.normal)
        with self.server.atomic():
            if len(faces):
                self.h["suggestion"] = scene.add_mesh_simple("/suggestion", verts, faces, color=COLORS["region"],
                                                             side="double", position=tuple(sug.point))
            shaft = np.array([[sug.point + n * 0.16 * self.unit, sug.point + n * 0.012 * self.unit]])
            self.h["arrow"] = scene.add_arrows("/suggestion_arrow", shaft, COLORS["arrow"],
                                               shaft_radius=0.004 * self.unit, head_radius=0.011 * self.unit,
                                               head_length=0.03 * self.unit)
            if sug.candidates is not None and len(sug.candidates) and self.cb_candidates.value:
                q = self._ray_model.query(sug.candidates)
                lifted = q.closest + q.normal * 0.007 * self.unit  # half the dot above the surface
                self.h["candidates"] = scene.add_point_cloud(
                    "/candidates", lifted.astype(np.float32), COLORS["candidates"], point_size=0.014 * self.unit,
                    point_shape="circle", precision="float32")
            else:
                self._remove("candidates")
        self.server.flush()

    def _draw_indicated(self) -> None:
        scene = self.server.scene
        v = self.session.view
        p = v.indicated_point if v.indicated_point is not None else self.indicated
        if p is None or v.settings.mode != "human":
            self._remove("indicated")
            self._remove("indicated_box")
            return
        hw = self.session.scenario.prior_halfwidth if self.session.scenario is not None else 3.0
        self.h["indicated"] = scene.add_icosphere("/indicated", radius=0.008 * self.unit, color=COLORS["indicated"],
                                                  position=tuple(p))
        c = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float) * hw
        sq = np.column_stack([p[0] + c[:, 0], p[1] + c[:, 1], np.full(4, p[2] + 0.004 * self.unit)])
        seg = np.stack([sq, np.roll(sq, -1, axis=0)], axis=1)
        self.h["indicated_box"] = scene.add_line_segments("/indicated_box", seg, COLORS["indicated"], thickness=3.0,
                                                          thickness_units="screen")

    def _draw_holes(self) -> None:
        scene = self.server.scene
        for k in [k for k in self.h if k.startswith("hole/")]:
            self._remove(k)
        v = self.session.view
        if not v.converged:
            return
        for h in self.session.holes_in_robot():
            name = h["name"]
            self.h[f"hole/{name}"] = scene.add_icosphere(f"/holes/{name}", radius=0.012 * self.unit,
                                                         color=COLORS["hole"], position=tuple(h["object"]))
            self.h[f"hole/{name}/label"] = scene.add_label(
                f"/holes/{name}/label", f"{name} robot {_fmt(h['robot'], 1)}", position=(0.0, 0.0, 0.03 * self.unit),
                font_screen_scale=0.75)

    def _set_n_draw(self, n) -> None:
        self.n_draw = max(0, int(n))
        self._draw_particles()

    # -- panels ------------------------------------------------------------------------------------------------
    def _instructions(self, v: View) -> str:
        if self.busy:
            return f"**{self.busy}…**"
        if v.phase == "empty":
            return "Load a mesh (Session ▸ Load mesh)."
        if v.phase == "ready":
            if v.settings.mode == "auto":
                return "**Automatic mode.** Press *Mode ▸ Run automatic registration*."
            steps = ["1. Touch the part anywhere: jog the probe until the contact state shows **contact detected**"
                     + (" (or press *Descend until contact*)." if self.rig.can_move else "."),
                     "2. **Click that spot on the part** in the 3D view.", "3. Press **Start**."]
            if self.indicated is not None:
                steps[1] = f"2. Indicated point {_fmt(self.indicated, 1)} ✓ (click again to change it)."
            return "\n".join(steps)
        if v.phase == "converged":
            return "**Registered ✓** — the registration is within tolerance. Export it (Session ▸ Export)."
        sug = v.suggestion
        where = "" if sug is None else f" at {_fmt(sug.point, 1)}"
        return (f"Touch the **yellow region**{where}, approaching along the orange arrow; then **Confirm contact** "
                "when the state shows *contact detected*.")

    def _update_panels(self) -> None:
        v = self.session.view
        self.md_instructions.content = self._instructions(v)
        d = v.derived
        if d is None:
            self.md_status.content = "No registration yet."
            self.progress.value = 0.0
        else:
            u = d.uncertainty
            s = v.settings
            lines = [
                f"**Contacts** {v.n_contacts} · **particles** {v.n_particles} · **mode** {s.mode} · "
                f"**selection** {s.method}",
                f"**95% position radius** {u.translation_95:.3f} · **95% rotation** {u.rotation_95_deg:.2f}° · "
                f"**angle std** {u.angle_std_deg:.2f}°",
                f"**P(error ≤ {u.tol_translation:g}, ≤ {u.tol_rotation_deg:g}°)** {u.p_within:.3f} — "
                + ("**converged ✓**" if u.converged else "not converged"),
            ]
            if not u.consistent:
                lines.append(f"⚠ **{u.n_outliers} contacts are explained only as outliers** (p = "
                             f"{u.outlier_p_value:.2g}): the filter may have locked onto a wrong pose and will "
                             "not declare convergence. Reject contacts that were not on the part, or keep touching.")
            if v.rejected:
                lines.append("Rejected: " + ", ".join(f"#{c.id}" for c in v.rejected))
            if v.converged:
                T = d.estimate.T_robot_object
                lines.append("**T_robot_object**\n```\n" + "\n".join(" ".join(f"{x:9.3f}" for x in row) for row in T)
                             + "\n```")
                holes = self.session.holes_in_robot()
                if holes:
                    lines.append("**Validation holes (robot frame)**\n" + "\n".join(
                        f"- {h['name']}: {_fmt(h['robot'], 2)}" for h in holes))
            self.md_status.content = "\n\n".join(lines)
            self.progress.value = float(100.0 * min(1.0, u.p_within / max(s.confidence, 1e-9)))
            self.progress.color = "green" if u.converged else "blue"
        # Only Start is ever disabled (while running); everything else answers with a notification.
        self.btn_start.disabled = v.phase not in ("ready", "empty") or v.settings.mode != "human"

    def _tick_loop(self, hz: float) -> None:
        period = 1.0 / hz
        while not self._stop.wait(period):
            try:
                self.tick()
            except Exception as exc:  # noqa: BLE001 - keep the UI alive, say what happened
                self.last_error = f"UI update failed: {exc}"

    def tick(self) -> None:
        """One UI frame: force readout and plot, contact state, the probe, speculation, auto-confirm."""
        if not self.rig.realtime:
            self.rig.poll()
        st = self.rig.state()
        now = time.monotonic()
        self._sensor_notice(st)
        badge = {"free": ("#2f9e44", "free"), "touching": ("#f08c00", "touching"),
                 "contact detected": ("#d9480f", "contact detected"), "biasing": ("#868e96", "taring…"),
                 "over-force": ("#c92a2a", "over-force — back off"), "sensor fault": ("#c92a2a", "sensor fault")}
        col, text = badge.get(st.contact, ("#868e96", st.contact))
        err = ""
        if st.sensor_state in FAULT_STATES or st.sensor_error:
            err = (f"<div style='color:#c92a2a;font-weight:600'>Sensor {st.sensor_state.value}: "
                   f"{st.sensor_error or ''}<br>Contacts so far are kept.</div>")
        # always one line under the badge, so the panel below does not jump as the state changes
        pend = f"<div>threshold {st.threshold:.2f} N</div>" if np.isfinite(st.threshold) else "<div>&nbsp;</div>"
        if st.pending is not None and st.pending.position is not None:
            pend = f"<div>detected at robot {_fmt(st.pending.position, 2)}</div>"
        elif st.pending is not None:
            pend = "<div>type the tip position from the pendant (Probe ▸ Set tip position)</div>"
        self.md_contact.content = (f"<div style='font-size:1.05em'>Contact: <span style='background:{col};color:white;"
                                   f"padding:2px 8px;border-radius:6px;font-weight:600'>{text}</span></div>{pend}{err}")
        if now - self._last_plot >= 0.1:
            self._last_plot = now
            w = st.wrench
            if w is not None:
                self.md_force.content = (f"F = ({w[0]:+6.2f}, {w[1]:+6.2f}, {w[2]:+6.2f}) N · "
                                         f"|F| = **{st.signal:.2f} N**"
                                         f"  \nτ = ({w[3]:+.3f}, {w[4]:+.3f}, {w[5]:+.3f}) N·m · "
                                         f"{st.sensor_state.value} {st.rate_hz:.0f} Hz")
            else:
                self.md_force.content = f"no data yet ({st.sensor_state.value})"
            hist = self.rig.force_history(10.0)
            if len(hist) >= 2:
                hist = hist[:: max(1, len(hist) // 300)]
                t = hist[:, 0] - hist[-1, 0]
                f = hist[:, 1:4]
                self.plot.data = (t, f[:, 0], f[:, 1], f[:, 2], np.linalg.norm(f, axis=1))
            self.md_probe.content = self._probe_text(st)
        self._draw_probe(st)
        v = self.session.view
        # Speculation: start the update the moment a contact is detected (see session.py).
        p = st.pending
        if (self.speculate and p is not None and p.position is not None and p.serial != self._prepared_serial
                and v.phase in ("running", "converged") and self.busy is None):
            self._prepared_serial = p.serial
            self.worker.submit(self._prepare, p.position.copy())
        if (self.cb_auto_confirm.value and p is not None and p.position is not None and v.phase == "running"
                and self.busy is None and (st.steady >= self.steady_seconds
                                           or (p.source == "guarded" and now - p.t >= self.steady_seconds))):
            self.confirm(None)

    def _probe_text(self, st) -> str:
        """Always three lines (a steady layout: the buttons below must not move while the probe does)."""
        if st.tip is None:
            robot = "Tip (robot): not known yet" + (" — type it from the pendant" if not self.rig.can_move else "")
        else:
            robot = f"Tip (robot) {_fmt(st.tip, 2)}"
        est = self.session.view.estimate
        obj = f"Tip (object, by the estimate) {_fmt(est.to_object(st.tip), 2)}" if (est is not None and
                                                                                  st.tip is not None) else \
            "Tip (object): known once started"
        state = f"*{st.busy}…*" if st.busy else ("*moving…*" if st.moving else "idle")
        return f"{robot}  \n{obj}  \n{state}"

    def _prepare(self, position: np.ndarray) -> None:
        try:
            self.session.prepare(position)
        except SessionError:
            pass

    def _sensor_notice(self, st) -> None:
        if st.sensor_state is self._sensor_state:
            return
        prev, self._sensor_state = self._sensor_state, st.sensor_state
        if st.sensor_state in FAULT_STATES:
            self._note_all("Sensor " + st.sensor_state.value, (st.sensor_error or "no data")
                           + " — contacts so far are kept; confirming waits until the sensor is back.", "red")
            self.session_note("hardware", state=st.sensor_state.value, message=st.sensor_error)
        elif prev in FAULT_STATES and st.sensor_state is SensorState.STREAMING:
            self._note_all("Sensor back", "streaming again; the contact detector re-tares when the probe is still.",
                           "green")
            self.session_note("hardware", state=st.sensor_state.value, message=None)

    def session_note(self, kind: str, **data) -> None:
        if self.session.log is not None:
            self.session.log.append(kind, **data)

    def _draw_probe(self, st) -> None:
        pose = self._display_pose()
        h = self.h.get("probe")
        if h is None:
            return
        if pose is None or st.tip is None:
            h.visible = False
            if self.h.get("gizmo") is not None:
                self.h["gizmo"].visible = False
            return
        R, b, from_est = pose
        tip_o = R @ st.tip + b
        key = (tip_o, R)
        last = getattr(self, "_probe_last", None)
        # Redraw only when the probe visibly moved (the arm's reading jitters by ~0.01): every change
        # costs the browser a frame, and software WebGL has few to spare.
        if last is None or np.linalg.norm(tip_o - last[0]) > 2e-4 * self.unit or np.abs(R - last[1]).max() > 1e-4:
            self._probe_last = key
            h.position = tuple(tip_o)
            h.wxyz = tuple(quat_from_matrix(R))
        h.visible = True
        self.h["probe_label"].text = "probe" if from_est else "probe (simulation, until the first touch)"
        g = self.h.get("gizmo")
        if g is not None:
            g.visible = True
            grip = tip_o + self._grip * R[:, 2]  # on top of the shaft: the touched spot stays clickable
            if not self._gizmo_drag and np.linalg.norm(grip - self._gizmo_last) > 1e-3 * self.unit:
                g.position = tuple(grip)
                self._gizmo_last = grip

    # -- operator gating ---------------------------------------------------------------------------------------
    def _on_connect(self, client) -> None:
        with self.lock:
            live = set(self.server.get_clients())
            if self.operator_id is None or self.operator_id not in live:
                self.operator_id = client.client_id
        role = client.gui.add_markdown("", order=-1000.0)
        take = client.gui.add_button("Take control", order=-999.0, icon=self.viser.Icon.STEERING_WHEEL)
        take.on_click(lambda ev: self.take_control(ev.client_id))
        self._roles[client.client_id] = (role, take, client)
        self._update_roles()
        if client.client_id != self.operator_id:
            client.add_notification("Watching", "Another tab is in control of the registration; this tab "
                                    "watches. Press 'Take control' to command from here.", auto_close_seconds=10.0,
                                    color="yellow")

    def _on_disconnect(self, client) -> None:
        self._stop_motion_of(client.client_id)
        with self.lock:
            self._roles.pop(client.client_id, None)
            if self.operator_id == client.client_id:
                self.operator_id = None
                rest = sorted(self._roles)
                if rest:
                    self.operator_id = rest[0]
                    c = self._roles[rest[0]][2]
                    c.add_notification("You are the operator", "The operator's tab closed; this tab now commands.",
                                       auto_close_seconds=8.0, color="blue")
        self._update_roles()

    def _stop_motion_of(self, client_id: int) -> None:
        """security (sec): a tab that closes (or loses its connection) mid-motion stops the motion it commanded."""
        mine = self._motion_busy() and self._motion_client == client_id
        jogging = self._jog_client == client_id and self.rig.can_move and self.rig.state().moving
        if mine or jogging:
            self._motion_stop.set()
            self.rig.halt()
            self._note_all("Motion stopped", "The tab that commanded the motion disconnected; the arm was stopped.",
                           "orange")
            self.session_note("safety", what="commanding tab disconnected: motion stopped", client=client_id)

    def _update_roles(self) -> None:
        for cid, (role, take, _) in list(self._roles.items()):
            if cid == self.operator_id:
                role.content = "🟢 **This tab is the operator** (commands the registration)."
                take.visible = False
            else:
                role.content = "👁 **Watching** — another tab is in control."
                take.visible = True

    def take_control(self, client_id: int | None) -> None:
        if client_id is None:
            return
        with self.lock:
            old = self.operator_id
            self.operator_id = client_id
        self._update_roles()
        if old is not None and old != client_id and old in self._roles:
            self._roles[old][2].add_notification("Control taken", "Another tab took control; this tab now watches.",
                                                 auto_close_seconds=8.0, color="yellow")

    def may_command(self, client_id: int | None) -> bool:
        """Programmatic calls (``client_id`` None: tests, the scripted operator) always may; a tab only if it
        is the operator; a tab that may not is told why."""
        if client_id is None:
            return True
        with self.lock:
            if self.operator_id is None:
                self.operator_id = client_id
                self._update_roles()
            if client_id == self.operator_id:
                return True
        self.notify(client_id, "This tab is watching", "Another tab is in control. Press 'Take control' (top of "
                    "the panel) to command from this tab.", "yellow")
        return False

    def notify(self, client_id: int | None, title: str, body: str, color: str = "red", seconds: float = 8.0) -> None:
        """A notification to one tab (``client_id``), or to all tabs when it came from no tab."""
        if client_id is None:
            self._note_all(title, body, color, seconds)
            return
        c = self.server.get_clients().get(client_id)
        if c is not None:
            c.add_notification(title, body, auto_close_seconds=seconds, color=color)

    def _note_all(self, title: str, body: str, color: str = "red", seconds: float = 8.0) -> None:
        for c in self.server.get_clients().values():
            c.add_notification(title, body, auto_close_seconds=seconds, color=color)

    # -- running work --------------------------------------------------------------------------------------
    def _submit(self, client_id, label: str, fn, t0: float | None = None, after=None) -> Future:
        """Run ``fn`` (a session call) in the worker; then redraw (suggestion first) and report errors."""

        def job():
            self.busy = label
            self._update_panels()
            try:
                out = fn()
                self._draw_suggestion()
                if t0 is not None:
                    self.latencies.append(time.perf_counter() - t0)
                self.busy = None
                self.refresh()
                if after is not None:
                    after(out)
                return out
            except (SessionError, MeshLoadError, HardwareError, ValueError) as exc:
                self.busy = None
                self.notify(client_id, label.capitalize() + " failed" if label else "Error", str(exc))
                self.refresh()
                return None
            finally:
                self.busy = None

        return self.worker.submit(job)

    # -- operator actions ----------------------------------------------------------------------------------
    def click(self, client_id, ray_origin, ray_direction) -> np.ndarray | None:
        """A click in the 3D view: before the start, it indicates where the first touch was."""
        v = self.session.view
        if self.session.model is None or v.phase != "ready" or v.settings.mode != "human":
            return None
        if not self.may_command(client_id):
            return None
        o = np.asarray(ray_origin, float)[None]
        d = np.asarray(ray_direction, float)[None]
        hit = self._ray_model.raycast(o, d)
        if not hit.hit[0]:
            self.notify(client_id, "Missed the part", "That click was not on the part: click on the part's surface "
                        "where the probe touched.", "orange")
            return None
        return self.set_indicated(hit.points[0])

    def set_indicated(self, point) -> np.ndarray:
        self.indicated = np.asarray(point, float).copy()
        self._draw_indicated()
        self._update_panels()
        return self.indicated

    def start(self, client_id, contact=None, source: str = "operator") -> Future | None:
        if not self.may_command(client_id):
            return None
        v = self.session.view
        if v.phase != "ready":
            self.notify(client_id, "Already started", "The registration is running: reset to start again.", "orange")
            return None
        if v.settings.mode == "human" and self.indicated is None:
            self.notify(client_id, "Where did it touch?", "Click the spot on the part where the probe touched, then "
                        "press Start.", "orange")
            return None
        if contact is None:
            p = self.rig.state().pending
            if p is None or p.position is None:
                self.notify(client_id, "No contact detected", "Touch the part first: the contact state must show "
                            "'contact detected'.", "orange")
                return None
            self.rig.clear_pending()
            contact, wrench, source = p.position, p.wrench, source
        else:
            self.rig.clear_pending()
            wrench = None
        indicated = self.indicated
        return self._submit(client_id, "starting", lambda: self.session.start(contact, indicated, source, wrench))

    def confirm(self, client_id, position=None, source: str = "operator") -> Future | None:
        """Confirm the detected contact (or ``position``, from the scripted operator)."""
        t0 = time.perf_counter()
        if not self.may_command(client_id):
            return None
        v = self.session.view
        if v.phase == "ready":
            self.notify(client_id, "Not started", "Press Start for the first touch (after clicking where it touched).",
                        "orange")
            return None
        if v.phase == "empty":
            self.notify(client_id, "No mesh", "Load a mesh first.")
            return None
        wrench = None
        if position is None:
            p = self.rig.state().pending
            if p is None:
                self.notify(client_id, "No contact detected", "Nothing to confirm: touch the part until the contact "
                            "state shows 'contact detected', then confirm.", "orange")
                return None
            if p.position is None:
                self.notify(client_id, "Tip position missing", "Type the tip position from the pendant, then confirm.",
                            "orange")
                return None
            self.rig.clear_pending()
            position, wrench = p.position, p.wrench
            source = "operator" if source == "operator" else source
        else:
            self.rig.clear_pending()
        return self._submit(client_id, "updating", lambda: self.session.add_contact(position, source, wrench), t0=t0)

    def skip(self, client_id) -> Future | None:
        if not self.may_command(client_id):
            return None
        return self._submit(client_id, "new suggestion", self.session.skip_suggestion)

    def undo(self, client_id) -> Future | None:
        if not self.may_command(client_id):
            return None

        def done(rec):
            if rec is not None:
                self.notify(client_id, "Undone", f"contact #{rec.id} removed (it stays in the log).", "blue", 4.0)
                if self.session.view.phase == "ready":
                    self.indicated = None
                    self.refresh()

        return self._submit(client_id, "undo", self.session.undo, after=done)

    def reject(self, client_id, contact_id: int | None = None) -> Future | None:
        if not self.may_command(client_id):
            return None
        cid = None if contact_id is None or contact_id < 0 else int(contact_id)

        def done(rec):
            if rec is not None:
                self.notify(client_id, "Rejected", f"contact #{rec.id} rejected as an outlier; filter re-run "
                            "without it.", "blue", 5.0)

        return self._submit(client_id, "rejecting", lambda: self.session.reject(cid), after=done)

    def reset(self, client_id) -> Future | None:
        if not self.may_command(client_id):
            return None
        self.indicated = None
        self.rig.clear_pending()
        return self._submit(client_id, "reset", self.session.reset)

    def export(self, client_id, path: str | None = None) -> Future | None:
        if not self.may_command(client_id):
            return None
        target = Path(path).expanduser() if path else self._export_default()

        def done(p):
            if p is not None:
                self.notify(client_id, "Exported", f"wrote {p}", "green", 6.0)

        return self._submit(client_id, "export", lambda: self.session.export(target), after=done)

    def load_mesh(self, client_id, spec: str) -> Future | None:
        if not self.may_command(client_id):
            return None
        spec = (spec or "").strip()
        if not spec:
            self.notify(client_id, "No mesh given", "Type A, B, C, demo or the path of a mesh file.", "orange")
            return None
        if self._motion_busy():
            self.notify(client_id, "Busy", "Stop the running motion first.", "orange")
            return None

        def load():
            self.session.load_mesh(spec)
            return spec

        def done(out):
            if out is None:
                return
            self._rebuild_for_model()
            self.notify(client_id, "Mesh loaded", f"{spec}: {self.session.model.n_faces} faces. A new registration "
                        "starts; earlier contacts stay in the log.", "green", 6.0)

        return self._submit(client_id, "loading mesh", load, after=done)

    def set_setting(self, client_id, **changes) -> Future | None:
        if not self.may_command(client_id):
            return None
        if "mode" in changes and self.session.view.phase not in ("ready", "empty"):
            self.notify(client_id, "Mode locked", "The mode can only change before the first touch: reset first.",
                        "orange")
            self.dd_mode.value = self.session.settings.mode
            return None

        def done(_):
            if "mode" in changes and self.rig_factory is not None:
                self._rebuild_for_model()

        return self._submit(client_id, "settings", lambda: self.session.update_settings(**changes), after=done)

    def _rebuild_for_model(self) -> None:
        """A new mesh or mode: a new simulated world, new scene nodes."""
        if self.rig_factory is not None:
            self.rig.stop()
            self.rig = self.rig_factory(self.session.model, self.session.scenario, self.session.settings.seed).start()
        for k in list(self.h):
            self._remove(k)
        self.indicated = None
        self._build_scene()
        self.refresh()

    def tare(self, client_id) -> None:
        if self.may_command(client_id):
            self.rig.rebias()

    def set_tip(self, client_id, text: str) -> None:
        if not self.may_command(client_id):
            return
        try:
            p = self.rig.set_manual_position(text)
        except HardwareError as exc:
            self.notify(client_id, "Tip position", str(exc), "orange")
            return
        self.notify(client_id, "Tip position", f"set to {_fmt(p, 2)}", "blue", 3.0)

    # -- motion (simulated / motion-capable arms) ------------------------------------------------------------
    def _motion_busy(self) -> bool:
        return self._motion is not None and self._motion.is_alive()

    def _run_motion(self, client_id, name: str, fn) -> threading.Thread | None:
        if self._motion_busy():
            self.notify(client_id, "Busy", f"a motion is running ({self.rig.state().busy or 'moving'}): wait or "
                        "press Stop motion.", "orange")
            return None
        self._motion_stop.clear()
        self._motion_client = client_id

        def run():
            try:
                fn()
            except (HardwareError, SessionError, RuntimeError, ValueError) as exc:
                self.notify(client_id, name.capitalize() + " stopped", str(exc), "orange")

        self._motion = threading.Thread(target=run, name=f"touchreg-{name}", daemon=True)
        self._motion.start()
        return self._motion

    def jog_step(self, client_id, delta) -> None:
        if not self.may_command(client_id):
            return
        self._jog_client = client_id
        try:
            self.rig.jog(delta)
        except HardwareError as exc:
            self.notify(client_id, "Jog", str(exc), "orange")

    def _on_gizmo(self, ev) -> None:
        if ev.phase == "start":
            self._gizmo_drag = True
        if ev.phase == "end":
            self._gizmo_drag = False
        if not self.may_command(ev.client_id):
            return
        pose = self._display_pose()
        if pose is None:
            return
        R, b, _ = pose
        target_r = R.T @ (np.asarray(ev.target.position, float) - self._grip * R[:, 2] - b)
        st = self.rig.state()
        if st.tip is None or st.busy is not None:
            return
        self._jog_client = ev.client_id
        try:
            self.rig.jog(target_r - st.tip, speed=2.0 * self.rig.jog_speed)
        except HardwareError as exc:
            self.notify(ev.client_id, "Jog", str(exc), "orange")

    def halt(self, client_id) -> None:
        if self.may_command(client_id):
            self._motion_stop.set()
            self.rig.halt()

    def descend(self, client_id) -> threading.Thread | None:
        if not self.may_command(client_id):
            return None

        def go():
            res = self.rig.guarded([0.0, 0.0, -1.0], max_travel=self.session.model.scale)
            if not res.ok:
                self.notify(client_id, "No contact", res.message, "orange")

        return self._run_motion(client_id, "descent", go)

    def _operator(self, **kw):
        from .operator import ScriptedOperator

        return ScriptedOperator(AppTarget(self), self.rig, seed=self.session.settings.seed + 1,
                                stop=self._motion_stop, speed=kw.pop("speed", 80.0), **kw)

    def touch_suggestion(self, client_id, miss_distance: float = 1.0) -> threading.Thread | None:
        """Simulation: do what the operator would, touch the suggested spot (it is not confirmed)."""
        if not self.may_command(client_id):
            return None
        sug = self.session.view.suggestion
        if sug is None:
            self.notify(client_id, "No suggestion", "Start the registration first.", "orange")
            return None

        def go():
            if self._operator(miss_distance=miss_distance).touch_surface(sug.point, sug.normal) is None:
                self.notify(client_id, "No contact", "The approach found no contact there: press New suggestion.",
                            "orange")

        return self._run_motion(client_id, "touch", go)

    def run_auto(self, client_id) -> threading.Thread | None:
        """The paper's automatic registration with the simulated arm: guarded descents at the selected x-y."""
        if not self.may_command(client_id):
            return None
        if not self.rig.can_move:
            self.notify(client_id, "Not available", "Automatic registration needs a motion-capable arm.")
            return None
        if self.session.settings.mode != "auto":
            if self.session.view.phase != "ready":
                self.notify(client_id, "Automatic mode", "Reset first: the automatic mode starts with its own "
                            "first touch.", "orange")
                return None
            self.dd_mode.value = "auto"  # fires set_setting (worker): new mode, new simulated part pose

        def go():
            self.worker.submit(lambda: None).result()  # let the mode switch (queued first) finish
            self._operator(speed=120.0).run()

        return self._run_motion(client_id, "automatic registration", go)

    def run_scripted(self, miss_distance: float = 1.0) -> threading.Thread | None:
        """``--scripted-operator``: the simulated operator registers live in the browser."""
        return self._run_motion(None, "scripted operator",
                                lambda: self._operator(miss_distance=miss_distance).run())

    # -- shutdown ----------------------------------------------------------------------------------------------
    def close(self) -> None:
        self._stop.set()
        self._motion_stop.set()
        if self._ticker is not None:
            self._ticker.join(2.0)
        if self._motion is not None:
            self._motion.join(5.0)
        self.worker.shutdown(wait=True)
        self.rig.stop()
        self.session.close()


# -- the command line ------------------------------------------------------------------------------------------
def default_log_path() -> Path:
    base = Path(os.environ.get("XDG_STATE_HOME") or Path.home() / ".local" / "state") / "touchreg" / "sessions"
    return base / time.strftime("session-%Y%m%d-%H%M%S.jsonl")


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``touchreg serve`` (sets ``func=main``). With no options: the demo part, simulated F/T
    sensor and arm, http://127.0.0.1 on a free port."""
    p = subparsers.add_parser("serve", help="the registration web app (default: demo part, simulated hardware)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--object", default="demo", help="A, B, C, demo, or a mesh file (STL/OBJ/PLY/GLB/OFF)")
    p.add_argument("--mode", choices=("human", "auto"), default="human")
    p.add_argument("--method", default=DEFAULT_METHOD,
                   help=f"touch selection: random or one of {', '.join(METHODS)} (default {DEFAULT_METHOD})")
    p.add_argument("--ft", default="sim", help="F/T sensor: sim | robotiq:URL | ascii:URL (default sim)")
    p.add_argument("--arm", default="sim", help="arm: sim | manual (default sim)")
    p.add_argument("--host", default="127.0.0.1", help="interface to listen on (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=int, default=0, help="port (default 0: a free one)")
    p.add_argument("--particles", type=int, default=3200)
    p.add_argument("--draw", type=int, default=1000, help="particles drawn in the browser (top by weight)")
    p.add_argument("--seed", type=int, default=None, help="random seed (default: new each run; logged)")
    p.add_argument("--probe-radius", type=float, default=1.0, help="probe ball radius, mesh units (default 1)")
    p.add_argument("--tol-translation", type=float, default=1.0)
    p.add_argument("--tol-rotation", type=float, default=1.0, help="degrees")
    p.add_argument("--log", type=Path, default=None, help="session log (JSON lines; default under ~/.local/state)")
    p.add_argument("--resume", type=Path, default=None, metavar="LOG", help="continue the session of this log")
    p.add_argument("--export", type=Path, default=None, help="where Export writes (default next to the log)")
    p.add_argument("--auto-confirm", action="store_true", help="confirm a contact once the force is steady")
    p.add_argument("--scripted-operator", action="store_true", help="a simulated operator registers live (demo)")
    p.add_argument("--miss-distance", type=float, default=1.0, help="scripted operator: landing error radius")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds (tests, CI)")
    # -- security (sec): see touchreg.app.security and README "Security"
    g = p.add_argument_group("access and motion limits")
    g.add_argument("--token", default=None, help="access token (default: $TOUCHREG_TOKEN, else a new random one; "
                   "printed in the URL)")
    g.add_argument("--token-file", default=None, metavar="FILE", help="read the access token from FILE (kiosks)")
    g.add_argument("--no-token", action="store_true", help="no access token (only with a loopback --host)")
    g.add_argument("--allow-origin", action="append", default=[], metavar="ORIGIN",
                   help="also accept this browser origin, e.g. https://robot.example.com behind a reverse proxy")
    g.add_argument("--allow-host", action="append", default=[], metavar="NAME",
                   help="also accept this name in the Host header (a DNS name of this machine)")
    g.add_argument("--workspace", default=None, metavar="XMIN,XMAX,YMIN,YMAX,ZMIN,ZMAX",
                   help="box in robot coordinates no commanded motion leaves (default: the simulated part's box "
                   "plus a margin)")
    g.add_argument("--max-speed", type=float, default=None, help="speed limit of every commanded motion, mesh "
                   "units/s (default 100)")
    p.set_defaults(func=main)
    return p


def build(args: argparse.Namespace, threads: bool = True):
    """(server, app) from parsed ``serve`` arguments; raises SystemExit(2) with a message on bad input.
    ``app.url`` is the URL to open (with the token), ``app.security`` the :class:`SecurityPolicy`."""
    from .simulate import _all_methods

    method = args.method
    if method not in _all_methods():
        raise SystemExit(f"touchreg serve: unknown method {method!r}; choose from {', '.join(_all_methods())}")
    if args.resume is not None:
        if not Path(args.resume).expanduser().is_file():
            raise SystemExit(f"touchreg serve: no session log at {args.resume}")
        try:
            session = Session.resume(args.resume)
        except (MeshLoadError, SessionError, ValueError, KeyError) as exc:
            raise SystemExit(f"touchreg serve: cannot resume {args.resume}: {exc}") from exc
    else:
        seed = args.seed if args.seed is not None else int(np.random.SeedSequence().entropy % (2**31))
        settings = SessionSettings(object=args.object, mode=args.mode, method=method, particles=args.particles,
                                   seed=seed, tol_translation=args.tol_translation, tol_rotation_deg=args.tol_rotation,
                                   probe_radius=args.probe_radius)
        try:
            session = Session(settings, log=args.log or default_log_path())
        except MeshLoadError as exc:
            raise SystemExit(f"touchreg serve: {exc}") from exc
    s = session.settings
    # -- security (sec): token and Origin/Host policy first (a bad flag must not start anything)
    try:
        token = security.resolve_token(token=getattr(args, "token", None), token_file=getattr(args, "token_file", None),
                                       no_token=getattr(args, "no_token", False), host=args.host)
        policy = security.SecurityPolicy.for_bind(args.host, token, getattr(args, "allow_origin", ()),
                                                  getattr(args, "allow_host", ()))
        limits = {"max_speed": args.max_speed} if getattr(args, "max_speed", None) else {}
        if getattr(args, "workspace", None):
            limits["workspace"] = Workspace.parse(args.workspace)
    except (security.SecurityError, HardwareError) as exc:
        session.close()
        raise SystemExit(f"touchreg serve: {exc}") from exc
    try:
        rig = hardware_rig(args.ft, args.arm, realtime=True, model=session.model, scenario=session.scenario,
                           seed=s.seed, **limits)
        rig.start()
    except (HardwareError, ValueError) as exc:
        session.close()
        raise SystemExit(f"touchreg serve: {exc}") from exc
    factory = None
    if rig.simulated:
        def factory(model, scenario, seed):
            # a new part (mesh or mode): a new default box unless --workspace set one
            return simulated_rig(model, scenario, seed, realtime=True, **limits)
    server = security.create_server(policy, host=args.host, port=args.port, label="touchreg", verbose=False)
    app = WebApp(server, session, rig, n_draw=args.draw, auto_confirm=args.auto_confirm, export_path=args.export,
                 rig_factory=factory, threads=threads)
    app.security = policy
    app.url = security.token_url(server, policy)
    policy.on_refused = lambda r: app._note_all("Connection refused", r.describe()[0].upper() + r.describe()[1:],
                                                "red", 10.0)
    return server, app


def main(args: argparse.Namespace | list[str] | None = None) -> int:
    if not isinstance(args, argparse.Namespace):
        parser = argparse.ArgumentParser(prog="touchreg")
        sub = parser.add_subparsers(dest="command")
        add_parser(sub)
        argv = list(args) if args is not None else sys.argv[1:]
        args = parser.parse_args(["serve", *argv] if not argv or argv[0] != "serve" else argv)
    try:
        server, app = build(args)
    except SystemExit as exc:
        if isinstance(exc.code, str):
            print(exc.code, file=sys.stderr)
            return 2
        raise
    s, rig = app.session.settings, app.rig
    url = app.url  # security (sec): carries the token
    print(f"touchreg serve: '{s.object}' ({app.session.model.n_faces} faces), {s.mode} mode, selection {s.method}, "
          f"{s.particles} particles, seed {s.seed}")
    print(f"  hardware: {rig.description}")
    if app.session.view.n_contacts:
        print(f"  resumed {app.session.view.n_contacts} contacts from {app.session.log.path}")
    print(f"  session log: {app.session.log.path}")
    if rig.can_move and rig.workspace is not None:
        print(f"  workspace (robot frame): {rig.workspace.describe()}; speed limit {rig.max_speed:g}/s")
    if app.security.token is None:
        print("  no access token (--no-token): any program on this machine can drive the arm")
    if not security.is_loopback(args.host):
        import socket

        other = f"http://{socket.gethostname()}:{server.get_port()}/?token={app.security.token}"
        print(f"  listening on {args.host}: from another device open {other} (or this machine's IP address)")
    print(f"\n  open {url} in a browser\n", flush=True)
    if args.scripted_operator:
        if not rig.simulated:
            print("touchreg serve: --scripted-operator needs the simulated hardware", file=sys.stderr)
        else:
            app.run_scripted(args.miss_distance)
    try:
        end = None if args.duration is None else time.monotonic() + args.duration
        while end is None or time.monotonic() < end:
            time.sleep(0.2)
    except KeyboardInterrupt:
        print("\ntouchreg serve: stopping")
    finally:
        app.close()
        server.stop()
        security.gate_of(server).close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
