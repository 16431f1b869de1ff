"""``touchreg simulate`` and ``touchreg demo`` end to end through the command line."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from touchreg.app.cli import main

SUMMARY_KEYS = {
    "trials", "success_rate", "declared_rate", "false_convergence_rate", "mean_measurements",
    "se_measurements", "mean_measurements_declared", "median_translation_error", "median_rotation_error_deg",
}


def test_simulate_writes_trials_and_summary(tmp_path, capsys):
    out = tmp_path / "run.json"
    rc = main(["simulate", "--object", "A", "--mode", "human", "--trials", "2", "--seed", "3", "--workers", "1",
               "--stop", "truth", "--max-contacts", "30", "--quiet", "--json", str(out)])
    assert rc == 0
    data = json.loads(out.read_text())
    assert SUMMARY_KEYS <= set(data["summary"])
    assert len(data["trials"]) == 2
    for t in data["trials"]:
        assert t["success"] and 2 <= t["measurements_to_truth"] <= 30
        assert len(t["errors_translation"]) == t["n_contacts"]
    s = data["summary"]
    assert s["success_rate"] == 1.0
    assert s["mean_measurements"] == pytest.approx(sum(t["measurements_to_truth"] for t in data["trials"]) / 2)
    assert "contacts to truth" in capsys.readouterr().out


def test_failed_trials_count_as_the_cap(tmp_path):
    out = tmp_path / "cap.json"
    # Two contacts cannot pin six degrees of freedom: every trial fails and counts as the cap.
    assert main(["simulate", "--object", "A", "--trials", "2", "--max-contacts", "2", "--workers", "1",
                 "--quiet", "--json", str(out)]) == 0
    s = json.loads(out.read_text())["summary"]
    assert s["success_rate"] == 0.0 and s["mean_measurements"] == 2.0 and s["declared_rate"] == 0.0


@pytest.mark.parametrize("bad", ["missing.stl", "empty"])
def test_bad_mesh_gives_one_clear_line(tmp_path, capsys, bad):
    path = tmp_path / bad
    if bad == "empty":
        path = tmp_path / "empty.stl"
        path.write_bytes(b"")
    assert main(["simulate", "--object", str(path), "--trials", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and path.name in err[0]
    assert "Traceback" not in err[0]


def test_unknown_method_is_rejected(capsys):
    assert main(["simulate", "--object", "A", "--method", "telepathy", "--trials", "1"]) == 2
    assert "unknown method" in capsys.readouterr().err


def test_demo_registers_and_prints_the_holes(capsys):
    rc = main(["demo", "--seed", "1"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "converged after" in out and "T_robot_object" in out
    assert out.count("off by") == 8  # the eight validation holes


def _spawned_workers(pid: int) -> list[int]:
    """Child processes of ``pid`` that are multiprocessing spawn workers (Linux /proc)."""
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        for child in (task / "children").read_text().split():
            try:
                cmd = Path(f"/proc/{child}/cmdline").read_bytes()
            except OSError:
                continue
            if b"spawn_main" in cmd:
                out.append(int(child))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"  # a zombie has exited (its new parent reaps it)


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="needs Linux /proc to find the workers")
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGKILL])
def test_a_killed_run_leaves_no_workers_behind(tmp_path, sig):
    """Ctrl-C or kill stops the trial workers at once (pending trials cancelled, running ones ended); even when
    the parent dies without cleanup (SIGKILL) the workers notice and exit."""
    out = tmp_path / "run.json"
    proc = subprocess.Popen(
        [sys.executable, "-c", "import sys; from touchreg.app.cli import main; sys.exit(main(sys.argv[1:]))",
         "simulate", "--object", "A", "--trials", "400", "--workers", "2", "--quiet", "--json", str(out)],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        # as from a terminal: a job started in the background of a non-interactive shell (a CI script's `&`)
        # inherits SIGINT ignored, and Python then keeps ignoring it — Ctrl-C could not reach it
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 90
        workers: list[int] = []
        while time.monotonic() < deadline and len(workers) < 2 and proc.poll() is None:
            workers = _spawned_workers(proc.pid)
            time.sleep(0.2)
        assert len(workers) == 2, proc.stderr.read().decode() if proc.poll() is not None else "no workers"
        time.sleep(2.0)  # both are inside trials now
        proc.send_signal(sig)
        rc = proc.wait(timeout=180)  # a deadline, not a claim: a loaded machine delays the shutdown
        assert rc != 0 and not out.exists()  # interrupted: no (partial) results written as if complete
        # A worker notices within its watcher's period once it holds the GIL; numba compiling a kernel on first
        # use holds it for tens of seconds on a loaded machine, so the wait is generous (a condition wait).
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and any(_alive(p) for p in workers):
            time.sleep(0.2)
        assert not any(_alive(p) for p in workers)
    finally:
        if proc.poll() is None:
            proc.kill()
        for p in _spawned_workers(proc.pid) if proc.poll() is None else []:
            os.kill(p, signal.SIGKILL)
