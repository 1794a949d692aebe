"""``collabvla run``: one Collab-Sim episode, printing reflections and questions, saving a captioned mp4."""

from __future__ import annotations

import subprocess
import sys

import av
import torch

from collabvla import CollabVLA, CollabVLAConfig


def test_run_one_episode_with_the_scripted_human_and_a_video(tmp_path):
    torch.manual_seed(0)
    model = CollabVLA(CollabVLAConfig.preset("tiny", proprio_dim=12))
    with torch.no_grad():
        model.ask_head.net[-1].bias.fill_(20.0)  # always ask, so a question and a reply are printed
    ckpt = model.save_pretrained(tmp_path / "ckpt")
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "collabvla.cli", "run", "--checkpoint", str(ckpt), "--task", "put_carrot_on_plate",
           "--variant", "ambiguous", "--human", "scripted", "--max-steps", "8", "--video", "--out", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "reflection:" in proc.stdout and "asked:" in proc.stdout and "human:" in proc.stdout
    videos = list((out / "videos").glob("*.mp4"))
    assert len(videos) == 1
    with av.open(str(videos[0])) as container:
        assert sum(1 for _ in container.decode(video=0)) == 8


def test_run_refuses_a_missing_checkpoint(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "collabvla.cli", "run", "--checkpoint", str(tmp_path / "x"),
                           "--task", "stack_block"], capture_output=True, text=True)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1
