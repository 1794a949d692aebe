"""The VLM backbone: transformers' native InternVL (paper Sec. 3.3, "VLM Backbone").

``build_backbone`` either loads ``InternVLForConditionalGeneration`` from a local folder (a real InternVL2.5
checkpoint in transformers' layout) or builds a randomly initialised one from the config (``tiny``, tests).
``TokenTable`` adds trainable rows for the special tokens we add to the tokenizer, both on the input
(embedding) and the output (LM-head logits), while the pretrained rows stay frozen with ``W0``.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import torch
from torch import nn
from transformers import InternVLConfig, InternVLForConditionalGeneration, InternVLVisionConfig, Qwen2Config

from collabvla.config import BackboneConfig, CollabVLAConfig, torch_dtype
from collabvla.errors import CheckpointError
from collabvla.model.convert import is_original_layout


def internvl_config(config: CollabVLAConfig, vocab_size: int) -> InternVLConfig:
    """transformers' InternVLConfig for our (tiny or documented full-size) backbone description."""
    b: BackboneConfig = config.backbone
    vision = InternVLVisionConfig(
        hidden_size=b.vision.hidden_size,
        num_hidden_layers=b.vision.num_layers,
        num_attention_heads=b.vision.num_heads,
        intermediate_size=b.vision.intermediate_size,
        image_size=config.image_size,
        patch_size=b.vision.patch_size,
        layer_scale_init_value=b.vision.layer_scale_init_value,
    )
    text = Qwen2Config(
        hidden_size=b.text.hidden_size,
        num_hidden_layers=b.text.num_layers,
        num_attention_heads=b.text.num_heads,
        num_key_value_heads=b.text.num_kv_heads,
        intermediate_size=b.text.intermediate_size,
        max_position_embeddings=b.text.max_position_embeddings,
        rope_theta=b.text.rope_theta,
        vocab_size=vocab_size,
        tie_word_embeddings=False,
    )
    return InternVLConfig(
        vision_config=vision,
        text_config=text,
        downsample_ratio=b.downsample_ratio,
        image_token_id=0,  # unused: CollabVLA places image features itself
        tie_word_embeddings=False,
    )


@contextlib.contextmanager
def default_dtype(dtype: torch.dtype) -> Iterator[None]:
    """Build modules with floating-point parameters of ``dtype`` (torch's default dtype, restored after)."""
    previous = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    try:
        yield
    finally:
        torch.set_default_dtype(previous)


def build_backbone(config: CollabVLAConfig, vocab_size: int) -> InternVLForConditionalGeneration:
    """Load the backbone from ``config.backbone.pretrained_path`` or build it randomly from the config, in
    ``config.dtype`` with ``backbone.attn_implementation`` (a 4B checkpoint is read straight into bfloat16, never
    through a float32 copy). Gradient checkpointing is switched on by ``CollabVLA`` (it needs the experts)."""
    b = config.backbone
    path = b.pretrained_path
    if path is None:
        hf_config = internvl_config(config, vocab_size)
        hf_config._attn_implementation = b.attn_implementation  # propagates to the vision and text configs
        with default_dtype(torch_dtype(config.dtype)):  # allocated in dtype: a 4B model never exists in float32
            return InternVLForConditionalGeneration(hf_config)
    folder = Path(path)
    if is_original_layout(folder):
        raise CheckpointError(
            f"backbone.pretrained_path={path!r} is InternVL's original release layout (InternVLChatModel); convert "
            f"it once into transformers' native layout: collabvla convert-backbone {path} DST, then use DST"
        )
    if not (folder / "config.json").is_file():
        raise CheckpointError(
            f"backbone.pretrained_path={path!r}: no config.json there; expected a local InternVL checkpoint in "
            "transformers' native layout (InternVLForConditionalGeneration)"
        )
    return InternVLForConditionalGeneration.from_pretrained(
        folder, local_files_only=True, dtype=torch_dtype(config.dtype), attn_implementation=b.attn_implementation
    )


def patches_per_image(backbone: InternVLForConditionalGeneration, image_size: int) -> int:
    """The vision tower's patches per image (before the pixel shuffle)."""
    patch = backbone.config.vision_config.patch_size
    patch = patch[0] if isinstance(patch, (tuple, list)) else patch
    return (image_size // patch) ** 2


def tokens_per_image(backbone: InternVLForConditionalGeneration, image_size: int) -> int:
    """Vision tokens per image after InternVL's pixel shuffle."""
    return int(patches_per_image(backbone, image_size) * backbone.config.downsample_ratio**2)


class TokenTable(nn.Module):
    """Trainable rows for the special tokens we add to a tokenizer, on the input and on the output side.

    The base rows (the pretrained ``W0`` of the backbone's embedding and LM head) stay frozen in the backbone;
    the added tokens (ids ``first_new .. first_new + num_new - 1``) get their own rows here.
    """

    def __init__(self, hidden_size: int, first_new: int, num_new: int, embed_std: float):
        super().__init__()
        self.first_new, self.num_new = first_new, num_new
        self.new_embed = nn.Parameter(torch.randn(max(num_new, 1), hidden_size) * embed_std)
        self.new_head = nn.Parameter(torch.randn(max(num_new, 1), hidden_size) * 0.02)

    def is_new(self, ids: torch.Tensor) -> torch.Tensor:
        return (ids >= self.first_new) & (ids < self.first_new + self.num_new)

    def embed(self, ids: torch.Tensor, base: nn.Embedding) -> torch.Tensor:
        out = base(ids.clamp(max=base.num_embeddings - 1))
        if not self.num_new:
            return out
        extra = self.new_embed[(ids - self.first_new).clamp(0, self.num_new - 1)].to(out.dtype)
        return torch.where(self.is_new(ids)[..., None], extra, out)

    def logits(self, hidden: torch.Tensor, base: nn.Linear) -> torch.Tensor:
        out = base(hidden)
        if not self.num_new:
            return out
        extra = hidden @ self.new_head.to(hidden.dtype).T
        lo, hi = self.first_new, self.first_new + self.num_new
        parts = [out[..., :lo], extra] + ([out[..., hi:]] if hi < out.shape[-1] else [])
        return torch.cat(parts, dim=-1)
