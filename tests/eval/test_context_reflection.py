"""ContextReflection evaluation on the held-out split: ask metrics, text metrics, scene-question retention."""

from __future__ import annotations

import subprocess
import sys

import torch

from collabvla import CollabVLA
from collabvla.eval.context_reflection import evaluate_context_reflection
from tests.data.scenes import scene_config, shared_scene_dataset


def test_context_reflection_metrics_on_the_heldout_split(tmp_path_factory):
    root = shared_scene_dataset(tmp_path_factory)
    torch.manual_seed(0)
    model = CollabVLA(scene_config(max_reflection_tokens=4))
    out = evaluate_context_reflection(model, [root], max_samples=6, max_questions=3, progress=False)
    assert out["samples"] == 6
    ask = out["ask"]
    assert ask["tp"] + ask["fp"] + ask["tn"] + ask["fn"] == 6
    assert 0.0 <= ask["accuracy"] <= 1.0
    assert out["ask_threshold"] == {"value": model.config.ask_threshold, "source": "config"}  # no calibration
    assert 0.0 <= out["reflection"]["rouge_l_f"] <= 1.0
    assert out["multimodal_retention"]["questions"] >= 1
    assert 0.0 <= out["multimodal_retention"]["accuracy"] <= 1.0
    assert all(set(e) == {"reference", "prediction", "ask_label", "asked"} for e in out["examples"])


def test_cli_refuses_a_folder_that_is_not_a_dataset(tmp_path):
    ckpt = tmp_path / "ckpt"
    torch.manual_seed(0)
    CollabVLA(scene_config()).save_pretrained(ckpt)
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "collabvla.cli",
            "eval",
            "--checkpoint",
            str(ckpt),
            "--context-reflection",
            str(tmp_path),
            "--out",
            str(tmp_path / "o"),
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2 and "not a LeRobot dataset" in proc.stderr
