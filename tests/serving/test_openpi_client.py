"""The real openpi-client (PyPI openpi-client 0.1.2) works against our server unchanged."""

from __future__ import annotations

import numpy as np
import pytest
import websockets
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from tests.serving.serving_fakes import frame, observation


def test_round_trip_with_openpi_client(serve) -> None:
    server = serve()
    policy = WebsocketClientPolicy(host="127.0.0.1", port=server.port)
    meta = policy.get_server_metadata()
    assert meta["action_horizon"] == 8 and meta["action_dim"] == 4
    obs = {
        "observation/image": frame(),
        "observation/wrist_image": frame(1),
        "observation/state": np.zeros(8, np.float32),
        "prompt": "pick which cube?",
    }
    reply = policy.infer(obs)
    assert reply["actions"].shape == (8, 4) and reply["asked"] and reply["question"]
    assert {"infer_ms", "total_ms"} <= set(reply["server_timing"])
    tipped = policy.infer({**obs, "human_tip": "the red one"})
    assert tipped["human_reply"] == "the red one" and tipped["step"] == 2


def test_error_reply_is_raised_by_openpi_client_and_the_connection_survives(serve) -> None:
    server = serve()
    policy = WebsocketClientPolicy(host="127.0.0.1", port=server.port)
    with pytest.raises(RuntimeError, match="bad_image.*observation/image.*got uint8 \\(64, 64, 4\\)"):
        policy.infer(observation(**{"observation/image": np.zeros((64, 64, 4), np.uint8)}))
    assert policy.infer(observation())["actions"].shape == (8, 4)


def test_openpi_client_api_key(serve) -> None:
    server = serve(api_key="s3cret")
    with pytest.raises(websockets.InvalidStatus):
        WebsocketClientPolicy(host="127.0.0.1", port=server.port)
    policy = WebsocketClientPolicy(host="127.0.0.1", port=server.port, api_key="s3cret")
    assert policy.infer(observation())["step"] == 1
