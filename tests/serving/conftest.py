"""The serving tests' fixture: a policy server on a free loopback port, in a thread."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest

from collabvla.serving.protocol import ObservationSpec
from collabvla.serving.server import PolicyServer, ServerConfig, serve_in_thread
from tests.serving.serving_fakes import SPEC, EchoPolicy


@pytest.fixture
def serve() -> Iterator[Callable[..., PolicyServer]]:
    """``serve(factory=EchoPolicy, spec=SPEC, console=None, **ServerConfig fields)``: a server on a loopback port."""
    stops: list[Callable[[], None]] = []

    def start(factory: Callable = EchoPolicy, spec: ObservationSpec = SPEC, console=None, **config) -> PolicyServer:
        config = ServerConfig(host="127.0.0.1", port=0, **config)
        server = PolicyServer(factory, spec, model_config=None, config=config, console=console)
        stop, _ = serve_in_thread(server)
        stops.append(stop)
        return server

    yield start
    for stop in stops:
        stop()
