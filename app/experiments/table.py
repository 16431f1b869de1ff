"""``touchreg table``: the paper's Table I (contacts to convergence per object, mode and method).

Every (object, mode, method, seed) trial is one job of :func:`touchreg.app.experiments.simulate.run_trials`, all in
one process pool behind one progress bar. Every cell uses the same trial seeds (the same hidden poses
and priors), so differences between methods are paired.

Outputs in ``--out DIR``:

* ``table1.md``: per mode, the paper-shaped grid (ours, the paper's number in brackets) and a detail
  table with the declared-convergence count, success and false-convergence rates;
* ``table1.csv`` and ``table1.json``: one row per cell, the keys of ``simulation.summarize`` plus
  ``object, mode, method, seconds`` (summed trial time of the cell);
* ``table1_trials.json``: ``{"meta": ..., "trials": [every trial record]}`` (the per-contact error
  curves that ``touchreg figure fig6`` draws).

The paper-comparable count is ``measurements_to_truth`` (DESIGN.md 2.6): contacts, the first included,
until the estimate's true errors are first within the tolerances; a trial that never gets there within
``--max-contacts`` counts as the cap.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

from ...core.filter import ParticleSchedule
from ...core.simulation import summarize
from ..catalogue import METHODS, get_model
from .simulate import Experiment, default_workers, run_trials, settings_from_args, trial_seeds

# Paper Table I a (automatic) and b (human-guided), simulations, N = 100: (mean, s.e.).
PAPER_TABLE1: dict[tuple[str, str], dict[str, tuple[float, float]]] = {
    ("auto", "A"): {"random": (11.5, 0.3), "weight": (8.7, 0.1), "gauss": (8.9, 0.2), "kde": (8.9, 0.2)},
    ("auto", "B"): {"random": (68.6, 5.7), "weight": (33.3, 1.9), "gauss": (54.9, 4.4), "kde": (38.0, 2.7)},
    ("auto", "C"): {"random": (13.5, 0.6), "weight": (8.5, 0.2), "gauss": (8.9, 0.2), "kde": (8.5, 0.2)},
    ("human", "A"): {"random": (12.3, 0.2), "weight": (10.7, 0.2), "gauss": (11.6, 0.2), "kde": (10.4, 0.2)},
    ("human", "B"): {"random": (26.9, 1.2), "weight": (12.5, 0.3), "gauss": (17.2, 0.6), "kde": (11.4, 0.3)},
    ("human", "C"): {"random": (8.9, 0.2), "weight": (7.8, 0.1), "gauss": (8.6, 0.1), "kde": (8.0, 0.1)},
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


def add_parser(sub) -> None:
    p = sub.add_parser("table", help="the paper's Table I: contacts to convergence, paired over methods",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--trials", type=int, default=100, help="trials per cell (paper: 100)")
    p.add_argument("--objects", type=_csv_list, default=["A", "B", "C"], help="comma list (default A,B,C)")
    p.add_argument("--modes", type=_csv_list, default=["auto", "human"], help="comma list of auto,human")
    p.add_argument("--methods", type=_csv_list, default=["random", "weight", "gauss", "kde"],
                   help="comma list (default random,weight,gauss,kde)")
    p.add_argument("--stop", choices=("declared", "truth"), default="declared",
                   help="end a trial at declared convergence (default) or once the truth criterion is met")
    p.add_argument("--workers", type=int, default=default_workers())
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("table1"), help="output directory (default ./table1)")
    p.add_argument("--max-contacts", type=int, default=100)
    p.add_argument("--tol-translation", type=float, default=1.0, help="mesh units")
    p.add_argument("--tol-rotation", type=float, default=1.0, help="degrees")
    p.add_argument("--particles", type=int, default=3200, help="initial particle count J0")
    p.add_argument("--particle-floor", type=int, default=ParticleSchedule().floor,
                   help="smallest particle count as the schedule decreases (default %(default)s)")
    p.add_argument("--selector-option", action="append", default=[], metavar="KEY=VALUE", type=_option,
                   help="an EntropySelector field for every non-random method, e.g. sigma_scale=0.5 (repeatable)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=main)


def build_jobs(objects: list[str], modes: list[str], methods: list[str], settings, trials: int,
               seed: int, options: dict | None = None) -> list[tuple[Experiment, int]]:
    """All (experiment, seed) jobs, seed-major so the progress bar's ETA sees every cell early."""
    seeds = trial_seeds(seed, trials)
    opts = dict(options or {})
    cells = [Experiment(o, mo, me, settings, selector_options={} if me == "random" else opts)
             for o in objects for mo in modes for me in methods]
    return [(exp, s) for s in seeds for exp in cells]


