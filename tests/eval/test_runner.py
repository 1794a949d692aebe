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


class _CarryingEnv:
    """A fake env with a real hidden script: the item is held while the executed gripper stays closed, and falls
    when it opens (a closed gripper after an open one grasps it again). Episodes fail after 40 steps."""

    def __init__(self, size: int):
        import numpy as np

        from collabvla.sim.scripts import HiddenScript
        from tests.data.scenes import make_scene_record

        script = HiddenScript.from_dict(make_scene_record(0).script)
        self.item = script.subgoals[0].object
        self.unwrapped = self
        self.hidden_script = script
        self.obs = {"image": np.zeros((size, size, 3), np.uint8), "proprio": np.zeros(12, np.float32),
                    "instruction": script.instruction}
        self.gripper: list[float] = []
        self.options = None

    def carried_object(self):
        return self.item if self.gripper and self.gripper[-1] < 0 else None

    def reset(self, seed, options=None):
        self.gripper, self.options = [], options
        return self.obs, {}

    def step(self, action):
        self.gripper.append(float(action[-1]))
        n = len(self.gripper)
        return self.obs, 0.0, False, n >= 40, {"success": False, "subgoal_fraction": 0.0, "elapsed_steps": n}


class _AskingPolicy:
    """A stand-in for CollabPolicy: closed-gripper chunks, and a repeated-failure question at every step."""

    QUESTION = "I dropped the carrot twice. How should I grasp it?"

    def __init__(self, model, human=None, seed=0, config=None):
        self.human, self.execute_steps, self.steps, self.asks, self.replies = human, 4, 0, 0, []

    def reset(self, instruction):
        pass

    @property
    def stats(self):
        return {"steps": self.steps, "asks": self.asks}

    def step(self, obs):
        import numpy as np

        from collabvla.policy.types import StepResult

        self.steps += 1
        self.asks += 1
        reply = self.human.answer(self.QUESTION, obs.image) if self.human is not None else None
        self.replies.append(reply)
        actions = np.tile(np.array([0.0, 0.0, 0.0, -1.0], np.float32), (8, 1))
        return StepResult(actions, self.QUESTION, True, self.QUESTION, reply, 0.9)


@pytest.mark.parametrize("human", ["scripted", "none"])
def test_eval_injects_the_drops_into_the_policy_and_counts_asks_after_them(monkeypatch, tmp_path, human):
    from types import SimpleNamespace

    import numpy as np

    import collabvla.policy.policy as policy_module
    import collabvla.sim as sim
    from collabvla.eval.metrics import results_from_episodes
    from collabvla.eval.runner import FAULT_SEED, EpisodeJob, EvalWorker, run_episode
    from collabvla.sim.faults import DROP_STEPS, DropInjector, extra_steps
    from collabvla.sim.human import corrective_hint

    config = CollabVLAConfig.preset("tiny", proprio_dim=12)
    env = _CarryingEnv(config.image_size)
    monkeypatch.setattr(sim, "make", lambda task, **kwargs: env)
    monkeypatch.setattr(policy_module, "CollabPolicy", _AskingPolicy)
    cfg = EvalConfig(tasks=("put_carrot_on_plate",), variant="basic", human=human, fault="drop2")
    model = SimpleNamespace(config=config)  # the fake policy never runs it
    log = run_episode(EvalWorker("fake", cfg, tmp_path, model=model), EpisodeJob("put_carrot_on_plate", 0, 7))
    assert log.error is None and log.fault == "drop2" and log.faults_injected == 2
    assert env.options == {"extra_steps": extra_steps("drop2")}
    opened = np.flatnonzero(np.array(env.gripper) > 0)
    delays = DropInjector.for_fault("drop2", np.random.default_rng([7, FAULT_SEED])).delays
    # the item is held from the step after a closed one: carrying from step 1 on, the first drop starts at step
    # delays[0]; after it the gripper closes again, holds from the next step, and the second waits delays[1]
    first = delays[0]
    second = first + DROP_STEPS + delays[1]
    assert list(opened) == [*range(first, first + DROP_STEPS), *range(second, second + DROP_STEPS)]
    # asks after the second drop: the policy steps that start once it has ended (one every 4 env steps)
    after = sum(1 for k in range(log.num_asks) if 4 * k >= second + DROP_STEPS)
    assert log.num_asks == 10 and log.asks_after_faults == after and 0 < after < log.num_asks
    expected = corrective_hint(env.item, env.hidden_script.subgoals[0].target, "on") if human == "scripted" else None
    assert set(log.replies) == {expected}
    faults = results_from_episodes("fake", [log], collaborative=True)["faults"]
    assert faults["fault"] == "drop2" and faults["injected"] == 2 and faults["faulted"]["episodes"] == 1
    assert faults["faulted"]["asks_after"] == after and faults["faulted"]["sr"] == 0.0


