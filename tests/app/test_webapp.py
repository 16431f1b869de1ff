"""The web app without a browser: its handlers driven directly, a stepped simulated rig, no UI thread.

(Real-browser tests are in test_browser.py.)
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from touchreg.app.operator import ScriptedOperator, SessionTarget
from touchreg.app.rig import simulated_rig
from touchreg.app.session import Session, SessionSettings, read_log
from touchreg.app.web import WebApp
from touchreg.app.web import server as webserver
from touchreg.app.web.geometry import feature_edges, hidden_from, surface_patch, wxyz_from_matrix, wxyz_z_to
from touchreg.app.web.layers import PointerLayer


@pytest.fixture
def make_app(tmp_path):
    made = []

    def make(obj="demo", mode="human", particles=400, n_draw=300, method="random", seed=4):
        sess = Session(SessionSettings(object=obj, mode=mode, particles=particles, seed=seed, method=method,
                                       probe_radius=1.0), log=tmp_path / f"{obj}-{mode}.jsonl")
        rig = simulated_rig(sess.model, sess.scenario, seed=seed, realtime=False).start()
        server = webserver.open_server("127.0.0.1", 0)
        app = WebApp(server, sess, rig, n_draw=n_draw, threads=False, mesh_dir=tmp_path,
                     rig_factory=lambda m, sc, sd: simulated_rig(m, sc, sd, realtime=False))
        notes = []
        app.clients.notify = lambda cid, title, body, color="red", seconds=8.0: notes.append((cid, title, body))
        app.notes = notes
        made.append((app, server))
        return app

    yield make
    for app, server in made:
        app.close()
        server.stop()


def first_touch(app: WebApp) -> np.ndarray:
    """Descend until contact (the app's button), click where it touched, press Start."""
    app.descend(None).join()
    app.tick()
    st = app.rig.state()
    assert st.contact == "contact detected"
    p_obj = app.rig.world.to_object(st.pending.position)[0]  # where it really touched, seen from above
    assert app.click(None, p_obj + np.array([0.0, 0.0, 80.0]), [0.0, 0.0, -1.0]) is not None
    app.start(None).result()
    return st.pending.position


def test_share_tunnel_is_disabled_and_defaults_are_safe(make_app):
    app = make_app()
    from viser import _messages

    assert _messages.ShareUrlRequest not in app.server._websock_server._incoming_handlers
    assert app.server.request_share_url() is None and app.server._share_tunnel is None
    assert app.server.get_host() == "127.0.0.1"
    p = argparse.ArgumentParser()
    webserver.add_parser(p.add_subparsers())
    a = p.parse_args(["serve"])
    assert (a.host, a.port, a.ft, a.arm, a.object, a.mode) == ("127.0.0.1", 0, "sim", "sim", "demo", "human")


def test_human_guided_flow_click_start_confirm(make_app):
    app = make_app(method="kde")
    sess = app.session
    c0 = first_touch(app)
    assert sess.view.phase == "running"
    np.testing.assert_array_equal(sess.contacts[0].position, c0)
    np.testing.assert_allclose(sess.view.indicated_point, app.indicated)
    assert app.rig.world.true_distance(c0)[0] < 0.2  # a real detection, not a made-up point
    op = ScriptedOperator(SessionTarget(sess), app.rig, seed=2)
    for k in range(3):
        before = sess.view.suggestion.point.copy()
        assert op.touch_surface(sess.view.suggestion.point, sess.view.suggestion.normal, leave=False) is not None
        app.tick()  # the detection starts the speculative update
        fut = app.confirm(None)
        assert fut is not None
        fut.result()
        assert len(sess.contacts) == k + 2
        assert not np.allclose(sess.view.suggestion.point, before)  # the suggestion moved
    assert len(app.latencies) == 3
    # the scene: top-N particles, one sphere per contact, the yellow region where the suggestion is
    h = app.layers.particles.segments
    assert len(h.batched_positions) == 300
    assert len(app.layers.contacts.spheres.batched_positions) == 4
    np.testing.assert_allclose(app.layers.suggestion.patch.position, sess.view.suggestion.point)
    cands = np.asarray(app.layers.candidates.dots.points)  # Algorithm 1's scored candidates, green
    assert len(cands) == len(sess.view.suggestion.candidates) == 10
    kinds = [e["event"] for e in read_log(sess.log.path)]
    assert kinds.count("contact") == 3


def test_contact_labels_are_made_once_and_follow_the_estimate(make_app):
    app = make_app()
    sess = app.session
    first_touch(app)
    op = ScriptedOperator(SessionTarget(sess), app.rig, seed=2)
    labels = []
    for _ in range(3):
        assert op.touch_surface(sess.view.suggestion.point, sess.view.suggestion.normal, leave=False) is not None
        app.tick()
        app.confirm(None).result()
        labels.append(dict(app.layers.contacts.labels))
    assert sorted(labels[-1]) == [c.id for c in sess.contacts]
    for earlier in labels[:-1]:  # the same handles: a label is created once, then only moved
        assert all(labels[-1][cid] is h for cid, h in earlier.items())
    est = sess.view.estimate
    rad = max(sess.model.probe_radius, 0.011 * app.stage.unit)
    for c in sess.contacts:  # where the current estimate puts each contact, in the part's frame
        np.testing.assert_allclose(labels[-1][c.id].position, est.to_object(c.position[None])[0] + 1.6 * rad,
                                   atol=1e-5)
    last = sess.contacts[-1].id
    app.undo(None).result()
    assert last not in app.layers.contacts.labels and labels[-1][last]._impl.removed
    assert len(app.layers.contacts.spheres.batched_positions) == len(sess.contacts)


def test_holes_are_drawn_once_converged_and_then_only_relabelled(make_app):
    from touchreg.app.operator import register
    from touchreg.core.selection import DEFAULT_METHOD

    app = make_app(particles=1600, method=DEFAULT_METHOD, seed=0)
    view, _ = register(app.session, app.rig, miss_distance=1.0, max_contacts=40)
    assert view.converged
    app.refresh()
    holes = list(app.layers.holes.holes)
    want = app.session.holes_in_robot()
    assert [h.name for h in holes] == [h["name"] for h in want] and holes
    for drawn, h in zip(holes, want, strict=True):
        np.testing.assert_allclose(drawn.dot.position, h["object"])
    app.refresh()  # nothing changed: the same handles, nothing re-created
    assert all(a is b for a, b in zip(app.layers.holes.holes, holes, strict=True))
    app.undo(None).result()  # back one contact: the holes stay only if the pose is still declared
    if app.session.view.converged:
        assert len(app.layers.holes.holes) == len(want)
    else:
        assert app.layers.holes.holes == [] and all(h.dot._impl.removed for h in holes)


def test_particles_are_drawn_along_the_probe_axis_with_weight_opacity(make_app):
    app = make_app()
    first_touch(app)
    pos, axis, w = app.session.particles_for_display(app.layers.particles.n_draw)
    h = app.layers.particles.segments
    q = np.asarray(h.batched_wxyzs, float)
    z = Rotation.from_quat(np.column_stack([q[:, 1:], q[:, :1]])).apply([0.0, 0.0, 1.0])
    np.testing.assert_allclose(z, axis, atol=1e-5)
    np.testing.assert_allclose(h.batched_opacities, 0.12 + 0.88 * np.sqrt(w), atol=1e-6)
    L = 0.05 * app.stage.unit
    np.testing.assert_allclose(h.batched_positions, pos + 0.5 * L * axis, atol=1e-3)  # float32
    app.panels.display.draw.value = 50
    assert len(app.layers.particles.segments.batched_positions) == 50
    app.panels.display.particles.value = False
    assert app.layers.particles.segments is None


def test_bad_input_gets_a_clear_notification_and_loses_nothing(make_app, tmp_path):
    app = make_app()
    notes = app.notes
    # a click off the mesh
    assert app.click(None, [1e4, 1e4, 100.0], [0.0, 0.0, -1.0]) is None
    assert notes[-1][1] == "Missed the part"
    # start without touching / without clicking
    app.start(None)
    assert notes[-1][1] == "Where did it touch?"
    first_touch(app)
    n = len(app.session.contacts)
    # confirming with no contact detected
    assert app.confirm(None) is None and notes[-1][1] == "No contact detected"
    # undo with nothing to undo (after undoing the first touch)
    app.undo(None).result()
    assert app.session.view.phase == "ready"
    app.undo(None).result()
    assert notes[-1][1] == "Undo failed" and "nothing to undo" in notes[-1][2]
    first_touch(app)
    # a mesh that fails to load
    bad = tmp_path / "broken.stl"
    bad.write_bytes(b"\x00" * 10)
    app.load_mesh(None, "broken.stl").result()  # a file in --mesh-dir
    assert notes[-1][1] == "Loading mesh failed" and "broken.stl" in notes[-1][2]
    assert app.session.mesh_spec == "demo" and len(app.session.contacts) == n
    app.load_mesh(None, "")
    assert notes[-1][1] == "No mesh given"


def test_only_the_operator_tab_commands(make_app):
    app = make_app()
    app.clients.operator_id = 1
    assert app.may_command(1) and app.may_command(None)
    assert not app.may_command(2)
    assert app.notes[-1][:2] == (2, "This tab is watching")
    first_touch(app)
    n = len(app.session.contacts)
    assert app.confirm(2) is None and app.undo(2) is None and app.reset(2) is None and app.export(2) is None
    app.jog_step(2, np.array([0.0, 0.0, 5.0]))
    assert not app.rig.arm.is_moving()
    assert len(app.session.contacts) == n
    app.take_control(2)
    assert app.may_command(2) and not app.may_command(1)


def test_sensor_fault_is_shown_and_no_contact_is_lost(make_app):
    app = make_app()
    first_touch(app)
    world = app.rig.world
    n = len(app.session.contacts)
    app.rig.sensor.inject_fault("disconnect")
    world.step(0.5)
    app.tick()
    badge = app.panels.force.contact.content
    assert "disconnected" in badge and "Contacts so far are kept" in badge
    assert app.rig.state().contact == "sensor fault"
    assert len(app.session.contacts) == n
    assert any(e["event"] == "hardware" and e["state"] == "disconnected" for e in read_log(app.session.log.path))
    app.rig.sensor.inject_fault(None)
    world.step(1.0)
    app.tick()
    world.step(1.0)  # the detector re-tares once data flows again
    app.tick()
    assert app.rig.state().contact in ("free", "biasing")
    assert len(app.session.contacts) == n


def test_automatic_mode_descends_at_the_selected_xy(make_app):
    app = make_app(obj="A", mode="human", particles=400)
    sess = app.session
    sess.update_settings(approach="vertical")  # the paper's descents (the app's default: along the normal, below)
    human_truth = app.rig.world.T_robot_object.copy()
    suggested = []

    real = sess.add_contact

    def spy(position, source="operator", wrench=None, approach=None, start=None):
        suggested.append(sess.view.suggestion.robot_xy.copy())
        out = real(position, source, wrench, approach, start)
        if len(sess.contacts) >= 4:
            app.commands.motion_stop.set()
        return out

    sess.add_contact = spy
    th = app.run_auto(None)  # switches to the automatic mode first (before the first touch)
    th.join(60)
    assert not th.is_alive()
    assert sess.settings.mode == "auto" and app.panels.mode.mode.value == "auto"
    assert not np.allclose(app.rig.world.T_robot_object, human_truth)  # a part placed per the auto prior
    assert len(sess.contacts) >= 4
    got = np.array([c.position[:2] for c in sess.contacts[1:4]])
    np.testing.assert_allclose(got, np.array(suggested[:3]), atol=0.1)  # descents along -z at those x-y
    assert all(c.source == "auto" for c in sess.contacts)  # logged as the automatic mode's
    # every contact, the first descent included, carries its approach to the filter (its facing term) and the log
    assert all(np.array_equal(c.approach, [0.0, 0.0, -1.0]) for c in sess.contacts)
    np.testing.assert_array_equal(sess.filt.approach_array, np.array([c.approach for c in sess.contacts]))
    logged = [e for e in read_log(sess.log.path) if e["event"] == "contact"]
    assert logged and all(e["approach"] == [0.0, 0.0, -1.0] for e in logged)
    # ... and where its descent began (straight above it: the free path the filter weighs)
    for c in sess.contacts:
        assert c.start[2] > c.position[2] and np.allclose(c.start[:2], c.position[:2], atol=0.1)
    assert all(len(e["start"]) == 3 for e in logged)


def test_automatic_mode_approaches_along_the_selected_normal(make_app):
    app = make_app(obj="A", mode="human", particles=400)
    sess = app.session
    assert sess.settings.approach == "normal-wide"
    planned = []
    real = sess.add_contact

    def spy(position, source="operator", wrench=None, approach=None, start=None):
        planned.append(sess.view.suggestion.touch)
        out = real(position, source, wrench, approach, start)
        if len(sess.contacts) >= 4:
            app.commands.motion_stop.set()
        return out

    sess.add_contact = spy
    th = app.run_auto(None)
    th.join(60)
    assert not th.is_alive()
    assert sess.settings.mode == "auto" and len(sess.contacts) >= 4
    for c, t in zip(sess.contacts[1:4], planned[:3], strict=True):
        assert t.direction is not None and t.direction[2] <= 0
        v = c.position - t.start
        assert v @ t.direction > 0 and np.linalg.norm(np.cross(v, t.direction)) < 0.1  # on the planned line
        assert abs(float(app.rig.world.true_distance(c.position)[0])) < 0.5  # at the true surface
        np.testing.assert_allclose(c.approach, t.direction / np.linalg.norm(t.direction), atol=1e-12)
        np.testing.assert_allclose(c.start, t.start, atol=0.1)  # the guarded move began at the planned start


def test_export_and_resume_through_the_cli_builder(make_app, tmp_path):
    app = make_app()
    first_touch(app)
    op = ScriptedOperator(SessionTarget(app.session), app.rig, seed=3)
    sug = app.session.view.suggestion
    op.touch_surface(sug.point, sug.normal, leave=False)  # the probe stays there to be confirmed
    app.confirm(None).result()
    out = tmp_path / "reg.json"  # next to the log
    app.export(None, "reg.json").result()
    assert json.loads(out.read_text())["contacts"][1]["id"] == app.session.contacts[1].id
    log = app.session.log.path
    ids = [c.id for c in app.session.contacts]
    app.session.close()
    p = argparse.ArgumentParser()
    webserver.add_parser(p.add_subparsers())
    args = p.parse_args(["serve", "--resume", str(log)])
    server, again = webserver.build(args, threads=False)
    try:
        assert [c.id for c in again.session.contacts] == ids
        assert again.session.settings.seed == app.session.settings.seed  # same simulated part
        np.testing.assert_array_equal(again.rig.world.T_robot_object, app.rig.world.T_robot_object)
    finally:
        again.close()
        server.stop()
    for bad in (["--ft", "sim", "--arm", "manual"], ["--object", str(tmp_path / "nope.stl")],
                ["--method", "nonsense"], ["--resume", str(tmp_path / "none.jsonl")]):
        with pytest.raises(SystemExit) as e:
            webserver.build(p.parse_args(["serve", "--log", str(tmp_path / "x.jsonl"), *bad]), threads=False)
        assert isinstance(e.value.code, str) and e.value.code.startswith("touchreg serve:")


def test_geometry_helpers():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(50, 3))
    d = np.vstack([d, [[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]]])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    q = wxyz_z_to(d)
    np.testing.assert_allclose(Rotation.from_quat(np.column_stack([q[:, 1:], q[:, :1]])).apply([0, 0, 1.0]), d,
                               atol=1e-12)
    from touchreg.app.catalogue import get_model

    model = get_model("demo", 0.0)
    point, normal = np.array([40.0, 30.0, 30.0]), np.array([0.0, 0.0, 1.0])  # on the demo block's top
    verts, faces = surface_patch(model, point, normal, radius=6.0, lift=0.3)
    assert len(faces) > 100
    world = verts + point
    assert np.all(np.linalg.norm((world - point)[:, :2], axis=1) <= 6.0 + 1e-9)
    np.testing.assert_allclose(model.signed_distance(world), 0.3, atol=1e-9)


