"""Per-touch cost of the force-normal term, side by side on the same filter states.

Run: .venv/bin/python bench/force_normal_cost.py [--cells B:auto,C:auto,A:human] [--touches 20] [--seeds 2]

A trial with random touches and the term on; before each update the filter is copied, the copy is updated without
the term and the original with it, both timed (the same contact, force, particles and resampling decision up to
the term's own weights). Prints the mean update time of both per cell and their ratio.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np
from touchreg.app.catalogue import get_model, get_scenario
from touchreg.core.filter import FilterConfig
from touchreg.core.prior import initialize
from touchreg.core.simulation import RandomSelector, draw_world


def case(obj: str, mode: str, touches: int, seed: int) -> tuple[list[float], list[float]]:
    model = get_model(obj)
    scenario = get_scenario(obj, model, mode)
    rng = np.random.default_rng(seed)
    world, prior, c0 = draw_world(model, scenario, rng)
    world.force_rng = np.random.default_rng([seed, 0xF0])
    on = FilterConfig(force_normal=True)
    filt = initialize(model, prior, c0, on, rng, first_approach=world.first_approach,
                      first_force=world.measure_force(world.c0_true, world.first_approach))
    sel = RandomSelector()
    t_off, t_on = [], []
    while len(t_on) < touches:
        touch = sel.select(filt, scenario, rng)
        contact, a = world.touch(touch), world.approach(touch)
        if contact is None:
            continue
        other = filt.snapshot()
        other.config = replace(on, force_normal=False)
        t0 = time.perf_counter()
        other.update(contact, a, None, world.last_force)
        t1 = time.perf_counter()
        filt.update(contact, a, None, world.last_force)
        t2 = time.perf_counter()
        t_off.append(t1 - t0)
        t_on.append(t2 - t1)
    return t_off[1:], t_on[1:]  # (the first touch compiles)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", default="B:auto,C:auto,A:human")
    ap.add_argument("--touches", type=int, default=20)
    ap.add_argument("--seeds", type=int, default=2)
    args = ap.parse_args()
    for cell in args.cells.split(","):
        obj, mode = cell.split(":")
        off, on = [], []
        for seed in range(args.seeds):
            a, b = case(obj, mode, args.touches, seed)
            off += a
            on += b
        print(f"{obj} {mode:6s} update without {1e3 * np.mean(off):7.1f} ms, with {1e3 * np.mean(on):7.1f} ms"
              f"  ratio {np.mean(on) / np.mean(off):.2f}  ({len(on)} touches)", flush=True)


if __name__ == "__main__":
    main()
