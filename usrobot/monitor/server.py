"""HTTP side of the monitor: one page, ``/frame.jpg``, ``/state.json``, a server-sent-event stream, the run folder.

The standard library's ``ThreadingHTTPServer`` is enough: a handful of clients on a lab network, fixed routes,
one thread per connection (each blocking only itself), no dependency to install on a robot PC. The stream is
server-sent events (``/events``): one-way (nothing but a stop request ever goes back), plain HTTP that the
standard library serves without a websocket implementation, reconnects by itself (``EventSource``), readable
by a script with any HTTP client. Images do not go through the stream: the page asks
for ``/frame.jpg?after=N`` as soon as it has shown frame N, and the server answers when a newer frame exists (a
long poll): one request per frame shown, a slow client gets fewer frames, never a queue.

Security: no route moves anything. ``POST /stop`` (and, offline, ``POST /control`` for stepping a recording)
needs the page's per-run token (a page of another site cannot read it) and exists only on a loopback address;
bound elsewhere the page is read-only. Files are served from the run's folder only (resolved, symlinks
included, regular files, known types).
"""

from __future__ import annotations

import ipaddress
import json
import logging
import secrets
import socket
import threading
import time
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, unquote, urlsplit

import numpy as np

from usrobot.monitor.annotate import Overlay, draw, encode_jpeg
from usrobot.monitor.hub import Cursor, Hub

log = logging.getLogger(__name__)

#: per-client stream messages per second at most (rows are batched in between)
STREAM_HZ = 10.0
#: longest wait of ``/frame.jpg?after=N`` for a frame newer than N
FRAME_WAIT_S = 2.0
#: a client that takes longer than this to accept a write is dropped (its thread ends; nobody else waits)
CLIENT_TIMEOUT_S = 10.0
#: concurrent connections served; more are refused at once
MAX_CLIENTS = 32
HEARTBEAT_S = 2.0
#: how often the serving loop looks at its stop flag: ``stop`` (the end of every run with a monitor) waits this long
POLL_INTERVAL_S = 0.02
RUN_FILE_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".png": "image/png",
    ".jpg": "image/jpeg",
    ".json": "application/json",
    ".jsonl": "text/plain; charset=utf-8",
    ".csv": "text/csv; charset=utf-8",
    ".txt": "text/plain; charset=utf-8",
    ".yaml": "text/plain; charset=utf-8",
    ".md": "text/plain; charset=utf-8",
}


def is_loopback(host: str) -> bool:
    """Whether every address ``host`` names is a loopback one (so only this machine can connect)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        pass
    try:
        infos = socket.getaddrinfo(host, None)
    except OSError:
        return False
    return bool(infos) and all(ipaddress.ip_address(i[4][0]).is_loopback for i in infos)


def _placeholder_jpeg() -> bytes:
    img = np.full((240, 320), 40, np.uint8)
    return encode_jpeg(draw(img, Overlay(lines=("waiting for the first frame",))))


class MonitorHTTPServer(ThreadingHTTPServer):
    """The monitor's server: the hub it shows, the run folder it may serve, the stop and control hooks."""

    daemon_threads = True
    allow_reuse_address = True
    block_on_close = False

    def __init__(
        self,
        address: tuple[str, int],
        hub: Hub,
        *,
        run_dir: Path | None = None,
        on_stop: Callable[[], None] | None = None,
        on_control: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
        title: str = "usrobot monitor",
    ) -> None:
        host = address[0]
        self.address_family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self.hub = hub
        self.run_dir = run_dir.resolve() if run_dir is not None else None
        self.readonly = not is_loopback(host)
        self.on_stop = None if self.readonly else on_stop
        self.on_control = None if self.readonly else on_control
        self.token = secrets.token_urlsafe(16)
        self.title = title
        self.placeholder = _placeholder_jpeg()
        self._clients = threading.BoundedSemaphore(MAX_CLIENTS)
        page = resources.files("usrobot.monitor").joinpath("static/index.html").read_text(encoding="utf-8")
        config = {
            "token": self.token,
            "readonly": self.readonly,
            "stop": self.on_stop is not None,
            "controls": self.on_control is not None,
            "title": title,
            "stream_hz": STREAM_HZ,
        }
        self.page = page.replace("__MONITOR_CONFIG__", json.dumps(config).replace("<", "\\u003c")).encode()
        super().__init__(address, _Handler)

    @property
    def url(self) -> str:
        host, port = self.server_address[:2]
        shown = f"[{host}]" if ":" in host else host
        return f"http://{shown}:{port}/"

    def process_request(self, request, client_address) -> None:
        if not self._clients.acquire(blocking=False):
            self.shutdown_request(request)  # too many connections: refuse this one, keep serving the others
            return
        super().process_request(request, client_address)

    def process_request_thread(self, request, client_address) -> None:
        try:
            super().process_request_thread(request, client_address)
        finally:
            self._clients.release()

    def handle_error(self, request, client_address) -> None:
        """A client that went away mid-answer is normal (a closed tab): debug log, no traceback on stderr."""
        log.debug("monitor: request from %s failed", client_address, exc_info=True)

    def start(self) -> threading.Thread:
        """Serve in a daemon thread.

        ``stop`` returns within ``POLL_INTERVAL_S``: socketserver's shutdown waits for the serving loop's next look at
        its flag."""
        t = threading.Thread(target=self.serve_forever, kwargs={"poll_interval": POLL_INTERVAL_S}, name="monitor-http",
                             daemon=True)  # fmt: skip
        t.start()
        return t

    def stop(self) -> None:
        self.hub.close()
        self.shutdown()
        self.server_close()


