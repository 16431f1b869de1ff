"""Calibration under a wrong noise model: contacts at declaration and the share of declarations within tolerance,
per cell of ``touchreg table`` runs made with ``--contact-noise``, ``--contact-bias`` and ``--noise-model``.

Run: .venv/bin/python bench/noise_grid.py RUN [RUN ...]   (each RUN a ``touchreg table --out`` directory, finished or
not: its journal ``table1_trials.jsonl`` is read; or a trial-records file, ``table1_trials.json[.gz]``, or a bundle
of runs)

Prints one markdown row per (object, mode, method, contact noise, bias, model noise, noise model): trials, declared,
contacts at declaration (mean ± s.e.), declarations within tolerance (and the one-sided 95% Clopper-Pearson lower
bound on that share), declared / truth (mean contacts at declaration over mean contacts to truth, on the trials
that met the truth criterion by their declaration), and the noise at declaration (mean over trials): the learned
noise's posterior mean, or the scaled model's working noise. A scaled run from before the rule's floor
(``--noise-min-ratio``) is labelled "floor 0".

``--pool-priors``: one row for the runs that differ only in the rule's prior and the filter's model noise (a cell's
groups, docs/results/noise.md "A cell's prior"), labelled "cell priors" (or "default prior").
"""

from __future__ import annotations

import argparse
import gzip
import json
from pathlib import Path

import numpy as np
from touchreg.app.experiments.simulate import NOISE_DEFAULTS


def _runs(path: Path) -> list[tuple[dict, list[dict]]]:
    """[(settings, trials)] of a table run directory (its journal: finished or not), a trial-records file, or a
    bundle of runs (``{"runs": [{"settings", "trials"}, ...]}``, as docs/results/noise/scaled/cellprior_*)."""
    if path.is_dir():
        settings = json.loads((path / "table1_run.json").read_text())["settings"]
        trials = []
        for line in (path / "table1_trials.jsonl").read_text().splitlines():
            try:
                trials.append(json.loads(line)["trial"])
            except ValueError:  # a torn last line of a running table
                continue
        return [(settings, trials)]
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rt") as f:
        doc = json.load(f)
    if "runs" in doc:
        return [(run["settings"], run["trials"]) for run in doc["runs"]]
    return [(doc["meta"], doc["trials"])]


def cells(paths: list[Path], pool_priors: bool = False) -> dict[tuple, list[dict]]:
    out: dict[tuple, list[dict]] = {}
    for settings, trials in (run for path in paths for run in _runs(path)):
        model = settings.get("noise_model", "fixed")
        dof, prior_sigma = settings.get("noise_prior_dof", 2.0), settings.get("noise_prior_sigma", 0.0)
        model_noise = settings.get("model_noise", 0.3)
        if model == "scaled" and pool_priors:
            model += " (cell priors)" if (dof != 2.0 or prior_sigma) else " (default prior)"
            model_noise = None
        elif model == "scaled" and (dof != 2.0 or prior_sigma):  # (a prior other than the default's: say which)
            model += f" ({dof:g}" + (f" at {prior_sigma:g}" if prior_sigma else "") + ")"
        if model.startswith("scaled") and not settings.get("noise_min_ratio", 0.0):  # (absent: run before it)
            model += ", floor 0"
        below = settings.get("noise_clean_rms_ratio", 0.0)
        if model.startswith("scaled") and not settings.get("noise_clean_max_ratio", 0.0):  # (absent: run before it)
            model += ", no cap"
        elif model.startswith("scaled") and below != NOISE_DEFAULTS["noise_clean_rms_ratio"]:  # (a cap but not today's)
            model += f", cap below {below:g}" if below else ", cap at any rms"
        knobs = (settings.get("contact_noise", 0.1), settings.get("contact_bias", 0.0), model, model_noise)
        # the scaled model's working noise at declaration: the model's (total), unless the record says it re-ran
        working = float(np.hypot(settings.get("model_noise", 0.3), 0.1))
        for t in trials:
            if model.startswith("scaled") and "noise_sigma" not in t:
                t = {**t, "noise_sigma": working}
            out.setdefault((t["object"], t["mode"], t["method"], *knobs), []).append(t)
    return out


def lower_bound(k: int, n: int, confidence: float = 0.95) -> float:
    """One-sided Clopper-Pearson lower bound on a proportion from ``k`` of ``n``."""
    from scipy.stats import beta

    return 0.0 if k == 0 else float(beta.ppf(1.0 - confidence, k, n - k + 1))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dirs", nargs="+", type=Path)
    ap.add_argument("--pool-priors", action="store_true",
                    help="one row for runs that differ only in the rule's prior and the model noise")
    args = ap.parse_args(argv)
    print("| object | mode | method | contact noise | bias | model noise | noise model | trials | declared | contacts "
          "at declaration | within tolerance | 95% lower bound | declared / truth | noise at declaration |")
    print("|---|---|---|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|")
    for key, trials in sorted(cells(args.dirs, args.pool_priors).items(), key=lambda kv: str(kv[0])):
        dec = [t for t in trials if t["declared"]]
        md = np.array([t["measurements_declared"] for t in dec], float)
        ok = sum(not t["false_convergence"] for t in dec)
        se = f" ± {md.std(ddof=1) / np.sqrt(len(md)):.1f}" if len(md) > 1 else ""
        # the learned noise's posterior mean, or the scaled model's working noise (the model's unless re-run)
        sig = [t["noise_sigma_mean"] for t in dec if "noise_sigma_mean" in t] or [
            t["noise_sigma"] for t in dec if "noise_sigma" in t]
        # (the truth count of a declared run is known where the truth criterion was met by the declaration)
        both = [t for t in dec if t["measurements_to_truth"] is not None]
        ratio = (np.mean([t["measurements_declared"] for t in both]) / np.mean([t["measurements_to_truth"]
                 for t in both])) if both else None
        print(f"| {key[0]} | {key[1]} | {key[2]} | {key[3]:g} | {key[4]:g} | "
              + ("—" if key[6] is None else f"{key[6]:g}") + f" | {key[5]} | {len(trials)} | "
              f"{len(dec)} | "
              + (f"{md.mean():.1f}{se}" if len(md) else "—") + f" | {ok}/{len(dec)} | "
              + (f"{100 * lower_bound(ok, len(dec)):.0f}%" if dec else "—") + " | "
              + (f"{ratio:.2f}" if ratio is not None else "—") + " | "
              + (f"{np.mean(sig):.3f}" if sig else "—") + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
