"""First-use latency of the web app's session: Start and the first confirms, with and without core.warmup first.

Run with a fresh numba cache, once per variant (each run compiles everything it needs):

    NUMBA_CACHE_DIR=$(mktemp -d) .venv/bin/python bench/first_use.py              # what a fresh install sees
    NUMBA_CACHE_DIR=$(mktemp -d) .venv/bin/python bench/first_use.py --warmup     # warmup first (the server's
                                                                                   # background thread), then use

Prints the seconds of each warmup stage (compile time per kernel group: filter = prior, geometry, grid, IEKF,
re-linearization, resample-move; one line per selection method = its entropy kernels), of ``Session.start`` and
of the first ``--confirms`` ``Session.add_contact`` calls (demo part, the app's default settings: 3200
particles, weight-targeted, human mode), flushed as they come.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--warmup", action="store_true")
    ap.add_argument("--confirms", type=int, default=3)
    args = ap.parse_args()
    t_all = time.perf_counter()
    if args.warmup:
        from touchreg.core.warmup import warmup

        t0 = time.perf_counter()
        for stage, sec in warmup(progress=lambda s: print(f"warmup: {s} ...", flush=True)).items():
            print(f"warmup {stage}: {sec:.1f} s", flush=True)
        print(f"warmup total: {time.perf_counter() - t0:.1f} s", flush=True)
    from touchreg.app.session import Session, SessionSettings
    from touchreg.core.simulation import draw_world

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        sess = Session(SessionSettings(), log=f"{tmp}/s.jsonl")
        print(f"session + mesh: {time.perf_counter() - t0:.1f} s", flush=True)
        world, prior, c0 = draw_world(sess.model, sess.scenario, np.random.default_rng(3))
        t0 = time.perf_counter()
        sess.start(c0, prior.center)
        print(f"start: {time.perf_counter() - t0:.1f} s", flush=True)
        for i in range(args.confirms):
            c = None
            while c is None:
                c = world.touch(sess.view.suggestion.touch)
            t0 = time.perf_counter()
            sess.add_contact(c)
            print(f"confirm {i + 1}: {time.perf_counter() - t0:.1f} s", flush=True)
        sess.close()
    print(f"all: {time.perf_counter() - t_all:.1f} s", flush=True)


if __name__ == "__main__":
    main()
