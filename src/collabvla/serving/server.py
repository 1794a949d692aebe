"""The policy server: openpi's websocket protocol, one ``CollabPolicy`` per connection, one shared model.

Per connection: the metadata map first, then one reply per request, in order. Model inference is blocking
torch code, so it runs in a small thread pool off the event loop; the loop keeps answering other clients,
``/healthz`` and error replies meanwhile. An error reply (JSON in a text frame) never closes the connection.
SIGINT/SIGTERM drain: new connections get HTTP 503, new requests a ``shutting_down`` error, requests in
flight finish and are answered, then connections close with 1001 (going away).

With an operator console (``serving.console``), every connection is a session on the operator's page: each
step is shown there; a question the client does not answer itself waits for the operator (off the policy
threads, up to the console's timeout), whose reply runs the policy's second pass exactly as a
``human_tip`` / ``tip_point`` / ``tip_box`` answer request would; a tip the operator volunteers joins the
session's next observation as its ``human_tip`` / cue.
"""

from __future__ import annotations

import asyncio
import hmac
import http
import logging
import signal
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import websockets
from websockets.asyncio.server import Server, ServerConnection
from websockets.http11 import Request as HttpRequest
from websockets.http11 import Response

from collabvla.serving import msgpack_numpy
from collabvla.serving.protocol import ObservationSpec, ProtocolError, Request, VisualCue, decode_request, metadata
from collabvla.serving.session import PolicyLike, Session

if TYPE_CHECKING:  # pragma: no cover
    from collabvla.policy.human import HumanReply
    from collabvla.serving.console import Console

log = logging.getLogger("collabvla.serving")


@dataclass(frozen=True)
class ServerConfig:
    """Where and how to serve. ``max_message_bytes`` is answered with an error reply; a message over
    ``hard_limit_factor`` times that is refused by websockets itself (connection closed, code 1009)."""

    host: str = "127.0.0.1"
    port: int = 8000
    api_key: str | None = None
    max_message_bytes: int = 16 * 2**20
    hard_limit_factor: int = 4
    workers: int = 1
    drain_timeout_s: float = 30.0


