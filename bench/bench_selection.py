"""Per-touch cost of motion selection (core/selection.py, Algorithm 1) at the paper's J = 3200.

For each object, mode and method: a filter initialized from the scenario's prior and given a few random
contacts (the particle count held at J), then ``select_with_scores`` timed over repeats (median and
minimum, ms; the minimum is the least disturbed by other load on a shared machine).

Usage: ``python bench/bench_selection.py [--objects A,B,C] [--particles 3200] [--contacts 3] [--repeats 5]
[--threads 1] [--json FILE]``. ``--threads 1`` matches the worker processes of ``touchreg simulate``.
"""

from __future__ import annotations

import argparse
import json
import time

import numba
import numpy as np
from touchreg.app.catalogue import get_model, get_scenario
from touchreg.core.filter import FilterConfig, ParticleSchedule
from touchreg.core.prior import initialize
from touchreg.core.selection import METHODS, make_selector
from touchreg.core.simulation import RandomSelector, draw_world


def bench(obj: str, mode: str, methods, J: int, contacts: int, repeats: int, seed: int = 0) -> list[dict]:
    model = get_model(obj)
    sc = get_scenario(obj, model, mode)
    rng = np.random.default_rng(seed)
    world, prior, c0 = draw_world(model, sc, rng)
    filt = initialize(model, prior, c0, FilterConfig(schedule=ParticleSchedule(initial=J, floor=J)), rng)
    for _ in range(contacts):
        c = None
        while c is None:
            c = world.touch(RandomSelector().select(filt, sc, rng))
        filt.update(c)
    rows = []
    for method in methods:
        sel = make_selector(method)
        sel.select_with_scores(filt, sc, np.random.default_rng(0))  # warm-up (numba, caches)
        total = []
        for r in range(repeats):
            t0 = time.perf_counter()
            res = sel.select_with_scores(filt, sc, np.random.default_rng(r))
            total.append(time.perf_counter() - t0)
        rows.append({"object": obj, "mode": mode, "method": method, "J": len(filt.particles), "K": res.K,
                     "M": sel.M, "C": sel.C, "pool": sel.pool, "ms": 1000 * float(np.median(total)),
                     "ms_min": 1000 * float(np.min(total))})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--objects", default="A,B,C")
    ap.add_argument("--modes", default="auto,human")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--particles", type=int, default=3200)
    ap.add_argument("--contacts", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1, help="numba threads (1 = as in simulate's workers)")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    numba.set_num_threads(a.threads)
    rows = []
    print(f"{'object':6s} {'mode':6s} {'method':14s} {'J':>5s} {'K':>4s} {'median ms':>10s} {'min ms':>8s}")
    for obj in a.objects.split(","):
        for mode in a.modes.split(","):
            for r in bench(obj, mode, a.methods.split(","), a.particles, a.contacts, a.repeats):
                rows.append(r)
                print(f"{r['object']:6s} {r['mode']:6s} {r['method']:14s} {r['J']:5d} {r['K']:4d} "
                      f"{r['ms']:10.1f} {r['ms_min']:8.1f}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"threads": a.threads, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