def test_manual_arm_needs_the_typed_tip_position_of_each_contact(tmp_path):
    """--arm manual: the sensor detects the touch, the operator types the position off the pendant."""
    from touchreg.app.rig import Rig
    from touchreg.hardware.arm import ManualArm

    sess = Session(SessionSettings(object="demo", particles=300, seed=4, method="random", probe_radius=1.0),
                   log=tmp_path / "manual.jsonl")
    sim = simulated_rig(sess.model, sess.scenario, seed=4, realtime=False)
    rig = Rig(sim.sensor, ManualArm(), sim.world, realtime=False).start()  # the pendant moves sim.world.arm
    server = webserver.open_server("127.0.0.1", 0)
    app = WebApp(server, sess, rig, threads=False)
    notes = []
    app.clients.notify = lambda cid, title, body, color="red", seconds=8.0: notes.append((title, body))
    try:
        assert app.panels.probe.jog is None and app.panels.probe.tip is not None
        sim.world.step(1.0)
        app.tick()  # rest bias
        arm = sim.world.arm
        arm.start_move([0.0, 0.0, -200.0], 10.0)  # jogging down with the pendant
        for _ in range(2000):
            sim.world.step(0.01)
            app.tick()
            if rig.state().pending is not None:
                break
        arm.stop()
        st = rig.state()
        assert st.contact == "contact detected" and st.pending.position is None
        p_obj = sim.world.to_object(arm.true_tip_position())[0]
        app.click(None, p_obj + np.array([0.0, 0.0, 80.0]), [0.0, 0.0, -1.0])
        app.start(None)
        assert notes[-1][0] == "No contact detected"  # no position yet: nothing to start with
        typed = arm.true_tip_position()
        app.set_tip(None, " ".join(f"{v:.3f}" for v in typed))
        np.testing.assert_allclose(rig.state().pending.position, np.round(typed, 3))
        app.start(None).result()
        assert sess.view.phase == "running"
        np.testing.assert_allclose(sess.contacts[0].position, np.round(typed, 3))
        app.set_tip(None, "not a position")
        assert notes[-1][0] == "Tip position" and "three numbers" in notes[-1][1]
    finally:
        app.close()
        server.stop()


