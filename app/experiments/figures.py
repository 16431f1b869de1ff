"""Figures of the paper, as PNG files: ``touchreg figure NAME --out DIR``.

``FIGURES`` maps a figure name to the function that draws it; each function takes the output
directory first and keyword options after, and returns the paths it wrote. ``add_parser`` gives
every entry of ``FIGURES`` its own sub-command (with the options listed in ``FIGURE_OPTIONS``), so a
new figure is one function plus one entry in each dict.

Matplotlib is used through its object API on an Agg canvas (no pyplot, no global backend switch).
"""

from __future__ import annotations

import argparse
import inspect
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from touchreg.core.entropy_testdist import (
    BOX_HALF_WIDTH,
    FIG2_N_HEAVY,
    FIG2_SIGMA,
    LARGE_SCALE_EPS,
    LARGE_SCALE_L,
    SMALL_SCALE_EPS,
    SMALL_SCALE_L,
    Fig2Sweep,
    fig2_sweep,
    mixture_density,
)

_ROWS = (
    # (letter, estimator, methods drawn, title)
    ("a", "weight", ("I",), "weight-based (11), sampling I, + log(A/N_I): a Monte Carlo Shannon estimate"),
    ("b", "gauss", ("I", "II"), "single Gaussian (6): blind to ε, grows with l"),
    (
        "c",
        "kde",
        ("I", "II"),
        f"KDE (9), Gaussian kernel n = 2, σ = {FIG2_SIGMA}, proper constant: follows the Shannon entropy",
    ),
    (
        "d",
        "kde-heavy",
        ("I", "II"),
        f"KDE (9), heavy-tailed kernel n = {FIG2_N_HEAVY}, σ = {FIG2_SIGMA}, proper constant: responds to ε and to l",
    ),
    ("e", "weight", ("II",), "weight-based (11), sampling II ('resampled'), same shift as a: constant"),
)
_STYLE = {"I": dict(color="tab:blue", marker="o"), "II": dict(color="tab:orange", marker="s")}