class PolicyServer:
    """Serve ``policy_factory()`` policies (one per connection) described by ``spec`` and ``model_config``."""

    def __init__(
        self,
        policy_factory: Callable[[], PolicyLike],
        spec: ObservationSpec,
        model_config: Any,
        config: ServerConfig | None = None,
        console: Console | None = None,
    ) -> None:
        self.config = config or ServerConfig()
        self.console = console
        self.spec = spec
        self._policy_factory = policy_factory
        self._metadata = metadata(spec, model_config, self.config.max_message_bytes)
        self._pool = ThreadPoolExecutor(max_workers=self.config.workers, thread_name_prefix="policy")
        # threads that wait for the operator's answers (one per question open), never the policy's
        self._waits = ThreadPoolExecutor(max_workers=64, thread_name_prefix="operator") if console else None
        self.sessions: set[Session] = set()
        self._in_flight = 0
        self._idle = asyncio.Event()
        self._draining = False
        self._server: Server | None = None
        self.ready = asyncio.Event()  # set once listening; ``port`` is then the bound port

    @classmethod
    def for_model(cls, model: Any, config: ServerConfig | None = None, console: Console | None = None) -> PolicyServer:
        """Serve a ``CollabVLA``: every connection gets its own ``CollabPolicy`` around the shared model."""
        from collabvla.policy.policy import CollabPolicy

        return cls(
            lambda: CollabPolicy(model, human=None),
            ObservationSpec.from_config(model.config),
            model.config,
            config,
            console,
        )

    @property
    def draining(self) -> bool:
        """True once :meth:`shutdown` has begun."""
        return self._draining

    @property
    def loop(self) -> asyncio.AbstractEventLoop:
        """The event loop the server runs on (to call :meth:`shutdown` from another thread)."""
        if self._server is None:
            raise RuntimeError("the server is not listening yet")
        return self._server.get_loop()

    @property
    def port(self) -> int:
        if self._server is None:
            raise RuntimeError("the server is not listening yet")
        return self._server.sockets[0].getsockname()[1]

    async def serve(self, install_signal_handlers: bool = True) -> None:
        """Listen until :meth:`shutdown` (or SIGINT/SIGTERM) has drained the server."""
        loop = asyncio.get_running_loop()
        self._idle.set()
        hard_limit = self.config.max_message_bytes * self.config.hard_limit_factor
        signals = (signal.SIGINT, signal.SIGTERM) if install_signal_handlers else ()
        for sig in signals:
            loop.add_signal_handler(sig, lambda s=sig: self._on_signal(s))
        try:
            async with websockets.serve(
                self._handle,
                self.config.host,
                self.config.port,
                compression=None,
                max_size=hard_limit,
                process_request=self._process_request,
            ) as server:
                self._server = server
                log.info("serving on ws://%s:%d", self.config.host, self.port)
                self.ready.set()
                await server.wait_closed()
        finally:
            for sig in signals:
                loop.remove_signal_handler(sig)
            self._pool.shutdown(wait=True)
            if self._waits is not None:
                self._waits.shutdown(wait=True)

    def _on_signal(self, sig: signal.Signals) -> None:
        log.info("%s: draining %d request(s) in flight", sig.name, self._in_flight)
        asyncio.get_running_loop().create_task(self.shutdown())

    async def shutdown(self) -> None:
        """Stop taking work, let requests in flight finish (up to ``drain_timeout_s``), close every connection
        (1001, going away) and return once every handler has returned."""
        if self._draining or self._server is None:
            return
        self._draining = True
        if self.console is not None:  # questions waiting for the operator get no answer: the policy goes on
            self.console.shutdown()
        try:
            await asyncio.wait_for(self._idle.wait(), self.config.drain_timeout_s)
        except asyncio.TimeoutError:
            log.warning("drain timeout: closing with %d request(s) still in flight", self._in_flight)
        self._server.close(reason="server shutdown")
        await self._server.wait_closed()

    def _process_request(self, connection: ServerConnection, request: HttpRequest) -> Response | None:
        if request.path == "/healthz":
            if self._draining:
                return connection.respond(http.HTTPStatus.SERVICE_UNAVAILABLE, "draining\n")
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self._draining:
            return connection.respond(http.HTTPStatus.SERVICE_UNAVAILABLE, "server is shutting down\n")
        if self.config.api_key is not None:
            given = request.headers.get("Authorization", "")
            if not hmac.compare_digest(given.encode(), f"Api-Key {self.config.api_key}".encode()):
                return connection.respond(http.HTTPStatus.UNAUTHORIZED, "missing or wrong API key\n")
        return None

    async def _handle(self, ws: ServerConnection) -> None:
        session = Session(self._policy_factory())
        if self.console is not None:
            session.console_id = self.console.open(label=_peer(ws))
        self.sessions.add(session)
        packer = msgpack_numpy.Packer()
        prev_total_ms: float | None = None
        try:
            await ws.send(packer.pack(self._metadata))
            async for message in ws:
                received = time.perf_counter()
                reply = await self._serve_one(session, message, received, prev_total_ms)
                await ws.send(reply if isinstance(reply, str) else packer.pack(reply))
                prev_total_ms = (time.perf_counter() - received) * 1000.0
        except websockets.ConnectionClosed:
            pass
        finally:
            self.sessions.discard(session)  # the policy, its caches and its dialogue go with it
            if self.console is not None and session.console_id is not None:
                self.console.close(session.console_id)

    async def _serve_one(
        self, session: Session, message: bytes | str, received: float, prev_total_ms: float | None
    ) -> dict[str, Any] | str:
        """One reply: a msgpack-ready map, or an error string (JSON) for a text frame."""
        request_id = None
        try:
            if self._draining:
                raise ProtocolError("shutting_down", "the server is shutting down; reconnect later")
            req = decode_request(message, self.spec, self.config.max_message_bytes)
            request_id = req.request_id
            decoded = time.perf_counter()
            self._enter()
            try:
                started, body, infer_s, human_s = await self._run(session, req)
            finally:
                self._leave()
        except ProtocolError as exc:
            return exc.to_wire(request_id)
        except ValueError as exc:  # the policy's own input checks (contract: ValueError naming the field)
            return ProtocolError("invalid_observation", str(exc)).to_wire(request_id)
        except Exception as exc:  # keep serving; the traceback goes to the server log
            log.exception("policy failed")
            return ProtocolError("internal_error", f"{type(exc).__name__}: {exc}").to_wire(request_id)
        timing = {
            "infer_ms": infer_s * 1000.0,
            "decode_ms": (decoded - received) * 1000.0,
            "queue_ms": (started - decoded) * 1000.0,
            "total_ms": (time.perf_counter() - received) * 1000.0,
        }
        if human_s is not None:
            timing["human_ms"] = human_s * 1000.0
        if prev_total_ms is not None:
            timing["prev_total_ms"] = prev_total_ms
        return {**body, "request_id": request_id, "server_timing": timing}

    async def _run(self, session: Session, req: Request) -> tuple[float, dict[str, Any], float, float | None]:
        """Serve ``req`` on the policy threads; with a console, show the step and let the operator answer."""
        loop = asyncio.get_running_loop()
        console, sid = self.console, session.console_id
        if console is None or sid is None:
            return (*await loop.run_in_executor(self._pool, _timed_handle, session, req), None)
        if req.kind == "step" and req.human_tip is None and req.cue is None:
            tip = console.take_tip(sid)  # a tip the operator volunteered joins this observation
            if tip is not None:
                req.human_tip, req.cue = tip.text or None, _cue(tip, req.image)
        started, body, infer_s = await loop.run_in_executor(self._pool, _timed_handle, session, req)
        _show(console, sid, session, body)
        if not body["asked"] or req.kind == "answer":
            return started, body, infer_s, None
        t = time.perf_counter()
        image = session.last_frame.image
        reply = await loop.run_in_executor(
            self._waits, console.ask, sid, body["question"] or "", image, body["reflection"], body["ask_probability"]
        )
        human_s = time.perf_counter() - t
        if reply is None:  # no answer in time: the policy goes on, as with no human
            return started, body, infer_s, human_s
        answer = Request(human_tip=reply.text or None, cue=_cue(reply, image), request_id=req.request_id)
        _, second, infer2_s = await loop.run_in_executor(self._pool, _timed_handle, session, answer)
        _show(console, sid, session, second)
        merged = {**second, "asked": True, "question": body["question"], "ask_probability": body["ask_probability"]}
        return started, merged, infer_s + infer2_s, human_s

    def _enter(self) -> None:
        self._in_flight += 1
        self._idle.clear()

    def _leave(self) -> None:
        self._in_flight -= 1
        if self._in_flight == 0:
            self._idle.set()