def cell_rows(records: list[dict], objects, modes, methods, max_contacts: int) -> list[dict]:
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
                paper = PAPER_TABLE1.get((mo, o), {}).get(me)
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
    lines.append("")
    lines.append(
        "*Contacts to truth* is the paper-comparable count (contacts, the first included, until the true "
        "errors first fall within the tolerances); the paper's own number is in brackets. *Declared* is the "
        "count at the filter's own 95% stopping rule; *false conv.* the share of declarations whose true "
        "error exceeds a tolerance."
    )
    if meta["stop"] == "truth":
        lines.append("With `--stop truth` trials end at the truth criterion, so few or no declarations are seen.")
    for mode in dict.fromkeys(r["mode"] for r in rows):
        mrows = [r for r in rows if r["mode"] == mode]
        methods = list(dict.fromkeys(r["method"] for r in mrows))
        lines += ["", f"## {MODE_TITLES.get(mode, mode)}", ""]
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
    lines += ["", f"Command: `{meta['command']}`; {meta['wall_seconds']:.0f} s wall on {meta['workers']} workers.", ""]
    return "\n".join(lines)


def write_outputs(out: Path, rows: list[dict], records: list[dict], meta: dict) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "table1.md", out / "table1.csv", out / "table1.json", out / "table1_trials.json"]
    paths[0].write_text(render_markdown(rows, meta))
    with paths[1].open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(ROW_KEYS), extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow(r)
    paths[2].write_text(json.dumps(rows, indent=1))
    paths[3].write_text(json.dumps({"meta": meta, "trials": records}))
    return paths


def main(args: argparse.Namespace) -> int:
    from ..meshes import MeshLoadError

    known = METHODS
    bad = [m for m in args.methods if m not in known]
    if bad:
        print(f"touchreg table: unknown method(s) {', '.join(bad)}; choose from {', '.join(known)}", file=sys.stderr)
        return 2
    bad = [m for m in args.modes if m not in ("auto", "human")]
    if bad:
        print(f"touchreg table: unknown mode(s) {', '.join(bad)}; choose from auto, human", file=sys.stderr)
        return 2
    if args.trials < 1:
        print("touchreg table: --trials must be >= 1", file=sys.stderr)
        return 2
    try:
        for o in args.objects:
            get_model(o)
    except MeshLoadError as e:
        print(f"touchreg table: {e}", file=sys.stderr)
        return 2
    settings = settings_from_args(args)
    options = dict(args.selector_option)
    if options:
        from ...core.selection import EntropySelector

        try:
            EntropySelector(**options)
        except (TypeError, ValueError) as e:
            print(f"touchreg table: bad --selector-option: {e}", file=sys.stderr)
            return 2
    jobs = build_jobs(args.objects, args.modes, args.methods, settings, args.trials, args.seed, options)
    workers = max(1, min(args.workers, len(jobs)))
    t0 = time.perf_counter()
    records = run_trials(jobs, workers, "table", progress=not args.quiet)
    wall = time.perf_counter() - t0
    meta = {
        "command": "touchreg " + " ".join(sys.argv[1:]) if sys.argv and "table" in sys.argv else "touchreg table",
        "objects": args.objects, "modes": args.modes, "methods": args.methods, "trials": args.trials,
        "seed": args.seed, "seeds": trial_seeds(args.seed, args.trials), "stop": args.stop,
        "max_contacts": args.max_contacts, "tol_translation": args.tol_translation,
        "tol_rotation_deg": args.tol_rotation, "workers": workers, "wall_seconds": wall,
        "settings": settings.config.to_dict(), "selector_options": options,
    }
    rows = cell_rows(records, args.objects, args.modes, args.methods, args.max_contacts)
    for p in write_outputs(args.out, rows, records, meta):
        print(p)
    return 0
