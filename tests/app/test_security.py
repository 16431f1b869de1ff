"""The transport gate (app/web/security.py) against real HTTP and WebSocket clients on loopback, and the motion
limits (app/rig.py) the browser cannot exceed. Real-browser checks of the token flow and the CSP are in
test_browser.py."""

from __future__ import annotations

import argparse
import asyncio
import http.client
import json
import random
import re
import threading
import time

import msgspec
import numpy as np
import pytest
import websockets
import websockets.asyncio.client
from touchreg.app.rig import Workspace, simulated_rig
from touchreg.app.session import Session, SessionSettings, read_log
from touchreg.app.web import security
from touchreg.app.web import server as webapp
from touchreg.app.web.app import WebApp
from touchreg.hardware.errors import HardwareError
from waiting import wait_for

TOKEN = "test-token-0123456789abcdef"
EVIL = "http://evil.example.com"


@pytest.fixture
def gated():
    """A bare viser server behind the gate (no app): the transport alone."""
    made = []

    def make(policy: security.SecurityPolicy | None = None):
        policy = policy or security.SecurityPolicy.for_bind("127.0.0.1", TOKEN)
        refusals = []
        policy.on_refused = refusals.append
        server = security.create_server(policy, host="127.0.0.1", port=0, verbose=False)
        server.refusals = refusals
        made.append(server)
        return server

    yield make
    for s in made:
        s.stop()
        security.gate_of(s).close()


def get(port, path="/", headers=None):
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
    c.request("GET", path, headers=headers or {})
    r = c.getresponse()
    body = r.read()
    c.close()
    return r.status, r, body


def ws_connect(port, *, origin=None, token=None, cookie=None, path="/"):
    """Open a viser WebSocket like the browser client does (its subprotocol); returns the HTTP status
    (101 when accepted) without keeping the connection."""
    async def go():
        headers = {}
        if cookie:
            headers["Cookie"] = cookie
        uri = f"ws://127.0.0.1:{port}{path}" + (f"?token={token}" if token else "")
        try:
            async with websockets.asyncio.client.connect(
                    uri, origin=origin, additional_headers=headers, subprotocols=["viser-v1.1.1"],
                    open_timeout=60) as ws:
                await ws.recv()  # the server talks: the handshake was accepted
                return 101
        except websockets.exceptions.InvalidStatus as exc:
            return exc.response.status_code

    return asyncio.run(go())


def raw_handshake(port, headers: dict) -> int:
    """Status of a hand-written WebSocket upgrade request (exact control over Host/Origin)."""
    import socket

    lines = ["GET / HTTP/1.1", "Upgrade: websocket", "Connection: Upgrade", "Sec-WebSocket-Version: 13",
             "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==", "Sec-WebSocket-Protocol: viser-v1.1.1"]
    lines += [f"{k}: {v}" for k, v in headers.items()]
    with socket.create_connection(("127.0.0.1", port), timeout=60) as s:
        s.sendall(("\r\n".join(lines) + "\r\n\r\n").encode())
        return int(s.recv(200).split()[1])


def client_message(**m) -> bytes:
    return msgspec.msgpack.encode(m)


CAMERA = dict(type="ViewerCameraMessage", wxyz=[1.0, 0, 0, 0], position=[0.0, -300, 200], fov=1.0, near=0.1,
              far=5000.0, image_height=480, image_width=640, look_at=[0.0, 0, 0], up_direction=[0.0, 0, 1])


# -- Origin, Host, token ------------------------------------------------------------------------------------------
def test_the_hook_is_installed_and_fails_loudly_if_viser_bypasses_it(gated, monkeypatch):
    server = gated()
    gate = security.gate_of(server)
    assert gate.installed and gate.port == server.get_port() and len(gate._csp_hashes) == 2
    # a viser that opened its server some other way: simulate by handing _infra the unwrapped serve
    import types

    import viser.infra._infra as infra
    import websockets.asyncio.server as wss

    real = wss.serve
    fake = types.SimpleNamespace(asyncio=types.SimpleNamespace(server=types.SimpleNamespace(serve=real)),
                                 exceptions=websockets.exceptions, datastructures=websockets.datastructures)
    monkeypatch.setattr(infra, "websockets", fake)
    with pytest.raises(RuntimeError, match="NOT installed"):
        security.create_server(security.SecurityPolicy.for_bind("127.0.0.1", TOKEN), host="127.0.0.1", port=0,
                               verbose=False)


