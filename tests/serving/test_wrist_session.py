"""A served model with a wrist camera's reader (``action_expert.wrist_camera``): the metadata names the camera, a
session hands the wrist frame to the policy, and a step without it is refused naming the field."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from collabvla.config import CollabVLAConfig
from collabvla.serving.protocol import IMAGE_KEY, WRIST_IMAGE_KEY, ObservationSpec, Request, metadata
from collabvla.serving.session import Session
from tests.conftest import conv_config
from tests.serving.serving_fakes import EchoPolicy


def wrist_config() -> CollabVLAConfig:
    cfg = conv_config(CollabVLAConfig.preset("tiny"))
    return dataclasses.replace(cfg, action_expert=dataclasses.replace(cfg.action_expert, wrist_camera=True))


def test_the_metadata_names_the_cameras_the_model_reads():
    plain, wrist = CollabVLAConfig.preset("tiny"), wrist_config()
    meta = metadata(ObservationSpec.from_config(plain), plain, 1 << 20)
    assert meta["camera_keys"] == [IMAGE_KEY] and meta["unused_camera_keys"] == [WRIST_IMAGE_KEY]
    meta = metadata(ObservationSpec.from_config(wrist), wrist, 1 << 20)
    assert meta["camera_keys"] == [IMAGE_KEY, WRIST_IMAGE_KEY] and meta["unused_camera_keys"] == []


class WristPolicy(EchoPolicy):
    """An EchoPolicy that needs, and remembers, each step's wrist frame."""

    def __init__(self) -> None:
        super().__init__()
        self.wrists: list[np.ndarray] = []

    def step(self, obs):
        if obs.wrist_image is None:
            raise ValueError("wrist_image: this model reads a wrist camera")
        self.wrists.append(obs.wrist_image)
        return super().step(obs)


def test_a_session_hands_the_wrist_frame_to_the_policy_and_keeps_it_for_a_tip():
    policy = WristPolicy()
    session = Session(policy)
    rng = np.random.default_rng(0)
    image, wrist = (rng.integers(0, 256, (32, 32, 3), dtype=np.uint8) for _ in range(2))
    session.handle(Request(image=image, wrist_image=wrist, proprio=np.zeros(8, np.float32), prompt="pick the cube"))
    session.handle(Request(human_tip="the red one"))  # a tip re-runs the last frame, its wrist frame included
    assert len(policy.wrists) == 2 and all(np.array_equal(w, wrist) for w in policy.wrists)
    with pytest.raises(ValueError, match="wrist_image"):
        session.handle(Request(image=image, proprio=np.zeros(8, np.float32)))