def figure_fig2(
    out_dir: Path | str,
    seed: int = 0,
    n_samples: int | tuple[int, int] = (10000, 4000),
    n_points: tuple[int, int] = (24, 21),
) -> list[Path]:
    """Paper Fig. 2: entropy estimates of the four-Gaussian mixture vs. the true Shannon entropy.

    Writes ``fig2.png`` (rows a-e: estimator per row, small-scale sweep left, large-scale right, with
    the true Shannon entropy on the same axes and the same y-range within a row; row f: example
    distributions) and ``fig2_slopes.png`` (all estimators on one axis per sweep, each shifted to the
    truth's mean, since only the slopes matter for motion selection). ``n_samples`` is the number of
    particles for sampling methods I and II (one int: both); ``n_points`` the sweep resolutions.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ns = (n_samples, n_samples) if isinstance(n_samples, int) else tuple(n_samples)
    small = fig2_sweep(SMALL_SCALE_L, np.linspace(*SMALL_SCALE_EPS, n_points[0]), seed, ns)
    large = fig2_sweep(np.linspace(*LARGE_SCALE_L, n_points[1]), LARGE_SCALE_EPS, seed, ns)
    paths = [out / "fig2.png", out / "fig2_slopes.png"]
    _draw_fig2(small, large, ns, seed).savefig(paths[0], dpi=110)
    _draw_fig2_slopes(small, large, ns).savefig(paths[1], dpi=110)
    return paths


def _draw_fig2(small: Fig2Sweep, large: Fig2Sweep, ns: tuple[int, int], seed: int) -> Figure:
    fig = Figure(figsize=(12, 19), layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(6, 1, height_ratios=[1, 1, 1, 1, 1, 0.95])
    xlabels = (f"ε  (small-scale: l = {SMALL_SCALE_L:g})", f"l  (large-scale: ε = {LARGE_SCALE_EPS:g})")
    for r, (letter, key, methods, title) in enumerate(_ROWS):
        axes = grid[r].subgridspec(1, 2).subplots(sharey=True)
        for ax, sweep, xlabel in zip(axes, (small, large), xlabels, strict=True):
            ax.plot(sweep.x, sweep.true, "k--", lw=2, label="true Shannon entropy (quadrature)")
            if key == "kde":
                ax.plot(sweep.x, sweep.kde_limit, ":", color="0.45", lw=2, label="KDE limit  −∫ f log(f∗k)")
            for m in methods:
                ax.plot(sweep.x, sweep.est[key][m], ms=3.5, lw=1.3, label=f"sampling {m}", **_STYLE[m])
            ax.set_xlabel(xlabel)
            ax.grid(alpha=0.3)
        axes[0].set_ylabel("entropy (nats)")
        axes[0].set_title(f"{letter}.  {title}", loc="left", fontsize=10.5)
        axes[1].legend(fontsize=8, loc="lower right")
    # Row f: example distributions, three of each experiment.
    examples = [(SMALL_SCALE_L, e) for e in (0.4, 1.2, 2.5)] + [(l, LARGE_SCALE_EPS) for l in (2.0, 10.0, 20.0)]
    axes = grid[5].subgridspec(1, 6).subplots()
    g = np.linspace(-BOX_HALF_WIDTH, BOX_HALF_WIDTH, 301)
    xy = np.stack(np.meshgrid(g, g, indexing="xy"), axis=-1)
    for i, (ax, (l, eps)) in enumerate(zip(axes, examples, strict=True)):
        ax.imshow(mixture_density(xy, l, eps), extent=(g[0], g[-1], g[0], g[-1]), origin="lower", cmap="magma")
        ax.set_title(f"{i + 1}:  l = {l:g}, ε = {eps:g}", fontsize=9)
        ax.set_xticks([-10, 0, 10])
        ax.set_yticks([-10, 0, 10] if i == 0 else [])
    axes[0].set_ylabel("f.  examples")
    fig.suptitle(
        "Fig. 2 — entropy estimates of a mixture of four Gaussians (corners of a square of side l, std ε)\n"
        f"sampling I: {ns[0]} uniform particles in the box [−{BOX_HALF_WIDTH:g}, {BOX_HALF_WIDTH:g}]² "
        f"(area A), weights ∝ f;  sampling II: {ns[1]} draws from f, equal weights;  seed {seed}.\n"
        "All curves in nats, on the same axes as the true entropy. KDE under sampling I sits slightly lower:\n"
        "the self term w_j k(0) of eq. 9 weighs more when particles are sparse (it vanishes as N grows).",
        fontsize=10.5,
    )
    return fig


def _draw_fig2_slopes(small: Fig2Sweep, large: Fig2Sweep, ns: tuple[int, int]) -> Figure:
    fig = Figure(figsize=(12, 5), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 2, sharey=True)
    curves = (
        ("a. weight, sampling I", "weight", "I", "tab:blue"),
        ("b. single Gaussian", "gauss", "II", "tab:red"),
        ("c. KDE n=2", "kde", "II", "tab:green"),
        ("d. KDE heavy n=0.5", "kde-heavy", "II", "tab:purple"),
        ("e. weight, sampling II", "weight", "II", "tab:gray"),
    )
    for ax, sweep, xlabel in zip(axes, (small, large), ("ε  (l = 10)", "l  (ε = 1)"), strict=True):
        ax.plot(sweep.x, sweep.true - sweep.true.mean(), "k--", lw=2.5, label="true Shannon entropy")
        for label, key, m, color in curves:
            y = sweep.est[key][m]
            ax.plot(sweep.x, y - y.mean(), color=color, lw=1.6, label=label)
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("entropy − its mean over the sweep (nats)")
    axes[0].set_title("small-scale variation", loc="left")
    axes[1].set_title("large-scale variation", loc="left")
    axes[1].legend(fontsize=8.5, loc="lower right")
    fig.suptitle(
        "Fig. 2, slopes only: every estimate shifted to zero mean per sweep (sampling II for b–d; "
        f"N = {ns[0]} / {ns[1]})",
        fontsize=11,
    )
    return fig


_METHOD_STYLE = {
    "random": dict(color="black", ls="--"),
    "weight": dict(color="tab:blue"),
    "gauss": dict(color="tab:red"),
    "kde": dict(color="tab:green"),
    "kde-heavy": dict(color="tab:purple"),
    "kde-targeted": dict(color="tab:orange"),
    "eig": dict(color="tab:cyan"),
    "weight-targeted": dict(color="tab:brown"),
}
_MODE_TITLES = {
    "auto": "a. simulations of automatic registration",
    "human": "b. simulations of human-guided registration",
}


def error_curves(trials: list[dict], length: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-contact translation and rotation errors of ``trials`` as (N, L) arrays, plus (L,) the number
    of trials still running at each contact count. Entry ``i`` is the error after ``i + 1`` contacts; a
    trial that ended earlier carries its last error forward."""
    L = length or max(len(t["errors_translation"]) for t in trials)
    et = np.empty((len(trials), L))
    er = np.empty((len(trials), L))
    for i, t in enumerate(trials):
        a, b = np.asarray(t["errors_translation"][:L], float), np.asarray(t["errors_rotation_deg"][:L], float)
        et[i, : len(a)], et[i, len(a):] = a, a[-1]
        er[i, : len(b)], er[i, len(b):] = b, b[-1]
    running = np.array([sum(len(t["errors_translation"]) > k for t in trials) for k in range(L)])
    return et, er, running


