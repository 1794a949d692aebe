"""One recorded expert episode: the interface between Collab-Sim's experts and the dataset writer.

The experts (``collabvla.sim.experts``) produce an ``EpisodeRecord``; ``collabvla collect`` writes records
as a LeRobot v3 dataset (``collabvla.data.lerobot_io``) plus each episode's hidden script as JSON.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np


@dataclass
class StepRecord:
    """One control step of an expert demo."""

    image: np.ndarray  # (H, W, 3) uint8, the policy camera
    proprio: np.ndarray  # (proprio_dim,) float32
    action: np.ndarray  # (action_dim,) float32: the clean expert action (noise may have been executed)
    plan: str  # the current subgoal as a short plan string, e.g. "pick up the red cube"
    subgoal_index: int  # index into the script's ordered subgoals
    ask: bool = False  # the expert asks at this step (ambiguous variants, at the decision point)
    question: str | None = None  # what it asks
    answer: str | None = None  # the simulated human's answer, taken from the hidden script
    # pixel boxes (x0, y0, x1, y1) of named objects visible in ``image``, for interleaved goal crops
    object_boxes: dict[str, tuple[int, int, int, int]] = field(default_factory=dict)
    # failures of this step's subgoal noticed before this step (an injected "drop2" fault): 0 on its first
    # attempt, 1 after one drop (the re-grasp), 2 after the second (the recovery)
    failures: int = 0
    # (H, W, 3) uint8: the wrist camera's frame (``run_expert(wrist_camera=True)``), or None when not recorded;
    # written as ``observation.images.wrist``
    wrist_image: np.ndarray | None = None
    # pixel boxes of named objects visible in ``wrist_image`` (as ``object_boxes``, through the wrist camera at
    # this step), or None when no wrist frame was recorded
    wrist_object_boxes: dict[str, tuple[int, int, int, int]] | None = None


@dataclass
class EpisodeRecord:
    """A whole expert episode, with the hidden script it was played from."""

    task: str
    variant: str
    seed: int
    instruction: str  # what the policy is told (in ambiguous variants it leaves out what the script knows)
    script: dict[str, Any]  # the hidden script, as saved to JSON (``HiddenScript.to_dict()``)
    steps: list[StepRecord]
    success: bool
    subgoal_fraction: float  # Table 2's LEN for this episode
    fps: int = 10
    robot: str = "panda"
    fault: str | None = None  # an injected fault ("drop", "drop2": the gripper opened while carrying), else None
    # the failures the expert noticed, in order: {"subgoal_index", "attempt" (1, 2, ...), "object", "step" (the
    # first step that counts it in ``StepRecord.failures``)}
    failures: list[dict[str, Any]] = field(default_factory=list)
    # steps a learned policy played before the expert took over (``run_expert(prefix=...)``, DAgger data; the
    # record holds the expert's steps only), or None for a demo from the first step
    takeover_step: int | None = None

    def meta(self) -> dict[str, Any]:
        """Everything but the per-step arrays, JSON-serialisable."""
        d = asdict(self)
        d.pop("steps")
        d["length"] = len(self.steps)
        return d
