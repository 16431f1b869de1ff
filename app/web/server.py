"""``touchreg serve``: build the session, the rig and the viser server from the command line, lock the
server down, and run the web app until stopped."""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ...core.selection import DEFAULT_METHOD
from ...core.simulation import APPROACHES
from ...hardware.errors import HardwareError
from ..catalogue import METHODS, add_units_argument
from ..meshes import MeshLoadError
from ..rig import Workspace, hardware_rig, simulated_rig
from ..session import Session, SessionError, SessionSettings
from ..session.model import NOISE_MODELS
from . import __doc__ as PACKAGE_DOC
from . import security

if TYPE_CHECKING:  # viser loads on ``serve`` only: the other subcommands start faster without it
    import viser

    from .app import WebApp

def default_log_path() -> Path:
    base = Path(os.environ.get("XDG_STATE_HOME") or Path.home() / ".local" / "state") / "touchreg" / "sessions"
    return base / time.strftime("session-%Y%m%d-%H%M%S.jsonl")


def lock_down(server: viser.ViserServer) -> None:
    """No public share tunnel, whatever a client sends: the request handler is removed (not only the
    button hidden) and the method that opens one does nothing."""
    from viser import _messages

    try:
        server._websock_server.unregister_handler(_messages.ShareUrlRequest)
    except (AssertionError, KeyError):
        pass
    server.request_share_url = lambda verbose=True: None
    server.gui.configure_theme(show_share_button=False)  # the web app's theme keeps it hidden


