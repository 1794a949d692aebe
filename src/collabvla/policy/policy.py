"""``CollabPolicy``: the reflect-ask/act loop users run on a robot or in simulation (paper Sec. 3.3, "Inference").

One ``step(Observation)`` per control step:

1. encode the ``[NOW]`` frame; the ``[PAST]`` features are the previous step's ``[NOW]`` (cached);
2. prefill the prompt and decode a short reflection, stopping at the first ``[ACT]`` token id;
3. the ask head reads the pooled reflection; it asks when ``p(ask) >= ask_threshold`` (``PolicyConfig.ask_threshold``,
   else the checkpoint's calibrated one, else the config's; ``collabvla.calibration``); if a human is there, the
   reflection (the question) goes to ``human.answer``; the reply is appended to the goal as
   ``<HumanTip>...</HumanTip>`` (a visual cue becomes one more goal image) and a second pass runs. A stage-1
   checkpoint asks only when given a threshold: stage 1 does not train L_ask (eq. 8), and its untrained head
   asked at almost every step, each answer piling up in the goal (``asks``);
4. the K ``[ACT]`` queries are filled in one parallel forward, and the DiT samples the action chunk conditioned
   on them (cross-attention) and on the reflection embedding (FiLM);
5. the similarity-weighted ensemble (eq. 9) blends the chunk with cached predictions of the same timesteps.

Between re-reflections (``PolicyConfig.reflect_every``) the cached reflection is reused: one forward over the
prompt, the cached reflection tokens and the ``[ACT]`` queries refreshes the latent action tokens from the new
frame. Every latency feature can be switched off in ``PolicyConfig`` to measure it. All runtime state (caches,
ensemble buffer, dialogue) lives here, never on the model; one lock makes a policy safe to share between
threads (one policy per robot or client).
"""

from __future__ import annotations

import threading
import time
import warnings
from dataclasses import dataclass, field

import numpy as np
import torch

from collabvla.calibration import may_ask, resolve_ask_threshold
from collabvla.data.norm_stats import NormStats
from collabvla.model.collabvla import CollabVLA
from collabvla.model.processor import check_image, check_vector
from collabvla.policy.config import PolicyConfig, resolve_execute_steps
from collabvla.policy.ensemble import ActionEnsemble
from collabvla.policy.human import CUE_ONLY_TIP, HumanReply
from collabvla.policy.rtc import ActionQueue, rtc_weights
from collabvla.policy.types import Human, Observation, StepResult

MAX_REPLY_CHARS = 300
FALLBACK_QUESTION = "I am not sure what to do next. Can you help?"


@dataclass
class _EpisodeState:
    """Everything a policy remembers within one episode."""

    instruction: str = ""
    goal_images: list[np.ndarray] = field(default_factory=list)
    goal_features: torch.Tensor | None = None
    past_image: np.ndarray | None = None
    past_features: torch.Tensor | None = None
    first_pixels: torch.Tensor | None = None  # the episode's first frame (action_expert.first_frame reads it)
    tips: list[str] = field(default_factory=list)
    reflection_ids: list[int] | None = None  # the cached reflection
    reflection_text: str = ""
    latent: torch.Tensor | None = None  # cached [ACT] states
    pooled: torch.Tensor | None = None  # cached reflection embedding
    step: int = 0
    time: int = 0  # env steps elapsed (for the ensemble)
    num_asks: int = 0
    num_reflections: int = 0


