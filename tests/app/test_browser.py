"""The web app in a real headless Chromium (Debian's package, driven by Playwright).

One app (real-time simulated sensor and arm, 1000 particles, all drawn) and one browser for the module;
the tests run in file order and build on each other like an operator's session: the page renders the
part, the force readout follows the probe pressing the part, a real mouse click on the mesh indicates
the first touch and Start starts there, Confirm adds a contact and the suggestion moves, a suggestion
on the far side gets a pointer, and a second tab cannot command.

If Playwright or Chromium is missing the tests are skipped, unless ``TOUCHREG_REQUIRE_BROWSER=1`` or
``CI`` is set: then they fail (CI must not silently skip them).
"""

from __future__ import annotations

import argparse
import base64
import io
import os
import shutil
import time

import numpy as np
import pytest
import waiting

pytestmark = pytest.mark.browser

CHROMIUM = os.environ.get("TOUCHREG_CHROMIUM") or shutil.which("chromium") or "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--disable-gpu",
        "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run"]
CANVAS = 'canvas[data-engine^="three.js"]'


def _require_browser():
    missing = None
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        missing = "playwright is not installed (pip install playwright)"
    if missing is None and not os.path.exists(CHROMIUM):
        missing = f"chromium not found at {CHROMIUM} (apt-get install chromium)"
    if missing:
        if os.environ.get("TOUCHREG_REQUIRE_BROWSER") == "1" or os.environ.get("CI"):
            pytest.fail(f"browser tests are required here but {missing}")
        pytest.skip(missing)


# Generous limits: these tests share two cores with software WebGL and, in CI, other jobs (load 4+). Every
# wait is on a condition; the numbers only bound how long a broken app can hang the run.
SLOW = float(os.environ.get("TOUCHREG_TEST_SLOW", "3"))
ACTION_MS = 120_000  # Playwright's per-action limit (default 30 s: clicks timed out under load)
LOAD_MS = 300_000  # the first load unpacks and compiles 2.6 MB of viser's client under software WebGL


def wait_for(pred, timeout=20.0, what="condition", app=None, detail=None):
    """:func:`waiting.wait_for` with the deadline times ``SLOW``; on a timeout, the app's last notifications
    and ``detail()``."""
    try:
        return waiting.wait_for(pred, timeout * SLOW, what, step=0.05)
    except AssertionError as exc:
        if app is None and detail is None:
            raise
        extra = "" if app is None else f"; notifications: {app.notes[-3:]}"
        extra += "" if detail is None else f"; {detail()}"
        raise AssertionError(f"{exc}{extra}") from None


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    _require_browser()
    from playwright.sync_api import sync_playwright
    from touchreg.app.web import server as webserver

    p = argparse.ArgumentParser()
    webserver.add_parser(p.add_subparsers())
    log = tmp_path_factory.mktemp("browser") / "session.jsonl"
    args = p.parse_args(["serve", "--particles", "1000", "--draw", "1000", "--seed", "3", "--log", str(log)])
    server, app = webserver.build(args)
    notes = []
    real_notify = app.clients.notify
    app.clients.notify = lambda *a, **k: (notes.append(a), real_notify(*a, **k))
    app.notes = notes  # shown when a wait times out
    pw = sync_playwright().start()
    browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
    context = browser.new_context(viewport={"width": 1100, "height": 760})
    context.set_default_timeout(ACTION_MS)
    # every CSP violation of the page, recorded from before its first script runs
    context.add_init_script("""window.__csp = []; document.addEventListener('securitypolicyviolation', e =>
        window.__csp.push([e.violatedDirective, e.blockedURI, e.sourceFile, e.lineNumber]));""")
    page = context.new_page()
    first = page.goto(app.url, timeout=LOAD_MS)  # the URL `touchreg serve` prints: it carries the token
    page.wait_for_selector(CANVAS, timeout=LOAD_MS)
    wait_for(lambda: len(server.get_clients()) == 1, what="the tab to connect")
    state = {"stopped": False}
    yield {"app": app, "server": server, "page": page, "browser": browser, "context": context, "first": first,
           "state": state}
    browser.close()
    pw.stop()
    app.close()
    if not state["stopped"]:
        server.stop()


def shot(page) -> np.ndarray:
    """The 3D view as an (H, W, 4) float RGBA array, read from the WebGL canvas after the next frame
    (20x faster than a page screenshot under software WebGL)."""
    import matplotlib.image as mpimg

    url = page.evaluate("() => new Promise(r => requestAnimationFrame(() => requestAnimationFrame(() => "
                        "r(window.__viserMutable.canvas.toDataURL('image/png')))))")
    return mpimg.imread(io.BytesIO(base64.b64decode(url.split(",", 1)[1])), format="png")


