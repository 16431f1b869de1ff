"""``touchreg table``: the paper's Table I (contacts to convergence per object, mode and method).

Every (object, mode, method, seed) trial is one job of :func:`touchreg.app.experiments.simulate.run_trials`, all in
one process pool (or on one Dask cluster) behind one progress bar. Every cell uses the same trial seeds
(the same hidden poses and priors), so differences between methods are paired.

Outputs in ``--out DIR``:

* ``table1.md``: per mode, the paper-shaped grid (ours, the paper's number in brackets) and a detail
  table with the declared-convergence count, success and false-convergence rates;
* ``table1.csv`` and ``table1.json``: one row per cell, the keys of ``simulation.summarize`` plus
  ``object, mode, method, seconds`` (summed trial time of the cell);
* ``table1_trials.json``: ``{"meta": ..., "trials": [every trial record]}`` (the per-contact error
  curves that ``touchreg figure fig6`` draws).
* ``table1_run.json`` (the settings, written before the first trial) and ``table1_trials.jsonl`` (each
  trial as it finishes, one fsync'd line with its cell and seed): ``touchreg table --resume DIR`` after a
  kill or a crash runs only the trials the journal lacks, with the stored settings, and writes the same
  table as an uninterrupted run. A directory that holds a run is not started again.

``--hardware sim`` (paper Table I c) makes every contact through the app's simulated cell instead of a Gaussian
draw: arm, F/T sensor, contact detector, two-speed guarded descents (automatic mode only); ``--hardware fake-ur``
through the UR driver against the fake controller on loopback, in real time (app/experiments/cell.py). The
default ``none`` is the paper's simulation.

``--scheduler tcp://HOST:PORT`` runs the trials on a Dask cluster instead of the local process pool: the
same records trial by trial (a trial is a pure function of its cell and seed, one numba thread per worker
process as locally); a worker that dies mid-trial has its trials re-run on the others.

The paper-comparable count is ``measurements_to_truth`` (docs/design.md, "Stopping rule"): contacts, the first included,
until the estimate's true errors are first within the tolerances; a trial that never gets there within
``--max-contacts`` counts as the cap.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time
from pathlib import Path

from ...core.filter import ParticleSchedule
from ...core.simulation import APPROACHES, summarize
from ..catalogue import METHODS, get_model
from ..meshes import MESH_UNITS
from .cell import HARDWARE
from .simulate import (
    NOISE_BEFORE,
    NOISE_DEFAULTS,
    ClusterError,
    Experiment,
    add_approach_argument,
    add_force_normal_argument,
    add_free_space_argument,
    add_noise_arguments,
    add_scheduler_argument,
    check_scheduler,
    default_workers,
    run_trials,
    settings_from_args,
    trial_fingerprint,
    trial_seeds,
)

# Paper Table I a (automatic) and b (human-guided), simulations, N = 100: (mean, s.e.).
PAPER_TABLE1: dict[tuple[str, str], dict[str, tuple[float, float]]] = {
    ("auto", "A"): {"random": (11.5, 0.3), "weight": (8.7, 0.1), "gauss": (8.9, 0.2), "kde": (8.9, 0.2)},
    ("auto", "B"): {"random": (68.6, 5.7), "weight": (33.3, 1.9), "gauss": (54.9, 4.4), "kde": (38.0, 2.7)},
    ("auto", "C"): {"random": (13.5, 0.6), "weight": (8.5, 0.2), "gauss": (8.9, 0.2), "kde": (8.5, 0.2)},
    ("human", "A"): {"random": (12.3, 0.2), "weight": (10.7, 0.2), "gauss": (11.6, 0.2), "kde": (10.4, 0.2)},
    ("human", "B"): {"random": (26.9, 1.2), "weight": (12.5, 0.3), "gauss": (17.2, 0.6), "kde": (11.4, 0.3)},
    ("human", "C"): {"random": (8.9, 0.2), "weight": (7.8, 0.1), "gauss": (8.6, 0.1), "kde": (8.0, 0.1)},
}
# Paper Table I c: the robot experiment (automatic, an arm and an F/T sensor, coarse then fine approach), N = 30.
PAPER_TABLE1C: dict[str, tuple[float, float]] = {
    "random": (15.2, 0.5), "weight": (12.7, 0.5), "gauss": (12.3, 0.6), "kde": (12.1, 0.3),
}
PAPER_LABELS = {"random": "Random", "weight": "Weight", "gauss": "Single Gauss.", "kde": "Kernel Gauss."}
MODE_TITLES = {
    "auto": "a. Simulations of automatic registration",
    "human": "b. Simulations of human-guided registration",
}

ROW_KEYS = (
    "object", "mode", "method", "trials", "mean_measurements", "se_measurements", "success_rate",
    "mean_measurements_declared", "se_measurements_declared", "declared_rate", "false_convergence_rate",
    "median_translation_error", "median_rotation_error_deg", "mean_seconds_per_trial", "seconds",
    "mean_select_ms", "paper_mean", "paper_se",
)


def _csv_list(text: str) -> list[str]:
    return [s.strip() for s in text.split(",") if s.strip()]


def _option(text: str) -> tuple[str, object]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        return key.strip(), json.loads(value)
    except json.JSONDecodeError:
        return key.strip(), value


# The settings that define a table's trials: stored in the run file, read back by --resume. Their options default
# to SUPPRESS so that main() can tell the ones given on the command line (compared with a resumed run's) from
# these defaults.
SETTING_DEFAULTS: dict[str, object] = {
    "trials": 100, "objects": ["A", "B", "C"], "modes": ["auto", "human"],
    "methods": ["random", "weight", "gauss", "kde"], "stop": "declared", "seed": 0, "max_contacts": 100,
    "tol_translation": 1.0, "tol_rotation": 1.0, "particles": 3200, "particle_floor": ParticleSchedule().floor,
    "selector_options": {},
    "hardware": "none",
    "units": None,
    **NOISE_DEFAULTS,
    "approach": "vertical",
    "free_space": False,
    "force_normal": False,
}
SETTING_FLAGS = {k: "--" + k.replace("_", "-") for k in SETTING_DEFAULTS} | {"selector_options": "--selector-option"}
RUN_FILE = "table1_run.json"  # the settings, written before the first trial
JOURNAL = "table1_trials.jsonl"  # one line per finished trial, appended and fsync'd as each one finishes


def add_parser(sub) -> None:
    p = sub.add_parser("table", help="the paper's Table I: contacts to convergence, paired over methods",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    d, S = SETTING_DEFAULTS, argparse.SUPPRESS
    p.add_argument("--trials", type=int, default=S, help=f"trials per cell (default {d['trials']}, as the paper)")
    p.add_argument("--objects", type=_csv_list, default=S, help="comma list (default A,B,C)")
    p.add_argument("--modes", type=_csv_list, default=S, help="comma list of auto,human (default both)")
    p.add_argument("--methods", type=_csv_list, default=S, help="comma list (default random,weight,gauss,kde)")
    p.add_argument("--stop", choices=("declared", "truth"), default=S,
                   help="end a trial at declared convergence (default) or once the truth criterion is met")
    p.add_argument("--workers", type=int, default=default_workers(), help="local worker processes")
    add_scheduler_argument(p)
    p.add_argument("--seed", type=int, default=S, help="default 0")
    p.add_argument("--out", type=Path, default=None, help="output directory (default ./table1)")
    p.add_argument("--resume", type=Path, default=None, metavar="DIR",
                   help="finish the interrupted run in DIR: its settings, only the trials its journal lacks")
    p.add_argument("--max-contacts", type=int, default=S, help=f"default {d['max_contacts']}")
    p.add_argument("--tol-translation", type=float, default=S, help="mesh units (default 1)")
    p.add_argument("--tol-rotation", type=float, default=S, help="degrees (default 1)")
    p.add_argument("--particles", type=int, default=S, help=f"initial particle count J0 (default {d['particles']})")
    p.add_argument("--particle-floor", type=int, default=S,
                   help=f"smallest particle count as the schedule decreases (default {d['particle_floor']})")
    p.add_argument("--selector-option", dest="selector_options", action="append", default=S, metavar="KEY=VALUE",
                   type=_option,
                   help="an EntropySelector field for every non-random method, e.g. sigma_scale=0.5 (repeatable)")
    p.add_argument("--hardware", choices=HARDWARE, default=S,
                   help="contacts from a Gaussian draw (none, default) or through the simulated cell (sim: arm, F/T "
                        "sensor, detector; paper Table I c) or the UR driver and fake controller (fake-ur); automatic "
                        "mode only")
    p.add_argument("--units", choices=tuple(MESH_UNITS), default=S,
                   help="the unit of the mesh files in --objects (converted to mm; default: taken as mm)")
    add_noise_arguments(p, S)
    add_approach_argument(p, S)
    add_free_space_argument(p, S)
    add_force_normal_argument(p, S)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=main)


def build_jobs(objects: list[str], modes: list[str], methods: list[str], settings, trials: int,
               seed: int, options: dict | None = None, hardware: str = "none",
               units: str | None = None, contact_noise: float = NOISE_DEFAULTS["contact_noise"],
               contact_bias: float = NOISE_DEFAULTS["contact_bias"],
               approach: str = "vertical") -> list[tuple[Experiment, int]]:
    """All (experiment, seed) jobs, seed-major so the progress bar's ETA sees every cell early."""
    seeds = trial_seeds(seed, trials)
    opts = dict(options or {})
    cells = [Experiment(o, mo, me, settings, selector_options={} if me == "random" else opts, hardware=hardware,
                        units=units, contact_noise=contact_noise, contact_bias=contact_bias, approach=approach)
             for o in objects for mo in modes for me in methods]
    return [(exp, s) for s in seeds for exp in cells]


