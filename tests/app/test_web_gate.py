"""The commanding-tab gate and the server-side checks, through the real viser protocol.

Two tabs (protocol-level clients, :mod:`touchreg.app.web.protocol_client`) on a real server: the first to connect is the
operator, the second watches. Every kind of input a watcher can touch is sent as the browser would send
it; nothing changes, and the watcher's screen (as well as the operator's) shows the value as it was.
Numbers and choices from the operator's tab are checked on the server: out-of-range or forged values
are refused with a message naming the field and its range.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_webapp import first_touch, make_app  # noqa: F401 - make_app is a fixture
from touchreg.app.web.protocol_client import ProtocolClient
from waiting import wait_for


def two_tabs(app):
    port = app.server.get_port()
    op = ProtocolClient(port)
    wait_for(lambda: app.clients.operator_id is not None, what="the operator's tab")
    watcher = ProtocolClient(port)
    wait_for(lambda: len(app.clients._roles) == 2, what="the second tab")
    ids = set(app.clients._roles) - {app.clients.operator_id}
    return op, watcher, app.clients.operator_id, ids.pop()


def refusals(app, client_id) -> int:
    return sum(1 for cid, title, _ in app.notes if cid == client_id and title == "This tab is watching")


@pytest.fixture
def running(make_app):  # noqa: F811 - the fixture
    app = make_app()
    first_touch(app)
    app.tick()
    op, watcher, op_id, watcher_id = two_tabs(app)
    yield app, op, watcher, op_id, watcher_id
    op.close()
    watcher.close()


def test_a_watchers_edit_of_each_kind_of_input_changes_nothing(running):
    app, op, watcher, op_id, wid = running
    p, sess = app.panels, app.session
    settings = sess.settings.to_dict()
    n_contacts = len(sess.contacts)
    tip = app.rig.world.arm.true_tip_position().copy()  # (the reading jitters; the arm does not)
    cases = [  # (input, the watcher's value, the value it must show again)
        (p.mode.tol_translation, 5.0, 1.0),  # number
        (p.display.particles, False, True),  # checkbox
        (p.session.export_to, "/tmp/elsewhere.json", p.session.export_to.value),  # text field
        (p.mode.method, "kde", "random"),  # dropdown
        (p.registration.auto_confirm, True, False),  # checkbox read by the UI frame
    ]
    for handle, value, shown in cases:
        k = refusals(app, wid)
        watcher.set_value(handle, value)
        wait_for(lambda k=k: refusals(app, wid) > k, what=f"the refusal of {handle.label}")
        wait_for(lambda h=handle, s=shown: watcher.last_value(h) == s and op.last_value(h) in (None, s),
                 what=f"{handle.label} shown as it was on both screens")
        assert handle.value == shown and app.gate.value(handle) == shown
    for button, value in [(p.registration.reset, True), (p.registration.undo, True), (p.registration.confirm, True),
                          (p.registration.actions, "Undo"), (p.probe.jog, "+Z"), (p.probe.descend, True),
                          (p.session.export, True), (p.mode.run_auto, True)]:
        k = refusals(app, wid)
        watcher.set_value(button, value)
        wait_for(lambda k=k: refusals(app, wid) > k, what=f"the refusal of {button.label}")
    gizmo = app.layers.probe.gizmo
    grip = np.asarray(gizmo.position, float).copy()
    k = refusals(app, wid)
    watcher.drag("/gizmo", grip + np.array([0.0, 0.0, -30.0]))
    wait_for(lambda: refusals(app, wid) > k, what="the refusal of the drag")
    wait_for(lambda: watcher.last_position("/gizmo") is not None
             and np.allclose(watcher.last_position("/gizmo"), grip, atol=1e-6), what="the gizmo back on the probe")
    np.testing.assert_allclose(gizmo.position, grip, atol=1e-6)
    assert refusals(app, wid) == k + 1  # one notification per drag, not one per drag update
    app.commands.worker.submit(lambda: None).result()  # anything queued has run
    assert sess.settings.to_dict() == settings and len(sess.contacts) == n_contacts
    assert not app.rig.arm.is_moving() and app.rig.state().busy is None
    np.testing.assert_array_equal(app.rig.world.arm.true_tip_position(), tip)
    assert app.layers.particles.segments is not None
    assert refusals(app, op_id) == 0
    # the operator's own edit of the same input applies
    op.set_value(p.mode.tol_translation, 2.0)
    wait_for(lambda: sess.settings.tol_translation == 2.0, what="the operator's tolerance")
    op.set_value(p.display.particles, False)
    wait_for(lambda: app.layers.particles.segments is None, what="the operator hiding the particles")


def test_a_watchers_click_on_the_part_indicates_nothing(make_app):  # noqa: F811 - the fixture
    app = make_app()
    op, watcher, op_id, wid = two_tabs(app)
    try:
        top = app.stage.model.reference_point + np.array([0.0, 0.0, 500.0])
        watcher.click(top, [0.0, 0.0, -1.0])
        wait_for(lambda: refusals(app, wid) == 1, what="the refusal of the click")
        assert app.indicated is None
        for origin, direction in [((math.nan, 0.0, 0.0), (0.0, 0.0, -1.0)), (top, (0.0, 0.0, 0.0))]:
            k = len(app.notes)
            op.click(origin, direction)  # a ray no click makes
            wait_for(lambda k=k: len(app.notes) > k, what="the answer to a forged click")
            assert app.notes[-1][:2] == (op_id, "Missed the part") and app.indicated is None
        op.click(top, [0.0, 0.0, -1.0])
        wait_for(lambda: app.indicated is not None, what="the operator's click")
    finally:
        op.close()
        watcher.close()


def test_numbers_and_choices_are_checked_on_the_server(running):
    """Two layers: the transport gate (:mod:`touchreg.app.web.security`) drops a value the control could not
    have produced; the input gate checks every value that reaches an input (from the transport or set in
    this process) against the field's range, and says which field and which range."""
    app, op, _, op_id, _ = running
    p = app.panels
    step = p.probe.step
    before = app.gate.value(step)
    cases = [
        (step, 1e9, "Jog step must be a number between 0.01 and 50 (got 1000000000.0)"),
        (step, -1.0, "Jog step must be a number between 0.01 and 50"),
        (p.mode.tol_rotation, math.nan, "Tolerance (deg) must be a number between 0.05 and 45 (got nan)"),
        (p.mode.tol_translation, math.inf, "Tolerance (mesh units) must be a number between 0.05 and 50 (got inf)"),
        (p.display.draw, 10**7, "Particles drawn (top by weight) must be a whole number between 0 and 20000"),
        (p.registration.reject_id, -3, "Contact # to reject must be a whole number between 0 and 1e+09"),
        (p.registration.reject_id, 10**10, "Contact # to reject must be a whole number between 0 and 1e+09"),
    ]
    settings = app.session.settings.to_dict()
    shown = {id(h): h.value for h, _, _ in cases}
    for handle, value, message in cases:
        handle.value = value  # as a value reaches the input's callback
        assert app.notes[-1][1] == "Value refused" and message in app.notes[-1][2], (value, app.notes[-1])
        assert handle.value == shown[id(handle)] and app.gate.value(handle) == shown[id(handle)]
    for handle, value, _ in cases:
        op.set_value(handle, value)  # from the operator's tab, through both gates
    op.set_value(p.mode.method, "no-such-method")
    op.set_value(p.mode.mode, "manual")
    op.set_value(p.probe.jog, "+W")  # a button that does not exist
    op.set_value(p.mode.tol_rotation, 2.0)  # in range: it arrives after all the others
    wait_for(lambda: app.session.settings.tol_rotation_deg == 2.0, what="the valid value after the forged ones")
    app.commands.worker.submit(lambda: None).result()
    settings["tol_rotation_deg"] = shown[id(p.mode.tol_rotation)] = 2.0
    assert app.session.settings.to_dict() == settings and app.gate.value(step) == before
    assert len(app.layers.particles.segments.batched_positions) == app.layers.particles.n_draw
    assert not app.rig.arm.is_moving()
    assert [(h.label, h.value) for h, _, _ in cases if h.value != shown[id(h)]] == []
    gizmo = app.layers.probe.gizmo
    grip = np.asarray(gizmo.position, float).copy()
    tip = app.rig.world.arm.true_tip_position().copy()
    for far in (grip + np.array([0.0, 0.0, 1e6]), np.array([math.nan, 0.0, 0.0])):
        k = len(app.notes)
        op.drag("/gizmo", far)
        wait_for(lambda k=k: any(t == "Drag refused" for _, t, _ in app.notes[k:]), what="the refusal of the drag")
        wait_for(lambda: np.allclose(op.last_position("/gizmo") or np.zeros(3), grip), what="the gizmo put back")
    app.commands.worker.submit(lambda: None).result()
    assert not app.rig.arm.is_moving()
    np.testing.assert_array_equal(app.rig.world.arm.true_tip_position(), tip)
    op.drag("/gizmo", grip + np.array([5.0, 0.0, 0.0]))  # within reach: the arm goes
    wait_for(lambda: app.rig.arm.is_moving(), what="the dragged probe to move")
    app.halt(None)
    op.set_value(step, 2.5)  # in range: taken, and a jog moves by it
    wait_for(lambda: app.gate.value(step) == 2.5, what="the new jog step")
