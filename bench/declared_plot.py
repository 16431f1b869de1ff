"""Contacts at declaration, two Table I declared runs side by side (e.g. the fixed noise model against the scaled
one), as a PNG: one panel per mode, a pair of bars per (object, method), paired on the trials both runs hold.

Run: .venv/bin/python bench/declared_plot.py OLD NEW [NEW ...] --out PNG [--labels OLD_LABEL NEW_LABEL]

OLD and NEW are ``touchreg table --out`` directories or trial-record files (``table1_trials.json[.gz]``; several NEW
are merged, e.g. two runs of different methods on the same seeds). A bar is the mean contacts at declaration with a
trial that did not declare within its cap counted at the cap (100), so that declaring more often is not hidden; the
number above it is the share that declared, and a red mark the declarations out of tolerance.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from noise_grid import _runs

CAP = 100
METHODS = ("random", "weight", "gauss", "kde", "weight-targeted")


def trials_of(paths: list[Path]) -> dict[tuple, dict]:
    out = {}
    for path in paths:
        for _, trials in _runs(path):
            for t in trials:
                out[(t["object"], t["mode"], t["method"], int(t["seed"]))] = t
    return out


def cell_stats(trials: list[dict]) -> tuple[float, float, int, int]:
    """(mean contacts at declaration with the cap for none, its standard error, declared, out of tolerance)."""
    m = np.array([t["measurements_declared"] if t["declared"] else CAP for t in trials], float)
    declared = sum(t["declared"] for t in trials)
    false = sum(bool(t["false_convergence"]) for t in trials if t["declared"])
    return float(m.mean()), float(m.std(ddof=1) / np.sqrt(len(m))) if len(m) > 1 else 0.0, declared, false


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("old", type=Path)
    ap.add_argument("new", type=Path, nargs="+")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--labels", nargs=2, default=("old", "new"), metavar=("OLD", "NEW"))
    args = ap.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    old, new = trials_of([args.old]), trials_of(args.new)
    keys = sorted(set(old) & set(new))
    if not keys:
        raise SystemExit("declared_plot: the two runs hold no trial in common (same objects, modes, methods, seeds?)")
    cells = sorted({k[:3] for k in keys}, key=lambda c: (c[0], METHODS.index(c[2]) if c[2] in METHODS else 99, c[2]))
    keys_of = {c: [k for k in keys if k[:3] == c] for c in cells}
    modes = [m for m in ("auto", "human") if any(c[1] == m for c in cells)]
    fig, axes = plt.subplots(len(modes), 1, figsize=(13, 4.2 * len(modes)), squeeze=False)
    for ax, mode in zip(axes[:, 0], modes, strict=True):
        here = [c for c in cells if c[1] == mode]
        x = np.arange(len(here))
        for runs, label, color, dx in ((old, args.labels[0], "#9aa5b1", -0.2), (new, args.labels[1], "#2f6db5", 0.2)):
            stats = [cell_stats([runs[k] for k in keys_of[c]]) for c in here]
            means, ses = np.array([s[0] for s in stats]), np.array([s[1] for s in stats])
            ax.bar(x + dx, means, 0.4, yerr=ses, color=color, label=label, capsize=2)
            for xi, (mean, _, declared, false), c in zip(x + dx, stats, here, strict=True):
                ax.text(xi, mean + 3, f"{100 * declared / len(keys_of[c]):.0f}%", ha="center", va="bottom", fontsize=7)
                if false:
                    ax.plot([xi], [mean + 12], marker="v", color="#c0392b", markersize=5)
        ax.set_xticks(x, [f"{c[0]}\n{c[2]}" for c in here], fontsize=8)
        ax.set_ylim(0, CAP + 20)
        ax.set_ylabel("contacts at declaration\n(none within 100: 100)")
        ax.set_title(f"{mode}: share declared above each bar; ▼ some declarations out of tolerance", fontsize=10)
        ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
