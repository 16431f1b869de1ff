"""``touchreg simulate``: Monte-Carlo registration trials on a simulated object (paper Sec. V-A)."""

from __future__ import annotations

import argparse
import hashlib
import json
import multiprocessing
import os
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ...core.filter import FilterConfig, MeasurementModel, ParticleSchedule
from ...core.noise import RESIDUAL_NOISE_PRIOR_DOF, NoiseGrid
from ...core.simulation import APPROACHES, TrialSettings, run_trial, summarize
from ..catalogue import APPROACH_STANDOFF, METHODS, add_units_argument, get_model, get_scenario, make_selector


@dataclass(frozen=True)
class Experiment:
    """One cell of a table: object x mode x method, with the settings every trial shares."""

    object: str
    mode: str
    method: str = "random"
    settings: TrialSettings = field(default_factory=TrialSettings)
    probe_radius: float = 0.0
    selector_options: dict = field(default_factory=dict)
    hardware: str = "none"  # how contacts are made: a Gaussian draw, or through a cell (app/experiments/cell.py)
    units: str | None = None  # the mesh file's unit (--units); models are in mm
    contact_noise: float = 0.1  # the simulated contacts' isotropic noise (std, mesh units)
    contact_bias: float = 0.0  # their constant offset along the approach
    approach: str = "vertical"  # automatic touches: vertical descents (the paper) or along the surface normal


_MODELS: dict = {}


def run_one(exp: Experiment, seed: int) -> dict:
    model = get_model(exp.object, exp.probe_radius, exp.units)
    # (a cell's normal approaches start where the app's do: inside the rig's workspace)
    standoff = None if exp.hardware == "none" or exp.approach == "vertical" else APPROACH_STANDOFF * model.scale
    scenario = get_scenario(exp.object, model, exp.mode, exp.approach, standoff)
    selector = make_selector(exp.method, exp.selector_options)
    if exp.hardware == "none":
        if (scenario.noise, scenario.bias) != (exp.contact_noise, exp.contact_bias):
            scenario = replace(scenario, noise=exp.contact_noise, bias=exp.contact_bias)
        record = run_trial(model, scenario, selector, exp.settings, seed)
    else:  # the contact error comes out of the cell's chain (--contact-noise/--contact-bias are refused)
        from .cell import CellTrial

        cell = CellTrial(exp.hardware, seed)
        try:
            record = run_trial(model, scenario, selector, exp.settings, seed, world_factory=cell.draw)
        finally:
            cell.close()
        record.update(cell.extra())
    record["object"] = exp.object
    return record


def _one_thread() -> None:
    """One numba thread (and one BLAS thread) for the trial in this thread: parallelism comes from the worker
    processes, and the same thread count as every other worker keeps the trial a pure function of its seed."""
    import numba

    numba.set_num_threads(1)  # numba's setting is per calling thread


def _init_worker(parent_pid: int | None = None) -> None:
    _one_thread()  # BLAS: OPENBLAS_NUM_THREADS=1 is inherited from the parent (touchreg.app.cli)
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


class ClusterError(RuntimeError):
    """The Dask cluster cannot run the trials (unreachable, missing package, workers with other code)."""


_FINGERPRINT: list[str] = []


def _trial_modules() -> list[str]:
    """The app modules a trial runs through besides touchreg.core: mesh loading, this runner, and wherever the
    model, scenario and selector factories live."""
    names = ["touchreg.app.meshes", __name__] + [f.__module__ for f in (get_model, get_scenario, make_selector)]
    names += ["touchreg.app.experiments.cell", "touchreg.app.rig", "touchreg.app.operator"]  # --hardware trials
    return list(dict.fromkeys(names))


def trial_fingerprint() -> str:
    """A hash of everything a trial's result depends on besides (experiment, seed): the estimator's code, the
    shipped meshes, the modules that build models and scenarios, and the numeric libraries' versions. A
    worker whose fingerprint differs from the client's would return different trials."""
    if _FINGERPRINT:
        return _FINGERPRINT[0]
    import importlib
    import importlib.metadata as md

    from ... import core, hardware, static

    h = hashlib.sha256()
    files = [f for pkg in (core, hardware, static) for f in sorted(Path(pkg.__file__).parent.iterdir())
             if f.suffix in (".py", ".stl", ".json")]
    files += [Path(importlib.import_module(m).__file__) for m in _trial_modules()]
    for f in files:
        h.update(f.name.encode() + b"\0" + f.read_bytes())
    for dist in ("numpy", "scipy", "numba", "trimesh"):
        h.update(f"{dist}=={md.version(dist)}".encode())
    _FINGERPRINT.append(h.hexdigest()[:16])
    return _FINGERPRINT[0]


