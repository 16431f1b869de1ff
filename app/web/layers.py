"""The 3D scene, one layer per element. Everything is drawn in OBJECT coordinates (the mesh as it is);
what is measured in robot coordinates (contacts, the probe tip) is mapped by the current estimate.

Each layer holds its viser handles as attributes (None while nothing is drawn), ``update(view)`` redraws
it from the session's :class:`View` and ``clear()`` removes it. A layer is built for one mesh: a new mesh
builds new layers.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import trimesh
import viser

from ..session import Session, View
from . import text
from .geometry import (
    feature_edges,
    hidden_from,
    pointer_segment,
    residual_colors,
    surface_patch,
    wxyz_from_matrix,
    wxyz_z_to,
)

COLORS = {
    "mesh": (150, 156, 168),
    "edges": (60, 64, 72),
    "particles": (30, 90, 230),
    "candidates": (20, 190, 60),
    "region": (255, 176, 0),
    "arrow": (225, 100, 0),
    "probe": (70, 70, 80),
    "ball": (200, 40, 160),
    "indicated": (255, 120, 0),
    "hole": (0, 170, 200),
    "rejected": (150, 150, 150),
    "miss": (120, 120, 135),
}


def remove(handle) -> None:
    """Remove a scene node; a child goes with its parent, so removing it again is fine."""
    if handle is None:
        return
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            handle.remove()
        except Exception:  # noqa: BLE001 - already gone
            pass


@dataclass(frozen=True)
class Stage:
    """What every layer draws with: the server (atomic updates), the mesh, and its size."""

    server: viser.ViserServer
    model: object  # core.geometry.MeshModel

    @property
    def scene(self) -> viser.SceneApi:
        return self.server.scene

    @cached_property
    def ray_model(self):
        """The bare surface (probe radius 0): what a click or a patch is cast onto."""
        return self.model.with_probe_radius(0.0)

    @property
    def unit(self) -> float:
        """The part's size (bounding-box diagonal): every drawn size is a fraction of it."""
        return self.model.scale


def display_pose(view: View, truth_T: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, bool] | None:
    """(R, b, from_estimate) with x_object = R x_robot + b: the estimate once started; before that the
    simulated truth (simulation only: the screen is the simulated operator's only view of the probe);
    None with real hardware before the start."""
    est = view.estimate
    if est is not None:
        return est.rotation, est.translation, True
    if truth_T is not None:
        R = truth_T[:3, :3].T
        return R, -R @ truth_T[:3, 3], False
    return None


