"""Session: operator actions, the fsynced event log, resume, speculation, reject/undo, export, replay.

Contacts come from core.simulation's exact simulated world (no hardware) so every test is fast; small
particle counts (400) keep each filter update to a few tens of milliseconds.
"""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from touchreg.app import replay as replay_mod
from touchreg.app.meshes import MeshLoadError
from touchreg.app.operator import register
from touchreg.app.rig import simulated_rig
from touchreg.app.session import Session, SessionError, SessionSettings, parse_log, read_log
from touchreg.core.geometry import FEATURE_NAMES
from touchreg.core.simulation import draw_world

J = 400


def _session(tmp_path, name="s.jsonl", **kw) -> Session:
    settings = SessionSettings(**{"object": "demo", "particles": J, "seed": 7, "method": "random", **kw})
    return Session(settings, log=tmp_path / name)


def _world(sess: Session, seed: int = 3):
    rng = np.random.default_rng(seed)
    world, prior, c0 = draw_world(sess.model, sess.scenario, rng)
    return world, prior.center, c0


def _run(sess: Session, world, indicated, c0, n: int) -> None:
    sess.start(c0, indicated)
    for _ in range(n):
        c = None
        while c is None:
            c = world.touch(sess.view.suggestion.touch)
        sess.add_contact(c)


def test_log_lines_are_flushed_and_fsynced(tmp_path, monkeypatch):
    calls = []
    real = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (calls.append(fd), real(fd))[1])
    sess = _session(tmp_path)
    world, ind, c0 = _world(sess)
    _run(sess, world, ind, c0, 3)
    lines = (tmp_path / "s.jsonl").read_text().splitlines()
    events = [json.loads(line) for line in lines]  # every line is complete JSON
    kinds = [e["event"] for e in events]
    assert kinds[:3] == ["session", "mesh", "start"]
    assert kinds.count("contact") == 3 and kinds.count("status") == 4
    assert [e["seq"] for e in events] == list(range(1, len(events) + 1))
    assert len(calls) >= len(events)  # one fsync per event at least (plus the directory on creation)
    # the contact is logged before the status it produced: a crash during the update loses nothing
    first_contact = kinds.index("contact")
    assert kinds[first_contact + 1] == "status"
    logged = [e["position"] for e in events if e["event"] == "contact"]
    np.testing.assert_array_equal(np.array(logged), np.array([c.position for c in sess.contacts[1:]]))


def test_resume_reproduces_the_session_exactly(tmp_path):
    sess = _session(tmp_path)
    world, ind, c0 = _world(sess)
    _run(sess, world, ind, c0, 4)
    T = sess.view.estimate.T_robot_object
    sug = sess.view.suggestion.point
    n_particles = len(sess.filt.particles)
    sess.close()
    again = Session.resume(tmp_path / "s.jsonl")
    assert [c.id for c in again.contacts] == [c.id for c in sess.contacts]
    np.testing.assert_array_equal(again.view.estimate.T_robot_object, T)  # deterministic re-run: bit-equal
    np.testing.assert_array_equal(again.view.suggestion.point, sug)
    assert len(again.filt.particles) == n_particles
    # it continues the same log, with new ids
    c = world.touch(again.view.suggestion.touch)
    again.add_contact(c)
    assert again.contacts[-1].id == sess.contacts[-1].id + 1
    assert [e["event"] for e in read_log(tmp_path / "s.jsonl")].count("resume") == 1


def test_truncated_last_line_is_skipped_and_the_log_continues(tmp_path):
    sess = _session(tmp_path)
    world, ind, c0 = _world(sess)
    _run(sess, world, ind, c0, 2)
    sess.close()
    path = tmp_path / "s.jsonl"
    with open(path, "a") as f:
        f.write('{"event":"contact","id":99,"posi')  # a write cut by a crash
    again = Session.resume(path)
    assert len(again.contacts) == 3
    again.add_contact(world.touch(again.view.suggestion.touch))
    again.close()
    st = parse_log(path)
    assert len(st.contacts) == 4  # the new contact landed on its own line after the broken one


