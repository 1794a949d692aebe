"""Small configs and in-memory datasets for the training tests (nothing is downloaded)."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from collabvla.config import CollabVLAConfig
from collabvla.model.processor import Sample
from tests.conftest import make_sample

REFLECTIONS = ("grasp the red cube now", "move left to the blue cup", "I should ask which one")


def small_config(**overrides) -> CollabVLAConfig:
    """Smaller than ``tiny`` (1 vision layer, 2 text layers, 32 px, a 1-layer DiT) so a step takes ~0.1 s."""
    tiny = CollabVLAConfig.preset("tiny")
    b = tiny.backbone
    config = dataclasses.replace(
        tiny,
        name="test-small",
        image_size=32,
        chunk_size=4,
        num_act_queries=2,
        backbone=dataclasses.replace(
            b,
            tokenizer_vocab_size=300,
            vision=dataclasses.replace(b.vision, hidden_size=32, num_layers=1, intermediate_size=64),
            text=dataclasses.replace(b.text, hidden_size=64, num_layers=2, intermediate_size=128),
        ),
        lora=dataclasses.replace(tiny.lora, rank=4),
        action_expert=dataclasses.replace(tiny.action_expert, hidden_size=32, num_layers=1, num_heads=2),
    )
    return dataclasses.replace(config, **overrides) if overrides else config


class SampleList(torch.utils.data.Dataset):
    """A map-style dataset of fixed ``Sample``s with the ``norm_stats`` a ``StageDataset`` carries."""

    def __init__(self, samples: list[Sample], config: CollabVLAConfig):
        self.samples = samples
        unit = {"mean": 0.0, "std": 1.0}
        self.norm_stats = {
            key: {"min": [-1.0] * n, "max": [1.0] * n, "mean": [unit["mean"]] * n, "std": [1.0] * n, "count": 1}
            for key, n in (("action", config.action_dim), ("proprio", config.proprio_dim))
        }
        self.source_counts = {"test": len(samples)}

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, i: int) -> Sample:
        return self.samples[i]


def make_dataset(config: CollabVLAConfig, n: int = 16, seed: int = 0, *, same_length: bool = False) -> SampleList:
    """``n`` samples; ``same_length`` gives every sample the same reflection (equal token counts per batch)."""
    rng = np.random.default_rng(seed)
    samples = [
        make_sample(
            rng,
            config,
            reflection=REFLECTIONS[0] if same_length else REFLECTIONS[i % len(REFLECTIONS)],
            ask=float(i % 2),
        )
        for i in range(n)
    ]
    return SampleList(samples, config)


def small_train_config(stage: int, **overrides):
    """The TrainConfig of ``run_small.py`` runs, so in-process reference runs match them exactly."""
    from collabvla.train.trainer import TrainConfig

    base = dict(
        stage=stage,
        steps=8,
        batch_size=4,
        save_every=4,
        keep_checkpoints=0,
        lr=1e-3,
        warmup_steps=2,
        progress=False,
        plot=False,
    )
    return TrainConfig(**{**base, **overrides})