class ObjectLayer:
    """The part: flat-shaded mesh, its feature edges, the light, and the initial camera."""

    def __init__(self, stage: Stage) -> None:
        scene, model, scale = stage.scene, stage.model, stage.unit
        scene.configure_environment_map("studio", environment_intensity=0.35)
        scene.configure_default_lights(enabled=True, cast_shadow=False)
        self.light: viser.DirectionalLightHandle = scene.add_light_directional(
            "/light", intensity=1.6, wxyz=tuple(wxyz_z_to(np.array([[0.35, -0.55, 0.75]]))[0]))
        self.mesh: viser.MeshHandle = scene.add_mesh_simple("/object", model.vertices, model.faces,
                                                            color=COLORS["mesh"], flat_shading=True, side="double")
        edges = feature_edges(model)
        self.edges: viser.LineSegmentsHandle | None = None
        if len(edges):
            self.edges = scene.add_line_segments("/object_edges", edges, COLORS["edges"], thickness=1.2,
                                                 thickness_units="screen")
        ref = model.reference_point
        cam = stage.server.initial_camera
        offset = np.array([0.38, -0.72, 0.64]) * scale
        right = np.cross(-offset, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        shift = 0.17 * scale * right  # the panel covers the right of the view: show the part left of it
        cam.position = tuple(ref + offset + shift)
        cam.look_at = tuple(ref + shift)
        cam.up = (0.0, 0.0, 1.0)

    def update(self, view: View) -> None:
        """The part does not change with the registration."""

    def clear(self) -> None:
        for h in (self.light, self.mesh, self.edges):
            remove(h)
        self.edges = None


class ParticlesLayer:
    """The top ``n_draw`` particles by weight as short segments along each particle's probe axis, opacity
    from its weight (batched thin cylinders: viser lines have no opacity)."""

    def __init__(self, stage: Stage, session: Session, n_draw: int, show: bool = True) -> None:
        self.stage, self.session = stage, session
        self.n_draw, self.show = int(n_draw), bool(show)
        self._cyl = trimesh.creation.cylinder(radius=1.0, height=1.0, sections=6)
        self.segments: viser.BatchedMeshHandle | None = None

    def update(self, view: View) -> None:
        pos, axis, w = self.session.particles_for_display(self.n_draw if self.show else 0)
        if len(pos) == 0:
            self.clear()
            return
        unit = self.stage.unit
        L = 0.05 * unit
        wxyz = wxyz_z_to(axis).astype(np.float32)
        centres = (pos + 0.5 * L * axis).astype(np.float32)  # each segment starts at the tip, runs up the shaft
        alpha = (0.12 + 0.88 * np.sqrt(w)).astype(np.float32)
        h = self.segments
        if h is not None and len(h.batched_positions) == len(pos):
            with self.stage.server.atomic():
                h.batched_positions = centres
                h.batched_wxyzs = wxyz
                h.batched_opacities = alpha
            return
        self.clear()
        r = 0.0022 * unit
        self.segments = self.stage.scene.add_batched_meshes_simple(
            "/particles", self._cyl.vertices, self._cyl.faces, batched_wxyzs=wxyz, batched_positions=centres,
            batched_scales=np.tile(np.array([r, r, L], np.float32), (len(pos), 1)),
            batched_colors=COLORS["particles"], batched_opacities=alpha, lod="off", cast_shadow=False,
            receive_shadow=False)

    def clear(self) -> None:
        remove(self.segments)
        self.segments = None


class SuggestionLayer:
    """The suggested touch: a yellow patch draped on the surface and an orange approach arrow."""

    def __init__(self, stage: Stage) -> None:
        self.stage = stage
        self.patch: viser.MeshHandle | None = None
        self.arrow: viser.ArrowsHandle | None = None
        self._drawn = None  # the Suggestion drawn (a new one is a new object)

    def update(self, view: View) -> None:
        sug = view.suggestion
        if sug is None:
            self.clear()
            return
        if sug is self._drawn:
            return
        scene, unit = self.stage.scene, self.stage.unit
        verts, faces = surface_patch(self.stage.ray_model, sug.point, sug.normal, 0.045 * unit, lift=0.002 * unit)
        n = sug.normal / np.linalg.norm(sug.normal)
        with self.stage.server.atomic():
            if len(faces):
                self.patch = scene.add_mesh_simple("/suggestion", verts, faces, color=COLORS["region"],
                                                   side="double", position=tuple(sug.point))
            shaft = np.array([[sug.point + n * 0.16 * unit, sug.point + n * 0.012 * unit]])
            self.arrow = scene.add_arrows("/suggestion_arrow", shaft, COLORS["arrow"], shaft_radius=0.004 * unit,
                                          head_radius=0.011 * unit, head_length=0.03 * unit)
        self.stage.server.flush()
        self._drawn = sug

    def clear(self) -> None:
        remove(self.patch)
        remove(self.arrow)
        self.patch = self.arrow = None
        self._drawn = None


class CandidatesLayer:
    """The candidate touches Algorithm 1 scored for the suggestion, as green dots on the surface."""

    def __init__(self, stage: Stage, show: bool = True) -> None:
        self.stage, self.show = stage, bool(show)
        self.dots: viser.PointCloudHandle | None = None
        self._drawn = None

    def update(self, view: View) -> None:
        sug = view.suggestion
        if sug is None or sug.candidates is None or not len(sug.candidates) or not self.show:
            self.clear()
            return
        if sug is self._drawn:
            return
        unit = self.stage.unit
        q = self.stage.ray_model.query(sug.candidates)
        lifted = q.closest + q.normal * 0.007 * unit  # half the dot above the surface
        self.dots = self.stage.scene.add_point_cloud("/candidates", lifted.astype(np.float32), COLORS["candidates"],
                                                     point_size=0.014 * unit, point_shape="circle",
                                                     precision="float32")
        self._drawn = sug

    def clear(self) -> None:
        remove(self.dots)
        self.dots = None
        self._drawn = None


class ContactsLayer:
    """The contacts so far, coloured by their residual (rejected ones grey), each labelled with its id.

    Light updates: the spheres move and recolour in place while their count holds (one new batch when a contact
    is added or taken back); a label is created once per contact and then only moved (viser sends nothing for
    an unchanged position)."""

    def __init__(self, stage: Stage) -> None:
        self.stage = stage
        self._ico = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
        self.spheres: viser.BatchedMeshHandle | None = None
        self.labels: dict[int, viser.LabelHandle] = {}
        self._radius = 0.0

    def update(self, view: View) -> None:
        est = view.estimate
        if est is None or not view.contacts:
            self.clear()
            return
        pts = est.to_object(np.array([c.position for c in view.contacts]))
        colors = residual_colors(view.derived.residuals.normalized)
        if view.rejected:
            pts = np.vstack([pts, est.to_object(np.array([c.position for c in view.rejected]))])
            colors = np.vstack([colors, np.tile(COLORS["rejected"], (len(view.rejected), 1))]).astype(np.uint8)
        scene = self.stage.scene
        rad = max(self.stage.model.probe_radius, 0.011 * self.stage.unit)
        h = self.spheres
        if h is not None and len(h.batched_positions) == len(pts) and rad == self._radius:
            with self.stage.server.atomic():
                h.batched_positions = pts.astype(np.float32)
                h.batched_colors = colors
        else:
            remove(h)
            self.spheres = scene.add_batched_meshes_simple(
                "/contacts", self._ico.vertices * rad, self._ico.faces,
                batched_wxyzs=np.tile([1.0, 0, 0, 0], (len(pts), 1)), batched_positions=pts.astype(np.float32),
                batched_colors=colors, lod="off", cast_shadow=False, receive_shadow=False)
            self._radius = rad
        ids = {c.id for c in view.contacts}
        for cid in [k for k in self.labels if k not in ids]:
            remove(self.labels.pop(cid))
        for i, c in enumerate(view.contacts):
            at = tuple(float(x) for x in pts[i] + 1.6 * rad)
            label = self.labels.get(c.id)
            if label is None:
                self.labels[c.id] = scene.add_label(f"/contact_labels/{c.id}", f"#{c.id}", position=at,
                                                    font_screen_scale=0.7)
            else:
                label.position = at

    def clear(self) -> None:
        remove(self.spheres)
        for h in self.labels.values():
            remove(h)
        self.spheres, self.labels = None, {}


class MissesLayer:
    """The guarded moves that found nothing, as grey lines from each start (the free space they showed), mapped by
    the current estimate as the contacts are: every one of them should pass beside the drawn part."""

    def __init__(self, stage: Stage) -> None:
        self.stage = stage
        self.lines: viser.LineSegmentsHandle | None = None
        self._drawn: tuple | None = None

    def update(self, view: View) -> None:
        est = view.estimate
        if est is None or not view.misses:
            self.clear()
            return
        key = (tuple(m.id for m in view.misses), est.T_robot_object.tobytes())
        if key == self._drawn:
            return
        starts = np.array([m.start for m in view.misses])
        ends = starts + np.array([m.length * m.direction for m in view.misses])
        seg = np.stack([est.to_object(starts), est.to_object(ends)], axis=1).astype(np.float32)
        remove(self.lines)
        self.lines = self.stage.scene.add_line_segments("/misses", seg, COLORS["miss"], thickness=2.0,
                                                        thickness_units="screen")
        self._drawn = key

    def clear(self) -> None:
        remove(self.lines)
        self.lines, self._drawn = None, None


class IndicatedLayer:
    """Human mode before the start: the clicked first-touch point and the prior's square around it."""

    def __init__(self, stage: Stage, halfwidth: float) -> None:
        self.stage, self.halfwidth = stage, halfwidth
        self.dot: viser.IcosphereHandle | None = None
        self.box: viser.LineSegmentsHandle | None = None
        self._at: np.ndarray | None = None

    def update(self, view: View, clicked: np.ndarray | None = None) -> None:
        """``clicked``: the point clicked before the start (the session has it once started)."""
        p = view.indicated_point if view.indicated_point is not None else clicked
        if p is None or view.settings.mode != "human":
            self.clear()
            return
        if self.dot is not None and self._at is not None and np.array_equal(self._at, p):
            return  # drawn already: nothing to send
        self.clear()
        self._at = np.array(p, float)
        scene, unit = self.stage.scene, self.stage.unit
        self.dot = scene.add_icosphere("/indicated", radius=0.008 * unit, color=COLORS["indicated"], position=tuple(p))
        c = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float) * self.halfwidth
        sq = np.column_stack([p[0] + c[:, 0], p[1] + c[:, 1], np.full(4, p[2] + 0.004 * unit)])
        self.box = scene.add_line_segments("/indicated_box", np.stack([sq, np.roll(sq, -1, axis=0)], axis=1),
                                           COLORS["indicated"], thickness=3.0, thickness_units="screen")

    def clear(self) -> None:
        remove(self.dot)
        remove(self.box)
        self.dot = self.box = None
        self._at = None


