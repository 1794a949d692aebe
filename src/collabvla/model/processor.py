"""``CollabProcessor``: images and text to the token sequence of paper Sec. 3.3, and batches of them.

The stock InternVL processor needs torchvision, so this one is ours: transformers' PIL image processor for
pixels, and a small sequence builder for the paper's layout (see ``collabvla.prompts``)::

    [PAST] <img> IMG_CONTEXT x T </img> [NOW] <img> ... </img> Goal: text (with interleaved goal images)
    <HumanTip> tip </HumanTip> <proprio> Reflect: <reflection tokens> [ACT] x K

Every image slot holds ``tokens_per_image`` placeholders that the model fills with projected vision features;
``<proprio>`` is filled by the proprio MLP and the K ``[ACT]`` slots by learnable queries. Text written by
people (goal, tip) is tokenised with special tokens split, so a tip cannot inject ``[ACT]`` or ``<HumanTip>``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
from transformers import PreTrainedTokenizerBase
from transformers.models.got_ocr2.image_processing_pil_got_ocr2 import GotOcr2ImageProcessorPil

from collabvla import prompts
from collabvla.config import CollabVLAConfig
from collabvla.errors import InputError

IGNORE_INDEX = -100
MAX_TIP_TOKENS = 64


class ActionFrames(NamedTuple):
    """A stage-1 sample's extra demo frames for the DiT alone (``DataConfig.action_frames``, M of them), collated
    into the batch keys in brackets; a part the config does not read is None."""

    images: np.ndarray  # (M, S, S, 3) uint8 [frame_pixels]
    proprio: np.ndarray  # (M, P) normalised [frame_proprio]
    chunks: np.ndarray  # (M, k, A) action chunks [frame_actions]
    keypoints: np.ndarray | None = None  # (M, 2, 3) L_kp targets of the [NOW] reader [frame_keypoints]
    goals: np.ndarray | None = None  # (M,) str: what the goal reader reads [frame_goal_ids, frame_goal_mask]
    firsts: np.ndarray | None = None  # (M, S, S, 3): their episodes' first frames [frame_first_pixels]
    wrists: np.ndarray | None = None  # (M, S, S, 3): their wrist camera frames [frame_wrist_pixels]
    wrist_keypoints: np.ndarray | None = None  # (M, 2, 3): L_kp targets in the wrist frames [frame_wrist_keypoints]


@dataclass
class Sample:
    """One training or inference example: the inputs of eq. 1 and, for training, its targets."""

    image: np.ndarray  # o^t, (H, W, 3) uint8
    proprio: np.ndarray  # p^t, (proprio_dim,), normalised
    goal_text: str  # may contain GOAL_IMAGE_MARK where goal images sit
    past_image: np.ndarray | None = None  # o^{t-1}; None on an episode's first step (o^t is used)
    # o^0, the episode's first frame, which a reader of it reads (action_expert.first_frame); None: o^t is it
    first_image: np.ndarray | None = None
    # the same step's wrist camera frame, which a reader of it reads (action_expert.wrist_camera)
    wrist_image: np.ndarray | None = None
    goal_images: tuple[np.ndarray, ...] = ()
    human_tip: str | None = None
    reflection: str = ""  # target plan / reflection text (training)
    actions: np.ndarray | None = None  # (chunk_size, action_dim), normalised to [-1, 1] (training)
    ask: float | None = None  # ask label y in {0, 1} (training)
    imitate: bool = True  # whether L_diff may train on ``actions`` (stage 2: only its manipulation rows)
    # stage 0: the [NOW] frame's objects, (M, 5) rows [cx, cy, w, h, class] (centre and size as fractions of the
    # image, class a LocalisationHead slot), read from simulator state
    objects: np.ndarray | None = None
    # stage 1 with DataConfig.action_frames: extra demo frames for the DiT alone (``ActionFrames``; a plain tuple
    # of its first parts is read as one)
    action_frames: ActionFrames | tuple[np.ndarray | None, ...] | None = None
    # stage 1 with DataConfig.keypoint_scene_frames: frames of new scenes for L_kp alone, (images (M, S, S, 3)
    # uint8, keypoint targets (M, 2, 3), goal-reader texts (M,) str); collated into scene_pixels / scene_keypoints
    # [/ scene_goal_ids, _mask]
    keypoint_frames: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None


def check_image(image: object, field: str, image_size: int | None = None) -> np.ndarray:
    """An (H, W, 3) uint8 array, or an ``InputError`` naming ``field``."""
    if not isinstance(image, np.ndarray):
        raise InputError(f"{field}: expected a numpy array (H, W, 3) uint8, got {type(image).__name__}")
    if image.ndim != 3 or image.shape[2] != 3 or image.shape[0] < 8 or image.shape[1] < 8:
        raise InputError(f"{field}: expected shape (H, W, 3) with H, W >= 8, got {image.shape}")
    if image.dtype != np.uint8:
        raise InputError(f"{field}: expected dtype uint8, got {image.dtype}")
    return image


def check_vector(value: object, field: str, size: int) -> np.ndarray:
    """A finite float vector of ``size`` entries, or an ``InputError`` naming ``field``."""
    try:
        array = np.asarray(value, dtype=np.float32)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{field}: expected a float vector of size {size}: {exc}") from None
    if array.ndim != 1 or array.shape[0] != size:
        raise InputError(f"{field}: expected shape ({size},), got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise InputError(f"{field}: contains NaN or inf")
    return array


class CollabProcessor:
    """Turns ``Sample``s into model batches; holds the tokenizer and the image processor."""

    def __init__(self, config: CollabVLAConfig, tokenizer: PreTrainedTokenizerBase, tokens_per_image: int):
        self.config = config
        self.tokenizer = tokenizer
        self.tokens_per_image = tokens_per_image
        size = config.image_size
        self.image_processor = GotOcr2ImageProcessorPil(
            size={"height": size, "width": size},
            crop_to_patches=False,
            image_mean=list(config.backbone.image_mean),
            image_std=list(config.backbone.image_std),
        )
        ids = {t: tokenizer.convert_tokens_to_ids(t) for t in prompts.SPECIAL_TOKENS}
        self.token_ids = ids
        self.act_id = ids[prompts.ACT]
        self.image_token_id = ids[prompts.IMG_CONTEXT]
        self.proprio_id = ids[prompts.PROPRIO]
        self.pad_id = tokenizer.pad_token_id
        # the token head (config.action_head="tokens"): the bins' token ids, contiguous, and the slots per chunk
        self.action_token_count = 0
        if config.action_head == "tokens":
            from collabvla.model.action_tokens import action_token_names

            bin_ids = tokenizer.convert_tokens_to_ids(action_token_names(config.action_bins))
            if bin_ids != list(range(bin_ids[0], bin_ids[0] + config.action_bins)):
                raise InputError("tokenizer: the action tokens are not contiguous ids")
            self.first_action_token_id = bin_ids[0]
            self.action_token_count = config.chunk_size * config.action_dim

    # ------------------------------------------------------------------ pixels
    def pixels(self, images: Sequence[np.ndarray]) -> torch.Tensor:
        """(N, 3, S, S) normalised pixels for the vision tower."""
        if not images:
            return torch.zeros(0, 3, self.config.image_size, self.config.image_size)
        out = self.image_processor(images=list(images), return_tensors="pt")
        return out["pixel_values"]

    # ------------------------------------------------------------------ text
    def _text(self, text: str, user: bool = False) -> list[int]:
        return (
            self.tokenizer.encode(text, add_special_tokens=False, split_special_tokens=user) if text else []
        )

    def _image_slot(self) -> list[int]:
        t = self.token_ids
        return [t[prompts.IMG_START]] + [self.image_token_id] * self.tokens_per_image + [t[prompts.IMG_END]]

    def context_ids(self, goal_text: str, num_goal_images: int, human_tip: str | None = None) -> list[int]:
        """The prompt part of the sequence, up to and including the reflection prefix."""
        p, t = self.config.prompt, self.token_ids
        marks = goal_text.count(prompts.GOAL_IMAGE_MARK)
        if marks > num_goal_images:
            raise InputError(
                f"goal_text: has {marks} {prompts.GOAL_IMAGE_MARK} marks but only {num_goal_images} goal images"
            )
        ids = self._text(p.system) + self._text(p.chat_user_start)
        ids += [t[prompts.PAST]] + self._image_slot() + [t[prompts.NOW]] + self._image_slot()
        ids += self._text(p.goal_prefix)
        pieces = goal_text.split(prompts.GOAL_IMAGE_MARK)
        for i, piece in enumerate(pieces):
            ids += self._text(piece, user=True)
            if i < len(pieces) - 1:
                ids += self._image_slot()
        for _ in range(num_goal_images - marks):
            ids += self._image_slot()
        if human_tip:
            tip = self._text(human_tip, user=True)[:MAX_TIP_TOKENS]
            ids += [t[prompts.TIP_START]] + tip + [t[prompts.TIP_END]]
        ids += [self.proprio_id]
        ids += self._text(p.chat_assistant_start) + self._text(p.reflection_prefix)
        return ids

    def reader_text(self, goal_text: str, human_tip: str | None, reflection: str | None) -> str:
        """What the goal reader reads at a step (``prompts.reader_goal``): the goal and the tips, and the step's
        ``reflection`` first when the config says so (``action_expert.goal_reader_reflection``)."""
        read = reflection if self.config.action_expert.goal_reader_reflection else None
        return prompts.reader_goal(goal_text, human_tip, read)

    def reader_goal_ids(self, texts: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """Token ids (B, L) and mask (B, L) of the goal reader's texts (``prompts.reader_goal``), right-padded,
        each cut to ``prompts.MAX_READER_GOAL_TOKENS``."""
        rows = [self._text(t, user=True)[: prompts.MAX_READER_GOAL_TOKENS] for t in texts]
        length = max([1, *(len(r) for r in rows)])
        ids = torch.full((len(rows), length), self.pad_id, dtype=torch.long)
        mask = torch.zeros(len(rows), length, dtype=torch.bool)
        for b, r in enumerate(rows):
            ids[b, : len(r)] = torch.tensor(r, dtype=torch.long)
            mask[b, : len(r)] = True
        return ids, mask

    def reflection_ids(self, reflection: str) -> list[int]:
        """Target reflection tokens, truncated to ``max_reflection_tokens``."""
        return self._text(reflection, user=True)[: self.config.max_reflection_tokens]

    def _action_slots(self, rows: list[list[int]]) -> torch.Tensor:
        """(B, L) the positions of each row's action tokens: the last ``action_token_count`` of the row."""
        length = max(len(r) for r in rows)
        slots = torch.zeros(len(rows), length, dtype=torch.bool)
        for b, r in enumerate(rows):
            slots[b, len(r) - self.action_token_count : len(r)] = True
        return slots

    def decode(self, ids: Sequence[int]) -> str:
        return self.tokenizer.decode(list(ids), skip_special_tokens=True).strip()

    # ------------------------------------------------------------------ samples and batches
    def validate(self, sample: Sample, where: str = "sample") -> None:
        check_image(sample.image, f"{where}.image")
        if sample.past_image is not None:
            check_image(sample.past_image, f"{where}.past_image")
        if sample.first_image is not None:
            check_image(sample.first_image, f"{where}.first_image")
        if sample.wrist_image is not None:
            check_image(sample.wrist_image, f"{where}.wrist_image")
        for i, g in enumerate(sample.goal_images):
            check_image(g, f"{where}.goal_images[{i}]")
        check_vector(sample.proprio, f"{where}.proprio", self.config.proprio_dim)
        if not (sample.goal_text or "").strip() and not sample.goal_images:
            raise InputError(f"{where}.goal_text: the goal is empty (give an instruction or goal images)")
        if sample.actions is not None:
            a = np.asarray(sample.actions)
            want = (self.config.chunk_size, self.config.action_dim)
            if a.shape != want:
                raise InputError(f"{where}.actions: expected shape {want}, got {a.shape}")
            if not np.all(np.isfinite(a)):
                raise InputError(f"{where}.actions: contains NaN or inf")

    def collate(self, samples: Sequence[Sample]) -> dict[str, torch.Tensor]:
        """A padded batch (right padding) that ``CollabVLA.forward`` consumes.

        Keys: ``input_ids``, ``attention_mask``, ``labels`` (reflection tokens and the first ``[ACT]``, which
        teaches the model where to stop), ``context_mask`` (the prompt tokens the expert gate pools over),
        ``pixel_values`` (all images in order of appearance), ``proprio``, with a goal reader
        (``action_expert.goal_reader``) ``goal_ids`` / ``goal_mask`` (what it reads, ``reader_goal_ids``), with a
        reader of the first frame (``action_expert.first_frame``) ``first_pixels`` (B, 3, S, S), with a wrist
        camera (``action_expert.wrist_camera``) ``wrist_pixels`` (B, 3, S, S), and when
        every sample has them, ``actions`` and ``ask_label``,
        ``objects`` (B, M, 5) with ``objects_mask`` (B, M) (stage 0), and the extra action frames' ``frame_*``.
        """
        if not samples:
            raise InputError("batch: no samples")
        # after [ACT]: the K queries (DiT, flow) or the chunk's action-token slots, filled by the model (tokens)
        k = self.action_token_count + 1 if self.action_token_count else self.config.num_act_queries
        rows, labels, context_lens, images = [], [], [], []
        for i, s in enumerate(samples):
            self.validate(s, f"samples[{i}]")
            ctx = self.context_ids(s.goal_text, len(s.goal_images), s.human_tip)
            refl = self.reflection_ids(s.reflection)
            ids = ctx + refl + [self.act_id] * k
            lab = [IGNORE_INDEX] * len(ctx) + refl + [self.act_id] + [IGNORE_INDEX] * (k - 1)
            rows.append(ids)
            labels.append(lab)
            context_lens.append(len(ctx))
            images += [s.past_image if s.past_image is not None else s.image, s.image, *s.goal_images]
        length = max(len(r) for r in rows)
        batch = len(rows)
        input_ids = torch.full((batch, length), self.pad_id, dtype=torch.long)
        label_t = torch.full((batch, length), IGNORE_INDEX, dtype=torch.long)
        attention = torch.zeros(batch, length, dtype=torch.long)
        context = torch.zeros(batch, length, dtype=torch.bool)
        for b, (ids, lab, n_ctx) in enumerate(zip(rows, labels, context_lens, strict=True)):
            input_ids[b, : len(ids)] = torch.tensor(ids)
            label_t[b, : len(lab)] = torch.tensor(lab)
            attention[b, : len(ids)] = 1
            context[b, :n_ctx] = True
        out = {
            "input_ids": input_ids,
            "attention_mask": attention,
            "labels": label_t,
            "context_mask": context,
            **({"action_slots": self._action_slots(rows)} if self.action_token_count else {}),
            "pixel_values": self.pixels(images),
            "proprio": torch.as_tensor(np.stack([np.asarray(s.proprio, np.float32) for s in samples])),
        }
        if self.config.action_expert.first_frame:
            out["first_pixels"] = self.pixels([s.first_image if s.first_image is not None else s.image
                                               for s in samples])
        if self.config.action_expert.wrist_camera:  # a sample without one (no demo: dialogue, LLaVA; never
            # imitated) reads a black frame
            out["wrist_pixels"] = self.pixels([s.wrist_image if s.wrist_image is not None else np.zeros_like(s.image)
                                               for s in samples])
        reads_goal = self.config.action_expert.goal_reader
        if reads_goal:
            out["goal_ids"], out["goal_mask"] = self.reader_goal_ids(
                [self.reader_text(s.goal_text, s.human_tip, s.reflection) for s in samples])
        if all(s.actions is not None for s in samples):
            out["actions"] = torch.as_tensor(np.stack([np.asarray(s.actions, np.float32) for s in samples]))
            out["action_mask"] = torch.tensor([bool(s.imitate) for s in samples])
        if all(s.ask is not None for s in samples):
            out["ask_label"] = torch.tensor([float(s.ask) for s in samples])
        if all(s.action_frames is not None for s in samples):
            frames = [ActionFrames(*s.action_frames) for s in samples]
            parts = ActionFrames(*(None if any(p is None for p in part) else np.concatenate(part)
                                   for part in zip(*frames, strict=True)))
            out["frame_pixels"] = self.pixels(list(parts.images))
            out["frame_proprio"] = torch.as_tensor(parts.proprio)
            out["frame_actions"] = torch.as_tensor(parts.chunks)
            if parts.keypoints is not None:
                out["frame_keypoints"] = torch.as_tensor(parts.keypoints)
            if parts.goals is not None and reads_goal:
                out["frame_goal_ids"], out["frame_goal_mask"] = self.reader_goal_ids([str(t) for t in parts.goals])
            if parts.firsts is not None and self.config.action_expert.first_frame:
                out["frame_first_pixels"] = self.pixels(list(parts.firsts))
            if self.config.action_expert.wrist_camera:  # a model without a wrist reader ignores the wrist parts
                if parts.wrists is not None:
                    out["frame_wrist_pixels"] = self.pixels(list(parts.wrists))
                if parts.wrist_keypoints is not None:
                    out["frame_wrist_keypoints"] = torch.as_tensor(parts.wrist_keypoints)
        if all(s.keypoint_frames is not None for s in samples):
            parts = [np.concatenate(p) for p in zip(*(s.keypoint_frames for s in samples), strict=True)]
            out["scene_pixels"] = self.pixels(list(parts[0]))
            out["scene_keypoints"] = torch.as_tensor(parts[1])
            if reads_goal:
                out["scene_goal_ids"], out["scene_goal_mask"] = self.reader_goal_ids([str(t) for t in parts[2]])
        if all(s.objects is not None for s in samples):
            rows_m = [np.asarray(s.objects, np.float32).reshape(-1, 5) for s in samples]
            m = max(1, max(len(r) for r in rows_m))
            objects = torch.zeros(batch, m, 5)
            mask = torch.zeros(batch, m, dtype=torch.bool)
            for b, r in enumerate(rows_m):
                objects[b, : len(r)] = torch.as_tensor(r)
                mask[b, : len(r)] = True
            out["objects"], out["objects_mask"] = objects, mask
        return out
