"""``collabvla eval`` end to end on a tiny untrained checkpoint: every family, fixed seeds, results.json."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import torch

from collabvla import CollabVLA, CollabVLAConfig
from collabvla.eval.report import validate_results
from collabvla.eval.runner import EvalConfig, jobs
from collabvla.sim.names import TASKS


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    model = CollabVLA(CollabVLAConfig.preset("tiny", proprio_dim=12))
    return model.save_pretrained(tmp_path_factory.mktemp("ckpt") / "untrained")


def test_seeds_are_fixed_per_task_and_episode():
    a = jobs(EvalConfig(tasks=("stack_block", "pick_item"), episodes=3))
    assert [(j.task, j.seed) for j in a] == [(t, 100_000 + i) for t in ("stack_block", "pick_item") for i in range(3)]


def test_bad_eval_configs():
    with pytest.raises(ValueError, match="tasks"):
        EvalConfig(tasks=("fly",))
    with pytest.raises(ValueError, match="human"):
        EvalConfig(tasks=("stack_block",), human="robot")
    with pytest.raises(ValueError, match="llm_url"):
        EvalConfig(tasks=("stack_block",), human="llm")
    with pytest.raises(ValueError, match="workers must be 1"):
        EvalConfig(tasks=("stack_block",), human="terminal", workers=2)
    with pytest.raises(ValueError, match="human_timeout_s"):
        EvalConfig(tasks=("stack_block",), human="terminal", human_timeout_s=0)


# One Fetch and one Panda family in the default run; all eight (about 8 minutes of env building) under -m slow.
TWO_FAMILIES = ("open_close_drawer", "put_carrot_on_plate")


def test_eval_two_episodes_of_two_families_end_to_end(checkpoint, tmp_path):
    _eval_end_to_end(checkpoint, tmp_path, TWO_FAMILIES)


@pytest.mark.slow
def test_eval_two_episodes_per_family_end_to_end(checkpoint, tmp_path):
    _eval_end_to_end(checkpoint, tmp_path, TASKS)


def _eval_end_to_end(checkpoint, tmp_path, tasks):
    out = tmp_path / "run"
    cmd = [
        sys.executable,
        "-m",
        "collabvla.cli",
        "eval",
        "--checkpoint",
        str(checkpoint),
        "--task",
        *tasks,
        "--episodes",
        "2",
        "--out",
        str(out),
        "--max-steps",
        "4",
        "--workers",
        "1",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    results = validate_results(json.loads((out / "results.json").read_text()))
    assert set(results["tasks"]) == set(tasks)
    assert all(results["tasks"][t]["episodes"] == 2 for t in tasks)
    lines = (out / "episodes.jsonl").read_text().splitlines()
    assert len(lines) == 2 * len(tasks)
    episodes = [json.loads(line) for line in lines]
    assert not [e["error"] for e in episodes if e["error"]]  # nothing crashed
    assert "sr" in proc.stdout


def test_eval_cli_refuses_a_missing_checkpoint(tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "collabvla.cli",
            "eval",
            "--checkpoint",
            str(tmp_path / "none"),
            "--task",
            "stack_block",
            "--out",
            str(tmp_path / "o"),
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1


def test_no_ensemble_reaches_the_eval_config():
    import argparse

    from collabvla.eval.cli import add_arguments, closed_loop_settings

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    base = ["--checkpoint", "c", "--out", "o"]
    assert closed_loop_settings(parser.parse_args(base))["no_ensemble"] is False
    assert closed_loop_settings(parser.parse_args([*base, "--no-ensemble"]))["no_ensemble"] is True
    assert EvalConfig(tasks=("stack_block",)).ensemble
    assert not EvalConfig(tasks=("stack_block",), ensemble=False).ensemble