@dataclass
class Hole:
    name: str
    dot: viser.IcosphereHandle
    label: viser.LabelHandle


class HolesLayer:
    """Once converged: the part's validation holes, labelled with their robot coordinates (created once, then
    only their labels' text follows the estimate)."""

    def __init__(self, stage: Stage, session: Session) -> None:
        self.stage, self.session = stage, session
        self.holes: list[Hole] = []

    def update(self, view: View) -> None:
        if not view.converged:
            self.clear()
            return
        holes = self.session.holes_in_robot()
        if [h.name for h in self.holes] == [h["name"] for h in holes]:
            for drawn, h in zip(self.holes, holes, strict=True):
                drawn.label.text = text.hole_label(h)
            return
        self.clear()
        scene, unit = self.stage.scene, self.stage.unit
        for h in holes:
            name = h["name"]
            self.holes.append(Hole(
                name,
                scene.add_icosphere(f"/holes/{name}", radius=0.012 * unit, color=COLORS["hole"],
                                    position=tuple(h["object"])),
                scene.add_label(f"/holes/{name}/label", text.hole_label(h), position=(0.0, 0.0, 0.03 * unit),
                                font_screen_scale=0.75)))

    def clear(self) -> None:
        for h in self.holes:
            remove(h.label)
            remove(h.dot)
        self.holes = []


