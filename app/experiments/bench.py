"""``touchreg bench``: per-touch cost of the real registration loop, the closest-point kernel, and scaling.

Per case (object x mode x method) a world is drawn (``core.simulation.draw_world``, the same seed for every
method of an object), a filter initialized from its prior with the particle count held at ``J`` (default
3200: ``ParticleSchedule(initial=J, floor=J)``), one untimed warm-up touch (numba compilation, first-call
caches), then ``--touches`` contacts, each: ``selector.select_with_scores`` (timed: motion selection,
Algorithm 1 with M = 10, C = 5, K = J/10) -> ``World.touch`` (a miss is skipped) ->
``RBPF.update(contact, approach)`` (timed: the contact update, including resample-move when it happens).
Reported: median and 90th percentile of the update, the selection and their per-touch sum (ms).

Figures:

* kernel: ``MeshModel.query`` on the points the selection queries (the hypothetical contact rows
  ``p0_k + R_k u`` of the hit draws, ``B * K`` ~ 16 000 at J = 3200), in queries per second, against
  ``trimesh.proximity.closest_point`` on a random subsample of the same points (its R-tree built
  beforehand, not timed); ``kernel_vs_trimesh_ratio`` = kernel queries/s / trimesh queries/s; the
  unsigned distances of the two must agree (max abs difference printed).
* overhead ratio: selection time / the kernel time it contains, where the contained kernel time is
  (time of ``MeshModel.query`` on that selection's hypothetical rows) x the selection's IEKF passes (one query
  per pass of ``contact_update``; ``passes`` in each row) + in the auto mode the time of ``MeshModel.raycast`` on
  its M*C rays; median over touches. Everything else (the IEKF algebra, entropies, top-K, bookkeeping) is overhead.
* scaling: the per-touch total (kde, auto) on object A for several J, and on object A's surface
  resampled on finer grids (about 1k, 10k, 100k faces) at the main J.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ...core.filter import FilterConfig, ParticleSchedule
from ...core.prior import initialize
from ...core.simulation import Scenario, draw_world
from ..catalogue import METHODS, add_units_argument, get_model, get_scenario

DEFAULT_OBJECTS = ("A", "B", "C", "demo")
DEFAULT_PARTICLE_SCALING = (800, 3200, 12800)
QUICK_PARTICLE_SCALING = (800, 3200)
DEFAULT_FACE_SCALING = (1000, 10000, 100000)
QUICK_FACE_SCALING = (1000, 10000)
QUICK_TOUCHES = 3
A_CELLS = 10  # object A: a 10 x 10 grid of cells (core.objects.make_object_a)


def _paper_methods() -> tuple[str, ...]:
    from ...core.selection import PAPER_METHODS

    return tuple(PAPER_METHODS)


# ----------------------------------------------------------------------------------------------------
# One case: the timed registration loop
# ----------------------------------------------------------------------------------------------------


@dataclass
class CaseResult:
    """Timings (seconds, one entry per contact) of one object x mode x method."""

    object: str
    mode: str
    method: str
    J: int
    faces: int
    select_s: list[float] = field(default_factory=list)
    update_s: list[float] = field(default_factory=list)
    query_s: list[float] = field(default_factory=list)  # one MeshModel.query on the selection's rows
    raycast_s: list[float] = field(default_factory=list)  # MeshModel.raycast on its M*C rays (auto)
    rows: list[int] = field(default_factory=list)  # hypothetical rows of each selection
    passes: int = 3
    misses: int = 0
    resamples: int = 0
    last_rows: np.ndarray | None = None  # the last selection's hypothetical rows (kernel comparison)

    def summary(self) -> dict:
        sel, upd = np.array(self.select_s), np.array(self.update_s)
        tot = sel + upd
        out = {
            "object": self.object, "mode": self.mode, "method": self.method, "J": self.J, "faces": self.faces,
            "touches": len(upd), "misses": self.misses, "resamples": self.resamples,
            "update_ms_p50": _ms(upd, 50), "update_ms_p90": _ms(upd, 90),
            "select_ms_p50": _ms(sel, 50), "select_ms_p90": _ms(sel, 90),
            "total_ms_p50": _ms(tot, 50), "total_ms_p90": _ms(tot, 90),
            "rows_p50": float(np.median(self.rows)) if self.rows else None, "passes": self.passes,
            "kernel_ms_p50": None, "overhead_ratio": None,
        }
        if self.query_s:
            kern = self.passes * np.array(self.query_s) + np.array(self.raycast_s)
            out["query_ms_p50"] = _ms(np.array(self.query_s), 50)
            out["raycast_ms_p50"] = _ms(np.array(self.raycast_s), 50)
            out["kernel_ms_p50"] = _ms(kern, 50)
            out["overhead_ratio"] = float(np.median(sel / kern))
        return out


def _ms(x: np.ndarray, q: float) -> float | None:
    return float(1000.0 * np.percentile(x, q)) if len(x) else None


def hypothetical_rows(filt, scenario: Scenario, res) -> np.ndarray:
    """The points the first IEKF pass of a selection's hypothetical updates queries: for every hit draw
    ``(m, c)`` and every particle ``k`` of ``Y``, ``p0_k + R_k u_mc`` (``core.selection.hypothetical_entropies``
    with the displacements of ``core.selection.expected_displacements``), (B*K, 3)."""
    from ...core.selection import expected_displacements

    u, hit, _ = expected_displacements(filt, scenario, res.candidates, res.draws)
    ps = filt.particles
    Y = res.subset
    rows = ps.anchor[Y][None] + np.einsum("kab,nb->nka", ps.rotation[Y], u[hit])
    return np.ascontiguousarray(rows.reshape(-1, 3))


def _rays(filt, res) -> tuple[np.ndarray, np.ndarray]:
    """The M*C descent rays of an auto-mode selection (as ``expected_displacements`` casts them)."""
    ps = filt.particles
    q = res.draws
    offs = np.array([t.xy_offset for t in res.candidates], float)
    a_minus_c0 = np.concatenate([offs, np.full((len(offs), 1), filt.model.scale)], axis=1)
    Rq = ps.rotation[q]
    origin = ps.anchor[q] + np.einsum("mcab,mb->mca", Rq, a_minus_c0)
    return origin.reshape(-1, 3), (-Rq[..., :, 2]).reshape(-1, 3)


def _contained_kernel(filt, scenario: Scenario, res, out: CaseResult) -> None:
    """Time the kernel calls a selection contains (module docstring: overhead ratio)."""
    rows = hypothetical_rows(filt, scenario, res)
    model = filt.model
    t0 = time.perf_counter()
    if len(rows):
        model.query(rows)
    t1 = time.perf_counter()
    ray_s = 0.0
    if scenario.mode == "auto":
        o, d = _rays(filt, res)
        t2 = time.perf_counter()
        model.raycast(o, d)
        ray_s = time.perf_counter() - t2
    out.query_s.append(t1 - t0)
    out.raycast_s.append(ray_s)
    out.rows.append(len(rows))
    out.last_rows = rows


def run_case(model, scenario: Scenario, method: str, J: int, touches: int, seed: int, name: str = "",
             kernel: bool = True, tick=None, noise_model: str = "fixed") -> CaseResult:
    """The timed loop of one case (module docstring). ``tick()`` is called after every touch."""
    from ...core.noise import NoiseGrid
    from ...core.selection import PAPER_METHODS, make_selector

    rng = np.random.default_rng(seed)
    world, prior, c0 = draw_world(model, scenario, rng)
    config = FilterConfig(schedule=ParticleSchedule(initial=J, floor=J),
                          noise=NoiseGrid() if noise_model == "learned" else None)
    filt = initialize(model, prior, c0, config, rng, first_approach=world.first_approach)
    sel = make_selector(method)
    # The contained-kernel accounting (rows x passes + rays) describes Algorithm 1 as the paper runs it,
    # not the prescreened variants.
    kernel = kernel and method in PAPER_METHODS
    passes = sel.passes if sel.passes is not None else config.iekf_passes  # of the hypothetical updates
    out = CaseResult(name or "mesh", scenario.mode, method, J, int(model.n_faces), passes=passes)
    max_misses = 5 * touches + 10
    warm = True
    while len(out.update_s) < touches:
        t0 = time.perf_counter()
        res = sel.select_with_scores(filt, scenario, rng)
        t_sel = time.perf_counter() - t0
        contact = world.touch(res.touch)
        if contact is None:
            out.misses += 1
            if out.misses > max_misses:
                raise RuntimeError(f"{name}/{scenario.mode}/{method}: too many touches missed the object")
            continue
        if kernel and not warm:  # before the update: the state the selection saw
            _contained_kernel(filt, scenario, res, out)
        approach = world.approach(res.touch)
        t0 = time.perf_counter()
        report = filt.update(contact, approach)
        t_upd = time.perf_counter() - t0
        if warm:  # first touch: numba compilation and first-call caches, not timed
            warm = False
            continue
        out.select_s.append(t_sel)
        out.update_s.append(t_upd)
        out.resamples += int(report.resampled)
        if tick is not None:
            tick()
    return out


# ----------------------------------------------------------------------------------------------------
# The kernel against trimesh
# ----------------------------------------------------------------------------------------------------


def kernel_comparison(model, points: np.ndarray, trimesh_points: int = 2000, repeats: int = 3,
                      seed: int = 0) -> dict:
    """``MeshModel.query`` on ``points`` (best of ``repeats``) vs ``trimesh.proximity.closest_point`` on a
    random subsample of ``trimesh_points`` of them (per-point rates); max abs difference of the unsigned
    distances on the subsample."""
    import trimesh

    pts = np.ascontiguousarray(points, dtype=float)
    n = len(pts)
    best = np.inf
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        q = model.query(pts)
        best = min(best, time.perf_counter() - t0)
    rng = np.random.default_rng(seed)
    m = min(n, int(trimesh_points))
    idx = np.sort(rng.choice(n, m, replace=False)) if m < n else np.arange(n)
    kernel_qps = n / best
    out = {"faces": int(model.n_faces), "points": int(n), "kernel_seconds": float(best),
           "kernel_queries_per_s": float(kernel_qps), "trimesh_points": int(m)}
    if m == 0:
        return out
    mesh = trimesh.Trimesh(model.vertices, model.faces, process=False)
    trimesh.proximity.closest_point(mesh, pts[idx[:2]])  # builds the R-tree (not timed)
    t0 = time.perf_counter()
    _, dist, _ = trimesh.proximity.closest_point(mesh, pts[idx])
    t_tm = time.perf_counter() - t0
    unsigned = np.abs(q.distance[idx] + model.probe_radius)  # query's d = sd - r
    trimesh_qps = m / t_tm
    out.update(trimesh_seconds=float(t_tm), trimesh_queries_per_s=float(trimesh_qps),
               ratio=float(kernel_qps / trimesh_qps), max_abs_distance_diff=float(np.max(np.abs(unsigned - dist))))
    return out


# ----------------------------------------------------------------------------------------------------
# Meshes of a given size: object A's surface on a finer grid
# ----------------------------------------------------------------------------------------------------


def resampled_a(faces: int):
    """Object A's height field resampled on an ``n x n`` vertex grid and closed like A (vertical walls,
    flat base), with ``n - 1`` the multiple of A's 10 cells per side that gives about ``faces`` faces
    (``2 (n-1)^2`` on top, ``12 (n-1)`` walls and base: 1040, 10 640, 99 440 for 1k, 10k, 100k). Heights are
    read off A's surface by vertical rays; the finer grid refines A's (same diagonals), so the solid is
    exactly A's and only the face count changes."""
    import trimesh

    from ...core import objects

    a = get_model("A")
    cells = A_CELLS * max(1, int(round((-12 + np.sqrt(144 + 8 * faces)) / 4 / A_CELLS)))
    lo, hi = a.bounds
    xs = np.linspace(lo[0], hi[0], cells + 1)
    ys = np.linspace(lo[1], hi[1], cells + 1)
    x, y = np.meshgrid(xs, ys, indexing="ij")
    inset = 1e-9 * a.scale  # rays exactly on the rim graze the walls
    ox = np.clip(x.ravel(), lo[0] + inset, hi[0] - inset)
    oy = np.clip(y.ravel(), lo[1] + inset, hi[1] - inset)
    origins = np.stack([ox, oy, np.full(ox.shape, hi[2] + 1.0)], axis=1)
    hits = a.raycast(origins, np.array([0.0, 0.0, -1.0]))
    if not hits.hit.all():
        raise RuntimeError("resampling object A: a vertical ray missed its top")
    # height on the plane of the face hit, at the exact (x, y): the rim's inset does not shift it
    n = a.face_normals[hits.face]
    p = a.vertices[a.faces[hits.face, 0]]
    z = p[:, 2] - (n[:, 0] * (x.ravel() - p[:, 0]) + n[:, 1] * (y.ravel() - p[:, 1])) / n[:, 2]
    v = np.stack([x.ravel(), y.ravel(), z], axis=1)
    mesh = objects._close_heightfield(v, objects._grid_faces(cells + 1, cells + 1), float(lo[2]),
                                      np.array(objects.OBJECTS["A"].prior_centre))
    return trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)


