"""Open-loop action check on the held-out split: errors per action dimension beside no-vision baselines."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from collabvla import CollabVLA
from collabvla.eval.open_loop import evaluate_open_loop, render_open_loop, write_open_loop
from tests.data.scenes import scene_config, shared_scene_dataset


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = shared_scene_dataset(tmp_path_factory)
    torch.manual_seed(0)
    return root, CollabVLA(scene_config(max_reflection_tokens=4))


def test_a_model_that_predicts_zero_scores_the_zero_baseline(scene, monkeypatch):
    root, model = scene
    monkeypatch.setattr(CollabVLA, "teacher_forced_actions", lambda self, b, generator=None: b["actions"] * 0)
    out = evaluate_open_loop(model, [root], max_samples=12, progress=False)
    assert out["samples"] == 12
    assert out["model"] == out["baselines"]["zero"]
    assert out["model"]["per_dim_l1"] == pytest.approx(out["mean_abs_action"])


def test_a_model_that_copies_the_expert_has_zero_error(scene, monkeypatch):
    root, model = scene
    monkeypatch.setattr(CollabVLA, "teacher_forced_actions", lambda self, b, generator=None: b["actions"])
    out = evaluate_open_loop(model, [root], max_samples=12, progress=False)
    assert out["model"]["chunk_l1"] == 0.0 and out["model"]["first_step_l1"] == 0.0
    assert out["baselines"]["mean"]["chunk_l1"] > 0.0


def test_untrained_model_runs_end_to_end_and_writes_its_table(scene, tmp_path):
    root, model = scene
    out = evaluate_open_loop(model, [root], max_samples=8, batch_size=3, progress=False)
    dims = model.config.action_dim
    assert len(out["model"]["per_dim_l1"]) == dims and np.isfinite(out["model"]["chunk_l1"])
    assert set(out["baselines"]) == {"zero", "mean", "nearest_proprio"}
    table = render_open_loop(out)
    assert table.count("\n|") >= 5 and "nearest_proprio" in table
    path = write_open_loop(out, tmp_path)
    assert json.loads(path.read_text()) == out


def test_cli_refuses_a_folder_that_is_not_a_dataset(tmp_path):
    ckpt = tmp_path / "ckpt"
    torch.manual_seed(0)
    CollabVLA(scene_config()).save_pretrained(ckpt)
    cmd = [sys.executable, "-m", "collabvla.cli", "eval", "--checkpoint", str(ckpt), "--open-loop", str(tmp_path),
           "--out", str(tmp_path / "o")]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    assert proc.returncode == 2 and "not a LeRobot dataset" in proc.stderr


def test_sensitivity_finds_the_input_the_actions_depend_on(scene, monkeypatch):
    root, model = scene
    k, dims = model.config.chunk_size, model.config.action_dim

    def reads_proprio_only(self, batch, generator=None):
        return batch["proprio"][:, None, :dims].expand(-1, k, -1)

    monkeypatch.setattr(CollabVLA, "teacher_forced_actions", reads_proprio_only)
    out = evaluate_open_loop(model, [root], max_samples=12, progress=False)["sensitivity"]
    assert set(out) == {"image", "goal", "proprio"}
    assert out["image"] == [0.0] * dims and out["goal"] == [0.0] * dims
    assert max(out["proprio"]) > 0.0