def test_prepared_update_equals_direct_update(tmp_path):
    a = _session(tmp_path, "a.jsonl")
    b = _session(tmp_path, "b.jsonl")
    world, ind, c0 = _world(a)
    for s in (a, b):
        s.start(c0, ind)
    c1 = world.touch(a.view.suggestion.touch)
    assert a.prepare(c1)
    prepared = a._prepared[2]
    da = a.add_contact(c1)
    assert da is prepared  # committed without recomputation
    db = b.add_contact(c1)
    np.testing.assert_array_equal(da.estimate.T_robot_object, db.estimate.T_robot_object)
    np.testing.assert_array_equal(da.suggestion.point, db.suggestion.point)
    # a prepared result for another position is not used
    c2 = world.touch(a.view.suggestion.touch)
    a.prepare(c2 + np.array([0.5, 0.0, 0.0]))
    d2 = a.add_contact(c2)
    d2b = b.add_contact(c2)
    np.testing.assert_array_equal(d2.estimate.T_robot_object, d2b.estimate.T_robot_object)


def test_undo_restores_the_previous_filter(tmp_path):
    sess = _session(tmp_path)
    world, ind, c0 = _world(sess)
    _run(sess, world, ind, c0, 3)
    before = sess.view.estimate.T_robot_object
    sess.add_contact(world.touch(sess.view.suggestion.touch))
    rec = sess.undo()
    assert rec.id == 4 and len(sess.contacts) == 4
    np.testing.assert_array_equal(sess.view.estimate.T_robot_object, before)
    for _ in range(3):
        sess.undo()
    assert sess.view.phase == "running" and len(sess.contacts) == 1
    sess.undo()  # the first touch too: back to waiting for a first touch
    assert sess.view.phase == "ready" and sess.filt is None
    with pytest.raises(SessionError, match="nothing to undo"):
        sess.undo()
    sess.close()
    assert Session.resume(tmp_path / "s.jsonl").view.phase == "ready"


def test_reject_an_outlier_reruns_without_it(tmp_path):
    sess = _session(tmp_path)
    world, ind, c0 = _world(sess)
    _run(sess, world, ind, c0, 8)
    # a false trigger 6 units off the surface, along its normal (20 sigma of the measurement noise)
    q = sess.model.query(world.truth.to_object(sess.contacts[-1].position)[None])
    bad = world.truth.to_robot(q.closest[0] + 6.0 * q.normal[0])
    sess.add_contact(bad)
    bad_id = sess.contacts[-1].id
    res = sess.view.derived.residuals
    assert res.outlier[-1] and abs(res.normalized[-1]) == np.abs(res.normalized).max()
    with pytest.raises(SessionError, match="anchors"):
        sess.reject(sess.contacts[0].id)
    with pytest.raises(SessionError, match="no contact #"):
        sess.reject(12345)
    rec = sess.reject()  # default: the worst residual
    assert rec.id == bad_id and bad_id not in [c.id for c in sess.contacts]
    assert [c.id for c in sess.rejected] == [bad_id]
    assert not sess.view.derived.residuals.outlier.any()
    T = sess.view.estimate.T_robot_object
    sess.close()
    again = Session.resume(tmp_path / "s.jsonl")
    assert [c.id for c in again.rejected] == [bad_id]
    np.testing.assert_array_equal(again.view.estimate.T_robot_object, T)


@pytest.mark.parametrize("noise_model", ["fixed", "scaled"])
def test_contacts_off_the_part_block_convergence_and_are_reported(tmp_path, noise_model):
    """Three false triggers far off the surface: the posterior can only explain them as outliers, more
    than Binomial(T, 0.02) allows, so the session must not declare, and says why in its log and export; with the
    scaled noise model (the default) too, whose residuals' noise the three inflate."""
    sess = _session(tmp_path, noise_model=noise_model)
    world, ind, c0 = _world(sess)
    _run(sess, world, ind, c0, 8)
    for k in range(3):
        q = sess.model.query(world.truth.to_object(sess.contacts[-1 - k].position)[None])
        sess.add_contact(world.truth.to_robot(q.closest[0] + 6.0 * q.normal[0]))
    u = sess.view.derived.uncertainty
    assert u.n_outliers >= 3 and not u.consistent and not u.converged and sess.view.phase != "converged"
    status = [e for e in read_log(tmp_path / "s.jsonl") if e["event"] == "status"][-1]
    assert status["consistent"] is False and status["n_outliers"] >= 3
    data = json.loads(sess.export(tmp_path / "reg.json").read_text())
    assert data["uncertainty"]["consistent"] is False and data["uncertainty"]["n_outliers"] >= 3


