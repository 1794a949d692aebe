"""InternVL2.5 checkpoints in their original release layout -> transformers' native layout (``collabvla
convert-backbone``).

The release (``InternVLChatModel``, loaded upstream with ``trust_remote_code``) keeps the vision tower under
``vision_model.*`` with packed ``attn.qkv`` projections, the MLP projector as ``mlp1.{0,1,3}`` and the Qwen2 LM as
``language_model.{model,lm_head}.*``; its ``config.json`` nests ``vision_config`` and ``llm_config`` under
``model_type: internvl_chat``. ``InternVLForConditionalGeneration`` wants ``model.vision_tower.*`` with split
``q/k/v_proj``, ``model.multi_modal_projector.*``, ``model.language_model.*`` and ``lm_head``. This module renames
and splits the weights shard by shard (never holding more than one shard: a 4B model converts in a few GB of
memory), writes the native ``config.json``, and copies the tokenizer files, so that the result loads through
``backbone.pretrained_path`` with its own tokenizer and no remote code. Nothing is fetched.

Only Qwen2-based releases (InternVL2.5-1B/4B/38B/78B) are handled: the InternLM2-based ones pack their LM's
q/k/v too and are refused with a clear error.
"""

from __future__ import annotations

import json
import re
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from collabvla.errors import CheckpointError
from collabvla.io import atomic_folder

ORIGINAL_MODEL_TYPE = "internvl_chat"
# (pattern on the original key, replacement): applied in order, first match wins
_LAYER, _NATIVE_LAYER = r"^vision_model\.encoder\.layers\.(\d+)\.", r"model.vision_tower.encoder.layer.\1."
KEY_RULES: tuple[tuple[str, str], ...] = (
    (r"^vision_model\.embeddings\.class_embedding$", "model.vision_tower.embeddings.cls_token"),
    (r"^vision_model\.embeddings\.position_embedding$", "model.vision_tower.embeddings.position_embeddings"),
    (r"^vision_model\.embeddings\.patch_embedding\.", "model.vision_tower.embeddings.patch_embeddings.projection."),
    (_LAYER + r"ls(\d)$", _NATIVE_LAYER + r"lambda_\2"),
    (_LAYER + r"attn\.proj\.", _NATIVE_LAYER + "attention.projection_layer."),
    (_LAYER + r"attn\.(q_norm|k_norm)\.", _NATIVE_LAYER + r"attention.\2."),
    (_LAYER + r"mlp\.", _NATIVE_LAYER + "mlp."),
    (_LAYER + r"norm1\.", _NATIVE_LAYER + "layernorm_before."),
    (_LAYER + r"norm2\.", _NATIVE_LAYER + "layernorm_after."),
    (r"^mlp1\.0\.", "model.multi_modal_projector.layer_norm."),
    (r"^mlp1\.1\.", "model.multi_modal_projector.linear_1."),
    (r"^mlp1\.3\.", "model.multi_modal_projector.linear_2."),
    (r"^language_model\.model\.", "model.language_model."),
    (r"^language_model\.lm_head\.", "lm_head."),
)
QKV = re.compile(r"^vision_model\.encoder\.layers\.(\d+)\.attn\.qkv\.(weight|bias)$")
# What a release folder holds besides weights and config that the native folder keeps: the tokenizer and friends.
TOKENIZER_FILES = (
    "tokenizer.json", "tokenizer_config.json", "special_tokens_map.json", "added_tokens.json", "vocab.json",
    "merges.txt", "generation_config.json", "chat_template.json",
)
# Keys of the release's vision config that transformers' InternVLVisionConfig names otherwise or does not have.
VISION_RENAMES = {"qkv_bias": "attention_bias", "qk_normalization": "use_qk_norm"}
VISION_DROPPED = ("architectures", "auto_map", "use_flash_attn", "_name_or_path", "drop_path_rate",
                  "initializer_factor", "model_type", "transformers_version", "torch_dtype", "use_bfloat16")
