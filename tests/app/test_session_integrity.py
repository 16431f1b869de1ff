"""The session log records only what was done: refused actions leave no trace, failed ones are marked, every
setting is range-checked on the server, every failed export is reported with its path and leaves nothing
behind, and a killed session resumes to exactly the state the operator saw."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from touchreg.app.session import (
    LIMITS,
    ExportError,
    Session,
    SessionError,
    SessionSettings,
    SettingsError,
    parse_log,
    read_log,
)
from touchreg.core.simulation import draw_world

J = 400


def _session(tmp_path, name="s.jsonl", **kw) -> Session:
    settings = SessionSettings(**{"object": "demo", "particles": J, "seed": 7, "method": "random", **kw})
    return Session(settings, log=tmp_path / name)


def _started(tmp_path, n: int = 3, **kw):
    sess = _session(tmp_path, **kw)
    world, prior, c0 = draw_world(sess.model, sess.scenario, np.random.default_rng(3))
    sess.start(c0, prior.center)
    for _ in range(n):
        c = None
        while c is None:
            c = world.touch(sess.view.suggestion.touch)
        sess.add_contact(c)
    return sess, world


# -- settings ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("field", "value", "message"), [
    ("tol_translation", math.inf, r"tol_translation must be a finite number in \[0.05, 50\] mm, got inf"),
    ("tol_translation", math.nan, r"tol_translation must be a finite number in \[0.05, 50\] mm, got nan"),
    ("tol_translation", 0.0, r"tol_translation .* got 0.0"),
    ("tol_rotation_deg", -1.0, r"tol_rotation_deg must be a finite number in \[0.05, 45\] degrees, got -1.0"),
    ("tol_rotation_deg", "1", r"tol_rotation_deg must be a finite number .* got '1'"),
    ("particles", 5, r"particles must be an integer in \[10, 100000\] particles, got 5"),
    ("particles", 400.5, r"particles must be an integer .* got 400.5"),
    ("particles", True, r"particles must be an integer .* got True"),
    ("particle_floor", 10**9, r"particle_floor must be an integer in \[10, 100000\]"),
    ("seed", -1, r"seed must be an integer in \[0, 4294967295\], got -1"),
    ("confidence", 1.0, r"confidence must be a finite number in \[0.5, 0.999\], got 1.0"),
    ("probe_radius", math.inf, r"probe_radius must be a finite number in \[0, 50\] mm"),
    ("sigma_f", 0.0, r"sigma_f must be a finite number in \[0.01, 10\] mm"),
    ("sigma_z", math.nan, r"sigma_z must be a finite number in \[0, 10\] mm"),
    ("max_contacts", 10**6, r"max_contacts must be an integer in \[2, 1000\] contacts"),
    ("mode", "sideways", r"mode must be 'human' or 'auto', got 'sideways'"),
    ("method", "telepathy", r"method must be one of random, .*, got 'telepathy'"),
    ("selector_options", {"sigma": math.nan}, r"selector option sigma must be finite"),
    ("selector_options", {"bogus": 1}, r"selector_options for kde"),
    ("units", "furlong", r"units must be one of mm, cm, m, in"),
    ("units", 1000.0, r"units must be one of"),
    ("free_space", 1, r"free_space must be true or false, got 1"),  # (a browser's 1 is no switch)
    ("free_space", "false", r"free_space must be true or false"),
])
def test_every_setting_is_range_checked(field, value, message):
    kw = {"method": "kde"} if field == "selector_options" else {}
    with pytest.raises(SettingsError, match=message):
        SessionSettings(**{**kw, field: value})


def test_limits_cover_every_numeric_setting():
    numeric = {n for n, v in SessionSettings().to_dict().items()
               if (isinstance(v, (int, float)) and not isinstance(v, bool)) or v is None}
    # units: None or a name of meshes.MESH_UNITS (checked by name, test_every_setting_is_range_checked)
    assert numeric - {"particle_floor", "units"} <= set(LIMITS) and "particle_floor" in LIMITS
    for name, limit in LIMITS.items():  # the bounds themselves are accepted
        for v in (limit.lo, limit.hi):
            assert getattr(SessionSettings(**{name: int(v) if limit.integer else v}), name) == v
    count = SessionSettings(particles=800.0).particles  # a count sent as a float (JSON) is kept as an int
    assert count == 800 and isinstance(count, int)


def test_a_refused_setting_changes_nothing_and_is_not_logged(tmp_path):
    sess, _ = _started(tmp_path)
    log = tmp_path / "s.jsonl"
    n_events = len(list(read_log(log)))
    view = sess.view
    for changes in ({"tol_translation": math.nan}, {"tol_rotation_deg": math.inf}, {"particles": 3},
                    {"method": "nope"}, {"no_such_setting": 1}, {"mode": "auto"}, {"probe_radius": 2.0}):
        with pytest.raises(SessionError):
            sess.update_settings(**changes)
        assert sess.view is view and sess.settings == view.settings
    assert len(list(read_log(log))) == n_events
    sess.update_settings(tol_translation=2)  # a good change is logged with its checked value
    ev = list(read_log(log))[n_events]
    assert ev["event"] == "settings" and ev["changes"] == {"tol_translation": 2.0}
    assert sess.settings.tol_translation == 2.0


def test_a_log_with_a_refused_setting_from_an_older_version_still_resumes(tmp_path):
    """Older versions logged a NaN tolerance before refusing it; such an event is skipped on resume."""
    sess, _ = _started(tmp_path)
    T = sess.view.estimate.T_robot_object
    sess.log.append("settings", changes={"tol_translation": math.nan})
    sess.close()
    again = Session.resume(tmp_path / "s.jsonl")
    assert again.settings.tol_translation == 1.0
    np.testing.assert_array_equal(again.view.estimate.T_robot_object, T)


# -- failures while computing --------------------------------------------------------------------------------
def _fail_once(sess: Session, what: str = "the filter update failed (injected)"):
    real = sess._updated
    calls = []

    def failing(filt, rec):
        if not calls:
            calls.append(rec.id)
            raise RuntimeError(what)
        return real(filt, rec)

    sess._updated = failing
    return calls


def test_a_failed_contact_is_marked_failed_and_not_resumed(tmp_path):
    sess, world = _started(tmp_path)
    before = sess.view
    c = world.touch(sess.view.suggestion.touch)
    calls = _fail_once(sess)
    with pytest.raises(RuntimeError, match="injected"):
        sess.add_contact(c)
    assert calls and [r.id for r in sess.contacts] == [r.id for r in before.contacts]
    np.testing.assert_array_equal(sess.view.estimate.T_robot_object, before.estimate.T_robot_object)
    events = list(read_log(tmp_path / "s.jsonl"))
    failed = events[-1]
    assert failed["event"] == "failed" and failed["action"] == "contact" and "injected" in failed["error"]
    assert events[-2]["event"] == "contact" and events[-2]["seq"] == failed["failed_seq"]
    assert len(parse_log(tmp_path / "s.jsonl").contacts) == len(before.contacts)
    # the next contact gets a new id (ids are never reused) and the session carries on
    sess.add_contact(c)
    assert sess.contacts[-1].id == calls[0] + 1
    T = sess.view.estimate.T_robot_object
    sess.close()
    again = Session.resume(tmp_path / "s.jsonl")
    assert [r.id for r in again.contacts] == [r.id for r in sess.contacts]
    np.testing.assert_array_equal(again.view.estimate.T_robot_object, T)


def test_a_failed_settings_change_puts_everything_back(tmp_path):
    sess, _ = _started(tmp_path)
    before = sess.view
    _fail_once(sess, "re-running the filter failed (injected)")
    with pytest.raises(RuntimeError, match="injected"):
        sess.update_settings(particles=600)  # re-runs the filter over every contact
    assert sess.settings.particles == J and len(sess.filt.particles) == before.n_particles
    np.testing.assert_array_equal(sess.view.estimate.T_robot_object, before.estimate.T_robot_object)
    assert parse_log(tmp_path / "s.jsonl").settings.particles == J


# -- resume goes through the constructor ---------------------------------------------------------------------
def test_resume_builds_the_session_through_its_constructor(tmp_path):
    """A field added to ``__init__`` must exist after a resume too (resume once rebuilt the object by hand)."""

    class Extended(Session):
        def __init__(self, *args, **kw):
            self.added_in_init = "present"
            super().__init__(*args, **kw)

    sess, _ = _started(tmp_path)
    fresh = Session(SessionSettings(particles=J, method="random"), log=None)
    sess.close()
    again = Extended.resume(tmp_path / "s.jsonl")
    assert again.added_in_init == "present"
    assert set(vars(again)) - {"added_in_init"} == set(vars(fresh)) == set(vars(sess))


# -- export --------------------------------------------------------------------------------------------------
def _leftovers(d: Path) -> list[str]:
    return sorted(p.name for p in d.iterdir()) if d.is_dir() else []


def _read_only_dir(d: Path) -> bool:
    """Make ``d`` unwritable (chmod; as root, the immutable attribute); False if this machine can't."""
    d.mkdir()
    d.chmod(0o500)
    probe = d / "probe"
    try:
        probe.touch()
    except OSError:
        return True
    probe.unlink()
    return subprocess.run(["chattr", "+i", str(d)], capture_output=True).returncode == 0


