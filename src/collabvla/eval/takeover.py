"""Takeover demos: a trained policy plays an episode's first steps, the scripted expert finishes it (DAgger data).

``collabvla collect --takeover CKPT`` writes these. A behaviour-cloned policy drifts off the states its demos
visit: beside the item, a little high, over the wrong object. Demos that start from the initial state never show
the way back from there. DAgger (Ross et al., 2011) has the expert label the states the *policy* visits; our
experts plan from simulator state, so here the expert labels them by driving on from them:

1. the environment is reset with the episode's seed (its step budget grows by ``max_steps``);
2. the policy (``CollabPolicy`` on the checkpoint, asking the scripted human where it asks) plays at most ``n``
   steps, ``n`` drawn per episode from ``[min_steps, max_steps]`` by the seed;
3. it stops early, *before* the first action that closes the gripper, and as soon as an item is in the hand or
   a subgoal is done: the experts plan from the first subgoal with an empty hand (``sim.experts.Prefix``); so the
   takeover states are the approach to the first grasp, where the policy's precision is lost;
4. the expert plays the rest of the episode from that state; only its steps are recorded, and a demo whose
   expert fails is dropped as any other (``collabvla collect``). So is an episode whose policy got an item into
   the hand without closing the gripper, or finished a subgoal (rare): the expert cannot start from there, and
   ``run_expert`` gives it a failed record without steps (``sim.experts.startable``).

The record's ``takeover_step`` (in each episode's script JSON) says how many steps the policy played.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from collabvla.sim.episode import EpisodeRecord

CLOSING = -0.5  # a gripper action below this closes the fingers (closed is -1 on both robots, open is > 0)

_MODELS: dict[tuple[str, int], Any] = {}  # one loaded checkpoint per process (collect's workers)


@dataclass(frozen=True)
class Takeover:
    """An ``ExpertFn`` for ``sim.collect.collect``: the policy of ``checkpoint`` first, then the expert.

    Picklable (collect's worker processes each load the checkpoint once, on their first episode)."""

    checkpoint: str
    min_steps: int = 4
    max_steps: int = 24
    threads: int = 1

    def __post_init__(self) -> None:
        if not 0 <= self.min_steps <= self.max_steps:
            raise ValueError(f"takeover steps: need 0 <= min_steps <= max_steps, got {self.min_steps}, "
                             f"{self.max_steps}")

    def model(self):
        key = (str(self.checkpoint), self.threads)
        if key not in _MODELS:
            import torch

            from collabvla.model.collabvla import CollabVLA

            torch.set_num_threads(self.threads)
            _MODELS[key] = CollabVLA.from_pretrained(str(self.checkpoint)).eval()
        return _MODELS[key]

    def __call__(self, task: str, variant: str, seed: int, image_size: int = 64, **kwargs: Any) -> EpisodeRecord:
        from collabvla.sim.experts import run_expert

        model = self.model()
        if int(model.config.image_size) != int(image_size):
            raise ValueError(f"takeover: the checkpoint reads {model.config.image_size}-px images, the collection "
                             f"renders {image_size} (pass --image-size {model.config.image_size})")
        if model.config.action_expert.wrist_camera and not kwargs.get("wrist_camera"):
            raise ValueError("takeover: the checkpoint reads a wrist camera (action_expert.wrist_camera); the "
                             "collection must render it (pass --wrist-camera)")
        rng = np.random.default_rng([int(seed), 0x7A4E])
        steps = int(rng.integers(self.min_steps, self.max_steps + 1))
        return run_expert(task, variant, seed, image_size=image_size, prefix=PolicyPrefix(model, steps), **kwargs)


@dataclass
class PolicyPrefix:
    """The policy's part of a takeover episode (a ``sim.experts.Prefix``): at most ``max_steps`` env steps."""

    model: Any
    max_steps: int

    def __call__(self, env: Any, obs: dict, seed: int) -> tuple[dict, int]:
        from collabvla.policy.human import ScriptedHuman
        from collabvla.policy.policy import CollabPolicy

        policy = CollabPolicy(self.model, human=ScriptedHuman(env.unwrapped.hidden_script), seed=seed)
        policy.reset(obs["instruction"])
        return play_prefix(policy, env, obs, self.max_steps)


def play_prefix(policy: Any, env: Any, obs: dict, max_steps: int) -> tuple[dict, int]:
    """Run ``policy`` (``step(Observation)`` and ``execute_steps``, as ``CollabPolicy``) on ``env`` for at most
    ``max_steps`` steps; stop before an action that closes the gripper, and once an item is in the hand or a
    subgoal is done (then ``run_expert`` drops the episode: ``sim.experts.startable``). Returns the last
    observation and the steps taken."""
    from collabvla.eval.runner import _observation

    taken, ran = 0, None
    while taken < max_steps:
        res = policy.step(_observation(obs, None, ran))
        ran = 0
        for action in res.actions[: policy.execute_steps]:
            if taken >= max_steps or float(action[-1]) < CLOSING:
                return obs, taken
            obs, _, terminated, truncated, info = env.step(np.clip(action, -1.0, 1.0))
            taken, ran = taken + 1, ran + 1
            if terminated or truncated or info["subgoals_done"] > 0 or env.unwrapped.carried_object() is not None:
                return obs, taken
    return obs, taken