def test_a_foreign_origin_is_refused_on_http_and_websocket(gated):
    server = gated()
    port = server.get_port()
    cookie = f"{security.cookie_name(port)}={TOKEN}"
    st, _, _ = get(port, "/", {"Origin": EVIL, "Cookie": cookie})
    assert st == 403
    # the hijack of issue #11: a page on another site opens the WebSocket (it may even know the token)
    assert ws_connect(port, origin=EVIL, token=TOKEN) == 403
    assert ws_connect(port, origin="null", token=TOKEN) == 403
    assert ws_connect(port, origin=f"http://127.0.0.1:{port}", token=TOKEN) == 101  # the app's own origin
    wait_for(lambda: any(r.reason == "origin" for r in server.refusals), 30, "the operator to be told")
    r = next(r for r in server.refusals if r.reason == "origin")
    assert r.origin == EVIL and "a connection from http://evil.example.com was refused" in r.describe()


def test_allow_origin_admits_a_reverse_proxy(gated):
    policy = security.SecurityPolicy.for_bind("127.0.0.1", TOKEN, allow_origins=["https://robot.example.com"])
    server = gated(policy)
    port = server.get_port()
    h = {"Host": "robot.example.com", "Cookie": f"{security.cookie_name(port)}={TOKEN}"}
    assert raw_handshake(port, {**h, "Origin": "https://robot.example.com"}) == 101
    assert raw_handshake(port, {**h, "Origin": "https://other.example.com"}) == 403
    with pytest.raises(security.SecurityError, match="full origin"):
        security.SecurityPolicy.for_bind("127.0.0.1", TOKEN, allow_origins=["robot.example.com"])


def test_a_bad_host_is_refused_dns_rebinding(gated):
    server = gated()
    port = server.get_port()
    cookie = f"{security.cookie_name(port)}={TOKEN}"
    # a rebinding page: its own name resolves to 127.0.0.1, Origin and Host agree with each other
    st, _, _ = get(port, "/", {"Host": f"evil.example.com:{port}", "Cookie": cookie})
    assert st == 403
    assert raw_handshake(port, {"Host": f"evil.example.com:{port}", "Origin": f"http://evil.example.com:{port}",
                                "Cookie": cookie}) == 403
    assert raw_handshake(port, {"Host": f"127.0.0.1:{port}", "Origin": f"http://127.0.0.1:{port}",
                                "Cookie": cookie}) == 101
    assert get(port, "/", {"Host": f"localhost:{port}", "Cookie": cookie})[0] == 200
    assert any(r.reason == "host" for r in security.gate_of(server).refused)
    # wildcard binds accept IP literals (a rebinding needs a name) and this machine's names, nothing else
    p = security.SecurityPolicy.for_bind("0.0.0.0", TOKEN)
    assert p.host_ok("192.168.1.20:8080") and p.host_ok("[fe80::1]:8080") and p.host_ok("localhost:1")
    assert not p.host_ok("evil.example.com:8080") and not p.host_ok(None)


def test_missing_or_wrong_token_is_refused_and_the_right_one_works(gated):
    server = gated()
    port = server.get_port()
    name = security.cookie_name(port)
    assert get(port, "/")[0] == 403
    assert get(port, "/?token=wrong-token-0123456")[0] == 403
    assert get(port, "/", {"Cookie": f"{name}=wrong-token-0123456"})[0] == 403
    assert get(port, "/", {"Cookie": f"touchreg_token_1={TOKEN}"})[0] == 403  # another port's cookie
    st, r, body = get(port, "/?token=" + TOKEN)
    assert st == 200 and b'http-equiv="refresh" content="0; url=/"' in body
    ck = r.getheader("Set-Cookie")
    assert ck.startswith(f"{name}={TOKEN}") and "HttpOnly" in ck and "SameSite=Strict" in ck and "Path=/" in ck
    st, r, body = get(port, "/", {"Cookie": f"{name}={TOKEN}"})
    assert st == 200 and b"viser" in body.lower()
    assert get(port, security.ALIVE_PATH, {"Authorization": f"Bearer {TOKEN}"})[0] == 204
    # WebSocket: without, wrong, query token, cookie
    assert ws_connect(port) == 403
    assert ws_connect(port, token="wrong-token-0123456") == 403
    assert ws_connect(port, token=TOKEN) == 101
    assert ws_connect(port, cookie=f"{name}={TOKEN}") == 101
    assert any(r.reason == "token" and r.websocket for r in server.refusals)


