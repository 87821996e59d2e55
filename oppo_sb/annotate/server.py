"""The labelling page's web server (standard library only).

Routes (nothing else is served; no path from a request touches the file system):
``GET /`` the page, ``GET /page.js`` and ``/page.css``, ``GET /api/state``,
``GET /media/<query>/<left|right>`` (a filmstrip PNG, or JSON curves where the dataset
cannot be rendered), ``POST /api/answer`` ``{"query_id", "choice"}`` and
``POST /api/undo``. Requests must name this server in ``Host`` (no DNS rebinding), any
``Origin`` must be this server's own, and POSTs carry the page's token; media and answers
exist only for queries this server has issued.
"""

from __future__ import annotations

import functools
import json
import queue
import secrets
import sys
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from typing import Any

from oppo_sb.annotate.render import (
    SegmentRenderer,
    curves,
    filmstrip,
    value_ranges,
    why_not_renderable,
)
from oppo_sb.annotate.store import AnswerStore, Query
from oppo_sb.errors import OPPOError

PREFETCH = 3
"""Pairs rendered ahead of the one on screen."""
CACHE = 12


class MediaWorker:
    """Renders pairs in one thread (the GL context's) ahead of need; ``get`` waits for one."""

    def __init__(self, store: AnswerStore) -> None:
        self.store = store
        self.reason = why_not_renderable(store.dataset)
        self._jobs: queue.Queue[int | None] = queue.Queue()
        self._done: OrderedDict[int, tuple[bytes, bytes]] = OrderedDict()
        self._failed: dict[int, str] = {}
        self._ready = threading.Condition()
        self.seconds_per_frame: list[float] = []
        self._thread: threading.Thread | None = None
        if self.reason is None:
            started = threading.Event()
            self._thread = threading.Thread(target=self._run, args=(started,), daemon=True,
                                            name="oppo-sb-render")
            self._thread.start()
            started.wait()

    @functools.cached_property
    def ranges(self) -> dict[str, Any]:
        """The curves' scale (computed once, on the first curves request)."""
        return value_ranges(self.store.dataset)

    @property
    def mode(self) -> str:
        return "video" if self.reason is None else "curves"

    def _run(self, started: threading.Event) -> None:
        try:
            renderer = SegmentRenderer(self.store.dataset)
        except (RuntimeError, ValueError) as exc:
            self.reason = str(exc)
            started.set()
            return
        started.set()
        try:
            while (query_id := self._jobs.get()) is not None:
                with self._ready:
                    if query_id in self._done:
                        continue
                q = self.store.queries[query_id]
                try:
                    begun = time.perf_counter()
                    left = renderer.frames(q.position_i, q.start_i, q.length)
                    right = renderer.frames(q.position_j, q.start_j, q.length)
                    self.seconds_per_frame.append((time.perf_counter() - begun) / (2 * q.length))
                    pair = (filmstrip(left), filmstrip(right))
                except Exception as exc:  # keep serving; this pair answers with the reason
                    with self._ready:
                        self._failed[query_id] = f"{type(exc).__name__}: {exc}"
                        self._ready.notify_all()
                    continue
                with self._ready:
                    self._done[query_id] = pair
                    while len(self._done) > CACHE:
                        self._done.popitem(last=False)
                    self._ready.notify_all()
        finally:
            renderer.close()

    def want(self, queries: list[Query]) -> None:
        for q in queries:
            with self._ready:
                known = q.query_id in self._done
            if not known and self.mode == "video":
                self._jobs.put(q.query_id)

    def get(self, query: Query, side: str, timeout: float = 120.0) -> bytes:
        self.want([query])
        with self._ready:
            self._ready.wait_for(lambda: query.query_id in self._done
                                 or query.query_id in self._failed, timeout)
            if query.query_id in self._failed:
                raise RuntimeError(self._failed[query.query_id])
            pair = self._done.get(query.query_id)
        if pair is None:
            raise RuntimeError("rendering timed out")
        return pair[0 if side == "left" else 1]

    def close(self) -> None:
        if self._thread is not None:
            self._jobs.put(None)
            self._thread.join(timeout=10)