def shown_in_page(page, handles, visible: bool) -> bool:
    """Whether the page's three.js objects of these scene nodes have taken this visibility."""
    names = [h.name for h in handles]
    return page.evaluate("([names, v]) => names.every(n => { const o = window.__viserMutable.nodeRefFromName[n]; "
                         "return o != null && o.visible === v; })", [names, visible])


def changed_after(page, *handles) -> float:
    """Fraction of the 3D view's pixels that change when the scene nodes ``handles`` are hidden (each shot
    once the page has applied the visibility; retried if the canvas was resized in between: the page may
    still be laying out). With no handles: what changes between two frames by itself."""
    def show(visible):
        for h in handles:
            h.visible = visible
        wait_for(lambda: shown_in_page(page, handles, visible), 20, f"the page to {'show' if visible else 'hide'} "
                 f"{[h.name for h in handles]}")

    for _ in range(3):
        before = shot(page)
        show(False)
        after = shot(page)
        show(True)
        if before.shape == after.shape:
            return float(np.mean(np.abs(before - after).max(axis=2) > 0.1))
    raise AssertionError(f"the canvas keeps changing size ({before.shape} vs {after.shape})")


def arrow_on_screen(page, points) -> list:
    """Where the page's own camera projects these scene points (normalized device coordinates: x and y in
    [-1, 1] are on the canvas, depth in [-1, 1] between the near and far planes)."""
    return page.evaluate("""pts => { const m = window.__viserMutable, n = m.nodeRefFromName['/pointer'];
        if (!n || !m.camera) return null; const V = n.position.constructor;
        return pts.map(p => { const v = new V(p[0], p[1], p[2]).applyMatrix4(n.parent.matrixWorld).project(m.camera);
                               return [v.x, v.y, v.z].map(a => +a.toFixed(3)); }); }""",
                         None if points is None else np.asarray(points, float).tolist())


def next_frame(page) -> None:
    """The page has drawn a frame after now (two animation frames: the next one may have begun already)."""
    page.evaluate("() => new Promise(r => requestAnimationFrame(() => requestAnimationFrame(() => r(true))))")


_reported: dict[int, list] = {}  # client id -> the cameras its browser reported, in arrival order


def set_camera(page, client, position, look_at) -> None:
    """Move the tab's camera and wait until its browser reports having applied it (a camera message with this
    position and look-at; viser's server-side setters stamp ``update_timestamp`` themselves, so it cannot tell),
    then for a frame drawn with it."""
    if client.client_id not in _reported:
        seen = _reported[client.client_id] = []
        client.camera.on_update(lambda cam: seen.append((np.array(cam.position), np.array(cam.look_at))))
    seen = _reported[client.client_id]
    position, look_at = np.asarray(position, float), np.asarray(look_at, float)
    tol = 1e-4 * max(1.0, float(np.linalg.norm(position - look_at)))
    k = len(seen)
    client.camera.position = tuple(position)
    client.camera.look_at = tuple(look_at)  # after the position: setting the position moves look_at along
    wait_for(lambda: any(np.abs(p - position).max() < tol and np.abs(q - look_at).max() < tol for p, q in seen[k:]),
             20, f"the browser to report the camera at {position.round(2)} looking at {look_at.round(2)} "
             f"(last reported: {seen[-1] if seen else None})")
    next_frame(page)


def press(page, name: str) -> None:
    """A real mouse click on a panel button, once Playwright has seen it visible, enabled, in the same place
    for two frames and not covered (a forced click at the button's last position was lost under load when
    the panel re-laid itself out between the measuring and the click)."""
    page.get_by_role("button", name=name, exact=True).click(timeout=ACTION_MS, no_wait_after=True)


def text_of(page, needle: str) -> str:
    return page.get_by_text(needle).first.inner_text()


def test_page_renders_the_part(env):
    page, app = env["page"], env["app"]

    def drawn():  # the first frames under software WebGL take a while
        img = shot(page)
        return img[..., 3].mean() > 0.02 and img[..., :3].std() > 0.02

    wait_for(drawn, 30, "the 3D view to show something (it stays blank)")
    assert changed_after(page, app.layers.object.mesh, app.layers.object.edges) > 0.02, \
        "hiding the mesh changed nothing: it was not rendered"
    assert page.evaluate("window.__viserMutable.nodeRefFromName['/object'] !== undefined")


