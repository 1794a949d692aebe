"""The server over loopback websockets, with stand-in policies (serving_fakes) for controlled behaviour."""

from __future__ import annotations

import asyncio
import http.client
import threading
import time

import numpy as np
import pytest
import websockets
from websockets.sync.client import connect

from collabvla.serving import msgpack_numpy
from collabvla.serving.client import CollabClient, ServerError
from tests.serving.serving_fakes import BAD_REQUESTS, SESSION_BAD_REQUESTS, SlowPolicy, frame, observation


def _wait(predicate, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return False


def test_round_trip_with_our_client(serve) -> None:
    server = serve()
    with CollabClient(port=server.port) as client:
        meta = client.metadata
        assert (meta["action_dim"], meta["chunk_size"], meta["proprio_dim"]) == (4, 8, 8)
        assert meta["image_shape"] == [32, 32, 3] and meta["camera_keys"] == ["observation/image"]
        reply = client.step(frame(), np.full(8, 0.5), prompt="pick the red cube")
        assert reply["actions"].shape == (8, 4) and reply["actions"].dtype == np.float32
        np.testing.assert_allclose(reply["actions"], 1.5)
        assert reply["reflection"].startswith("pick the red cube | step 1")
        assert (reply["asked"], reply["question"], reply["episode"], reply["step"]) == (False, None, 1, 1)
        timing = reply["server_timing"]
        assert timing["total_ms"] >= timing["infer_ms"] > 0 and "prev_total_ms" not in timing
        assert "prev_total_ms" in client.step(frame(), np.zeros(8))["server_timing"]


WIRE_CASES = BAD_REQUESTS + SESSION_BAD_REQUESTS


@pytest.mark.parametrize(("raw", "code", "field"), [c[1:] for c in WIRE_CASES], ids=[c[0] for c in WIRE_CASES])
def test_bad_input_gets_an_error_reply_and_the_connection_stays_usable(serve, raw, code, field) -> None:
    server = serve()
    with connect(f"ws://127.0.0.1:{server.port}") as ws:
        ws.recv()  # metadata
        ws.send(raw)
        error = ws.recv(timeout=5)
        assert isinstance(error, str)  # a text frame: openpi-client raises it as a server error
        assert f'"error": "{code}"' in error and (field is None or field in error)
        ws.send(msgpack_numpy.packb(observation()))
        reply = msgpack_numpy.unpackb(ws.recv(timeout=5))
        assert reply["actions"].shape == (8, 4) and reply["step"] == 1


def test_oversized_payload(serve) -> None:
    server = serve(max_message_bytes=20_000, hard_limit_factor=4)
    with CollabClient(port=server.port) as client:
        big = observation(goal_images=[frame(i) for i in range(8)])  # ~25 kB > 20 kB
        with pytest.raises(ServerError) as info:
            client.infer(big)
        assert info.value.code == "payload_too_large" and "limit is 20000" in info.value.message
        assert client.infer(observation())["step"] == 1
    with connect(f"ws://127.0.0.1:{server.port}") as ws:  # beyond the hard limit websockets closes (1009)
        ws.recv()
        ws.send(b"\0" * 100_000)
        with pytest.raises(websockets.ConnectionClosed) as closed:
            ws.recv(timeout=5)
        assert closed.value.rcvd.code == 1009
    with CollabClient(port=server.port) as client:  # and the server still serves
        assert client.infer(observation())["step"] == 1


def test_two_clients_dialogues_stay_apart(serve) -> None:
    server = serve()
    a, b = CollabClient(port=server.port), CollabClient(port=server.port)
    try:
        for i in range(1, 4):
            ra = a.infer(observation("pick the red cube", proprio0=100.0))
            rb = b.infer(observation("open the drawer", proprio0=200.0))
            assert ra["reflection"].startswith(f"pick the red cube | step {i}") and ra["step"] == i
            assert rb["reflection"].startswith(f"open the drawer | step {i}") and rb["step"] == i
            np.testing.assert_allclose(ra["actions"], 100.0 + i)
            np.testing.assert_allclose(rb["actions"], 200.0 + i)
        assert len(server.sessions) == 2
    finally:
        a.close()
        b.close()
    assert _wait(lambda: not server.sessions)


def test_collaboration_flow(serve) -> None:
    server = serve()
    with CollabClient(port=server.port) as client:
        first = client.infer(observation("pick which cube?"))
        assert first["asked"] and first["question"] == "Which cube do you mean?"
        # the tip on its own: second pass on the last frame
        second = client.answer("the red one", point=(3, 4))
        assert second["human_reply"] == "the red one" and not second["asked"]
        assert second["visual_cue"] == {"kind": "point", "xy": [3.0, 4.0]}
        assert "goals 1" in second["reflection"]  # the marked frame joined the goal images
        assert second["episode"] == 1 and second["step"] == 2
        # the tip with the next observation
        third = client.infer(observation("pick which cube?", human_tip="left of the bowl"))
        assert third["reflection"].endswith("goals 1 | tip left of the bowl")  # the cue stays a goal
        # a cue without words gets the words CollabPolicy gives such a cue
        fourth = client.answer(box=(0, 0, 31, 31))
        assert fourth["human_reply"] == "look at the marked spot" and "goals 2" in fourth["reflection"]


def test_new_prompt_or_reset_starts_a_new_episode(serve) -> None:
    server = serve()
    with CollabClient(port=server.port) as client:
        assert client.infer(observation("a"))["episode"] == 1
        assert client.infer(observation("a"))["step"] == 2
        assert client.infer(observation("b"))["episode"] == 2
        goals = client.infer(observation("b", goal_images=[frame(1)]))
        assert (goals["episode"], goals["step"]) == (3, 1) and "goals 1" in goals["reflection"]
        assert client.infer(observation(None))["step"] == 2  # same episode: prompt and goals remembered
        reset = client.reset("c")
        assert (reset["reset"], reset["episode"], reset["step"]) == (True, 4, 0) and "actions" not in reset
        with pytest.raises(ServerError) as info:
            client.answer("hello")  # no frame yet in this episode
        assert info.value.code == "no_observation_yet"


def test_first_request_needs_a_prompt(serve) -> None:
    server = serve()
    with CollabClient(port=server.port) as client:
        with pytest.raises(ServerError) as info:
            client.infer(observation(None))
        assert (info.value.code, info.value.field) == ("missing_key", "prompt")


def test_policy_value_error_is_reported(serve) -> None:
    class Picky(SlowPolicy):
        def step(self, obs):
            raise ValueError("proprio: expected joint angles in radians")

    server = serve(factory=lambda: Picky(0.0))
    with CollabClient(port=server.port) as client:
        with pytest.raises(ServerError, match="radians") as info:
            client.infer(observation())
        assert info.value.code == "invalid_observation"


def test_disconnect_mid_request_frees_the_session(serve) -> None:
    policies: list[SlowPolicy] = []
    server = serve(factory=lambda: policies.append(SlowPolicy(0.5)) or policies[-1])
    ws = connect(f"ws://127.0.0.1:{server.port}")
    ws.recv()
    ws.send(msgpack_numpy.packb(observation()))
    assert policies[0].entered.wait(5)
    ws.close()
    assert policies[0].finished.wait(5)
    assert _wait(lambda: not server.sessions)
    with CollabClient(port=server.port) as client:  # the server is fine
        assert client.infer(observation())["step"] == 1


def test_shutdown_drains_requests_in_flight(serve) -> None:
    policies: list[SlowPolicy] = []
    release = threading.Event()  # the step in flight lasts until the checks below are done
    server = serve(factory=lambda: policies.append(SlowPolicy(release=release)) or policies[-1])
    busy, idle = CollabClient(port=server.port, reconnects=0), CollabClient(port=server.port, reconnects=0)
    replies: list[dict] = []
    worker = threading.Thread(target=lambda: replies.append(busy.infer(observation())))
    worker.start()
    assert policies[0].entered.wait(5)
    done = threading.Event()
    threading.Thread(target=lambda: (_shutdown(server), done.set())).start()
    assert _wait(lambda: server.draining)
    assert _status(server.port, "/healthz")[0] == 503  # draining: not healthy
    with pytest.raises(websockets.InvalidStatus):  # new connections are refused with 503
        CollabClient(port=server.port, reconnects=0)
    with pytest.raises(ServerError) as info:  # new requests on open connections are refused
        idle.infer(observation())
    assert info.value.code == "shutting_down"
    assert not replies and not done.is_set()  # still draining: the step has not finished
    release.set()
    worker.join(5)
    assert replies and replies[0]["actions"].shape == (8, 4)  # the request in flight was answered
    assert done.wait(5) and not server.sessions
    busy.close()
    idle.close()


def _shutdown(server) -> None:
    """What SIGINT/SIGTERM do, called from another thread (signals are tested in test_signals.py)."""
    asyncio.run_coroutine_threadsafe(server.shutdown(), server.loop).result(10)


def test_late_reply_after_a_timeout_is_not_taken_for_the_next(serve) -> None:
    server = serve(factory=lambda: SlowPolicy(0.4))
    with CollabClient(port=server.port) as client:
        with pytest.raises(TimeoutError):
            client.infer(observation(), timeout_s=0.1)
        reply = client.infer(observation())  # the first reply arrives first and is dropped
        assert reply["step"] == 2


def test_reconnect_replays_the_episode_prompt(serve) -> None:
    server = serve()
    with CollabClient(port=server.port) as client:
        client.infer(observation("pick the red cube"))
        client._ws.close()  # the network drops the connection
        reply = client.infer(observation(None))
        assert reply["reflection"].startswith("pick the red cube | step 1") and reply["episode"] == 1


def _status(port: int, path: str, headers: dict | None = None) -> tuple[int, str]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    conn.request("GET", path, headers=headers or {})
    resp = conn.getresponse()
    return resp.status, resp.read().decode()


def test_healthz(serve) -> None:
    server = serve(api_key="s3cret")
    assert _status(server.port, "/healthz") == (200, "OK\n")


def test_api_key(serve) -> None:
    server = serve(api_key="s3cret")
    with pytest.raises(websockets.InvalidStatus) as info:
        CollabClient(port=server.port, reconnects=0)
    assert info.value.response.status_code == 401
    with pytest.raises(websockets.InvalidStatus):
        CollabClient(port=server.port, api_key="wrong", reconnects=0)
    with CollabClient(port=server.port, api_key="s3cret") as client:
        assert client.infer(observation())["step"] == 1
