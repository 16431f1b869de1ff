"""How much the selection's scores move with fewer IEKF passes in its hypothetical updates.

    python bench/selection_passes.py [--objects A,C] [--methods kde,weight-targeted] [--touches 10] [--mode auto]

A registration per object and method (J = 3200 held, the bench's world and seed), driven by the selector with the
filter's three passes. At every touch the same selection is re-run, from the same random state, with 1 and 2
passes: printed are how often it picks the same candidate as with 3, and the correlation of the candidates'
expected entropies H_m (1 vs 3 passes) over the touches, median and smallest.
"""

from __future__ import annotations

import argparse

import numba
import numpy as np
from touchreg.app.catalogue import get_model, get_scenario
from touchreg.core.filter import FilterConfig, ParticleSchedule
from touchreg.core.prior import initialize
from touchreg.core.selection import make_selector
from touchreg.core.simulation import draw_world


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", default="A,C")
    ap.add_argument("--methods", default="kde,weight-targeted")
    ap.add_argument("--mode", default="auto")
    ap.add_argument("--touches", type=int, default=10)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    numba.set_num_threads(1)
    for obj in args.objects.split(","):
        model = get_model(obj)
        sc = get_scenario(obj, model, args.mode)
        for method in args.methods.split(","):
            rng = np.random.default_rng(args.seed)
            world, prior, c0 = draw_world(model, sc, rng)
            filt = initialize(model, prior, c0, FilterConfig(schedule=ParticleSchedule(3200, 3200)), rng,
                              first_approach=world.first_approach)
            full = make_selector(method, passes=3)
            same = {1: 0, 2: 0}
            corr = []
            n = 0
            while n < args.touches:
                state = rng.bit_generator.state
                res = full.select_with_scores(filt, sc, rng)
                for p in (1, 2):
                    r2 = np.random.default_rng()
                    r2.bit_generator.state = state
                    other = make_selector(method, passes=p).select_with_scores(filt, sc, r2)
                    same[p] += int(other.chosen == res.chosen)
                    a, b = res.expected_entropy, other.expected_entropy
                    ok = np.isfinite(a) & np.isfinite(b)
                    if p == 1 and ok.sum() > 2:
                        corr.append(np.corrcoef(a[ok], b[ok])[0, 1])
                contact = world.touch(res.touch)
                if contact is None:
                    continue
                filt.update(contact, world.approach(res.touch))
                n += 1
            print(f"{obj} {args.mode} {method}: same candidate as 3 passes: 1 pass {same[1]}/{n}, 2 passes "
                  f"{same[2]}/{n}; correlation of H_m, 1 vs 3 passes: median {np.median(corr):.3f}, "
                  f"smallest {np.min(corr):.3f}", flush=True)


if __name__ == "__main__":
    main()