def test_bad_input_is_refused_and_nothing_is_lost(tmp_path):
    sess = _session(tmp_path)
    world, ind, c0 = _world(sess)
    with pytest.raises(SessionError, match="start the registration first"):
        sess.add_contact(c0)
    with pytest.raises(SessionError, match="click the spot"):
        sess.start(c0, None)
    with pytest.raises(SessionError, match="not finite"):
        sess.start([np.nan, 0.0, 0.0], ind)
    with pytest.raises(SessionError, match="cannot start there"):
        sess.start(c0, np.array([1e4, 1e4, 0.0]))  # nowhere near the part
    sess.start(c0, ind)
    n_events = len(list(read_log(tmp_path / "s.jsonl")))
    with pytest.raises(SessionError, match="three numbers"):
        sess.add_contact("nonsense")
    with pytest.raises(MeshLoadError, match="no such file"):
        sess.load_mesh(str(tmp_path / "missing.stl"))
    bad = tmp_path / "bad.stl"
    bad.write_text("solid nothing\nendsolid\n")
    with pytest.raises(MeshLoadError):
        sess.load_mesh(str(bad))
    assert sess.view.phase == "running" and sess.mesh_spec == "demo" and len(sess.contacts) == 1
    assert len(list(read_log(tmp_path / "s.jsonl"))) == n_events  # refused actions leave no trace
    with pytest.raises(SessionError, match="only change before the first touch"):
        sess.update_settings(mode="auto")


def test_export_json(tmp_path):
    sess = _session(tmp_path)
    world, ind, c0 = _world(sess)
    with pytest.raises(SessionError, match="nothing to export"):
        sess.export(tmp_path / "x.json")
    _run(sess, world, ind, c0, 5)
    path = sess.export(tmp_path / "out" / "reg.json")
    data = json.loads(path.read_text())
    T = np.array(data["T_robot_object"])
    assert T.shape == (4, 4)
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
    np.testing.assert_allclose(T[3], [0, 0, 0, 1])
    assert data["software"]["name"] == "touchreg" and data["software"]["version"]
    assert set(data["uncertainty"]) >= {"translation_95", "rotation_95_deg", "p_within_tolerance", "converged"}
    assert data["settings"]["particles"] == J and data["settings"]["method"] == "random"
    assert len(data["contacts"]) == 6
    # residuals against an independent computation: signed distance of T^-1 c to the model
    Tinv = np.linalg.inv(T)
    for c in data["contacts"]:
        p_obj = Tinv[:3, :3] @ np.array(c["position"]) + Tinv[:3, 3]
        q = sess.model.query(p_obj[None])
        assert c["residual"] == pytest.approx(float(q.distance[0]), abs=1e-6)
        assert c["nearest_feature"] == FEATURE_NAMES[int(q.feature[0])]
        np.testing.assert_allclose(c["position_object"], p_obj, atol=1e-6)
    holes = {h["name"]: h for h in data["validation_holes"]}
    h1 = holes["H1"]
    np.testing.assert_allclose(T[:3, :3] @ np.array(h1["object"]) + T[:3, 3], h1["robot"], atol=1e-6)
    assert any(e["event"] == "export" for e in read_log(tmp_path / "s.jsonl"))


def test_display_particles_are_the_heaviest_with_probe_axes(tmp_path):
    sess = _session(tmp_path)
    world, ind, c0 = _world(sess)
    _run(sess, world, ind, c0, 2)
    pos, axis, w = sess.particles_for_display(50)
    ps = sess.filt.particles
    order = np.argsort(-ps.weights, kind="stable")[:50]
    np.testing.assert_allclose(w, ps.weights[order] / ps.weights[order].max())
    # the probe shaft (robot +z) mapped into the object frame by each particle's rotation
    np.testing.assert_allclose(axis, np.einsum("jab,b->ja", ps.rotation[order], [0.0, 0.0, 1.0]))
    np.testing.assert_allclose(pos, sess.filt.current_positions()[order])
    assert len(sess.particles_for_display(10_000)[0]) == len(ps)


def test_auto_mode_suggests_robot_xy_from_the_first_contact(tmp_path):
    sess = _session(tmp_path, mode="auto", approach="vertical")  # the paper's descents (normal: test_approach_app)
    rng = np.random.default_rng(1)
    world, _, c0 = draw_world(sess.model, sess.scenario, rng)
    sess.start(c0, None)
    sug = sess.view.suggestion
    np.testing.assert_allclose(sug.robot_xy, c0[:2] + sug.touch.xy_offset)
    assert sug.point.shape == (3,) and np.isclose(np.linalg.norm(sug.normal), 1.0)


