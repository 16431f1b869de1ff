"""``touchreg bench`` timed by this process's CPU time instead of the wall clock, for a shared machine.

    python bench/bench_cpu.py [touchreg bench options] --json out.json

At one numba thread (the bench's default) the work of a touch runs on this process's one thread, so its CPU time
(``time.process_time``) is what the touch costs, while the wall clock also counts the time other jobs hold the
core: at load 17 on 2 cores a touch's wall time was ~10x its quiet figure. Every timer of the bench
(``time.perf_counter``) reads ``time.process_time`` here; nothing else changes. The script uses only the
``touchreg`` command line, so it times an older commit's install the same way:

    (cd OLD && .venv/bin/python NEW/bench/bench_cpu.py --json old.json) & .venv/bin/python bench/bench_cpu.py \\
        --json new.json; wait; python bench/compare_bench.py old.json new.json

Not with ``--threads 2``: the CPU time of two threads is their sum, not the touch's latency.
"""

from __future__ import annotations

import sys
import time

if __name__ == "__main__":
    if "--threads" in sys.argv:
        i = sys.argv.index("--threads")
        if sys.argv[i + 1 : i + 2] != ["1"]:
            sys.exit("bench_cpu.py: CPU time is a touch's cost at one thread only (drop --threads)")
    time.perf_counter = time.process_time  # every timer of the bench loop
    from touchreg.app.cli import main

    sys.exit(main(["bench", *sys.argv[1:]]))