def cell_rows(records: list[dict], objects, modes, methods, max_contacts: int, hardware: str = "none") -> list[dict]:
    rows = []
    for o in objects:
        for mo in modes:
            for me in methods:
                trials = [r for r in records if r["object"] == o and r["mode"] == mo and r["method"] == me]
                if not trials:
                    continue
                row = summarize(trials, max_contacts)
                row.update(object=o, mode=mo, method=me, seconds=float(sum(t["seconds"] for t in trials)))
                row["mean_select_ms"] = float(sum(t["select_ms_mean"] for t in trials) / len(trials))
                # the paper's robot experiment touched its metal part: our demo part is its model
                paper = (PAPER_TABLE1.get((mo, o), {}).get(me) if hardware == "none"
                         else PAPER_TABLE1C.get(me) if o == "demo" else None)
                row["paper_mean"], row["paper_se"] = (paper if paper else (None, None))
                rows.append(row)
    return rows


def _pm(mean, se, digits: int = 1) -> str:
    if mean is None:
        return "—"
    if se is None or se != se:
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} ± {se:.{digits}f}"


def render_markdown(rows: list[dict], meta: dict) -> str:
    lines = ["# Table I — number of contacts required for convergence (mean of N trials ± standard error)", ""]
    lines.append(
        f"N = {meta['trials']} trials per cell, the same seeds (hidden poses, priors) for every method; "
        f"tolerances {meta['tol_translation']:g} units / {meta['tol_rotation_deg']:g}°; cap "
        f"{meta['max_contacts']} contacts (a trial that never meets the truth criterion counts as the cap); "
        f"stop = {meta['stop']}."
    )
    # (a run from before the scaled noise model was the default ran with the fixed one)
    noise = {k: meta.get(k, v) for k, v in NOISE_BEFORE.items()}
    if noise != NOISE_DEFAULTS:
        model = noise["noise_model"]
        if model == "scaled":
            at = f" at {noise['noise_prior_sigma']:g}" if noise["noise_prior_sigma"] else ""
            parts = [f"prior weight {noise['noise_prior_dof']:g} residuals{at}",
                     f"narrowing the posterior at most to {noise['noise_min_ratio']:g}"]
            if not noise["noise_clean_max_ratio"]:
                parts.append("no cap")
            else:
                cap = f"widening it at most to {noise['noise_clean_max_ratio']:g} while the residuals read cleaner"
                if noise["noise_clean_rms_ratio"]:
                    cap += f" and their rms below {noise['noise_clean_rms_ratio']:g} of the filter's noise"
                parts.append(cap)
            model += f" ({', '.join(parts)})"
        lines.append("")
        lines.append(f"Simulated contact noise {noise['contact_noise']:g}, bias {noise['contact_bias']:g} along the "
                     f"approach; model feature noise {noise['model_noise']:g}, noise model {model}.")
    lines.append("")
    lines.append(
        "*Contacts to truth* is the paper-comparable count (contacts, the first included, until the true "
        "errors first fall within the tolerances); the paper's own number is in brackets. *Declared* is the "
        "count at the filter's own 95% stopping rule; *false conv.* the share of declarations whose true "
        "error exceeds a tolerance."
    )
    if meta["stop"] == "truth":
        lines.append("With `--stop truth` trials end at the truth criterion, so few or no declarations are seen.")
    if meta.get("free_space"):
        lines += ["", "The filter weighs the particles by the free paths of the automatic approaches and the missed "
                      "guarded moves (--free-space; docs/design.md, Estimator: free space)."]
    if meta.get("force_normal"):
        lines += ["", "The filter weighs the particles by each contact's measured force direction (--force-normal; "
                      "docs/design.md, Estimator: force normal)."]
    if meta.get("approach", "vertical") != "vertical":
        lines += ["", f"Automatic touches approach along the inward surface normal (--approach {meta['approach']}; "
                      "the paper's are vertical descents)."]
    hardware = meta.get("hardware", "none")
    for mode in dict.fromkeys(r["mode"] for r in rows):
        mrows = [r for r in rows if r["mode"] == mode]
        methods = list(dict.fromkeys(r["method"] for r in mrows))
        title = MODE_TITLES.get(mode, mode) if hardware == "none" else (
            f"c. Automatic registration through the cell (--hardware {hardware}); in brackets the paper's robot "
            "experiment (N = 30)")
        lines += ["", f"## {title}", ""]
        lines.append("| Object | " + " | ".join(PAPER_LABELS.get(m, m) for m in methods) + " |")
        lines.append("| :---: |" + " :---: |" * len(methods))
        for obj in dict.fromkeys(r["object"] for r in mrows):
            cells = []
            for m in methods:
                r = next((x for x in mrows if x["object"] == obj and x["method"] == m), None)
                if r is None:
                    cells.append("")
                    continue
                paper = "" if r["paper_mean"] is None else f" [{_pm(r['paper_mean'], r['paper_se'])}]"
                cells.append(f"{_pm(r['mean_measurements'], r['se_measurements'])}{paper}")
            lines.append(f"| {obj} | " + " | ".join(cells) + " |")
        lines += ["", "| Object | Method | contacts to truth | paper | declared at | success | declared | "
                      "false conv. | median error (units / °) | select ms |",
                  "| :--- | :--- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
        for r in mrows:
            lines.append(
                f"| {r['object']} | {r['method']} | {_pm(r['mean_measurements'], r['se_measurements'])} | "
                f"{_pm(r['paper_mean'], r['paper_se'])} | "
                f"{_pm(r['mean_measurements_declared'], r['se_measurements_declared'])} | "
                f"{100 * r['success_rate']:.0f}% | {100 * r['declared_rate']:.0f}% | "
                f"{100 * r['false_convergence_rate']:.1f}% | "
                f"{r['median_translation_error']:.2f} / {r['median_rotation_error_deg']:.2f} | "
                f"{r['mean_select_ms']:.0f} |"
            )
    if hardware != "none":
        lines += _chain_lines(rows, meta.get("records", []))
    where = f"the Dask cluster at {meta['scheduler']}" if meta.get("scheduler") else f"{meta['workers']} workers"
    lines += ["", f"Command: `{meta['command']}`; {meta['wall_seconds']:.0f} s wall on {where}.", ""]
    return "\n".join(lines)


def _chain_lines(rows: list[dict], records: list[dict]) -> list[str]:
    """Per cell: where the chain's contacts lay (true signed distance, negative = inside), as reported and as the
    filter got them, and the guarded moves that found no contact."""
    import numpy as np

    lines = ["", "Contacts through the chain: true signed distance to the surface (mean ± sd, negative = inside the "
             "part) of the reported tip and of the compensated contact the filter got (app/experiments/cell.py).", "",
             "| Object | Method | contacts | reported | compensated | guarded moves without contact |",
             "| :--- | :--- | ---: | ---: | ---: | :--- |"]
    for r in rows:
        trials = [t for t in records if (t["object"], t["mode"], t["method"]) == (r["object"], r["mode"], r["method"])]
        raw = np.concatenate([t.get("contact_depth_raw", []) for t in trials] or [np.zeros(0)])
        comp = np.concatenate([t.get("contact_depth", []) for t in trials] or [np.zeros(0)])
        fails: dict[str, int] = {}
        for t in trials:
            for k, v in t.get("guarded_failures", {}).items():
                fails[k] = fails.get(k, 0) + v
        if not len(raw):
            continue
        lines.append(f"| {r['object']} | {r['method']} | {len(raw)} | {raw.mean():.3f} ± {raw.std():.3f} | "
                     f"{comp.mean():.3f} ± {comp.std():.3f} | "
                     f"{', '.join(f'{k} {v}' for k, v in sorted(fails.items())) or 'none'} |")
    return lines


def write_outputs(out: Path, rows: list[dict], records: list[dict], meta: dict) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "table1.md", out / "table1.csv", out / "table1.json", out / "table1_trials.json"]
    paths[0].write_text(render_markdown(rows, {**meta, "records": records}))
    with paths[1].open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(ROW_KEYS), extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow(r)
    paths[2].write_text(json.dumps(rows, indent=1))
    paths[3].write_text(json.dumps({"meta": meta, "trials": records}))
    return paths