class _Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    timeout = CLIENT_TIMEOUT_S
    server_version = "usrobot-monitor"
    server: MonitorHTTPServer

    def log_message(self, format: str, *args: Any) -> None:
        log.debug("%s %s", self.address_string(), format % args)

    # ------------------------------------------------------------------------------------------------
    def do_GET(self) -> None:
        url = urlsplit(self.path)
        path = url.path
        if path in ("/", "/index.html"):
            self._send(200, "text/html; charset=utf-8", self.server.page)
        elif path == "/frame.jpg":
            after = parse_qs(url.query).get("after", [""])[0]
            jpeg, seq = self.server.hub.jpeg(int(after) if after.isdigit() else None, FRAME_WAIT_S)
            self._send(200, "image/jpeg", jpeg or self.server.placeholder, {"X-Frame-Seq": str(seq)})
        elif path == "/state.json":
            self._json(200, self.server.hub.snapshot())
        elif path == "/events":
            self._events()
        elif path.startswith("/run/"):
            self._run_file(path[len("/run/") :])
        else:
            self._json(404, {"error": "not found"})

    def do_POST(self) -> None:
        path = urlsplit(self.path).path
        srv = self.server
        length = int(self.headers.get("Content-Length") or 0)
        if length > 4096:
            self.close_connection = True
            return self._json(413, {"error": "body too large"})
        body = self.rfile.read(length) if length else b""
        if path not in ("/stop", "/control"):
            return self._json(404, {"error": "not found"})
        if srv.readonly:
            return self._json(403, {"error": "read-only: the monitor is bound to a non-loopback address"})
        if not secrets.compare_digest(self.headers.get("X-Monitor-Token", ""), srv.token):
            return self._json(403, {"error": "missing or wrong X-Monitor-Token"})
        if path == "/stop":
            if srv.on_stop is None:
                return self._json(404, {"error": "nothing to stop"})
            log.warning("monitor: stop requested from %s (same path as Ctrl-C)", self.address_string())
            srv.on_stop()
            return self._json(202, {"ok": True, "note": "SIGINT sent to the run, as Ctrl-C would"})
        if srv.on_control is None:
            return self._json(404, {"error": "no controls in this mode"})
        try:
            request = json.loads(body or b"{}")
            if not isinstance(request, dict):
                raise ValueError("a JSON object is expected")
            return self._json(200, srv.on_control(request))
        except ValueError as exc:
            return self._json(400, {"error": str(exc)})

    def do_PUT(self) -> None:
        self._json(405, {"error": "method not allowed"})

    do_DELETE = do_PATCH = do_PUT

    # ------------------------------------------------------------------------------------------------
    def _send(self, code: int, ctype: str, body: bytes, headers: dict[str, str] | None = None) -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        for k, v in (headers or {}).items():
            self.send_header(k, v)
        self.end_headers()
        self.wfile.write(body)

    def _json(self, code: int, obj: Any) -> None:
        self._send(code, "application/json", json.dumps(obj, allow_nan=False, default=_jsonable).encode())

    def _events(self) -> None:
        """Server-sent events until the client goes or the hub closes; writes time out after CLIENT_TIMEOUT_S."""
        self.send_response(200)
        self.send_header("Content-Type", "text/event-stream")
        self.send_header("Cache-Control", "no-store")
        self.send_header("Connection", "close")
        self.end_headers()
        self.close_connection = True
        hub = self.server.hub
        cur = Cursor()
        period = 1.0 / STREAM_HZ
        try:
            self.wfile.write(b"retry: 1000\n\n")
            while True:
                t0 = time.monotonic()
                msg = hub.wait_message(cur, HEARTBEAT_S)
                if msg is None:
                    break
                data = json.dumps(msg, allow_nan=False, default=_jsonable, separators=(",", ":"))
                self.wfile.write(b"data: " + data.encode() + b"\n\n")
                self.wfile.flush()
                rest = period - (time.monotonic() - t0)
                if rest > 0:
                    time.sleep(rest)  # batch what comes in meanwhile into the next message
        except (OSError, ValueError):  # client gone, or stalled past the socket timeout
            log.debug("monitor: stream client %s dropped", self.address_string())

    def _run_file(self, rel: str) -> None:
        """A file of the run's folder; anything that resolves outside it (``..``, absolute, symlink) is a 404."""
        root = self.server.run_dir
        rel = unquote(rel)
        if root is None or not rel or "\x00" in rel:
            return self._json(404, {"error": "not found"})
        try:
            target = (root / rel).resolve()
        except (OSError, RuntimeError):
            return self._json(404, {"error": "not found"})
        ctype = RUN_FILE_TYPES.get(target.suffix.lower())
        if not target.is_relative_to(root) or not target.is_file() or ctype is None:
            return self._json(404, {"error": "not found"})
        self._send(200, ctype, target.read_bytes())


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serializable")
