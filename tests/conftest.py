"""Shared fixtures: tiny models and samples built offline from configs (nothing is downloaded)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from collabvla.config import CollabVLAConfig
from collabvla.model.processor import Sample


def make_sample(
    rng: np.random.Generator,
    config: CollabVLAConfig,
    *,
    goal_images: int = 0,
    tip: str | None = None,
    reflection: str = "I see the red cube, next I will grasp it",
    ask: float = 0.0,
) -> Sample:
    size = config.image_size
    return Sample(
        image=rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
        past_image=rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
        proprio=rng.normal(size=config.proprio_dim).astype(np.float32),
        goal_text="pick up the red cube",
        goal_images=tuple(rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for _ in range(goal_images)),
        human_tip=tip,
        reflection=reflection,
        actions=rng.uniform(-1, 1, (config.chunk_size, config.action_dim)).astype(np.float32),
        ask=ask,
    )


def random_action_frames(
    rng: np.random.Generator, config: CollabVLAConfig, m: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``m`` random extra action frames for a stage-1 sample (``Sample.action_frames``: images, proprio, chunks)."""
    size = config.image_size
    return (
        rng.integers(0, 256, (m, size, size, 3), dtype=np.uint8),
        rng.normal(size=(m, config.proprio_dim)).astype(np.float32),
        rng.uniform(-1, 1, (m, config.chunk_size, config.action_dim)).astype(np.float32),
    )


def stage1_model(config: CollabVLAConfig, seed: int = 0):
    """A randomly initialised ``CollabVLA`` of ``config`` (torch seeded with ``seed``), set to stage 1."""
    from collabvla.model.collabvla import CollabVLA

    torch.manual_seed(seed)
    model = CollabVLA(config)
    model.set_stage(1)
    return model


def conv_config(config: CollabVLAConfig) -> CollabVLAConfig:
    """``config`` with the DiT's convolutional observation memory (what the extra action frames need)."""
    import dataclasses

    return dataclasses.replace(
        config, action_expert=dataclasses.replace(config.action_expert, observation_encoder="conv")
    )


@pytest.fixture(scope="session")
def tiny_config() -> CollabVLAConfig:
    return CollabVLAConfig.preset("tiny")


@pytest.fixture
def tiny_model(tiny_config):
    from collabvla import CollabVLA

    torch.manual_seed(0)
    return CollabVLA(tiny_config)


@pytest.fixture
def live_model(tiny_model):
    """A tiny model whose experts are non-zero and gated (stage 2), so every path matters: the merged weights
    differ from W0 and the gate mixes both experts."""
    for n, p in tiny_model.named_parameters():
        if n.endswith(".B"):
            p.data.normal_(std=0.05)
    tiny_model.set_stage(2)
    return tiny_model.eval()


@pytest.fixture
def toy_batch(tiny_model):
    rng = np.random.default_rng(0)
    cfg = tiny_model.config
    samples = [
        make_sample(rng, cfg, goal_images=i % 2, tip="the left one" if i == 2 else None, ask=float(i % 2))
        for i in range(4)
    ]
    return tiny_model.processor.collate(samples)
