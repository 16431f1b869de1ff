"""``touchreg simulate``: Monte-Carlo registration trials on a simulated object (paper Sec. V-A)."""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import signal
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ...core.filter import FilterConfig, ParticleSchedule
from ...core.simulation import TrialSettings, run_trial, summarize
from ..catalogue import METHODS, get_model, get_scenario, make_selector
from ..progress import Progress


@dataclass(frozen=True)
class Experiment:
    """One cell of a table: object x mode x method, with the settings every trial shares."""

    object: str
    mode: str
    method: str = "random"
    settings: TrialSettings = field(default_factory=TrialSettings)
    probe_radius: float = 0.0
    selector_options: dict = field(default_factory=dict)


def run_one(exp: Experiment, seed: int) -> dict:
    model = get_model(exp.object, exp.probe_radius)
    scenario = get_scenario(exp.object, model, exp.mode)
    record = run_trial(model, scenario, make_selector(exp.method, exp.selector_options), exp.settings, seed)
    record["object"] = exp.object
    return record


def _init_worker(parent_pid: int | None = None) -> None:
    # One numba thread per worker process: parallelism comes from the processes.
    try:
        import numba

        numba.set_num_threads(1)
    except Exception:  # pragma: no cover - numba always present in practice
        pass
    if parent_pid is not None:
        threading.Thread(target=_exit_with_parent, args=(parent_pid,), daemon=True).start()


def _exit_with_parent(parent_pid: int, period: float = 0.5) -> None:
    """Worker watchdog: end this process once the parent is gone (a killed ``touchreg table`` must not leave
    workers behind; a spawned worker would otherwise wait forever for its next job)."""
    while True:
        time.sleep(period)
        if os.getppid() != parent_pid:
            os._exit(1)


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """Cancel the pending jobs and end the workers now (an interrupt should not wait for running trials)."""
    procs = list((getattr(pool, "_processes", None) or {}).values())  # shutdown() forgets them
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        proc.terminate()
    for proc in procs:
        proc.join(timeout=5)


def _raise_exit(signum, frame) -> None:
    raise SystemExit(128 + signum)


def run_trials(
    jobs: list[tuple[Experiment, int]], workers: int = 1, label: str = "trials", progress: bool = True
) -> list[dict]:
    """Run (experiment, seed) jobs, in parallel processes when ``workers > 1``; results in job order."""
    results: list[dict | None] = [None] * len(jobs)
    with Progress(len(jobs), label, enabled=progress) as bar:
        if workers <= 1:
            for i, (exp, seed) in enumerate(jobs):
                results[i] = run_one(exp, seed)
                bar.advance(suffix=_suffix(results[i]))
        else:
            # spawn, not fork: numba's OpenMP threading layer is not fork-safe once the parent has
            # run a parallel kernel.
            ctx = multiprocessing.get_context("spawn")
            pool = ProcessPoolExecutor(max_workers=workers, initializer=_init_worker, initargs=(os.getpid(),),
                                       mp_context=ctx)
            # SIGTERM (kill, a CI timeout) unwinds like Ctrl-C, so the workers are stopped, not orphaned.
            main_thread = threading.current_thread() is threading.main_thread()
            previous = signal.signal(signal.SIGTERM, _raise_exit) if main_thread else None
            try:
                futs = {pool.submit(run_one, exp, seed): i for i, (exp, seed) in enumerate(jobs)}
                for fut in as_completed(futs):
                    i = futs[fut]
                    results[i] = fut.result()
                    bar.advance(suffix=_suffix(results[i]))
            except BaseException:  # interrupt, kill or a failed trial: stop now rather than finish the queue
                _stop_pool(pool)
                raise
            finally:
                if main_thread:
                    signal.signal(signal.SIGTERM, previous)
            pool.shutdown()
    return results  # type: ignore[return-value]


def _suffix(rec: dict) -> str:
    m = rec["measurements_to_truth"]
    return f"last: {rec['object']}/{rec['mode']}/{rec['method']} truth@{m if m else 'fail'}   "


def trial_seeds(seed: int, n: int) -> list[int]:
    """Per-trial seeds; the same for every method so comparisons are paired."""
    return [int(s) for s in np.random.SeedSequence(seed).generate_state(n)]


def default_workers() -> int:
    return max(1, min(os.cpu_count() or 1, 8))


