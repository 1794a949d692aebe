"""A small synchronous client for the policy server, for users without openpi (same protocol).

``infer(obs)`` is openpi's ``WebsocketClientPolicy.infer``; on top of it: a per-request timeout, reconnect
with backoff when the connection drops (the request is resent once, with the last prompt and goal images
added, since a new connection starts a new session), ``request_id`` matching so a late reply to a timed-out
request is never taken for the next one, and typed helpers for the collaboration flow.
"""

from __future__ import annotations

import itertools
import json
import time
from typing import Any

import numpy as np
import websockets
from websockets.sync.client import ClientConnection, connect

from collabvla.serving import msgpack_numpy


class ServerError(RuntimeError):
    """An error reply: ``code`` (e.g. ``bad_image``), ``field`` (the key at fault) and the message."""

    def __init__(self, code: str, field: str | None, message: str) -> None:
        super().__init__(f"[{code}] {message}")
        self.code, self.field, self.message = code, field, message


class CollabClient:
    """Talk to ``collabvla serve`` at ``ws://host:port``."""

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 8000,
        api_key: str | None = None,
        timeout_s: float = 30.0,
        connect_timeout_s: float = 10.0,
        reconnects: int = 3,
        backoff_s: float = 0.5,
    ) -> None:
        self.uri = host if host.startswith("ws") else f"ws://{host}:{port}"
        self.api_key, self.timeout_s = api_key, timeout_s
        self.connect_timeout_s, self.reconnects, self.backoff_s = connect_timeout_s, reconnects, backoff_s
        self._ids = itertools.count(1)
        self._packer = msgpack_numpy.Packer()
        self._episode: dict[str, Any] = {}  # last prompt / goal images sent, replayed after a reconnect
        self._ws: ClientConnection | None = None
        self.metadata: dict[str, Any] = {}
        self._reconnect()

    # -- the openpi-compatible core -------------------------------------------------------------------
    def infer(self, obs: dict[str, Any], timeout_s: float | None = None) -> dict[str, Any]:
        """Send one request map, return the reply map; raises :class:`ServerError` or ``TimeoutError``."""
        obs = dict(obs)
        for key in ("prompt", "instruction", "goal_images"):
            if key in obs:
                self._episode[key] = obs[key]
        request_id = obs.setdefault("request_id", next(self._ids))
        try:
            return self._round_trip(obs, request_id, timeout_s)
        except websockets.ConnectionClosed:
            self._reconnect()
            return self._round_trip({**self._episode, **obs}, request_id, timeout_s)

    # -- collaboration helpers ------------------------------------------------------------------------
    def step(self, image: np.ndarray, proprio: np.ndarray, prompt: str | None = None, **extra: Any) -> dict:
        """Act on one frame (``extra``: human_tip, tip_point, tip_box, goal_images, reset)."""
        obs = {"observation/image": image, "observation/state": np.asarray(proprio, np.float32), **extra}
        if prompt is not None:
            obs["prompt"] = prompt
        return self.infer(obs)

    def answer(
        self,
        tip: str | None = None,
        point: tuple[float, float] | None = None,
        box: tuple[float, float, float, float] | None = None,
    ) -> dict:
        """Answer the last question; the server re-runs the policy on the last frame with the tip."""
        if tip is None and point is None and box is None:
            raise ValueError("answer: give a text tip, a point or a box")
        msg: dict[str, Any] = {"human_tip": tip}
        if point is not None:
            msg["tip_point"] = list(point)
        if box is not None:
            msg["tip_box"] = list(box)
        return self.infer(msg)

    def reset(self, prompt: str, goal_images: list[np.ndarray] | None = None) -> dict:
        """Start a new episode on this connection."""
        msg: dict[str, Any] = {"reset": True, "prompt": prompt}
        if goal_images is not None:
            msg["goal_images"] = list(goal_images)
        self._episode = {}
        return self.infer(msg)

    def close(self) -> None:
        if self._ws is not None:
            self._ws.close()
            self._ws = None

    def __enter__(self) -> CollabClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- plumbing -------------------------------------------------------------------------------------
    def _round_trip(self, obs: dict[str, Any], request_id: Any, timeout_s: float | None) -> dict[str, Any]:
        if self._ws is None:
            self._reconnect()
        assert self._ws is not None
        self._ws.send(self._packer.pack(obs))
        deadline = time.monotonic() + (self.timeout_s if timeout_s is None else timeout_s)
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise TimeoutError(f"no reply to request {request_id!r} within the timeout")
            raw = self._ws.recv(timeout=remaining)
            reply = _decode(raw)
            if reply.get("request_id") not in (request_id, None):
                continue  # a late reply to an earlier request that timed out: drop it, keep waiting
            if isinstance(raw, str):
                raise ServerError(reply["error"], reply.get("field"), reply.get("message", ""))
            return reply

    def _connect(self) -> None:
        headers = {"Authorization": f"Api-Key {self.api_key}"} if self.api_key else None
        ws = connect(
            self.uri,
            compression=None,
            max_size=None,
            additional_headers=headers,
            open_timeout=self.connect_timeout_s,
        )
        self.metadata = msgpack_numpy.unpackb(ws.recv(timeout=self.connect_timeout_s))
        self._ws = ws

    def _reconnect(self) -> None:
        self.close()
        for attempt in range(self.reconnects + 1):
            try:
                self._connect()
                return
            except (OSError, websockets.InvalidHandshake, TimeoutError):
                if attempt == self.reconnects:
                    raise
                time.sleep(self.backoff_s * 2**attempt)


def _decode(raw: bytes | str) -> dict[str, Any]:
    if isinstance(raw, str):
        try:
            body = json.loads(raw)
        except json.JSONDecodeError:
            body = None
        if not isinstance(body, dict) or "error" not in body:
            return {"error": "server_error", "field": None, "message": raw}
        return body
    return msgpack_numpy.unpackb(raw)