def cluster_trial(exp: Experiment, seed: int, fingerprint: str) -> dict:
    """The Dask task: one trial, a pure function of (experiment, seed) — no side effects, so a task re-run after
    its worker died (or run twice) returns the same record."""
    mine = trial_fingerprint()
    if mine != fingerprint:
        raise ClusterError(f"a worker runs other touchreg code or numeric libraries (fingerprint {mine}, "
                           f"the client's {fingerprint}): install the same touchreg checkout on every worker")
    _one_thread()
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1):  # BLAS as in the local workers (the nanny sets OPENBLAS_NUM_THREADS=1 too)
        return run_one(exp, seed)


def check_scheduler(address: str) -> None:
    """A clear ClusterError now for a bad or unreachable address or a missing distributed package."""
    try:
        from distributed.comm import parse_address
    except ImportError as e:  # pragma: no cover - the test extra installs it
        raise ClusterError("--scheduler needs dask's distributed package: pip install 'touchreg[cluster]'") from e
    from distributed.comm.addressing import parse_host_port

    try:
        scheme, loc = parse_address(address)
        host, port = parse_host_port(loc)
    except ValueError as e:
        raise ClusterError(f"bad --scheduler address {address!r} ({e}); expected tcp://HOST:PORT") from None
    if scheme == "tcp":  # a plain probe first: a clear error at once rather than a client retrying for 30 s
        try:
            socket.create_connection((host, port), timeout=10).close()
        except OSError as e:
            raise ClusterError(f"cannot reach the Dask scheduler at {address}: {e}") from None


def _connect(address: str):
    check_scheduler(address)
    from distributed import Client

    try:
        return Client(address, timeout="30s", set_as_default=False)
    except (OSError, TimeoutError, ValueError) as e:
        raise ClusterError(f"cannot reach the Dask scheduler at {address}: {e}") from e


def _task_key(exp: Experiment, seed: int, fingerprint: str) -> str:
    from dask.base import tokenize

    # Deterministic: the same trial submitted twice (two clients, a re-run) is one task and one result.
    return f"trial-{Path(exp.object).name}-{exp.mode}-{exp.method}-{seed}-{tokenize(exp, seed, fingerprint)}"


def _cluster_results(jobs: list[tuple[Experiment, int]], address: str):
    """Yield (job index, record) as the cluster finishes trials. A worker that dies mid-trial: the scheduler
    re-runs its trials on the other workers; an exception inside a trial is retried twice (memory, a flaky mount),
    then stops the run. An interrupt cancels every pending trial."""
    from distributed import as_completed
    from distributed.client import FutureCancelledError
    from distributed.scheduler import KilledWorker

    client = _connect(address)
    fingerprint = trial_fingerprint()
    futures = []
    try:
        workers = client.scheduler_info().get("workers", {})
        if not workers:
            print(f"touchreg: no workers at {address} yet; the trials wait for them", file=sys.stderr)
        for addr, w in workers.items():
            if w.get("nthreads", 1) > 1:
                print(f"touchreg: worker {addr} runs {w['nthreads']} threads; start workers with --nthreads 1 "
                      "(one trial per process, as the local pool)", file=sys.stderr)
        index: dict[str, list[int]] = {}
        for i, (exp, seed) in enumerate(jobs):
            key = _task_key(exp, seed, fingerprint)
            if key not in index:
                futures.append(client.submit(cluster_trial, exp, seed, fingerprint, key=key, retries=2))
            index.setdefault(key, []).append(i)
        for fut in as_completed(futures, loop=client.loop):
            try:
                rec = fut.result()
            except KilledWorker as e:
                raise ClusterError(f"a trial was on {e.args[1] if len(e.args) > 1 else 'several'} workers that "
                                   f"died; giving up on it ({fut.key})") from e
            except FutureCancelledError as e:
                raise ClusterError(f"the scheduler at {address} cancelled trial {fut.key}") from e
            for i in index[fut.key]:
                yield i, rec
    except BaseException:
        client.cancel(futures, force=True)
        raise
    finally:
        client.close()


