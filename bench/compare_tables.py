"""Two ``touchreg table`` runs side by side, cell by cell, from their ``table1.json`` summaries (when the per-trial
records of one are not kept; with both, ``compare_trials.py`` pairs the trials):

    python bench/compare_tables.py OLD/table1.json NEW/table1.json [--declared]

Per cell (mode, object, method): the mean contacts ± s.e. of each run (to truth, or at declaration with
``--declared``, with the share declared), and the difference over its unpaired standard error. The seeds are the
same when both runs used the same ``--seed``, so the unpaired error overstates the noise of the difference.
"""

from __future__ import annotations

import argparse
import json
import math
import sys


def cells(path: str) -> dict:
    return {(r["mode"], r["object"], r["method"]): r for r in json.load(open(path))}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("old")
    p.add_argument("new")
    p.add_argument("--declared", action="store_true", help="contacts at declaration (and the share declared)")
    args = p.parse_args(argv)
    old, new = cells(args.old), cells(args.new)
    key, se_key = (("mean_measurements_declared", "se_measurements_declared") if args.declared
                   else ("mean_measurements", "se_measurements"))
    rate = "declared_rate" if args.declared else "success_rate"
    print(f"| mode | object | method | old | new | new − old (÷ s.e.) | {rate.replace('_', ' ')} old → new |")
    print("| :--- | :--- | :--- | ---: | ---: | ---: | ---: |")
    for k in sorted(set(old) & set(new)):
        a, b = old[k], new[k]
        ma, mb = a.get(key), b.get(key)
        if ma is None or mb is None:
            diff = "—"
        else:
            se = math.hypot(a.get(se_key) or 0.0, b.get(se_key) or 0.0)
            diff = f"{mb - ma:+.2f}" + (f" ({(mb - ma) / se:+.1f})" if se > 0 else "")

        def fmt(r, m):
            return "—" if m is None else f"{m:.1f} ± {r.get(se_key) or 0.0:.1f}"

        print(f"| {k[0]} | {k[1]} | {k[2]} | {fmt(a, ma)} | {fmt(b, mb)} | {diff} | "
              f"{100 * a[rate]:.0f}% → {100 * b[rate]:.0f}% |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
