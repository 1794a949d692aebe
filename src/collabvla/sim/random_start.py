"""Random start poses: the arm first moves, unrecorded, to a random point near its rest pose (our addition).

``collabvla collect --random-start REACH LIFT`` writes these demos. Every Collab-Sim episode starts from one rest
pose, and the items lie at similar distances from it, so the expert closes its gripper at about the same control
step in every demo (Fetch `mix` demos: step 11 in the median, 9-20 from the 5th to the 95th percentile; Panda: 13,
9-17). A policy that closes on the clock, or on how far its proprio says the arm has come, fits such demos as
well as one that closes where the item is, and the trained models do close at a fixed policy step wherever
the arm is (docs/benchmark.md, "How the wrist model's grasps fail"). Here each episode's arm first moves to its
rest pose plus an offset drawn from the episode's seed, uniform in ``[-reach, reach]`` along x and y and in
``[0, lift]`` up (never down, towards the table), at the experts' top speed and with the gripper open; the expert
then plays the episode from there, and only its steps are recorded (``run_expert``'s ``prefix``; the record's
``takeover_step`` is the reach's step count). The time to the grasp then varies with the start, and the frames
show the arm in more places.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from collabvla.sim.episode import EpisodeRecord
from collabvla.sim.experts import ACTION_SCALE, GRIPPER_OPEN, run_expert
from collabvla.sim.experts_panda import MAX_SPEED  # the experts' top speed (Fetch's is the same)

TOLERANCE = 0.01  # metres: the reach ends this close to its point
MAX_STEPS = 10  # the reach's step budget (the largest offset of the defaults, 12.8 cm, takes 5 steps)


def step_towards(env: Any, goal: np.ndarray, gripper: float) -> dict:
    """One control step moving the tool centre point towards ``goal`` (at most ``MAX_SPEED``) with the gripper
    action ``gripper``; returns the new observation."""
    base = env.unwrapped
    delta = np.asarray(goal, np.float64) - base.tcp_position()
    norm = float(np.linalg.norm(delta))
    if norm > MAX_SPEED:
        delta *= MAX_SPEED / norm
    action = np.zeros(env.action_space.shape, np.float32)
    action[:3] = np.clip(delta / ACTION_SCALE, -1.0, 1.0)
    action[3] = gripper
    obs, *_ = env.step(action)
    return obs


@dataclass(frozen=True)
class RandomStart:
    """An ``ExpertFn`` for ``sim.collect.collect``: the arm reaches a random offset from its rest pose, then the
    expert plays. ``reach`` / ``lift``: the offset's bounds in metres (x and y within ``+-reach``, z within
    ``[0, lift]``). Picklable (collect's workers)."""

    reach: float = 0.08
    lift: float = 0.06

    def __post_init__(self) -> None:
        if not (self.reach >= 0 and self.lift >= 0) or self.reach == self.lift == 0:
            raise ValueError(f"random start: expected reach and lift >= 0, not both 0, got {self.reach}, {self.lift}")

    def offset(self, seed: int) -> np.ndarray:
        """The episode's offset (metres), drawn from its seed."""
        rng = np.random.default_rng([int(seed), 0x57A7])
        return rng.uniform([-self.reach, -self.reach, 0.0], [self.reach, self.reach, self.lift])

    def __call__(self, task: str, variant: str, seed: int, image_size: int = 64, **kwargs: Any) -> EpisodeRecord:
        return run_expert(task, variant, seed, image_size=image_size, prefix=ReachPrefix(self.offset(seed)), **kwargs)


@dataclass
class ReachPrefix:
    """The reach (a ``sim.experts.Prefix``): towards the rest pose plus ``offset``, at most ``max_steps`` steps."""

    offset: np.ndarray
    max_steps: int = MAX_STEPS

    def __call__(self, env: Any, obs: dict, seed: int) -> tuple[dict, int]:
        goal = env.unwrapped.tcp_position() + self.offset
        taken = 0
        while taken < self.max_steps and np.linalg.norm(goal - env.unwrapped.tcp_position()) > TOLERANCE:
            obs = step_towards(env, goal, GRIPPER_OPEN)
            taken += 1
        return obs, taken
