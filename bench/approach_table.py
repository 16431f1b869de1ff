"""Paired comparison of ``touchreg table --stop declared`` runs that differ in ``--approach`` (same seeds).

Run: .venv/bin/python bench/approach_table.py RUN/table1_trials.json ... [--png F.png] (the runs' meta says their
approach; one approach may span several runs, e.g. one per object)

Per cell (object, mode, method) and approach: contacts to truth (mean ± s.e.; a trial that never got there counts
as the cap; a trial that declared before the truth criterion was met stops there and counts as the cap too, and is
listed), the share of trials that declared within the cap, the contacts at declaration (mean ± s.e. over those),
and the share of declarations within the tolerances; then the paired difference to vertical in contacts to truth and
at declaration (mean ± s.e. over the seeds). A ``--stop declared`` trial passes the truth criterion at the same
contact as the ``--stop truth`` trial of its seed (the touches do not depend on the stopping rule), so both counts
come from one run.
"""

from __future__ import annotations

import argparse
import gzip
import json
import sys

import numpy as np

CAP = 100


def load(path: str) -> tuple[dict, dict[tuple, dict]]:
    opener = gzip.open if path.endswith(".gz") else open
    with opener(path, "rt") as f:
        data = json.load(f)
    return data["meta"], {(t["object"], t["mode"], t["method"], t["seed"]): t for t in data["trials"]}


def truth_count(t: dict, cap: int) -> tuple[float, bool]:
    """(contacts to truth, censored): censored when the trial stopped (declared) before the truth criterion."""
    m = t["measurements_to_truth"]
    if m is not None:
        return float(m), False
    return float(cap), bool(t["declared"])


def cell_stats(trials: list[dict], cap: int) -> dict:
    m = np.array([truth_count(t, cap)[0] for t in trials])
    censored = [t["seed"] for t in trials if truth_count(t, cap)[1]]
    dec = [t for t in trials if t["declared"]]
    md = np.array([t["measurements_declared"] for t in dec], float)
    good = [t for t in dec if not t["false_convergence"]]
    n = len(trials)
    return {
        "n": n, "truth": m.mean(), "truth_se": m.std(ddof=1) / np.sqrt(n) if n > 1 else float("nan"),
        "reached": float(np.mean([t["measurements_to_truth"] is not None for t in trials])),
        "declared": len(dec) / n, "at": md.mean() if len(md) else None,
        "at_se": md.std(ddof=1) / np.sqrt(len(md)) if len(md) > 1 else None,
        "within": len(good) / len(dec) if dec else None, "censored": censored,
        "misses": float(np.mean([t["misses"] for t in trials])),
    }


def _pm(x, se) -> str:
    if x is None:
        return "—"
    return f"{x:.1f}" if se is None or se != se else f"{x:.1f} ± {se:.1f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="table1_trials.json files; one approach may span several (e.g. objects)")
    ap.add_argument("--png", default=None)
    args = ap.parse_args(argv)
    by: dict[str, dict[tuple, dict]] = {}
    caps = set()
    for path in args.runs:
        meta, trials = load(path)
        by.setdefault(meta.get("approach", "vertical"), {}).update(trials)
        caps.add(int(meta["max_contacts"]))
    if "vertical" not in by or len(by) < 2 or len(caps) != 1:
        print("need a vertical run and at least one other approach, with one --max-contacts", file=sys.stderr)
        return 1
    cap = caps.pop()
    order = ["vertical", *sorted(a for a in by if a != "vertical")]
    cells = list(dict.fromkeys(k[:3] for a in order for k in by[a]))
    print("| object | method | approach | contacts to truth | reached truth | declared ≤ 100 | contacts at declaration "
          "| declarations within tol. | misses / trial |")
    print("| :--- | :--- | :--- | ---: | ---: | ---: | ---: | ---: | ---: |")
    rows = []
    for cell in cells:
        for name in order:
            seeds = sorted(k[3] for k in by[name] if k[:3] == cell)
            if not seeds:
                continue
            s = cell_stats([by[name][(*cell, sd)] for sd in seeds], cap)
            rows.append((cell, name, s))
            within = "—" if s["within"] is None else f"{100 * s['within']:.0f}%"
            cens = f" ({len(s['censored'])} declared first)" if s["censored"] else ""
            print(f"| {cell[0]} | {cell[2]} | {name} | {_pm(s['truth'], s['truth_se'])}{cens} | "
                  f"{100 * s['reached']:.0f}% | {100 * s['declared']:.0f}% | {_pm(s['at'], s['at_se'])} | {within} | "
                  f"{s['misses']:.2f} |")
    print()
    print("| object | method | approach | truth: − vertical (paired) | declared: − vertical (both declared) |")
    print("| :--- | :--- | :--- | ---: | ---: |")
    vertical = by["vertical"]
    for cell in cells:
        for name in order[1:]:
            run = by[name]
            seeds = sorted(k[3] for k in run if k[:3] == cell and k in vertical)
            if not seeds:
                continue
            d = np.array([truth_count(run[(*cell, s)], cap)[0] - truth_count(vertical[(*cell, s)], cap)[0]
                          for s in seeds])
            both = [s for s in seeds if run[(*cell, s)]["declared"] and vertical[(*cell, s)]["declared"]]
            dd = np.array([run[(*cell, s)]["measurements_declared"] - vertical[(*cell, s)]["measurements_declared"]
                           for s in both], float)
            dec = _pm(dd.mean(), dd.std(ddof=1) / np.sqrt(len(dd)) if len(dd) > 1 else None) if len(dd) else "—"
            print(f"| {cell[0]} | {cell[2]} | {name} | {_pm(d.mean(), d.std(ddof=1) / np.sqrt(len(d)))} | {dec} "
                  f"(n = {len(dd)}) |")
    if args.png:
        _figure(rows, order, args.png)
        print(f"\nwrote {args.png}")
    return 0


def _figure(rows, order: list[str], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = list(dict.fromkeys(r[0] for r in rows))
    short = {"weight-targeted": "w-targeted"}
    labels = [f"{c[0]}\n{short.get(c[2], c[2])}" for c in cells]
    x = np.arange(len(cells))
    width = 0.8 / len(order)
    colors = {"vertical": "#999999", "vertical-wide": "#555555", "normal": "#1f77b4", "normal-wide": "#d62728"}
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for i, name in enumerate(order):
        st = [next((r[2] for r in rows if r[0] == c and r[1] == name), None) for c in cells]
        off = (i - (len(order) - 1) / 2) * width
        color = colors.get(name)

        def col(key, scale=1.0, st=st):
            return [np.nan if s is None or s[key] is None else scale * s[key] for s in st]

        axes[0].bar(x + off, col("truth"), width, yerr=col("truth_se"), color=color, label=name, capsize=2)
        axes[1].bar(x + off, col("at"), width, yerr=col("at_se"), color=color, label=name, capsize=2)
        axes[2].bar(x + off, col("declared", 100.0), width, color=color, label=name)
    axes[0].set_ylabel("contacts to truth (mean ± s.e.)")
    axes[1].set_ylabel("contacts at declaration (declared trials)")
    axes[2].set_ylabel("% of trials declared within 100 contacts")
    axes[2].axhline(95, color="k", lw=0.8, ls="--")
    for ax in axes:
        ax.set_xticks(x, labels)
    axes[0].legend(frameon=False)
    fig.suptitle("Automatic mode: approach along the surface normal vs vertical descents (paired seeds, N = 20)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    sys.exit(main())
