"""Compile every numba kernel the registration loop runs, ahead of its first use, on a tiny mesh.

numba compiles each kernel on its first call (``cache=True`` keeps the machine code on disk afterwards): on a
fresh install the first Start and the first confirms of the web app would otherwise wait for the compiler
(tens of seconds each). :func:`warmup` runs a miniature registration instead -- a small solid, a few hundred
particles, one selection per method and mode, contact updates with resample-move forced -- so that every
kernel and specialization the filter and the selection use is compiled (or loaded from the cache) before the
operator needs it. It is meant to run in a background thread at server start; ``progress(label)`` is called
before each stage (e.g. to show "compiling kernels: selection kde").

Both twins of every kernel are compiled: the serial ones with ``numba.set_num_threads(1)`` (thread-local in
numba, so the calling thread's setting is restored afterwards), the parallel ones with the thread count the
caller had, on batches large enough to pick them.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable

import numba
import numpy as np
import trimesh

from .estimate import estimate_pose, uncertainty
from .filter import FilterConfig, ParticleSchedule
from .geometry import MeshModel
from .prior import initialize
from .simulation import RandomSelector, Scenario, draw_world


def tiny_model(probe_radius: float = 1.0) -> MeshModel:
    """A closed 80-face solid of the shipped parts' size (a flattened icosphere, 60 x 60 x 24 units)."""
    mesh = trimesh.creation.icosphere(subdivisions=1, radius=30.0)
    mesh.apply_scale([1.0, 1.0, 0.4])
    return MeshModel(mesh, probe_radius=probe_radius)


def warmup(methods: Iterable[str] | None = None, modes: Iterable[str] = ("auto", "human"),
           progress: Callable[[str], None] | None = None, seed: int = 0) -> dict[str, float]:
    """Compile the kernels of ``methods`` (default: ``random`` and every name in ``selection.METHODS``) in both
    modes, serial and parallel twins; returns seconds per stage (a few seconds when numba's cache is warm)."""
    from .selection import METHODS, make_selector

    methods = ("random", *METHODS) if methods is None else tuple(methods)
    threads = numba.get_num_threads()
    times: dict[str, float] = {}
    model = tiny_model()
    rng = np.random.default_rng(seed)
    # serial twins (one thread, ~100 particles), then the parallel ones (the caller's threads, rows >= 256)
    passes = [(1, 120)] + ([(threads, 800)] if threads > 1 else [])
    try:
        for n_threads, J in passes:
            numba.set_num_threads(n_threads)
            for mode in modes:
                scenario = Scenario.for_model(model, mode)
                world, prior, c0 = draw_world(model, scenario, rng)
                # ess_threshold 1: every update resamples and moves (the resample-move kernels compile too)
                config = FilterConfig(schedule=ParticleSchedule(initial=J, floor=J), ess_threshold=1.0)
                t0 = time.perf_counter()
                label = f"filter {mode}, {n_threads} thread{'s' if n_threads > 1 else ''}"
                if progress is not None:
                    progress(label)
                filt = initialize(model, prior, c0, config, rng, first_approach=world.first_approach)
                uncertainty(filt, estimate_pose(filt))  # the estimate and the stopping rule after every contact
                times[label] = time.perf_counter() - t0
                for method in methods:
                    label = f"{method} {mode}, {n_threads} thread{'s' if n_threads > 1 else ''}"
                    if progress is not None:
                        progress(label)
                    t0 = time.perf_counter()
                    selector = RandomSelector() if method == "random" else make_selector(method)
                    for _ in range(2):  # a second contact: the re-linearization then has a history
                        touch = selector.select(filt, scenario, rng)
                        contact = world.touch(touch)
                        if contact is not None:
                            filt.update(contact, world.approach(touch))
                    times[label] = time.perf_counter() - t0
    finally:
        numba.set_num_threads(threads)
    return times
