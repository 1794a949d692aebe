"""One action at a time and real-time chunking (``policy/rtc.py``, ``PolicyConfig.async_chunks``)."""

from __future__ import annotations

import dataclasses
import threading
import time
import warnings

import numpy as np
import pytest
import torch

from collabvla import CollabPolicy, Observation
from collabvla.model.collabvla import CollabVLA
from collabvla.policy.config import PolicyConfig
from collabvla.policy.rtc import rtc_weights
from collabvla.policy.types import StepResult

THREAD = "collabvla-next-chunk"


@pytest.fixture(scope="module")
def model(tiny_config) -> CollabVLA:
    torch.manual_seed(0)
    m = CollabVLA(tiny_config).eval()
    m.norm_stats = {"action": {"min": [-0.5] * 4, "max": [0.5] * 4, "mean": [0.0] * 4, "std": [0.2] * 4, "count": 10},
                    "proprio": {"min": [-1.0] * 8, "max": [1.0] * 8, "mean": [0.0] * 8, "std": [0.5] * 8, "count": 10}}
    return m


def frames(n: int, seed: int = 0) -> list[Observation]:
    rng = np.random.default_rng(seed)
    return [Observation(image=rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
                        proprio=rng.normal(size=8).astype(np.float32)) for _ in range(n)]


def policy_for(model: CollabVLA, **config) -> CollabPolicy:
    config = {"ensemble": False, "reflect_every": 4, **config}
    p = CollabPolicy(model, human=None, config=PolicyConfig(**config), seed=3)
    p.reset("pick up the red cube")
    return p


def no_chunk_thread() -> bool:
    return not any(t.name == THREAD and t.is_alive() for t in threading.enumerate())


def test_rtc_weights_are_the_papers_soft_mask():
    w = rtc_weights(2, 6)
    assert w.shape == (6,) and (w[:2] == 1).all()
    assert (np.diff(w[1:]) < 0).all() and 0 < w[-1] < 0.2  # decaying towards 0 at the end of the overlap
    c = (6 - 3) / (6 - 2 + 1)
    assert w[3] == pytest.approx(c * np.expm1(c) / np.expm1(1))
    assert (rtc_weights(4, 4) == 1).all() and rtc_weights(0, 3)[0] < 1
    with pytest.raises(ValueError, match="frozen"):
        rtc_weights(5, 4)


@pytest.mark.parametrize("prediction_type", ["sample", "epsilon", "v_prediction"])
def test_inpainting_keeps_the_committed_rows_and_bends_the_rest(prediction_type):
    from collabvla.config import ActionExpertConfig
    from collabvla.model.action_expert import ActionExpert

    torch.manual_seed(0)
    expert = ActionExpert(ActionExpertConfig(prediction_type=prediction_type), 4, 8, 4, cond_dim=32).eval()
    latent, refl = torch.randn(1, 4, 32), torch.randn(1, 32)
    prefix = torch.full((1, 6, 4), 0.7)
    free = expert.sample(latent, refl, torch.Generator().manual_seed(1))
    guided = expert.sample(latent, refl, torch.Generator().manual_seed(1), prefix=prefix,
                           prefix_weights=torch.as_tensor(rtc_weights(2, 6)))
    assert torch.equal(guided[:, :2], prefix[:, :2])  # weight 1: exactly the committed actions
    assert (guided[:, 2] - 0.7).abs().mean() < (free[:, 2] - 0.7).abs().mean()  # pulled towards the old plan
    with pytest.raises(ValueError, match="prefix"):
        expert.sample(latent, refl, prefix=torch.zeros(1, 9, 4))


def test_step_reproduces_the_committed_actions_exactly(model):
    obs = frames(1)[0]
    p = policy_for(model)
    committed = np.random.default_rng(5).uniform(-0.4, 0.4, (5, 4)).astype(np.float32)
    out = p.step(obs, committed=committed, frozen=3).actions
    np.testing.assert_array_equal(out[:3], committed[:3])
    assert not np.allclose(out[3:5], committed[3:5])  # soft rows are pulled, not copied
    with pytest.raises(ValueError, match="committed"):
        p.step(obs, committed=np.zeros((3, 2)), frozen=1)
    with pytest.raises(ValueError, match="frozen"):
        p.step(obs, committed=committed, frozen=6)