def test_replay_reproduces_and_compares(tmp_path, capsys):
    sess = _session(tmp_path)
    world, ind, c0 = _world(sess)
    _run(sess, world, ind, c0, 4)
    sess.undo()
    sess.add_contact(world.touch(sess.view.suggestion.touch))
    sess.close()
    log = tmp_path / "s.jsonl"
    same = replay_mod.replay(log)
    assert len(same.steps) == 5
    assert all(s.d_translation == 0.0 and s.d_rotation_deg == 0.0 for s in same.steps)
    other = replay_mod.replay(log, particles=800, seed=11)
    assert other.settings.particles == 800
    assert other.steps[-1].d_translation > 0.0  # a different filter gives a (slightly) different pose
    out = io.StringIO()
    replay_mod.print_result(other, out)
    text = out.getvalue()
    assert "particles 400 -> 800" in text and "final pose differs by" in text
    assert replay_mod.main([str(log), "--method", "random", "--particles", "600"]) == 0
    assert "particles 400 -> 600" in capsys.readouterr().out
    assert replay_mod.main([str(tmp_path / "none.jsonl")]) == 2


SCRIPT = textwrap.dedent("""
    import sys
    from touchreg.app.session import Session, SessionSettings
    from touchreg.app.rig import simulated_rig
    from touchreg.app.operator import register
    s = Session(SessionSettings(object="demo", particles=800, seed=5, method="random", probe_radius=1.0),
                log=sys.argv[1])
    rig = simulated_rig(s.model, s.scenario, seed=5, realtime=False).start()
    register(s, rig, max_contacts=60)
""")


def test_killed_session_resumes_with_every_contact(tmp_path):
    """The scripted operator registers with the simulated hardware in a child process, which is killed
    (SIGKILL: no cleanup) after its 4th contact; the resumed session has every logged contact, bit-exact,
    and carries on with the same (simulated) part."""
    log = tmp_path / "crash.jsonl"
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-c", SCRIPT, str(log)], env=env)
    try:
        deadline = time.monotonic() + 240  # a loaded machine: imports and compilation take their time
        while time.monotonic() < deadline and proc.poll() is None:
            if log.exists() and sum(e["event"] == "contact" for e in read_log(log)) >= 4:
                break
            time.sleep(0.01)
        assert proc.poll() is None, "the session ended before it could be killed"
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    logged = [e["contact"] if e["event"] == "start" else e for e in read_log(log) if e["event"] in ("start", "contact")]
    assert len(logged) >= 5
    sess = Session.resume(log)
    assert [(c.id, tuple(c.position)) for c in sess.contacts] == [(e["id"], tuple(e["position"])) for e in logged]
    rig = simulated_rig(sess.model, sess.scenario, seed=5, realtime=False).start()
    view, _ = register(sess, rig, max_contacts=len(logged) + 2)
    assert view.n_contacts == len(logged) + 2 or view.converged
    assert [c.id for c in view.contacts][: len(logged)] == [e["id"] for e in logged]
    assert [e["event"] for e in read_log(log)].count("resume") == 1


def test_learned_noise_is_in_the_view_the_export_and_the_status_and_resumes_exactly(tmp_path):
    """With noise_model="learned" the derived state carries the noise posterior (a distribution over the grid whose
    mean and spread follow from it), the export holds it, the web status names it; a resumed session re-runs to
    the same posterior; switching the model re-runs the filter and drops it."""
    from touchreg.app.web import text

    sess = _session(tmp_path, noise_model="learned")
    world, ind, c0 = _world(sess)
    _run(sess, world, ind, c0, 6)
    noise = sess.view.derived.noise
    sigma, prob = np.asarray(noise["sigma"]), np.asarray(noise["prob"])
    assert prob.sum() == pytest.approx(1.0) and noise["sigma_mean"] == pytest.approx(prob @ sigma)
    assert noise["sigma_std"] == pytest.approx(np.sqrt(prob @ sigma**2 - (prob @ sigma) ** 2))
    doc = json.loads(sess.export(tmp_path / "reg.json").read_text())
    assert doc["noise"] == noise and doc["settings"]["noise_model"] == "learned"
    assert f"**contact noise** {noise['sigma_mean']:.3f} ± {noise['sigma_std']:.3f}" in text.status(sess.view, [])
    again = Session.resume(tmp_path / "s.jsonl")
    assert again.view.derived.noise == noise
    sess.update_settings(noise_model="fixed")
    assert sess.view.derived.noise is None and "contact noise" not in text.status(sess.view, [])
    with pytest.raises(Exception, match="noise_model"):
        SessionSettings(noise_model="guess")