def scenario_for_mesh(model, mesh, mode: str = "auto") -> Scenario:
    """Object A's scenario (prior centre, accessible faces from the mesh) for a resampled A."""
    from ...core import objects

    spec = objects.OBJECTS["A"]
    return Scenario.for_model(model, mode, center_xy=spec.prior_centre,
                              auto_faces=objects.accessible_faces(mesh, "automatic"),
                              human_faces=spec.accessible(mesh, "human"))


# ----------------------------------------------------------------------------------------------------
# The whole bench
# ----------------------------------------------------------------------------------------------------


@dataclass
class BenchOptions:
    objects: tuple[str, ...] = DEFAULT_OBJECTS
    modes: tuple[str, ...] = ("auto",)
    methods: tuple[str, ...] = ("weight", "gauss", "kde", "kde-heavy", "weight-targeted")
    touches: int = 12
    particles: int = 3200
    particle_scaling: tuple[int, ...] = DEFAULT_PARTICLE_SCALING
    face_scaling: tuple[int, ...] = DEFAULT_FACE_SCALING
    trimesh_points: int = 2000
    seed: int = 0
    threads: int = 1
    quick: bool = False
    units: str | None = None  # the mesh files' unit (--units); models are in mm
    noise_model: str = "fixed"  # the filter's noise model in the timed loop (fixed | learned)