def test_force_readout_follows_the_probe_pressing_the_part(env):
    page, app = env["page"], env["app"]

    def force():
        t = text_of(page, "|F| =")
        return float(t.split("|F| =")[1].split("N")[0])

    f_free = force()
    press(page, "Descend until contact")
    wait_for(lambda: app.rig.state().pending is not None and not app.rig.state().busy, 25, "the descent", app)
    wait_for(lambda: page.get_by_text("contact detected", exact=True).count() > 0, 10, "the badge in the page")
    # press: two 1-unit jogs down (the first stops at the contact, the second pushes on)
    page.get_by_label("Jog step").fill("1")
    serial = app.rig.state().pending.serial
    press(page, "-Z")
    wait_for(lambda: app.rig.state().pending is not None and app.rig.state().pending.serial > serial
             and not app.rig.state().moving, 10, "the jog to stop at the contact", app)
    press(page, "-Z")
    wait_for(lambda: force() > f_free + 12.0, 10, "the force readout to rise")  # ~20 N per unit pressed
    for _ in range(2):  # back to where the first jog stopped (still touching), then free
        wait_for(lambda: not app.rig.state().moving, 5, "the jog to end")
        z0 = app.rig.arm.true_tip_position()[2]
        press(page, "+Z")
        wait_for(lambda z0=z0: app.rig.arm.true_tip_position()[2] > z0 + 0.9 and not app.rig.state().moving, 10,
                 "the 1-unit jog up", app)
    wait_for(lambda: force() < f_free + 1.0, 10, "the force readout to drop after releasing")


def test_mouse_click_on_the_mesh_starts_there(env):
    page, app, server = env["page"], env["app"], env["server"]
    # the press detected a contact (still pending: the probe is 1 unit above it); look at where it
    # touched, as the operator does, then click the centre of the view
    wait_for(lambda: app.rig.state().pending is not None and not app.rig.state().moving, 10, "a detected contact", app)
    p = app.rig.world.to_object(app.rig.state().pending.position)[0]
    client = next(iter(server.get_clients().values()))
    set_camera(page, client, p + np.array([30.0, -60.0, 90.0]), p)
    box = page.locator(CANVAS).bounding_box()
    page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    wait_for(lambda: app.indicated is not None, 10, "the click to reach the server")
    # the click became the surface point on the ray through the view's centre
    ray_hit = app.stage.ray_model.raycast(np.asarray(client.camera.position)[None],
                                     (p - np.asarray(client.camera.position))[None])
    assert ray_hit.hit[0] and np.linalg.norm(app.indicated - ray_hit.points[0]) < 3.0
    assert np.linalg.norm(app.indicated - p) < 4.0
    press(page, "Start")
    wait_for(lambda: app.session.view.phase == "running", 20, "the registration to start")
    np.testing.assert_allclose(app.session.view.indicated_point, app.indicated)
    wait_for(lambda: page.get_by_text("Contacts 1").count() > 0, 10, "the status panel")
    assert len(app.layers.particles.segments.batched_positions) == 1000  # all within +-3 of the click: see below


def test_confirm_adds_a_contact_and_the_suggestion_moves(env):
    page, app = env["page"], env["app"]
    get_pos = "window.__viserMutable.nodeRefFromName['/suggestion'].position.toArray()"
    wait_for(lambda: page.evaluate("window.__viserMutable.nodeRefFromName['/suggestion'] !== undefined"), 10,
             "the suggestion region in the browser")
    before = np.array(page.evaluate(get_pos))
    np.testing.assert_allclose(before, app.session.view.suggestion.point, atol=1e-3)
    for _ in range(3):  # a simulated touch can miss the part (then ask for another suggestion)
        n_notes = len(app.notes)
        press(page, "Touch suggestion (simulated operator)")
        wait_for(lambda k=n_notes: (app.rig.state().pending is not None and not app.rig.state().busy)
                 or len(app.notes) > k, 30, "the touch", app)
        if app.rig.state().pending is not None:
            break
        old = before
        press(page, "New suggestion")
        wait_for(lambda o=old: np.linalg.norm(np.array(page.evaluate(get_pos)) - o) > 1e-3, 20,
                 "the new suggestion in the browser", app)
        before = np.array(page.evaluate(get_pos))
    wait_for(lambda: page.get_by_text("contact detected", exact=True).count() > 0, 20, "the badge in the page", app)
    press(page, "Confirm contact")
    wait_for(lambda: len(app.session.contacts) == 2, 20, "the contact to be added", app)
    wait_for(lambda: page.get_by_text("Contacts 2").count() > 0, 10, "the status panel to show it")
    wait_for(lambda: np.linalg.norm(np.array(page.evaluate(get_pos)) - before) > 1e-3, 10, "the suggestion to move")
    np.testing.assert_allclose(page.evaluate(get_pos), app.session.view.suggestion.point, atol=1e-3)
    assert app.latencies and app.latencies[-1] < 5.0
    # after two contacts the particles spread over the part: back to the overview, hide them, compare
    client = next(iter(env["server"].get_clients().values()))
    cam = env["server"].initial_camera
    set_camera(page, client, cam.position, cam.look_at)

    def count():
        return page.evaluate("""() => { let n = 0; window.__viserMutable.nodeRefFromName['/particles']
            .traverse(o => { if (o.isInstancedMesh) n += o.count; }); return n; }""")

    # the browser holds all the drawn particles (once the last update has arrived) ...
    wait_for(lambda: count() == 1000, 60, "the browser to hold all 1000 drawn particles", app)
    assert changed_after(page, app.layers.particles.segments) > 0.0005, "the particles were not rendered"  # drawn