def test_auto_confirm_after_a_steady_contact(make_app):
    app = make_app()
    first_touch(app)
    app.panels.registration.auto_confirm.value = True
    sess = app.session
    op = ScriptedOperator(SessionTarget(sess), app.rig, seed=5)
    assert op.touch_surface(sess.view.suggestion.point, sess.view.suggestion.normal, leave=False) is not None
    for _ in range(40):  # 0.5 s of a steady, detected contact (the guarded move's, here)
        app.rig.world.step(0.025)
        app.tick()
        if len(sess.contacts) == 2:
            break
        time.sleep(0.025)  # the detection's wall-clock age is what auto-confirm waits for
    app.commands.worker.submit(lambda: None).result()
    assert len(sess.contacts) == 2 and sess.contacts[1].source == "operator"


def test_rotations_and_feature_edges_against_independent_computations():
    R = Rotation.random(20, random_state=1)
    q = wxyz_from_matrix(R.as_matrix())
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", q, np.roll(R.as_quat(), 1, axis=1))), 1.0, atol=1e-9)
    import trimesh
    from touchreg.core.geometry import MeshModel

    box = MeshModel(trimesh.creation.box((2.0, 3.0, 4.0)))
    edges = feature_edges(box)  # a box: its 12 edges, none of the 6 face diagonals
    assert len(edges) == 12
    lengths = np.sort(np.linalg.norm(edges[:, 1] - edges[:, 0], axis=1))
    np.testing.assert_allclose(lengths, [2.0] * 4 + [3.0] * 4 + [4.0] * 4)
    lid = box.face_normals[:, 2] > 0.5
    open_box = MeshModel(trimesh.Trimesh(box.vertices, box.faces[~lid], process=False))
    assert lid.sum() == 2 and len(feature_edges(open_box)) == 12  # 8 bends and the open rim's 4 edges


