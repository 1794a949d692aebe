"""A client that runs its chunks asynchronously sends what will run meanwhile; the served policy inpaints it."""

from __future__ import annotations

import numpy as np
import torch

from collabvla import CollabPolicy, CollabVLA
from collabvla.policy.config import PolicyConfig
from collabvla.serving.protocol import Request
from collabvla.serving.session import Session


def test_a_session_passes_the_clock_and_the_committed_actions_to_the_policy(tiny_config):
    torch.manual_seed(0)
    policy = CollabPolicy(CollabVLA(tiny_config), config=PolicyConfig(ensemble=False))
    session = Session(policy)
    rng = np.random.default_rng(0)

    def request(**extra) -> Request:
        return Request(image=rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
                       proprio=rng.normal(size=8).astype(np.float32), prompt="pick up the cube", **extra)

    first, _ = session.handle(request())
    committed = first["actions"][4:7]
    second, _ = session.handle(request(executed_actions=4, committed_actions=committed, frozen_steps=2))
    np.testing.assert_array_equal(second["actions"][:2], committed[:2])
    assert policy._state.time == 4