@dataclass
class _Drawn:
    tip: np.ndarray = field(default_factory=lambda: np.full(3, np.inf))
    R: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))
    grip: np.ndarray = field(default_factory=lambda: np.full(3, np.inf))
    shown: tuple = ()  # (visible, label) last sent


class ProbeLayer:
    """The probe (ball, shaft, axes) where the display pose puts the tip, and with a motion-capable arm
    a gizmo on top of the shaft to drag it."""

    def __init__(self, stage: Stage, can_move: bool) -> None:
        scene, model, scale = stage.scene, stage.model, stage.unit
        self.stage = stage
        self.frame: viser.FrameHandle = scene.add_frame("/probe", show_axes=True, axes_length=0.04 * scale,
                                                        axes_radius=0.0025 * scale, visible=False)
        r_ball = max(model.probe_radius, 0.008 * scale)
        self.ball: viser.IcosphereHandle = scene.add_icosphere("/probe/ball", radius=r_ball, color=COLORS["ball"])
        self.shaft: viser.CylinderHandle = scene.add_cylinder(
            "/probe/shaft", radius=0.35 * r_ball, height=0.25 * scale, color=COLORS["probe"],
            position=(0.0, 0.0, 0.125 * scale + r_ball))
        self.label: viser.LabelHandle = scene.add_label("/probe/label", "probe", position=(0.0, 0.0, 0.27 * scale),
                                                        font_screen_scale=0.8)
        self.grip = 0.3 * scale  # the gizmo holds the probe at the top of its shaft
        self.gizmo: viser.TransformControlsHandle | None = None
        if can_move:
            self.gizmo = scene.add_transform_controls("/gizmo", scale=0.08 * scale, disable_rotations=True,
                                                      disable_sliders=True, visible=False, depth_test=False)
        self.dragging = False  # the operator holds the gizmo: do not move it under the mouse
        self._drawn = _Drawn()

    def _show(self, visible: bool, label: str | None = None) -> None:
        """Visibility and label, sent only when they change (this runs at the UI frame rate)."""
        if (visible, label) == self._drawn.shown:
            return
        self._drawn.shown = (visible, label)
        self.frame.visible = visible
        if label is not None:
            self.label.text = label
        if self.gizmo is not None:
            self.gizmo.visible = visible

    def update(self, view: View, tip: np.ndarray | None = None, truth_T: np.ndarray | None = None) -> None:
        pose = display_pose(view, truth_T)
        if pose is None or tip is None:
            self._show(False, None)
            return
        R, b, from_est = pose
        tip_o = R @ tip + b
        d, unit = self._drawn, self.stage.unit
        # Redraw only when the probe visibly moved (the arm's reading jitters by ~0.01): every change
        # costs the browser a frame, and software WebGL has few to spare.
        if np.linalg.norm(tip_o - d.tip) > 2e-4 * unit or np.abs(R - d.R).max() > 1e-4:
            d.tip, d.R = tip_o, R
            self.frame.position = tuple(tip_o)
            self.frame.wxyz = tuple(wxyz_from_matrix(R))
        self._show(True, "probe" if from_est else "probe (simulation, until the first touch)")
        if self.gizmo is not None:
            grip = tip_o + self.grip * R[:, 2]  # on top of the shaft: the touched spot stays clickable
            if not self.dragging and np.linalg.norm(grip - d.grip) > 1e-3 * unit:
                self.gizmo.position = tuple(grip)
                d.grip = grip

    def put_back(self) -> None:
        """Undo a drag that was refused (a watcher's): the gizmo back on the probe."""
        if self.gizmo is not None and np.all(np.isfinite(self._drawn.grip)):
            self.gizmo.position = tuple(self._drawn.grip)

    def tip_target(self, view: View, truth_T, gizmo_position) -> np.ndarray | None:
        """Where the dragged gizmo asks the tip to go, robot frame (None when the probe is not shown)."""
        pose = display_pose(view, truth_T)
        if pose is None:
            return None
        R, b, _ = pose
        return R.T @ (np.asarray(gizmo_position, float) - self.grip * R[:, 2] - b)

    def clear(self) -> None:
        for h in (self.gizmo, self.label, self.shaft, self.ball, self.frame):
            remove(h)
        self.gizmo = None