def _pool_results(jobs: list[tuple[Experiment, int]], workers: int):
    """Yield (job index, record) as trials finish: in this process for one worker, else in a process pool."""
    if workers <= 1:
        for i, (exp, seed) in enumerate(jobs):
            yield i, run_one(exp, seed)
        return
    # spawn, not fork: numba's OpenMP threading layer is not fork-safe once the parent has run a parallel kernel.
    ctx = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(max_workers=workers, initializer=_init_worker, initargs=(os.getpid(),),
                               mp_context=ctx)
    try:
        futs = {pool.submit(run_one, exp, seed): i for i, (exp, seed) in enumerate(jobs)}
        for fut in as_completed(futs):
            yield futs[fut], fut.result()
    except BaseException:  # interrupt, kill or a failed trial: stop now rather than finish the queue
        _stop_pool(pool)
        raise
    pool.shutdown()


def run_trials(
    jobs: list[tuple[Experiment, int]], workers: int = 1, label: str = "trials", progress: bool = True,
    scheduler: str | None = None, on_result: Callable[[int, dict], None] | None = None, done: int = 0,
) -> list[dict]:
    """Run (experiment, seed) jobs — on the Dask cluster at ``scheduler``, else in ``workers`` local processes —
    and return the records in job order. ``on_result(index, record)`` is called as each trial finishes (in this
    thread); ``done`` trials finished earlier count on the progress bar."""
    from tqdm import tqdm

    results: list[dict | None] = [None] * len(jobs)
    # SIGTERM (kill, a CI timeout) unwinds like Ctrl-C, so pending trials are cancelled and workers stopped.
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _raise_exit) if main_thread else None
    stream = _cluster_results(jobs, scheduler) if scheduler else _pool_results(jobs, workers)
    bar = tqdm(total=len(jobs) + done, initial=done, desc=label, disable=not progress, file=sys.stderr,
               dynamic_ncols=True, smoothing=0.05)
    try:
        for i, rec in stream:
            results[i] = rec
            if on_result is not None:
                on_result(i, rec)
            bar.set_postfix_str(_suffix(rec), refresh=False)
            bar.update()
    finally:
        stream.close()  # an interrupt here runs the generator's cleanup (cancel, stop the workers) now
        bar.close()
        if main_thread:
            signal.signal(signal.SIGTERM, previous)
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
    add_units_argument(p)
    p.add_argument("--hardware", choices=("none", "sim", "fake-ur"), default="none",
                   help="contacts from a Gaussian draw (none) or through the simulated cell or the UR driver and "
                        "its fake (touchreg table --help); automatic mode only")
    add_noise_arguments(p)
    add_approach_argument(p)
    add_free_space_argument(p)
    add_force_normal_argument(p)
    p.add_argument("--workers", type=int, default=default_workers(), help="local worker processes")
    add_scheduler_argument(p)
    p.add_argument("--json", type=Path, default=None, help="write trials and summary to this file")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=main)


NOISE_DEFAULTS = {"contact_noise": 0.1, "model_noise": MeasurementModel().sigma_f, "contact_bias": 0.0,
                  "noise_model": "scaled", "noise_prior_dof": RESIDUAL_NOISE_PRIOR_DOF, "noise_prior_sigma": 0.0,
                  "noise_min_ratio": FilterConfig().residual_noise_min_ratio,
                  "noise_clean_max_ratio": FilterConfig().residual_noise_clean_max_ratio,
                  "noise_clean_rms_ratio": FilterConfig().residual_noise_clean_rms_ratio}
# ... and what a run made before a setting existed ran with (a table run's file, a session's log)
NOISE_BEFORE = {**NOISE_DEFAULTS, "noise_model": "fixed", "noise_min_ratio": 0.0, "noise_clean_max_ratio": 0.0,
                "noise_clean_rms_ratio": 0.0}
NOISE_MODELS = ("fixed", "learned", "scaled")


def _non_negative(text: str) -> float:
    value = float(text)
    if not (value >= 0.0 and np.isfinite(value)):
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text!r}")
    return value