def test_every_failed_export_names_the_path_and_leaves_nothing(tmp_path):
    sess, _ = _started(tmp_path, n=1)
    log = tmp_path / "s.jsonl"
    n_events = len(list(read_log(log)))
    target = tmp_path / "out"
    target.mkdir()
    (target / "keep.txt").write_text("x")
    with pytest.raises(ExportError, match=f"cannot export to {target}: it is a directory"):
        sess.export(target)
    assert _leftovers(target) == ["keep.txt"]
    for bad in (Path("/proc/self/registration.json"), Path("/proc/touchreg-nowhere/registration.json")):
        with pytest.raises(ExportError, match=f"cannot export to {bad}: "):
            sess.export(bad)
        assert not bad.exists()
    ro = tmp_path / "ro"
    if not _read_only_dir(ro):
        pytest.skip("cannot make a read-only directory here")
    try:
        with pytest.raises(ExportError, match=f"cannot export to {ro / 'reg.json'}: "):
            sess.export(ro / "reg.json")
        assert _leftovers(ro) == []
    finally:
        subprocess.run(["chattr", "-i", str(ro)], capture_output=True)
        ro.chmod(0o700)
    assert len(list(read_log(log))) == n_events  # nothing logged for a failed export
    ok = sess.export(target / "reg.json")
    assert json.loads(ok.read_text())["contacts"] and _leftovers(target) == ["keep.txt", "reg.json"]


