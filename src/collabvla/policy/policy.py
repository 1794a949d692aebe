"""``CollabPolicy``: the reflect-ask/act loop users run on a robot or in simulation (paper Sec. 3.3, "Inference").

One ``step(Observation)`` per control step:

1. encode the ``[NOW]`` frame (the ``[PAST]`` frame's features are the previous step's ``[NOW]``, cached);
2. prefill the prompt and decode a short reflection, stopping at the first ``[ACT]`` token id;
3. the ask head reads the pooled reflection; if it asks and a human is there, the reflection (the question)
   goes to ``human.answer``; a reply is appended to the goal as ``<HumanTip>...</HumanTip>`` and a second pass
   runs from the prefill;
4. the K ``[ACT]`` queries are filled in one parallel forward, and the DiT samples the action chunk
   conditioned on them (cross-attention) and on the reflection embedding (FiLM).

All runtime state (past frame features, goal features, dialogue) lives here, never on the model.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from collabvla.data.norm_stats import NormStats
from collabvla.model.collabvla import CollabVLA
from collabvla.model.processor import check_image, check_vector
from collabvla.policy.types import Human, Observation, StepResult

MAX_REPLY_CHARS = 500


@dataclass
class _EpisodeState:
    instruction: str = ""
    goal_images: tuple[np.ndarray, ...] = ()
    goal_features: torch.Tensor | None = None
    past_features: torch.Tensor | None = None
    tips: list[str] = field(default_factory=list)
    step: int = 0


class CollabPolicy:
    """The runtime around a ``CollabVLA`` model; one instance per robot/client (thread-safe per instance)."""

    def __init__(self, model: CollabVLA, human: Human | None = None, seed: int = 0):
        self.model = model.eval()
        self.human = human
        self.seed = seed
        self._lock = threading.Lock()
        self._state = _EpisodeState()
        self._generator = torch.Generator().manual_seed(seed)

    # ------------------------------------------------------------------ episode
    def reset(self, instruction: str, goal_images: tuple[np.ndarray, ...] | list[np.ndarray] = ()) -> None:
        """Start an episode: clears the past frame, the dialogue and every cache."""
        if not isinstance(instruction, str) or (not instruction.strip() and not goal_images):
            raise ValueError("instruction: expected a non-empty string (or goal images)")
        goals = tuple(check_image(g, f"goal_images[{i}]") for i, g in enumerate(goal_images))
        with self._lock:
            self._state = _EpisodeState(instruction=instruction.strip(), goal_images=goals)
            self._generator = torch.Generator().manual_seed(self.seed)
            if goals:
                self._state.goal_features = self.model.encode_images(self.model.processor.pixels(list(goals)))

    def _validate(self, obs: Observation) -> None:
        cfg = self.model.config
        if not isinstance(obs, Observation):
            raise ValueError(f"obs: expected an Observation, got {type(obs).__name__}")
        check_image(obs.image, "image")
        check_vector(obs.proprio, "proprio", cfg.proprio_dim)
        for i, g in enumerate(obs.goal_images):
            check_image(g, f"goal_images[{i}]")
        if obs.human_tip is not None and not isinstance(obs.human_tip, str):
            raise ValueError(f"human_tip: expected a string or None, got {type(obs.human_tip).__name__}")

    # ------------------------------------------------------------------ one step
    @torch.no_grad()
    def step(self, obs: Observation) -> StepResult:
        self._validate(obs)
        with self._lock:
            return self._step(obs)

    def _step(self, obs: Observation) -> StepResult:
        m, p, st = self.model, self.model.processor, self._state
        if not st.instruction and not st.goal_images and not obs.goal_images:
            raise ValueError("instruction: call reset(instruction) before step()")
        timing: dict[str, float] = {}
        t0 = time.perf_counter()
        now = m.encode_images(p.pixels([obs.image]))
        past = st.past_features if st.past_features is not None else now
        goal_feats = st.goal_features
        goal_images = st.goal_images
        if obs.goal_images:
            goal_images = tuple(obs.goal_images)
            goal_feats = m.encode_images(p.pixels(list(goal_images)))
        feats = torch.cat([past, now] + ([goal_feats] if goal_feats is not None else []))
        proprio = torch.as_tensor(self._normalise_proprio(np.asarray(obs.proprio, np.float32)))
        if obs.human_tip:
            st.tips.append(_clean_reply(obs.human_tip))
        timing["encode"] = time.perf_counter() - t0

        def reflect_pass() -> tuple:
            t = time.perf_counter()
            tip = " ".join(st.tips) or None
            state = m.prefill(p.context_ids(st.instruction, len(goal_images), tip), feats, proprio)
            timing["prefill"] = timing.get("prefill", 0.0) + time.perf_counter() - t
            t = time.perf_counter()
            refl = m.decode_reflection(state)
            timing["reflect"] = timing.get("reflect", 0.0) + time.perf_counter() - t
            return state, refl

        state, refl = reflect_pass()
        prob = m.ask_probability(refl.pooled)
        asked, question, reply = False, None, None
        if m.config.use_ask and prob >= m.config.ask_threshold:
            asked, question = True, refl.text or "I am not sure what to do. Can you help?"
            if self.human is not None:
                t = time.perf_counter()
                answer = self.human.answer(question, obs.image)
                timing["human"] = time.perf_counter() - t
                reply = _clean_reply(answer) if answer else None
                if reply:
                    st.tips.append(reply)
                    state, refl = reflect_pass()  # the second pass, with the tip in the goal
        t = time.perf_counter()
        latent = m.act_latents(state)
        timing["act"] = time.perf_counter() - t
        t = time.perf_counter()
        actions = m.sample_actions(latent, refl.pooled, generator=self._generator)
        timing["dit"] = time.perf_counter() - t
        st.past_features = now
        st.step += 1
        timing["total"] = time.perf_counter() - t0
        return StepResult(
            actions=self._unnormalise(actions.float().cpu().numpy()),
            reflection=refl.text,
            asked=asked,
            question=question,
            human_reply=reply,
            ask_probability=prob,
            timing=timing,
        )

    def _stats(self, key: str) -> NormStats | None:
        stats = (self.model.norm_stats or {}).get(key)
        return NormStats.from_dict(stats) if stats else None

    def _normalise_proprio(self, proprio: np.ndarray) -> np.ndarray:
        """Robot units -> [-1, 1] with the checkpoint's statistics (unchanged when it has none)."""
        stats = self._stats("proprio")
        return stats.normalize(proprio) if stats else proprio

    def _unnormalise(self, actions: np.ndarray) -> np.ndarray:
        """[-1, 1] -> robot units with the checkpoint's statistics (unchanged when it has none)."""
        stats = self._stats("action")
        return stats.unnormalize(actions) if stats else actions


def _clean_reply(text: str) -> str:
    """A human reply as it goes into the prompt: one line, bounded length."""
    return " ".join(str(text).split())[:MAX_REPLY_CHARS]
