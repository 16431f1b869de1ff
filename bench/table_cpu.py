"""``touchreg table`` with its trial timer on this process's CPU time and one numba thread, for a shared machine.

    python bench/table_cpu.py [touchreg table options] --workers 1 --out DIR

With one worker the trials run in this process, so each trial's ``seconds`` (``time.perf_counter`` in
``core.simulation.run_trial``) becomes the CPU time its work took, as ``bench/bench_cpu.py`` does for the bench; one
numba thread, as in the table's pool workers (two threads' CPU time would count their waits on each other). Uses
only the ``touchreg`` command line, so it runs an older commit's install the same way:
``(cd OLD && .venv/bin/python NEW/bench/table_cpu.py ...)``.
"""

from __future__ import annotations

import os
import sys
import time

if __name__ == "__main__":
    args = sys.argv[1:]
    workers = args[args.index("--workers") + 1] if "--workers" in args[:-1] else None
    if workers != "1":
        sys.exit("table_cpu.py: the trials must run in this process (--workers 1)")
    os.environ["NUMBA_NUM_THREADS"] = "1"  # before numba is imported
    time.perf_counter = time.process_time  # the trial timer
    from touchreg.app.cli import main

    sys.exit(main(["table", *sys.argv[1:]]))