def test_with_zero_delay_rtc_and_naive_async_equal_synchronous_execution(model):
    obs = frames(14)
    runs = {}
    for mode in ("off", "naive", "rtc"):
        p = policy_for(model, async_chunks=mode, simulated_delay=0)
        runs[mode] = np.stack([p.select_action(o) for o in obs])
        assert p.stats["steps"] == 4 and p.stats["control_steps"] == 14 and p.stats["stalls"] == 0
        assert no_chunk_thread()
    np.testing.assert_array_equal(runs["naive"], runs["off"])
    np.testing.assert_array_equal(runs["rtc"], runs["off"])


def test_a_simulated_delay_is_measured_and_the_committed_actions_run_unchanged(model):
    p = policy_for(model, async_chunks="rtc", simulated_delay=2)
    handed, chunks = [], []
    for o in frames(30, seed=1):
        handed.append(p.select_action(o))
        if p.last_result is not None and (not chunks or chunks[-1] is not p.last_result):
            chunks.append(p.last_result)
    assert p.delay_estimate == 2 and p.stats["stalls"] == 0
    # from the second async chunk on (the delay measured), the 2 actions that run during inference are frozen
    for old, new in zip(chunks[1:], chunks[2:], strict=False):
        np.testing.assert_array_equal(new.actions[:2], old.actions[4:6])
    p._queue.simulated_delay = 3  # the estimate follows a slower inference
    for o in frames(12, seed=2):
        p.select_action(o)
    assert p.delay_estimate == 3
    p._queue.simulated_delay = 4  # as long as execute_steps: a chunk of 8 still never runs out
    for o in frames(24, seed=3):
        p.select_action(o)
    assert p.delay_estimate == 4 and p.stats["stalls"] == 0
    p.reset("pick up the red cube")
    assert no_chunk_thread() and p.delay_estimate == 0 and p.stats["control_steps"] == 0


class _SlowStep:
    """A stand-in for ``policy.step`` that takes ``seconds`` in real time and returns a long chunk."""

    def __init__(self, seconds: float) -> None:
        self.seconds = seconds
        self.calls = 0

    def __call__(self, obs, *, committed=None, frozen=0) -> StepResult:
        self.calls += 1
        time.sleep(self.seconds)
        return StepResult(actions=np.full((64, 4), float(self.calls), np.float32), reflection="", asked=False)


def test_the_real_time_delay_estimate_follows_the_inference_time(model):
    p = policy_for(model, async_chunks="naive")
    slow = _SlowStep(0.03)
    p.step = slow  # the queue calls policy.step: here a timed stand-in
    obs = frames(1)[0]
    for _ in range(40):
        p.select_action(obs)
        time.sleep(0.01)
    fast = p.delay_estimate
    slow.seconds = 0.15
    for _ in range(60):
        p.select_action(obs)
        time.sleep(0.01)
    assert 1 <= fast < p.delay_estimate, (fast, p.delay_estimate)
    p.select_action(obs)
    p.reset("pick up the red cube")  # a chunk may be in flight: reset waits for it
    assert no_chunk_thread()


def test_close_waits_for_the_chunk_in_flight(model):
    p = policy_for(model, async_chunks="rtc")
    p.step = _SlowStep(0.2)
    obs = frames(1)[0]
    for _ in range(64):  # run to the start of the next chunk's inference
        p.select_action(obs)
    assert not no_chunk_thread()
    p.close()
    assert no_chunk_thread()


def test_the_policy_counts_the_actions_that_ran(model):
    obs = frames(3)
    p = policy_for(model, ensemble=True)
    p.step(obs[0])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        p.step(dataclasses.replace(obs[1], executed_actions=2))
        p.step(dataclasses.replace(obs[2], executed_actions=2))
    assert p._state.time == 4  # 2 + 2, not 2 x execute_steps
    assert len([w for w in caught if "[PAST]" in str(w.message)]) == 1  # warned once, not every step
    q = policy_for(model)
    for o in frames(9):
        q.select_action(o)
    assert q._state.time == 2 * q.execute_steps and q.stats["steps"] == 3  # select_action keeps the clock itself
    with pytest.raises(ValueError, match="executed_actions"):
        q.step(dataclasses.replace(obs[0], executed_actions=-1))
    with pytest.raises(ValueError, match="async_chunks"):
        PolicyConfig(async_chunks="later")