def test_hidden_from_facing_away_and_behind_another_part():
    import trimesh
    from touchreg.core.geometry import MeshModel

    low = trimesh.creation.box((1.0, 1.0, 1.0))
    high = trimesh.creation.box((1.0, 1.0, 1.0))
    high.apply_translation([0.0, 0.0, 3.5])
    model = MeshModel(trimesh.util.concatenate([low, high]))
    p, n = np.array([0.0, 0.0, 0.5]), np.array([0.0, 0.0, 1.0])  # the low box's top
    assert not hidden_from(model, [5.0, 0.0, 10.0], p, n, margin=1e-3)  # seen past the high box
    assert hidden_from(model, [0.0, 0.0, 10.0], p, n, margin=1e-3)  # the high box is in the way
    assert hidden_from(model, [5.0, 0.0, -10.0], p, n, margin=1e-3)  # from below: it faces away


def test_a_suggestion_hidden_from_the_camera_gets_a_pointer(make_app):
    app = make_app()
    first_touch(app)
    view = app.session.view
    sug, stage = view.suggestion, app.stage
    n = sug.normal / np.linalg.norm(sug.normal)
    layer = PointerLayer(stage, app.server.scene)
    layer.update(view, sug.point + n * stage.unit, sug.point)  # looking at it along its normal
    assert layer.arrow is None and layer.label is None
    centre = stage.model.reference_point
    eye = sug.point - 2.0 * stage.unit * n  # from the other side of the part
    layer.update(view, eye, centre)
    assert layer.arrow is not None and "turn the view" in layer.label.text
    start, end = layer.segment
    view_dir = (centre - eye) / np.linalg.norm(centre - eye)
    radius = 0.5 * stage.unit
    off = start - centre
    assert abs(np.dot(off, view_dir)) < 1e-9 and np.linalg.norm(off) == pytest.approx(1.5 * radius)  # beside it
    aim = sug.point - start
    assert np.dot(end - start, aim) / (np.linalg.norm(end - start) * np.linalg.norm(aim)) > 0.999  # toward it
    across = (sug.point - centre) - np.dot(sug.point - centre, view_dir) * view_dir
    assert np.dot(off, across) > 0  # on the side of the silhouette where the suggestion is
    d = start - eye
    assert not stage.ray_model.raycast(eye[None], (d / np.linalg.norm(d))[None],
                                       max_distance=np.linalg.norm(d)).hit[0]  # and the camera sees it
    layer.update(view, sug.point + n * stage.unit, sug.point)  # the view turned: the pointer goes
    assert layer.arrow is None and layer.segment is None


