"""Paired per-cell comparison of ``touchreg table`` runs with and without a change, as a markdown table.

Run: .venv/bin/python bench/paired_cells.py LABEL OFF_TRIALS ON_TRIALS [LABEL OFF_TRIALS ON_TRIALS ...]
(table1_trials.json of each run, or its .json.gz)

Per object: contacts to truth (a trial that never got there counts as the cap, 100), contacts at declaration
(mean over the trials that declared; the paired difference over those that declared in both runs), the declared
share, false declarations (declared while a true error exceeded its tolerance) and touches that missed the part
per trial. Means ± standard errors.
"""

from __future__ import annotations

import gzip
import json
import sys

import numpy as np


def load(path: str) -> dict:
    opener = gzip.open if path.endswith(".gz") else open
    with opener(path, "rt") as f:
        return {(t["object"], t["mode"], t["method"], t["seed"]): t for t in json.load(f)["trials"]}


def ms(x) -> str:
    x = np.asarray(x, float)
    return f"{x.mean():.1f} ± {x.std(ddof=1) / np.sqrt(len(x)):.1f}" if len(x) > 1 else "—"


def main(argv: list[str]) -> None:
    print("| touches | object | contacts to truth, off → on | paired Δ | declared at, off → on | paired Δ (both "
          "declared) | declared | false declarations | misses per trial |")
    print("| :--- | :---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for label, off, on in zip(argv[0::3], argv[1::3], argv[2::3], strict=True):
        a, b = load(off), load(on)
        for obj in dict.fromkeys(k[0] for k in sorted(a)):
            ks = sorted(k for k in a if k[0] == obj)
            ta = [a[k]["measurements_to_truth"] or 100 for k in ks]
            tb = [b[k]["measurements_to_truth"] or 100 for k in ks]
            da = [a[k]["measurements_declared"] for k in ks if a[k]["declared"]]
            db = [b[k]["measurements_declared"] for k in ks if b[k]["declared"]]
            both = [k for k in ks if a[k]["declared"] and b[k]["declared"]]
            dd = [b[k]["measurements_declared"] - a[k]["measurements_declared"] for k in both]
            fa = sum(bool(a[k]["false_convergence"]) for k in ks)
            fb = sum(bool(b[k]["false_convergence"]) for k in ks)
            mi_a, mi_b = np.mean([a[k]["misses"] for k in ks]), np.mean([b[k]["misses"] for k in ks])
            print(f"| {label} | {obj} | {ms(ta)} → {ms(tb)} | {ms(np.subtract(tb, ta))} | {ms(da)} → {ms(db)} | "
                  f"{ms(dd)} (n={len(both)}) | {len(da)}/{len(ks)} → {len(db)}/{len(ks)} | {fa}/{len(da)} → "
                  f"{fb}/{len(db)} | {mi_a:.2f} → {mi_b:.2f} |")


if __name__ == "__main__":
    main(sys.argv[1:])