def figure_fig6(out_dir: Path | str, table_dir: Path | str | None = None) -> list[Path]:
    """Paper Fig. 6: mean translation and rotation error vs number of contacts, every method.

    Reads the per-trial records of ``touchreg table`` (``table1_trials.json`` in ``table_dir``, default
    ``out_dir``) and writes ``fig6_<mode>.png`` per mode: one column per object, translation error on top,
    rotation error below, one curve per method (log scale; the tolerances dashed). Trials that stopped
    early (``--stop truth`` or declared convergence) carry their last error forward, which the plot says.
    """
    import json

    out = Path(out_dir)
    src = Path(table_dir) if table_dir is not None else out
    path = src / "table1_trials.json" if src.is_dir() else src
    if not path.exists():
        raise FileNotFoundError(f"no table records at {path}: run `touchreg table --out {src}` first")
    data = json.loads(path.read_text())
    trials, meta = data["trials"], data.get("meta", {})
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    modes = list(dict.fromkeys(t["mode"] for t in trials))
    for mode in modes:
        mt = [t for t in trials if t["mode"] == mode]
        objects = list(dict.fromkeys(t["object"] for t in mt))
        methods = list(dict.fromkeys(t["method"] for t in mt))
        fig = Figure(figsize=(max(4.6 * len(objects), 8.0), 7.6), layout="constrained")
        FigureCanvasAgg(fig)
        axes = np.asarray(fig.subplots(2, len(objects), squeeze=False))
        for j, obj in enumerate(objects):
            ot = [t for t in mt if t["object"] == obj]
            L = max(len(t["errors_translation"]) for t in ot)
            x = np.arange(1, L + 1)
            for m in methods:
                cell = [t for t in ot if t["method"] == m]
                if not cell:
                    continue
                et, er, running = error_curves(cell, L)
                style = _METHOD_STYLE.get(m, {})
                label = f"{m} (N={len(cell)})"
                axes[0, j].plot(x, et.mean(axis=0), lw=1.6, label=label, **style)
                axes[1, j].plot(x, er.mean(axis=0), lw=1.6, label=label, **style)
            tol_t, tol_r = meta.get("tol_translation", 1.0), meta.get("tol_rotation_deg", 1.0)
            axes[0, j].axhline(tol_t, color="0.5", ls=":", lw=1)
            axes[1, j].axhline(tol_r, color="0.5", ls=":", lw=1)
            axes[0, j].set_title(f"object {obj}")
            axes[1, j].set_xlabel("number of contacts")
            for ax in axes[:, j]:
                ax.set_yscale("log")
                ax.grid(alpha=0.3, which="both")
                ax.set_xlim(1, L)
        axes[0, 0].set_ylabel("mean translation error (units)")
        axes[1, 0].set_ylabel("mean rotation error (deg)")
        axes[0, -1].legend(fontsize=8, loc="upper right")
        stop = meta.get("stop", "declared")
        fig.suptitle(
            f"Fig. 6{_MODE_TITLES.get(mode, mode)[:1]} — {_MODE_TITLES.get(mode, mode)[3:]}\n"
            "mean error vs number of contacts, the same trial seeds for every method\n"
            f"trials end at stop = {stop}: a trial that ended earlier carries its last error forward; "
            "dotted: the tolerances",
            fontsize=10.5,
        )
        p = out / f"fig6_{mode}.png"
        fig.savefig(p, dpi=110)
        paths.append(p)
    return paths