def _fraction(text: str) -> float:
    value = float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {text!r}")
    return value


def _positive(text: str) -> float:
    value = float(text)
    if not (value > 0.0 and np.isfinite(value)):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return value


def add_noise_arguments(p, default=None) -> None:
    """The simulated contacts' noise and bias and the filter's noise model (``default``: the value every option
    gets, e.g. argparse.SUPPRESS; None: ``NOISE_DEFAULTS``)."""
    d = NOISE_DEFAULTS

    def dflt(key):
        return d[key] if default is None else default

    p.add_argument("--contact-noise", type=_non_negative, default=dflt("contact_noise"), metavar="S",
                   help=f"std of the simulated contacts' isotropic noise (default {d['contact_noise']})")
    p.add_argument("--contact-bias", type=float, default=dflt("contact_bias"), metavar="B",
                   help="constant offset of every simulated contact along its approach, as a detector with latency "
                        f"gives (default {d['contact_bias']})")
    p.add_argument("--model-noise", type=_non_negative, default=dflt("model_noise"), metavar="S",
                   help=f"the filter's feature noise sigma_f (default {d['model_noise']}; the contact noise "
                        f"sigma_z {MeasurementModel().sigma_z} is added in quadrature)")
    p.add_argument("--noise-model", choices=NOISE_MODELS, default=dflt("noise_model"),
                   help="fixed: the model noise as given; learned: noise-scale hypotheses weighted by the contacts; "
                        "scaled: the fixed model's filter, its stopping rule with the noise its residuals show "
                        f"(docs/design.md, Estimator and Stopping rule; default {d['noise_model']})")
    p.add_argument("--noise-prior-dof", type=_positive, default=dflt("noise_prior_dof"), metavar="NU",
                   help="with --noise-model scaled: the weight, in residuals, of the model noise as the prior on the "
                        f"contacts' noise (default {d['noise_prior_dof']:g}; a cell's pooled residuals: their "
                        "degrees of freedom, `touchreg cell-noise`)")
    p.add_argument("--noise-min-ratio", type=_fraction, default=dflt("noise_min_ratio"), metavar="R",
                   help="with --noise-model scaled: the least factor by which the stopping rule narrows the filter's "
                        f"posterior (default {d['noise_min_ratio']:g}; 0: none; docs/results/noise.md)")
    p.add_argument("--noise-clean-max-ratio", type=_non_negative, default=dflt("noise_clean_max_ratio"), metavar="R",
                   help="with --noise-model scaled: the most the stopping rule widens the filter's posterior by while "
                        f"the residuals read cleaner than the filter's noise (default {d['noise_clean_max_ratio']:g}; "
                        "0: no cap; docs/results/noise.md)")
    p.add_argument("--noise-clean-rms-ratio", type=_non_negative, default=dflt("noise_clean_rms_ratio"), metavar="K",
                   help="with --noise-model scaled: the cap binds only while the residuals' own rms is also below "
                        f"K times the filter's noise (default {d['noise_clean_rms_ratio']:g}; 0: whatever it is; "
                        "docs/results/noise.md)")
    p.add_argument("--noise-prior-sigma", type=_non_negative, default=dflt("noise_prior_sigma"), metavar="S",
                   help="with --noise-model scaled: that prior's noise (total, mesh units; default 0: the model's; a "
                        "cell's pooled noise, `touchreg cell-noise`); the filter keeps the model's noise")


def add_approach_argument(p, default=None) -> None:
    """``--approach``: how automatic touches move into the part (``default``: e.g. argparse.SUPPRESS)."""
    p.add_argument("--approach", choices=APPROACHES, default="vertical" if default is None else default,
                   help="automatic mode: vertical descents (the paper's set-up, default) or along the inward surface "
                        "normal of each candidate point from its accessible side (docs/design.md, Approach)")


def add_free_space_argument(p, default=None) -> None:
    """``--free-space``: weigh the particles by the paths the probe travelled without a contact."""
    p.add_argument("--free-space", action="store_true", default=False if default is None else default,
                   help="free-space evidence: the approach before each automatic contact and every guarded move "
                        "that missed rule out the poses whose part the swept probe crosses (docs/design.md, "
                        "Estimator: free space; off by default)")