def test_security_headers_and_the_banner_script(gated):
    server = gated()
    port = server.get_port()
    st, r, body = get(port, "/", {"Cookie": f"{security.cookie_name(port)}={TOKEN}"})
    assert st == 200
    csp = r.getheader("Content-Security-Policy")
    assert "frame-ancestors 'none'" in csp and "default-src 'none'" in csp and "'unsafe-eval'" not in csp
    assert "object-src 'none'" in csp and f"connect-src 'self' ws://127.0.0.1:{port}" in csp
    loader, module = security.viser_inline_scripts(body.decode())
    for script in (loader, module):  # exactly the page's inline scripts are allowed, by hash
        assert f"'sha256-{security._sha(script.encode())}'" in csp
    assert r.getheader("X-Frame-Options") == "DENY" and r.getheader("X-Content-Type-Options") == "nosniff"
    assert r.getheader("Referrer-Policy") == "no-referrer"
    assert f'<script src="{security.BANNER_PATH}" defer></script></head>'.encode() in body
    st, r, js = get(port, security.BANNER_PATH, {"Cookie": f"{security.cookie_name(port)}={TOKEN}"})
    assert st == 200 and b"touchreg-connection-banner" in js and r.getheader("Content-Type").startswith("text/java")
    for path in ("/", "/?token=" + TOKEN):  # refusals and the sign-in page carry the headers too
        _, r, _ = get(port, path)
        assert r.getheader("X-Frame-Options") == "DENY" and "frame-ancestors 'none'" in r.getheader(
            "Content-Security-Policy")


def test_tokens_come_from_flag_file_env_or_random_and_no_token_only_on_loopback(tmp_path):
    assert security.resolve_token(token="a" * 16) == "a" * 16
    f = tmp_path / "tok"
    f.write_text("kiosk-token-123456\n")
    assert security.resolve_token(token_file=f) == "kiosk-token-123456"
    assert security.resolve_token(environ={"TOUCHREG_TOKEN": "env-token-1234567"}) == "env-token-1234567"
    a, b = security.resolve_token(environ={}), security.resolve_token(environ={})
    assert a != b and len(a) >= 40
    assert security.resolve_token(no_token=True, host="127.0.0.1") is None
    for host in ("0.0.0.0", "192.168.1.5", "::"):
        with pytest.raises(security.SecurityError, match="without a token"):
            security.resolve_token(no_token=True, host=host)
    with pytest.raises(security.SecurityError, match="12-256 characters"):
        security.resolve_token(token="short")
    with pytest.raises(security.SecurityError, match="cannot read"):
        security.resolve_token(token_file=tmp_path / "missing")
    # the serve command refuses it before starting anything
    p = argparse.ArgumentParser()
    webapp.add_parser(p.add_subparsers())
    args = p.parse_args(["serve", "--host", "0.0.0.0", "--no-token", "--log", str(tmp_path / "s.jsonl")])
    with pytest.raises(SystemExit, match="refusing to listen on 0.0.0.0 without a token"):
        webapp.build(args, threads=False)


def test_serve_prints_one_url_and_it_carries_the_token(tmp_path, capsys):
    """viser's own banner (a URL without the token, which the gate refuses) is not printed: the only URL the
    operator sees is the one to open."""
    assert webapp.main(["--duration", "0", "--particles", "200", "--draw", "50", "--log",
                        str(tmp_path / "s.jsonl")]) == 0
    out = capsys.readouterr()
    urls = re.findall(r"(?:https?|wss?)://\S+", out.out + out.err)
    assert len(urls) == 1, urls
    assert re.fullmatch(r"http://127\.0\.0\.1:\d+/\?token=[\w-]{20,}", urls[0]), urls
    assert f"open {urls[0]} in a browser" in out.out


