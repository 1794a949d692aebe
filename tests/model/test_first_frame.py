"""A reader of the episode's first frame (``ActionExpertConfig.first_frame``): data, batches, the model, the policy."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from collabvla.config import CollabVLAConfig
from collabvla.errors import InputError
from collabvla.model.collabvla import CollabVLA
from collabvla.policy.policy import CollabPolicy
from collabvla.policy.types import Observation
from tests.conftest import conv_config, make_sample, random_action_frames, stage1_model


def first_frame_config() -> CollabVLAConfig:
    cfg = conv_config(CollabVLAConfig.preset("tiny"))
    return dataclasses.replace(cfg, action_expert=dataclasses.replace(cfg.action_expert, goal_reader=True,
                                                                      first_frame=True))


@pytest.fixture(scope="module")
def model() -> CollabVLA:
    return stage1_model(first_frame_config())


def frames_with_firsts(rng: np.random.Generator, config: CollabVLAConfig, m: int) -> tuple[np.ndarray, ...]:
    images, proprio, chunks = random_action_frames(rng, config, m)
    firsts = rng.integers(0, 256, images.shape, dtype=np.uint8)
    return (images, proprio, chunks, np.zeros((m, 2, 3), np.float32), np.array(["pick up the cube"] * m, object),
            firsts)


def test_batches_carry_the_first_frames_and_default_to_the_frame_itself(model):
    rng = np.random.default_rng(0)
    with_first, without = make_sample(rng, model.config), make_sample(rng, model.config)
    with_first.first_image = rng.integers(0, 256, with_first.image.shape, dtype=np.uint8)
    with_first.action_frames = frames_with_firsts(rng, model.config, 3)
    without.action_frames = frames_with_firsts(rng, model.config, 3)
    batch = model.processor.collate([with_first, without])
    p = model.processor.pixels
    torch.testing.assert_close(batch["first_pixels"][0], p([with_first.first_image])[0])
    torch.testing.assert_close(batch["first_pixels"][1], p([without.image])[0])  # no first frame: o^t is it
    assert batch["frame_first_pixels"].shape == batch["frame_pixels"].shape == (6, 3, 64, 64)
    bad = make_sample(rng, model.config)
    bad.first_image = np.zeros((64, 64), np.uint8)
    with pytest.raises(InputError, match="first_image"):
        model.processor.collate([bad])


def test_the_first_frame_trains_the_reader_and_conditions_the_actions(model):
    rng = np.random.default_rng(1)
    samples = [make_sample(rng, model.config) for _ in range(2)]
    for s in samples:
        s.first_image = rng.integers(0, 256, s.image.shape, dtype=np.uint8)
        s.action_frames = frames_with_firsts(rng, model.config, 2)
    batch = model.processor.collate(samples)
    model.zero_grad()
    model(batch)["loss"].backward()
    assert model.action_expert.first_frame_code.grad.abs().sum() > 0
    model.zero_grad()
    model(batch, frames_only=True)["loss"].backward()  # the extra frames read their first frames too
    assert model.action_expert.first_frame_code.grad.abs().sum() > 0
    for key in ("first_pixels", "frame_first_pixels"):
        with pytest.raises(InputError, match=key):
            model({k: v for k, v in batch.items() if k != key})

    sample = make_sample(rng, model.config)
    chunks = []
    for first in (None, rng.integers(0, 256, sample.image.shape, dtype=np.uint8)):
        sample.first_image = first
        chunks.append(model.predict_step(sample, generator=torch.Generator().manual_seed(0)).actions)
    assert (chunks[0] - chunks[1]).abs().max() > 1e-4


def test_the_policy_remembers_the_episodes_first_frame(model, monkeypatch):
    policy = CollabPolicy(model, human=None)
    seen: list[torch.Tensor] = []
    real = model.observation_input

    def spy(pixels, patches, first=None, wrist=None):
        seen.append(first.clone())
        return real(pixels, patches, first, wrist)

    monkeypatch.setattr(model, "observation_input", spy)
    rng = np.random.default_rng(2)
    frames = [rng.integers(0, 256, (64, 64, 3), dtype=np.uint8) for _ in range(3)]
    proprio = np.zeros(model.config.proprio_dim, np.float32)
    for episode in range(2):
        policy.reset("pick up the red cube")
        for image in frames[episode:episode + 2]:
            policy.step(Observation(image=image, proprio=proprio))
    first = model.processor.pixels
    torch.testing.assert_close(seen[0], first([frames[0]]))
    torch.testing.assert_close(seen[1], first([frames[0]]))  # the second step still reads the first frame
    torch.testing.assert_close(seen[2], first([frames[1]]))  # a new episode, a new first frame
    torch.testing.assert_close(seen[3], first([frames[1]]))
