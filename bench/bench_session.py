"""Confirm-contact -> new-suggestion latency of the web app (server side), on the demo part.

The operator's loop is: the sensor detects a contact, the app shows "contact detected", the operator
presses Confirm, the filter absorbs the contact and the next suggestion (the yellow region) is drawn.
This measures the time from the Confirm handler being entered to

* ``server``: the suggestion's scene messages handed to viser and flushed (``WebApp.latencies``), and
* ``wire``:   the first websocket frame carrying the new ``/suggestion`` node arriving at a client
  connected to the server (``touchreg.app.web.protocol_client``, a minimal viser-protocol client in this
  process: the browser's view of it, minus the browser's own parsing and rendering).

Two ways to confirm, on the same contacts (the same seed gives the same simulated touches):

* ``speculative`` (the app's behaviour): the update and the next suggestion are computed in the worker
  from the moment of detection; the operator confirms ``--reaction`` seconds later (0.5 s: the
  auto-confirm steadiness window; people take longer).
* ``cold``: speculation off and confirm at once: the full filter update + estimate + selection.

and, after each confirm, the cost of ``--frames`` UI frames (``WebApp.tick``: force readout and plot, contact
state, the probe, speculation, auto-confirm; the simulated world stepped 1/30 s between them, not timed): the
app's frame budget is 33 ms at 30 Hz.

Run:  .venv/bin/python bench/bench_session.py [--particles 3200] [--contacts 10] [--reaction 0.5] [--frames 30]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402


class WireProbe:
    """Timestamps every frame that mentions the ``/suggestion`` node, as received by a minimal viser client
    (:class:`touchreg.app.web.protocol_client.ProtocolClient`, the tests' second tab)."""

    def __init__(self, port: int) -> None:
        from touchreg.app.web.protocol_client import ProtocolClient

        self.arrivals: list[float] = []
        self.client = ProtocolClient(port, on_frame=self._frame, record=False)

    def _frame(self, t: float, msgs: list[dict]) -> None:
        if any(m.get("name") == "/suggestion" for m in msgs):
            self.arrivals.append(t)

    def first_after(self, t0: float, timeout: float = 10.0) -> float | None:
        end = time.perf_counter() + timeout
        while time.perf_counter() < end:
            later = [t for t in self.arrivals if t > t0]
            if later:
                return later[0] - t0
            time.sleep(0.001)
        return None

    def close(self) -> None:
        self.client.close()


def run(args, speculate: bool, tmp: Path) -> dict:
    import viser
    from touchreg.app.operator import ScriptedOperator, SessionTarget
    from touchreg.app.rig import simulated_rig
    from touchreg.app.session import Session, SessionSettings
    from touchreg.app.web import WebApp

    sess = Session(SessionSettings(object=args.object, particles=args.particles, seed=args.seed, method=args.method,
                                   probe_radius=1.0), log=tmp / f"bench-{speculate}.jsonl")
    rig = simulated_rig(sess.model, sess.scenario, seed=args.seed, realtime=False).start()
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    app = WebApp(server, sess, rig, n_draw=args.draw, threads=False, speculate=speculate)
    probe = WireProbe(server.get_port())
    time.sleep(0.5)
    op = ScriptedOperator(SessionTarget(sess), rig, seed=args.seed)
    c0 = op.first_touch()
    app.set_indicated(op.indicate(c0))
    app.start(None, contact=c0).result()
    server_ms, wire_ms, compute_ms, select_ms, tick_ms, hits = [], [], [], [], [], 0
    try:
        for _ in range(args.contacts):
            v = sess.view
            if v.phase != "running":
                break
            if op.touch_surface(v.suggestion.point, v.suggestion.normal) is None:
                app.skip(None).result()
                continue
            app.tick()  # the UI frame that sees "contact detected" (starts the speculative update)
            time.sleep(args.reaction if speculate else 0.0)
            t0 = time.perf_counter()
            prepared = sess._prepared is not None
            app.confirm(None).result()
            server_ms.append(1000 * app.latencies[-1])
            w = probe.first_after(t0)
            wire_ms.append(np.nan if w is None else 1000 * w)
            d = sess.view.derived
            compute_ms.append(1000 * d.seconds)
            if d.suggestion is not None:
                select_ms.append(1000 * d.suggestion.seconds)
            hits += prepared
            for _ in range(args.frames):  # the UI frames that follow, the tab idle
                rig.world.step(1 / 30)
                t1 = time.perf_counter()
                app.tick()
                tick_ms.append(1000 * (time.perf_counter() - t1))
    finally:
        probe.close()
        app.close()
        server.stop()
    return {"server": np.array(server_ms), "wire": np.array(wire_ms), "compute": np.array(compute_ms),
            "select": np.array(select_ms), "tick": np.array(tick_ms), "prepared": hits, "n": len(server_ms)}


def summary(name: str, a: np.ndarray) -> str:
    a = a[np.isfinite(a)]
    if not len(a):
        return f"{name:>22}: -"
    return (f"{name:>22}: median {np.median(a):7.1f} ms   p90 {np.percentile(a, 90):7.1f}   "
            f"max {a.max():7.1f}   (n={len(a)})")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--object", default="demo")
    p.add_argument("--particles", type=int, default=3200)
    p.add_argument("--draw", type=int, default=1000)
    p.add_argument("--method", default=None, help="touch selection (default: the app's, core.selection.DEFAULT_METHOD)")
    p.add_argument("--contacts", type=int, default=10)
    p.add_argument("--reaction", type=float, default=0.5, help="seconds from detection to Confirm")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--frames", type=int, default=30, help="UI frames timed after each confirm")
    p.add_argument("--cold", action=argparse.BooleanOptionalAction, default=True, help="also run without speculation")
    args = p.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="touchreg-bench-"))
    if args.method is None:
        from touchreg.core.selection import DEFAULT_METHOD

        args.method = DEFAULT_METHOD
    print(f"bench_session: {args.object}, {args.particles} particles, method {args.method}, {args.draw} drawn, "
          f"{args.contacts} contacts, reaction {args.reaction:g} s, {os.cpu_count()} CPUs, "
          f"load {os.getloadavg()[0]:.1f}")
    spec = run(args, True, tmp)
    print(f"speculative (confirm {args.reaction:g} s after detection; {spec['prepared']}/{spec['n']} prepared in time)")
    print(summary("confirm -> sent", spec["server"]))
    print(summary("confirm -> on the wire", spec["wire"]))
    print(summary("UI frame (tick)", spec["tick"]))
    if args.cold:
        cold = run(args, False, tmp)
        print("cold (no speculation, confirm at once)")
        print(summary("confirm -> sent", cold["server"]))
        print(summary("confirm -> on the wire", cold["wire"]))
        print(summary("update+estimate+select", cold["compute"]))
        print(summary("of which selection", cold["select"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