def test_a_taken_port_is_an_error_not_another_port(tmp_path, capsys):
    import socket

    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    port = taken.getsockname()[1]
    log = tmp_path / "s.jsonl"
    try:
        p = argparse.ArgumentParser()
        webserver.add_parser(p.add_subparsers())
        with pytest.raises(SystemExit) as e:
            webserver.build(p.parse_args(["serve", "--port", str(port), "--log", str(log)]), threads=False)
        assert isinstance(e.value.code, str) and f"port {port} on 127.0.0.1 is already in use" in e.value.code
        assert not log.exists()  # refused before anything was started
        assert webserver.main(["--port", str(port), "--log", str(log)]) == 2
        assert f"port {port}" in capsys.readouterr().err
    finally:
        taken.close()
    server = webserver.open_server("127.0.0.1", port)  # free again: that very port
    try:
        assert server.get_port() == port
    finally:
        server.stop()


def test_the_browser_names_files_it_does_not_choose_paths(make_app, tmp_path):
    """Exports go to the session folder by name only; meshes come from the shipped objects or --mesh-dir."""
    app = make_app()
    notes = app.notes
    first_touch(app)
    outside = tmp_path.parent / "outside.json"
    for name in ("../outside.json", str(outside), "sub/x.json", "..", "x.jsonl", "a\\b.json"):
        assert app.export(None, name) is None
        assert notes[-1][1] == "Export refused", name
    assert not outside.exists() and not (tmp_path / "x.jsonl").exists()
    assert "exports are written in" in notes[-6][2] and str(tmp_path) in notes[-6][2]
    app.export(None, "named").result()  # ".json" added
    assert json.loads((tmp_path / "named.json").read_text())["contacts"]
    app.export(None, None).result()  # the default: next to the log
    assert (tmp_path / "demo-human-registration.json").is_file()
    elsewhere = tmp_path.parent / "elsewhere.stl"
    elsewhere.write_bytes(b"solid x\nendsolid x\n")
    n = len(app.session.contacts)
    for spec in ("../elsewhere.stl", str(elsewhere), "/etc/passwd", "sub/../../elsewhere.stl"):
        assert app.load_mesh(None, spec) is None
        assert notes[-1][1] == "Mesh refused" and "not a path" in notes[-1][2], spec
    assert app.session.mesh_spec == "demo" and len(app.session.contacts) == n
    app.load_mesh(None, "missing.stl").result()  # a name in --mesh-dir: looked up there only
    assert notes[-1][1] == "Loading mesh failed" and str(tmp_path / "missing.stl") in notes[-1][2]
    app.commands.mesh_dir = None  # no --mesh-dir: shipped objects only
    assert app.load_mesh(None, "broken.stl") is None and "--mesh-dir" in notes[-1][2]
    app.load_mesh(None, "a").result()  # shipped, any case
    assert app.session.mesh_spec == "a" and app.session.model.n_faces == 320


