"""Issue #16 item 3: ``[PAST]`` means the same in training and at run time.

One setting, the model config's ``execute_steps``, decides both: the training samples pair ``[NOW]`` with the
frame ``execute_steps`` env steps earlier, and the runtime (``CollabPolicy``, ``collabvla eval`` / ``run``, the
server's metadata) executes that many actions per chunk, so its previous step's frame is as far back.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from collabvla import CollabPolicy, CollabVLA, CollabVLAConfig, Observation
from collabvla.config import ConfigError
from collabvla.data.goals import GOAL_KINDS
from collabvla.data.mixture import stage_dataset
from collabvla.policy.config import PolicyConfig, resolve_execute_steps
from collabvla.train.run_config import RunConfig
from collabvla.train.trainer import TrainConfig
from tests.data.scenes import scene_config, shared_scene_dataset


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return shared_scene_dataset(tmp_path_factory)


@pytest.mark.parametrize("gap", [2, 4])
def test_training_past_frame_is_execute_steps_back(root, gap):
    ds = stage_dataset(scene_config(execute_steps=gap), [root], 1, seed=0)
    manipulation = [r for r in ds.recipes if r.source in GOAL_KINDS]
    assert manipulation
    for r in manipulation:
        if r.t < gap:
            assert r.past is None  # the episode's first frames: [PAST] is [NOW] itself, as at run time
        else:
            assert (r.past.demo, r.past.t) == (r.demo, r.t - gap)


def test_the_context_reflection_samples_use_the_same_gap(root):
    ds = stage_dataset(scene_config(execute_steps=3), [root], 2, seed=0)
    kinds = {"context_reflection/unambiguous", "context_reflection/tip"}
    plain = [r for r in ds.recipes if r.source in kinds and r.past is not None]
    assert plain and all(r.past.t == r.t - 3 and r.past.demo == r.demo for r in plain)


def test_execute_steps_is_checked():
    assert CollabVLAConfig.preset("tiny").execute_steps == 4
    with pytest.raises(ConfigError, match="execute_steps"):
        CollabVLAConfig.preset("tiny", execute_steps=0)
    with pytest.raises(ConfigError, match="chunk_size"):
        CollabVLAConfig.preset("tiny", execute_steps=9)  # more than the 8 actions of a chunk


def test_a_run_config_with_the_old_past_offset_says_what_replaced_it():
    data = RunConfig(model=CollabVLAConfig.preset("tiny"), train=TrainConfig(stage=1, steps=1)).to_dict()
    data["data"]["past_offset"] = 1
    with pytest.raises(ConfigError, match="execute_steps"):
        RunConfig.from_dict(data)


def test_the_runtime_executes_what_the_model_was_trained_for():
    config = CollabVLAConfig.preset("tiny", execute_steps=3)
    assert resolve_execute_steps(config, None) == 3
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert resolve_execute_steps(config, 3) == 3  # the trained number: no warning
    with pytest.warns(UserWarning, match=r"\[PAST\] 3 env steps"):
        assert resolve_execute_steps(config, 5) == 5  # another one is allowed, with a warning


def test_policy_clock_and_past_frame_follow_execute_steps():
    torch.manual_seed(0)
    model = CollabVLA(CollabVLAConfig.preset("tiny", execute_steps=2, max_reflection_tokens=2))
    policy = CollabPolicy(model, config=PolicyConfig(ensemble=False))
    assert policy.execute_steps == 2
    policy.reset("pick up the red cube")
    rng = np.random.default_rng(0)
    for _ in range(3):
        policy.step(Observation(image=rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
                                proprio=np.zeros(8, np.float32)))
    assert policy._state.time == 4  # the third chunk starts two env steps after the second: 0, 2, 4


def test_eval_runs_execute_steps_actions_per_chunk(monkeypatch, tmp_path):
    """``run_episode`` without ``--execute-steps`` executes the checkpoint's number of actions per step."""
    import collabvla.sim as sim
    from collabvla.eval.runner import EpisodeJob, EvalConfig, EvalWorker, run_episode

    class Env:
        from types import SimpleNamespace

        unwrapped = SimpleNamespace(hidden_script=SimpleNamespace(ambiguity=None))
        obs = {"image": np.zeros((64, 64, 3), np.uint8), "proprio": np.zeros(8, np.float32), "instruction": "go"}
        steps = 0

        def reset(self, seed):
            return self.obs, {}

        def step(self, action):
            Env.steps += 1
            done = Env.steps >= 9
            return self.obs, 0.0, done, False, {"success": done, "subgoal_fraction": 1.0, "elapsed_steps": Env.steps}

    monkeypatch.setattr(sim, "make", lambda task, **kw: Env())
    torch.manual_seed(0)
    model = CollabVLA(CollabVLAConfig.preset("tiny", execute_steps=3, max_reflection_tokens=2))
    cfg = EvalConfig(tasks=("open_close_drawer",), variant="basic", human="none")  # execute_steps: the model's
    worker = EvalWorker("untrained", cfg, tmp_path, model)
    calls: list[int] = []
    log = run_episode(worker, EpisodeJob("open_close_drawer", 0, 100_000), on_step=lambda n, res: calls.append(n))
    assert log.error is None and log.success
    assert Env.steps == 9 and calls == [1, 2, 3]  # 9 env steps in 3 policy steps: 3 actions of each chunk
