"""What the browser sees of an update: Confirm contact -> the new suggestion drawn, and the bytes each layer sends.

The app as ``touchreg serve`` builds it (demo part, simulated hardware, human mode, its default particle and draw
counts; ``--no-token`` so that the counting client below may connect), a real headless chromium tab, and a second
viser-protocol client on the same server that counts every message it is sent.

Per confirm (``--confirms``, default 20): the app runs *Touch suggestion (simulated operator)* (again after
*New suggestion* when the simulated touch misses), waits ``--reaction`` seconds after the contact is detected (an
operator reads the panel; the app prepares the update meanwhile), then presses *Confirm contact*. Measured:

* ``drawn``: in the page, from the pointerdown on *Confirm contact* to the first animation frame whose scene holds
  the new ``/suggestion`` node (a ``requestAnimationFrame`` loop in the page watches the node; that frame draws it).
* ``server``: the app's own confirm -> suggestion-flushed time (``WebApp.latencies``).
* bytes and messages per layer (scene node prefix, or ``gui`` for panel messages) that the counting client
  received from the confirm until the suggestion was drawn plus ``--settle`` seconds, and the same per second
  while nothing happens (the UI frame's own traffic: force readout, probe).

Run (chromium: Debian's, flags as the browser tests):

    .venv/bin/python bench/bench_browser.py [--confirms 20] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

CHROMIUM = os.environ.get("TOUCHREG_CHROMIUM") or shutil.which("chromium") or "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--disable-gpu"]

# in the page, before its scripts: when Confirm was pressed, and each animation frame the suggestion node changed
DRAWN = "window.__marks.drawn"
PAGE_PROBE = """
window.__marks = {clicks: [], drawn: []};
document.addEventListener('pointerdown', e => {
  const b = e.target.closest && e.target.closest('button');
  if (b && b.textContent.includes('Confirm contact')) window.__marks.clicks.push(performance.now());
}, true);
(function () {
  let last = null;
  function frame() {
    const m = window.__viserMutable;
    const n = m && m.nodeRefFromName && m.nodeRefFromName['/suggestion'];
    const key = n ? n.uuid + ':' + n.position.toArray().map(x => x.toFixed(4)).join(',') : null;
    if (key !== last) { last = key; window.__marks.drawn.push([performance.now(), key]); }
    requestAnimationFrame(frame);
  }
  requestAnimationFrame(frame);
})();
"""


class CountingClient:
    """A viser-protocol client (:class:`touchreg.app.web.protocol_client.ProtocolClient`) that records (arrival
    time, layer, message type, bytes: msgpack plus the arrays it refers to) of every message it is sent."""

    def __init__(self, port: int) -> None:
        import msgspec
        from touchreg.app.web.protocol_client import ProtocolClient

        self._enc = msgspec.msgpack.encode
        self.log: list[tuple[float, str, str, int]] = []
        self.wire: list[tuple[float, int]] = []  # (arrival, frame bytes)
        self.lock = threading.Lock()
        self.client = ProtocolClient(port, on_frame=self._count, record=False)

    def _count(self, t: float, msgs: list[dict]) -> None:
        sizes = self.client.buffer_lengths  # the arrays travel after the msgpack, uncompressed
        rows = []
        for m in msgs:
            name = m.get("name")
            layer = "/" + name.strip("/").split("/")[0] if isinstance(name, str) else "gui"
            rows.append((t, layer, str(m.get("type")), len(self._enc(m)) + sum(sizes[i] for i in _binary_indices(m))))
        with self.lock:
            self.log.extend(rows)
            self.wire.append((t, self.client.frame_bytes))

    def between(self, t0: float, t1: float) -> dict[str, dict[str, int]]:
        out: dict[str, dict[str, int]] = defaultdict(lambda: {"messages": 0, "bytes": 0})
        with self.lock:
            for t, layer, _, n in self.log:
                if t0 <= t < t1:
                    out[layer]["messages"] += 1
                    out[layer]["bytes"] += n
            wire = sum(n for t, n in self.wire if t0 <= t < t1)
        out["(wire, frame bytes)"] = {"messages": 0, "bytes": wire}
        return dict(out)

    def close(self) -> None:
        self.client.close()


def _binary_indices(obj):
    """The binary-buffer indices a viser message refers to (its ``__binary_index`` placeholders)."""
    if isinstance(obj, dict):
        if "__binary_index" in obj:
            yield obj["__binary_index"]
        else:
            for v in obj.values():
                yield from _binary_indices(v)
    elif isinstance(obj, (list, tuple)):
        for v in obj:
            yield from _binary_indices(v)


def wait_for(pred, timeout: float, what: str, notes: list | None = None) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return
        time.sleep(0.01)
    raise SystemExit(f"bench_browser: timed out after {timeout:g} s waiting for {what}"
                     + (f"; the app's last notifications: {notes[-3:]}" if notes else ""))


def press(page, name: str) -> None:
    page.get_by_role("button", name=name, exact=True).click(force=True, timeout=120_000, no_wait_after=True)


def run(args) -> dict:
    from playwright.sync_api import sync_playwright
    from touchreg.app.web import server as webserver

    tmp = Path(tempfile.mkdtemp(prefix="bench-browser-"))
    p = argparse.ArgumentParser()
    webserver.add_parser(p.add_subparsers())
    server, app = webserver.build(p.parse_args(
        ["serve", "--no-token", "--seed", str(args.seed), "--log", str(tmp / "session.jsonl"),
         "--particles", str(args.particles), "--draw", str(args.draw)]))
    notes: list = []
    real_notify = app.clients.notify
    app.clients.notify = lambda *a, **k: (notes.append(a), real_notify(*a, **k))
    pw = sync_playwright().start()
    browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
    context = browser.new_context(viewport={"width": 1280, "height": 800})
    context.add_init_script(PAGE_PROBE)
    page = context.new_page()
    counter = None
    out: dict = {"drawn_ms": [], "server_ms": [], "per_confirm": [], "misses": 0}
    try:
        page.goto(app.url, timeout=300_000)
        page.wait_for_selector('canvas[data-engine^="three.js"]', timeout=300_000)
        wait_for(lambda: len(server.get_clients()) == 1, 60, "the tab to connect")  # first: it commands
        counter = CountingClient(server.get_port())
        wait_for(lambda: len(server.get_clients()) == 2, 60, "the counting client to connect")
        print("page loaded; waiting for the kernels (warm-up)", flush=True)
        wait_for(lambda: not app.commands.busy, 600, "the kernels to compile (warm-up)")
        # human mode: the first touch where the scripted operator puts it (the probe on the part), then Start
        from touchreg.app.operator import ScriptedOperator, SessionTarget

        op = ScriptedOperator(SessionTarget(app.session), app.rig, seed=args.seed)
        for _ in range(3):  # on a loaded machine the simulated sensor can go stale mid-move: a fault, retried
            try:
                c0 = op.first_touch()
                break
            except RuntimeError as exc:
                print(f"first touch failed ({exc}); again", flush=True)
        else:
            raise SystemExit("bench_browser: the first touch failed three times")
        app.set_indicated(op.indicate(c0))
        started = app.start(None, contact=c0)
        if started is not None:
            started.result()
        wait_for(lambda: app.session.view.phase == "running" and not app.commands.busy, 120, "the start")
        print("started; counting idle traffic", flush=True)
        time.sleep(args.settle)
        t_idle = time.perf_counter()
        time.sleep(args.idle)
        idle = counter.between(t_idle, time.perf_counter())
        out["idle_per_s"] = {k: {kk: vv / args.idle for kk, vv in v.items()} for k, v in idle.items()}
        while len(out["drawn_ms"]) < args.confirms and app.session.view.phase == "running":
            touch = app.touch_suggestion(None)  # the setup goes through the app directly; only Confirm is clicked
            if touch is not None:
                touch.join(120)
            wait_for(lambda: not app.rig.state().busy and not app.commands.busy, 60, "the touch")
            if app.rig.state().pending is None:
                out["misses"] += 1
                print(f"miss {out['misses']} (notifications: {notes[-1:]})", flush=True)
                if out["misses"] > 3 * args.confirms:
                    raise SystemExit("bench_browser: the simulated touches keep missing")
                skipped = app.skip(None)
                if skipped is not None:
                    skipped.result()
                continue
            time.sleep(args.reaction)
            n_contacts, n_drawn = len(app.session.contacts), len(page.evaluate("window.__marks.drawn"))
            t0 = time.perf_counter()
            press(page, "Confirm contact")
            wait_for(lambda n=n_contacts: len(app.session.contacts) > n, 300, "the contact", notes)
            wait_for(lambda: not app.commands.busy, 60, "the update")
            if app.session.view.suggestion is None:
                break  # converged: no new suggestion to draw
            want = f"{app.session.view.suggestion.point[0]:.4f}"
            wait_for(lambda w=want, n=n_drawn: any(k and w in k for _, k in page.evaluate(DRAWN)[n:]), 60,
                     "the new suggestion drawn in the tab")
            marks = page.evaluate("window.__marks")
            click = marks["clicks"][-1]
            drawn = next(t for t, k in marks["drawn"][n_drawn:] if k and want in k)
            out["drawn_ms"].append(drawn - click)
            out["server_ms"].append(1000 * app.latencies[-1])
            time.sleep(args.settle)
            out["per_confirm"].append(counter.between(t0, time.perf_counter()))
            print(f"confirm {len(out['drawn_ms']):2d}: drawn {out['drawn_ms'][-1]:7.1f} ms  server "
                  f"{out['server_ms'][-1]:6.1f} ms", flush=True)
    finally:
        if counter is not None:
            counter.close()
        browser.close()
        pw.stop()
        app.close()
        server.stop()
    return out


def report(out: dict) -> None:
    d, s = np.array(out["drawn_ms"]), np.array(out["server_ms"])
    if not len(d):
        print("no confirms measured")
        return
    print(f"\n{len(d)} confirms ({out['misses']} misses re-suggested)")
    print(f"Confirm -> suggestion drawn in the tab: median {np.median(d):.0f} ms, p90 {np.percentile(d, 90):.0f} ms, "
          f"range {d.min():.0f}-{d.max():.0f}")
    print(f"Confirm -> suggestion flushed (server): median {np.median(s):.0f} ms, p90 {np.percentile(s, 90):.0f} ms")
    layers = sorted({k for pc in out["per_confirm"] for k in pc})
    print("\nper confirm (confirm .. drawn + settle), median over confirms:")
    print(f"{'layer':22} {'messages':>9} {'bytes':>10}")
    for k in layers:
        msgs = np.median([pc.get(k, {"messages": 0})["messages"] for pc in out["per_confirm"]])
        byts = np.median([pc.get(k, {"bytes": 0})["bytes"] for pc in out["per_confirm"]])
        print(f"{k:22} {msgs:9.0f} {byts:10.0f}")
    print(f"\nidle, per second:\n{'layer':22} {'messages':>9} {'bytes':>10}")
    for k, v in sorted(out["idle_per_s"].items()):
        print(f"{k:22} {v['messages']:9.1f} {v['bytes']:10.0f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--confirms", type=int, default=20)
    ap.add_argument("--particles", type=int, default=3200)
    ap.add_argument("--draw", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--reaction", type=float, default=1.0, help="seconds from detection to Confirm")
    ap.add_argument("--settle", type=float, default=0.5, help="seconds counted after the suggestion is drawn")
    ap.add_argument("--idle", type=float, default=5.0, help="seconds of idle traffic counted")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    if not os.path.exists(CHROMIUM):
        raise SystemExit(f"bench_browser: chromium not found at {CHROMIUM} (apt-get install chromium)")
    out = run(args)
    report(out)
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