class PointerLayer:
    """For one tab: when the suggested touch is on a side of the part that tab's camera cannot see, an
    orange arrow beside the part's silhouette pointing round to it, and a label saying so."""

    def __init__(self, stage: Stage, scene: viser.SceneApi) -> None:
        self.stage, self.scene = stage, scene
        self.arrow: viser.ArrowsHandle | None = None
        self.label: viser.LabelHandle | None = None
        self.segment: np.ndarray | None = None  # (2,3) drawn, object frame

    def update(self, view: View, eye, look_at) -> None:
        sug = view.suggestion
        model, unit = self.stage.ray_model, self.stage.unit
        if sug is None or eye is None or not hidden_from(model, eye, sug.point, sug.normal, margin=0.01 * unit):
            self.clear()
            return
        centre, radius = model.reference_point, 0.5 * unit
        seg = pointer_segment(eye, look_at, centre, radius, sug.point)
        if self.segment is not None and np.abs(seg - self.segment).max() < 0.01 * unit:
            return
        self.arrow = self.scene.add_arrows("/pointer", seg[None], COLORS["arrow"], shaft_radius=0.006 * unit,
                                           head_radius=0.018 * unit, head_length=0.05 * unit)
        self.label = self.scene.add_label("/pointer_label", "suggested touch: behind — turn the view",
                                          position=tuple(seg[0]), font_screen_scale=0.8)
        self.segment = seg

    def clear(self) -> None:
        remove(self.arrow)
        remove(self.label)
        self.arrow = self.label = None
        self.segment = None