@dataclass
class Session:
    """What one server knows beyond the store: issued queries and answer times."""

    store: AnswerStore
    media: MediaWorker
    fps: float
    token: str = field(default_factory=lambda: secrets.token_urlsafe(24))
    issued: dict[int, float] = field(default_factory=dict)  # query -> when first shown
    seconds: list[float] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def state(self) -> dict[str, Any]:
        with self.lock:
            remaining = self.store.remaining()
            upcoming = remaining[:1 + PREFETCH]
            now = time.monotonic()
            for q in upcoming:
                self.issued.setdefault(q.query_id, now)
            current = upcoming[0] if upcoming else None
            self.media.want(upcoming)
            done = len(self.store.queries) - len(remaining)
            return {
                "annotator": self.store.annotator, "total": len(self.store.queries),
                "done": done, "mode": self.media.mode, "reason": self.media.reason,
                "fps": self.fps, "query": None if current is None else {
                    "id": current.query_id, "length": current.length},
                "upcoming": [q.query_id for q in upcoming[1:]],
                "seconds_last": self.seconds[-1] if self.seconds else None,
                "seconds_mean": sum(self.seconds) / len(self.seconds) if self.seconds else None,
            }

    def answer(self, query_id: Any, choice: Any) -> None:
        if not isinstance(query_id, int) or isinstance(query_id, bool) \
                or query_id not in self.issued:
            raise LookupError(f"query {query_id!r} was not issued by this server")
        if not isinstance(choice, str):
            raise ValueError("choice must be left, right, equal or skip")
        with self.lock:
            current = self.store.next_query()
            if current is None or current.query_id != query_id:
                raise LookupError(f"query {query_id} is not the one on screen; reload the "
                                  "page")
            if self.store.answer(query_id, choice):
                self.seconds.append(time.monotonic() - self.issued[query_id])

    def undo(self) -> None:
        with self.lock:
            query_id = self.store.undo()
            if query_id is not None:
                self.issued[query_id] = time.monotonic()

    def query(self, query_id: int) -> Query:
        if query_id not in self.issued:
            raise LookupError(f"query {query_id} was not issued by this server")
        return self.store.queries[query_id]


def _page_file(name: str) -> bytes:
    return resources.files("oppo_sb.annotate").joinpath(name).read_bytes()


