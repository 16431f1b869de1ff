"""core.warmup: the miniature registration runs every stage and leaves the caller's thread count alone."""

from __future__ import annotations

import numba
from touchreg.core.warmup import tiny_model, warmup


def test_warmup_runs_every_stage_and_restores_threads():
    threads = numba.get_num_threads()
    seen: list[str] = []
    times = warmup(methods=("random", "weight"), modes=("auto",), progress=seen.append)
    assert numba.get_num_threads() == threads
    expected = {"filter auto, 1 thread", "random auto, 1 thread", "weight auto, 1 thread"}
    if threads > 1:
        expected |= {f"{s} auto, {threads} threads" for s in ("filter", "random", "weight")}
    assert set(times) == expected and seen == list(times)
    assert all(t >= 0 for t in times.values())
    # the estimate's and the stopping rule's kernels too (the app runs them after every contact)
    from touchreg.core import _filter_kernels as FK

    kernels = [FK.mode_kernel, FK.loo_inlier_serial] + ([FK.loo_inlier] if threads > 1 else [])
    assert all(k.signatures for k in kernels)


def test_tiny_model_is_a_closed_solid_with_a_grid():
    model = tiny_model()
    assert model.watertight and model.n_faces == 80
    assert model.grid_stats["band_cells"] > 0