# -- bounded input ----------------------------------------------------------------------------------------------
def test_a_flooding_client_is_throttled_and_does_not_starve_another(gated):
    """viser starts a task per message as fast as they arrive; the gate lets one client in at its rate only,
    so a second client's message is handled while the flood is still queued at the flooder's socket."""
    policy = security.SecurityPolicy.for_bind("127.0.0.1", TOKEN)
    policy.max_messages_per_second, policy.message_burst = 20.0, 20
    server = gated(policy)
    port = server.get_port()
    from viser import _messages

    seen: list[tuple[float, int, str]] = []
    server._websock_server.register_handler(
        _messages.GuiUpdateMessage, lambda cid, m: seen.append((time.monotonic(), cid, m.uuid)))
    n_flood = 200

    async def go():
        uri = f"ws://127.0.0.1:{port}/?token={TOKEN}"
        kw = dict(subprotocols=["viser-v1.1.1"], open_timeout=60, max_size=None)
        async with websockets.asyncio.client.connect(uri, **kw) as flood, \
                websockets.asyncio.client.connect(uri, **kw) as op:
            msgs = [client_message(type="GuiUpdateMessage", uuid=f"flood-{i}", updates={"value": i})
                    for i in range(n_flood)]

            async def send_all():
                for m in msgs:
                    await flood.send(m)

            sender = asyncio.create_task(send_all())
            await asyncio.sleep(1.0)
            await op.send(client_message(type="GuiUpdateMessage", uuid="operator", updates={"value": True}))
            end = time.monotonic() + 120
            while sum(u.startswith("flood") for _, _, u in seen) < n_flood and time.monotonic() < end:
                await asyncio.sleep(0.1)
            sender.cancel()

    asyncio.run(go())
    flood = [t for t, _, u in seen if u.startswith("flood")]
    assert len(flood) == n_flood, "throttled messages must be delayed, not lost"
    t0 = flood[0]
    within_3s = sum(t - t0 <= 3.0 for t in flood)
    assert within_3s <= policy.message_burst + policy.max_messages_per_second * 3.0 + 5, within_3s
    op_t = next(t for t, _, u in seen if u == "operator")
    assert sum(t < op_t for t in flood) < n_flood // 2, "the operator's message waited behind the flood"
    assert security.gate_of(server).throttled_clients >= 1


def test_messages_viser_should_never_act_on_are_dropped(gated):
    server = gated()
    port = server.get_port()
    handle = server.gui.add_number("n", 1.0, min=0.0, max=10.0)
    choice = server.gui.add_dropdown("d", ("a", "b"))
    calls = []
    handle.on_update(lambda ev: calls.append(ev.target.value))
    bad = [b"\x00garbage", client_message(type="NoSuchMessage"),
           client_message(type="GuiUpdateMessage", uuid=handle._impl.uuid, updates={"update_cb": []}),
           client_message(type="GuiUpdateMessage", uuid=handle._impl.uuid, updates={"value": 2.0, "disabled": True}),
           client_message(type="GuiUpdateMessage", uuid=handle._impl.uuid, updates={"value": 1e300}),  # unsendable
           client_message(type="GuiUpdateMessage", uuid=handle._impl.uuid, updates={"value": 11.0}),  # > max
           client_message(type="GuiUpdateMessage", uuid=handle._impl.uuid, updates={"value": "3"}),
           client_message(type="GuiUpdateMessage", uuid=choice._impl.uuid, updates={"value": "c"})]

    async def go():
        async with websockets.asyncio.client.connect(f"ws://127.0.0.1:{port}/?token={TOKEN}",
                                                     subprotocols=["viser-v1.1.1"], open_timeout=60) as ws:
            await ws.send(client_message(**CAMERA))
            for b in bad:
                await ws.send(b)
            await ws.send(client_message(type="GuiUpdateMessage", uuid=handle._impl.uuid, updates={"value": 3.0}))
            end = time.monotonic() + 60
            while not calls and time.monotonic() < end:
                await asyncio.sleep(0.05)

    asyncio.run(go())
    assert calls == [3.0] and handle.value == 3.0 and not handle.disabled
    assert callable(handle._impl.update_cb[0])  # the callback list a client tried to overwrite is intact
    assert security.gate_of(server).dropped_messages == len(bad)


