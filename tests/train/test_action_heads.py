"""Every action head trains on a small real dataset (drawn Collab-Sim-style episodes) and then acts."""

from __future__ import annotations

import json

import numpy as np
import pytest

from collabvla import CollabPolicy, CollabVLA
from collabvla.cli import main
from collabvla.serving.protocol import Request
from collabvla.serving.session import Session
from tests.train.helpers import small_config


@pytest.mark.parametrize("head", ["dit", "flow", "tokens"])
def test_each_head_learns_the_data_and_serves(tmp_path, scene_data, head):
    config = tmp_path / "config.json"
    config.write_text(small_config(action_head=head, action_bins=32).to_json())
    out = tmp_path / head
    argv = ["train", "--stage", "1", "--data", str(scene_data), "--out", str(out), "--config", str(config),
            "--steps", "40", "--batch-size", "4", "--lr", "3e-3", "--warmup-steps", "2", "--quiet"]
    assert main(argv) == 0
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    first, last = np.mean([r["diff"] for r in rows[:5]]), np.mean([r["diff"] for r in rows[-5:]])
    assert last < 0.8 * first, (head, first, last)  # L_diff, flow matching's loss or the action tokens' CE
    model = CollabVLA.from_pretrained(out / "model")
    assert model.config.action_head == head
    session = Session(CollabPolicy(model))  # `collabvla serve`'s per-connection path
    rng = np.random.default_rng(0)
    reply, _ = session.handle(Request(image=rng.integers(0, 256, (32, 32, 3), dtype=np.uint8),
                                      proprio=rng.normal(size=model.config.proprio_dim).astype(np.float32),
                                      prompt="pick up the red cube"))
    actions = reply["actions"]
    assert actions.shape == (model.config.chunk_size, model.config.action_dim) and np.isfinite(actions).all()
