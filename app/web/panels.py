"""The control panel, one class per GUI folder. Each holds its viser handles as attributes (built with
viser's ``gui.add_*``, which return them) and ``render(view, rig_state)`` shows the session's
:class:`View` and the rig's :class:`RigState` in them (the wording is in :mod:`.text`). Panels only show;
:class:`~touchreg.app.web.app.WebApp` routes their inputs to the commands through the gate.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import viser

from ..rig import RigState
from ..session import LIMITS, View
from . import text
from .clients import Bounds, Gate


class _Every:
    """True at most once per ``seconds`` (a panel that follows a 30 Hz tick need not redraw at 30 Hz)."""

    def __init__(self, seconds: float) -> None:
        self.seconds, self.last = seconds, -np.inf

    def __call__(self) -> bool:
        now = time.monotonic()
        if now - self.last < self.seconds:
            return False
        self.last = now
        return True


class RegistrationPanel:
    """Registration: what to do next, Start / Confirm, the progress and the filter's status; inside it the
    "Reject / reset" folder."""

    REJECT = Bounds("Contact # to reject", 0, 10**9, integer=True)

    def __init__(self, gui: viser.GuiApi, *, auto_confirm: bool) -> None:
        with gui.add_folder("Registration", expand_by_default=True):
            self.instructions = gui.add_markdown("")
            self.start = gui.add_button("Start", color="blue", icon=viser.Icon.PLAYER_PLAY,
                                        hint="start at the detected first touch and the clicked spot")
            self.confirm = gui.add_button("Confirm contact", color="green", icon=viser.Icon.CHECK)
            self.actions = gui.add_button_group("", ("Undo", "Reject worst", "New suggestion"))
            self.auto_confirm = gui.add_checkbox("Auto-confirm steady contacts", auto_confirm,
                                                 hint="confirm once the contact force has been steady for 0.5 s")
            self.progress = gui.add_progress_bar(0.0, color="blue")
            self.status = gui.add_markdown("")
            gui.add_html(text.LEGEND)
            with gui.add_folder("Reject / reset", expand_by_default=False):
                self.reject_id = gui.add_number(self.REJECT.name, 1, step=1, min=self.REJECT.lo, max=self.REJECT.hi)
                self.reject = gui.add_button("Reject contact as outlier", icon=viser.Icon.X, color="orange")
                self.undo = gui.add_button("Undo last contact", icon=viser.Icon.ARROW_BACK_UP)
                self.skip = gui.add_button("New suggestion", icon=viser.Icon.REFRESH,
                                           hint="the suggested spot cannot be reached")
                self.reset = gui.add_button("Reset registration", icon=viser.Icon.TRASH, color="red")

    def render(self, view: View, rig_state: RigState | None = None, *, busy: str | None = None,
               indicated: np.ndarray | None = None, can_move: bool = True, holes: list[dict] | None = None) -> None:
        self.instructions.content = text.instructions(view, busy=busy, indicated=indicated, can_move=can_move)
        self.status.content = text.status(view, holes or [])
        self.progress.value, self.progress.color = text.progress(view)
        # Only Start is ever disabled (while running); everything else answers with a notification.
        self.start.disabled = view.phase not in ("ready", "empty") or view.settings.mode != "human"


class ForcePanel:
    """Force / torque: the contact state badge, the wrench, a 10 s plot of the force, Re-tare."""

    def __init__(self, gui: viser.GuiApi) -> None:
        with gui.add_folder("Force / torque", expand_by_default=True):
            self.contact = gui.add_html("")
            self.force = gui.add_markdown("")
            t0 = np.zeros(2)
            U = viser.uplot
            self.plot = gui.add_uplot(
                data=(np.array([-10.0, 0.0]), t0, t0, t0, t0),
                series=(U.Series(label="t (s)"), U.Series(label="Fx", stroke="#d62728", width=1.5),
                        U.Series(label="Fy", stroke="#2ca02c", width=1.5),
                        U.Series(label="Fz", stroke="#1f77b4", width=1.5),
                        U.Series(label="|F|", stroke="#222222", width=2)),
                scales={"x": U.Scale(time=False, auto=True), "y": U.Scale(auto=True)}, aspect=2.2)
            self.tare = gui.add_button("Re-tare (probe free and still)", icon=viser.Icon.SCALE)
        self._every = _Every(0.1)
        self._plot_every = _Every(1.0 / self.PLOT_HZ)

    # The plot is most of what the tab receives (bench/bench_browser.py: ~145 KB/s idle at 10 Hz and 300 rows;
    # viser sends it as float64): at 4 Hz and <= 150 rows about a sixth, and it waits while an update is drawn.
    PLOT_HZ = 4.0
    PLOT_ROWS = 150

    def render(self, view: View, rig_state: RigState, history: Callable[[], np.ndarray] | None = None) -> None:
        """The badge every frame; the numbers at 10 Hz; the plot (``history()``: rows t, fx, fy, fz) at
        ``PLOT_HZ`` (``history`` None: not this frame)."""
        self.contact.content = text.contact_badge(rig_state)
        if self._every():
            self.force.content = text.force(rig_state)
        if history is None or not self._plot_every():
            return
        h = history()
        if len(h) >= 2:
            h = h[:: -(-len(h) // self.PLOT_ROWS)]
            f = h[:, 1:4]
            self.plot.data = (h[:, 0] - h[-1, 0], f[:, 0], f[:, 1], f[:, 2], np.linalg.norm(f, axis=1))


class ProbePanel:
    """Probe: the tip position; jog buttons, descend, touch the suggestion and stop with a motion-capable
    arm (``jog`` etc. None otherwise), the typed pendant position with a manual arm (``tip`` etc. None
    otherwise)."""

    AXES = {"+X": (1, 0, 0), "-X": (-1, 0, 0), "+Y": (0, 1, 0), "-Y": (0, -1, 0), "+Z": (0, 0, 1), "-Z": (0, 0, -1)}
    STEP = Bounds("Jog step", 0.01, 50.0)

    def __init__(self, gui: viser.GuiApi, *, can_move: bool, simulated: bool, step: float) -> None:
        self.step = self.jog = self.descend = self.touch = self.halt = None
        self.tip = self.set_tip = None
        with gui.add_folder("Probe", expand_by_default=True):
            self.position = gui.add_markdown("")
            if can_move:
                self.step = gui.add_number(self.STEP.name, float(step), min=self.STEP.lo, max=self.STEP.hi, step=0.1)
                self.jog = gui.add_button_group("Jog (robot)", tuple(self.AXES))
                self.descend = gui.add_button("Descend until contact", icon=viser.Icon.ARROW_DOWN)
                if simulated:
                    self.touch = gui.add_button("Touch suggestion (simulated operator)", icon=viser.Icon.HAND_FINGER)
                self.halt = gui.add_button("Stop motion", color="red", icon=viser.Icon.PLAYER_STOP)
            else:
                self.tip = gui.add_text("Tip X Y Z (pendant)", "")
                self.set_tip = gui.add_button("Set tip position", icon=viser.Icon.CHECK)
        self.can_move = can_move
        self._every = _Every(0.1)

    def render(self, view: View, rig_state: RigState) -> None:
        if self._every():
            self.position.content = text.probe(rig_state, view.estimate, self.can_move)


class ModePanel:
    """Mode: human / automatic, the touch selection method, the tolerances, Run automatic registration."""

    # the session's own ranges (it checks them again)
    TOL_T = Bounds("Tolerance (mesh units)", LIMITS["tol_translation"].lo, LIMITS["tol_translation"].hi)
    TOL_R = Bounds("Tolerance (deg)", LIMITS["tol_rotation_deg"].lo, LIMITS["tol_rotation_deg"].hi)

    def __init__(self, gui: viser.GuiApi, view: View, *, methods: tuple[str, ...], can_move: bool) -> None:
        s = view.settings
        with gui.add_folder("Mode", expand_by_default=False):
            self.mode = gui.add_dropdown("Mode", ("human", "auto"), initial_value=s.mode,
                                         hint="auto: guarded descents at the selected x-y (simulated arm)")
            self.method = gui.add_dropdown("Touch selection", methods,
                                           initial_value=s.method if s.method in methods else methods[0])
            self.tol_translation = gui.add_number(self.TOL_T.name, float(s.tol_translation), min=self.TOL_T.lo,
                                                  max=self.TOL_T.hi, step=0.1)
            self.tol_rotation = gui.add_number(self.TOL_R.name, float(s.tol_rotation_deg), min=self.TOL_R.lo,
                                               max=self.TOL_R.hi, step=0.1)
            self.run_auto = gui.add_button("Run automatic registration", icon=viser.Icon.ROBOT, disabled=not can_move)

    def render(self, view: View, rig_state: RigState | None = None, *, gate: Gate) -> None:
        """Show the session's mode (Run automatic registration changes it)."""
        gate.show(self.mode, view.settings.mode)