class Handler(BaseHTTPRequestHandler):
    session: Session
    allowed_hosts: frozenset[str] | None  # None: any (bound to a wildcard address)
    server_version = "oppo-sb-annotate"

    def log_message(self, format: str, *args: Any) -> None:  # quiet: the console is the user's
        pass

    # ---------------------------------------------------------------------------- checks
    def _trusted(self) -> bool:
        host = self.headers.get("Host", "")
        if self.allowed_hosts is not None and host not in self.allowed_hosts:
            return False
        origin = self.headers.get("Origin")
        return origin is None or origin == f"http://{host}"

    def _send(self, status: int, body: bytes, kind: str) -> None:
        self.send_response(status)
        self.send_header("Content-Type", kind)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header("X-Frame-Options", "DENY")
        self.send_header("Content-Security-Policy",
                         "default-src 'self'; img-src 'self' blob:; frame-ancestors 'none'")
        self.end_headers()
        self.wfile.write(body)

    def _json(self, value: Any, status: int = 200) -> None:
        self._send(status, json.dumps(value).encode(), "application/json")

    def _error(self, status: HTTPStatus, message: str) -> None:
        self._json({"error": message}, status.value)

    # ---------------------------------------------------------------------------- routes
    def do_GET(self) -> None:
        if not self._trusted():
            return self._error(HTTPStatus.FORBIDDEN, "request from another site")
        path = self.path.split("?", 1)[0]
        try:
            if path == "/":
                page = _page_file("page.html").replace(
                    b"{{TOKEN}}", self.session.token.encode())
                return self._send(200, page, "text/html; charset=utf-8")
            if path == "/page.js":
                return self._send(200, _page_file("page.js"), "text/javascript; charset=utf-8")
            if path == "/page.css":
                return self._send(200, _page_file("page.css"), "text/css; charset=utf-8")
            if path == "/api/state":
                return self._json(self.session.state())
            parts = path.split("/")
            if len(parts) == 4 and parts[1] == "media" and parts[3] in ("left", "right") \
                    and parts[2].isdigit():
                return self._media(int(parts[2]), parts[3])
        except LookupError as exc:
            return self._error(HTTPStatus.NOT_FOUND, str(exc))
        except RuntimeError as exc:
            return self._error(HTTPStatus.INTERNAL_SERVER_ERROR, str(exc))
        self._error(HTTPStatus.NOT_FOUND, "no such page")

    def _media(self, query_id: int, side: str) -> None:
        query = self.session.query(query_id)
        media = self.session.media
        if media.mode == "video":
            return self._send(200, media.get(query, side), "image/png")
        dataset = self.session.store.dataset
        position, start = (query.position_i, query.start_i) if side == "left" else \
            (query.position_j, query.start_j)
        self._json(curves(dataset, media.ranges, position, start, query.length))

    def do_POST(self) -> None:
        if not self._trusted() or not secrets.compare_digest(
                self.headers.get("X-Annotate-Token", ""), self.session.token):
            return self._error(HTTPStatus.FORBIDDEN, "request from another site")
        try:
            length = int(self.headers.get("Content-Length", "0"))
        except ValueError:
            length = -1
        if not 0 <= length <= 4096:
            return self._error(HTTPStatus.BAD_REQUEST, "bad Content-Length")
        try:
            body = json.loads(self.rfile.read(length) or b"{}")
            if not isinstance(body, dict):
                raise ValueError("a JSON object is expected")
            if self.path == "/api/answer":
                self.session.answer(body.get("query_id"), body.get("choice"))
            elif self.path == "/api/undo":
                self.session.undo()
            else:
                return self._error(HTTPStatus.NOT_FOUND, "no such action")
        except LookupError as exc:
            return self._error(HTTPStatus.CONFLICT, str(exc))
        except (ValueError, OPPOError) as exc:
            return self._error(HTTPStatus.BAD_REQUEST, str(exc))
        self._json(self.session.state())


class _Server(ThreadingHTTPServer):
    daemon_threads = True

    def handle_error(self, request: Any, client_address: Any) -> None:
        """A browser that closes a tab mid-download is no error; anything else is one line."""
        error = sys.exc_info()[1]
        if not isinstance(error, ConnectionError):
            print(f"annotate: request failed: {type(error).__name__}: {error}", file=sys.stderr)


class AnnotationServer:
    """The page for one annotator and one set, on ``host:port`` (port 0: any free one)."""

    def __init__(self, store: AnswerStore, host: str = "127.0.0.1", port: int = 8765,
                 fps: float = 10.0) -> None:
        media = MediaWorker(store)
        self.session = Session(store, media, fps)
        wildcard = host in ("0.0.0.0", "::", "")
        handler: type[Handler] = type("BoundHandler", (Handler,), {
            "session": self.session, "allowed_hosts": None})
        try:
            self.httpd = _Server((host, port), handler)
        except OSError as exc:
            media.close()
            if exc.errno == 98:  # EADDRINUSE
                raise OPPOError(f"port {port} is in use; pass --port with a free one (0 picks "
                                "any)") from None
            raise OPPOError(f"cannot listen on {host}:{port} ({exc.strerror}); pass another "
                            "--host or --port") from None
        self.port = self.httpd.server_address[1]
        if not wildcard:
            names = {host, "127.0.0.1", "localhost"} if host in ("127.0.0.1", "localhost") \
                else {host}
            handler.allowed_hosts = frozenset(f"{name}:{self.port}" for name in names)
        self.url = f"http://{'127.0.0.1' if wildcard else host}:{self.port}/"

    def serve_forever(self) -> None:
        try:
            self.httpd.serve_forever(poll_interval=0.2)
        finally:
            self.close()

    def close(self) -> None:
        self.httpd.server_close()
        self.session.media.close()