TEXT_DROPPED = ("architectures", "auto_map", "_name_or_path", "attn_implementation", "transformers_version",
                "use_bfloat16", "bias", "model_type")


def is_original_layout(folder: str | Path) -> bool:
    """Whether ``folder`` holds an InternVL checkpoint in the original release layout (``internvl_chat``)."""
    path = Path(folder) / "config.json"
    if not path.is_file():
        return False
    try:
        return json.loads(path.read_text()).get("model_type") == ORIGINAL_MODEL_TYPE
    except json.JSONDecodeError:
        return False


def convert_key(key: str) -> str:
    """The native name of one original (non-qkv) weight name; ``CheckpointError`` for a name no rule knows."""
    for pattern, replacement in KEY_RULES:
        new, n = re.subn(pattern, replacement, key)
        if n:
            return new
    raise CheckpointError(f"convert-backbone: no rule for the weight {key!r} (not an InternVL2.5 Qwen2 release?)")


def convert_tensors(tensors: dict[str, torch.Tensor], vision_hidden: int) -> dict[str, torch.Tensor]:
    """One shard's tensors under native names; each packed ``attn.qkv`` (rows q, k, v) split in three."""
    out: dict[str, torch.Tensor] = {}
    for key, value in tensors.items():
        qkv = QKV.match(key)
        if qkv is None:
            out[convert_key(key)] = value
            continue
        if value.shape[0] != 3 * vision_hidden:
            raise CheckpointError(f"convert-backbone: {key} has {value.shape[0]} rows, expected 3 x {vision_hidden}")
        layer, kind = qkv.groups()
        for name, part in zip(("q_proj", "k_proj", "v_proj"), value.split(vision_hidden, dim=0), strict=True):
            out[f"model.vision_tower.encoder.layer.{layer}.attention.{name}.{kind}"] = part.contiguous()
    return out


def native_config(original: dict[str, Any]) -> dict[str, Any]:
    """transformers' ``InternVLConfig`` (as a dict) for a release's ``config.json``."""
    from transformers import InternVLConfig, InternVLVisionConfig, Qwen2Config

    llm = dict(original.get("llm_config") or {})
    if "Qwen2ForCausalLM" not in (llm.get("architectures") or ["Qwen2ForCausalLM"]):
        raise CheckpointError(
            f"convert-backbone: the LM is {llm.get('architectures')}; only Qwen2-based InternVL2.5 releases "
            "(1B, 4B, 38B, 78B) are converted"
        )
    vision = {VISION_RENAMES.get(k, k): v for k, v in (original.get("vision_config") or {}).items()
              if k not in VISION_DROPPED}
    vision["use_absolute_position_embeddings"] = True
    text = {k: v for k, v in llm.items() if k not in TEXT_DROPPED}
    select = original.get("select_layer", -1)
    config = InternVLConfig(
        vision_config=InternVLVisionConfig(**vision).to_dict(),
        text_config=Qwen2Config(**text).to_dict(),
        downsample_ratio=original.get("downsample_ratio", 0.5),
        vision_feature_layer=select,
        image_token_id=original.get("img_context_token_id") or 151667,
        tie_word_embeddings=bool(llm.get("tie_word_embeddings", False)),
    )
    data = config.to_dict()
    data["architectures"] = ["InternVLForConditionalGeneration"]
    return data


def expected_shapes(config: dict[str, Any]) -> dict[str, tuple[int, ...]]:
    """Every weight ``InternVLForConditionalGeneration`` holds for ``config`` and its shape (built on the meta
    device: no memory); a tied LM head is left out, as checkpoints leave it out."""
    from transformers import InternVLConfig, InternVLForConditionalGeneration

    with torch.device("meta"):
        model = InternVLForConditionalGeneration(InternVLConfig(**config))
    shapes = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    if model.lm_head.weight is model.get_input_embeddings().weight:
        shapes.pop("lm_head.weight", None)
    return shapes