def machine_info() -> dict:
    import numba

    info = {
        "platform": platform.platform(), "machine": platform.machine(), "processor": platform.processor(),
        "python": platform.python_version(), "cpu_count": os.cpu_count(),
        "numba_threads": numba.get_num_threads(), "numba": numba.__version__, "numpy": np.__version__,
        # other load on the machine at the end of the run (1, 5, 15 min averages): timings depend on it
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }
    try:
        info["numba_threading_layer"] = numba.threading_layer()
    except ValueError:  # only known once a parallel kernel has run
        info["numba_threading_layer"] = None
    try:
        import trimesh

        info["trimesh"] = trimesh.__version__
    except Exception:  # pragma: no cover - trimesh is a dependency
        pass
    return info


def _selector_shape(J: int) -> dict:
    from ...core.selection import make_selector

    s = make_selector("kde")
    return {"M": s.M, "C": s.C, "K": int(min(J, max(s.K_min, round(s.K_fraction * J))))}


def run_bench(opts: BenchOptions, log=None) -> dict:
    """All figures of the bench (the JSON document ``--json`` writes); progress to ``log`` (stderr)."""
    from tqdm import tqdm

    log = log if log is not None else sys.stderr
    kde_for_obj = "kde" if "kde" in opts.methods else opts.methods[0]
    main_mode = "auto" if "auto" in opts.modes else opts.modes[0]  # the per-object headline figures
    n_cases = len(opts.objects) * len(opts.modes) * len(opts.methods)
    extra_j = [J for J in opts.particle_scaling if not (J == opts.particles and "A" in opts.objects
                                                        and "auto" in opts.modes and "kde" in opts.methods)]
    total = opts.touches * (n_cases + len(extra_j) + len(opts.face_scaling))
    t_start = time.perf_counter()
    rows: list[dict] = []
    objects: dict[str, dict] = {}
    kernels: dict[str, dict] = {}
    ref_rows: dict[tuple[str, str], np.ndarray] = {}
    with tqdm(total=total, desc="touchreg bench", file=log, unit="touch", mininterval=0.1) as bar:
        def ticker(label: str):
            def tick() -> None:
                bar.set_postfix_str(label, refresh=False)
                bar.update()

            return tick

        for obj in opts.objects:
            model = get_model(obj, units=opts.units)
            for mode in opts.modes:
                scenario = get_scenario(obj, model, mode)
                for method in opts.methods:
                    res = run_case(model, scenario, method, opts.particles, opts.touches, opts.seed, obj,
                                   noise_model=opts.noise_model,
                                   tick=ticker(f"{obj}/{mode}/{method}"))
                    rows.append(res.summary())
                    if res.last_rows is not None and (method == "kde" or (obj, mode) not in ref_rows):
                        ref_rows[(obj, mode)] = res.last_rows
            pts = ref_rows.get((obj, main_mode))
            if pts is not None and len(pts):
                kernels[obj] = {"mode": main_mode, **kernel_comparison(model, pts, opts.trimesh_points,
                                                                      seed=opts.seed)}
            mine = [r for r in rows if r["object"] == obj]
            head = next(r for r in mine if r["mode"] == main_mode and r["method"] == kde_for_obj)
            objects[obj] = {
                "faces": int(model.n_faces), "mode": main_mode, "method": kde_for_obj,
                "total_ms_p50": head["total_ms_p50"], "total_ms_p90": head["total_ms_p90"],
                "kernel": kernels.get(obj),
                "modes": {mode: {r["method"]: {k: r[k] for k in r if k not in ("object", "mode", "method")}
                                 for r in mine if r["mode"] == mode} for mode in opts.modes},
            }

        # --- scaling in J (object A, auto, kde) --------------------------------------------------------
        j_rows = []
        a_model = get_model("A") if opts.particle_scaling else None
        for J in opts.particle_scaling:
            reuse = [r for r in rows if r["object"] == "A" and r["mode"] == "auto" and r["method"] == "kde"
                     and r["J"] == J]
            if reuse:
                j_rows.append(reuse[0])
                continue
            res = run_case(a_model, get_scenario("A", a_model, "auto"), "kde", J, opts.touches, opts.seed, "A",
                           tick=ticker(f"scaling J={J}"))
            j_rows.append(res.summary())

        # --- scaling in faces (object A resampled, auto, kde) ----------------------------------------------
        f_rows = []
        from ...core.geometry import MeshModel

        for F in opts.face_scaling:
            mesh = resampled_a(F)
            model = MeshModel(mesh)
            res = run_case(model, scenario_for_mesh(model, mesh), "kde", opts.particles, opts.touches, opts.seed,
                           f"A~{model.n_faces}", tick=ticker(f"scaling faces~{F}"))
            row = {**res.summary(), "target_faces": int(F), "build_seconds": float(model.build_time)}
            if res.last_rows is not None and len(res.last_rows):
                k = kernel_comparison(model, res.last_rows, trimesh_points=0)
                row["kernel_queries_per_s"] = k["kernel_queries_per_s"]
            f_rows.append(row)

    ratios = [k["ratio"] for k in kernels.values()]
    return {
        "command": "touchreg bench",
        "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        "machine": machine_info(),
        "settings": {
            "particles": opts.particles, **_selector_shape(opts.particles), "touches": opts.touches,
            "objects": list(opts.objects), "modes": list(opts.modes), "methods": list(opts.methods),
            "seed": opts.seed, "threads": opts.threads, "quick": opts.quick,
            "iekf_passes": FilterConfig().iekf_passes, "trimesh_points": opts.trimesh_points,
            "noise_model": opts.noise_model,
        },
        "objects": objects,
        "rows": rows,
        "kernel": kernels,
        # geometric mean over the benched objects (each object's figure is under "kernel")
        "kernel_vs_trimesh_ratio": float(np.exp(np.mean(np.log(ratios)))) if ratios else None,
        "scaling": {"particles": j_rows, "faces": f_rows},
        "seconds": time.perf_counter() - t_start,
    }


