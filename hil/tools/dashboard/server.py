"""``hil dashboard``: the operator's page, served on 127.0.0.1 by the standard library.

Why ``http.server`` (ThreadingHTTPServer) and Server-Sent Events: the data flows one
way, server to browser, at a fixed push rate, which is what SSE is (``EventSource``
in every browser, reconnecting by itself); the few commands go the other way as
plain ``POST`` requests with a JSON reply. No web framework or websocket package
is needed on the rig PC, and nothing is fetched at run time: the page, its script
(the plots are a small canvas strip chart of this package, ``static/plot.js``) and
its style are package data (``hil/tools/dashboard/static``).

Routes::

    GET  /                     the page (static/index.html)
    GET  /static/<file>        its script and style (only the package's own files)
    GET  /events               SSE: one "snapshot" event, then a "frame" event per push period
    GET  /api/snapshot         the snapshot as JSON
    POST /api/cmd/<name>       name = mode | stop | reset, body a JSON object (mode: {"mode": ...});
                               sent as the Zenoh query hil/<rig>/cmd/<name>; the reply is the
                               gateway's ({"accepted": ..., "reason": ...}), or a refusal
                               saying why it could not be sent

The server binds 127.0.0.1 unless ``allow_non_loopback`` (the same explicit opt-in as
the Zenoh side): it has command buttons and no authentication.
"""

from __future__ import annotations

import contextlib
import ipaddress
import json
import logging
import threading
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from typing import Any

from hil.link import zenoh_link as zl
from hil.link.commands import send_command
from hil.tools.dashboard.hub import DashboardHub, Limits

__all__ = ["COMMANDS", "DashboardServer", "check_host"]

log = logging.getLogger(__name__)

COMMANDS = ("mode", "stop", "reset")
CMD_TIMEOUT_S = 3.0
MAX_BODY_BYTES = 4096
_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
          ".css": "text/css; charset=utf-8", ".png": "image/png", ".svg": "image/svg+xml"}


def check_host(host: str, allow_non_loopback: bool = False) -> str:
    """``host`` if it is a loopback address (or allowed); ValueError naming it otherwise."""
    if allow_non_loopback:
        return host
    try:
        ok = host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:
        ok = False
    if not ok:
        raise ValueError(f"dashboard host: {host!r} is not a loopback address; the page sends commands "
                         "without authentication: use 127.0.0.1, or pass --allow-non-loopback")
    return host


def _static_files() -> dict[str, Any]:
    root = resources.files("hil.tools.dashboard").joinpath("static")
    return {p.name: p for p in root.iterdir() if p.is_file()}


class _Handler(BaseHTTPRequestHandler):
    server_version = "hil-dashboard"
    protocol_version = "HTTP/1.1"
    dash: DashboardServer            # set on the subclass made per server

    def log_message(self, fmt: str, *args: Any) -> None:
        log.debug("%s " + fmt, self.address_string(), *args)

    def _send(self, code: int, body: bytes, ctype: str, extra: dict[str, str] | None = None) -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        for k, v in (extra or {}).items():
            self.send_header(k, v)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, code: int, obj: Any) -> None:
        self._send(code, json.dumps(obj, allow_nan=False, default=str).encode(), "application/json")

    def do_GET(self) -> None:  # noqa: N802 - http.server's name
        path = self.path.split("?", 1)[0]
        if path in ("/", "/index.html"):
            path = "/static/index.html"
        if path.startswith("/static/"):
            f = self.dash.static.get(path[len("/static/"):])
            if f is None:
                self._send(HTTPStatus.NOT_FOUND, b"not found\n", "text/plain")
                return
            self._send(HTTPStatus.OK, f.read_bytes(), _TYPES.get("." + f.name.rsplit(".", 1)[-1],
                                                                 "application/octet-stream"))
        elif path == "/events":
            self._events()
        elif path == "/api/snapshot":
            self._json(HTTPStatus.OK, self.dash.hub.snapshot())
        else:
            self._send(HTTPStatus.NOT_FOUND, b"not found\n", "text/plain")

    do_HEAD = do_GET

    def do_POST(self) -> None:  # noqa: N802
        path = self.path.split("?", 1)[0]
        if not path.startswith("/api/cmd/"):
            self._send(HTTPStatus.NOT_FOUND, b"not found\n", "text/plain")
            return
        name = path[len("/api/cmd/"):]
        try:
            n = int(self.headers.get("Content-Length") or 0)
            if n > MAX_BODY_BYTES:
                raise ValueError(f"body of {n} bytes exceeds {MAX_BODY_BYTES}")
            body = self.rfile.read(n) if n else b"{}"
            args = json.loads(body or b"{}")
            if not isinstance(args, dict):
                raise ValueError("body is not a JSON object")
        except ValueError as exc:
            self._json(HTTPStatus.BAD_REQUEST, {"accepted": False, "reason": f"bad request: {exc}"})
            return
        self._json(HTTPStatus.OK, self.dash.command(name, args)["reply"])

    def _events(self) -> None:
        hub = self.dash.hub
        self.send_response(HTTPStatus.OK)
        self.send_header("Content-Type", "text/event-stream")
        self.send_header("Cache-Control", "no-store")
        self.send_header("Connection", "close")
        self.end_headers()
        self.close_connection = True

        def send(event: str, obj: Any) -> None:
            data = json.dumps(obj, allow_nan=False, separators=(",", ":"), default=str)
            self.wfile.write(f"event: {event}\ndata: {data}\n\n".encode())
            self.wfile.flush()

        try:
            snap = hub.snapshot()
            send("snapshot", snap)
            seq = snap["seq"]
            while not self.dash.closing.is_set():
                frames = hub.frames_after(seq, 1.0)
                if frames is None:                 # fell behind what is kept: start over
                    snap = hub.snapshot()
                    send("snapshot", snap)
                    seq = snap["seq"]
                elif frames:
                    for f in frames:
                        send("frame", f)
                    seq = frames[-1]["seq"]
                else:
                    self.wfile.write(b": keep-alive\n\n")
                    self.wfile.flush()
        except (BrokenPipeError, ConnectionResetError, TimeoutError, OSError):
            pass                                    # the browser went away