def test_bad_fault_values_are_refused():
    with pytest.raises(ValueError, match="fault: expected one of"):
        EvalConfig(tasks=("stack_block",), fault="explode")


def test_results_say_when_an_untrained_ask_head_kept_the_episodes_from_asking():
    from collabvla.eval.runner import _ask_threshold, _Asking

    config = CollabVLAConfig.preset("tiny")
    stage1 = _Asking(config, None, ask_head_trained=False)
    assert not stage1.asks(None) and stage1.asks(0.5)  # an explicit threshold asks anyway
    assert "untrained" in _ask_threshold(stage1, None)["asking"]
    assert "asking" not in _ask_threshold(stage1, 0.5)
    for trained in (True, None):  # stage 2's checkpoints, and folders written before the key existed
        assert _Asking(config, None, ask_head_trained=trained).asks(None)
        assert "asking" not in _ask_threshold(_Asking(config, None, ask_head_trained=trained), None)
    no_ask = _Asking(config.with_ablation("no_ask"), None, ask_head_trained=True)
    assert not no_ask.asks(0.5) and "asking" not in _ask_threshold(no_ask, None)


def _n_step_env(size: int, n: int, received: list):
    """A fake env that records every action and ends its episode, successfully, after ``n`` steps."""
    from types import SimpleNamespace

    import numpy as np

    class Env:
        unwrapped = SimpleNamespace(hidden_script=SimpleNamespace(ambiguity=None), carried_object=lambda: None)

        def __init__(self):
            self.t = 0

        def frame(self):
            rng = np.random.default_rng(self.t)
            return {"image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
                    "proprio": rng.normal(size=12).astype(np.float32), "instruction": "go"}

        def reset(self, seed):
            self.t = 0
            return self.frame(), {}

        def step(self, action):
            received.append(np.array(action))
            self.t += 1
            done = self.t >= n
            return self.frame(), 0.0, done, False, {"success": done, "subgoal_fraction": float(done),
                                                    "elapsed_steps": self.t}

    return Env()


def test_simulated_delays_run_one_action_per_step_and_measure_the_boundary_jerk(monkeypatch, tmp_path):
    import numpy as np

    import collabvla.sim as sim
    from collabvla.eval.metrics import results_from_episodes
    from collabvla.eval.runner import EpisodeJob, EvalWorker, run_episode

    config = CollabVLAConfig.preset("tiny", proprio_dim=12, max_reflection_tokens=2)
    torch.manual_seed(0)
    model = CollabVLA(config)
    received: list = []
    monkeypatch.setattr(sim, "make", lambda task, **kw: _n_step_env(config.image_size, 20, received))
    logs, actions = {}, {}
    for mode, delay in ((None, None), ("off", 0), ("off", 2), ("naive", 2), ("rtc", 2)):
        received.clear()
        cfg = EvalConfig(tasks=("open_close_drawer",), variant="basic", ensemble=False, async_chunks=mode, delay=delay)
        logs[mode, delay] = run_episode(EvalWorker("untrained", cfg, tmp_path, model),
                                        EpisodeJob("open_close_drawer", 0, 100_000))
        actions[mode, delay] = np.stack(received)
        assert logs[mode, delay].error is None, logs[mode, delay].error
    # delay 0 through select_action is the classic loop, action for action
    np.testing.assert_array_equal(actions["off", 0], actions[None, None])
    assert logs[None, None].boundary_jerk is None and logs["off", 0].boundary_jerk is not None
    # synchronous execution under a delay holds still while each chunk is computed: 2 held steps per chunk
    held = actions["off", 2]
    assert logs["off", 2].control_steps == 20 and (np.abs(held[:, :3]).sum(1) == 0).sum() >= 2 * 3
    for mode in ("naive", "rtc"):  # asynchronous: never held, no stalls
        assert (np.abs(actions[mode, 2][:, :3]).sum(1) > 0).all() and logs[mode, 2].stalls == 0
    results = results_from_episodes("m", [logs["rtc", 2]], collaborative=True)
    assert results["execution"]["async_chunks"] == "rtc" and results["execution"]["delay"] == 2
    assert results["execution"]["boundary_jerk"] == logs["rtc", 2].boundary_jerk
    with pytest.raises(ValueError, match="needs a delay"):
        EvalConfig(tasks=("open_close_drawer",), async_chunks="rtc")


def test_boundary_jerk_is_the_second_difference_at_chunk_starts():
    import numpy as np

    from collabvla.eval.metrics import boundary_jerk

    smooth = [np.array([0.1 * t, 0, 0, 1]) for t in range(8)]  # constant acceleration: no jerk
    assert boundary_jerk(smooth, [0, 4]) == pytest.approx(0.0)
    jump = [np.array([0.1, 0, 0, 1])] * 4 + [np.array([-0.1, 0, 0, 1])] * 4
    assert boundary_jerk(jump, [0, 4]) == pytest.approx(0.2)
    assert boundary_jerk(jump, [0, 1]) is None
