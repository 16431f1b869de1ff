"""Per-touch cost of an evidence term (free space or force normal), side by side on the same filter states.

Run: .venv/bin/python bench/evidence_cost.py --term free-space [--cells A:auto:vertical,...] [--touches 20] [--seeds 2]
     .venv/bin/python bench/evidence_cost.py --term force-normal [--cells B:auto,C:auto,A:human] ...

A trial with random touches and the term on; before each update the filter is copied, the copy is updated without
the term and the original with it, both timed (the same contact, start, force, particles and resampling decision up
to the term's own weights). Prints the mean update time of both per cell and their ratio. A cell is
``OBJECT:MODE[:APPROACH]``; defaults: free space on A and C, automatic, vertical and normal-wide approaches; force
normal on B and C automatic and A human-guided, vertical.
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

TERMS = {"free-space": "free_space", "force-normal": "force_normal"}
DEFAULT_CELLS = {"free-space": "A:auto:vertical,A:auto:normal-wide,C:auto:vertical,C:auto:normal-wide",
                 "force-normal": "B:auto,C:auto,A:human"}


def case(term: str, obj: str, mode: str, approach: str, touches: int, seed: int) -> tuple[list[float], list[float]]:
    model = get_model(obj)
    scenario = get_scenario(obj, model, mode, approach)
    rng = np.random.default_rng(seed)
    world, prior, c0 = draw_world(model, scenario, rng)
    force = term == "force_normal"
    if force:
        world.force_rng = np.random.default_rng([seed, 0xF0])
    on = FilterConfig(**{term: True})
    filt = initialize(model, prior, c0, on, rng, first_approach=world.first_approach,
                      first_start=None if force else world.first_start,
                      first_force=world.measure_force(world.c0_true, world.first_approach) if force else None)
    sel = RandomSelector()
    t_off, t_on = [], []
    while len(t_on) < touches:
        touch = sel.select(filt, scenario, rng)
        contact, a = world.touch(touch), world.approach(touch)
        start = None if force else world.start(touch)
        if contact is None:
            if not force:
                filt.miss(start, a, world.miss_length(touch))
            continue
        f = world.last_force if force else None
        other = filt.snapshot()
        other.config = replace(on, **{term: False})
        t0 = time.perf_counter()
        other.update(contact, a, start, f)
        t1 = time.perf_counter()
        filt.update(contact, a, start, f)
        t2 = time.perf_counter()
        t_off.append(t1 - t0)
        t_on.append(t2 - t1)
    return t_off[1:], t_on[1:]  # (the first touch compiles)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--term", choices=sorted(TERMS), required=True)
    ap.add_argument("--cells", default=None, help="OBJECT:MODE[:APPROACH],... (default: per term, see above)")
    ap.add_argument("--touches", type=int, default=20)
    ap.add_argument("--seeds", type=int, default=2)
    args = ap.parse_args()
    for cell in (args.cells or DEFAULT_CELLS[args.term]).split(","):
        obj, mode, *rest = cell.split(":")
        approach = rest[0] if rest else "vertical"
        off, on = [], []
        for seed in range(args.seeds):
            a, b = case(TERMS[args.term], obj, mode, approach, args.touches, seed)
            off += a
            on += b
        print(f"{obj} {mode:6s} {approach:12s} update without {1e3 * np.mean(off):7.1f} ms, with "
              f"{1e3 * np.mean(on):7.1f} ms  ratio {np.mean(on) / np.mean(off):.2f}  ({len(on)} touches)", flush=True)


if __name__ == "__main__":
    main()
