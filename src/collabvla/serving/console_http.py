"""The operator console's web side: one static page and a small JSON API, stdlib HTTP in a thread.

Routes (all GET but the answer)::

    /                                   the page (console.html, console.js, console.css: no build step)
    /api/state                          every session: frame version, reflections, p(ask), open question, log
    /api/sessions/<id>/frame.png        the latest frame (?question=1: the open question's frame)
    /api/sessions/<id>/dialogue.zip     the session's dialogue logs (JSONL + PNG frames, per episode)
    POST /api/sessions/<id>/answer      {"text": ..., "point": [x, y] | "box": [x0, y0, x1, y1], "question": id}

Safe by default: bound to loopback; a non-loopback host needs an API key, and with a key every route asks for
it (``Authorization: Api-Key KEY``, or ``?token=KEY`` for the page, its images and the download link). On
loopback the Host header must name loopback (no DNS rebinding). The answer route takes JSON only (a cross-site
form cannot post it), and every response forbids inline script (Content-Security-Policy): the page renders
questions, reflections and answers with ``textContent`` only.
"""

from __future__ import annotations

import hmac
import json
import logging
import socket
import threading
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from typing import Any
from urllib.parse import parse_qs, urlsplit

from collabvla.serving.console import Console

log = logging.getLogger("collabvla.serving.console")

LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")
STATIC = {
    "/": ("console.html", "text/html; charset=utf-8"),
    "/console.js": ("console.js", "text/javascript; charset=utf-8"),
    "/console.css": ("console.css", "text/css; charset=utf-8"),
}
MAX_BODY_BYTES = 64 * 1024
SECURITY_HEADERS = {
    "Content-Security-Policy": (
        "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self'; connect-src 'self'; "
        "base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
    ),
    "X-Content-Type-Options": "nosniff",
    "X-Frame-Options": "DENY",
    "Referrer-Policy": "no-referrer",
    "Cache-Control": "no-store",
}


def check_binding(host: str, api_key: str | None) -> None:
    """``ValueError`` unless the console is on loopback or has an API key."""
    if host not in LOOPBACK_HOSTS and not api_key:
        raise ValueError(f"the console on {host} (not loopback) needs an API key (--api-key or $COLLABVLA_API_KEY)")


def _static(name: str) -> bytes:
    return resources.files("collabvla.serving").joinpath(name).read_bytes()


class ConsoleServer:
    """Serve ``console`` on ``host:port`` (0: a free port) in a daemon thread: :meth:`start`, :meth:`stop`."""

    def __init__(self, console: Console, host: str = "127.0.0.1", port: int = 8001, api_key: str | None = None):
        check_binding(host, api_key)
        self.console, self.host, self.api_key = console, host, api_key or None
        server_class = _IPv6Server if ":" in host else ThreadingHTTPServer
        self._httpd = server_class((host, port), _handler(self))
        self._httpd.daemon_threads = True
        self._thread: threading.Thread | None = None

    @property
    def port(self) -> int:
        return self._httpd.server_address[1]

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    def start(self) -> ConsoleServer:
        self._thread = threading.Thread(target=self._httpd.serve_forever, name="console-http", daemon=True)
        self._thread.start()
        log.info("operator console on %s", self.url)
        return self

    def stop(self) -> None:
        self._httpd.shutdown()
        self._httpd.server_close()
        if self._thread is not None:
            self._thread.join(10)

    def __enter__(self) -> ConsoleServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


class _IPv6Server(ThreadingHTTPServer):
    address_family = socket.AF_INET6