class DashboardServer:
    """The hub fed by Zenoh (state, health, liveliness of ``keys``), its ticker, and the
    HTTP server on ``host:port`` (``port=0``: any free one; see :attr:`port`, :attr:`url`).
    ``start()`` returns at once; ``close()`` stops everything it started."""

    def __init__(self, session, keys: zl.Keys, *, host: str = "127.0.0.1", port: int = 8080,
                 limits: Limits | None = None, window_s: float = 30.0, push_hz: float = 20.0,
                 allow_non_loopback: bool = False) -> None:
        self.session = session
        self.keys = keys
        self.host = check_host(host, allow_non_loopback)
        self.hub = DashboardHub(limits, window_s=window_s, push_hz=push_hz)
        self.static = _static_files()
        self.closing = threading.Event()
        handler = type("DashHandler", (_Handler,), {"dash": self})
        self.httpd = ThreadingHTTPServer((self.host, port), handler)
        self.httpd.daemon_threads = True
        self.port = self.httpd.server_address[1]
        self._subs: list = []
        self._watch = None
        self._threads: list[threading.Thread] = []

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    def start(self) -> DashboardServer:
        hub = self.hub
        self._subs = [zl.Subscriber(self.session, self.keys.state, hub.on_state),
                      zl.Subscriber(self.session, self.keys.health, hub.on_health)]
        self._watch = zl.watch_alive(self.session, self.keys, hub.on_alive)
        for target, name in ((lambda: hub.run_ticker(self.closing), "dashboard-ticker"),
                             (self.httpd.serve_forever, "dashboard-http")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        log.info("dashboard on %s", self.url)
        return self

    def command(self, name: str, args: dict) -> dict:
        """Send one command as ``hil/<rig>/cmd/<name>``; record and return {..., "reply": ...}."""
        if name not in COMMANDS:
            reply = {"accepted": False, "reason": f"unknown command {name!r} (one of {', '.join(COMMANDS)})"}
        else:
            try:
                reply = send_command(self.session, self.keys, name, args, timeout_s=CMD_TIMEOUT_S)
            except TimeoutError:
                reply = {"accepted": False, "reason": f"no reply from the gateway within {CMD_TIMEOUT_S:g} s "
                                                      "(is it running?)"}
            except ValueError as exc:
                reply = {"accepted": False, "reason": f"not sent: {exc}"}
            except Exception as exc:  # noqa: BLE001 - a Zenoh error is a reply too
                reply = {"accepted": False, "reason": f"not sent: {type(exc).__name__}: {exc}"}
        return self.hub.on_command(name, args, reply)

    def close(self) -> None:
        self.closing.set()
        self.hub.wake_waiters()
        if self._threads:                  # shutdown() waits for serve_forever: only if it runs
            with contextlib.suppress(Exception):
                self.httpd.shutdown()
        self.httpd.server_close()
        if self._watch is not None:
            self._watch.close()
        for s in self._subs:
            s.close()
        for t in self._threads:
            t.join(2.0)

    def __enter__(self) -> DashboardServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()