class CollabPolicy:
    """The runtime around a ``CollabVLA`` model."""

    def __init__(self, model: CollabVLA, human: Human | None = None, config: PolicyConfig | None = None, seed: int = 0):
        self.model = model.eval()
        self.human = human
        self.config = config or PolicyConfig()
        self.seed = seed
        self._lock = threading.Lock()
        self._state = _EpisodeState()
        self._ensemble = ActionEnsemble(self.config.ensemble_window, self.config.ensemble_alpha)
        self._generator = torch.Generator().manual_seed(seed)
        self._action_stats = self._stats("action")
        self._proprio_stats = self._stats("proprio")
        self.ask_threshold, self.ask_threshold_source = resolve_ask_threshold(
            model.config.ask_threshold, model.ask_calibration, self.config.ask_threshold
        )
        self.asks = may_ask(model.config.use_ask, model.ask_head_trained, self.config.ask_threshold is not None)
        # the env steps between two calls: the ensemble's clock, and the [PAST] gap the model was trained on
        self.execute_steps = resolve_execute_steps(model.config, self.config.execute_steps)
        self._queue = ActionQueue(self)  # select_action's chunks (policy/rtc.py)
        self._gap_warned = False

    # ------------------------------------------------------------------ episode
    def reset(self, instruction: str, goal_images: tuple[np.ndarray, ...] | list[np.ndarray] = ()) -> None:
        """Start an episode: clears the past frame, the dialogue, the ensemble and every cache."""
        if not isinstance(instruction, str) or (not instruction.strip() and not goal_images):
            raise ValueError("instruction: expected a non-empty string (or goal images)")
        goals = [check_image(g, f"goal_images[{i}]") for i, g in enumerate(goal_images)]
        self._queue.reset()  # waits for a chunk still being computed (outside the lock: that thread takes it)
        with self._lock:
            self._state = _EpisodeState(instruction=instruction.strip(), goal_images=goals)
            self._ensemble.reset()
            self._generator = torch.Generator().manual_seed(self.seed)
            if goals:
                self._state.goal_features = self._encode(goals)

    def close(self) -> None:
        """Wait for a chunk still being computed in the background (``async_chunks``); the policy stays usable."""
        self._queue.close()

    @property
    def stats(self) -> dict[str, int]:
        """Counts of the current episode: steps, asks, reflections decoded, and (``select_action``) control steps
        and stalls (steps that waited for a chunk)."""
        st = self._state
        return {"steps": st.step, "asks": st.num_asks, "reflections": st.num_reflections,
                "control_steps": self._queue.clock, "stalls": self._queue.stalls}

    @property
    def delay_estimate(self) -> int:
        """The measured inference delay in control steps (``select_action`` with ``async_chunks``)."""
        return self._queue.delay_estimate

    @property
    def last_result(self) -> StepResult | None:
        """The ``StepResult`` of the chunk ``select_action`` hands out from (reflection, asks, timing)."""
        return self._queue.last_result

    # ------------------------------------------------------------------ one action, one chunk, one step
    def select_action(self, obs: Observation) -> np.ndarray:
        """The action to execute now (robot units, (action_dim,)): one call per control step; the policy counts
        the actions that ran and computes chunks as ``PolicyConfig.async_chunks`` says (``policy.rtc``)."""
        self._validate(obs)
        return self._queue.next(obs)

    def predict_action_chunk(self, obs: Observation) -> np.ndarray:
        """The action chunk (chunk_size, action_dim) for ``obs`` (``step(obs).actions``)."""
        return self.step(obs).actions

    @torch.no_grad()
    def step(self, obs: Observation, *, committed: np.ndarray | None = None, frozen: int = 0) -> StepResult:
        """One reflect-ask/act step. ``committed`` (n, action_dim), robot units: the previous chunk's actions that
        have not run yet, aligned with the new chunk's steps, to inpaint (real-time chunking, ``policy.rtc``): the
        first ``frozen`` are reproduced exactly, the rest pull the new chunk with decaying weights."""
        self._validate(obs)
        prefix = self._prefix(committed, frozen)
        with self._lock:
            return self._step(obs, prefix)

    def _prefix(
        self, committed: np.ndarray | None, frozen: int
    ) -> tuple[torch.Tensor, np.ndarray, np.ndarray] | None:
        """(normalised target, its RTC weights, the frozen rows in robot units) of ``step``'s committed actions."""
        if committed is None:
            if frozen:
                raise ValueError("frozen: needs the committed actions")
            return None
        a = np.asarray(committed, dtype=np.float32)
        k, dim = self.model.config.chunk_size, self.model.config.action_dim
        if a.ndim != 2 or a.shape[1] != dim or not 1 <= a.shape[0] or not np.isfinite(a).all():
            raise ValueError(f"committed: expected finite (n, {dim}) actions, got shape {a.shape}")
        a = a[:k]
        if not 0 <= frozen <= a.shape[0]:
            raise ValueError(f"frozen: expected 0..{a.shape[0]} (the committed rows), got {frozen}")
        normalised = self._action_stats.normalize(a) if self._action_stats else a
        return torch.as_tensor(np.clip(normalised, -1.0, 1.0)), rtc_weights(frozen, a.shape[0]), a[:frozen]

    def _step(self, obs: Observation, prefix: tuple[torch.Tensor, np.ndarray, np.ndarray] | None = None) -> StepResult:
        st, cfg = self._state, self.config
        if not st.instruction and not st.goal_images and not obs.goal_images:
            raise ValueError("instruction: call reset(instruction) before step()")
        if st.step > 0:  # the clock: how many actions of the last chunk ran before this frame
            executed = self.execute_steps if obs.executed_actions is None else obs.executed_actions
            self._check_gap(executed)
            st.time += executed
        timing: dict[str, float] = {}
        t0 = time.perf_counter()
        pixels = self.model.processor.pixels([obs.image])
        now, now_patches = self.model.encode_images(pixels, with_patches=True)
        if st.first_pixels is None:
            st.first_pixels = pixels
        wrist = None if obs.wrist_image is None else self.model.processor.pixels([obs.wrist_image])
        observation = self.model.observation_input(pixels, now_patches, st.first_pixels, wrist)
        if st.past_features is None:
            past = now
        elif cfg.cache_past_frame:
            past = st.past_features
        else:
            past = self._encode([st.past_image])
        for g in obs.goal_images:
            self._add_goal_image(g)
        if obs.human_tip:
            st.tips.append(_clean_reply(obs.human_tip))
        proprio = torch.as_tensor(self._normalise_proprio(np.asarray(obs.proprio, np.float32)))
        timing["encode"] = time.perf_counter() - t0

        reflect = st.reflection_ids is None or st.step % cfg.reflect_every == 0 or bool(obs.human_tip)
        asked, question, reply, prob = False, None, None, 0.0
        if reflect:
            state, refl = self._reflect(past, now, proprio, timing)
            prob = self.model.ask_probability(refl.pooled)
            if self.asks and prob >= self.ask_threshold:
                asked, question = True, refl.text or FALLBACK_QUESTION
                st.num_asks += 1
                reply = self._ask(question, obs.image, timing)
                if reply is not None:
                    state, refl = self._reflect(past, now, proprio, timing)  # the second pass
            latent = None
            if not self.model.emits_action_tokens:
                t = time.perf_counter()
                latent = self.model.act_latents(state, parallel=cfg.parallel_act)
                timing["act"] = time.perf_counter() - t
            st.reflection_ids, st.reflection_text, st.pooled, st.latent = refl.token_ids, refl.text, refl.pooled, latent
        elif self.model.emits_action_tokens:  # the cached reflection, prefilled after the new frame's prompt
            t = time.perf_counter()
            state = self.model.prefill_reflection(
                self._context_ids(), st.reflection_ids, self._features(past, now), proprio, cfg.merge_experts,
                cfg.fused_decode,
            )
            timing["prefill"] = time.perf_counter() - t
        elif cfg.refresh_act_states:
            t = time.perf_counter()
            st.pooled, st.latent = self.model.forward_with_reflection(
                self._context_ids(), st.reflection_ids, self._features(past, now), proprio, cfg.merge_experts
            )
            timing["act"] = time.perf_counter() - t
        t = time.perf_counter()
        if self.model.emits_action_tokens:  # OpenVLA's head: action tokens one at a time; committed rows forced
            forced = None if prefix is None or not len(prefix[2]) else prefix[0][: len(prefix[2])]
            actions = self.model.decode_action_tokens(state, forced)
        else:
            actions = self.model.sample_actions(
                st.latent, st.pooled, self._generator, cfg.diffusion_steps,
                None if observation is None else observation[0], proprio, noise_scale=cfg.noise_scale,
                goal_text=self.model.processor.reader_text(st.instruction, " ".join(st.tips) or None,
                                                           st.reflection_text),
                prefix=None if prefix is None else prefix[0], prefix_weights=None if prefix is None else prefix[1],
            )
        actions = actions.float().cpu().numpy()
        timing["dit" if not self.model.emits_action_tokens else "act"] = time.perf_counter() - t
        t = time.perf_counter()
        if cfg.ensemble and cfg.async_chunks == "off":  # async chunks are joined by RTC, not blended
            actions = self._ensemble(actions, st.time)
        timing["ensemble"] = time.perf_counter() - t
        st.past_features, st.past_image = now, obs.image
        st.step += 1
        timing["total"] = time.perf_counter() - t0
        actions = self._unnormalise(actions)
        if prefix is not None:  # the committed rows as given, bit for bit (the sampler matched them in [-1, 1])
            actions[: len(prefix[2])] = prefix[2]
        return StepResult(
            actions=actions,
            reflection=st.reflection_text,
            asked=asked,
            question=question,
            human_reply=reply,
            ask_probability=prob,
            timing=timing,
        )

    # ------------------------------------------------------------------ pieces
    def _encode(
        self, images: list[np.ndarray], with_patches: bool = False
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        return self.model.encode_images(self.model.processor.pixels(images), with_patches=with_patches)

    def _features(self, past: torch.Tensor, now: torch.Tensor) -> torch.Tensor:
        goals = self._state.goal_features
        return torch.cat([past, now] + ([goals] if goals is not None else []))

    def _context_ids(self) -> list[int]:
        st = self._state
        return self.model.processor.context_ids(st.instruction, len(st.goal_images), " ".join(st.tips) or None)

    def _reflect(self, past, now, proprio, timing):
        t = time.perf_counter()
        state = self.model.prefill(
            self._context_ids(),
            self._features(past, now),
            proprio,
            use_cache=self.config.use_kv_cache,
            merge_experts=self.config.merge_experts,
            fuse=self.config.fused_decode,
        )
        timing["prefill"] = timing.get("prefill", 0.0) + time.perf_counter() - t
        t = time.perf_counter()
        refl = self.model.decode_reflection(state)
        timing["reflect"] = timing.get("reflect", 0.0) + time.perf_counter() - t
        self._state.num_reflections += 1
        return state, refl

    def _ask(self, question: str, image: np.ndarray, timing: dict[str, float]) -> str | None:
        """Ask the human; a usable reply becomes a tip (and a cue a goal image). Returns the reply text."""
        if self.human is None:
            return None
        t = time.perf_counter()
        answer = self.human.answer(question, image)
        timing["human"] = time.perf_counter() - t
        if isinstance(answer, HumanReply):
            cue = answer.draw(image)
            if cue is not None:
                self._add_goal_image(cue)
            text = _clean_reply(answer.text)
            if not text and cue is None:
                return None
            text = text or CUE_ONLY_TIP
        else:
            text = _clean_reply(answer) if answer else ""
            if not text:
                return None
        self._state.tips.append(text)
        return text

    def _add_goal_image(self, image: np.ndarray) -> None:
        st = self._state
        st.goal_images.append(image)
        feats = self._encode([image])
        st.goal_features = feats if st.goal_features is None else torch.cat([st.goal_features, feats])

    def _check_gap(self, executed: int) -> None:
        """Warn once when the [PAST] frame is not as far back as in the checkpoint's training samples."""
        trained = self.model.config.execute_steps
        if executed != trained and not self._gap_warned and self.config.async_chunks == "off":
            self._gap_warned = True
            warnings.warn(
                f"{executed} actions ran between two steps, but this checkpoint was trained with [PAST] {trained} "
                f"env steps before [NOW] (config.execute_steps={trained}): its [PAST] frame now means something "
                "else (select_action keeps the two equal)",
                stacklevel=3,
            )

    def _validate(self, obs: Observation) -> None:
        if not isinstance(obs, Observation):
            raise ValueError(f"obs: expected an Observation, got {type(obs).__name__}")
        n = obs.executed_actions
        if n is not None and (isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 0):
            raise ValueError(f"executed_actions: expected an int >= 0 or None, got {n!r}")
        check_image(obs.image, "image")
        if obs.wrist_image is not None:
            check_image(obs.wrist_image, "wrist_image")
        elif self.model.config.action_expert.wrist_camera:
            raise ValueError("wrist_image: this model reads a wrist camera (action_expert.wrist_camera); give "
                             "Observation(wrist_image=...) the gripper camera's frame")
        check_vector(obs.proprio, "proprio", self.model.config.proprio_dim)
        for i, g in enumerate(obs.goal_images):
            check_image(g, f"goal_images[{i}]")
        if obs.human_tip is not None and not isinstance(obs.human_tip, str):
            raise ValueError(f"human_tip: expected a string or None, got {type(obs.human_tip).__name__}")

    def _stats(self, key: str) -> NormStats | None:
        stats = (self.model.norm_stats or {}).get(key)
        return NormStats.from_dict(stats) if stats else None

    def _normalise_proprio(self, proprio: np.ndarray) -> np.ndarray:
        """Robot units -> [-1, 1] with the checkpoint's statistics (unchanged when it has none)."""
        return self._proprio_stats.normalize(proprio) if self._proprio_stats else proprio

    def _unnormalise(self, actions: np.ndarray) -> np.ndarray:
        """[-1, 1] -> robot units with the checkpoint's statistics (unchanged when it has none)."""
        return self._action_stats.unnormalize(actions) if self._action_stats else actions


def _clean_reply(text: object) -> str:
    """A human reply as it goes into the prompt: one line, bounded length."""
    return " ".join(str(text).split())[:MAX_REPLY_CHARS]
