"""Takeover demos (``collabvla collect --takeover``): the policy's prefix, the expert finishing from its state."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from collabvla import CollabVLA, CollabVLAConfig
from collabvla.cli import main as cli_main
from collabvla.eval.takeover import CLOSING, Takeover, play_prefix
from collabvla.sim.experts import run_expert

OPEN, CLOSED = 0.5, -1.0


class ChunkPolicy:
    """Hands out fixed 4-action chunks, [dx, dy, dz, g]; what ``play_prefix`` needs of a policy."""

    execute_steps = 4

    def __init__(self, grippers: list[float]) -> None:
        self.grippers, self.calls = list(grippers), 0

    def step(self, obs):
        chunk = self.grippers[4 * self.calls : 4 * self.calls + 4] or [OPEN] * 4
        self.calls += 1
        return SimpleNamespace(actions=np.array([[0.1, 0.0, 0.0, g] for g in chunk], np.float32))


class CountingEnv:
    """Counts steps; an item is in the hand from step ``carry_from`` on."""

    def __init__(self, carry_from: int | None = None) -> None:
        self.steps, self.carry_from = 0, carry_from
        self.unwrapped = self

    def carried_object(self):
        return "red block" if self.carry_from is not None and self.steps >= self.carry_from else None

    def step(self, action):
        self.steps += 1
        obs = {"image": np.zeros((8, 8, 3), np.uint8), "proprio": np.zeros(3, np.float32), "step": self.steps}
        return obs, 0.0, False, False, {"subgoals_done": 0}


def _obs():
    return {"image": np.zeros((8, 8, 3), np.uint8), "proprio": np.zeros(3, np.float32)}


def test_the_prefix_stops_before_the_first_closing_action():
    env = CountingEnv()
    policy = ChunkPolicy([OPEN] * 5 + [CLOSED] * 3)
    obs, taken = play_prefix(policy, env, _obs(), max_steps=20)
    assert (taken, env.steps) == (5, 5)  # the closing action never ran
    assert obs["step"] == 5 and CLOSED < CLOSING < OPEN


def test_the_prefix_stops_at_its_step_budget_mid_chunk():
    env = CountingEnv()
    _, taken = play_prefix(ChunkPolicy([]), env, _obs(), max_steps=6)
    assert (taken, env.steps) == (6, 6)


def test_the_prefix_stops_once_an_item_is_in_the_hand():
    env = CountingEnv(carry_from=3)
    _, taken = play_prefix(ChunkPolicy([]), env, _obs(), max_steps=20)
    assert (taken, env.steps) == (3, 3)


class ScriptedPrefix:
    """Moves the arm +x with the gripper open for ``max_steps`` steps (a stand-in for a drifting policy)."""

    def __init__(self, max_steps: int) -> None:
        self.max_steps = max_steps

    def __call__(self, env, obs, seed):
        for _ in range(self.max_steps):
            obs, *_ = env.step(np.array([0.5, 0.3, 0.0, 1.0], np.float32))
        return obs, self.max_steps


def test_the_expert_finishes_from_where_the_prefix_left_the_arm():
    plain = run_expert("put_carrot_on_plate", "basic", 3, image_size=32)
    taken = run_expert("put_carrot_on_plate", "basic", 3, image_size=32, prefix=ScriptedPrefix(6))
    assert plain.success and taken.success
    assert plain.takeover_step is None and taken.takeover_step == 6
    # the recorded demo starts where the prefix left the arm, not at the reset pose
    assert not np.allclose(plain.steps[0].proprio, taken.steps[0].proprio)
    assert taken.meta()["takeover_step"] == 6


class GraspingPrefix:
    """Plays the family's own expert until the item is in the hand: a prefix that leaves no takeover state."""

    max_steps = 60

    def __call__(self, env, obs, seed):
        from collabvla.sim.human import SimulatedHuman
        from collabvla.sim.tasks import family_module

        base = env.unwrapped
        expert = family_module("put_carrot_on_plate").EXPERT(base, SimulatedHuman(base.hidden_script))
        for taken in range(1, self.max_steps + 1):
            obs, *_ = env.step(expert.act().action)
            if base.carried_object() is not None:
                return obs, taken
        raise AssertionError("the expert did not grasp the item")


def test_a_prefix_that_leaves_an_item_in_the_hand_gets_a_failed_record_without_steps():
    record = run_expert("put_carrot_on_plate", "basic", 3, image_size=32, prefix=GraspingPrefix())
    assert not record.success and record.steps == [] and record.takeover_step > 0


def test_a_prefix_does_not_go_with_an_injected_fault():
    with pytest.raises(ValueError, match="prefix and fault"):
        run_expert("put_carrot_on_plate", "basic", 0, image_size=32, prefix=ScriptedPrefix(2), fault="drop")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    model = CollabVLA(CollabVLAConfig.preset("tiny", proprio_dim=12))
    return model.save_pretrained(tmp_path_factory.mktemp("ckpt") / "untrained")


def test_takeover_refuses_a_collection_at_another_image_size(checkpoint):
    with pytest.raises(ValueError, match="--image-size"):
        Takeover(str(checkpoint))("put_carrot_on_plate", "basic", 0, image_size=32)


def test_takeover_with_a_wrist_camera_model_needs_a_wrist_camera_collection(tmp_path):
    import dataclasses

    from tests.conftest import conv_config

    cfg = conv_config(CollabVLAConfig.preset("tiny", proprio_dim=12))
    cfg = dataclasses.replace(cfg, action_expert=dataclasses.replace(cfg.action_expert, wrist_camera=True))
    folder = CollabVLA(cfg).save_pretrained(tmp_path / "wrist")
    with pytest.raises(ValueError, match="--wrist-camera"):
        Takeover(str(folder))("put_carrot_on_plate", "basic", 0, image_size=64)


def test_collect_with_takeover_writes_the_experts_part(checkpoint, tmp_path):
    out = tmp_path / "dagger"
    code = cli_main(["collect", "--task", "put_carrot_on_plate", "--variant", "basic", "--episodes", "1",
                     "--out", str(out), "--takeover", str(checkpoint), "--takeover-steps", "2", "3", "--quiet"])
    assert code == 0
    (script,) = sorted((out / "meta" / "scripts").glob("*.json"))
    meta = json.loads(script.read_text())
    assert 0 <= meta["takeover_step"] <= 3 and meta["success"]


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--takeover", "NOT_A_MODEL"], "not a model folder"),
        (["--takeover", "CKPT", "--fault-fraction", "0.5"], "--fault-fraction"),
        (["--takeover", "CKPT", "--takeover-steps", "5", "2"], "MIN 5 is above MAX 2"),
    ],
)
def test_collect_takeover_usage_errors(checkpoint, tmp_path, capsys, extra, message):
    extra = [str(checkpoint) if a == "CKPT" else str(tmp_path / a) if a == "NOT_A_MODEL" else a for a in extra]
    code = cli_main(["collect", "--task", "put_carrot_on_plate", "--episodes", "1", "--out", str(tmp_path / "o"),
                     *extra])
    assert code == 2 and message in capsys.readouterr().err
