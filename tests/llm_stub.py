"""A tiny OpenAI-compatible chat server on 127.0.0.1 for the tests of the LLM judge and the LLM human.

``chat_server(answer)`` serves ``POST .../chat/completions``: each request is recorded (path, Authorization
header, JSON body) and answered with the next of ``replies``, or, when none is queued, ``answer(body)``; a
non-200 ``status`` answers with that HTTP error.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer


class ChatHandler(BaseHTTPRequestHandler):
    replies: list[str] = []
    requests: list[dict] = []
    status = 200
    answer: Callable[[dict], str] | None = None

    def do_POST(self) -> None:  # noqa: N802 (http.server's naming)
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        cls = type(self)
        cls.requests.append({"path": self.path, "auth": self.headers.get("Authorization"), "body": body})
        if cls.status != 200:
            self.send_error(cls.status, "server trouble")
            return
        content = cls.replies.pop(0) if cls.replies else cls.answer(body)
        payload = json.dumps({"choices": [{"message": {"role": "assistant", "content": content}}]}).encode()
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(payload)))
        self.end_headers()
        self.wfile.write(payload)

    def log_message(self, *args: object) -> None:  # keep pytest output quiet
        pass


@contextmanager
def chat_server(answer: Callable[[dict], str] | None = None) -> Iterator[tuple[str, type[ChatHandler]]]:
    """(the server's ``.../v1`` URL, its handler class, whose ``requests`` / ``replies`` / ``status`` the test
    reads and sets)."""
    handler = type("Handler", (ChatHandler,), {"replies": [], "requests": [], "status": 200,
                                               "answer": staticmethod(answer) if answer else None})
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{httpd.server_address[1]}/v1", handler
    finally:
        httpd.shutdown()
        httpd.server_close()
        thread.join(timeout=5)