# -- kill -9 after every kind of refused and failed action ---------------------------------------------------
CHILD = textwrap.dedent("""
    import json, math, resource, signal, sys, time
    from pathlib import Path
    import numpy as np
    from touchreg.app.session import Session, SessionError, SessionSettings
    from touchreg.core.simulation import draw_world

    log, state_file, out_dir = Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3])
    s = Session(SessionSettings(object="demo", particles=400, seed=7, method="random"), log=log)
    world, prior, c0 = draw_world(s.model, s.scenario, np.random.default_rng(3))
    refused = []

    def refuse(action, *args, **kw):
        try:
            action(*args, **kw)
        except (SessionError, RuntimeError) as exc:
            refused.append(f"{action.__name__}: {exc}")
        else:
            raise SystemExit(f"{action.__name__}{args}{kw} was not refused")

    def touch():
        c = None
        while c is None:
            c = world.touch(s.view.suggestion.touch)
        return c

    refuse(s.add_contact, c0)  # before the start
    refuse(s.start, c0, None)  # no indicated point
    refuse(s.start, c0, [1e4, 1e4, 0.0])  # outside the part
    s.start(c0, prior.center)
    for _ in range(3):
        s.add_contact(touch())
    for changes in ({"tol_translation": math.nan}, {"tol_translation": math.inf}, {"tol_rotation_deg": -1},
                    {"particles": 3}, {"method": "telepathy"}, {"mode": "auto"}, {"probe_radius": 1.0},
                    {"confidence": 2.0}, {"unknown": 1}):
        refuse(s.update_settings, **changes)
    refuse(s.add_contact, [math.nan, 0.0, 0.0])
    refuse(s.add_contact, "nonsense")
    refuse(s.start, c0, prior.center)  # already started
    refuse(s.reject, s.contacts[0].id)
    refuse(s.reject, 9999)
    refuse(s.export, out_dir)  # a directory
    refuse(s.export, "/proc/self/reg.json")
    # a write that fails half-way: the file size limit (the partial .tmp file must not stay)
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (512, hard))
    refuse(s.export, out_dir / "reg.json")
    resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
    # actions that fail while computing (a fault in the filter update)
    real = s._updated
    def broken(filt, rec):
        raise RuntimeError("filter update failed (injected)")
    s._updated = broken
    refuse(s.add_contact, touch())
    refuse(s.update_settings, particles=600)
    s._updated = real
    s.update_settings(tol_translation=2.0)  # a good change and one more contact, after all that
    s.add_contact(touch())
    v = s.view
    state = {"ids": [c.id for c in v.contacts], "positions": [c.position.tolist() for c in v.contacts],
             "rejected": [c.id for c in v.rejected], "settings": v.settings.to_dict(), "phase": v.phase,
             "T": v.estimate.T_robot_object.tolist(), "suggestion": v.suggestion.point.tolist(),
             "n_particles": v.n_particles, "refused": refused}
    tmp = state_file.with_suffix(".part")
    tmp.write_text(json.dumps(state))
    tmp.rename(state_file)
    while True:  # holding the session until killed
        time.sleep(1)
""")