class RunDirError(ValueError):
    """An output directory that cannot be started or resumed as asked (the message says why)."""


def _trial_key(exp: Experiment, seed: int) -> tuple:
    return (exp.object, exp.mode, exp.method, int(seed))


class TrialJournal:
    """``table1_trials.jsonl``: one JSON line per finished trial, ``{"cell": [object, mode, method], "seed": s,
    "trial": record}``, written in one call and fsync'd before the next trial is recorded, so a kill loses at
    most the line being written. A torn last line (no newline, or not JSON) is cut off on load and its trial
    runs again; a bad line anywhere else is an error (nothing is changed). An exclusive lock keeps two runs from
    writing one directory."""

    def __init__(self, path: Path):
        self.path = path
        self._f = None

    def open(self) -> None:
        import fcntl

        self._f = self.path.open("ab")
        try:
            fcntl.flock(self._f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self.close()
            raise RunDirError(f"another touchreg table is writing {self.path.parent}") from None

    def load(self) -> tuple[dict[tuple, dict], int]:
        """The finished trials by (object, mode, method, seed), and the length of a torn last line (cut off)."""
        data = self.path.read_bytes()
        done: dict[tuple, dict] = {}
        pos = 0
        for n, line in enumerate(data.splitlines(keepends=True), 1):
            try:
                entry = json.loads(line)
                key = (*entry["cell"], int(entry["seed"]))
                trial = entry["trial"]
                ok = line.endswith(b"\n") and len(key) == 4 and isinstance(trial, dict)
            except (ValueError, KeyError, TypeError):
                ok = False
            if not ok:
                if pos + len(line) == len(data):  # the last line: the run was killed while writing it
                    os.truncate(self.path, pos)
                    os.fsync(self._f.fileno())
                    return done, len(line)
                raise RunDirError(f"{self.path}: line {n} is not a trial record (and not the last line, so not a "
                                  "write cut short by a kill); repair or remove it, then resume")
            done.setdefault(key, trial)
            pos += len(line)
        return done, 0

    def append(self, key: tuple, trial: dict) -> None:
        line = json.dumps({"cell": list(key[:3]), "seed": key[3], "trial": trial}) + "\n"
        self._f.write(line.encode())
        self._f.flush()
        os.fsync(self._f.fileno())

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_run_file(out: Path, settings: dict, command: str, fingerprint: str) -> None:
    """The run's settings, written (atomically, durably) before its first trial so --resume can read them back."""
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / (RUN_FILE + ".tmp")
    with tmp.open("w") as f:
        json.dump({"format": 1, "settings": settings, "command": command, "fingerprint": fingerprint}, f, indent=1)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, out / RUN_FILE)
    _fsync_dir(out)


