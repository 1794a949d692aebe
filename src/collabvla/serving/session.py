"""One connection's dialogue with the policy: its own ``CollabPolicy``, episode and last frame.

A :class:`Session` is driven by one connection at a time, one request at a time, from a worker thread (its
methods block on torch). The episode rule: a new episode (``policy.reset``) starts when the request says
``reset``, or its prompt or goal images differ from the current episode's. The collaboration flow (paper
Sec. 3.3, "Inference"): a reply with ``asked`` carries the policy's ``question``; the human's tip comes back
either with the next observation, or on its own (``kind == "answer"``), in which case the second pass runs
on the last frame the client sent (so the policy's past frame is that same frame). A visual cue reaches the
policy as it would from a local ``HumanReply``: its frame with the mark drawn (``HumanReply.draw``) joins the
goal images (``Observation.goal_images``, which the policy keeps for the episode) and the text tip, or
"look at the marked spot", becomes the ``<HumanTip>``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from collabvla.policy.human import CUE_ONLY_TIP, HumanReply
from collabvla.policy.types import Observation, StepResult
from collabvla.serving.protocol import ProtocolError, Request, VisualCue


class PolicyLike(Protocol):
    """What the server needs of a policy (``CollabPolicy`` is one)."""

    def reset(self, instruction: str, goal_images: tuple[np.ndarray, ...] = ()) -> None: ...

    def step(self, obs: Observation, *, committed: np.ndarray | None = None, frozen: int = 0) -> StepResult: ...


@dataclass
class _Frame:
    image: np.ndarray
    proprio: np.ndarray
    wrist_image: np.ndarray | None = None


class Session:
    """Per-connection state; nothing here is shared with another connection."""

    def __init__(self, policy: PolicyLike) -> None:
        self.policy = policy
        self.instruction: str | None = None
        self.goal_images: tuple[np.ndarray, ...] = ()
        self.episode = 0
        self.step_index = 0
        self.last_frame: _Frame | None = None
        self.console_id: str | None = None  # its session on the operator console, if one is attached

    def handle(self, req: Request) -> tuple[dict[str, Any], float]:
        """Serve one request; returns the reply body and the seconds spent in ``policy.step``."""
        self._maybe_reset(req)
        if req.kind == "reset":
            return {"reset": True, "episode": self.episode, "step": self.step_index}, 0.0
        if req.kind == "answer":
            if self.last_frame is None:
                raise ProtocolError(
                    "no_observation_yet",
                    "a tip on its own answers the last observation, but none was sent in this episode",
                    "human_tip",
                )
            frame = self.last_frame
        else:
            # copies: received arrays are read-only views
            frame = _Frame(np.array(req.image), req.proprio,
                           None if req.wrist_image is None else np.array(req.wrist_image))
        marked = () if req.cue is None else (_draw_cue(frame.image, req.cue),)
        tip = req.human_tip if req.human_tip or req.cue is None else CUE_ONLY_TIP
        # the policy appends given goal images to the episode's goals: only the new marked frame is passed
        obs = Observation(image=frame.image, proprio=frame.proprio, goal_images=marked, human_tip=tip,
                          executed_actions=req.executed_actions, wrist_image=frame.wrist_image)
        start = time.perf_counter()
        if req.committed_actions is None:
            result = self.policy.step(obs)
        else:  # the client runs its chunks asynchronously: this one is inpainted to continue the last (RTC)
            result = self.policy.step(obs, committed=req.committed_actions, frozen=req.frozen_steps)
        infer_s = time.perf_counter() - start
        self.last_frame = frame
        self.step_index += 1
        return self._reply(result, req, tip), infer_s

    def _maybe_reset(self, req: Request) -> None:
        prompt = req.prompt if req.prompt is not None else self.instruction
        goals = req.goal_images if req.goal_images is not None else self.goal_images
        changed = prompt != self.instruction or not _same_images(goals, self.goal_images)
        if not (req.reset or changed or self.instruction is None):
            return
        if prompt is None:
            raise ProtocolError("missing_key", "the first request of an episode needs a prompt", "prompt")
        self.policy.reset(prompt, goal_images=tuple(np.array(g) for g in goals))
        self.instruction, self.goal_images = prompt, tuple(goals)
        self.episode += 1
        self.step_index = 0
        self.last_frame = None

    def _reply(self, result: StepResult, req: Request, tip_used: str | None) -> dict[str, Any]:
        return {
            "actions": np.asarray(result.actions, dtype=np.float32),
            "reflection": result.reflection,
            "asked": bool(result.asked),
            "question": result.question,
            "human_reply": result.human_reply if result.human_reply is not None else tip_used,
            "visual_cue": None if req.cue is None else {"kind": req.cue.kind, "xy": list(req.cue.xy)},
            "ask_probability": float(result.ask_probability),
            "episode": self.episode,
            "step": self.step_index,
            "policy_timing": {k: float(v) * 1000.0 for k, v in result.timing.items()},
        }


def _draw_cue(image: np.ndarray, cue: VisualCue) -> np.ndarray:
    """The frame with the cue drawn as the policy draws a human's cue (``HumanReply.draw``)."""
    h, w = image.shape[:2]
    if not all(0 <= x < w for x in cue.xy[0::2]) or not all(0 <= y < h for y in cue.xy[1::2]):
        field = "tip_point" if cue.kind == "point" else "tip_box"
        raise ProtocolError("bad_cue", f"{list(cue.xy)} lies outside the {w}x{h} image", field)
    reply = HumanReply(point=cue.xy) if cue.kind == "point" else HumanReply(box=cue.xy)
    return reply.draw(image)


def _same_images(a: tuple[np.ndarray, ...], b: tuple[np.ndarray, ...]) -> bool:
    return len(a) == len(b) and all(x.shape == y.shape and np.array_equal(x, y) for x, y in zip(a, b, strict=True))