def test_a_killed_session_resumes_to_exactly_what_the_operator_saw(tmp_path):
    log, state_file, out_dir = tmp_path / "s.jsonl", tmp_path / "state.json", tmp_path / "out"
    out_dir.mkdir()
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(log), str(state_file), str(out_dir)], env=env,
                            stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and proc.poll() is None and not state_file.exists():
            time.sleep(0.05)
        assert proc.poll() is None, proc.stderr.read().decode()[-3000:]
        assert state_file.exists(), "the child did not get through its actions in time"
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    seen = json.loads(state_file.read_text())
    assert len(seen["refused"]) == 22, seen["refused"]
    assert _leftovers(out_dir) == []  # no export, no partial .tmp file
    events = list(read_log(log))
    assert not any(e["event"] == "settings" and any(isinstance(v, float) and not math.isfinite(v)
                                                    for v in e["changes"].values()) for e in events)
    assert [e["action"] for e in events if e["event"] == "failed"] == ["contact", "settings"]
    sess = Session.resume(log)
    v = sess.view
    assert [c.id for c in v.contacts] == seen["ids"] and [c.position.tolist() for c in v.contacts] == seen["positions"]
    assert [c.id for c in v.rejected] == seen["rejected"] and v.phase == seen["phase"]
    assert v.settings.to_dict() == seen["settings"] and v.n_particles == seen["n_particles"]
    np.testing.assert_array_equal(v.estimate.T_robot_object, seen["T"])  # bit-equal re-run
    np.testing.assert_array_equal(v.suggestion.point, seen["suggestion"])