def add_parser(sub) -> None:
    p = sub.add_parser("simulate", help="simulated registration trials (paper Sec. V-A)",
                       description=__doc__)
    p.add_argument("--object", default="A", help="A, B, C, demo, or a mesh file (STL/OBJ/PLY/GLB)")
    p.add_argument("--mode", choices=("auto", "human"), default="auto")
    p.add_argument("--method", default="random", help="touch selection: " + ", ".join(METHODS))
    p.add_argument("--trials", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-contacts", type=int, default=100)
    p.add_argument("--stop", choices=("declared", "truth", "cap"), default="declared")
    p.add_argument("--tol-translation", type=float, default=1.0, help="mesh units")
    p.add_argument("--tol-rotation", type=float, default=1.0, help="degrees")
    p.add_argument("--particles", type=int, default=3200, help="initial particle count J0")
    p.add_argument("--particle-floor", type=int, default=ParticleSchedule().floor,
                   help="smallest particle count as the schedule decreases (default %(default)s)")
    p.add_argument("--probe-radius", type=float, default=0.0)
    p.add_argument("--workers", type=int, default=default_workers())
    p.add_argument("--json", type=Path, default=None, help="write trials and summary to this file")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=main)


def settings_from_args(args) -> TrialSettings:
    config = FilterConfig(schedule=ParticleSchedule(initial=args.particles,
                                                    floor=min(args.particle_floor, args.particles)))
    return TrialSettings(
        max_contacts=args.max_contacts,
        tol_translation=args.tol_translation,
        tol_rotation_deg=args.tol_rotation,
        stop=args.stop,
        config=config,
    )


def print_summary(summary: dict, title: str, stream=None) -> None:
    stream = stream or sys.stdout
    s = summary
    md = s["mean_measurements_declared"]
    stream.write(
        f"{title}\n"
        f"  trials                 {s['trials']}\n"
        f"  success (truth)        {100 * s['success_rate']:.1f}%\n"
        f"  contacts to truth      {s['mean_measurements']:.2f} +- {s['se_measurements']:.2f} (mean +- s.e.)\n"
        f"  declared convergence   {100 * s['declared_rate']:.1f}%"
        + (f", at {md:.2f} contacts" if md is not None else "")
        + "\n"
        f"  false convergence      {100 * s['false_convergence_rate']:.1f}% of declarations\n"
        f"  median final error     {s['median_translation_error']:.3f} units, "
        f"{s['median_rotation_error_deg']:.3f} deg\n"
    )


def main(args: argparse.Namespace) -> int:
    from ..meshes import MeshLoadError

    try:
        get_model(args.object, args.probe_radius)
    except MeshLoadError as e:
        print(f"touchreg simulate: {e}", file=sys.stderr)
        return 2
    if args.method not in METHODS:
        print(f"touchreg simulate: unknown method {args.method!r}; choose from {', '.join(METHODS)}",
              file=sys.stderr)
        return 2
    exp = Experiment(args.object, args.mode, args.method, settings_from_args(args), args.probe_radius)
    seeds = trial_seeds(args.seed, args.trials)
    t0 = time.perf_counter()
    workers = min(args.workers, args.trials)
    trials = run_trials([(exp, s) for s in seeds], workers, f"{args.object}/{args.mode}/{args.method}",
                        progress=not args.quiet)
    wall = time.perf_counter() - t0
    summary = summarize(trials, args.max_contacts)
    summary.update(object=args.object, mode=args.mode, method=args.method, seconds=wall)
    print_summary(summary, f"touchreg simulate --object {args.object} --mode {args.mode} --method {args.method}"
                           f" ({wall:.1f} s)")
    if args.trials == 1 or not args.quiet:
        _print_registration(trials[-1])
    if args.json:
        meta = {"command": " ".join(sys.argv), "settings": exp.settings.config.to_dict(),
                "tol_translation": args.tol_translation, "tol_rotation_deg": args.tol_rotation,
                "max_contacts": args.max_contacts, "seed": args.seed, "workers": workers}
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"trials": trials, "summary": summary, "meta": meta}, indent=1))
        print(f"wrote {args.json}")
    return 0


def _print_registration(rec: dict) -> None:
    n = rec["n_contacts"]
    print(f"  last trial: {n} contacts, final error {rec['final_translation_error']:.3f} units / "
          f"{rec['final_rotation_error_deg']:.3f} deg, "
          f"{'declared converged at ' + str(rec['measurements_declared']) if rec['declared'] else 'not declared'}")
