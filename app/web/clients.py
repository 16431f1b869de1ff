"""Who may command, and what the tabs are told.

One browser tab, the operator, commands (the first to connect, or whoever presses "Take control"); the
others watch. :class:`Gate` is the one check every state-changing input passes: buttons, numbers,
checkboxes, text fields, dropdowns, the gizmo, scene clicks, and the programmatic calls of the
:class:`~touchreg.app.web.app.WebApp` façade. A watcher's edit of a shared input is reverted (on every
screen, the watcher's included), and a number or choice from the browser is checked on the server: the
browser's min/max are a hint to the user, not a guarantee (any client can send any value).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import viser

from . import text


@dataclass(frozen=True)
class Bounds:
    """The range a number input accepts (checked on the server)."""

    name: str
    lo: float
    hi: float = math.inf
    integer: bool = False

    def check(self, value: Any) -> float | int:
        """``value`` as a float (int if ``integer``); ValueError naming the field and its range otherwise."""
        span = f"{self.lo:g} and {self.hi:g}" if math.isfinite(self.hi) else f"at least {self.lo:g}"
        what = "a whole number" if self.integer else "a number"
        try:
            x = float(value)
        except (TypeError, ValueError):
            x = math.nan
        if not (math.isfinite(x) and self.lo <= x <= self.hi) or (self.integer and x != int(x)):
            rng = f"between {span}" if math.isfinite(self.hi) else span
            raise ValueError(f"{self.name} must be {what} {rng} (got {value!r}); the value was not changed.")
        return int(x) if self.integer else x


class Clients:
    """The connected tabs: which one is the operator, their role banners, notifications."""

    def __init__(self, server: viser.ViserServer) -> None:
        self.server = server
        self.lock = threading.RLock()
        self.operator_id: int | None = None
        self._roles: dict[int, tuple[viser.GuiMarkdownHandle, viser.GuiButtonHandle, viser.ClientHandle]] = {}

    def connect(self, client: viser.ClientHandle) -> None:
        with self.lock:
            live = set(self.server.get_clients())
            if self.operator_id is None or self.operator_id not in live:
                self.operator_id = client.client_id
        role = client.gui.add_markdown("", order=-1000.0)
        take = client.gui.add_button("Take control", order=-999.0, icon=viser.Icon.STEERING_WHEEL)
        take.on_click(lambda ev: self.take_control(ev.client_id))  # not gated: how a watcher takes over
        self._roles[client.client_id] = (role, take, client)
        self._show_roles()
        if client.client_id != self.operator_id:
            client.add_notification("Watching", "Another tab is in control of the registration; this tab "
                                    "watches. Press 'Take control' to command from here.", auto_close_seconds=10.0,
                                    color="yellow")

    def disconnect(self, client: viser.ClientHandle) -> None:
        with self.lock:
            self._roles.pop(client.client_id, None)
            if self.operator_id == client.client_id:
                self.operator_id = None
                rest = sorted(self._roles)
                if rest:
                    self.operator_id = rest[0]
                    self._roles[rest[0]][2].add_notification(
                        "You are the operator", "The operator's tab closed; this tab now commands.",
                        auto_close_seconds=8.0, color="blue")
        self._show_roles()

    def _show_roles(self) -> None:
        for cid, (role, take, _) in list(self._roles.items()):
            role.content = text.OPERATOR if cid == self.operator_id else text.WATCHING
            take.visible = cid != self.operator_id

    def take_control(self, client_id: int | None) -> None:
        if client_id is None:
            return
        with self.lock:
            old = self.operator_id
            self.operator_id = client_id
        self._show_roles()
        if old is not None and old != client_id and old in self._roles:
            self._roles[old][2].add_notification("Control taken", "Another tab took control; this tab now watches.",
                                                 auto_close_seconds=8.0, color="yellow")

    def may_command(self, client_id: int | None, tell: bool = True) -> bool:
        """Programmatic calls (``client_id`` None: tests, the scripted operator) always may; a tab only if it
        is the operator; a tab that may not is told why (if ``tell``)."""
        if client_id is None:
            return True
        with self.lock:
            if self.operator_id is None:
                self.operator_id = client_id
                self._show_roles()
            if client_id == self.operator_id:
                return True
        if tell:
                self.notify(client_id, "This tab is watching", "Another tab is in control. Press 'Take control' (top "
                        "of the panel) to command from this tab.", "yellow")
        return False

    def notify(self, client_id: int | None, title: str, body: str, color: str = "red", seconds: float = 8.0) -> None:
        """A notification to one tab (``client_id``), or to all tabs when it came from no tab."""
        if client_id is None:
            self.notify_all(title, body, color, seconds)
            return
        c = self.server.get_clients().get(client_id)
        if c is not None:
            c.add_notification(title, body, auto_close_seconds=seconds, color=color)

    def notify_all(self, title: str, body: str, color: str = "red", seconds: float = 8.0) -> None:
        for c in self.server.get_clients().values():
            c.add_notification(title, body, auto_close_seconds=seconds, color=color)


def _same(a: Any, b: Any) -> bool:
    try:
        return bool(a == b)
    except (TypeError, ValueError):
        return False


class Gate:
    """Routes every input to its action through :meth:`Clients.may_command` (see the module docstring).

    ``on_click(button, fn)``: ``fn(client_id)``. ``on_choice(group, {option: fn})``. ``on_drag(gizmo,
    apply, put_back)``. ``on_value(input,
    apply, bounds)``: ``apply(client_id, value)`` with the checked value; it returns False to refuse (the
    input then shows the previous value again). :meth:`value` is the last accepted value (what actions
    read, never the raw handle: that may hold a watcher's edit until it is reverted); :meth:`show` sets an
    input from the server without applying it.
    """

    def __init__(self, clients: Clients) -> None:
        self.clients = clients
        self.lock = threading.RLock()
        self._accepted: dict[int, Any] = {}

    def run(self, client_id: int | None, fn: Callable, *args, **kw):
        """``fn(client_id, *args, **kw)`` if that tab may command, else None."""
        if not self.clients.may_command(client_id):
            return None
        return fn(client_id, *args, **kw)

    def on_click(self, button: viser.GuiButtonHandle, fn: Callable[[int | None], Any]) -> None:
        button.on_click(lambda ev: self.run(ev.client_id, fn))

    def on_choice(self, group: viser.GuiButtonGroupHandle, fns: dict[str, Callable[[int | None], Any]]) -> None:
        def clicked(ev) -> None:
            fn = fns.get(ev.target.value)
            if fn is None:  # not one of the buttons: a forged message
                self.clients.notify(ev.client_id, "Refused", f"{ev.target.label or 'buttons'}: no option "
                                    f"{ev.target.value!r}.")
                return
            self.run(ev.client_id, fn)

        group.on_click(clicked)

    def on_drag(self, gizmo: viser.TransformControlsHandle, apply: Callable[[int | None, Any], Any],
                put_back: Callable[[], None]) -> None:
        """``apply(client_id, event)`` for each phase of the operator's drag; a watcher's drag is put back
        (``put_back()``), and the watcher told once per drag, not once per update."""

        def dragged(ev) -> None:
            if not self.clients.may_command(ev.client_id, tell=ev.phase == "start"):
                put_back()
                return
            apply(ev.client_id, ev)

        gizmo.on_update(dragged)

    def on_value(self, handle, apply: Callable[[int | None, Any], Any], bounds: Bounds | None = None) -> None:
        key = id(handle)
        self._accepted[key] = handle.value
        options = tuple(handle.options) if isinstance(handle, viser.GuiDropdownHandle) else None

        def updated(ev) -> None:
            new = ev.target.value
            with self.lock:
                old = self._accepted[key]
                if _same(new, old):  # no change, or the echo of a revert
                    return
                if not self.clients.may_command(ev.client_id):
                    self._revert(handle, old)
                    return
                try:
                    if bounds is not None:
                        new = bounds.check(new)
                    elif options is not None and new not in options:
                        raise ValueError(f"{handle.label}: {new!r} is not one of {', '.join(options)}.")
                except ValueError as exc:
                    self.clients.notify(ev.client_id, "Value refused", str(exc), "orange")
                    self._revert(handle, old)
                    return
                self._accepted[key] = new
            if apply(ev.client_id, new) is False:
                with self.lock:
                    self._accepted[key] = old
                    self._revert(handle, old)

        handle.on_update(updated)

    def _revert(self, handle, value: Any) -> None:
        handle.value = value  # broadcast to every tab; its callback sees the accepted value and does nothing

    def value(self, handle) -> Any:
        return self._accepted[id(handle)]

    def show(self, handle, value: Any) -> None:
        with self.lock:
            self._accepted[id(handle)] = value
            handle.value = value
