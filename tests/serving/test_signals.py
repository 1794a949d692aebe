"""A real SIGTERM to this process drains the server: the request in flight is answered, then it stops."""

from __future__ import annotations

import asyncio
import os
import signal
import threading

from collabvla.serving.client import CollabClient
from collabvla.serving.server import PolicyServer, ServerConfig
from tests.serving.serving_fakes import SPEC, SlowPolicy, observation


def test_sigterm_drains_requests_in_flight() -> None:
    policies: list[SlowPolicy] = []
    server = PolicyServer(
        lambda: policies.append(SlowPolicy(0.5)) or policies[-1],
        SPEC,
        None,
        ServerConfig(host="127.0.0.1", port=0),
    )
    outcome: dict = {}
    before = signal.getsignal(signal.SIGTERM)

    def robot(port: int) -> None:
        with CollabClient(port=port, reconnects=0) as client:
            waiter = threading.Thread(target=lambda: outcome.setdefault("reply", client.infer(observation())))
            waiter.start()
            if policies[0].entered.wait(5):  # the factory ran when the connection opened
                os.kill(os.getpid(), signal.SIGTERM)
            waiter.join(10)

    robots: list[threading.Thread] = []

    async def main() -> None:
        serving = asyncio.create_task(server.serve())  # installs the SIGINT/SIGTERM handlers
        await server.ready.wait()
        robots.append(threading.Thread(target=robot, args=(server.port,), daemon=True))
        robots[0].start()
        await serving

    asyncio.run(asyncio.wait_for(main(), 20))
    # The server may finish closing before the robot's thread has unpacked the reply: wait for the robot.
    robots[0].join(15)
    assert outcome["reply"]["actions"].shape == (SPEC.chunk_size, SPEC.action_dim)
    assert signal.getsignal(signal.SIGTERM) == before  # our handler is removed again