# ----------------------------------------------------------------------------------------------------
# Output
# ----------------------------------------------------------------------------------------------------


def _f(x, fmt: str = ".1f", width: int = 7) -> str:
    return f"{'-':>{width}s}" if x is None else f"{x:{width}{fmt}}"


def print_report(doc: dict, stream=None) -> None:
    out = stream or sys.stdout
    s, m = doc["settings"], doc["machine"]
    w = out.write
    load = m.get("load_average")
    w(f"touchreg bench  {doc['date']}  {m['platform']}, {m['cpu_count']} CPUs, {m['numba_threads']} numba "
      f"thread(s)" + (f", load average {load[0]:.1f} {load[1]:.1f} {load[2]:.1f}" if load else "") + "\n")
    w(f"J = {s['particles']} particles (held), M = {s['M']}, C = {s['C']}, K = {s['K']}, "
      f"{s['touches']} timed touches per case after 1 warm-up; ms per touch, median / 90th percentile\n\n")
    w(f"{'object':7s}{'mode':6s}{'method':16s}{'update':>8s}{'p90':>8s}{'select':>8s}{'p90':>8s}"
      f"{'total':>8s}{'p90':>8s}{'kernel':>8s}{'overhd':>8s}{'rows':>7s}{'miss':>5s}{'resmp':>6s}\n")
    for r in doc["rows"]:
        w(f"{r['object']:7s}{r['mode']:6s}{r['method']:16s}{_f(r['update_ms_p50'], width=8)}"
          f"{_f(r['update_ms_p90'], width=8)}{_f(r['select_ms_p50'], width=8)}{_f(r['select_ms_p90'], width=8)}"
          f"{_f(r['total_ms_p50'], width=8)}{_f(r['total_ms_p90'], width=8)}{_f(r['kernel_ms_p50'], width=8)}"
          f"{_f(r['overhead_ratio'], width=8)}{_f(r['rows_p50'], '.0f', 7)}{r['misses']:5d}{r['resamples']:6d}\n")
    w("  kernel = contained kernel time of the selection (query on its rows x IEKF passes + auto-mode rays);\n"
      "  overhd = selection time / kernel time (median over touches); rows = hypothetical rows per selection\n")
    if doc["kernel"]:
        w("\nclosest-point kernel (MeshModel.query) vs trimesh.proximity.closest_point, on the last kde "
          "selection's hypothetical rows\n")
        w(f"{'object':7s}{'faces':>7s}{'points':>8s}{'kernel q/s':>12s}{'trimesh q/s':>13s}{'(on pts)':>9s}"
          f"{'ratio':>8s}{'max|dd|':>10s}\n")
        for name, k in doc["kernel"].items():
            w(f"{name:7s}{k['faces']:7d}{k['points']:8d}{k['kernel_queries_per_s']:12.3g}"
              f"{k['trimesh_queries_per_s']:13.3g}{k['trimesh_points']:9d}{k['ratio']:8.1f}"
              f"{k['max_abs_distance_diff']:10.1e}\n")
        w(f"  trimesh timed on a random subsample of the points (R-tree built first, not timed), rates per point;"
          f"\n  kernel_vs_trimesh_ratio (geometric mean) = {doc['kernel_vs_trimesh_ratio']:.1f}\n")
    sc = doc["scaling"]
    if sc["particles"]:
        w("\nscaling in J (object A, auto, kde): ms per touch, median / p90\n")
        w(f"{'J':>7s}{'update':>8s}{'select':>8s}{'total':>8s}{'p90':>8s}\n")
        for r in sc["particles"]:
            w(f"{r['J']:7d}{_f(r['update_ms_p50'], width=8)}{_f(r['select_ms_p50'], width=8)}"
              f"{_f(r['total_ms_p50'], width=8)}{_f(r['total_ms_p90'], width=8)}\n")
    if sc["faces"]:
        w(f"\nscaling in mesh size (object A's surface resampled, auto, kde, J = {s['particles']}): ms per touch\n")
        w(f"{'faces':>7s}{'update':>8s}{'select':>8s}{'total':>8s}{'p90':>8s}{'kernel q/s':>12s}{'build s':>9s}\n")
        for r in sc["faces"]:
            w(f"{r['faces']:7d}{_f(r['update_ms_p50'], width=8)}{_f(r['select_ms_p50'], width=8)}"
              f"{_f(r['total_ms_p50'], width=8)}{_f(r['total_ms_p90'], width=8)}"
              f"{_f(r.get('kernel_queries_per_s'), '.3g', 12)}{r['build_seconds']:9.2f}\n")
    w(f"\n({doc['seconds']:.0f} s)\n")