@pytest.fixture
def served_app(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # Export buttons pressed by the fuzz write here
    p = argparse.ArgumentParser()
    webapp.add_parser(p.add_subparsers())
    log = tmp_path / "session.jsonl"
    args = p.parse_args(["serve", "--particles", "300", "--draw", "100", "--seed", "5", "--log", str(log),
                         "--token", TOKEN])
    server, app = webapp.build(args)
    notes = []
    real = app.clients.notify
    app.clients.notify = lambda *a, **k: (notes.append(a), real(*a, **k))
    app.notes = notes
    yield server, app, log
    app.close()
    server.stop()
    security.gate_of(server).close()


def test_bounded_fuzz_leaves_the_app_up_and_the_log_parseable(served_app):
    server, app, log = served_app
    port = server.get_port()
    uuids = list(server.gui._gui_input_handle_from_uuid)
    rng = random.Random(11)

    def value():
        return rng.choice([True, False, None, 0, -1, 1e300, float("nan"), -1e9, rng.uniform(-1e6, 1e6),
                           "x" * rng.randint(0, 300), "A", "demo", "../../etc/passwd", [1, 2], {"a": 1},
                           rng.choice(["+X", "-Z", "Undo", "Reject worst", "New suggestion", "auto", "human"])])

    def message() -> bytes:
        k = rng.random()
        if k < 0.7:
            return client_message(type="GuiUpdateMessage", uuid=rng.choice(uuids), updates={"value": value()})
        if k < 0.8:
            return client_message(type="GuiUpdateMessage", uuid=rng.choice(uuids),
                                  updates={rng.choice(["value", "disabled", "visible", "update_cb", "min"]): value()})
        if k < 0.9:
            return client_message(type=rng.choice(["SceneNodeClickMessage", "ScenePointerMessage",
                                                   "TransformControlsUpdateMessage", "ShareUrlRequest", "Nope"]),
                                  **{"x": value()})
        return bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 64)))

    async def go():
        uri = f"ws://127.0.0.1:{port}/?token={TOKEN}"
        async with websockets.asyncio.client.connect(uri, subprotocols=["viser-v1.1.1"], open_timeout=60) as ws:
            await ws.send(client_message(**CAMERA))
            end = time.monotonic() + 45
            for _ in range(400):
                if time.monotonic() > end:
                    break
                try:
                    await ws.send(message())
                except websockets.exceptions.ConnectionClosed:
                    return  # the gate may disconnect a client that sends too much garbage
                await asyncio.sleep(0.005)

    asyncio.run(go())
    app.halt(None)
    try:
        wait_for(lambda: not app.commands.motion_busy(), 120, "motions started by the fuzz to end")
    except AssertionError:
        import sys
        import traceback

        frames = sys._current_frames()[app.commands._motion.ident]
        print("".join(traceback.format_stack(frames)), app.commands.busy, app.notes[-5:])
        raise
    # still up: the page is served, a new client connects, the UI frame runs, the worker answers
    assert get(port, "/", {"Cookie": f"{security.cookie_name(port)}={TOKEN}"})[0] == 200
    assert ws_connect(port, token=TOKEN) == 101
    app.tick()
    assert app.commands.worker.submit(lambda: 42).result(timeout=120) == 42
    rows = list(read_log(log))  # every line parses
    assert rows and rows[0]["event"] == "session"
    for line in log.read_text().splitlines():
        json.loads(line)


# -- motion limits --------------------------------------------------------------------------------------------------
@pytest.fixture
def sim(tmp_path):
    sess = Session(SessionSettings(object="demo", mode="human", particles=200, seed=3), log=tmp_path / "s.jsonl")
    made = []

    def make(**kw):
        rig = simulated_rig(sess.model, sess.scenario, seed=3, realtime=kw.pop("realtime", False), **kw).start()
        made.append(rig)
        return rig

    yield sess, make
    for r in made:
        r.stop()
    sess.close()


def test_a_jog_outside_the_workspace_is_refused_and_nothing_moves(sim):
    sess, make = sim
    rig = make()
    tip = rig.arm.true_tip_position()
    ws = rig.workspace
    assert ws is not None and ws.contains(tip)  # the default box holds the start and the part
    far = np.array([0.0, 0.0, ws.hi[2] - tip[2] + 5.0])
    with pytest.raises(HardwareError, match="outside the workspace"):
        rig.jog(far)
    assert not rig.arm.is_moving()
    np.testing.assert_array_equal(rig.arm.true_tip_position(), tip)
    with pytest.raises(HardwareError, match="outside the workspace"):
        rig.move_to(tip + [1e6, 0, 0])
    rig.jog([0.0, 0.0, 1.0], speed=1e6)  # inside: allowed, at no more than the speed limit
    assert np.linalg.norm(rig.arm._vel) <= rig.max_speed + 1e-9
    with pytest.raises(HardwareError, match="xmin,xmax"):
        Workspace.parse("1,2,3")
    with pytest.raises(HardwareError, match="each min below its max"):
        Workspace.parse("5,1,0,1,0,1")


