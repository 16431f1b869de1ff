"""``touchreg replay LOG``: re-run a recorded session offline with other settings, and say what changed.

The recorded contacts and misses (after the session's undos and rejections) are fed to a fresh filter with the
log's settings overridden by the command line (``--method``, ``--particles``, ``--seed``, noise model,
tolerances). After every contact the replay's estimate and uncertainty are compared with those the
operator saw (the log's ``status`` events): the pose difference (reference point, rotation angle), the
95% bounds, and where each run first declared convergence. With another ``--method`` it also shows
where that method would have sent the operator next (the recorded contacts are what they are: the
replay cannot touch the part again). Without overrides the replay reproduces the session exactly.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.estimate import reference_in_robot
from ..core.pose import Pose
from ..core.rotations import relative_angle
from .session import Session, SessionSettings, parse_log


@dataclass
class ReplayStep:
    n_contacts: int
    contact_id: int
    original: dict | None  # the logged status (None if the log has none for this step)
    T_replay: np.ndarray
    translation_95: float
    rotation_95_deg: float
    p_within: float
    converged: bool
    d_translation: float | None  # |ref_replay - ref_original| (robot frame), mesh units
    d_rotation_deg: float | None
    suggestion: np.ndarray | None  # where the replay's method would touch next (object frame)


@dataclass
class ReplayResult:
    settings: SessionSettings
    original_settings: SessionSettings
    steps: list[ReplayStep]

    @property
    def converged_at(self) -> int | None:
        return next((s.n_contacts for s in self.steps if s.converged), None)

    @property
    def original_converged_at(self) -> int | None:
        return next((s.n_contacts for s in self.steps if s.original and s.original.get("converged")), None)


def _pose_difference(T_a: np.ndarray, T_b: np.ndarray, ref: np.ndarray) -> tuple[float, float]:
    """(distance between the reference point's robot positions, rotation angle in deg) of two
    object-in-robot transforms."""
    a, b = Pose.from_matrix(T_a).inverse(), Pose.from_matrix(T_b).inverse()  # object-from-robot
    da = reference_in_robot(a.rotation, a.translation, ref)
    db = reference_in_robot(b.rotation, b.translation, ref)
    return float(np.linalg.norm(da - db)), float(np.degrees(relative_angle(a.rotation, b.rotation)))


def replay(log: str | Path, suggest: bool | None = None, **overrides) -> ReplayResult:
    """Re-run the registration of ``log`` with ``overrides`` applied to its settings (see module doc)."""
    state = parse_log(log)
    if not state.contacts:
        raise ValueError(f"{log}: the log holds no contacts to replay")
    original = state.settings
    given = {k: v for k, v in overrides.items() if v is not None}
    settings = SessionSettings.from_dict({**original.to_dict(), **given})
    if suggest is None:
        suggest = settings.method != original.method or settings.selector_options != original.selector_options
    sess = Session(settings, log=None, load=False)
    sess.load_mesh(state.mesh_spec or settings.object)
    ref = sess.model.reference_point
    # A status is comparable when it was logged for the same contact sequence: same newest contact and
    # length (statuses logged before a rejection describe a sequence that still held the rejected contact).
    statuses = {(s.get("last_id"), s.get("n_contacts")): s for s in state.statuses}
    steps: list[ReplayStep] = []
    first, rest = state.contacts[0], state.contacts[1:]
    sess._next_id = first.id
    indicated = state.indicated_point if settings.mode == "human" else None
    sess.start(first.position, indicated, source=first.source, wrench=first.wrench, approach=first.approach,
               start=first.start)
    recs = [first, *rest]
    for k, rec in enumerate(recs):
        if k > 0:
            sess._next_id = rec.id
            sess.add_contact(rec.position, source=rec.source, wrench=rec.wrench, approach=rec.approach,
                             start=rec.start)
        # the misses after this contact, before the next: a status is logged after each, the last one for this step
        nxt = recs[k + 1].id if k + 1 < len(recs) else float("inf")
        for m in (m for m in state.misses if rec.id < m.id < nxt):
            sess._next_id = m.id
            sess.miss(m.start, m.direction, m.length, source=m.source)
        d = sess.view.derived
        T = d.estimate.T_robot_object
        orig = statuses.get((rec.id, k + 1))
        dt = dr = None
        if orig is not None:
            dt, dr = _pose_difference(T, np.asarray(orig["T_robot_object"], float), ref)
        sug = d.suggestion.point if (suggest and d.suggestion is not None) else None
        u = d.uncertainty
        steps.append(ReplayStep(k + 1, rec.id, orig, T, u.translation_95, u.rotation_95_deg, u.p_within, u.converged,
                                dt, dr, sug))
    return ReplayResult(settings, original, steps)


def print_result(res: ReplayResult, out=None) -> None:
    out = out or sys.stdout
    o, s = res.original_settings, res.settings
    changed = {k: (getattr(o, k), getattr(s, k)) for k in s.to_dict() if getattr(o, k) != getattr(s, k)}
    out.write("touchreg replay: " + (", ".join(f"{k} {a!r} -> {b!r}" for k, (a, b) in changed.items())
                                     or "same settings as recorded") + "\n")
    out.write(f"  {'#':>3} {'id':>4}  {'orig 95% t':>10} {'orig P':>7}  {'new 95% t':>9} {'new 95% r':>9} {'new P':>6}"
              f"  {'pose diff (t / deg)':>19}\n")
    for st in res.steps:
        ot = "-" if st.original is None else f"{st.original['translation_95']:.3f}"
        op = "-" if st.original is None else f"{st.original['p_within']:.3f}"
        diff = "-" if st.d_translation is None else f"{st.d_translation:.4f} / {st.d_rotation_deg:.4f}"
        out.write(f"  {st.n_contacts:3d} {st.contact_id:4d}  {ot:>10} {op:>7}  {st.translation_95:9.3f} "
                  f"{st.rotation_95_deg:9.3f} {st.p_within:6.3f}  {diff:>19}"
                  + ("" if st.suggestion is None else f"  next: {np.round(st.suggestion, 1).tolist()}") + "\n")
    last = res.steps[-1]
    out.write(f"\n  recorded: converged at contact {res.original_converged_at or 'never'}; "
              f"replay: converged at contact {res.converged_at or 'never'} (of {len(res.steps)})\n")
    if last.d_translation is not None:
        out.write(f"  final pose differs by {last.d_translation:.4f} units (reference point) and "
                  f"{last.d_rotation_deg:.4f} deg\n")
    out.write("  replay's final T_robot_object:\n")
    for row in last.T_replay:
        out.write("    " + "  ".join(f"{v:10.4f}" for v in row) + "\n")


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``touchreg replay LOG [--method M ...]`` (sets ``func=main``)."""
    p = subparsers.add_parser("replay", help="re-run a recorded session offline with other settings",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("log", type=Path, help="a session log (JSON lines) written by touchreg serve")
    p.add_argument("--method", default=None, help="touch selection method to compare")
    p.add_argument("--particles", type=int, default=None)
    p.add_argument("--particle-floor", type=int, default=None)
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--sigma-f", type=float, default=None)
    p.add_argument("--sigma-z", type=float, default=None)
    p.add_argument("--tol-translation", type=float, default=None)
    p.add_argument("--tol-rotation", type=float, default=None, help="degrees")
    p.add_argument("--units", choices=("mm", "cm", "m", "in"), default=None,
                   help="the mesh file's unit (default: the session's); e.g. a metre export recorded without --units")
    p.add_argument("--json", type=Path, default=None, help="also write the per-contact comparison here")
    p.set_defaults(func=main)
    return p


def main(args: argparse.Namespace | list[str] | None = None) -> int:
    if not isinstance(args, argparse.Namespace):
        parser = argparse.ArgumentParser(prog="touchreg")
        add_parser(parser.add_subparsers(dest="command"))
        argv = list(args) if args is not None else sys.argv[1:]
        args = parser.parse_args(["replay", *argv] if not argv or argv[0] != "replay" else argv)
    from .meshes import MeshLoadError

    if not args.log.is_file():
        print(f"touchreg replay: no such log: {args.log}", file=sys.stderr)
        return 2
    try:
        res = replay(args.log, method=args.method, particles=args.particles, particle_floor=args.particle_floor,
                     seed=args.seed, sigma_f=args.sigma_f, sigma_z=args.sigma_z, tol_translation=args.tol_translation,
                     tol_rotation_deg=args.tol_rotation, units=args.units)
    except (ValueError, MeshLoadError) as exc:
        print(f"touchreg replay: {exc}", file=sys.stderr)
        return 2
    print_result(res)
    if args.json:
        rows = [{"n_contacts": s.n_contacts, "id": s.contact_id, "T_replay": s.T_replay.tolist(),
                 "translation_95": s.translation_95, "rotation_95_deg": s.rotation_95_deg, "p_within": s.p_within,
                 "converged": s.converged, "d_translation": s.d_translation, "d_rotation_deg": s.d_rotation_deg,
                 "original": s.original} for s in res.steps]
        args.json.write_text(json.dumps({"settings": res.settings.to_dict(), "steps": rows}, indent=1))
    return 0