def test_the_kernels_compile_in_the_worker_before_the_first_start(make_app):
    """``touchreg serve`` warms numba up in the worker at start: the panel says so while it runs, and a Start
    pressed meanwhile queues behind it and then works."""
    app = make_app(method="kde")
    stages = []
    real = app.refresh_panels
    app.refresh_panels = lambda: (stages.append(app.commands.busy), real())
    warm = app.commands.warm_up(("kde",))
    first_touch(app)  # queued behind the warm-up in the one worker
    times = warm.result(timeout=900)
    assert times and all(t >= 0 for t in times.values())
    assert any(s and s.startswith("compiling kernels: ") for s in stages), stages
    assert app.commands.busy is None
    app.commands.worker.submit(lambda: None).result(timeout=900)
    assert app.session.view.n_contacts == 1


def test_the_force_plot_is_decimated_and_waits_while_an_update_is_computed(make_app):
    app = make_app()
    panel = app.panels.force
    st = app.rig.state()
    t = np.linspace(-10.0, 0.0, 3000)
    hist = np.column_stack([t, np.sin(t), np.cos(t), 0.1 * t])
    panel._plot_every.last = -np.inf  # due now
    panel.render(app.session.view, st, history=lambda: hist)
    data = panel.plot.data
    assert 2 <= len(data[0]) <= panel.PLOT_ROWS and data[0][-1] == 0.0  # times relative to the newest row drawn
    np.testing.assert_allclose(data[4], np.linalg.norm(hist[:: -(-len(hist) // panel.PLOT_ROWS), 1:4], axis=1))
    panel._plot_every.last = -np.inf
    panel.render(app.session.view, st, history=None)  # the worker is busy: no plot this frame
    assert panel.plot.data is data or all(np.array_equal(a, b) for a, b in zip(panel.plot.data, data, strict=True))


@pytest.mark.parametrize("obj", ["A", "B", "C", "demo"])
def test_the_default_workspace_holds_the_automatic_start_height(obj):
    # the automatic mode's touches start above the whole part (ScriptedOperator.auto_height); a default box
    # below that height refused the first move on the demo part
    from touchreg.app.catalogue import get_model, get_scenario
    from touchreg.core.simulation import draw_world

    model = get_model(obj, 1.0)
    scenario = get_scenario(obj, model, "auto")
    world, _, _ = draw_world(model, scenario, np.random.default_rng(0))
    rig = simulated_rig(model, scenario, seed=0, realtime=False, core_world=world)
    op = ScriptedOperator(None, rig, seed=0)
    start = np.array([*world.c0_true[:2], op.auto_height(world.c0_true)])
    assert rig.workspace.contains(start), (start, rig.workspace)
    assert rig.workspace.contains(rig.state().tip)


def test_a_descent_that_finds_nothing_is_a_miss_the_filter_uses(make_app):
    """The Descend button beside the part, after the start: 'No contact', and its free path goes to the session
    as a miss (logged, shown in the status), from where the descent began, as long as the tip travelled."""
    app = make_app()
    sess = app.session
    first_touch(app)
    T = app.rig.world.T_robot_object
    v = sess.model.vertices @ T[:3, :3].T + T[:3, 3]
    beside = np.array([v[:, 0].max() + sess.model.probe_radius + 1.0, v[:, 1].mean(), v[:, 2].max() + 5.0])
    app.rig.move_to([*app.rig.state().tip[:2], beside[2]])  # up, then across: the operator's jog
    app.rig.move_to(beside)
    def crossed() -> float:  # the posterior share of poses whose part the descent's line crosses
        from touchreg.core.free_space import penetration

        f, down = sess.filt, np.array([[0.0, 0.0, -1.0]])
        eta = penetration(f.model, f.particles.anchor, f.particles.rotation, f.c0, beside[None], down,
                          np.array([sess.model.scale]))[1][:, 0]
        return float(f.particles.weights @ (eta > 3.0 * np.sqrt(f.config.measurement.variance)))

    before = crossed()
    app.descend(None).join()
    app.commands.worker.submit(lambda: None).result()  # the miss is computed in the worker
    assert any(title == "No contact" for _, title, _ in app.notes)
    assert len(sess.misses) == 1
    m = sess.misses[0]
    np.testing.assert_allclose(m.start, beside, atol=0.1)
    np.testing.assert_allclose(m.direction, [0.0, 0.0, -1.0])
    assert m.length == pytest.approx(min(sess.model.scale, beside[2] - app.rig.workspace.lo[2]), abs=0.1)
    after = crossed()
    assert before > 0.05 and after < before / 3.0, (before, after)
    assert [e["id"] for e in read_log(sess.log.path) if e["event"] == "miss"] == [m.id]
    assert "**no contact** 1 (free space)" in app_text_status(app)
    # drawn: a grey line from the descent's start, down its free length, mapped by the estimate as the contacts are
    seg = np.asarray(app.layers.misses.lines.points)
    est = sess.view.estimate
    np.testing.assert_allclose(seg, [[est.to_object(m.start), est.to_object(m.start + m.length * m.direction)]],
                               atol=1e-3)


def app_text_status(app: WebApp) -> str:
    from touchreg.app.web import text

    return text.status(app.session.view, [])
