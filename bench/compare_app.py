"""Two ``bench/app_auto.py --json`` records of the same seeds side by side: declared, within tolerance, contacts at
declaration (mean ± standard error), the paired difference over the seeds both declared, and the median wall time.

    python bench/compare_app.py OFF.json ON.json [--labels off,on]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys

import numpy as np


def _mean_se(x) -> str:
    x = np.asarray(x, float)
    if len(x) == 0:
        return "–"
    se = x.std(ddof=1) / np.sqrt(len(x)) if len(x) > 1 else float("nan")
    return f"{x.mean():.2f} ± {se:.2f}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("a")
    p.add_argument("b")
    p.add_argument("--labels", default=None, help="two names for the rows (default: the file names)")
    args = p.parse_args(argv)
    runs = []
    for path in (args.a, args.b):
        with open(path) as fh:
            runs.append({r["seed"]: r for r in json.load(fh)["rows"]})
    labels = args.labels.split(",") if args.labels else [args.a, args.b]
    if set(runs[0]) != set(runs[1]):
        print("the two records hold different seeds", file=sys.stderr)
        return 2
    print("| | declared | within tolerance | contacts at declaration | median wall time |")
    print("| :--- | ---: | ---: | ---: | ---: |")
    for label, rows in zip(labels, runs, strict=True):
        dec = [r for r in rows.values() if r["declared"]]
        within = sum(1 for r in dec if r.get("within"))
        wall = statistics.median(r["seconds"] for r in rows.values())
        print(f"| {label} | {len(dec)} / {len(rows)} | {within} / {len(dec)} | "
              f"{_mean_se([r['contacts'] for r in dec])} | {wall:.1f} s |")
    both = [s for s in runs[0] if runs[0][s]["declared"] and runs[1][s]["declared"]]
    d = [runs[1][s]["contacts"] - runs[0][s]["contacts"] for s in both]
    print(f"\npaired over the {len(both)} seeds both declared: {labels[1]} − {labels[0]} = {_mean_se(d)} contacts "
          f"({sum(x < 0 for x in d)} fewer, {sum(x > 0 for x in d)} more, {sum(x == 0 for x in d)} the same)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
