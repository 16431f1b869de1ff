"""The ``touchreg`` command line."""

from __future__ import annotations

import os

# Small matrices everywhere: threaded BLAS only adds contention on a shared 2-core machine.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import sys  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="touchreg", description=__doc__)
    sub = parser.add_subparsers(dest="command")
    from . import cell_noise, meshes, replay, sensor_cli
    from .experiments import bench, demo, figures, simulate, table
    from .web import server

    server.add_parser(sub)
    replay.add_parser(sub)
    demo.add_parser(sub)
    simulate.add_parser(sub)
    table.add_parser(sub)
    figures.add_parser(sub)
    meshes.add_parser(sub)
    sensor_cli.add_parser(sub)
    bench.add_parser(sub)
    cell_noise.add_parser(sub)
    args = parser.parse_args(argv)
    if args.command is None:
        # The main job with no arguments: the web app on the demo part with simulated hardware.
        args = parser.parse_args(["serve"])
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