def add_force_normal_argument(p, default=None) -> None:
    """``--force-normal``: weigh the particles by the measured contact force directions."""
    p.add_argument("--force-normal", action="store_true", default=False if default is None else default,
                   help="force-normal evidence: each contact's measured force direction (--hardware none: the true "
                        "normal tilted within a friction cone, mu 0.3; a cell: its F/T sensor's peak wrench) rules "
                        "out the poses that put it on a surface facing elsewhere (docs/design.md, Estimator: force "
                        "normal; off by default)")


def add_scheduler_argument(p) -> None:
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT", default=None,
                   help="run the trials on this Dask scheduler's workers (pip install 'touchreg[cluster]'; "
                        "start workers with --nthreads 1) instead of --workers local processes")


def settings_from_args(args) -> TrialSettings:
    config = FilterConfig(measurement=MeasurementModel(sigma_f=args.model_noise),
                          schedule=ParticleSchedule(initial=args.particles,
                                                    floor=min(args.particle_floor, args.particles)),
                          noise=NoiseGrid() if args.noise_model == "learned" else None,
                          residual_noise_dof=(getattr(args, "noise_prior_dof", RESIDUAL_NOISE_PRIOR_DOF)
                                              if args.noise_model == "scaled" else 0.0),
                          residual_noise_sigma=getattr(args, "noise_prior_sigma", 0.0),
                          residual_noise_min_ratio=getattr(args, "noise_min_ratio", NOISE_DEFAULTS["noise_min_ratio"]),
                          residual_noise_clean_max_ratio=getattr(args, "noise_clean_max_ratio",
                                                                 NOISE_DEFAULTS["noise_clean_max_ratio"]),
                          residual_noise_clean_rms_ratio=getattr(args, "noise_clean_rms_ratio",
                                                                 NOISE_DEFAULTS["noise_clean_rms_ratio"]),
                          free_space=bool(getattr(args, "free_space", False)),
                          force_normal=bool(getattr(args, "force_normal", False)))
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
        get_model(args.object, args.probe_radius, args.units)
    except MeshLoadError as e:
        print(f"touchreg simulate: {e}", file=sys.stderr)
        return 2
    if args.method not in METHODS:
        print(f"touchreg simulate: unknown method {args.method!r}; choose from {', '.join(METHODS)}",
              file=sys.stderr)
        return 2
    if args.hardware != "none" and args.mode != "auto":
        print(f"touchreg simulate: --hardware {args.hardware} runs the automatic mode only: give --mode auto",
              file=sys.stderr)
        return 2
    if args.hardware != "none" and (args.contact_noise, args.contact_bias) != (
            NOISE_DEFAULTS["contact_noise"], NOISE_DEFAULTS["contact_bias"]):
        print(f"touchreg simulate: with --hardware {args.hardware} the contact error comes out of the cell; "
              "--contact-noise and --contact-bias set the Gaussian draw only (--hardware none)", file=sys.stderr)
        return 2
    exp = Experiment(args.object, args.mode, args.method, settings_from_args(args), args.probe_radius,
                     hardware=args.hardware, units=args.units, contact_noise=args.contact_noise,
                     contact_bias=args.contact_bias, approach=args.approach)
    seeds = trial_seeds(args.seed, args.trials)
    t0 = time.perf_counter()
    workers = min(args.workers, args.trials)
    try:
        trials = run_trials([(exp, s) for s in seeds], workers, f"{args.object}/{args.mode}/{args.method}",
                            progress=not args.quiet, scheduler=args.scheduler)
    except ClusterError as e:
        print(f"touchreg simulate: {e}", file=sys.stderr)
        return 2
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
                "max_contacts": args.max_contacts, "seed": args.seed, "workers": workers,
                "contact_noise": args.contact_noise, "contact_bias": args.contact_bias,
                "approach": args.approach, "scheduler": args.scheduler}
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"trials": trials, "summary": summary, "meta": meta}, indent=1))
        print(f"wrote {args.json}")
    return 0


def _print_registration(rec: dict) -> None:
    n = rec["n_contacts"]
    print(f"  last trial: {n} contacts, final error {rec['final_translation_error']:.3f} units / "
          f"{rec['final_rotation_error_deg']:.3f} deg, "
          f"{'declared converged at ' + str(rec['measurements_declared']) if rec['declared'] else 'not declared'}")