def figure_bench(out_dir: Path | str, bench_json: list[Path] | None = None) -> list[Path]:
    """Per-touch cost from ``touchreg bench --json`` files: update + selection per object and method, and scaling.

    ``bench_json``: one or more JSON files of ``touchreg bench`` (default: ``docs/results/bench.json`` and
    ``bench_2threads.json`` relative to the working directory), drawn side by side and labelled by their
    numba thread count. Writes ``bench.png``: top row, median update (dark) + selection (light) per touch for
    every object and method of each file, the 40 ms line; bottom row, total per touch against J and against
    the face count (log-log, with a slope-1 guide for J).
    """
    import json

    out = Path(out_dir)
    default = [Path("docs/results/bench.json"), Path("docs/results/bench_2threads.json")]
    paths = [Path(p) for p in (bench_json or default)]
    docs = []
    for p in paths:
        if not p.exists():
            raise FileNotFoundError(f"no benchmark at {p}: run `touchreg bench --json {p}` first")
        docs.append(json.loads(p.read_text()))
    out.mkdir(parents=True, exist_ok=True)
    n = len(docs)
    fig = Figure(figsize=(max(6.0 * n, 9.0), 8.4), layout="constrained")
    FigureCanvasAgg(fig)
    axes = np.asarray(fig.subplots(2, max(n, 2), squeeze=False))
    for i, doc in enumerate(docs):
        ax = axes[0, i]
        threads = doc.get("settings", {}).get("threads", "?")
        rows = [(obj, mode, meth, r) for obj, o in doc["objects"].items() for mode, ms in o["modes"].items()
                for meth, r in ms.items()]
        x = np.arange(len(rows))
        upd = np.array([r["update_ms_p50"] for *_, r in rows])
        sel = np.array([r["select_ms_p50"] for *_, r in rows])
        colors = [_METHOD_STYLE.get(m, {}).get("color", "0.4") for _, _, m, _ in rows]
        ax.bar(x, upd, color=colors, edgecolor="k", lw=0.4)
        ax.bar(x, sel, bottom=upd, color=colors, alpha=0.45, edgecolor="k", lw=0.4)
        ax.scatter(x, [r["total_ms_p50"] for *_, r in rows], marker="_", s=160, color="k", zorder=3,
                   label="median of the per-touch total (bars: median update, dark, + median selection, light)")
        ax.axhline(40.0, color="tab:red", ls="--", lw=1)
        ax.legend(fontsize=7, loc="upper left")
        ax.set_xticks(x, [f"{o} {m}" for o, _, m, _ in rows], rotation=70, fontsize=7)
        ax.set_ylabel("ms per touch (median): update + selection")
        ax.set_title(f"{threads} numba thread(s), J = {doc['settings']['particles']}, {doc.get('date', '')[:10]}",
                     fontsize=9)
        ax.grid(alpha=0.3, axis="y")
    for i in range(n, axes.shape[1]):
        axes[0, i].axis("off")
    axJ, axF = axes[1, 0], axes[1, 1]
    for doc in docs:
        threads = doc.get("settings", {}).get("threads", "?")
        sc = doc.get("scaling", {})
        if sc.get("particles"):
            J = np.array([r["J"] for r in sc["particles"]], float)
            t = np.array([r["total_ms_p50"] for r in sc["particles"]])
            axJ.loglog(J, t, "o-", label=f"total, {threads} thread(s)")
            axJ.loglog(J, [r["update_ms_p50"] for r in sc["particles"]], "s:", label=f"update, {threads} thread(s)")
            axJ.loglog(J, t[0] * J / J[0], color="0.6", lw=0.8)  # linear in J, through the first point
        if sc.get("faces"):
            F = [r["faces"] for r in sc["faces"]]
            axF.loglog(F, [r["total_ms_p50"] for r in sc["faces"]], "o-", label=f"total, {threads} thread(s)")
    axJ.set_xlabel("particles J (K = J/10)")
    axJ.set_ylabel("ms per touch (median), kde, object A")
    axJ.set_title("scaling in J (grey: linear through the first point)", fontsize=9)
    axF.set_xlabel("faces (object A's surface resampled)")
    axF.set_title("scaling in mesh size, J = 3200", fontsize=9)
    for ax in (axJ, axF):
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    fig.suptitle("touchreg bench: the real select → touch → update loop, ms per touch", fontsize=11)
    p = out / "bench.png"
    fig.savefig(p, dpi=110)
    return [p]


