"""``DataConfig``: how the training samples are made and mixed (read by ``mixture.stage_dataset``).

Its own module so that ``demos`` (for a type) and ``heldout`` name it without importing ``mixture``, which
imports them (``mixture`` re-exports it, so ``from collabvla.data.mixture import DataConfig`` still works).
"""

from __future__ import annotations

from dataclasses import dataclass

from collabvla.data import goals as G
from collabvla.data import reflection as R
from collabvla.data.norm_stats import MODES as NORM_MODES

STAGE2_SOURCES = ("context_reflection", "manipulation", "general")
GENERAL_SOURCES = ("scene_qa", "caption", "llava")
DEFAULT_REFLECTION_WEIGHTS = (
    ("real_ask", 1.0),
    ("ambiguity", 1.0),
    ("tip", 2.0),
    ("ambiguity_tip", 2.0),
    ("unambiguous", 0.5),
    ("shuffled", 0.75),
    ("irrelevant", 0.75),
    ("perturbed_action", 0.75),
    ("perturbed_goal", 0.75),
    ("real_failure", 0.75),
    ("repeated_failure", 1.0),
    ("repeated_failure_tip", 2.0),
    ("retry", 0.75),
)


@dataclass(frozen=True)
class DataConfig:
    """How the training samples are made and mixed (the paper gives no ratios; these are ours).

    goal_ratios: stage-1 (and stage-2 manipulation) goal kinds, (kind, weight) pairs.
    interleave_mention_prob: chance that each object mention of an interleaved goal becomes a crop.
    goal_image_final_prob: chance that a goal image is the episode's final frame (else a later subgoal's end).
    stage2_mix: (source, weight) of the stage-2 mixture; general_mix splits the "general" share.
    reflection_weights: (kind, weight) within the Context Reflection corpus, per ask label group.
    ask_fraction: the share of ask = 1 samples in the Context Reflection corpus (balanced: 0.5).
    stage2_scale: stage-2 samples per training frame.
    shuffle_min_gap: a shuffled [PAST] frame is at least this many steps *after* [NOW].
    backwards_gap: the steps the robot "moved back" in a perturbed-action sample.
    failure_tail: the last frames of a failed episode that get failure reflections.
    failure_window: the frames from a noticed failure's onset on (an injected "drop2") that get ``retry`` (after a
        subgoal's first failure) or ``repeated_failure`` and its tip partner (after its second) samples.
    heldout_fraction / heldout_min_episodes / heldout_samples: the held-out split (``splits``, ``heldout``).
    llava_files: LLaVA-style JSONL files for the general mixture (images relative to each file).
    dialogue_logs: the operator console's dialogue logs (``data.dialogue``): every sample of theirs joins stage 2
        once, on top of the mixture (``dialogue/ask``, ``dialogue/tip``).
    camera: the camera feature to read (None: the dataset's first).
    image_shift: random shift of the imitation rows' training frames, in pixels (``augment``; 0: off).
    action_frames: extra demo frames per stage-1 sample whose chunks train only the DiT through its conv observation
        memory, without the VLM (``CollabVLA._frames_loss``; 0: off; needs ``observation_encoder="conv"``).
    balance_families: draw every task family's frames equally often (stage-1 samples, the extra action frames,
        stage-2 manipulation samples) instead of in proportion to its frame count (``mixture.family_weights``).
    keypoint_scenes / keypoint_scene_frames: files of ``collabvla scene-frames`` (new scenes, the arm driven around
        the subgoal's item, keypoint labels from simulator state; ``scene_frames``) and how many of their frames
        each stage-1 sample adds to L_kp (0: off; needs ``action_frames`` and ``model.loss.keypoints``): the
        reader learns the item's place on scenes and arm poses the demos never show. They train only L_kp.
    proprio_normalization: the bounds the proprio is mapped to [-1, 1] with (``norm_stats.NormStats``):
        ``"min_max"`` (the default) or ``"quantile"`` (1st / 99th percentiles over every training frame, which
        a few drifting demos cannot stretch). Saved with the model, so inference reads the proprio the same way;
        a fine-tune (``--init``) keeps its checkpoint's. Actions always use min/max.
    proprio_keep: the proprio dimensions (indices) the policy reads; the others are withheld, normalised to 0
        (``NormStats.keep``; ``()``: all). E.g. ``(7, 8)``, the two fingers of both robots' 12-value proprio
        (7 arm joints, 2 fingers, the tool centre point's position): the arm's pose then reaches the policy only
        through its cameras. Saved with the model's statistics, so inference withholds the same ones; a
        fine-tune (``--init``) keeps its checkpoint's.
    """

    goal_ratios: tuple[tuple[str, float], ...] = (("text_goal", 0.4), ("goal_image", 0.3), ("interleaved", 0.3))
    interleave_mention_prob: float = 0.75
    goal_image_final_prob: float = 0.5
    stage2_mix: tuple[tuple[str, float], ...] = (("context_reflection", 0.5), ("manipulation", 0.3), ("general", 0.2))
    general_mix: tuple[tuple[str, float], ...] = (("scene_qa", 0.6), ("caption", 0.2), ("llava", 0.2))
    reflection_weights: tuple[tuple[str, float], ...] = DEFAULT_REFLECTION_WEIGHTS
    ask_fraction: float = 0.5
    stage2_scale: float = 1.0
    shuffle_min_gap: int = 8
    backwards_gap: int = 3
    failure_tail: int = 10
    failure_window: int = 5
    heldout_fraction: float = 0.1
    heldout_min_episodes: int = 1
    heldout_samples: int = 200
    llava_files: tuple[str, ...] = ()
    dialogue_logs: tuple[str, ...] = ()
    camera: str | None = None
    image_shift: int = 0
    action_frames: int = 0
    balance_families: bool = False
    proprio_normalization: str = "min_max"
    proprio_keep: tuple[int, ...] = ()
    keypoint_scenes: tuple[str, ...] = ()
    keypoint_scene_frames: int = 0

    def __post_init__(self) -> None:
        for name in ("goal_ratios", "stage2_mix", "general_mix", "reflection_weights"):
            pairs = getattr(self, name)
            if not all(isinstance(p, tuple | list) and len(p) == 2 and float(p[1]) >= 0 for p in pairs):
                raise ValueError(f"DataConfig.{name}: expected (name, non-negative weight) pairs, got {pairs!r}")
        checks = {
            "stage2_mix": STAGE2_SOURCES,
            "general_mix": GENERAL_SOURCES,
            "reflection_weights": tuple(R.KINDS),
            "goal_ratios": G.GOAL_KINDS,
        }
        for name, valid in checks.items():
            bad = [p[0] for p in getattr(self, name) if p[0] not in valid]
            if bad:
                raise ValueError(f"DataConfig.{name}: unknown names {bad}; valid: {valid}")
        for name in ("interleave_mention_prob", "goal_image_final_prob", "ask_fraction", "heldout_fraction"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"DataConfig.{name}: expected a value in [0, 1], got {getattr(self, name)}")
        for name in ("shuffle_min_gap", "backwards_gap", "failure_tail", "failure_window", "heldout_samples"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"DataConfig.{name}: expected a positive int, got {getattr(self, name)!r}")
        if self.stage2_scale <= 0:
            raise ValueError(f"DataConfig.stage2_scale: expected > 0, got {self.stage2_scale}")
        for name in ("image_shift", "action_frames", "keypoint_scene_frames"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 0:
                raise ValueError(f"DataConfig.{name}: expected an int >= 0, got {getattr(self, name)!r}")
        if self.keypoint_scene_frames and not self.keypoint_scenes:
            raise ValueError("DataConfig.keypoint_scene_frames: needs keypoint_scenes (`collabvla scene-frames` files)")
        if self.proprio_normalization not in NORM_MODES:
            raise ValueError(f"DataConfig.proprio_normalization: expected one of {NORM_MODES}, got "
                             f"{self.proprio_normalization!r}")
        if any(not isinstance(i, int) or i < 0 for i in self.proprio_keep) or len(set(self.proprio_keep)) < len(
            self.proprio_keep
        ):
            raise ValueError(f"DataConfig.proprio_keep: expected distinct indices >= 0, got {self.proprio_keep!r}")
        if self.heldout_min_episodes < 0:
            raise ValueError(f"DataConfig.heldout_min_episodes: expected >= 0, got {self.heldout_min_episodes}")
