"""The transport gate of the web app: who may load the page and open the WebSocket that moves the arm.

viser 1.1.1 serves its client page and its WebSocket on one port through ``websockets.asyncio.server.serve``
(``viser/infra/_infra.py``: ``serve(ws_handler, ..., process_request=viser_http_server)``). It checks
neither the ``Origin`` nor the ``Host`` header and has no authentication: any web page the operator opens
could connect to ``ws://127.0.0.1:PORT`` and press buttons. :func:`create_server` builds the
``viser.ViserServer`` while ``websockets.asyncio.server.serve`` is wrapped, so that viser's own call passes
through this module (no viser code copied):

- ``process_request`` (every HTTP request and WebSocket handshake, before viser sees it):
  1. **Host** must name this server (loopback names, the bound address, this machine's names, any IP
     literal when bound to a wildcard address, ``--allow-host``, the hosts of ``--allow-origin``): a DNS
     rebinding page reaches us under *its* name and is refused;
  2. **Origin**, when sent (browsers always send it on a WebSocket), must be this very origin
     (``http://`` + the Host header) or one of ``--allow-origin`` (a reverse proxy);
  3. **token** (unless ``--no-token``, loopback only): ``?token=`` in the URL, the cookie the page got
     for it, or ``Authorization: Bearer``; compared with ``hmac.compare_digest``. ``GET /?token=...``
     answers with the cookie (HttpOnly, SameSite=Strict, named after the port) and a same-origin
     redirect to the URL without the token, so reloads work and the token leaves the address bar.
  Refusals are HTTP 403 with one log line (``touchreg.security``) and a :class:`Refusal` for
  ``SecurityPolicy.on_refused`` (the app shows it to the operator), at most one per kind and origin
  every 10 s.
- ``process_response`` adds ``X-Frame-Options: DENY``, a Content-Security-Policy (``frame-ancestors
  'none'``; scripts only from this origin and the two inline scripts of viser's page, by hash; the
  WebSocket only to this origin), ``X-Content-Type-Options: nosniff``, ``Referrer-Policy: no-referrer``
  and ``Cache-Control: no-store``; it injects ``/__touchreg__/connection.js`` into viser's page: a
  banner that says when the server is gone (viser only greys the page out).
- the WebSocket handler: each client's ``recv`` goes through a token bucket (``max_messages_per_second``,
  ``message_burst``) and a filter. viser's consumer loop (``_message_consumer``) reads messages as fast as
  they arrive and starts a task per message without waiting for it; its GUI callbacks share one
  32-thread pool with an unbounded queue. One client could therefore queue millions of callbacks ahead of
  the operator's *Stop*. Throttling ``recv`` bounds what a client puts into that queue; websockets' own
  bounded incoming queue then pushes back on the sender through TCP. Messages are capped at
  ``max_message_bytes``; a ``GuiUpdateMessage`` may only change ``value`` (viser would ``setattr`` any
  attribute a client names, e.g. a handle's callback list); undecodable messages are dropped, and a client
  that keeps sending them is disconnected.

Pinned to viser 1.1.1 (pyproject): :func:`create_server` raises if viser did not call ``serve`` through the
wrapper, and ``tests/app/test_security.py`` checks that.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import dataclasses
import gzip
import hashlib
import hmac
import http
import ipaddress
import logging
import os
import re
import secrets
import socket
import threading
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from http.cookies import SimpleCookie
from pathlib import Path
from urllib.parse import parse_qsl, urlencode, urlsplit

log = logging.getLogger("touchreg.security")

VISER_VERSION = "1.1.1"
TOKEN_ENV = "TOUCHREG_TOKEN"
PREFIX = "/__touchreg__/"
BANNER_PATH = PREFIX + "connection.js"
ALIVE_PATH = PREFIX + "alive"
LOOPBACK_NAMES = frozenset({"localhost", "127.0.0.1", "::1"})
_TOKEN_RE = re.compile(r"^[A-Za-z0-9._~-]{12,256}$")  # goes into URLs and a cookie unescaped


class SecurityError(ValueError):
    """A security setting that cannot work (the message says what to do)."""


@dataclasses.dataclass(frozen=True)
class Refusal:
    """One refused request (what the operator is told)."""

    reason: str  # "host" | "origin" | "token"
    origin: str | None
    host: str | None
    path: str
    peer: str
    websocket: bool

    def describe(self) -> str:
        who = self.origin or f"{self.peer} (no Origin)"
        why = {"host": f"unknown Host {self.host!r}", "origin": "foreign origin",
               "token": "no valid token"}[self.reason]
        kind = "WebSocket" if self.websocket else "HTTP"
        return f"a connection from {who} was refused ({kind}, {why})"


@dataclasses.dataclass
class SecurityPolicy:
    """What the gate lets through. Build it with :meth:`for_bind` (the defaults for a listen address).

    ``token`` None means no authentication (only allowed on loopback, see :func:`resolve_token`).
    ``allowed_origins`` are full origins (``https://proxy.example.com``) accepted besides the server's own;
    ``allowed_hosts`` host names (no port) accepted in the Host header; ``any_ip_host`` accepts every IP
    literal there (wildcard binds: a rebinding attack needs a DNS name).
    """

    token: str | None
    allowed_origins: frozenset[str] = frozenset()
    allowed_hosts: frozenset[str] = LOOPBACK_NAMES
    any_ip_host: bool = False
    max_messages_per_second: float = 200.0  # viser's client sends at most ~20/s per control (50 ms throttle)
    message_burst: int = 400
    max_message_bytes: int = 1 << 20  # viser allows 50 MB (for get_render, which touchreg does not use)
    max_bad_messages: int = 20
    on_refused: Callable[[Refusal], None] | None = None

    @classmethod
    def for_bind(cls, host: str, token: str | None, allow_origins: Iterable[str] = (),
                 allow_hosts: Iterable[str] = ()) -> SecurityPolicy:
        origins = {_normalize_origin(o) for o in allow_origins}
        hosts = set(LOOPBACK_NAMES) | {h.strip().lower().strip("[]") for h in allow_hosts if h.strip()}
        hosts |= {urlsplit(o).hostname or "" for o in origins} - {""}
        h = host.strip().lower().strip("[]")
        wildcard = h in ("", "0.0.0.0", "::")
        if not wildcard:
            hosts.add(h)
        if wildcard or not is_loopback(h):
            for name in (socket.gethostname(), socket.getfqdn()):
                if name:
                    hosts.add(name.lower())
        return cls(token=token, allowed_origins=frozenset(origins), allowed_hosts=frozenset(hosts),
                   any_ip_host=wildcard)

    # -- checks (pure: used by the gate and by the tests) ----------------------------------------------------
    def host_ok(self, host_header: str | None) -> bool:
        name = _host_name(host_header)
        if name == "":
            return False
        if name is None:
            return False
        if name in self.allowed_hosts:
            return True
        if self.any_ip_host:
            try:
                ipaddress.ip_address(name)
                return True
            except ValueError:
                return False
        return False

    def origin_ok(self, origin: str, host_header: str | None) -> bool:
        o = origin.strip().lower().rstrip("/")
        if o in self.allowed_origins:
            return True
        return host_header is not None and o == "http://" + host_header.strip().lower()

    def token_ok(self, candidate: str | None) -> bool:
        if self.token is None:
            return True
        if not candidate:
            return False
        return hmac.compare_digest(candidate.encode("utf-8", "replace"), self.token.encode())


def is_loopback(host: str) -> bool:
    h = host.strip().lower().strip("[]")
    if h == "localhost":
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False


def resolve_token(*, token: str | None = None, token_file: str | Path | None = None, no_token: bool = False,
                  host: str = "127.0.0.1", environ=None) -> str | None:
    """The server's token: ``--token``, else ``--token-file``, else ``$TOUCHREG_TOKEN``, else a new random one.
    ``--no-token`` (None) only on a loopback address. Raises :class:`SecurityError` with what to do."""
    environ = os.environ if environ is None else environ
    if no_token:
        if token or token_file:
            raise SecurityError("--no-token contradicts --token/--token-file: choose one")
        if not is_loopback(host):
            raise SecurityError(f"refusing to listen on {host} without a token: anyone who can reach the port could "
                                "move the arm. Drop --no-token (a token is made for you and printed in the URL), "
                                "or listen on 127.0.0.1")
        return None
    if token:
        value, source = token, "--token"
    elif token_file:
        p = Path(token_file).expanduser()
        try:
            value = p.read_text().strip()
        except OSError as exc:
            raise SecurityError(f"cannot read --token-file {p}: {exc.strerror or exc}") from exc
        source = f"--token-file {p}"
    elif environ.get(TOKEN_ENV, "").strip():
        value, source = environ[TOKEN_ENV].strip(), f"${TOKEN_ENV}"
    else:
        return secrets.token_urlsafe(32)
    if not _TOKEN_RE.match(value):
        raise SecurityError(f"the token from {source} must be 12-256 characters of A-Z a-z 0-9 . _ ~ - "
                            "(e.g. python3 -c 'import secrets; print(secrets.token_urlsafe(32))')")
    return value


def cookie_name(port: int) -> str:
    # Cookies are shared by every port of a host: one name per port keeps two servers apart.
    return f"touchreg_token_{int(port)}"


def token_url(server, policy: SecurityPolicy, host: str | None = None) -> str:
    """The URL to open (carries the token). ``host`` defaults to the address the server listens on, with
    loopback for a wildcard bind."""
    h = host or server.get_host()
    if h in ("", "0.0.0.0"):
        h = "127.0.0.1"
    elif h == "::":
        h = "::1"
    if ":" in h:
        h = f"[{h}]"
    base = f"http://{h}:{server.get_port()}/"
    return base if policy.token is None else base + "?token=" + policy.token


# -- the gate --------------------------------------------------------------------------------------------------
class _TokenBucket:
    def __init__(self, rate: float, burst: int) -> None:
        self.rate, self.burst = float(rate), float(burst)
        self.tokens, self.t = float(burst), time.monotonic()

    async def take(self) -> None:
        while True:
            now = time.monotonic()
            self.tokens = min(self.burst, self.tokens + (now - self.t) * self.rate)
            self.t = now
            if self.tokens >= 1.0:
                self.tokens -= 1.0
                return
            await asyncio.sleep((1.0 - self.tokens) / self.rate)


class Gate:
    """The hooks :func:`create_server` installs (one per server); counters for tests and the operator."""

    def __init__(self, policy: SecurityPolicy) -> None:
        self.policy = policy
        self.installed = False
        self.port: int | None = None
        self.refused: list[Refusal] = []
        self.dropped_messages = 0
        self.throttled_clients = 0
        self._viser_http = None
        self._last_note: dict[tuple, float] = {}
        self._notes = ThreadPoolExecutor(1, thread_name_prefix="touchreg-security")
        self._csp_hashes: tuple[str, ...] = ()
        self._index_cache: dict[bool, bytes] = {}
        self._lock = threading.Lock()

    # -- install -----------------------------------------------------------------------------------------------
    def wrap_serve(self, orig_serve):
        def serve(handler, *args, process_request=None, process_response=None, **kwargs):
            self._viser_http = process_request
            self._viser_response = process_response
            self.installed = True
            kwargs["max_size"] = min(kwargs.get("max_size") or self.policy.max_message_bytes,
                                     self.policy.max_message_bytes)
            return orig_serve(self._wrap_handler(handler), *args, process_request=self.process_request,
                              process_response=self.process_response, **kwargs)

        return serve

    def prepare_page(self, index_html: str) -> None:
        """CSP hashes of the inline scripts of viser's page (its loader and the module it unpacks)."""
        self._csp_hashes = tuple(_sha(s.encode()) for s in viser_inline_scripts(index_html))

    # -- HTTP / handshake ---------------------------------------------------------------------------------------
    def process_request(self, connection, request):
        headers = request.headers
        host = _one(headers, "Host")
        origin = _one(headers, "Origin")
        is_ws = "websocket" in (_one(headers, "Upgrade") or "").lower()
        url = urlsplit(request.path)
        peer = _peer(connection)
        if not self.policy.host_ok(host):
            return self._refuse("host", origin, host, url.path, peer, is_ws)
        if origin is not None and not self.policy.origin_ok(origin, host):
            return self._refuse("origin", origin, host, url.path, peer, is_ws)
        query = parse_qsl(url.query, keep_blank_values=True)
        q_token = next((v for k, v in query if k == "token"), None)
        if self.policy.token is not None:
            if q_token is not None:
                if not self.policy.token_ok(q_token):
                    return self._refuse("token", origin, host, url.path, peer, is_ws)
                if not is_ws and url.path in ("", "/", "/index.html"):
                    rest = urlencode([(k, v) for k, v in query if k != "token"])
                    return self._login(url.path + ("?" + rest if rest else ""), host)
            elif not (self._cookie_ok(headers) or self._bearer_ok(headers)):
                return self._refuse("token", origin, host, url.path, peer, is_ws)
        if url.path == ALIVE_PATH:
            return _response(http.HTTPStatus.NO_CONTENT, b"", "text/plain")
        if url.path == BANNER_PATH:
            return _response(http.HTTPStatus.OK, BANNER_JS.encode(), "text/javascript; charset=utf-8")
        if is_ws or self._viser_http is None:
            return None
        if url.path in ("", "/", "/index.html"):
            return self._index(connection, request)
        return self._viser_http(connection, request)

    def process_response(self, connection, request, response):
        if response.status_code == http.HTTPStatus.SWITCHING_PROTOCOLS:
            return None
        host = request.headers.get("Host") or ""
        h = response.headers
        for k, v in self.security_headers(host).items():
            if k not in h:
                h[k] = v
        return None

    def security_headers(self, host: str) -> dict[str, str]:
        scripts = " ".join(f"'sha256-{x}'" for x in self._csp_hashes)
        ws = f" ws://{host}" if host else ""
        csp = ("default-src 'none'; "
               f"script-src 'self' {scripts} 'wasm-unsafe-eval'; "
               "worker-src 'self' blob:; "
               "style-src 'self' 'unsafe-inline'; "  # viser's UI library injects <style> at run time
               "img-src 'self' data: blob:; font-src 'self' data:; media-src 'self' data: blob:; "
               f"connect-src 'self'{ws} data: blob:; "
               "object-src 'none'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'")
        return {"Content-Security-Policy": csp, "X-Frame-Options": "DENY", "X-Content-Type-Options": "nosniff",
                "Referrer-Policy": "no-referrer", "Cache-Control": "no-store",
                "Cross-Origin-Opener-Policy": "same-origin", "Cross-Origin-Resource-Policy": "same-origin"}

    def _index(self, connection, request):
        use_gzip = "gzip" in request.headers.get("Accept-Encoding", "")
        with self._lock:
            body = self._index_cache.get(use_gzip)
            if body is None:
                from websockets.datastructures import Headers
                from websockets.http11 import Request

                plain = Request(request.path, Headers([(k, v) for k, v in request.headers.raw_items()
                                                       if k.lower() != "accept-encoding"]))
                resp = self._viser_http(connection, plain)
                if resp is None or resp.status_code != 200:
                    return resp
                html = resp.body.decode("utf-8")
                if not self._csp_hashes:
                    self.prepare_page(html)
                tag = f'<script src="{BANNER_PATH}" defer></script>'
                html = html.replace("</head>", tag + "</head>", 1)
                body = html.encode()
                self._index_cache[False] = body
                self._index_cache[True] = gzip.compress(body)
                body = self._index_cache[use_gzip]
        r = _response(http.HTTPStatus.OK, body, "text/html; charset=utf-8")
        if use_gzip:
            r.headers["Content-Encoding"] = "gzip"
        return r

    def _login(self, target: str, host: str | None):
        """Trade ``?token=`` for the cookie; a same-origin refresh (not a 30x) to the URL without it, so the
        SameSite=Strict cookie is sent even when the link was opened from another site."""
        c = SimpleCookie()
        name = cookie_name(self.port or 0)
        c[name] = self.policy.token
        c[name]["httponly"] = True
        c[name]["samesite"] = "Strict"
        c[name]["path"] = "/"
        target = target or "/"
        esc = target.replace("&", "&amp;").replace('"', "&quot;")
        body = (f'<!doctype html><meta charset="utf-8"><meta http-equiv="refresh" content="0; url={esc}">'
                f'<title>touchreg</title><p>Signed in. <a href="{esc}">Continue</a>.</p>').encode()
        r = _response(http.HTTPStatus.OK, body, "text/html; charset=utf-8")
        r.headers["Set-Cookie"] = c[name].OutputString()
        return r

    def _cookie_ok(self, headers) -> bool:
        name = cookie_name(self.port or 0)
        for raw in headers.get_all("Cookie"):
            c = SimpleCookie()
            try:
                c.load(raw)
            except Exception:  # noqa: BLE001 - a malformed cookie header is just not a valid token
                continue
            if name in c and self.policy.token_ok(c[name].value):
                return True
        return False

    def _bearer_ok(self, headers) -> bool:
        auth = headers.get("Authorization", "")
        return auth[:7].lower() == "bearer " and self.policy.token_ok(auth[7:].strip())

    def _refuse(self, reason, origin, host, path, peer, is_ws):
        r = Refusal(reason, origin, host, path, peer, is_ws)
        self.refused.append(r)
        if len(self.refused) > 1000:
            del self.refused[:500]
        key = (reason, origin, is_ws)
        now = time.monotonic()
        if now - self._last_note.get(key, -1e9) >= 10.0:
            self._last_note[key] = now
            log.warning("refused %s %s from %s: %s", "WebSocket" if is_ws else "GET", path, peer, r.describe())
            notify = reason in ("host", "origin") or is_ws  # a stale tab's polls only go to the log
            if notify and self.policy.on_refused is not None:
                self._notes.submit(_safe, self.policy.on_refused, r)
        text = {"host": "Unknown Host: this server answers only under its own names.\n",
                "origin": "Cross-origin requests are refused.\n",
                "token": "touchreg: this page needs the access token. Open the URL that `touchreg serve` printed "
                         "(it ends in ?token=...).\n"}[reason]
        return _response(http.HTTPStatus.FORBIDDEN, text.encode(), "text/plain; charset=utf-8")

    # -- per-client input bounds ---------------------------------------------------------------------------------
    def _wrap_handler(self, handler):
        async def guarded(connection):
            bucket = _TokenBucket(self.policy.max_messages_per_second, self.policy.message_burst)
            recv = connection.recv
            bad = 0
            throttled = False

            async def limited_recv(*args, **kwargs):
                nonlocal bad, throttled
                while True:
                    if bucket.tokens < 1.0 and not throttled:
                        throttled = True
                        self.throttled_clients += 1
                        log.warning("client %s sends faster than %g messages/s: throttled", _peer(connection),
                                    self.policy.max_messages_per_second)
                    await bucket.take()
                    raw = await recv(*args, **kwargs)
                    if _acceptable(raw, self._gui_handle):
                        return raw
                    self.dropped_messages += 1
                    bad += 1
                    if bad > self.policy.max_bad_messages:
                        log.warning("client %s sent %d malformed messages: disconnected", _peer(connection), bad)
                        await connection.close(1008, "malformed messages")
                        while True:  # drain what was buffered until recv raises ConnectionClosed
                            await recv(*args, **kwargs)

            connection.recv = limited_recv
            return await handler(connection)

        return guarded

    def close(self) -> None:
        self._notes.shutdown(wait=False)

    def _gui_handle(self, uuid):
        server = getattr(self, "server", None)
        if server is None:
            return None
        return server.gui._gui_input_handle_from_uuid.get(uuid)  # viser 1.1.1 internals (pinned)


def _value_ok(handle, value) -> bool:
    """A value the control could have produced: the type of its current value, finite, within min/max, one of
    its options; nothing for a disabled control. viser casts and stores whatever arrives (an int of 1e300
    then cannot be serialized: every client's connection breaks on the broadcast)."""
    if getattr(handle, "disabled", False):
        return False
    cur = handle._impl.value
    if isinstance(cur, bool):
        return isinstance(value, bool)
    if isinstance(cur, (int, float)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not abs(value) < 1e15:
            return False  # also NaN
        lo, hi = getattr(handle, "min", None), getattr(handle, "max", None)
        return (lo is None or value >= lo) and (hi is None or value <= hi)
    if isinstance(cur, str):
        options = getattr(handle, "options", None)
        return isinstance(value, str) and len(value) <= 10_000 and (options is None or value in options)
    if isinstance(cur, tuple):
        return (isinstance(value, (list, tuple)) and len(value) == len(cur)
                and all(isinstance(v, type(c)) or (isinstance(c, float) and isinstance(v, int)) for v, c in
                        zip(value, cur, strict=True)))
    return True


def _acceptable(raw, gui_handle=lambda uuid: None) -> bool:
    """A message viser can decode, and a GuiUpdateMessage that only sets ``value`` (what viser's client sends)
    to a value the control could have produced (:func:`_value_ok`)."""
    if not isinstance(raw, (bytes, bytearray)):
        return False
    try:
        import msgspec
        from viser._messages import Message

        m = msgspec.msgpack.decode(raw)
        if not isinstance(m, dict) or not isinstance(m.get("type"), str):
            return False
        if m["type"] == "GuiUpdateMessage":
            upd = m.get("updates")
            if not isinstance(upd, dict) or set(upd) != {"value"}:
                return False
            handle = gui_handle(m.get("uuid"))
            if handle is not None and not _value_ok(handle, upd["value"]):
                return False
        Message.deserialize(raw)
        return True
    except Exception:  # noqa: BLE001 - anything viser could not decode is dropped here, not in its consumer
        return False


def _one(headers, name: str) -> str | None:
    """A header that must appear at most once (a repeated Host or Origin is refused: "" never matches)."""
    values = headers.get_all(name)
    return None if not values else values[0] if len(values) == 1 else ""


def _safe(fn, *args) -> None:
    try:
        fn(*args)
    except Exception as exc:  # noqa: BLE001 - a failing notification must not break the gate
        log.warning("on_refused callback failed: %s", exc)


def _response(status: http.HTTPStatus, body: bytes, ctype: str):
    from websockets.datastructures import Headers
    from websockets.http11 import Response

    return Response(int(status), status.phrase, Headers({"Content-Type": ctype, "Content-Length": str(len(body))}),
                    body)


def _peer(connection) -> str:
    try:
        a = connection.remote_address
        return f"{a[0]}:{a[1]}"
    except Exception:  # noqa: BLE001
        return "?"


def _host_name(host_header: str | None) -> str | None:
    if not host_header:
        return None
    h = host_header.strip().lower()
    if h.startswith("["):
        end = h.find("]")
        return h[1:end] if end > 0 else None
    name, _, port = h.rpartition(":")
    if name and port.isdigit():
        return name
    return h


def _normalize_origin(o: str) -> str:
    o = o.strip().lower().rstrip("/")
    u = urlsplit(o)
    if u.scheme not in ("http", "https") or not u.hostname or u.path or u.query:
        raise SecurityError(f"--allow-origin {o!r}: give a full origin like https://robot.example.com or "
                            "http://10.0.0.5:8080")
    return o


def _sha(b: bytes) -> str:
    return base64.b64encode(hashlib.sha256(b).digest()).decode()


# -- viser's page ------------------------------------------------------------------------------------------------
_LOADER = re.compile(r'<script data-p="([^"]*)" data-ss="(\d+)" data-cs="(\d+)">(.*?)</script>', re.S)
_B88 = "!#$%()*+,-./0123456789:;=?@ABCDEFGHIJKLMNOPQRSTUVWXYZ[\\]^_abcdefghijklmnopqrstuvwxyz{|}~"


def viser_inline_scripts(index_html: str) -> tuple[str, str]:
    """The two scripts viser 1.1.1's page runs inline: its loader, and the module the loader unpacks (base-88,
    zstd) and inserts as an inline ``<script type=module>``. A CSP allows both by their sha256 only."""
    m = _LOADER.search(index_html)
    if m is None:
        raise RuntimeError(f"viser's client page is not the one of viser {VISER_VERSION} (no packed loader script): "
                           "the Content-Security-Policy cannot be built; check the viser pin")
    payload, ss, cs, loader = m.group(1), int(m.group(2)), int(m.group(3)), m.group(4)
    import zstandard

    raw = zstandard.ZstdDecompressor().decompress(_b88decode(payload), max_output_size=ss + cs)
    if len(raw) != ss + cs:
        raise RuntimeError("viser's packed client has an unexpected size: check the viser pin")
    return loader, raw[ss:].decode("utf-8")


def _b88decode(s: str) -> bytes:
    val = {c: i for i, c in enumerate(_B88)}
    out = bytearray()
    n5 = len(s) - len(s) % 5
    for i in range(0, n5, 5):
        v = 0
        for ch in s[i:i + 5]:
            v = v * 88 + val[ch]
        out += (v & 0xFFFFFFFF).to_bytes(4, "big")
    r = len(s) % 5
    if r:
        v = 0
        for ch in s[n5:]:
            v = v * 88 + val[ch]
        out += (v % (1 << (8 * (r - 1)))).to_bytes(r - 1, "big")
    return bytes(out)


# -- installing it -------------------------------------------------------------------------------------------------
_PATCH_LOCK = threading.Lock()


@contextlib.contextmanager
def _without_viser_banner():
    """viser 1.1.1 prints a box with its URL whatever ``verbose`` says (``rich.print(Panel(...))`` in
    ``ViserServer.__init__``); that URL carries no token and is refused, so the only URL the operator sees
    is the one ``touchreg serve`` prints. Drops only that panel; anything else viser prints still shows."""
    import rich
    from rich.panel import Panel

    real = rich.print

    def print_but_the_banner(*objects, **kwargs):
        if len(objects) == 1 and isinstance(objects[0], Panel):
            return
        real(*objects, **kwargs)

    rich.print = print_but_the_banner
    try:
        yield
    finally:
        rich.print = real


def create_server(policy: SecurityPolicy, **viser_kwargs):
    """A ``viser.ViserServer(**viser_kwargs)`` whose HTTP and WebSocket traffic passes through the gate.

    Raises RuntimeError (and stops the server) if viser did not call ``websockets.asyncio.server.serve``
    through the wrapper (a viser other than the pinned one). The gate is ``server.touchreg_gate``.
    """
    import viser
    import websockets.asyncio.server as wss

    if viser.__version__ != VISER_VERSION:
        raise RuntimeError(f"touchreg's transport gate is written for viser {VISER_VERSION}, found "
                           f"{viser.__version__}: re-check viser/infra/_infra.py before changing the pin")
    gate = Gate(policy)
    page = Path(viser.__file__).resolve().parent / "client" / "build" / "index.html"
    if page.is_file():
        gate.prepare_page(page.read_text())
    with _PATCH_LOCK:
        orig = wss.serve
        wss.serve = gate.wrap_serve(orig)
        try:
            with _without_viser_banner():
                server = viser.ViserServer(**viser_kwargs)
        finally:
            wss.serve = orig
    if not gate.installed:
        server.stop()
        raise RuntimeError("viser did not open its server through websockets.asyncio.server.serve: the "
                           "transport gate (Origin/Host/token checks) is NOT installed; refusing to serve")
    gate.port = server.get_port()
    gate.server = server
    server.touchreg_gate = gate
    return server


def gate_of(server) -> Gate:
    return server.touchreg_gate


# -- the page's connection banner (served same-origin, allowed by the CSP's script-src 'self') ----------------------
BANNER_JS = r"""(() => {
  "use strict";
  const ALIVE = "/__touchreg__/alive";
  let fails = 0;
  const bar = document.createElement("div");
  bar.id = "touchreg-connection-banner";
  bar.setAttribute("role", "alert");
  bar.style.cssText = "position:fixed;top:0;left:0;right:0;z-index:2147483647;padding:10px 16px;" +
    "background:#c92a2a;color:#fff;font:600 15px/1.4 system-ui,sans-serif;text-align:center;display:none";
  const title = document.title;
  const show = (text) => {
    if (bar.textContent !== text) bar.textContent = text;
    bar.style.display = "block";
    document.title = "\u26a0 touchreg: not connected";
  };
  const hide = () => { bar.style.display = "none"; document.title = title; };
  async function check() {
    const ctl = new AbortController();
    const timer = setTimeout(() => ctl.abort(), 5000);
    try {
      const r = await fetch(ALIVE, { cache: "no-store", credentials: "same-origin", signal: ctl.signal });
      fails = 0;
      if (r.status === 204) hide();
      else show("The touchreg server refused this page (it restarted with a new access token?): open the URL " +
                "that touchreg serve printed.");
    } catch (e) {
      fails += 1;
      if (fails >= 2) show("Connection to the touchreg server lost \u2014 this page is not commanding the arm. " +
                           "It reconnects by itself when the server is back.");
    } finally {
      clearTimeout(timer);
      setTimeout(check, 1000);
    }
  }
  const start = () => { document.body.appendChild(bar); check(); };
  if (document.readyState === "loading") document.addEventListener("DOMContentLoaded", start); else start();
})();
"""
