"""What crosses the policy boundary: an ``Observation`` in, a ``StepResult`` out (contracts: docs/architecture.md)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass
class Observation:
    """What a robot or the simulator hands over at one control step.

    ``image`` is the current RGB frame (H x W x 3, uint8); ``proprio`` the robot state (float vector of the
    config's ``proprio_dim``). ``goal_images`` are optional images of the multimodal goal (each H x W x 3
    uint8); ``human_tip`` an optional hint the human volunteers this step. The policy keeps the past frame
    itself, so an observation never carries it. ``executed_actions``: how many actions of the chunk the previous
    ``step`` returned ran before this frame (the policy's clock: the ensemble's timesteps and the ``[PAST]`` gap);
    None: the policy's ``execute_steps``. ``select_action`` fills it in itself. ``wrist_image``: the frame of a
    camera on the gripper (H x W x 3 uint8, resized to the model's input like ``image``), required by a model
    that reads one (``action_expert.wrist_camera``) and ignored by the others.
    """

    image: np.ndarray
    proprio: np.ndarray
    goal_images: tuple[np.ndarray, ...] = ()
    human_tip: str | None = None
    executed_actions: int | None = None
    wrist_image: np.ndarray | None = None


@dataclass
class StepResult:
    """What one ``CollabPolicy.step`` returns."""

    actions: np.ndarray  # (chunk_size, action_dim), in the robot's (unnormalised) action units
    reflection: str
    asked: bool
    question: str | None = None
    human_reply: str | None = None
    ask_probability: float = 0.0
    timing: dict[str, float] = field(default_factory=dict)  # seconds per phase


@runtime_checkable
class Human(Protocol):
    """Anyone the policy can ask: returns a reply, or None for "no answer, go on autonomously"."""

    def answer(self, question: str, image: np.ndarray | None) -> str | None: ...