FIGURES: dict[str, Callable[..., list[Path]]] = {"fig2": figure_fig2, "fig6": figure_fig6, "bench": figure_bench}


@dataclass(frozen=True)
class FigureOption:
    """A command-line option of one figure; ``dest`` must be a keyword of the figure's function."""

    flag: str
    dest: str
    kwargs: dict


FIGURE_OPTIONS: dict[str, list[FigureOption]] = {
    "fig2": [
        FigureOption(
            "--n-samples",
            "n_samples",
            dict(
                type=int,
                nargs=2,
                metavar=("N_I", "N_II"),
                default=argparse.SUPPRESS,
                help="particles for sampling methods I and II (default 10000 4000)",
            ),
        ),
    ],
    "fig6": [
        FigureOption(
            "--from",
            "table_dir",
            dict(type=Path, default=argparse.SUPPRESS,
                 help="directory of a `touchreg table` run (its table1_trials.json); default: --out"),
        ),
    ],
    "bench": [
        FigureOption(
            "--from",
            "bench_json",
            dict(type=Path, nargs="+", default=argparse.SUPPRESS,
                 help="`touchreg bench --json` file(s) (default docs/results/bench.json bench_2threads.json)"),
        ),
    ],
}


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``touchreg figure NAME --out DIR [--seed S] [figure options]``, one NAME per FIGURES."""
    parser = subparsers.add_parser(
        "figure",
        help="draw a figure of the paper as PNG",
        description="Draw a figure of the paper as PNG file(s) into --out; prints the paths written.",
    )
    names = parser.add_subparsers(dest="figure", required=True, metavar="NAME")
    for name, make in FIGURES.items():
        doc = (inspect.getdoc(make) or name).splitlines()[0]
        p = names.add_parser(name, help=doc, description=doc)
        p.add_argument("--out", type=Path, required=True, help="output directory (created if missing)")
        p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
        for opt in FIGURE_OPTIONS.get(name, []):
            p.add_argument(opt.flag, dest=opt.dest, **opt.kwargs)
        p.set_defaults(func=_run_figure, figure_func=make)
    return parser


def _run_figure(args: argparse.Namespace) -> int:
    make = args.figure_func
    accepted = inspect.signature(make).parameters
    kwargs = {k: v for k, v in vars(args).items() if k in accepted and k != "out_dir"}
    for path in make(args.out, **kwargs):
        print(path)
    return 0