def clear_view_of(model, point, normal, unit: float) -> np.ndarray:
    """A camera position facing the surface ``point`` with nothing of the part between: along the normal, a
    part's size away or half-way to whatever the normal's ray meets first (the suggestion may lie in a groove or
    under an overhang: from 2% of the demo part's surface a part's size along the normal sees another face)."""
    start = np.asarray(point, float) + 1e-4 * unit * normal
    hit = model.raycast(start[None], np.asarray(normal, float)[None])
    free = float(np.linalg.norm(hit.points[0] - start)) if hit.hit[0] else np.inf
    return np.asarray(point, float) + min(unit, 0.5 * free) * normal


def test_a_suggestion_on_the_far_side_gets_a_pointer(env):
    page, app, server = env["page"], env["app"], env["server"]
    client = next(iter(server.get_clients().values()))
    sug, stage = app.session.view.suggestion, app.stage
    n = sug.normal / np.linalg.norm(sug.normal)
    # mounted in the page: React sets the node's ref to the three.js object, and to null when it unmounts the
    # removed node (so `!== undefined` stays true after a removal)
    has = "window.__viserMutable.nodeRefFromName['/pointer'] != null"
    # a laptop-wide window: at 1100 px the control panel covers the right third of the view, where the
    # arrow of this suggestion points from (the pointer sits beside the part, not inside the panel's strip)
    page.set_viewport_size({"width": 1600, "height": 760})
    set_camera(page, client, sug.point - 2.0 * stage.unit * n, stage.model.reference_point)  # part in between
    wait_for(lambda: page.evaluate(has), 15, "the pointer in the browser", app)
    layer = app._pointers[client.client_id][1]
    # a thin arrow beside the part: ~300 of the 1.2 M pixels at this camera; at least 100 pixels must change,
    # and 10 times more than change between two frames by themselves. Measured again until it holds (a busy
    # tab may still be laying out its new size); on failure, where the page's camera puts the arrow's ends
    seen = []

    def rendered() -> bool:
        changed, still, n_px = changed_after(page, layer.arrow), changed_after(page), np.prod(shot(page).shape[:2])
        seen.append((round(changed * n_px), round(still * n_px)))
        return changed * n_px > 100 and changed > 10 * still

    wait_for(rendered, 60, "the pointer to be rendered",
             detail=lambda: f"(changed, still) pixels per try {seen}; arrow ends in the page's view (NDC x, y, "
             f"depth) {arrow_on_screen(page, layer.segment)}; canvas {shot(page).shape[:2]}")
    eye = clear_view_of(stage.ray_model, sug.point, n, stage.unit)
    set_camera(page, client, eye, sug.point)  # facing the suggestion
    wait_for(lambda: not page.evaluate(has), 15, "the pointer to go once the suggestion is in view", app,
             detail=lambda: f"suggestion unchanged: {app.session.view.suggestion is sug}; eye {eye.round(2)}, "
             f"camera {np.round(client.camera.position, 2)}")
    assert layer.arrow is None and layer.label is None
    cam = server.initial_camera
    set_camera(page, client, cam.position, cam.look_at)
    page.set_viewport_size({"width": 1100, "height": 760})