def read_run_file(out: Path) -> dict:
    path = out / RUN_FILE
    if not path.exists():
        raise RunDirError(f"{out} holds no {RUN_FILE}: not a touchreg table run to resume")
    try:
        run = json.loads(path.read_text())
        # a run started before a setting existed ran with its default (hardware, units and the noise came later)
        later = {"hardware": "none", "units": None, **NOISE_BEFORE, "approach": "vertical", "free_space": False,
                 "force_normal": False}
        missing = set(SETTING_DEFAULTS) - set(run["settings"])
        if run.get("format") != 1 or set(run["settings"]) - set(SETTING_DEFAULTS) or missing - set(later):
            raise ValueError("unknown format")
        run["settings"].update({k: later[k] for k in missing})
    except (ValueError, KeyError, TypeError) as e:
        raise RunDirError(f"{path}: not a table run file ({e})") from None
    return run


def _normalize(settings: dict) -> dict:
    """JSON-shaped settings (as stored), duplicates dropped from the lists, so given and stored compare."""
    s = dict(settings)
    for k in ("objects", "modes", "methods"):
        if k in s:
            s[k] = list(dict.fromkeys(s[k]))
    if "selector_options" in s:
        s["selector_options"] = dict(s["selector_options"])
    return json.loads(json.dumps(s))


