"""``collabvla serve --checkpoint`` with a real tiny CollabVLA (random weights), in a subprocess."""

from __future__ import annotations

import os
import queue
import re
import signal
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from openpi_client.websocket_client_policy import WebsocketClientPolicy

import collabvla
from collabvla.serving.client import CollabClient, ServerError

RNG = np.random.default_rng(0)
FRAMES = [RNG.integers(0, 256, (128, 128, 3), dtype=np.uint8) for _ in range(3)]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    import torch

    from collabvla import CollabVLA, CollabVLAConfig

    torch.manual_seed(0)
    folder = tmp_path_factory.mktemp("serve") / "tiny"
    CollabVLA(CollabVLAConfig.preset("tiny")).save_pretrained(folder)
    return folder


class ServeProcess:
    """``python -m collabvla.cli serve ...`` on a free port; stderr lines are collected in a queue."""

    def __init__(self, *args: str) -> None:
        env = {**os.environ, "PYTHONPATH": str(Path(collabvla.__file__).parents[1])}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "collabvla.cli", "serve", *args],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=lambda: [self.lines.put(line) for line in self.proc.stderr], daemon=True).start()
        self.port = int(self.wait_for(r"serving on ws://127\.0\.0\.1:(\d+)").group(1))

    def wait_for(self, pattern: str, timeout_s: float = 120.0) -> re.Match:
        seen = []
        while True:
            try:
                line = self.lines.get(timeout=timeout_s)
            except queue.Empty:
                raise AssertionError(f"no log line matching {pattern!r}; saw: {seen[-5:]}") from None
            seen.append(line)
            if match := re.search(pattern, line):
                return match

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        return self.proc.wait(60)


@pytest.fixture(scope="module")
def served(checkpoint) -> Iterator[ServeProcess]:
    server = ServeProcess("--checkpoint", str(checkpoint), "--port", "0", "--log-level", "DEBUG")
    yield server
    assert server.stop() == 0


def step(client: CollabClient, prompt: str, i: int) -> dict:
    return client.step(FRAMES[i % len(FRAMES)], np.full(8, 0.1 * i, np.float32), prompt=prompt)


def test_round_trip_with_our_client(served) -> None:
    with CollabClient(port=served.port) as client:
        meta = client.metadata
        assert (meta["action_dim"], meta["chunk_size"], meta["proprio_dim"]) == (4, 8, 8)
        assert meta["image_shape"] == [64, 64, 3] and meta["model_config"]["name"] == "tiny"
        assert meta["execute_steps"] == meta["model_config"]["execute_steps"] == 4  # the [PAST] gap it trained on
        reply = step(client, "pick the red cube", 0)  # a 128x128 frame: the processor resizes it
        assert reply["actions"].shape == (8, 4) and np.isfinite(reply["actions"]).all()
        assert isinstance(reply["reflection"], str) and isinstance(reply["asked"], bool)
        assert 0.0 <= reply["ask_probability"] <= 1.0 and reply["server_timing"]["infer_ms"] > 0
        assert {"encode", "reflect", "dit"} <= set(reply["policy_timing"])


def test_round_trip_with_openpi_client(served) -> None:
    policy = WebsocketClientPolicy(host="127.0.0.1", port=served.port)
    assert policy.get_server_metadata()["action_horizon"] == 8
    obs = {
        "observation/image": FRAMES[0],
        "observation/wrist_image": FRAMES[1],
        "observation/state": np.zeros(8, np.float32),
        "prompt": "open the drawer",
    }
    assert policy.infer(obs)["actions"].shape == (8, 4)
    with pytest.raises(RuntimeError, match="observation/state"):
        policy.infer({**obs, "observation/state": np.zeros(3, np.float32)})
    assert policy.infer(obs)["step"] == 2


def test_bad_input_then_good_request(served) -> None:
    with CollabClient(port=served.port) as client:
        with pytest.raises(ServerError) as info:
            client.step(np.zeros((64, 64), np.uint8), np.zeros(8), prompt="x")
        assert (info.value.code, info.value.field) == ("bad_image", "observation/image")
        assert step(client, "x", 0)["step"] == 1


def test_two_clients_dialogues_stay_apart(served) -> None:
    """Each connection's policy keeps its own past frame and episode: interleaving changes nothing."""
    with CollabClient(port=served.port) as alone:
        expected = [step(alone, "pick the red cube", i)["actions"] for i in range(3)]
    with CollabClient(port=served.port) as a, CollabClient(port=served.port) as b:
        for i in range(3):
            ra = step(a, "pick the red cube", i)
            rb = step(b, "stack the blue cube", 2 - i)
            np.testing.assert_allclose(ra["actions"], expected[i], rtol=1e-5, atol=1e-6)
            assert (ra["step"], rb["step"], ra["episode"], rb["episode"]) == (i + 1, i + 1, 1, 1)


def test_tip_and_visual_cue_reach_the_policy(served) -> None:
    with CollabClient(port=served.port) as client:
        step(client, "pick the cube", 0)
        reply = client.answer("the red one", box=(10, 10, 60, 60))
        assert reply["human_reply"] == "the red one" and reply["visual_cue"]["kind"] == "box"
        assert reply["actions"].shape == (8, 4) and reply["step"] == 2
        assert "prefill" in reply["policy_timing"]  # the tip made the policy reflect again


def test_cli_usage_errors(tmp_path) -> None:
    env = {**os.environ, "PYTHONPATH": str(Path(collabvla.__file__).parents[1])}
    cmd = [sys.executable, "-m", "collabvla.cli", "serve"]
    missing = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=60)
    assert missing.returncode == 2 and "--checkpoint" in missing.stderr
    nowhere = subprocess.run(
        [*cmd, "--checkpoint", str(tmp_path / "nope")], env=env, capture_output=True, text=True, timeout=60
    )
    assert nowhere.returncode == 2 and nowhere.stderr.strip().endswith("no such folder")
    assert len(nowhere.stderr.strip().splitlines()) == 1
    port = subprocess.run(
        [*cmd, "--checkpoint", str(tmp_path), "--port", "99999"], env=env, capture_output=True, text=True, timeout=60
    )
    assert port.returncode == 2 and "--port: expected a port in 0..65535" in port.stderr


def test_sigterm_drains_a_real_request_in_flight(served) -> None:
    """Last in this module: it stops the shared server."""
    with CollabClient(port=served.port, reconnects=0) as client:
        result: dict = {}
        obs = {
            "observation/image": FRAMES[0],
            "observation/state": np.zeros(8, np.float32),
            "prompt": "go",
            "request_id": "drain-test",
        }
        worker = threading.Thread(target=lambda: result.setdefault("reply", client.infer(obs)))
        worker.start()
        served.wait_for(r"'drain-test' in flight")
        served.proc.send_signal(signal.SIGTERM)
        worker.join(60)
    assert result["reply"]["actions"].shape == (8, 4) and result["reply"]["request_id"] == "drain-test"
    assert served.proc.wait(60) == 0