def test_a_guarded_move_stops_at_the_workspace_boundary(sim):
    sess, make = sim
    probe = make()
    tip = probe.arm.true_tip_position()
    probe.stop()
    lo = tip - [50.0, 50.0, 3.0]  # the floor 3 units below the start: above the part
    rig = make(workspace=Workspace(lo, tip + [50.0, 50.0, 50.0]))
    res = rig.guarded([0.0, 0.0, -1.0], max_travel=100.0)
    assert not res.ok and res.reason == "no_contact" and "workspace boundary" in res.message
    z = rig.arm.true_tip_position()[2]
    assert z >= lo[2] - 1e-6 and z <= tip[2]


def test_stop_wins_in_any_phase_of_a_guarded_move_while_the_worker_is_busy(tmp_path):
    sess = Session(SessionSettings(object="demo", mode="human", particles=200, seed=3), log=tmp_path / "s.jsonl")
    rig = simulated_rig(sess.model, sess.scenario, seed=3, realtime=False).start()
    import viser

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    app = WebApp(server, sess, rig, threads=False)
    notes = []
    app.clients.notify = lambda cid, title, body, color="red", seconds=8.0: notes.append((title, body))
    busy = threading.Event()
    release = threading.Event()
    app.commands.worker.submit(lambda: (busy.set(), release.wait(120)))  # a long update holds the only worker
    assert busy.wait(60)
    arm = rig.arm
    starts: list[tuple[int, np.ndarray]] = []
    real_start, real_stop = arm.start_move, arm.stop
    halted = {"n": None}

    def start_move(delta, speed, **kw):
        starts.append((len(starts), np.asarray(delta, float).copy()))
        real_start(delta, speed, **kw)

    def stop():
        real_stop()
        if halted["n"] is None:  # the coarse contact: Stop lands before the retract and the fine approach
            halted["n"] = len(starts)
            app.halt(None)

    arm.start_move, arm.stop = start_move, stop
    try:
        t = app.descend(None)
        t.join(120)
        assert not t.is_alive()
        assert halted["n"] is not None, "the descent never touched"
        assert len(starts) == halted["n"], f"the arm moved again after Stop: {starts[halted['n']:]}"
        assert rig.state().pending is None and not arm.is_moving()
        assert any("stopped by the operator" in body for _, body in notes), notes
    finally:
        release.set()
        app.close()
        server.stop()


def test_the_commanding_tab_disconnecting_stops_its_motion(served_app):
    server, app, log = served_app
    port = server.get_port()
    app.rig.jog_speed = 2.0  # a slow jog: the disconnect lands mid-motion
    result = {}

    async def go():
        async with websockets.asyncio.client.connect(f"ws://127.0.0.1:{port}/?token={TOKEN}",
                                                     subprotocols=["viser-v1.1.1"], open_timeout=60) as ws:
            await ws.send(client_message(**CAMERA))
            end = time.monotonic() + 60
            while not app.clients._roles and time.monotonic() < end:
                await asyncio.sleep(0.05)
            cid = next(iter(app.clients._roles))
            assert app.clients.operator_id == cid
            result["start"] = app.rig.arm.true_tip_position()
            app.jog_step(cid, np.array([10.0, 0.0, 0.0]))  # 5 s at 2 units/s
            while not app.rig.state().moving and time.monotonic() < end:
                await asyncio.sleep(0.01)
        result["closed"] = time.monotonic()

    asyncio.run(go())
    wait_for(lambda: not app.rig.state().moving, 30, "the arm to stop")
    moved = np.linalg.norm(app.rig.arm.true_tip_position() - result["start"])
    assert moved < 9.0, f"the jog ran on after its tab left ({moved:.2f} of 10)"
    wait_for(lambda: any(r.get("event") == "safety" for r in read_log(log)), 30, "the log entry")