class DisplayPanel:
    """Display: which layers to draw and how many particles."""

    DRAW = Bounds("Particles drawn (top by weight)", 0, 20000, integer=True)

    def __init__(self, gui: viser.GuiApi, *, n_draw: int) -> None:
        with gui.add_folder("Display", expand_by_default=False):
            self.particles = gui.add_checkbox("Show particles", True)
            self.draw = gui.add_number(self.DRAW.name, int(n_draw), min=self.DRAW.lo, max=self.DRAW.hi, step=100)
            self.candidates = gui.add_checkbox("Show candidate touches", True)

    def render(self, view: View, rig_state: RigState | None = None) -> None:
        """Nothing follows the session here."""


class SessionPanel:
    """Session: load another mesh (a shipped object, or a file in ``--mesh-dir``), export the registration
    (a file name, written in the folder of ``--export`` or of the log), where the log is."""

    def __init__(self, gui: viser.GuiApi, *, mesh: str, export: Path, log: Path | None,
                 mesh_dir: Path | None) -> None:
        with gui.add_folder("Session", expand_by_default=False):
            self.mesh = gui.add_text("Mesh (A, B, C, demo" + (" or a file name" if mesh_dir else "") + ")", mesh)
            self.load = gui.add_button("Load mesh", icon=viser.Icon.FILE_IMPORT)
            self.export_to = gui.add_text("Export as (file name)", export.name)
            self.export = gui.add_button("Export registration (JSON)", icon=viser.Icon.DOWNLOAD)
            lines = [f"Log: `{log if log is not None else '(none)'}`", f"Exports go to `{export.parent}`"]
            if mesh_dir is not None:
                lines.append(f"Meshes from `{mesh_dir}`")
            self.info = gui.add_markdown("  \n".join(lines))

    def render(self, view: View, rig_state: RigState | None = None) -> None:
        """Nothing follows the session here."""
