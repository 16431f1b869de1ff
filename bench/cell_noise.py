"""How many registrations a cell needs to know its contact noise: ``pooled_noise`` over disjoint groups of ``k``
registrations of ``touchreg table`` runs made with a known ``--contact-noise``.

Run: .venv/bin/python bench/cell_noise.py DIR [DIR ...] [--k 1,3,5,10]

Per run directory, object and mode and per group size ``k``: the groups (consecutive trials in seed order), and over
them the median and 5-95% range of sigma_hat / sigma and of the upper 95% bound / sigma, and the share of groups
whose upper bound is at least the true sigma. Then, for the first group of 5 (the cell's first five registrations),
the upper bound and the ``--model-noise`` (sigma_f, with sigma_z 0.1) that ``touchreg cell-noise`` would suggest.

With ``--simulate N --groups G``: for the first ``G`` groups of 5, the bias correction of ``touchreg cell-noise
--simulate N`` (N simulated registrations at each group's estimate), and whether the corrected upper bound covers
the true noise.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from touchreg.app.cell_noise import from_table, simulated_bias
from touchreg.app.experiments.table import RUN_FILE
from touchreg.core.noise import pooled_noise_of


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dirs", nargs="+", type=Path)
    ap.add_argument("--k", default="1,3,5,10")
    ap.add_argument("--simulate", type=int, default=0, metavar="N")
    ap.add_argument("--groups", type=int, default=10, metavar="G")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--iterations", type=int, default=3)
    ap.add_argument("--objects", default=None, help="only these objects (comma-separated)")
    args = ap.parse_args(argv)
    ks = [int(x) for x in args.k.split(",")]
    print("| run | object | contact noise | k | groups | sigma_hat / sigma (median, 5-95%) | upper / sigma (median, "
          "5-95%) | upper >= sigma |")
    print("|---|---|---:|---:|---:|---|---|---:|")
    first5 = []
    for d in args.dirs:
        settings = json.loads((d / RUN_FILE).read_text())["settings"]
        sigma = float(settings.get("contact_noise", 0.1))
        by_obj: dict[str, list] = {}
        for r in from_table(d):
            by_obj.setdefault(r.object, []).append(r)
        for obj, rows in sorted(by_obj.items()):
            if args.objects and obj not in args.objects.split(","):
                continue
            rows = sorted(rows, key=lambda r: r.seed)
            for k in ks:
                est = [pooled_noise_of([r.residuals for r in g])
                       for g in (rows[i:i + k] for i in range(0, len(rows) - k + 1, k))]
                s = np.array([e.sigma for e in est]) / sigma
                u = np.array([e.upper for e in est]) / sigma
                q = lambda a: f"{np.median(a):.2f} ({np.quantile(a, 0.05):.2f}-{np.quantile(a, 0.95):.2f})"  # noqa: E731
                print(f"| {d.name} | {obj} | {sigma:g} | {k} | {len(est)} | {q(s)} | {q(u)} | "
                      f"{np.mean(u >= 1.0):.0%} |")
            e5 = pooled_noise_of([r.residuals for r in rows[:5]])
            first5.append((d.name, obj, sigma, e5))
            if args.simulate:
                cover = []
                for g in range(min(args.groups, len(rows) // 5)):
                    group = rows[5 * g:5 * g + 5]
                    e = pooled_noise_of([r.residuals for r in group])
                    b, _ = simulated_bias(group, e.sigma, args.simulate, args.workers, seed=g, progress=False,
                                          iterations=args.iterations)
                    cover.append(e.upper / b >= sigma)
                    print(f"{d.name} {obj} group {g}: sigma_hat {e.sigma:.3f} upper {e.upper:.3f} bias {b:.2f} "
                          f"corrected {e.sigma / b:.3f} upper {e.upper / b:.3f} covers {cover[-1]}", flush=True)
                print(f"{d.name} {obj}: corrected upper bound >= sigma in {sum(cover)} of {len(cover)} groups of 5")
    print()
    for name, obj, sigma, e in first5:
        print(f"{name} {obj} contact noise {sigma:g}: first 5 registrations sigma_hat {e.sigma:.3f}, upper "
              f"{e.upper:.3f} (dof {e.dof}) -> --model-noise {e.feature_sigma(0.1):.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