def open_server(host: str, port: int, policy: security.SecurityPolicy | None = None) -> viser.ViserServer:
    """A locked-down viser server on ``host:port`` (port 0: a free one) behind the transport gate of
    ``policy`` (Host/Origin checks, the access token, frame and content headers; :mod:`.security`). viser
    moves on to the next port when the one asked for is taken; a port given explicitly is a promise to
    whoever connects to it, so that is refused with SystemExit (the message says which port and what to do).
    Without ``policy`` (tests on loopback): Host and Origin are checked, no token is asked for."""
    if policy is None:
        policy = security.SecurityPolicy.for_bind(host, None)
    try:
        server = security.create_server(policy, host=host, port=port, label="touchreg", verbose=False)
    except RuntimeError as exc:
        raise SystemExit(f"touchreg serve: {exc}") from exc
    if port and server.get_port() != port:
        bound = server.get_port()
        server.stop()
        raise SystemExit(f"touchreg serve: port {port} on {host} is already in use (another touchreg serve?); "
                         f"stop that program, or pick another port with --port (a free one was {bound}; "
                         "--port 0 picks one)")
    lock_down(server)
    return server


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``touchreg serve`` (sets ``func=main``). With no options: the demo part, simulated F/T
    sensor and arm, http://127.0.0.1 on a free port."""
    p = subparsers.add_parser("serve", help="the registration web app (default: demo part, simulated hardware)",
                              description=PACKAGE_DOC, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--object", default="demo", help="A, B, C, demo, or a mesh file (STL/OBJ/PLY/GLB/OFF)")
    p.add_argument("--mode", choices=("human", "auto"), default="human")
    p.add_argument("--approach", choices=APPROACHES, default=SessionSettings.approach,
                   help="automatic mode: guarded moves along the inward surface normal to any accessible point "
                        "(normal-wide, default) or within the descents' touch region (normal), or the paper's "
                        "vertical descents (docs/design.md, Approach)")
    p.add_argument("--no-free-space", dest="free_space", action="store_false",
                   help="do not use the free paths of guarded moves (the approach before a contact, a move that found "
                        "nothing) as evidence (docs/design.md, Free space); they are still logged")
    p.add_argument("--force-normal", action="store_true",
                   help="weigh the poses by the direction of each contact's force against the normal of the face it "
                        "puts the contact on (docs/design.md, Estimator: force normal); off by default")
    p.add_argument("--friction", type=float, default=None, metavar="MU",
                   help="with --force-normal: the probe-part friction coefficient, the force cone's half-angle "
                        f"atan(MU) (default: from --noise-from's registrations when they measured force directions, "
                        f"else {SessionSettings.friction}; set it no lower than the real one)")
    p.add_argument("--method", default=DEFAULT_METHOD,
                   help=f"touch selection: one of {', '.join(METHODS)} (default {DEFAULT_METHOD})")
    p.add_argument("--ft", default="sim",
                   help="F/T sensor: sim | robotiq:URL | ascii:URL | netft:HOST | ur:HOST (default sim; URL or HOST "
                   "'fake' starts a built-in fake device)")
    p.add_argument("--arm", default="sim", help="arm: sim | manual | ur:HOST (default sim; ur:fake a fake UR "
                   "controller around the simulated part)")
    p.add_argument("--ft-mount", default=None, metavar="ROT",
                   help="rotation flange-from-sensor: rz=90 | A,B,C degrees | rotvec=X,Y,Z (hardware/README.md)")
    p.add_argument("--host", default="127.0.0.1", help="interface to listen on (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=int, default=0, help="port (default 0: a free one); a port in use is an error")
    p.add_argument("--particles", type=int, default=3200)
    p.add_argument("--draw", type=int, default=1000, help="particles drawn in the browser (top by weight)")
    p.add_argument("--seed", type=int, default=None, help="random seed (default: new each run; logged)")
    p.add_argument("--probe-radius", type=float, default=1.0, help="probe ball radius, mesh units (default 1)")
    add_units_argument(p)
    p.add_argument("--sigma-f", type=float, default=None, metavar="S",
                   help=f"the model's feature noise (mesh units; default {SessionSettings.sigma_f}; `touchreg "
                        "cell-noise` measures a cell's)")
    p.add_argument("--noise-model", choices=NOISE_MODELS, default=SessionSettings.noise_model,
                   help="fixed: the model noise taken at its word; scaled: the stopping rule allows for the noise the "
                        "contacts' residuals show (docs/design.md, Stopping rule); learned: noise-scale hypotheses in "
                        "the filter (default %(default)s)")
    p.add_argument("--noise-prior-dof", type=float, default=None, metavar="NU",
                   help="with --noise-model scaled: the weight, in residuals, of the model noise as the prior on the "
                        f"contacts' noise (default {SessionSettings.noise_prior_dof:g})")
    p.add_argument("--noise-prior-sigma", type=float, default=None, metavar="S",
                   help="with --noise-model scaled: that prior's noise (total, mesh units; default the model's); "
                        "the filter keeps the model's (docs/results/noise.md, \"A cell's prior\")")
    p.add_argument("--noise-from", type=Path, action="append", default=[], metavar="PATH",
                   help="use this cell's past registrations of the part (exports, or directories of them): "
                        "human-guided registrations run the filter at the upper bound of their pooled noise (the "
                        "--sigma-f `touchreg cell-noise` gives), automatic ones at the model's; with --noise-model "
                        "scaled the pooled noise and its degrees of freedom become the stopping rule's prior "
                        "(docs/results/noise.md, \"A cell's prior\")")
    p.add_argument("--sigma-z", type=float, default=SessionSettings.sigma_z, metavar="S",
                   help="the model's contact noise (mesh units; default %(default)s)")
    p.add_argument("--tol-translation", type=float, default=1.0)
    p.add_argument("--tol-rotation", type=float, default=1.0, help="degrees")
    p.add_argument("--log", type=Path, default=None, help="session log (JSON lines; default under ~/.local/state)")
    p.add_argument("--resume", type=Path, default=None, metavar="LOG", help="continue the session of this log")
    p.add_argument("--export", type=Path, default=None,
                   help="the export file (default next to the log); the browser names files in its folder only")
    p.add_argument("--mesh-dir", type=Path, default=None, metavar="DIR",
                   help="the browser may load mesh files from DIR (by name); without it only A, B, C, demo")
    p.add_argument("--auto-confirm", action="store_true", help="confirm a contact once the force is steady")
    p.add_argument("--scripted-operator", action="store_true", help="a simulated operator registers live (demo)")
    p.add_argument("--miss-distance", type=float, default=1.0, help="scripted operator: landing error radius")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds (tests, CI)")
    g = p.add_argument_group("access and motion limits (README: Security)")
    g.add_argument("--token", default=None, help="access token (default: $TOUCHREG_TOKEN, else a new random one; "
                   "printed in the URL)")
    g.add_argument("--token-file", default=None, metavar="FILE", help="read the access token from FILE (kiosks)")
    g.add_argument("--no-token", action="store_true", help="no access token (only with a loopback --host)")
    g.add_argument("--allow-origin", action="append", default=[], metavar="ORIGIN",
                   help="also accept this browser origin, e.g. https://robot.example.com behind a reverse proxy")
    g.add_argument("--allow-host", action="append", default=[], metavar="NAME",
                   help="also accept this name in the Host header (a DNS name of this machine)")
    g.add_argument("--workspace", default=None, metavar="XMIN,XMAX,YMIN,YMAX,ZMIN,ZMAX",
                   help="box in robot coordinates no commanded motion leaves (default: the simulated part's box "
                   "plus a margin)")
    g.add_argument("--max-speed", type=float, default=None, help="speed limit of every commanded motion, mesh "
                   "units/s (default 100)")
    p.set_defaults(func=main)
    return p


def _session(args: argparse.Namespace, method: str) -> Session:
    if args.resume is not None:
        if not Path(args.resume).expanduser().is_file():
            raise SystemExit(f"touchreg serve: no session log at {args.resume}")
        try:
            return Session.resume(args.resume)
        except (MeshLoadError, SessionError, ValueError, KeyError) as exc:
            raise SystemExit(f"touchreg serve: cannot resume {args.resume}: {exc}") from exc
    seed = args.seed if args.seed is not None else int(np.random.SeedSequence().entropy % (2**31))
    sigma_f = SessionSettings.sigma_f if args.sigma_f is None else args.sigma_f
    sigma_f_human = None
    friction = args.friction
    noise_prior_dof, noise_prior_sigma = SessionSettings.noise_prior_dof, args.noise_prior_sigma
    if args.noise_from:
        if args.sigma_f is not None:
            raise SystemExit("touchreg serve: give --sigma-f or --noise-from, not both")
        from ..cell_noise import CellNoiseError, model_noise

        try:
            sigma_f_human, est, regs = model_noise(args.noise_from, args.object, args.sigma_z)
        except CellNoiseError as exc:
            raise SystemExit(f"touchreg serve: --noise-from: {exc}") from exc
        print(f"touchreg serve: model noise from {len(regs)} registrations of '{args.object}' ({est.dof} degrees of "
              f"freedom): contact noise {est.sigma:.3f}, upper bound {est.upper:.3f} -> human-guided --sigma-f "
              f"{sigma_f_human:.3f} --sigma-z {args.sigma_z:g}; automatic the model's --sigma-f {sigma_f:g}")
        if args.noise_model == "scaled":
            # (measured: contacts at declaration 1.23-1.36x those to truth human-guided, 1.39-1.49x with the model's
            # prior; automatic 1.22-2.65x, 1.53-2.68x; docs/results/noise.md, "A cell's prior")
            noise_prior_sigma = est.sigma if args.noise_prior_sigma is None else args.noise_prior_sigma
            noise_prior_dof = float(est.dof if args.noise_prior_dof is None else args.noise_prior_dof)
            print(f"touchreg serve: the stopping rule's prior on the contacts' noise: {noise_prior_sigma:.3f} worth "
                  f"{noise_prior_dof:g} residuals")
        angles = np.concatenate([r.force_angles for r in regs])
        if args.force_normal and friction is None and angles.size:
            from ..cell_noise import friction_from_angles

            friction = friction_from_angles(angles)
            print(f"touchreg serve: friction cone from their {angles.size} force directions (largest angle "
                  f"{angles.max():.1f}°) -> --friction {friction:.2f}")
    friction = SessionSettings.friction if friction is None else friction
    if args.noise_prior_dof is not None:
        noise_prior_dof = args.noise_prior_dof
    try:
        settings = SessionSettings(object=args.object, mode=args.mode, method=method, particles=args.particles,
                                   seed=seed, tol_translation=args.tol_translation,
                                   tol_rotation_deg=args.tol_rotation, probe_radius=args.probe_radius,
                                   sigma_f=sigma_f, sigma_f_human=sigma_f_human, sigma_z=args.sigma_z,
                                   units=args.units, approach=args.approach, free_space=args.free_space,
                                   force_normal=args.force_normal, friction=friction,
                                   noise_model=args.noise_model, noise_prior_dof=noise_prior_dof,
                                   noise_prior_sigma=noise_prior_sigma)
    except ValueError as exc:  # a flag out of its range: the message names the field, the range and the unit
        raise SystemExit(f"touchreg serve: {exc}") from exc
    try:
        return Session(settings, log=args.log or default_log_path())
    except MeshLoadError as exc:
        raise SystemExit(f"touchreg serve: {exc}") from exc


def build(args: argparse.Namespace, threads: bool = True) -> tuple[viser.ViserServer, WebApp]:
    """(server, app) from parsed ``serve`` arguments; raises SystemExit with a message on bad input (and
    then leaves nothing running)."""
    from .app import WebApp

    method = args.method
    if method not in METHODS:
        raise SystemExit(f"touchreg serve: unknown method {method!r}; choose from {', '.join(METHODS)}")
    if args.mesh_dir is not None and not Path(args.mesh_dir).expanduser().is_dir():
        raise SystemExit(f"touchreg serve: --mesh-dir {args.mesh_dir} is not a directory")
    # the token and the Origin/Host policy first: a bad flag starts nothing
    try:
        token = security.resolve_token(token=args.token, token_file=args.token_file, no_token=args.no_token,
                                       host=args.host)
        policy = security.SecurityPolicy.for_bind(args.host, token, args.allow_origin, args.allow_host)
        limits = {"max_speed": args.max_speed} if args.max_speed else {}
        if args.workspace:
            limits["workspace"] = Workspace.parse(args.workspace)
    except (security.SecurityError, HardwareError, ValueError) as exc:
        raise SystemExit(f"touchreg serve: {exc}") from exc
    server = open_server(args.host, args.port, policy)  # before the session: a taken port leaves no log behind
    try:
        session = _session(args, method)
    except SystemExit:
        server.stop()
        raise
    try:
        rig = hardware_rig(args.ft, args.arm, realtime=True, model=session.model, scenario=session.scenario,
                           seed=session.settings.seed, ft_mount=args.ft_mount, **limits)
        rig.start()
    except (HardwareError, ValueError) as exc:
        session.close()
        server.stop()
        raise SystemExit(f"touchreg serve: {exc}") from exc
    factory = None
    if rig.simulated:
        def factory(model, scenario, seed):
            # a new part (mesh or mode): a new default box unless --workspace set one
            return simulated_rig(model, scenario, seed, realtime=True, **limits)
    app = WebApp(server, session, rig, n_draw=args.draw, auto_confirm=args.auto_confirm, export_path=args.export,
                 mesh_dir=args.mesh_dir, rig_factory=factory, threads=threads)
    app.security = policy
    app.url = security.token_url(server, policy)  # the URL to open: it carries the token
    policy.on_refused = lambda r: app.clients.notify_all("Connection refused", r.describe()[0].upper()
                                                         + r.describe()[1:], "red", 10.0)
    return server, app


def main(args: argparse.Namespace | list[str] | None = None) -> int:
    if not isinstance(args, argparse.Namespace):
        parser = argparse.ArgumentParser(prog="touchreg")
        add_parser(parser.add_subparsers(dest="command"))
        argv = list(args) if args is not None else sys.argv[1:]
        args = parser.parse_args(["serve", *argv] if not argv or argv[0] != "serve" else argv)
    try:
        server, app = build(args)
    except SystemExit as exc:
        if isinstance(exc.code, str):
            print(exc.code, file=sys.stderr)
            return 2
        raise
    s, rig = app.session.settings, app.rig
    url = app.url
    print(f"touchreg serve: '{s.object}' ({app.session.model.n_faces} faces), {s.mode} mode, selection {s.method}, "
          f"{s.particles} particles, seed {s.seed}")
    print(f"  hardware: {rig.description}")
    if app.session.view.n_contacts:
        print(f"  resumed {app.session.view.n_contacts} contacts from {app.session.log.path}")
    print(f"  session log: {app.session.log.path}")
    if rig.can_move and rig.workspace is not None:
        print(f"  workspace (robot frame): {rig.workspace.describe()}; speed limit {rig.max_speed:g}/s")
    if app.security.token is None:
        print("  no access token (--no-token): any program on this machine can drive the arm")
    if not security.is_loopback(args.host):
        import socket

        other = f"http://{socket.gethostname()}:{server.get_port()}/?token={app.security.token}"
        print(f"  listening on {args.host}: from another device open {other} (or this machine's IP address)")
    print(f"\n  open {url} in a browser\n", flush=True)
    app.commands.warm_up((s.method,))  # in the worker, first: the operator's first Start does not wait for numba
    if args.scripted_operator:
        if not rig.simulated:
            print("touchreg serve: --scripted-operator needs the simulated hardware", file=sys.stderr)
        else:
            app.run_scripted(args.miss_distance)
    try:
        end = None if args.duration is None else time.monotonic() + args.duration
        while end is None or time.monotonic() < end:
            time.sleep(0.2)
    except KeyboardInterrupt:
        print("\ntouchreg serve: stopping")
    finally:
        app.close()
        server.stop()
        security.gate_of(server).close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