def test_a_second_tab_watches_and_cannot_command(env):
    page, app = env["page"], env["app"]
    n = len(app.session.contacts)
    assert page.get_by_text("This tab is the operator").count() > 0
    page.set_viewport_size({"width": 480, "height": 360})  # two software-rendered tabs share 2 cores
    t0 = time.monotonic()
    page2 = env["context"].new_page()  # same browser profile: it has the cookie
    try:
        page2.set_viewport_size({"width": 900, "height": 640})
        page2.goto(page.url, timeout=LOAD_MS)
        page2.wait_for_selector(CANVAS, timeout=LOAD_MS)
        wait_for(lambda: page2.get_by_text("Watching").count() > 0, 15, "the second tab to be told it watches")
        print(f"second tab up after {time.monotonic() - t0:.1f} s")
        (watcher,) = set(env["server"].get_clients()) - {app.clients.operator_id}

        def refusals() -> int:  # the notifications the server sent to the watching tab
            return sum(1 for a in app.notes if a[0] == watcher and "watching" in str(a[1]).lower())

        press(page2, "Confirm contact")
        wait_for(lambda: refusals() >= 1, 20, "the server to refuse the watcher's Confirm", app)
        # and the tab shows it (it closes after 8 s: waited for in the page, not by polling from here)
        page2.get_by_text("This tab is watching").first.wait_for(state="attached", timeout=ACTION_MS)
        press(page2, "Undo")
        wait_for(lambda: refusals() >= 2, 20, "the server to refuse the watcher's Undo", app)
        assert len(app.session.contacts) == n
    finally:
        page2.close()


# -- security (sec): the token flow, the headers and the CSP in a real browser -----------------------------------
def test_the_token_url_signs_in_and_reload_works_without_it(env):
    page, app, server = env["page"], env["app"], env["server"]
    assert "token=" in app.url and "token=" not in page.url  # traded for the cookie, gone from the address bar
    cookies = {c["name"]: c for c in env["context"].cookies()}
    c = cookies[f"touchreg_token_{server.get_port()}"]
    assert c["httpOnly"] and c["sameSite"] == "Strict" and c["value"] == app.security.token
    assert page.evaluate("document.cookie") == ""  # HttpOnly: page scripts cannot read it
    page.reload(timeout=LOAD_MS)
    page.wait_for_selector(CANVAS, timeout=LOAD_MS)
    wait_for(lambda: len(server.get_clients()) == 1 and page.get_by_text("This tab is the operator").count() > 0,
             30, "the reloaded tab to connect and command", app)


def test_a_browser_without_the_cookie_is_refused(env):
    server = env["server"]
    other = env["browser"].new_context()  # a fresh profile: no cookie
    try:
        p = other.new_page()
        r = p.goto(f"http://127.0.0.1:{server.get_port()}/")
        assert r.status == 403 and "needs the access token" in p.content()
        r = p.goto(f"http://127.0.0.1:{server.get_port()}/?token=not-the-token-123")
        assert r.status == 403
        assert p.locator(CANVAS).count() == 0
    finally:
        other.close()


def test_frame_and_csp_headers_are_sent_and_the_app_runs_under_them(env):
    page, first = env["page"], env["first"]
    h = page.request.get(page.url).headers  # the page itself (same cookie jar)
    assert h["x-frame-options"] == "DENY" and "frame-ancestors 'none'" in h["content-security-policy"]
    assert h["x-content-type-options"] == "nosniff" and h["referrer-policy"] == "no-referrer"
    assert first.headers["x-frame-options"] == "DENY"  # the sign-in response too
    # the app rendered and worked above (clicks, WebGL, the WebSocket); no violation but one: the Emscripten
    # bindings of viser's Gaussian-splat sorter worker build functions from strings ('unsafe-eval', which the
    # policy withholds); touchreg draws no splats
    violations = page.evaluate("window.__csp")
    other = [v for v in violations if not (v[0] == "script-src" and v[1] == "eval")]
    assert not other, other
    # a frame of the app inside another page is refused by the browser
    framer = env["browser"].new_page()
    try:
        framer.set_content(f'<iframe id="f" src="{page.url}"></iframe>')  # returns after the load event:
        # the frame's navigation has ended by then, refused (Chromium's error page in its place) or not
        child = [f for f in framer.frames if f != framer.main_frame]
        assert len(child) == 1 and child[0].url.startswith("chrome-error://"), [f.url for f in child]
        assert framer.frame_locator("#f").locator(CANVAS).count() == 0
    finally:
        framer.close()


def test_the_page_says_when_the_server_is_gone(env):
    page, app, server = env["page"], env["app"], env["server"]
    banner = page.locator("#touchreg-connection-banner")
    assert banner.count() == 1 and not banner.is_visible()
    app.close()
    server.stop()
    env["state"]["stopped"] = True
    banner.wait_for(state="visible", timeout=ACTION_MS)
    assert "Connection to the touchreg server lost" in banner.inner_text()
