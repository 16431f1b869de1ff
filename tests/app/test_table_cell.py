"""``touchreg table --hardware``: trials whose contacts come through the cell's chain (app/experiments/cell.py)."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
from touchreg.app.catalogue import get_model, get_scenario, make_selector
from touchreg.app.experiments import table
from touchreg.app.experiments.cell import DOWN, CellTrial
from touchreg.app.experiments.simulate import Experiment, run_one, trial_seeds
from touchreg.core.filter import FilterConfig, ParticleSchedule
from touchreg.core.simulation import TrialSettings, run_trial
from touchreg.hardware.arm import GuardedMoveConfig
from touchreg.hardware.sim import SimSensorConfig, expected_overtravel

TINY = ["--objects", "demo", "--modes", "auto", "--methods", "random", "--particles", "100", "--particle-floor", "100",
        "--max-contacts", "3", "--stop", "truth", "--workers", "1", "--seed", "5", "--quiet"]


def _run(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="touchreg")
    table.add_parser(p.add_subparsers(dest="command"))
    args = p.parse_args(argv)
    return args.func(args)


def _settings(max_contacts: int = 4) -> TrialSettings:
    return TrialSettings(max_contacts=max_contacts, stop="cap",
                         config=FilterConfig(schedule=ParticleSchedule(initial=100, floor=100)))


@pytest.fixture(scope="module")
def cell_run(tmp_path_factory):
    """A two-trial ``--hardware sim`` table (at most 3 contacts each), run once for the tests below."""
    out = tmp_path_factory.mktemp("cell") / "t"
    assert _run(["table", "--hardware", "sim", "--trials", "2", "--out", str(out), *TINY]) == 0
    return out, json.loads((out / "table1_trials.json").read_text())


def test_contacts_come_out_of_the_chain_not_a_gaussian_draw(cell_run):
    out, data = cell_run
    trials = data["trials"]
    assert data["meta"]["hardware"] == "sim" and len(trials) == 2
    raw = np.concatenate([t["contact_depth_raw"] for t in trials])
    comp = np.concatenate([t["contact_depth"] for t in trials])
    assert all(t["hardware"] == "sim" and len(t["contact_depth"]) == t["n_contacts"] for t in trials)
    # The chain reports the tip past the surface by the detection delay x fine speed + F_on / k, every time, with
    # a spread of ~0.01: the Gaussian draw (sd 0.1, isotropic) would put about half the contacts outside the part.
    s, spread = expected_overtravel(SimSensorConfig(), GuardedMoveConfig().contact, 1.0, 0.005)
    assert np.all(raw < 0) and abs(-raw.mean() - s) < 0.02 and raw.std() < 0.03, raw
    # compensated along the approach by the expected travel: centred on the surface
    assert abs(comp.mean()) < 0.02 and abs(comp.mean()) < 0.5 * abs(raw.mean()), comp
    offsets = np.concatenate([t["contact_offset"] for t in trials])
    assert np.all(np.abs(offsets - s) < 0.02)
    md = (out / "table1.md").read_text()
    assert "--hardware sim" in md and "[15.2 ± 0.5]" in md and "compensated" in md


def test_the_chain_trial_shares_the_hidden_pose_of_the_gaussian_trial(cell_run):
    """Same seed, same hidden pose and prior (the first error before any contact is equal); the contacts differ."""
    _, data = cell_run
    seed = data["trials"][0]["seed"]
    exp = Experiment("demo", "auto", "random", _settings(3))
    gauss = run_one(exp, seed)
    chain = data["trials"][0]
    assert "contact_depth" not in gauss and "hardware" not in gauss
    assert gauss["errors_translation"] != chain["errors_translation"]
    # the first estimate comes from the prior and the first contact only: the same up to the contact error
    assert abs(gauss["errors_translation"][0] - chain["errors_translation"][0]) < 1.0


def test_the_default_path_is_the_plain_trial():
    """``--hardware none`` (the default) runs core.simulation.run_trial as before: the same record."""
    model = get_model("A")
    scenario = get_scenario("A", model, "auto")
    seed = trial_seeds(11, 1)[0]
    a = run_one(Experiment("A", "auto", "random", _settings(3)), seed)
    b = run_trial(model, scenario, make_selector("random"), _settings(3), seed)
    timing = {"seconds", "update_ms_mean", "select_ms_mean"}
    assert {k: v for k, v in a.items() if k not in timing | {"object"}} == {k: v for k, v in b.items()
                                                                            if k not in timing}


def test_a_killed_chain_run_resumes_to_the_same_trials(cell_run, tmp_path):
    out, data = cell_run
    copy = tmp_path / "t"
    copy.mkdir()
    (copy / table.RUN_FILE).write_text((out / table.RUN_FILE).read_text())
    lines = (out / table.JOURNAL).read_text().splitlines(keepends=True)
    (copy / table.JOURNAL).write_text(lines[0] + lines[1][:40])  # killed while writing the second trial
    assert _run(["table", "--resume", str(copy), "--quiet", "--workers", "1"]) == 0
    again = json.loads((copy / "table1_trials.json").read_text())["trials"]
    for a, b in zip(data["trials"], again, strict=True):
        assert a["seed"] == b["seed"] and a["errors_translation"] == b["errors_translation"]
        assert a["contact_depth_raw"] == b["contact_depth_raw"]


def test_hardware_needs_the_automatic_mode_and_old_runs_still_resume(tmp_path, capsys):
    assert _run(["table", "--hardware", "sim", "--modes", "auto,human", "--trials", "1", "--objects", "demo",
                 "--out", str(tmp_path / "x")]) == 2
    assert "automatic mode only" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
    # a run file written before --hardware existed reads as --hardware none
    out = tmp_path / "old"
    out.mkdir()
    settings = {k: v for k, v in table._normalize(table.SETTING_DEFAULTS).items() if k != "hardware"}
    (out / table.RUN_FILE).write_text(json.dumps({"format": 1, "settings": settings, "command": "touchreg table",
                                                  "fingerprint": "old"}))
    assert table.read_run_file(out)["settings"]["hardware"] == "none"


def _demo_auto():
    """The demo part's automatic scenario and the first trial seed of ``--seed 5``: the cell tests' set-up."""
    model = get_model("demo")
    return model, get_scenario("demo", model, "auto"), trial_seeds(5, 1)[0]


def test_a_fake_ur_trial_goes_through_the_rtde_driver():
    """``--hardware fake-ur``: the first contact of a trial through URArm / URForceSensor against the fake
    controller on loopback (real time; the later touches run CellWorld.touch, the code of the simulated chain)."""
    from touchreg.hardware.ur import URArm, URForceSensor

    model, scenario, seed = _demo_auto()
    cell = CellTrial("fake-ur", seed)
    try:
        rec = run_trial(model, scenario, make_selector("random"), _settings(1), seed, world_factory=cell.draw)
        assert isinstance(cell.rig.arm, URArm) and isinstance(cell.rig.sensor, URForceSensor)
        assert cell.rig.fake_device.fake.errors == []
    finally:
        cell.close()
    extra = cell.extra()
    assert rec["n_contacts"] == 1 and len(extra["contact_depth_raw"]) == 1
    # the ball centre past the surface by the detection delay, as in the simulated chain (0.065 +- 0.015 measured)
    assert all(-0.5 < d < 0 for d in extra["contact_depth_raw"]), extra
    assert all(abs(d) < 0.3 for d in extra["contact_depth"]), extra
    # the compensation uses the UR's package rate (125 Hz) and no transport latency, not the simulated sensor's
    ur_sensor = SimSensorConfig(rate_hz=125.0, latency=0.0, latency_jitter=0.0)
    s_ur = expected_overtravel(ur_sensor, GuardedMoveConfig().contact, 1.0, 0.005)[0]
    assert abs(extra["contact_offset"][0] - s_ur) < 0.005, (extra["contact_offset"], s_ur)


@pytest.mark.parametrize("fault", ["protective_stop", "stop_program"])
def test_a_fault_mid_descent_is_a_missed_touch_and_the_trial_goes_on(fault):
    """A protective stop of the fake controller (its force limit after a late stop on a loaded machine) or a motion
    program that ends short (seen on a retract at load 20), injected mid-descent, ends that touch without a
    contact and is counted; the stop is unlocked as on the pendant, and the next touch works."""
    import threading
    import time

    from touchreg.core.simulation import Touch

    model, scenario, seed = _demo_auto()
    cell = CellTrial("fake-ur", seed)
    try:
        world, _, c0 = cell.draw(model, scenario, np.random.default_rng(seed))
        fake = cell.rig.fake_device.fake
        fired = threading.Event()

        def stop_mid_descent() -> None:
            deadline = time.monotonic() + 60.0
            arm = fake.world.arm
            while time.monotonic() < deadline:  # a condition: descending (the travel before it goes up and across)
                if arm.velocities_at(np.array(fake.world.time))[2] < -1.0 and fake.ball_mm()[2] < world.z_start - 3.0:
                    getattr(fake, fault)()
                    fired.set()
                    return
                time.sleep(0.005)

        t = threading.Thread(target=stop_mid_descent, daemon=True)
        t.start()
        assert world.touch(Touch(xy_offset=np.zeros(2))) is None
        t.join(60.0)
        name = {"protective_stop": "protective_stop", "stop_program": "program_stopped"}[fault]
        assert fired.is_set() and dict(world.failures) == {name: 1}
        c = world.touch(Touch(xy_offset=np.zeros(2)))  # the same spot again: the arm was unlocked
        assert c is not None and abs(c[2] - c0[2]) < 1.0 and len(world.depth) == 2
    finally:
        cell.close()


def test_the_cell_gives_the_filter_each_guarded_moves_free_path():
    """Each touch's guarded move in the cell reports where it began and, when it found nothing, how far it went
    free: the trial's free-space evidence (``--free-space``), as the app's Session gets it."""
    from touchreg.core.simulation import Touch

    model, scenario, seed = _demo_auto()
    cell = CellTrial("sim", seed)
    try:
        world, _, c0 = cell.draw(model, scenario, np.random.default_rng(seed))
        assert world.first_start[2] > c0[2] and np.allclose(world.first_start[:2], c0[:2], atol=0.1)
        t = Touch(xy_offset=np.zeros(2))
        c = world.touch(t)
        s = world.start(t)
        assert c is not None and np.allclose(s, [*world.c0[:2], world.z_start], atol=0.1)  # straight above it
        # far off the part (beside it, inside the workspace): nothing found, the move's own free length
        T = cell.rig.world.T_robot_object
        v = model.vertices @ T[:3, :3].T + T[:3, 3]
        off = Touch(xy_offset=np.array([v[:, 0].max() + 10.0 - world.c0[0], 0.0]))
        assert world.touch(off) is None
        s, length = world.start(off), world.miss_length(off)
        path = s + np.linspace(0.0, length, 100)[:, None] * DOWN
        assert length > model.scale * 0.5 and np.all(cell.rig.world.true_distance(path) > 0.0)
    finally:
        cell.close()


@pytest.mark.parametrize("term", ["free_space", "force_normal"])
def test_a_cell_trial_with_an_evidence_term_uses_it(term):
    """The same seed with and without ``free_space`` (the guarded moves' paths) or ``force_normal`` (their peak
    wrenches' directions): the term changes the trial from the first contact on (with it off the evidence is only
    recorded, and the trial is the one without it)."""
    model, scenario, seed = _demo_auto()
    out = {}
    for on in (False, True):
        settings = TrialSettings(max_contacts=3, stop="cap", config=FilterConfig(
            schedule=ParticleSchedule(initial=100, floor=100), **{term: on}))
        cell = CellTrial("sim", seed)
        try:
            out[on] = run_trial(model, scenario, make_selector("random"), settings, seed, world_factory=cell.draw)
        finally:
            cell.close()
    # the same hidden pose and first descent; with the term, its evidence weighs the prior sample from the start
    assert out[False]["errors_translation"][0] != out[True]["errors_translation"][0]


def test_the_cell_measures_each_contacts_force_direction():
    """``--hardware sim --force-normal``: each guarded move's contact carries its force direction (the peak wrench),
    within a few degrees of the true normal (the simulated contact has no friction)."""
    from touchreg.core.simulation import Touch

    model, scenario, seed = _demo_auto()
    cell = CellTrial("sim", seed)
    try:
        world, _, _ = cell.draw(model, scenario, np.random.default_rng(seed))
        T = cell.rig.world.T_robot_object
        for _ in range(3):
            c = world.touch(Touch(xy_offset=np.zeros(2)))
            n = T[:3, :3] @ model.query(cell.rig.world.to_object(c[None])).normal[0]
            assert np.degrees(np.arccos(world.last_force @ n)) < 10.0
        assert world.first_force is not None
    finally:
        cell.close()
