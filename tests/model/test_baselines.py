"""The paper's baselines as rows of Table 2 (``CollabVLAConfig.with_baseline``): pi0 and pi0-Collab."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from collabvla import CollabPolicy, Observation
from collabvla.config import CollabVLAConfig
from collabvla.errors import ConfigError
from collabvla.model.collabvla import CollabVLA


class CountingHuman:
    def __init__(self) -> None:
        self.calls = 0

    def answer(self, question, image):
        self.calls += 1
        return "the red one"


def test_baseline_switches_and_their_checks():
    tiny = CollabVLAConfig.preset("tiny")
    pi0, collab = tiny.with_baseline("pi0"), tiny.with_baseline("pi0_collab")
    assert (pi0.action_head, pi0.reflect, pi0.use_ask, pi0.stage2) == ("flow", False, False, False)
    assert (collab.action_head, collab.reflect, collab.use_ask, collab.stage2) == ("flow", True, True, True)
    for c in (pi0, collab):
        assert not c.action_expert.use_film and c.lora.experts == "shared" and c.ablation == "none"
        assert CollabVLAConfig.from_json(c.to_json()) == c
    assert pi0.with_baseline("none") == tiny and pi0.with_baseline("pi0_collab") == collab
    with pytest.raises(ConfigError, match="unknown baseline"):
        tiny.with_baseline("rt2")
    with pytest.raises(ConfigError, match="ablation"):
        tiny.with_ablation("no_film").with_baseline("pi0")
    with pytest.raises(ConfigError, match="with_baseline"):
        dataclasses.replace(pi0, action_head="dit")  # a baseline is its switches
    with pytest.raises(ConfigError, match="with_baseline"):
        dataclasses.replace(tiny, reflect=False)


def _run(config: CollabVLAConfig, human: CountingHuman) -> tuple[CollabPolicy, list]:
    torch.manual_seed(0)
    model = CollabVLA(config).eval()
    with torch.no_grad():  # an ask head that always asks, as a trained one would on an ambiguous frame
        model.ask_head.net[-1].bias.fill_(10.0)
    model.ask_head_trained = True
    policy = CollabPolicy(model, human=human)
    policy.reset("pick up the cube")
    rng = np.random.default_rng(0)
    results = [policy.step(Observation(image=rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
                                       proprio=rng.normal(size=8).astype(np.float32))) for _ in range(2)]
    return policy, results


def test_a_plain_baseline_never_calls_the_human_and_decodes_no_reflection():
    human = CountingHuman()
    policy, results = _run(CollabVLAConfig.preset("tiny").with_baseline("pi0"), human)
    assert human.calls == 0 and policy.stats["asks"] == 0
    assert all(r.reflection == "" and not r.asked for r in results)
    assert all(np.isfinite(r.actions).all() and r.actions.shape == (8, 4) for r in results)


def test_a_collab_baseline_asks_through_the_ask_head():
    human = CountingHuman()
    policy, results = _run(CollabVLAConfig.preset("tiny").with_baseline("pi0_collab"), human)
    assert human.calls >= 1 and policy.stats["asks"] == human.calls and results[0].asked
