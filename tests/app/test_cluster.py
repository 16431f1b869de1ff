"""``touchreg table --scheduler`` on a real Dask cluster (a scheduler and two one-thread workers, subprocesses on
127.0.0.1), a worker killed mid-trial, and a table killed mid-run then resumed: each must equal the local run
trial by trial. dask/distributed come with the test extra; without them this module fails to import (no skip)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import cloudpickle
import pytest
from distributed import Client
from waiting import wait_for

# The probes below run on the scheduler and the workers, which cannot import this test module: ship them by value.
cloudpickle.register_pickle_by_value(sys.modules[__name__])

CLI = [sys.executable, "-c", "import sys; from touchreg.app.cli import main; sys.exit(main(sys.argv[1:]))"]
# 2 objects x 1 mode x 2 methods x 3 trials, small filters: a trial takes about a second.
TABLE = ["table", "--objects", "A,B", "--modes", "auto", "--methods", "random,weight", "--trials", "3",
         "--particles", "200", "--particle-floor", "200", "--max-contacts", "6", "--stop", "truth", "--seed", "5",
         "--quiet"]
N_TRIALS = 12
TIMING = {"seconds", "update_ms_mean", "select_ms_mean", "mean_seconds_per_trial", "mean_select_ms"}
RUN_META = {"command", "wall_seconds", "workers", "scheduler"}  # how a run was made, not what it computed


def _strip(x):
    """The record without its timings (wall-clock, not results)."""
    if isinstance(x, dict):
        return {k: _strip(v) for k, v in x.items() if k not in TIMING}
    if isinstance(x, list):
        return [_strip(v) for v in x]
    return x


def assert_same_table(out: Path, ref: Path) -> None:
    """Same cells and summaries, and the same trials in the same order, equal in every non-timing field
    (compared as JSON text, so NaN equals NaN)."""
    rows, ref_rows = (json.loads((d / "table1.json").read_text()) for d in (out, ref))
    assert json.dumps(_strip(rows)) == json.dumps(_strip(ref_rows))
    got, want = (json.loads((d / "table1_trials.json").read_text()) for d in (out, ref))
    assert len(got["trials"]) == len(want["trials"]) == N_TRIALS
    differ = [(a["object"], a["mode"], a["method"], a["seed"]) for a, b in zip(got["trials"], want["trials"],
                                                                                 strict=True)
              if json.dumps(_strip(a)) != json.dumps(_strip(b))]
    assert not differ, f"trials differ from the local run: {differ}"
    assert {k: v for k, v in got["meta"].items() if k not in RUN_META} == \
           {k: v for k, v in want["meta"].items() if k not in RUN_META}


def _table(*args: str, timeout: float = 900) -> subprocess.CompletedProcess:
    r = subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, r.stderr[-3000:]
    return r


@pytest.fixture(scope="module")
def local_table(tmp_path_factory) -> Path:
    """The reference: the same table in the local process pool (two spawned workers, one numba thread each)."""
    out = tmp_path_factory.mktemp("local") / "t"
    _table(*TABLE, "--workers", "2", "--out", str(out))
    return out


def _start(cmd: list[str], log: Path) -> subprocess.Popen:
    # Own session: teardown signals the whole group (the nanny and the worker process it spawned).
    return subprocess.Popen(cmd, stdout=log.open("wb"), stderr=subprocess.STDOUT, start_new_session=True)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """``dask scheduler`` and two ``dask worker --nthreads 1`` (each a nanny that restarts its killed worker) on
    127.0.0.1; yields (address, a client of our own for watching the workers)."""
    d = tmp_path_factory.mktemp("dask")
    sched_file = d / "scheduler.json"
    procs = [_start([sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1", "--port", "0",
                     "--no-dashboard", "--scheduler-file", str(sched_file)], d / "scheduler.log")]
    client = None
    try:
        def address():
            try:
                return json.loads(sched_file.read_text())["address"]
            except (OSError, ValueError, KeyError):
                return None

        addr = wait_for(address, 90, "the scheduler's address file")
        assert addr.startswith("tcp://127.0.0.1:")
        for name in ("w1", "w2"):
            procs.append(_start([sys.executable, "-m", "dask", "worker", addr, "--nthreads", "1", "--nworkers", "1",
                                 "--no-dashboard", "--host", "127.0.0.1", "--name", name,
                                 "--local-directory", str(d / name)], d / f"{name}.log"))
        client = Client(addr, timeout="60s", set_as_default=False)
        client.wait_for_workers(2, timeout=240)
        yield addr, client
    finally:
        if client is not None:
            client.close()
        for p in reversed(procs):
            os.killpg(p.pid, signal.SIGTERM)
        for p in reversed(procs):
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(timeout=30)


def _processing_count(dask_scheduler, key: str) -> int:
    """How often the scheduler sent this task to a worker (its transition log)."""
    return sum(1 for t in dask_scheduler.transition_log if t[0] == key and t[2] == "processing")


def _trial_keys_done(dask_scheduler) -> list[str]:
    return sorted({t[0] for t in dask_scheduler.transition_log if str(t[0]).startswith("trial-") and t[2] == "memory"})


def test_cluster_table_equals_the_local_run(cluster, local_table, tmp_path):
    address, client = cluster
    before = set(client.run_on_scheduler(_trial_keys_done))
    out = tmp_path / "c"
    _table(*TABLE, "--scheduler", address, "--out", str(out))
    assert_same_table(out, local_table)
    meta = json.loads((out / "table1_trials.json").read_text())["meta"]
    assert meta["scheduler"] == address
    # the trials really went through the scheduler: 12 trial tasks finished there
    ran = set(client.run_on_scheduler(_trial_keys_done)) - before
    assert len(ran) == N_TRIALS, sorted(ran)
    assert "Dask cluster at " + address in (out / "table1.md").read_text()


def _executing(dask_worker) -> tuple[int, list[str]]:
    return os.getpid(), [str(k) for k, ts in dask_worker.state.tasks.items()
                         if ts.state == "executing" and str(k).startswith("trial-")]


def test_a_worker_killed_mid_trial_has_it_rerun_and_the_table_completes(cluster, local_table, tmp_path):
    address, client = cluster
    out = tmp_path / "k"
    proc = subprocess.Popen([*CLI, *TABLE, "--scheduler", address, "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        def busy_worker():
            assert proc.poll() is None, proc.stderr.read().decode()[-3000:]
            for pid, keys in client.run(_executing).values():
                if keys:
                    return pid, keys[0]
            return None

        pid, key = wait_for(busy_worker, 300, "a worker executing a trial", step=0.05)
        os.kill(pid, signal.SIGKILL)  # the worker process (its nanny starts a new one)
        _, err = proc.communicate(timeout=900)
        assert proc.returncode == 0, err.decode()[-3000:]
    finally:
        if proc.poll() is None:
            proc.kill()
    assert_same_table(out, local_table)
    # the killed trial was sent to a worker again after its first worker died
    assert client.run_on_scheduler(_processing_count, key=key) >= 2
    client.wait_for_workers(2, timeout=240)  # the nanny's new worker is back for the next test


def _lines(path: Path) -> int:
    try:
        return path.read_bytes().count(b"\n")
    except OSError:
        return 0


def test_a_killed_table_resumes_to_the_uninterrupted_table(local_table, tmp_path):
    out = tmp_path / "r"
    journal = out / "table1_trials.jsonl"
    proc = subprocess.Popen([*CLI, *TABLE, "--workers", "2", "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_for(lambda: _lines(journal) >= 3 or proc.poll() is not None, 600, "three trials in the journal")
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    written = journal.read_bytes()
    complete = written[: written.rfind(b"\n") + 1]
    k = complete.count(b"\n")
    assert 3 <= k < N_TRIALS, f"{k} trials finished before the kill"
    assert not (out / "table1.json").exists()

    r = _table("table", "--resume", str(out), "--workers", "2", "--quiet")
    assert f"{k} of {N_TRIALS} trials done" in r.stderr and f"{N_TRIALS - k} to run" in r.stderr
    after = journal.read_bytes()
    assert after.startswith(complete) and after.count(b"\n") == N_TRIALS  # kept, and only the rest appended
    cells = [json.loads(line)["cell"] + [json.loads(line)["seed"]] for line in after.splitlines()]
    assert len({tuple(c) for c in cells}) == N_TRIALS
    assert_same_table(out, local_table)


def test_a_bad_or_unreachable_scheduler_is_one_clear_line_and_writes_nothing(tmp_path, capsys):
    from touchreg.app.cli import main

    with socket.socket() as s:  # a port on loopback that nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    for address, says in ((f"tcp://127.0.0.1:{port}", "cannot reach the Dask scheduler"),
                          ("tcp://127.0.0.1", "bad --scheduler address")):
        assert main([*TABLE, "--scheduler", address, "--out", str(tmp_path / "t")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and says in err[0] and address in err[0]
        assert not (tmp_path / "t").exists()


def _trial_tasks(dask_scheduler) -> int:
    return sum(1 for k in dask_scheduler.tasks if str(k).startswith("trial-"))


def test_ctrl_c_cancels_the_cluster_trials_and_resume_finishes_on_the_cluster(cluster, local_table, tmp_path):
    address, client = cluster
    out = tmp_path / "i"
    journal = out / "table1_trials.jsonl"
    # SIGINT as from a terminal (a child of a shell that ignores SIGINT would inherit that: restore the default)
    proc = subprocess.Popen([*CLI, *TABLE, "--scheduler", address, "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        wait_for(lambda: _lines(journal) >= 2 or proc.poll() is not None, 600, "two trials in the journal")
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=120) != 0
    finally:
        if proc.poll() is None:
            proc.kill()
    k = _lines(journal)
    assert k < N_TRIALS and not (out / "table1.json").exists()
    # the pending trials were cancelled: the scheduler forgets every trial task
    wait_for(lambda: client.run_on_scheduler(_trial_tasks) == 0, 120, "the scheduler to drop the cancelled trials")
    r = _table("table", "--resume", str(out), "--scheduler", address, "--quiet")
    assert f"{k} of {N_TRIALS} trials done" in r.stderr
    assert_same_table(out, local_table)