# ----------------------------------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------------------------------

_HELP_EPILOG = """\
figures (ms per touch: median and 90th percentile over the timed touches):
  update    RBPF.update: IEKF on the new contact, batch re-linearization, resample-move when it happens
  select    selector.select_with_scores: Algorithm 1 (M = 10 candidates x C = 5 draws, K = J/10)
  total     update + select of the same touch
  kernel    the kernel time a selection contains: MeshModel.query on its hypothetical rows p0_k + R_k u
            (one query per IEKF pass of the selection: x its passes, 1) + in the auto mode MeshModel.raycast on its
            M*C descent rays
  overhead  select / kernel (median over touches): everything in the selection that is not a mesh query
  kernel_vs_trimesh_ratio  MeshModel.query queries/s over trimesh.proximity.closest_point queries/s on
            the same points (trimesh on a subsample, rates per point); the unsigned distances are
            compared (max abs difference printed)
  scaling   total per touch (kde, auto) on object A for several J, and on object A's surface resampled
            to about 1k, 10k, 100k faces
"""


def _csv(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def _ints(text: str) -> tuple[int, ...]:
    return tuple(int(t) for t in _csv(text))


def add_parser(sub) -> None:
    p = sub.add_parser("bench", help="time the registration loop, the closest-point kernel, and scaling",
                       description=__doc__, epilog=_HELP_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--objects", default=",".join(DEFAULT_OBJECTS), help="comma-separated: A, B, C, demo, mesh files")
    p.add_argument("--modes", default="auto", help="comma-separated: auto, human (default %(default)s)")
    p.add_argument("--methods", default="weight,gauss,kde,kde-heavy,weight-targeted",
                   help="comma-separated selection methods")
    p.add_argument("--touches", type=int, default=None, help=f"timed touches per case (default 12, --quick "
                                                             f"{QUICK_TOUCHES})")
    p.add_argument("--particles", type=int, default=3200, help="J, held constant (default %(default)s)")
    p.add_argument("--scale-particles", default=None,
                   help="J values of the scaling run, '' for none (default 800,3200,12800; --quick 800,3200)")
    p.add_argument("--scale-faces", default=None,
                   help="face counts of the mesh-size scaling, '' for none (default 1000,10000,100000; "
                        "--quick 1000,10000)")
    p.add_argument("--trimesh-points", type=int, default=2000, help="subsample trimesh is timed on")
    p.add_argument("--seed", type=int, default=0, help="world seed (the same for every method)")
    p.add_argument("--threads", type=int, default=1, help="numba threads (default 1, as simulate's workers)")
    p.add_argument("--quick", action="store_true", help="small run: fewer touches, J scaling 800,3200 only")
    p.add_argument("--noise-model", choices=("fixed", "learned"), default="fixed",
                   help="the filter's noise model in the timed loop (docs/design.md, Learned noise)")
    p.add_argument("--json", type=Path, default=None, help="write all figures to this file")
    add_units_argument(p)
    p.set_defaults(func=main)


def _error(msg: str) -> int:
    print(f"touchreg bench: {msg}", file=sys.stderr)
    return 2


def options_from_args(args) -> BenchOptions | str:
    """Validated options, or a one-line error message."""
    from ...core import objects as known
    from ..meshes import MeshLoadError, resolve_mesh_path

    objs = _csv(args.objects)
    if not objs:
        return "no objects given"
    for o in objs:
        if o not in known.OBJECTS and not resolve_mesh_path(o).exists():
            return f"unknown object {o!r}; choose from {', '.join(known.OBJECTS)} or a mesh file"
        try:
            get_model(o, units=args.units)
        except MeshLoadError as e:
            return str(e)
    modes = _csv(args.modes)
    bad = [m for m in modes if m not in ("auto", "human")]
    if bad or not modes:
        return f"unknown mode {bad[0] if bad else ''!r}; choose from auto, human"
    methods = _csv(args.methods)
    timed = [m for m in METHODS if m != "random"]  # the timed loop needs Algorithm 1's scores
    bad = [m for m in methods if m not in timed]
    if bad or not methods:
        return f"unknown method {bad[0] if bad else ''!r}; choose from {', '.join(timed)}"
    touches = args.touches if args.touches is not None else (QUICK_TOUCHES if args.quick else 12)
    try:
        js = _ints(args.scale_particles) if args.scale_particles is not None else (
            QUICK_PARTICLE_SCALING if args.quick else DEFAULT_PARTICLE_SCALING)
        fs = _ints(args.scale_faces) if args.scale_faces is not None else (
            QUICK_FACE_SCALING if args.quick else DEFAULT_FACE_SCALING)
    except ValueError:
        return "--scale-particles and --scale-faces take comma-separated integers"
    if touches < 1 or args.particles < 10 or any(j < 10 for j in js) or any(f < 50 for f in fs):
        return "need --touches >= 1, particle counts >= 10, face counts >= 50"
    return BenchOptions(tuple(objs), tuple(modes), tuple(methods), touches, args.particles, js, fs,
                        args.trimesh_points, args.seed, args.threads, args.quick, args.units, args.noise_model)


def main(args: argparse.Namespace) -> int:
    import numba

    opts = options_from_args(args)
    if isinstance(opts, str):
        return _error(opts)
    if not 1 <= opts.threads <= numba.config.NUMBA_NUM_THREADS:
        return _error(f"--threads must be in 1..{numba.config.NUMBA_NUM_THREADS}")
    previous = numba.get_num_threads()
    numba.set_num_threads(opts.threads)
    try:
        doc = run_bench(opts)
    finally:  # main() may run inside another process (tests): leave its thread count as it was
        numba.set_num_threads(previous)
    print_report(doc)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(doc, indent=1))
        print(f"wrote {args.json}")
    return 0