def check_converted(found: dict[str, tuple[int, ...]], expected: dict[str, tuple[int, ...]]) -> None:
    """``CheckpointError`` unless the converted weights are exactly the native model's, shape for shape."""
    missing, unexpected = sorted(set(expected) - set(found)), sorted(set(found) - set(expected))
    if missing or unexpected:
        raise CheckpointError(
            f"convert-backbone: the converted weights do not match InternVLForConditionalGeneration (missing "
            f"{missing[:5]}{'...' if len(missing) > 5 else ''}, unexpected {unexpected[:5]})"
        )
    for key, shape in found.items():
        if shape != expected[key]:
            raise CheckpointError(f"convert-backbone: {key} has shape {shape}, the native model's is {expected[key]}")


def _shards(folder: Path) -> list[Path]:
    index = folder / "model.safetensors.index.json"
    if index.is_file():
        names = sorted(set(json.loads(index.read_text())["weight_map"].values()))
        return [folder / n for n in names]
    single = folder / "model.safetensors"
    if single.is_file():
        return [single]
    raise CheckpointError(f"convert-backbone: {str(folder)!r} has no model.safetensors(.index.json)")


def iter_converted(folder: Path, vision_hidden: int) -> Iterator[tuple[str, dict[str, torch.Tensor]]]:
    """(shard file name, its converted tensors), one shard at a time."""
    for shard in _shards(folder):
        try:
            tensors = load_file(str(shard))
        except (OSError, ValueError) as exc:
            raise CheckpointError(f"convert-backbone: cannot read {str(shard)!r} ({exc})") from None
        yield shard.name, convert_tensors(tensors, vision_hidden)


def convert_backbone(src: str | Path, dst: str | Path) -> Path:
    """Convert the release folder ``src`` into a native folder ``dst`` (written atomically); returns ``dst``."""
    src, dst = Path(src), Path(dst)
    if not is_original_layout(src):
        raise CheckpointError(
            f"convert-backbone: {str(src)!r} is not an InternVL release folder (config.json with model_type "
            f"{ORIGINAL_MODEL_TYPE!r}); a folder in transformers' native layout needs no conversion"
        )
    original = json.loads((src / "config.json").read_text())
    config = native_config(original)
    vision_hidden = int(config["vision_config"]["hidden_size"])
    tied = bool(config.get("tie_word_embeddings") or config["text_config"].get("tie_word_embeddings"))
    weight_map: dict[str, str] = {}
    shapes: dict[str, tuple[int, ...]] = {}
    with atomic_folder(dst) as tmp:
        total = 0
        for name, tensors in iter_converted(src, vision_hidden):
            if tied:  # Qwen2.5-3B ties its LM head to the embeddings: the native model keeps one of them
                tensors.pop("lm_head.weight", None)
            save_file(tensors, str(tmp / name), metadata={"format": "pt"})
            weight_map.update(dict.fromkeys(tensors, name))
            shapes.update({k: tuple(t.shape) for k, t in tensors.items()})
            total += sum(t.numel() * t.element_size() for t in tensors.values())
        check_converted(shapes, expected_shapes(config))
        if len(set(weight_map.values())) > 1 or (src / "model.safetensors.index.json").is_file():
            index = {"metadata": {"total_size": total}, "weight_map": dict(sorted(weight_map.items()))}
            (tmp / "model.safetensors.index.json").write_text(json.dumps(index, indent=2))
        (tmp / "config.json").write_text(json.dumps(config, indent=2))
        copied = [n for n in TOKENIZER_FILES if (src / n).is_file()]
        for name in copied:
            shutil.copy2(src / name, tmp / name)
        if "tokenizer_config.json" not in copied:
            raise CheckpointError(f"convert-backbone: {str(src)!r} has no tokenizer_config.json (the tokenizer)")
    return dst


__all__ = ["check_converted", "convert_backbone", "convert_key", "convert_tensors", "expected_shapes",
           "is_original_layout", "native_config"]
