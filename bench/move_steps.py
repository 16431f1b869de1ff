"""What each resample-move step costs and how many particles it still has to spread: the ``touchreg bench`` loop
(``app.experiments.bench.run_case``: J held, one warm-up touch, then ``--touches`` contacts) with ``move_anchors``
wrapped.

    python bench/move_steps.py [--cases A:kde,C:weight-targeted] [--touches 12] [--J 3200]

Prints one line per move step: the particle count, how many of them share their anchor with another particle when
the step starts (copies of one ancestor that no earlier step has moved apart), the step's acceptance rate, its CPU
ms (one numba thread) and the number of contacts T.
"""

from __future__ import annotations

import argparse
import time

import numba
import numpy as np
from touchreg.app.catalogue import get_model, get_scenario
from touchreg.app.experiments import bench as B
from touchreg.core import filter as F


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="A:kde,C:weight-targeted")
    ap.add_argument("--touches", type=int, default=12)
    ap.add_argument("--J", type=int, default=3200)
    args = ap.parse_args()
    numba.set_num_threads(1)
    steps: list[tuple] = []
    move = F.move_anchors

    def timed(ps, *a, **k):
        _, inv, counts = np.unique(ps.anchor, axis=0, return_inverse=True, return_counts=True)
        shared = int((counts[inv.ravel()] > 1).sum())
        t0 = time.process_time()
        acc = move(ps, *a, **k)
        steps.append((len(ps), shared, acc, 1e3 * (time.process_time() - t0), ps.plane_n.shape[1]))
        return acc

    F.move_anchors = timed
    for case in args.cases.split(","):
        obj, method = case.split(":")
        model = get_model(obj)
        steps.clear()
        B.run_case(model, get_scenario(obj, model, "auto"), method, args.J, args.touches, 0, obj, kernel=False)
        for J, shared, acc, ms, T in steps:
            print(f"{obj} {method}: J {J}, sharing their state {shared}, accepted {acc:.2f}, {ms:.1f} ms, T {T}")


if __name__ == "__main__":
    main()