def test_the_scaled_noise_is_in_the_uncertainty_the_export_and_the_status_and_resumes_exactly(tmp_path):
    """With noise_model="scaled" the filter is the fixed model's (the same particles, bit for bit) and the stopping
    rule carries the noise posterior of the residuals: the export holds it, the web status names it, a resumed
    session reaches the same; its prior weight is a validated setting, and a change re-derives the rule."""
    from touchreg.app.web import text
    from touchreg.core.estimate import inlier_residuals
    from touchreg.core.noise import residual_noise

    fixed = _session(tmp_path / "f", noise_model="fixed")
    sess = _session(tmp_path, noise_model="scaled")
    for s in (fixed, sess):
        world, ind, c0 = _world(s)
        _run(s, world, ind, c0, 8)
    np.testing.assert_array_equal(sess.filt.particles.log_weight, fixed.filt.particles.log_weight)
    np.testing.assert_array_equal(sess.filt.particles.rotation, fixed.filt.particles.rotation)
    u, est = sess.view.derived.uncertainty, sess.view.derived.estimate
    assert fixed.view.derived.uncertainty.residual_noise is None
    sigma_m = np.sqrt(sess.settings.sigma_f**2 + sess.settings.sigma_z**2)
    assert u.residual_noise == residual_noise(inlier_residuals(sess.filt, est), sigma_m, 2.0)
    assert u.residual_noise.n_residuals == 9 and u.residual_noise.scale < sigma_m  # (contacts of 0.1 against 0.32)
    doc = json.loads(sess.export(tmp_path / "reg.json").read_text())
    assert doc["uncertainty"]["residual_noise"] == u.residual_noise.to_dict()
    assert doc["uncertainty"]["noise_capped"] is u.noise_capped
    assert doc["settings"]["noise_model"] == "scaled" and doc["settings"]["filter"]["residual_noise_dof"] == 2.0
    assert f"**contact noise** {u.residual_noise.scale:.3f} (90%: " in text.status(sess.view, [])
    assert "(its floor)" not in text.status(sess.view, [])  # (0.5 x 0.316 lies below what these residuals show)
    assert "**contact noise**" not in text.status(fixed.view, [])
    floored = _session(tmp_path / "floor", noise_model="scaled", noise_min_ratio=0.9)
    world, ind, c0 = _world(floored)
    _run(floored, world, ind, c0, 8)
    assert f"down to {0.9 * sigma_m:.3f} (its floor)" in text.status(floored.view, [])
    floored.close()
    sess.close()
    again = Session.resume(tmp_path / "s.jsonl")
    assert again.view.derived.uncertainty == u
    again.update_settings(noise_prior_dof=50.0)
    heavy = again.view.derived.uncertainty.residual_noise
    assert heavy.prior_dof == 50.0 and abs(heavy.scale - sigma_m) < abs(u.residual_noise.scale - sigma_m)
    with pytest.raises(SessionError, match="noise_prior_dof"):
        again.update_settings(noise_prior_dof=0.0)
    again.update_settings(noise_prior_sigma=0.12)  # a cell's pooled noise as the prior; the filter keeps the model's
    cell = again.view.derived.uncertainty.residual_noise
    assert (cell.model_sigma, cell.working_sigma) == (0.12, pytest.approx(sigma_m))
    assert cell.scale < heavy.scale and "the cell's 0.120 worth 50" in text.status(again.view, [])
    with pytest.raises(SessionError, match="noise_prior_sigma"):
        again.update_settings(noise_prior_sigma=-1.0)
    # the rule's floor is a setting the filter config carries; a log from before it had none
    assert again.settings.noise_min_ratio == 0.5 and again.filt.config.residual_noise_min_ratio == 0.5
    again.update_settings(noise_min_ratio=0.8)
    assert again.filt.config.residual_noise_min_ratio == 0.8
    with pytest.raises(SessionError, match="noise_min_ratio"):
        again.update_settings(noise_min_ratio=1.5)
    assert SessionSettings.from_dict({"object": "demo", "noise_model": "scaled"}).noise_min_ratio == 0.0
    # ... and its cap while the residuals read cleaner than the filter's noise (these do: 0.1 against 0.32)
    assert again.settings.noise_clean_max_ratio == 1.0
    again.update_settings(noise_clean_rms_ratio=0.0)  # (the posterior's scale alone decides)
    assert again.view.derived.uncertainty.noise_capped
    assert f"up to {sigma_m:.3f} (cleaner than the filter's noise)" in text.status(again.view, [])
    again.update_settings(noise_clean_max_ratio=0.0)
    assert again.filt.config.residual_noise_clean_max_ratio == 0.0
    assert "cleaner than the filter's noise" not in text.status(again.view, [])
    with pytest.raises(SessionError, match="noise_clean_max_ratio"):
        again.update_settings(noise_clean_max_ratio=-1.0)
    again.update_settings(noise_clean_max_ratio=1.0, noise_clean_rms_ratio=0.5)
    assert again.filt.config.residual_noise_clean_rms_ratio == 0.5
    with pytest.raises(SessionError, match="noise_clean_rms_ratio"):
        again.update_settings(noise_clean_rms_ratio=-0.5)
    old = SessionSettings.from_dict({"object": "demo", "noise_model": "scaled"})
    assert (old.noise_clean_max_ratio, old.noise_clean_rms_ratio) == (0.0, 0.0)
    again.close()
    fixed.close()


