"""Summarize ``touchreg simulate --json`` runs into one markdown table (docs/results/calibration.md).

Usage: python bench/calibration_table.py OUT.md RUN.json [RUN.json ...]
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

PAPER_RANDOM = {("A", "auto"): "11.5 ± 0.3", ("B", "auto"): "68.6 ± 5.7", ("C", "auto"): "13.5 ± 0.6",
                ("A", "human"): "12.3 ± 0.2", ("B", "human"): "26.9 ± 1.2", ("C", "human"): "8.9 ± 0.2"}


def main(argv: list[str]) -> int:
    out, runs = Path(argv[0]), [json.loads(Path(p).read_text()) for p in argv[1:]]
    rows = []
    for r in runs:
        s = r["summary"]
        n_decl = round(s["declared_rate"] * s["trials"])
        n_false = round(s["false_convergence_rate"] * n_decl)
        md = s["mean_measurements_declared"]
        rows.append(
            f"| {s['object']} | {s['mode']} | {s['trials']} | {100 * s['success_rate']:.0f}% | "
            f"{s['mean_measurements']:.2f} ± {s['se_measurements']:.2f} | "
            f"{PAPER_RANDOM.get((s['object'], s['mode']), '—')} | {100 * s['declared_rate']:.0f}% | "
            f"{'—' if md is None else f'{md:.1f}'} | {n_false}/{n_decl} ({100 * s['false_convergence_rate']:.1f}%) | "
            f"{s['median_translation_error']:.3f} / {s['median_rotation_error_deg']:.3f} | {s['seconds']:.0f} |"
        )
    meta = runs[0].get("meta", {})
    out.write_text(
        "# Calibration of the estimator: random touches, every object and mode\n\n"
        f"Command per row: `touchreg simulate --object O --mode M --trials 100 --seed 2026 --json O-M.json`"
        f" (defaults: cap {meta.get('max_contacts', 100)} contacts, tolerance 1 unit / 1 deg, J0 = 3200 "
        "decaying to 1000). Machine: 2 shared cores, no GPU; seconds are wall time with 2 worker processes.\n\n"
        "| object | mode | trials | success (truth) | contacts to truth | paper, Random | declared | "
        "contacts at declaration | false convergences | median error at stop (units / deg) | s |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|\n" + "\n".join(rows) + "\n\n"
        "*contacts to truth*: contacts, the first included, until the estimate's true errors are first within "
        "tolerance (the paper's count; a failed trial counts as the cap). *declared*: the filter's own 95% "
        "stopping rule fired within the cap. *false convergences*: declarations whose true error exceeded a "
        "tolerance. The paper's objects B and C are not available; ours are generated (static/OBJECTS.md), "
        "so only A is a like-for-like comparison.\n"
    )
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
