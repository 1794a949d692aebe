"""``CollabVLA``: the network of paper Sec. 3.3, its two training losses (Sec. 3.4) and one-step inference.

Pieces, top to bottom:

* the InternVL backbone (``backbone.py``) with gated dual-LoRA experts in every decoder layer (``experts.py``);
* the proprio MLP, the K learnable ``[ACT]`` queries and the ``AskHead`` (``heads.py``);
* the DiT action expert with cross-attention and FiLM (``action_expert.py``).

``forward(batch)`` returns the losses of the model's current stage: ``lang`` + ``diff`` (stage 1, eq. 4-6) or
``ref`` + ``ask`` (stage 2, eq. 7-8), or, in stage 0 (our visual pre-stage for random backbones,
docs/training.md), ``lang`` on scene questions + ``loc`` of the dense ``LocalisationHead``. ``predict_step``
runs one reflect-ask/act pass for one step's inputs; it is built from ``prefill`` / ``decode_reflection`` /
``act_latents`` / ``sample_actions``, which the runtime (``collabvla.policy``) calls directly to cache and time
each phase. All per-call state (KV cache, gate values) lives in a ``DecodeState`` the caller owns, never on the
module.
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn
from transformers import DynamicCache

from collabvla.calibration import AskCalibration, load_ask_calibration
from collabvla.config import CollabVLAConfig, config_diff, torch_dtype
from collabvla.errors import CheckpointError, InputError
from collabvla.io import atomic_folder
from collabvla.model.action_expert import ActionExpert
from collabvla.model.action_tokens import action_token_names, from_bins, to_bins, uniform_edges
from collabvla.model.backbone import TokenTable, build_backbone, patches_per_image, tokens_per_image
from collabvla.model.experts import (
    CONTROL,
    REFLECTION,
    SHARED,
    RoutingContext,
    checkpoint_contexts,
    inject_gated_lora,
    routing,
)
from collabvla.model.fused_decoder import FusedDecoder
from collabvla.model.heads import LOCALISATION_CLASSES, ActQueries, AskHead, LocalisationHead, ProprioEncoder
from collabvla.model.observation_encoder import keypoint_loss
from collabvla.model.processor import IGNORE_INDEX, CollabProcessor, Sample
from collabvla.model.tokenizer import add_special_tokens, build_offline_tokenizer, load_tokenizer

CONFIG_FILE, WEIGHTS_FILE, META_FILE, TOKENIZER_DIR = (
    "config.json",
    "model.safetensors",
    "meta.json",
    "tokenizer",
)
FORMAT_VERSION = 1
LOCALISATION_PREFIX = "localisation_head."


@dataclass
class DecodeState:
    """Per-call decoding state: the KV cache, the gate values of the prefill, the latest hidden and logits.

    Without a KV cache (``cache is None``, for measuring what the cache saves) the state keeps every input
    embedding and each new token re-runs the whole sequence.
    """

    cache: DynamicCache | None
    routing: RoutingContext
    last_hidden: torch.Tensor  # (d,) final hidden state of the last fed token
    last_logits: torch.Tensor  # (V,) next-token logits after the last fed token
    length: int  # tokens fed so far
    embeds: torch.Tensor | None = None  # (length, d), only without a cache
    fused: FusedDecoder | None = None  # decodes after the prefill in place of ``cache`` (fused_decoder.py)


@dataclass
class Reflection:
    """A decoded reflection: its token ids, text, the hidden states at its tokens and their pooled embedding."""

    token_ids: list[int]
    text: str
    hidden: torch.Tensor  # (n, d)
    pooled: torch.Tensor  # (d,): the reflection embedding for FiLM and the ask head
    stopped_at_act: bool


@dataclass
class Prediction:
    """One pass of reflect-ask/act for one step."""

    reflection: str
    ask_probability: float
    actions: torch.Tensor  # (chunk_size, action_dim), normalised to [-1, 1]
    latent_actions: torch.Tensor  # (K, d)
    reflection_embedding: torch.Tensor  # (d,)
    extras: dict[str, Any] = field(default_factory=dict)


class CollabVLA(nn.Module):
    """The CollabVLA network: pi_theta(o^t, o^{t-1}, p^t, g) -> {action chunk, reflection r^t, ask q^t} (eq. 1)."""

    def __init__(self, config: CollabVLAConfig, *, tokenizer=None, base_vocab_size: int | None = None):
        super().__init__()
        self.config = config
        if tokenizer is None:
            path = config.backbone.pretrained_path
            tokenizer = load_tokenizer(path) if path else build_offline_tokenizer(config.backbone.tokenizer_vocab_size)
            base_vocab_size = len(tokenizer)
        elif base_vocab_size is None:
            raise ValueError("base_vocab_size is required with an explicit tokenizer")
        tokens_head = config.action_head == "tokens"
        add_special_tokens(tokenizer, action_token_names(config.action_bins) if tokens_head else ())
        self.tokenizer = tokenizer
        self.base_vocab_size = base_vocab_size

        self.backbone = build_backbone(config, vocab_size=config.backbone.text.vocab_size or base_vocab_size)
        text_cfg = self.backbone.config.text_config
        d = text_cfg.hidden_size
        self.hidden_size = d
        embed = self.language_model.embed_tokens
        # the new rows start at the pretrained rows' scale (on the meta device, where nothing has values: 0.02)
        embed_std = 0.02 if embed.weight.is_meta else embed.weight.detach().float().std().item()
        self.tokens = TokenTable(d, base_vocab_size, len(tokenizer) - base_vocab_size, embed_std)
        self.gates = inject_gated_lora(self.language_model.layers, d, config.lora)
        self.proprio_encoder = ProprioEncoder(config.proprio_dim, d)
        self.act_queries = ActQueries(config.num_act_queries, d)
        self.ask_head = AskHead(d)
        vision_size = self.backbone.config.vision_config.hidden_size
        self.localisation_head = LocalisationHead(vision_size, LOCALISATION_CLASSES)  # stage 0 only
        self.processor = CollabProcessor(config, tokenizer, tokens_per_image(self.backbone, config.image_size))
        self.action_expert = ActionExpert(
            config.action_expert,
            config.action_dim,
            config.chunk_size,
            config.num_act_queries,
            cond_dim=d,
            num_observation_tokens=self.num_patches,
            observation_dim=vision_size,
            proprio_dim=config.proprio_dim,
            head="dit" if config.action_head == "tokens" else config.action_head,  # the token head leaves it unused
        )
        self.norm_stats: dict[str, Any] | None = None  # action/proprio normalisation, saved with the weights
        # The checkpoint's calibrated ask threshold (`collabvla calibrate`; collabvla.calibration), read by
        # from_pretrained and used by CollabPolicy. save_pretrained never writes it: new weights need a new one.
        self.ask_calibration: AskCalibration | None = None
        # Whether L_ask (eq. 8) has trained the ask head: False for what stages 0 and 1 write, True for stage 2's,
        # None for a model built in code. CollabPolicy does not ask with an untrained head by default.
        self.ask_head_trained: bool | None = None
        self.to(torch_dtype(config.dtype))  # what we added is built in float32; the backbone already is in dtype
        # q^t is a probability compared with a threshold, and stage 0's head a loss over every patch: both float32
        self.ask_head.float()
        self.localisation_head.float()
        if config.backbone.gradient_checkpointing:
            self.backbone.activation_checkpointing_enable(
                activation_checkpointing_kwargs={"use_reentrant": False, "context_fn": checkpoint_contexts}
            )
        self.stage = 0
        self.set_stage(1)

    # ------------------------------------------------------------------ structure
    @property
    def language_model(self) -> nn.Module:
        return self.backbone.model.language_model

    @property
    def routing_mode(self) -> str:
        """ "shared" (No-MoE); else "control" until stage 2 is reached, then "gated"."""
        if self.config.lora.experts == "shared":
            return "shared"
        return "gated" if self.stage >= 2 else "control"

    def base_parameter_names(self) -> set[str]:
        """Names of the backbone's own parameters (``W0``: vision tower, projector, LM, LM head)."""
        return {
            n
            for n, _ in self.named_parameters()
            if n.startswith("backbone.") and ".experts." not in n and ".expert_gate." not in n
        }

    def expert_parameters(self, expert: str) -> list[nn.Parameter]:
        return [p for n, p in self.named_parameters() if f".experts.{expert}." in n]

    def set_stage(self, stage: int) -> None:
        """Select what trains and how experts route, as the paper's recipe says (Sec. 3.4).

        Stage 1 (action grounding): only the Control expert is active and trains, with the DiT, the [ACT]
        queries, the proprio MLP and the added token rows (and, for ``train_vision`` configs, the vision tower
        and projector; for ``train_embeddings`` configs, the LM's input embeddings). Stage 2 (reflection
        tuning): both experts are gated; the experts and the gate train with L_ref and the ask head with L_ask;
        the backbone and the DiT are frozen. Stage 0 (visual pre-training, ours): the whole backbone trains with
        the added token rows and the ``LocalisationHead``; the LoRA experts (zero at init), the DiT and the heads
        of the policy do not.
        """
        if stage not in (0, 1, 2):
            raise ValueError(f"stage must be 0, 1 or 2, got {stage!r}")
        self.stage = stage
        for p in self.parameters():
            p.requires_grad_(False)
        trainable: list[nn.Parameter] = []
        if stage == 0:
            base = self.base_parameter_names()
            trainable += [p for n, p in self.named_parameters() if n in base]
            trainable += list(self.tokens.parameters()) + list(self.localisation_head.parameters())
        elif self.config.lora.experts == "shared":
            trainable += self.expert_parameters(SHARED)
        elif stage == 1:
            trainable += self.expert_parameters(CONTROL)
        else:
            trainable += self.expert_parameters(CONTROL) + self.expert_parameters(REFLECTION)
            trainable += [p for g in self.gates for p in g.parameters()]
        if stage == 1:
            if not self.emits_action_tokens:  # the token head's actions come out of the LM head, not the DiT
                trainable += list(self.action_expert.parameters()) + list(self.act_queries.parameters())
            trainable += list(self.proprio_encoder.parameters()) + list(self.tokens.parameters())
            trainable += [p for m in self.trained_backbone_parts() for p in m.parameters()]
        elif stage == 2:
            trainable += list(self.ask_head.parameters())
        for p in trainable:
            p.requires_grad_(True)

    def trained_backbone_parts(self) -> list[nn.Module]:
        """The backbone modules stage 1 trains although they belong to ``W0``: for a random backbone
        (``tiny``), the vision tower and projector (``train_vision``) and the LM's input embeddings
        (``train_embeddings``). A checkpoint of a pretrained backbone saves them with the rest it trained."""
        b, parts = self.config.backbone, []
        if b.train_vision:
            parts += [self.backbone.model.vision_tower, self.backbone.model.multi_modal_projector]
        if b.train_embeddings:
            parts.append(self.language_model.embed_tokens)
        return parts

    # ------------------------------------------------------------------ building blocks
    @property
    def num_patches(self) -> int:
        """The vision tower's patches per image (before the pixel shuffle merges them into LM tokens)."""
        return patches_per_image(self.backbone, self.config.image_size)

    def encode_images(
        self, pixel_values: torch.Tensor, with_patches: bool = False
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """Projected vision features (N, tokens_per_image, d) for (N, 3, S, S) pixels; ``with_patches``: also
        the vision tower's patch features (N, num_patches, d_vision), which the observation memory reads."""
        if pixel_values.shape[0] == 0:
            feats = pixel_values.new_zeros(0, self.processor.tokens_per_image, self.hidden_size)
            patches = pixel_values.new_zeros(0, self.num_patches, self.backbone.config.vision_config.hidden_size)
        else:
            pixels = pixel_values.to(device=self.device, dtype=self.dtype)
            out = self.backbone.model.get_image_features(pixel_values=pixels)
            feats, patches = out.pooler_output, out.last_hidden_state[:, -self.num_patches :]
        return (feats, patches) if with_patches else feats

    @property
    def device(self) -> torch.device:
        return self.act_queries.embedding.device

    @property
    def emits_action_tokens(self) -> bool:
        """Whether the actions are the LM's tokens (``config.action_head="tokens"``; ``model.action_tokens``)."""
        return self.config.action_head == "tokens"

    @property
    def action_bin_edges(self) -> torch.Tensor:
        """(action_dim, bins + 1) edges of the token head's bins: the training data's (``norm_stats``), else
        uniform over [-1, 1]."""
        stored = (self.norm_stats or {}).get("action_bins")
        edges = uniform_edges(self.config.action_dim, self.config.action_bins) if stored is None else stored
        return torch.as_tensor(edges, dtype=torch.float64)

    def action_token_ids(self, actions: torch.Tensor) -> torch.Tensor:
        """The token ids (B, k * action_dim) of normalised chunks (B, k, action_dim), row-major (time, dimension)."""
        bins = to_bins(actions.detach().cpu(), self.action_bin_edges)
        return (bins.reshape(actions.shape[0], -1) + self.processor.first_action_token_id).to(self.device)

    @property
    def dtype(self) -> torch.dtype:
        """The compute dtype (``config.dtype``); the ask head alone stays in float32."""
        return self.act_queries.embedding.dtype

    def embed(self, input_ids: torch.Tensor, image_features: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        """Token embeddings with image slots, the proprio slot and the [ACT] slots filled in."""
        p = self.processor
        emb = self.tokens.embed(input_ids, self.language_model.embed_tokens)
        img = input_ids == p.image_token_id
        n_slots, n_feats = int(img.sum()), image_features.shape[0] * image_features.shape[1]
        if n_slots != n_feats:
            raise InputError(
                f"pixel_values: the batch has {n_slots // p.tokens_per_image} image slots but "
                f"{image_features.shape[0]} images were given"
            )
        emb = emb.masked_scatter(img[..., None], image_features.to(emb.dtype).reshape(-1, emb.shape[-1]))
        prop = input_ids == p.proprio_id
        if not torch.equal(prop.sum(1), torch.ones_like(prop.sum(1))):
            raise InputError("input_ids: every row needs exactly one <proprio> slot")
        emb = emb.masked_scatter(prop[..., None], self.proprio_encoder(proprio.to(emb.dtype)))
        act = input_ids == p.act_id
        if act.any():
            order = (act.cumsum(1) - 1).clamp(0, self.config.num_act_queries - 1)
            queries = self.act_queries.embedding[order].to(emb.dtype)
            emb = torch.where(act[..., None], queries, emb)
        return emb

    def run_language_model(
        self,
        inputs_embeds: torch.Tensor,
        ctx: RoutingContext,
        attention_mask: torch.Tensor | None = None,
        cache: DynamicCache | None = None,
    ) -> torch.Tensor:
        """Final (normed) hidden states of the gated-LoRA language model."""
        with routing(ctx):
            out = self.language_model(
                inputs_embeds=inputs_embeds,
                attention_mask=attention_mask,
                cache=cache,
                use_cache=cache is not None,
            )
        return out.last_hidden_state

    def logits(self, hidden: torch.Tensor) -> torch.Tensor:
        return self.tokens.logits(hidden, self.backbone.lm_head)

    # ------------------------------------------------------------------ training losses
    def forward(
        self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None, frames_only: bool = False
    ) -> dict[str, torch.Tensor]:
        """Losses of the current stage: {"loss", "lang", "diff", "frames", "keypoints", "wrist_keypoints"} (stage 1;
        the last three are 0 unless the batch has extra action frames, ``_frames_loss``) or {"loss", "ref", "ask",
        "keep"} (stage 2; "keep" is 0 unless ``config.loss.keep_act``) or {"loss", "lang", "loc"} (stage 0).

        ``frames_only`` (stage 1, ``TrainConfig.action_warmup_steps``): the loss is ``λ_act·L_frames`` alone and the
        VLM does not run, so only the DiT and its pixel reader get gradients; "lang" and "diff" are 0."""
        if frames_only:
            if self.emits_action_tokens:
                raise InputError("frames_only: the token head has no DiT to warm up (train.action_warmup_steps=0)")
            if self.stage != 1 or "frame_actions" not in batch:
                raise InputError("frames_only: a stage-1 batch with extra action frames (data.action_frames > 0)")
            frames, keypoints, wrist = self._frames_loss(batch, generator)
            zero = frames.new_zeros(())
            w = self.config.loss
            return {"loss": w.act * frames + w.keypoints * keypoints + w.wrist_keypoints * wrist, "lang": zero,
                    "diff": zero, "frames": frames, "keypoints": keypoints, "wrist_keypoints": wrist}
        dev = self.device
        hidden, ids, labels, observation, now = self._teacher_forced_hidden(batch)
        targets = labels[:, 1:]
        supervised = targets != IGNORE_INDEX  # the LM head runs only where a next token is supervised
        token_loss = F.cross_entropy(self.logits(hidden[:, :-1][supervised]).float(), targets[supervised])
        if self.stage == 0:
            if "objects" not in batch:
                raise InputError("batch: stage 0 needs 'objects' (the [NOW] frame's object boxes for L_loc)")
            loc = self.localisation_head.loss(now, batch["objects"], batch["objects_mask"])
            return {"loss": token_loss + loc, "lang": token_loss, "loc": loc}
        pooled = self.pool_reflection(hidden, ids, labels, batch["context_mask"].to(dev))
        w = self.config.loss
        if self.emits_action_tokens:
            return self._token_head_losses(batch, hidden, token_loss, pooled)
        if self.stage == 1:
            latent = self.latent_actions(hidden, ids)
            if "actions" not in batch:
                raise InputError("batch: stage 1 needs 'actions' (the ground-truth chunk for L_diff)")
            diff = self.action_expert.loss(
                batch["actions"].to(dev),
                latent,
                self._film(pooled),
                generator,
                noise=batch.get("diffusion_noise"),
                timesteps=batch.get("diffusion_timesteps"),
                observation=observation,
                proprio=batch["proprio"].to(dev),
                goal=self._batch_goal(batch, "goal"),
            )
            zero = diff.new_zeros(())
            frames, keypoints, wrist = (self._frames_loss(batch, generator) if "frame_actions" in batch
                                        else (zero, zero, zero))
            total = (w.lang * token_loss + w.act * (diff + frames) + w.keypoints * keypoints
                     + w.wrist_keypoints * wrist)
            return {"loss": total, "lang": token_loss, "diff": diff, "frames": frames, "keypoints": keypoints,
                    "wrist_keypoints": wrist}
        if "ask_label" not in batch:
            raise InputError("batch: stage 2 needs 'ask_label' (y in {0, 1} for L_ask)")
        ask = F.binary_cross_entropy_with_logits(self.ask_head(pooled).float(), batch["ask_label"].to(dev).float())
        keep = self._keep_actions_loss(batch, hidden, ids, pooled, observation, generator) if w.keep_act else None
        keep = ask.new_zeros(()) if keep is None else keep
        total = w.ref * token_loss + w.ask * ask + w.keep_act * keep
        return {"loss": total, "ref": token_loss, "ask": ask, "keep": keep}

    def _action_token_loss(self, batch: dict[str, torch.Tensor], hidden: torch.Tensor) -> torch.Tensor | None:
        """Cross-entropy of the token head's action tokens (each slot predicted from the position before it), over
        the rows that imitate (``action_mask``); None when no row does."""
        if "actions" not in batch:
            raise InputError("batch: the token head needs 'actions' (the chunk its tokens encode)")
        dev = self.device
        slots = batch["action_slots"].to(dev)
        rows = batch.get("action_mask", torch.ones(slots.shape[0], dtype=torch.bool)).to(dev)
        if not bool(rows.any()):
            return None
        targets = self.action_token_ids(batch["actions"])[rows].reshape(-1)
        before = torch.roll(slots, shifts=-1, dims=1)  # the position before each slot
        logits = self.logits(hidden[rows][before[rows]])
        return F.cross_entropy(logits.float(), targets)

    def _token_head_losses(
        self, batch: dict[str, torch.Tensor], hidden: torch.Tensor, token_loss: torch.Tensor, pooled: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        """The losses of the token head (OpenVLA): its action tokens' cross-entropy takes L_diff's place."""
        w, dev = self.config.loss, self.device
        actions = self._action_token_loss(batch, hidden)
        zero = token_loss.new_zeros(())
        if self.stage == 1:
            actions = zero if actions is None else actions
            total = w.lang * token_loss + w.act * actions
            return {"loss": total, "lang": token_loss, "diff": actions, "frames": zero, "keypoints": zero,
                    "wrist_keypoints": zero}
        if "ask_label" not in batch:
            raise InputError("batch: stage 2 needs 'ask_label' (y in {0, 1} for L_ask)")
        ask = F.binary_cross_entropy_with_logits(self.ask_head(pooled).float(), batch["ask_label"].to(dev).float())
        keep = zero if actions is None or not w.keep_act else actions
        return {"loss": w.ref * token_loss + w.ask * ask + w.keep_act * keep, "ref": token_loss, "ask": ask,
                "keep": keep}

    def _keep_actions_loss(
        self,
        batch: dict[str, torch.Tensor],
        hidden: torch.Tensor,
        ids: torch.Tensor,
        pooled: torch.Tensor,
        observation: torch.Tensor | None,
        generator: torch.Generator | None,
    ) -> torch.Tensor | None:
        """Stage 2's L_diff on the rows marked ``action_mask`` (its manipulation rows), through the frozen DiT:
        the gradient reaches only what stage 2 trains (LoRA experts, gate). None when no row is marked."""
        if "actions" not in batch:
            return None
        rows = batch.get("action_mask", torch.ones(ids.shape[0], dtype=torch.bool)).to(self.device)
        if not bool(rows.any()):
            return None
        noise, steps = batch.get("diffusion_noise"), batch.get("diffusion_timesteps")
        goal = self._batch_goal(batch, "goal")
        return self.action_expert.loss(
            batch["actions"].to(self.device)[rows],
            self.latent_actions(hidden[rows], ids[rows]),
            self._film(pooled[rows]),
            generator,
            noise=None if noise is None else noise.to(self.device)[rows],
            timesteps=None if steps is None else steps.to(self.device)[rows],
            observation=None if observation is None else observation[rows],
            proprio=batch["proprio"].to(self.device)[rows],
            goal=None if goal is None else goal[rows],
        )

    def _frames_loss(
        self, batch: dict[str, torch.Tensor], generator: torch.Generator | None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """L_diff on the batch's extra action frames (``DataConfig.action_frames``, our addition): each frame's
        chunk from its pixels and proprioception alone, through the conv observation memory, with z and the
        reflection dropped (zeros, as classifier-free guidance drops its condition). These frames skip the VLM,
        which costs ~20x the DiT and its reader, so the action path sees several times more frames per step.

        Also L_kp (``LossWeights.keypoints``; 0 when that weight is 0): the reader's keypoints 0 and 1 against
        the frames' subgoal object and target (``frame_keypoints``), on the same located keypoints, and on the
        batch's scene frames when it has them (``scene_pixels`` / ``scene_keypoints``,
        ``DataConfig.keypoint_scene_frames``: L_kp only, no actions), one mean over every visible row; and the
        wrist reader's L_kp (``LossWeights.wrist_keypoints``; 0 when that weight is 0): its keypoints 0 and 1
        against the same objects in the wrist frames (``frame_wrist_keypoints``). Returns (L_frames, L_kp,
        L_kp of the wrist)."""
        if not self.action_expert.reads_pixels:
            raise InputError("batch: 'frame_actions' needs action_expert.observation_encoder='conv'")
        dev = self.device
        actions = batch["frame_actions"].to(dev)
        n, k = actions.shape[0], self.config.num_act_queries
        null_latent = actions.new_zeros(n, k, self.hidden_size)
        null_reflection = actions.new_zeros(n, self.hidden_size) if self.config.action_expert.use_film else None
        if self.action_expert.reads_first_frame and "frame_first_pixels" not in batch:
            raise InputError("batch: action_expert.first_frame needs 'frame_first_pixels' (the extra frames' "
                             "first frames)")
        pixels = self.observation_input(batch["frame_pixels"], None, batch.get("frame_first_pixels"),
                                        batch.get("frame_wrist_pixels"))
        points = self.action_expert.locate(pixels, self._batch_goal(batch, "frame_goal"))
        diff = self.action_expert.loss(
            actions, null_latent, null_reflection, generator, proprio=batch["frame_proprio"].to(dev), points=points,
        )
        return diff, self._now_keypoint_loss(batch, points), self._wrist_keypoint_loss(batch, points)

    def _now_keypoint_loss(self, batch: dict[str, torch.Tensor], points: torch.Tensor) -> torch.Tensor:
        """L_kp of the [NOW] reader (``_frames_loss``) on the extra frames' located ``points``; 0 when off."""
        if not self.config.loss.keypoints:
            return torch.zeros((), device=points.device)
        if "frame_keypoints" not in batch:
            raise InputError("batch: loss.keypoints > 0 needs 'frame_keypoints' (the extra frames' keypoint targets)")
        dev = self.device
        targets = batch["frame_keypoints"].to(dev).float()
        if "scene_pixels" in batch:  # DataConfig.keypoint_scene_frames: new scenes' frames, for L_kp alone
            # (L_kp labels the [NOW] reader's first keypoints only, so the scene frames go through that reader
            # alone: they have no episode for a first frame, and no wrist camera)
            scene = self.action_expert.keypoints.locate(batch["scene_pixels"].to(dev, self.action_expert.dtype),
                                                        self._batch_goal(batch, "scene_goal"))
            n = targets.shape[1]
            points = torch.cat([points[:, :n], scene[:, :n]])
            targets = torch.cat([targets, batch["scene_keypoints"].to(dev).float()])
        return keypoint_loss(points.float(), targets)

    def _wrist_keypoint_loss(self, batch: dict[str, torch.Tensor], points: torch.Tensor) -> torch.Tensor:
        """L_kp of the wrist reader (``_frames_loss``): its keypoints, the last ``conv_keypoints`` of ``points``,
        against ``frame_wrist_keypoints``; 0 when ``loss.wrist_keypoints`` is 0."""
        if not self.config.loss.wrist_keypoints:
            return torch.zeros((), device=points.device)
        if "frame_wrist_keypoints" not in batch:
            raise InputError("batch: loss.wrist_keypoints > 0 needs 'frame_wrist_keypoints' (the extra frames' "
                             "keypoint targets in their wrist frames)")
        wrist = points[:, -self.config.action_expert.conv_keypoints:]
        return keypoint_loss(wrist.float(), batch["frame_wrist_keypoints"].to(self.device).float())

    def goal_code(self, ids: torch.Tensor, mask: torch.Tensor) -> torch.Tensor | None:
        """The goal reader's code (B, goal_reader_dim) of goal-reader token ids and mask (B, L)
        (``processor.reader_goal_ids``), read through the language model's frozen token embeddings; None when
        the action expert has no goal reader (``ActionExpertConfig.goal_reader``)."""
        if not self.action_expert.reads_goal:
            return None
        ids, mask = ids.to(self.device), mask.to(self.device)
        with torch.no_grad():  # the reader reads the embeddings and never trains them
            embeds = self.tokens.embed(ids, self.language_model.embed_tokens)
        return self.action_expert.encode_goal(embeds, mask)

    def _batch_goal(self, batch: dict[str, torch.Tensor], prefix: str) -> torch.Tensor | None:
        """``goal_code`` of the batch's ``{prefix}_ids`` / ``{prefix}_mask`` (None without a goal reader)."""
        if not self.action_expert.reads_goal:
            return None
        if f"{prefix}_ids" not in batch:
            raise InputError(f"batch: action_expert.goal_reader needs {prefix + '_ids'!r} (build batches with "
                             "model.processor.collate; extra frames need their goal texts)")
        return self.goal_code(batch[f"{prefix}_ids"], batch[f"{prefix}_mask"])

    def reader_goal_code(self, goal_text: str) -> torch.Tensor | None:
        """``goal_code`` (goal_reader_dim,) of one goal-reader text (``prompts.reader_goal``), or None."""
        if not self.action_expert.reads_goal:
            return None
        return self.goal_code(*self.processor.reader_goal_ids([goal_text]))[0]

    def _teacher_forced_hidden(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, ...]:
        """Final hidden states (B, L, d) of a collated batch, with its input ids and labels on the device, the
        [NOW] frames as the DiT's observation memory reads them (``observation_input``; None when it is off), and
        their patch features (B, num_patches, d_vision) whatever the memory (stage 0's localisation head reads them)."""
        self._check_batch(batch)
        dev = self.device
        ids = batch["input_ids"].to(dev)
        feats, patches = self.encode_images(batch["pixel_values"], with_patches=True)
        if self.emits_action_tokens and "actions" in batch:  # teacher forcing: the chunk's tokens in their slots
            slots = batch["action_slots"].to(dev)
            ids = ids.masked_scatter(slots, self.action_token_ids(batch["actions"]))
            emb = self.embed(ids, feats, batch["proprio"].to(dev))
            ids = batch["input_ids"].to(dev)  # the placeholders again: pooling and [ACT] read the prompt's ids
        else:
            emb = self.embed(ids, feats, batch["proprio"].to(dev))
        ctx = RoutingContext(self.routing_mode, context_mask=batch["context_mask"].to(dev))
        hidden = self.run_language_model(emb, ctx, attention_mask=batch["attention_mask"].to(dev))
        now_index = self._now_image_index(ids)
        now = patches[now_index]
        if self.action_expert.reads_first_frame and "first_pixels" not in batch:
            raise InputError("batch: action_expert.first_frame needs 'first_pixels' (build batches with "
                             "model.processor.collate)")
        observation = self.observation_input(batch["pixel_values"][now_index.cpu()], now, batch.get("first_pixels"),
                                             batch.get("wrist_pixels"))
        return hidden, ids, batch["labels"].to(dev), observation, now

    def _now_image_index(self, ids: torch.Tensor) -> torch.Tensor:
        """Each row's [NOW] image among the batch's images (collated row by row: [PAST], [NOW], goals)."""
        per_row = (ids == self.processor.image_token_id).sum(1) // self.processor.tokens_per_image
        return per_row.cumsum(0) - per_row + 1

    def observation_input(
        self, pixel_values: torch.Tensor, patches: torch.Tensor | None, first: torch.Tensor | None = None,
        wrist: torch.Tensor | None = None,
    ) -> torch.Tensor | None:
        """What the DiT's observation memory reads of these frames: their pixels (``observation_encoder="conv"``)
        or their vision-tower patch features (``"patches"``); None when the memory is off. With the first frame
        (``action_expert.first_frame``) the pixels of each row's episode's first frame, ``first`` (B, 3, S, S),
        are stacked after the frame's on channels (``first`` None: the frame is its episode's first); with the
        wrist camera (``action_expert.wrist_camera``) the pixels of the same step's wrist frame, ``wrist``
        (B, 3, S, S), last (required)."""
        if not self.action_expert.num_observation_tokens:
            return None
        if not self.action_expert.reads_pixels:
            return patches
        pixels = pixel_values.to(self.device)
        views = []  # (name, pixels) stacked after the frame's
        if self.action_expert.reads_first_frame:
            views.append(("first frame", pixels if first is None else first.to(self.device)))
        if self.action_expert.reads_wrist:
            if wrist is None:
                raise InputError("wrist_image: this model reads a wrist camera (action_expert.wrist_camera); give "
                                 "each observation its wrist frame (sim.make(..., wrist_camera=True), "
                                 "collabvla collect --wrist-camera)")
            views.append(("wrist_image", wrist.to(self.device)))
        for name, view in views:
            if view.shape != pixels.shape:
                raise InputError(f"{name}: expected pixels {tuple(pixels.shape)} like the frame's, got "
                                 f"{tuple(view.shape)}")
        return torch.cat([pixels, *(v for _, v in views)], dim=1) if views else pixels

    @torch.no_grad()
    def teacher_forced_actions(
        self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """Action chunks (B, k, action_dim), normalised, sampled after each sample's own reflection text
        (teacher forcing, no decoding): the open-loop check of the action path (``collabvla.eval.open_loop``)."""
        if self.emits_action_tokens:
            raise InputError("the open-loop check samples the DiT or the flow head; the token head decodes its "
                             "actions (closed loop: collabvla eval)")
        hidden, ids, labels, observation, _ = self._teacher_forced_hidden(batch)
        pooled = self.pool_reflection(hidden, ids, labels, batch["context_mask"].to(self.device))
        latent = self.latent_actions(hidden, ids)
        return self.action_expert.sample(
            latent, self._film(pooled), generator=generator, observation=observation,
            proprio=batch["proprio"].to(self.device), goal=self._batch_goal(batch, "goal"),
        )

    def _film(self, pooled: torch.Tensor) -> torch.Tensor | None:
        return pooled if self.config.action_expert.use_film else None

    def pool_reflection(
        self, hidden: torch.Tensor, ids: torch.Tensor, labels: torch.Tensor, context_mask: torch.Tensor
    ) -> torch.Tensor:
        """Mean of the final hidden states over the reflection tokens (the last context token if none)."""
        refl = (labels != IGNORE_INDEX) & (ids != self.processor.act_id)
        last_ctx = context_mask.long().sum(1) - 1
        fallback = hidden[torch.arange(hidden.shape[0], device=hidden.device), last_ctx]
        count = refl.sum(1, keepdim=True)
        mean = (hidden * refl[..., None]).sum(1) / count.clamp(min=1)
        return torch.where(count > 0, mean, fallback)

    def latent_actions(self, hidden: torch.Tensor, ids: torch.Tensor) -> torch.Tensor:
        """z: the final hidden states at the K [ACT] positions, (B, K, d)."""
        act = ids == self.processor.act_id
        k = self.config.num_act_queries
        if not torch.equal(act.sum(1), torch.full_like(act.sum(1), k)):
            raise InputError(f"input_ids: every row needs exactly {k} [ACT] slots")
        return hidden[act].reshape(hidden.shape[0], k, -1)

    def _check_batch(self, batch: dict[str, torch.Tensor]) -> None:
        for key in ("input_ids", "attention_mask", "labels", "context_mask", "pixel_values", "proprio"):
            if key not in batch:
                raise InputError(f"batch: missing {key!r} (build batches with model.processor.collate)")
        b, length = batch["input_ids"].shape
        for key in ("attention_mask", "labels", "context_mask"):
            if tuple(batch[key].shape) != (b, length):
                raise InputError(f"batch[{key!r}]: expected shape {(b, length)}, got {tuple(batch[key].shape)}")
        if tuple(batch["proprio"].shape) != (b, self.config.proprio_dim):
            raise InputError(
                f"batch['proprio']: expected shape {(b, self.config.proprio_dim)}, got {tuple(batch['proprio'].shape)}"
            )
        if not torch.isfinite(batch["proprio"]).all():
            raise InputError("batch['proprio']: contains NaN or inf")
        s = self.config.image_size
        if batch["pixel_values"].ndim != 4 or tuple(batch["pixel_values"].shape[1:]) != (3, s, s):
            raise InputError(
                f"batch['pixel_values']: expected (N, 3, {s}, {s}), got {tuple(batch['pixel_values'].shape)}"
            )
        if "actions" in batch:
            want = (b, self.config.chunk_size, self.config.action_dim)
            if tuple(batch["actions"].shape) != want:
                raise InputError(f"batch['actions']: expected shape {want}, got {tuple(batch['actions'].shape)}")

    # ------------------------------------------------------------------ inference
    @torch.no_grad()
    def prefill(
        self,
        context_ids: list[int],
        image_features: torch.Tensor,
        proprio: torch.Tensor,
        use_cache: bool = True,
        merge_experts: bool = False,
        fuse: bool = False,
    ) -> DecodeState:
        """Run the prompt once; the gate (stage 2) is computed here and reused while decoding.
        ``merge_experts``: the prefill and the decode steps after it use each projection's experts merged into
        one weight (``RoutingContext.merged``; the same eq. 2, fewer ops). ``fuse`` (with ``merge_experts`` and
        the cache): the decode steps run on a ``FusedDecoder`` over those merged weights where the language model
        allows one (fewer ops again), else on transformers' forward as without it."""
        ids = torch.tensor([context_ids], device=self.device)
        emb = self.embed(ids, image_features, proprio.reshape(1, -1).to(self.device))
        ctx = RoutingContext(
            self.routing_mode, context_mask=torch.ones_like(ids, dtype=torch.bool), merged={} if merge_experts else None
        )
        cache = DynamicCache(config=self.language_model.config) if use_cache else None
        hidden = self.run_language_model(emb, ctx, cache=cache)
        ctx.context_mask = None  # later forwards reuse ctx.lambdas
        fused = FusedDecoder.build(self.language_model, ctx.merged, cache, len(context_ids)) if fuse else None
        if fused is not None:
            ctx.merged, cache = None, None  # the fused decoder holds the merged weights and the KV cache now
        last = hidden[0, -1]
        embeds = None if use_cache else emb[0]
        return DecodeState(cache, ctx, last, self.logits(last), len(context_ids), embeds, fused)

    @torch.no_grad()
    def _feed(self, state: DecodeState, embeds: torch.Tensor) -> torch.Tensor:
        """Append ``embeds`` (n, d) to the sequence; returns their final hidden states (n, d)."""
        if state.fused is not None:
            hidden = state.fused(embeds)
        elif state.cache is not None:
            hidden = self.run_language_model(embeds[None], state.routing, cache=state.cache)[0]
        else:
            state.embeds = torch.cat([state.embeds, embeds])
            hidden = self.run_language_model(state.embeds[None], state.routing)[0, -embeds.shape[0] :]
        state.length += embeds.shape[0]
        state.last_hidden = hidden[-1]
        state.last_logits = self.logits(hidden[-1])
        return hidden

    @torch.no_grad()
    def forward_with_reflection(
        self,
        context_ids: list[int],
        reflection_ids: list[int],
        image_features: torch.Tensor,
        proprio: torch.Tensor,
        merge_experts: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One forward over prompt + a known (cached) reflection + the K [ACT] queries.

        Used between re-reflections: the reflection is reused, the [ACT] states are refreshed from the current
        frame. Returns (reflection embedding (d,), latent action tokens (K, d)), exactly as teacher forcing.
        """
        k = self.config.num_act_queries
        ids = torch.tensor([context_ids + reflection_ids + [self.processor.act_id] * k], device=self.device)
        emb = self.embed(ids, image_features, proprio.reshape(1, -1).to(self.device))
        mask = torch.zeros_like(ids, dtype=torch.bool)
        mask[:, : len(context_ids)] = True
        ctx = RoutingContext(self.routing_mode, context_mask=mask, merged={} if merge_experts else None)
        hidden = self.run_language_model(emb, ctx)[0]
        n = len(context_ids)
        pooled = hidden[n : n + len(reflection_ids)].mean(0) if reflection_ids else hidden[n - 1]
        return pooled, hidden[-k:]

    @torch.no_grad()
    def decode_reflection(self, state: DecodeState, max_tokens: int | None = None) -> Reflection:
        """Greedy decoding until the first [ACT] token id (compared as ids) or ``max_tokens``."""
        limit = self.config.max_reflection_tokens if max_tokens is None else max_tokens
        if not self.config.reflect:  # a plain baseline decodes no reflection: [ACT] follows the prompt
            limit = 0
        act_id, eos_id = self.processor.act_id, self.tokenizer.eos_token_id
        before = state.last_hidden
        tokens: list[int] = []
        hiddens: list[torch.Tensor] = []
        stopped = False
        while len(tokens) < limit:
            tok = int(state.last_logits.argmax())
            if tok == act_id or tok == eos_id:
                stopped = True
                break
            tokens.append(tok)
            hiddens.append(
                self._feed(
                    state,
                    self.tokens.embed(torch.tensor([tok], device=self.device), self.language_model.embed_tokens),
                )[-1]
            )
        hidden = torch.stack(hiddens) if hiddens else before[None][:0]
        pooled = hidden.mean(0) if hiddens else before
        return Reflection(tokens, self.processor.decode(tokens), hidden, pooled, stopped)

    @torch.no_grad()
    def act_latents(self, state: DecodeState, parallel: bool = True) -> torch.Tensor:
        """Feed the K [ACT] queries: all in one forward (parallel) or one by one (token-by-token)."""
        queries = self.act_queries.embedding
        if parallel:
            return self._feed(state, queries)
        return torch.cat([self._feed(state, queries[i : i + 1]) for i in range(queries.shape[0])])

    @torch.no_grad()
    def decode_action_tokens(self, state: DecodeState, forced: torch.Tensor | None = None) -> torch.Tensor:
        """The token head's chunk (k, action_dim), normalised: feed [ACT] after the reflection, then decode the
        k * action_dim action tokens one at a time, greedily among the bins' tokens (OpenVLA's decoding).
        ``forced`` (n, action_dim), normalised: the first n rows' tokens are these actions' instead (real-time
        chunking's committed actions)."""
        if not self.emits_action_tokens:
            raise InputError("decode_action_tokens: needs config.action_head='tokens'")
        p, edges = self.processor, self.action_bin_edges
        first, bins = p.first_action_token_id, self.config.action_bins
        given = [] if forced is None else (to_bins(forced.detach().cpu(), edges).reshape(-1) + first).tolist()
        embed = self.language_model.embed_tokens
        self._feed(state, self.tokens.embed(torch.tensor([p.act_id], device=self.device), embed))
        out: list[int] = []
        for i in range(p.action_token_count):
            tok = given[i] if i < len(given) else first + int(state.last_logits[first : first + bins].argmax())
            out.append(tok)
            if i < p.action_token_count - 1:
                self._feed(state, self.tokens.embed(torch.tensor([tok], device=self.device), embed))
        chunk = torch.tensor(out).reshape(self.config.chunk_size, self.config.action_dim) - first
        return from_bins(chunk, edges).to(self.device)

    @torch.no_grad()
    def prefill_reflection(
        self,
        context_ids: list[int],
        reflection_ids: list[int],
        image_features: torch.Tensor,
        proprio: torch.Tensor,
        merge_experts: bool = False,
        fuse: bool = False,
    ) -> DecodeState:
        """Prefill the prompt and a known (cached) reflection: the state the token head decodes its actions from
        between re-reflections."""
        state = self.prefill(context_ids, image_features, proprio, merge_experts=merge_experts, fuse=fuse)
        if reflection_ids:
            ids = torch.tensor(reflection_ids, device=self.device)
            self._feed(state, self.tokens.embed(ids, self.language_model.embed_tokens))
        return state

    @torch.no_grad()
    def ask_probability(self, pooled_reflection: torch.Tensor) -> float:
        return float(torch.sigmoid(self.ask_head(pooled_reflection[None]))[0])

    @torch.no_grad()
    def sample_actions(
        self,
        latent: torch.Tensor,
        pooled_reflection: torch.Tensor,
        generator: torch.Generator | None = None,
        num_steps: int | None = None,
        observation: torch.Tensor | None = None,
        proprio: torch.Tensor | None = None,
        noise_scale: float = 1.0,
        goal_text: str | None = None,
        prefix: torch.Tensor | None = None,
        prefix_weights: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """An action chunk (k, action_dim), normalised, from the DiT conditioned on z and the reflection.
        ``observation``: the current frame as the observation memory reads it (``observation_input``: its patch
        features (num_patches, d_vision) or its pixels (3, S, S)); ``proprio`` (proprio_dim,), normalised, which
        the conv memory also reads; ``noise_scale``: the sampler's initial noise (``ActionExpert.sample``);
        ``goal_text``: what the goal reader reads (``prompts.reader_goal``), required when the model has one;
        ``prefix`` (n, action_dim), normalised, and ``prefix_weights`` (n,): the inpainted start of the chunk
        (real-time chunking; ``ActionExpert.sample``)."""
        goal = None
        if self.action_expert.reads_goal:
            if goal_text is None:
                raise InputError("goal_text: this model's action expert reads the goal (action_expert.goal_reader)")
            goal = self.reader_goal_code(goal_text)[None]
        film = self._film(pooled_reflection[None])
        obs = None if observation is None else observation[None]  # the DiT ignores it when its memory is off
        state = None if proprio is None else torch.as_tensor(proprio, dtype=torch.float32, device=self.device)[None]
        return self.action_expert.sample(
            latent[None], film, generator=generator, num_steps=num_steps, observation=obs, proprio=state,
            noise_scale=noise_scale, goal=goal, prefix=None if prefix is None else prefix[None].to(self.device),
            prefix_weights=prefix_weights,
        )[0]

    @torch.no_grad()
    def predict_step(
        self, sample: Sample, generator: torch.Generator | None = None, with_actions: bool = True
    ) -> Prediction:
        """One reflect-ask/act pass (no human involved): reflection, ask probability and an action chunk.

        ``with_actions=False`` stops after the reflection and the ask head (for evaluating reflections);
        ``actions`` and ``latent_actions`` are then empty.
        """
        p = self.processor
        p.validate(sample)
        images = [
            sample.past_image if sample.past_image is not None else sample.image,
            sample.image,
            *sample.goal_images,
        ]
        pixels = p.pixels(images)
        feats, patches = self.encode_images(pixels, with_patches=True)
        state = self.prefill(
            p.context_ids(sample.goal_text, len(sample.goal_images), sample.human_tip),
            feats,
            torch.as_tensor(sample.proprio, dtype=torch.float32),
        )
        refl = self.decode_reflection(state)
        prob = self.ask_probability(refl.pooled)
        if not with_actions:
            empty = torch.zeros(0)
            return Prediction(refl.text, prob, empty, empty, refl.pooled)
        if self.emits_action_tokens:
            return Prediction(refl.text, prob, self.decode_action_tokens(state), torch.zeros(0), refl.pooled)
        latent = self.act_latents(state)
        first = None if sample.first_image is None else p.pixels([sample.first_image])
        wrist = None if sample.wrist_image is None else p.pixels([sample.wrist_image])
        observation = self.observation_input(pixels[1:2], patches[1:2], first, wrist)
        now = None if observation is None else observation[0]
        actions = self.sample_actions(latent, refl.pooled, generator, observation=now, proprio=sample.proprio,
                                      goal_text=p.reader_text(sample.goal_text, sample.human_tip, refl.text))
        return Prediction(refl.text, prob, actions, latent, refl.pooled)

    # ------------------------------------------------------------------ save / load
    def _saved_state(self, state: dict[str, torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
        state = self.state_dict() if state is None else state
        if self.stage != 0:  # the localisation head belongs to stage 0 alone
            state = {k: v for k, v in state.items() if not k.startswith(LOCALISATION_PREFIX)}
        if self.config.backbone.pretrained_path:
            trained = {id(p) for m in self.trained_backbone_parts() for p in m.parameters()}
            base = self.base_parameter_names()
            skip = {n for n, p in self.named_parameters() if n in base and id(p) not in trained}
            state = {k: v for k, v in state.items() if k not in skip}
        return {k: v.detach().contiguous().cpu() for k, v in state.items()}

    def save_pretrained(
        self, directory: str | os.PathLike, *, state_dict: dict[str, torch.Tensor] | None = None
    ) -> Path:
        """Write config, weights (safetensors), tokenizer and metadata atomically (temp folder + rename).

        The folder is replaced whole, so an ``ask_calibration.json`` there goes with it: a calibration belongs to
        the weights it was measured on (run ``collabvla calibrate`` on the saved folder). ``state_dict``: the
        weights to write instead of ``self.state_dict()`` (an FSDP-sharded model's, gathered in full by
        ``train.sharding.full_model_state``).
        """
        target = Path(directory)
        with atomic_folder(target) as tmp:
            (tmp / CONFIG_FILE).write_text(self.config.to_json())
            save_file(self._saved_state(state_dict), str(tmp / WEIGHTS_FILE), metadata={"format": "pt"})
            self.tokenizer.save_pretrained(str(tmp / TOKENIZER_DIR))
            meta = {
                "format_version": FORMAT_VERSION,
                "stage": self.stage,
                "base_vocab_size": self.base_vocab_size,
                "norm_stats": self.norm_stats,
            }
            if self.ask_head_trained is not None:
                meta["ask_head_trained"] = self.ask_head_trained
            (tmp / META_FILE).write_text(json.dumps(meta, indent=2))
        return target

    @classmethod
    def from_pretrained(
        cls,
        directory: str | os.PathLike,
        *,
        expect_config: CollabVLAConfig | None = None,
        with_calibration: bool = True,
        dtype: str | None = None,
    ) -> CollabVLA:
        """Load a folder written by ``save_pretrained``; never half-loads (errors name the file and problem).

        An ``ask_calibration.json`` in the folder (``collabvla calibrate``) becomes ``model.ask_calibration``; one
        made for other weights raises ``CheckpointError``. ``with_calibration=False`` leaves it unread (``None``),
        as ``collabvla calibrate`` does before it writes a new one.

        ``dtype`` ("float32" / "bfloat16"; ``CollabVLAConfig.dtype``) builds the model in that dtype whatever the
        checkpoint was saved in (default: the saved config's, or ``expect_config``'s); the weights are cast on load.
        """
        folder = Path(directory)
        if not folder.is_dir():
            raise CheckpointError(f"checkpoint {str(folder)!r}: no such folder")
        for name in (CONFIG_FILE, WEIGHTS_FILE, META_FILE, TOKENIZER_DIR):
            if not (folder / name).exists():
                raise CheckpointError(f"checkpoint {str(folder)!r}: missing {name}")
        try:
            config = CollabVLAConfig.from_json((folder / CONFIG_FILE).read_text())
            meta = json.loads((folder / META_FILE).read_text())
        except (json.JSONDecodeError, ValueError) as exc:
            raise CheckpointError(f"checkpoint {str(folder)!r}: unreadable {CONFIG_FILE}/{META_FILE}: {exc}") from None
        dtype = dtype or (expect_config.dtype if expect_config is not None else None)
        if dtype is not None and dtype != config.dtype:
            config = dataclasses.replace(config, dtype=dtype)
        if expect_config is not None and config != expect_config:
            diff = config_diff(expect_config.to_dict(), config.to_dict())
            raise CheckpointError(f"checkpoint {str(folder)!r} has another config: {diff}")
        try:
            state = load_file(str(folder / WEIGHTS_FILE))
        except (SafetensorError, OSError) as exc:
            raise CheckpointError(
                f"checkpoint {str(folder)!r}: {WEIGHTS_FILE} is truncated or corrupt ({exc})"
            ) from None
        calibration = load_ask_calibration(folder, folder / WEIGHTS_FILE) if with_calibration else None
        tokenizer = load_tokenizer(str(folder / TOKENIZER_DIR))
        model = cls(config, tokenizer=tokenizer, base_vocab_size=int(meta["base_vocab_size"]))
        model.set_stage(int(meta.get("stage", 1)))
        expected = model._saved_state()
        missing = sorted(set(expected) - set(state))
        unexpected = sorted(set(state) - set(expected))
        if missing or unexpected:
            raise CheckpointError(
                f"checkpoint {str(folder)!r}: {WEIGHTS_FILE} does not match the config "
                f"(missing {missing[:5]}{'...' if len(missing) > 5 else ''}, unexpected {unexpected[:5]})"
            )
        check_weight_shapes(state, expected, f"checkpoint {str(folder)!r}")
        own = model.state_dict()
        state.update({k: own[k] for k in own if k.startswith(LOCALISATION_PREFIX) and k not in state})
        model.load_state_dict(state, strict=not config.backbone.pretrained_path)
        model.norm_stats = meta.get("norm_stats")
        model.ask_head_trained = meta.get("ask_head_trained")
        model.ask_calibration = calibration
        return model

    def export_backbone(self, directory: str | os.PathLike) -> Path:
        """Write the backbone as a standalone InternVL folder in transformers' native layout (its config, weights and
        the base tokenizer, without our special tokens), swapped into place atomically: what stage 0 hands to
        stages 1 and 2 through ``backbone.pretrained_path``, the same path a real InternVL2.5 checkpoint takes."""
        target = Path(directory)
        path = self.config.backbone.pretrained_path
        base = load_tokenizer(path) if path else build_offline_tokenizer(self.config.backbone.tokenizer_vocab_size)
        if len(base) != self.base_vocab_size:
            raise CheckpointError(
                f"export_backbone: the base tokenizer has {len(base)} tokens, the model {self.base_vocab_size}"
            )
        own = {k: v for k, v in self.backbone.state_dict().items() if ".experts." not in k and ".expert_gate." not in k}
        with atomic_folder(target) as tmp:  # W0 alone: the LoRA experts and gates are ours, not InternVL's
            self.backbone.save_pretrained(str(tmp), state_dict=own)
            base.save_pretrained(str(tmp))
        return target

    def num_parameters(self, trainable_only: bool = False) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad or not trainable_only)


def check_weight_shapes(weights: dict[str, torch.Tensor], expected: dict[str, torch.Tensor], where: str) -> None:
    """A ``CheckpointError`` naming the first tensor whose shape differs from the model's."""
    for key, tensor in weights.items():
        if tensor.shape != expected[key].shape:
            raise CheckpointError(
                f"{where}: {key} has shape {tuple(tensor.shape)}, the model expects {tuple(expected[key].shape)}"
            )


__all__ = ["CollabVLA", "DecodeState", "Prediction", "Reflection"]
