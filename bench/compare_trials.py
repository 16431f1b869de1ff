"""Paired comparison of two ``touchreg table`` runs made with the same seeds (e.g. before and after a change).

Run: .venv/bin/python bench/compare_trials.py OLD/table1_trials.json NEW/table1_trials.json [--tol 1e-6]

Pairs the trials by (object, mode, method, seed) and prints, per cell: the mean contacts to truth of both
runs (a trial that never got there counts as the cap, 100), how many trials have error curves equal within
``--tol`` (relative and absolute) and the same contacts to truth, how many only the same count, and the
summed trial time of both runs. Lists every trial whose contacts to truth differ. Exit status 1 if the two
runs do not hold the same trials.
"""

from __future__ import annotations

import argparse
import gzip
import json
import sys

import numpy as np

CAP = 100


def load(path: str) -> dict[tuple, dict]:
    opener = gzip.open if path.endswith(".gz") else open
    with opener(path, "rt") as f:
        trials = json.load(f)["trials"]
    return {(t["object"], t["mode"], t["method"], t["seed"]): t for t in trials}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("old")
    ap.add_argument("new")
    ap.add_argument("--tol", type=float, default=1e-6)
    ap.add_argument("--common", action="store_true",
                    help="pair only the trials both runs hold (e.g. a --trials 4 run against a --trials 30 run with "
                         "the same --seed: its seeds are the first 4 of the 30)")
    args = ap.parse_args(argv)
    old, new = load(args.old), load(args.new)
    if args.common:
        keep = old.keys() & new.keys()
        old, new = {k: old[k] for k in keep}, {k: new[k] for k in keep}
    if old.keys() != new.keys():
        print(f"the runs hold different trials ({len(old)} vs {len(new)}; {len(old.keys() ^ new.keys())} unpaired)")
        return 1
    cells: dict[tuple, dict] = {}
    changed = []
    for key in sorted(old):
        a, b = old[key], new[key]
        c = cells.setdefault(key[:3], {"old": [], "new": [], "equal": 0, "same": 0, "t_old": 0.0, "t_new": 0.0})
        ma, mb = a["measurements_to_truth"] or CAP, b["measurements_to_truth"] or CAP
        c["old"].append(ma)
        c["new"].append(mb)
        c["t_old"] += a["seconds"]
        c["t_new"] += b["seconds"]
        ea, eb = np.asarray(a["errors_translation"], float), np.asarray(b["errors_translation"], float)
        if ma != mb:
            changed.append((key, ma, mb))
        elif ea.shape == eb.shape and np.allclose(ea, eb, rtol=args.tol, atol=args.tol):
            c["equal"] += 1
        else:
            c["same"] += 1
    n = len(old)
    n_equal = sum(c["equal"] for c in cells.values())
    print(f"{n} paired trials: {n - len(changed)} with the same contacts to truth, {n_equal} of them with error "
          f"curves equal to {args.tol:g}; {len(changed)} differ")
    print(f"{'cell':24s} {'old mean':>8s} {'new mean':>8s} {'equal':>7s} {'same n':>6s} {'old s':>7s} {'new s':>7s}")
    for key, c in cells.items():
        k = len(c["old"])
        print(f"{'/'.join(key):24s} {np.mean(c['old']):8.2f} {np.mean(c['new']):8.2f} {c['equal']:3d}/{k:<3d} "
              f"{c['same']:6d} {c['t_old']:7.1f} {c['t_new']:7.1f}")
    for key, ma, mb in changed:
        print(f"  differs: {'/'.join(map(str, key))}: {ma} -> {mb} contacts")
    t_old = sum(c["t_old"] for c in cells.values())
    t_new = sum(c["t_new"] for c in cells.values())
    print(f"trial time summed: old {t_old:.0f} s, new {t_new:.0f} s (ratio {t_old / max(t_new, 1e-9):.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