def test_contacts_noisier_than_the_model_re_run_the_session_and_a_resume_re_runs_it_alike(tmp_path):
    """Scaled noise, contacts of noise 0.6 against the model's 0.32: where it would declare, the session re-runs its
    filter at the noise the residuals show (the status says so), and a resumed session, which rebuilds from the log,
    reaches the same filter and the same uncertainty."""
    from dataclasses import replace

    from touchreg.app.web import text

    sess = _session(tmp_path, noise_model="scaled")
    rng = np.random.default_rng(4)
    world, prior, c0 = draw_world(sess.model, replace(sess.scenario, noise=0.6), rng)
    sess.start(c0, prior.center)
    while sess.filt.noise_reruns == 0 and len(sess.contacts) < 30 and sess.view.suggestion is not None:
        c = None
        while c is None:
            c = world.touch(sess.view.suggestion.touch)
        sess.add_contact(c)
    assert sess.filt.noise_reruns == 1
    sigma = np.sqrt(sess.filt.config.measurement.variance)
    assert sigma > 1.2 * np.hypot(sess.settings.sigma_f, sess.settings.sigma_z)
    assert f"so the filter re-ran at {sigma:.3f}" in text.status(sess.view, [])
    u = sess.view.derived.uncertainty
    sess.close()
    again = Session.resume(tmp_path / "s.jsonl")
    assert again.filt.noise_reruns == 1 and np.sqrt(again.filt.config.measurement.variance) == sigma
    np.testing.assert_array_equal(again.filt.particles.log_weight, sess.filt.particles.log_weight)
    assert again.view.derived.uncertainty == u
    again.close()


def test_approach_directions_reach_the_filter_the_log_and_a_resume(tmp_path):
    """A contact's approach (a guarded move's direction) goes to the filter's facing term, into the log, and
    back on resume; a log without approaches (older, or jogged contacts) resumes with none."""
    sess = _session(tmp_path)
    world, ind, c0 = _world(sess)
    down = np.array([0.0, 0.0, -2.0])  # normalized by the session
    sess.start(c0, ind, approach=down)
    for _ in range(3):
        c = None
        while c is None:
            c = world.touch(sess.view.suggestion.touch)
        sess.add_contact(c, approach=down)
    with pytest.raises(SessionError, match="not a finite non-zero vector"):
        sess.add_contact(c, approach=[0.0, 0.0, 0.0])
    with pytest.raises(SessionError, match="three numbers"):
        sess.add_contact(c, approach="down")
    np.testing.assert_array_equal(sess.filt.approach_array, np.tile([0.0, 0.0, -1.0], (4, 1)))
    T = sess.view.estimate.T_robot_object
    sess.close()
    again = Session.resume(tmp_path / "s.jsonl")
    assert all(np.array_equal(c.approach, [0.0, 0.0, -1.0]) for c in again.contacts)
    np.testing.assert_array_equal(again.view.estimate.T_robot_object, T)
    # the same contacts without approaches: no facing term, another posterior
    bare = _session(tmp_path, "bare.jsonl")
    bare.start(c0, ind)
    for rec in again.contacts[1:]:
        bare.add_contact(rec.position)
    assert bare.filt.approach_array is None and all(c.approach is None for c in bare.contacts)
    assert not any("approach" in e for e in read_log(tmp_path / "bare.jsonl") if e["event"] == "contact")