def _timed_handle(session: Session, req: Any) -> tuple[float, dict[str, Any], float]:
    """Runs in a worker thread: when it started (to measure the queue wait), the reply, the model time."""
    started = time.perf_counter()
    log.debug("request %r in flight (%s)", req.request_id, req.kind)
    body, infer_s = session.handle(req)
    return started, body, infer_s


def _cue(reply: HumanReply, image: np.ndarray | None) -> VisualCue | None:
    """The reply's cue as the wire carries it (dropped when it does not fit the frame it is for)."""
    kind, xy = ("point", reply.point) if reply.point is not None else ("box", reply.box)
    if xy is None:
        return None
    if image is not None:
        h, w = image.shape[:2]
        if not all(0 <= x < w for x in xy[0::2]) or not all(0 <= y < h for y in xy[1::2]):
            log.warning("operator's %s %s lies outside the %dx%d frame: sent as text only", kind, list(xy), w, h)
            return None
    return VisualCue(kind, tuple(float(v) for v in xy))


def _show(console: Console, sid: str, session: Session, body: dict[str, Any]) -> None:
    if session.last_frame is None:
        return
    console.observe(
        sid,
        instruction=session.instruction,
        episode=session.episode,
        step=body["step"],
        image=session.last_frame.image,
        reflection=body["reflection"],
        ask_probability=body["ask_probability"],
        asked=body["asked"],
        question=body["question"],
    )


def _peer(ws: ServerConnection) -> str:
    try:
        host, port = ws.remote_address[:2]
        return f"robot {host}:{port}"
    except (TypeError, ValueError):
        return "robot"


def serve_in_thread(server: PolicyServer) -> tuple[Callable[[], None], Any]:
    """Run ``server`` on its own event loop in a daemon thread (tests, benchmarks, notebooks).

    Returns ``(stop, thread)``; ``stop()`` drains and joins. Signal handlers are not installed.
    """
    import threading

    loop = asyncio.new_event_loop()
    started = threading.Event()

    async def main() -> None:
        task = asyncio.ensure_future(server.serve(install_signal_handlers=False))
        await server.ready.wait()
        started.set()
        await task

    thread = threading.Thread(target=loop.run_until_complete, args=(main(),), daemon=True)
    thread.start()
    if not started.wait(30):
        raise RuntimeError("the server did not start within 30 s")

    def stop() -> None:
        if not server.draining:  # else it is shutting down (or has shut down) already
            asyncio.run_coroutine_threadsafe(server.shutdown(), loop)
        thread.join(server.config.drain_timeout_s + 30)
        if thread.is_alive():
            raise RuntimeError("the server thread did not stop")
        loop.close()

    return stop, thread
