"""Paired comparison of two ``touchreg table --stop declared`` runs that differ in ``--approach`` (same seeds).

Run: .venv/bin/python bench/approach_table.py NORMAL/table1_trials.json VERTICAL/table1_trials.json [--png F.png]

Per cell (object, mode, method) and approach: contacts to truth (mean ± s.e.; a trial that never got there counts
as the cap; a trial that declared before the truth criterion was met stops there and counts as the cap too, and is
listed), the share of trials that declared within the cap, the contacts at declaration (mean ± s.e. over those),
and the share of declarations within the tolerances; then the paired difference normal - vertical in contacts to
truth (mean ± s.e. over the seeds). A ``--stop declared`` trial passes the truth criterion at the same contact as
the ``--stop truth`` trial of its seed (the touches do not depend on the stopping rule), so both counts come from
one run.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

CAP = 100


def load(path: str) -> tuple[dict, dict[tuple, dict]]:
    with open(path) as f:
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
    ap.add_argument("normal")
    ap.add_argument("vertical")
    ap.add_argument("--png", default=None)
    args = ap.parse_args(argv)
    (meta_n, normal), (meta_v, vertical) = load(args.normal), load(args.vertical)
    if meta_n.get("approach") != "normal" or meta_v.get("approach", "vertical") != "vertical":
        print("the first run must be --approach normal, the second vertical", file=sys.stderr)
        return 1
    if set(normal) != set(vertical):
        print("the two runs do not hold the same trials (cells, seeds)", file=sys.stderr)
        return 1
    cap = int(meta_n["max_contacts"])
    cells = list(dict.fromkeys(k[:3] for k in normal))
    print("| object | method | approach | contacts to truth | reached truth | declared ≤ 100 | contacts at declaration "
          "| declarations within tol. | misses / trial |")
    print("| :--- | :--- | :--- | ---: | ---: | ---: | ---: | ---: | ---: |")
    rows = []
    for cell in cells:
        seeds = sorted(k[3] for k in normal if k[:3] == cell)
        for name, run in (("normal", normal), ("vertical", vertical)):
            s = cell_stats([run[(*cell, sd)] for sd in seeds], cap)
            rows.append((cell, name, s))
            within = "—" if s["within"] is None else f"{100 * s['within']:.0f}%"
            cens = f" ({len(s['censored'])} declared first)" if s["censored"] else ""
            print(f"| {cell[0]} | {cell[2]} | {name} | {_pm(s['truth'], s['truth_se'])}{cens} | "
                  f"{100 * s['reached']:.0f}% | {100 * s['declared']:.0f}% | {_pm(s['at'], s['at_se'])} | {within} | "
                  f"{s['misses']:.2f} |")
    print()
    print("| object | method | truth: normal − vertical (paired) | declared: normal − vertical (both declared) |")
    print("| :--- | :--- | ---: | ---: |")
    for cell in cells:
        seeds = sorted(k[3] for k in normal if k[:3] == cell)
        d = np.array([truth_count(normal[(*cell, s)], cap)[0] - truth_count(vertical[(*cell, s)], cap)[0]
                      for s in seeds])
        both = [s for s in seeds if normal[(*cell, s)]["declared"] and vertical[(*cell, s)]["declared"]]
        dd = np.array([normal[(*cell, s)]["measurements_declared"] - vertical[(*cell, s)]["measurements_declared"]
                       for s in both], float)
        dec = _pm(dd.mean(), dd.std(ddof=1) / np.sqrt(len(dd)) if len(dd) > 1 else None) if len(dd) else "—"
        print(f"| {cell[0]} | {cell[2]} | {_pm(d.mean(), d.std(ddof=1) / np.sqrt(len(d)))} | {dec} (n = {len(dd)}) |")
    if args.png:
        _figure(rows, args.png)
        print(f"\nwrote {args.png}")
    return 0


def _figure(rows, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = list(dict.fromkeys(r[0] for r in rows))
    labels = [f"{c[0]}\n{c[2]}" for c in cells]
    x = np.arange(len(cells))
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for off, name, color in ((-0.2, "vertical", "#999999"), (0.2, "normal", "#1f77b4")):
        st = [next(r[2] for r in rows if r[0] == c and r[1] == name) for c in cells]
        axes[0].bar(x + off, [s["truth"] for s in st], 0.4, yerr=[s["truth_se"] for s in st], color=color,
                    label=name, capsize=3)
        axes[1].bar(x + off, [100 * s["declared"] for s in st], 0.4, color=color, label=name)
    axes[0].set_ylabel("contacts to truth (mean ± s.e.)")
    axes[1].set_ylabel("% of trials declared within 100 contacts")
    axes[1].axhline(95, color="k", lw=0.8, ls="--")
    for ax in axes:
        ax.set_xticks(x, labels)
        ax.legend(frameon=False)
    fig.suptitle("Automatic mode: approach along the surface normal vs vertical descents (paired seeds)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    sys.exit(main())