def _handler(server: ConsoleServer) -> type[BaseHTTPRequestHandler]:
    console = server.console

    class Handler(BaseHTTPRequestHandler):
        server_version = "collabvla-console"
        protocol_version = "HTTP/1.1"

        def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 (the base class's name)
            log.debug("%s %s", self.address_string(), format % args)

        # -------------------------------------------------------------- plumbing
        def _send(self, status: HTTPStatus, body: bytes, content_type: str, extra: dict | None = None) -> None:
            self.send_response(status)
            self.send_header("Content-Type", content_type)
            self.send_header("Content-Length", str(len(body)))
            for k, v in {**SECURITY_HEADERS, **(extra or {})}.items():
                self.send_header(k, v)
            self.end_headers()
            if self.command != "HEAD":
                self.wfile.write(body)

        def _json(self, status: HTTPStatus, obj: Any) -> None:
            self._send(status, json.dumps(obj).encode(), "application/json")

        def _error(self, status: HTTPStatus, message: str) -> None:
            self._json(status, {"error": message})

        def _allowed(self, query: dict[str, list[str]]) -> bool:
            if server.host in LOOPBACK_HOSTS:
                host = (self.headers.get("Host") or "").rsplit(":", 1)[0].strip("[]")
                if host not in LOOPBACK_HOSTS:
                    self._error(HTTPStatus.FORBIDDEN, "the console on loopback answers loopback host names only")
                    return False
            if server.api_key is None:
                return True
            given = self.headers.get("Authorization", "")
            token = (query.get("token") or [""])[0]
            expected = f"Api-Key {server.api_key}"
            if hmac.compare_digest(given.encode(), expected.encode()) or hmac.compare_digest(
                token.encode(), server.api_key.encode()
            ):
                return True
            self._error(HTTPStatus.UNAUTHORIZED, "missing or wrong API key (Authorization: Api-Key KEY or ?token=KEY)")
            return False

        def _route(self) -> tuple[str, dict[str, list[str]], list[str]] | None:
            url = urlsplit(self.path)
            query = parse_qs(url.query)
            if not self._allowed(query):
                return None
            return url.path, query, [p for p in url.path.split("/") if p]

        # -------------------------------------------------------------- methods
        def do_GET(self) -> None:  # noqa: N802 (the base class's name)
            routed = self._route()
            if routed is None:
                return
            path, query, parts = routed
            if path in STATIC:
                name, kind = STATIC[path]
                return self._send(HTTPStatus.OK, _static(name), kind)
            if path == "/api/state":
                return self._json(HTTPStatus.OK, console.snapshot())
            if len(parts) == 4 and parts[:2] == ["api", "sessions"] and parts[3] == "frame.png":
                png = console.frame_png(parts[2], question=query.get("question") == ["1"])
                if png is None:
                    return self._error(HTTPStatus.NOT_FOUND, "no frame yet")
                return self._send(HTTPStatus.OK, png, "image/png")
            if len(parts) == 4 and parts[:2] == ["api", "sessions"] and parts[3] == "dialogue.zip":
                data = console.dialogue_zip(parts[2])
                if data is None:
                    return self._error(HTTPStatus.NOT_FOUND, "no dialogue logged for this session yet")
                name = f"dialogue-{parts[2]}.zip"
                disposition = {"Content-Disposition": f'attachment; filename="{name}"'}
                return self._send(HTTPStatus.OK, data, "application/zip", disposition)
            return self._error(HTTPStatus.NOT_FOUND, f"no route {path}")

        do_HEAD = do_GET

        def do_POST(self) -> None:  # noqa: N802 (the base class's name)
            routed = self._route()
            if routed is None:
                return
            _, _, parts = routed
            if not (len(parts) == 4 and parts[:2] == ["api", "sessions"] and parts[3] == "answer"):
                return self._error(HTTPStatus.NOT_FOUND, "no such route")
            if (self.headers.get("Content-Type") or "").split(";")[0].strip() != "application/json":
                return self._error(HTTPStatus.UNSUPPORTED_MEDIA_TYPE, "send the answer as application/json")
            try:
                length = int(self.headers.get("Content-Length") or 0)
            except ValueError:
                length = -1
            if not 0 < length <= MAX_BODY_BYTES:
                return self._error(HTTPStatus.BAD_REQUEST, f"expected a JSON body of 1..{MAX_BODY_BYTES} bytes")
            try:
                body = json.loads(self.rfile.read(length))
                if not isinstance(body, dict):
                    raise ValueError("expected a JSON object")
                delivered = console.answer(
                    parts[2], body.get("text"), body.get("point"), body.get("box"), body.get("question")
                )
            except KeyError:
                return self._error(HTTPStatus.NOT_FOUND, "no such session")
            except ValueError as exc:  # bad JSON too (JSONDecodeError is a ValueError)
                return self._error(HTTPStatus.BAD_REQUEST, str(exc))
            return self._json(HTTPStatus.OK, {"delivered": delivered})

    return Handler