def _given_settings(args: argparse.Namespace) -> dict:
    return _normalize({k: getattr(args, k) for k in SETTING_DEFAULTS if hasattr(args, k)})


def _show(value) -> str:
    if isinstance(value, list):
        return ",".join(map(str, value))
    if isinstance(value, dict):
        return " ".join(f"{k}={json.dumps(v)}" for k, v in value.items()) or "(none)"
    return str(value)


def _invalid(s: dict) -> str | None:
    """Why these settings cannot make a table (None: they can)."""
    from ..meshes import MeshLoadError

    known = METHODS
    bad = [m for m in s["methods"] if m not in known]
    if bad:
        return f"unknown method(s) {', '.join(bad)}; choose from {', '.join(known)}"
    bad = [m for m in s["modes"] if m not in ("auto", "human")]
    if bad:
        return f"unknown mode(s) {', '.join(bad)}; choose from auto, human"
    if s["trials"] < 1:
        return "--trials must be >= 1"
    if s["hardware"] != "none" and s["modes"] != ["auto"]:
        return f"--hardware {s['hardware']} runs the automatic mode only: give --modes auto"
    if s["hardware"] != "none" and (s["contact_noise"], s["contact_bias"]) != (
            NOISE_DEFAULTS["contact_noise"], NOISE_DEFAULTS["contact_bias"]):
        return (f"with --hardware {s['hardware']} the contact error comes out of the cell; --contact-noise and "
                "--contact-bias set the Gaussian draw only (--hardware none)")
    if s["approach"] not in APPROACHES:
        return f"unknown approach {s['approach']!r}; choose from {', '.join(APPROACHES)}"
    try:
        for o in s["objects"]:
            get_model(o, units=s["units"])
    except MeshLoadError as e:
        return str(e)
    if s["selector_options"]:
        from ...core.selection import EntropySelector

        try:
            EntropySelector(**s["selector_options"])
        except (TypeError, ValueError) as e:
            return f"bad --selector-option: {e}"
    return None


