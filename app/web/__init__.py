"""``touchreg serve``: the human-guided registration web app (viser), after the paper's Fig. 4-5.

The scene is in OBJECT coordinates (the mesh as it is): the particles as short segments along each
particle's probe axis with opacity from its weight, the scored candidate touches in green, the
suggested touch as a yellow patch on the surface with the approach direction (and, when it is on a side
the camera cannot see, an arrow beside the part pointing round to it), the contacts so far coloured by
their residual, and the probe. Everything measured in robot coordinates (contacts, the probe tip) is
mapped into the object frame by the current ESTIMATE, as it must be with real hardware; the only
exception is before the first touch with the simulated arm, when the probe is drawn where the simulation
has it (a person at a real robot sees the probe over the part at that point; the screen is the simulated
operator's only view of it).

The panel shows the live force/torque (numbers and a rolling plot), the contact state, the filter
status and the controls. The web layer is a thin view over the registration ``Session``: every input
passes one gate (only the operator's tab commands) to one command, which calls the session in a single
worker thread (an update takes 5-51 ms, README: Performance; it must not block viser's event loop) and
then redraws.

Safety defaults: listens on 127.0.0.1 unless ``--host`` says otherwise; a ``--port`` in use is an error
(not silently another port); viser's public share tunnel is disabled for real (its request handler is
removed, not only the button hidden); one browser tab, the operator, commands (the first to connect, or
whoever presses "Take control"); other tabs watch and are told so, and their edits are reverted;
numbers and choices from the browser are checked on the server; the browser names export files (in
the folder of ``--export`` or of the log) and meshes (shipped objects, or files in ``--mesh-dir``), it
never gives paths; simulated hardware unless ``--ft``/``--arm`` say otherwise.

Modules, after viser's own split of its API: :mod:`.server` (the command line, the locked-down server),
:mod:`.app` (``WebApp``: panels + layers, routing), :mod:`.commands` (the operator actions, the worker
and motion threads), :mod:`.clients` (who may command, notifications, the gate), :mod:`.panels` (one
class per GUI folder), :mod:`.layers` (one class per scene element), :mod:`.text` (View -> markdown),
:mod:`.geometry` (pure numpy for drawing).
"""

from __future__ import annotations

__all__ = ["WebApp", "add_parser", "build", "main"]


def __getattr__(name: str):
    # Lazy: ``touchreg --help`` and the other subcommands need not import viser.
    if name == "WebApp":
        from .app import WebApp

        return WebApp
    if name in ("add_parser", "build", "main"):
        from . import server

        return getattr(server, name)
    raise AttributeError(name)
