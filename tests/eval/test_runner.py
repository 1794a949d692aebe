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
    with pytest.raises(ValueError, match="collabvla run --human web"):
        EvalConfig(tasks=("stack_block",), human="web")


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


def _one_step_env(size: int):
    """A fake env whose episodes succeed after one step."""
    from types import SimpleNamespace

    import numpy as np

    class Env:
        unwrapped = SimpleNamespace(hidden_script=SimpleNamespace(ambiguity=None))
        obs = {"image": np.zeros((size, size, 3), np.uint8), "proprio": np.zeros(12, np.float32), "instruction": "go"}

        def reset(self, seed):
            return self.obs, {}

        def step(self, action):
            return self.obs, 0.0, True, False, {"success": True, "subgoal_fraction": 1.0, "elapsed_steps": 1}

    return Env()


def test_time_covers_the_episode_not_the_env_creation(monkeypatch, tmp_path):
    """Table 2's Time: an episode's clock starts at reset, so the first episode of a worker, which builds the
    env, is not charged for it (a fake clock jumps 100 s while the env is made)."""
    import time

    import collabvla.sim as sim
    from collabvla.eval.runner import EpisodeJob, EvalWorker, run_episode

    offset = [0.0]
    real = time.perf_counter
    monkeypatch.setattr(time, "perf_counter", lambda: real() + offset[0])
    config = CollabVLAConfig.preset("tiny", proprio_dim=12, max_reflection_tokens=2)

    def slow_make(task, **kwargs):
        offset[0] += 100.0
        return _one_step_env(config.image_size)

    monkeypatch.setattr(sim, "make", slow_make)
    torch.manual_seed(0)
    cfg = EvalConfig(tasks=("open_close_drawer",), variant="basic")
    worker = EvalWorker("untrained", cfg, tmp_path, CollabVLA(config))
    first = run_episode(worker, EpisodeJob("open_close_drawer", 0, 100_000))
    assert first.error is None and first.success
    assert first.wall_time_s < 100.0  # the env's creation (100 s on the fake clock) is not in it


@pytest.mark.parametrize("ablation", ["no_ref", "no_ask"])
def test_rows_that_do_not_ask_have_a_blank_dream(monkeypatch, tmp_path, ablation):
    """Table 2's note: No-Tuning, No-MoE, No-Ref and No-Ask never ask, and their Dream is blank (null) even on
    successful episodes, while their reflections stay in the log."""
    import collabvla.sim as sim
    from collabvla.eval.metrics import results_from_episodes
    from collabvla.eval.runner import EpisodeJob, EvalWorker, run_episode

    config = CollabVLAConfig.preset("tiny", proprio_dim=12, max_reflection_tokens=2).with_ablation(ablation)
    monkeypatch.setattr(sim, "make", lambda task, **kwargs: _one_step_env(config.image_size))
    torch.manual_seed(0)
    worker = EvalWorker(ablation, EvalConfig(tasks=("open_close_drawer",), variant="basic"), tmp_path,
                        CollabVLA(config))
    log = run_episode(worker, EpisodeJob("open_close_drawer", 0, 100_000))
    assert log.error is None and log.success and log.num_asks == 0 and log.reflections
    results = results_from_episodes(ablation, [log], collaborative=config.use_ask)
    assert results["collaborative"] is False
    assert results["tasks"]["open_close_drawer"]["dream"] is None and results["overall"]["dream"] is None