def _settings(args: argparse.Namespace) -> tuple[Path, dict, str, bool]:
    """(output dir, settings, command, resuming): a new run's from the command line over the defaults; a resumed
    run's from its run file, refusing command-line settings that differ from them."""
    given = _given_settings(args)
    if args.resume is None:
        out = args.out if args.out is not None else Path("table1")
        if (out / RUN_FILE).exists() or (out / JOURNAL).exists():
            raise RunDirError(f"{out} already holds a table run; finish it with --resume {out}, "
                              "or choose another --out")
        command = "touchreg " + " ".join(sys.argv[1:]) if sys.argv and "table" in sys.argv else "touchreg table"
        return out, {**_normalize(SETTING_DEFAULTS), **given}, command, False
    out = args.resume
    if args.out is not None and args.out.resolve() != out.resolve():
        raise RunDirError(f"--out {args.out} and --resume {out} name different directories")
    run = read_run_file(out)
    stored = run["settings"]  # (a run from before a setting existed: what it ran with, read_run_file)
    differ = [f"{SETTING_FLAGS[k]} {_show(v)} (the run has {_show(stored[k])})"
              for k, v in given.items() if v != stored[k]]
    if differ:
        raise RunDirError(f"{out} was started with other settings: {'; '.join(differ)}. Resume without them, "
                          "or start a new run with another --out")
    if run.get("fingerprint") != trial_fingerprint():
        print(f"touchreg table: warning: the code or numeric libraries changed since {out} was started; its "
              "finished trials are kept as they are", file=sys.stderr)
    return out, stored, run["command"], True


def main(args: argparse.Namespace) -> int:
    try:
        out, s, command, resuming = _settings(args)
    except RunDirError as e:
        print(f"touchreg table: {e}", file=sys.stderr)
        return 2
    problem = _invalid(s)
    if problem:
        print(f"touchreg table: {problem}", file=sys.stderr)
        return 2
    if args.scheduler:
        try:
            check_scheduler(args.scheduler)
        except ClusterError as e:
            print(f"touchreg table: {e}", file=sys.stderr)
            return 2
    settings = settings_from_args(argparse.Namespace(**s))
    jobs = build_jobs(s["objects"], s["modes"], s["methods"], settings, s["trials"], s["seed"],
                      s["selector_options"], s["hardware"], s["units"], s["contact_noise"], s["contact_bias"],
                      s["approach"])
    keys = [_trial_key(exp, seed) for exp, seed in jobs]
    if not resuming:
        write_run_file(out, s, command, trial_fingerprint())
    journal = TrialJournal(out / JOURNAL)
    workers = max(1, min(args.workers, len(jobs)))
    t0 = time.perf_counter()
    try:
        journal.open()
        done, torn = journal.load()
        if set(done) - set(keys):
            raise RunDirError(f"{journal.path} holds trials that are not in this run's settings")
        missing = [i for i, k in enumerate(keys) if k not in done]
        if resuming:
            print(f"touchreg table: resuming {out}: {len(jobs) - len(missing)} of {len(jobs)} trials done"
                  f"{f' (cut off a torn last line, {torn} bytes)' if torn else ''}, {len(missing)} to run",
                  file=sys.stderr)
        new = run_trials([jobs[i] for i in missing], workers, "table", progress=not args.quiet,
                         scheduler=args.scheduler, on_result=lambda j, rec: journal.append(keys[missing[j]], rec),
                         done=len(jobs) - len(missing))
    except (RunDirError, ClusterError) as e:
        cluster = isinstance(e, ClusterError)
        kept = f" ({out} keeps the finished trials: continue with --resume {out})" if cluster else ""
        print(f"touchreg table: {e}{kept}", file=sys.stderr)
        return 2
    finally:
        journal.close()
    wall = time.perf_counter() - t0
    done.update(zip((keys[i] for i in missing), new, strict=True))
    records = [done[k] for k in keys]
    meta = {
        "command": command,
        "objects": s["objects"], "modes": s["modes"], "methods": s["methods"], "trials": s["trials"],
        "seed": s["seed"], "seeds": trial_seeds(s["seed"], s["trials"]), "stop": s["stop"],
        "max_contacts": s["max_contacts"], "tol_translation": s["tol_translation"],
        "tol_rotation_deg": s["tol_rotation"], "workers": workers, "scheduler": args.scheduler,
        "wall_seconds": wall, "settings": settings.config.to_dict(), "selector_options": s["selector_options"],
        "hardware": s["hardware"], "units": s["units"],
        **{k: s[k] for k in NOISE_DEFAULTS}, "approach": s["approach"], "free_space": s["free_space"],
        "force_normal": s["force_normal"],
    }
    rows = cell_rows(records, s["objects"], s["modes"], s["methods"], s["max_contacts"], s["hardware"])
    for p in write_outputs(out, rows, records, meta):
        print(p)
    return 0
