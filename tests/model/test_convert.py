"""``collabvla convert-backbone``: an InternVL2.5 checkpoint in the original release layout, written here by hand
(``InternVLChatModel``'s names and packed qkv), converted into transformers' native layout and loaded."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file
from transformers import InternVLForConditionalGeneration

from collabvla import CollabVLA
from collabvla.cli import main
from collabvla.config import CollabVLAConfig
from collabvla.errors import CheckpointError
from collabvla.model.backbone import build_backbone
from collabvla.model.convert import convert_backbone
from collabvla.model.tokenizer import build_offline_tokenizer
from tests.conftest import make_sample

VISION, TEXT, LAYERS, IMAGE, PATCH = 96, 128, 2, 64, 8


def release_weights(vocab: int) -> dict[str, torch.Tensor]:
    """Random weights under the release's own names and shapes (InternViT + mlp1 + Qwen2)."""
    g = torch.Generator().manual_seed(0)

    def r(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=g) * 0.05

    w = {
        "vision_model.embeddings.class_embedding": r(1, 1, VISION),
        "vision_model.embeddings.patch_embedding.weight": r(VISION, 3, PATCH, PATCH),
        "vision_model.embeddings.patch_embedding.bias": r(VISION),
        "vision_model.embeddings.position_embedding": r(1, (IMAGE // PATCH) ** 2 + 1, VISION),
        "mlp1.0.weight": 1 + r(4 * VISION), "mlp1.0.bias": r(4 * VISION),
        "mlp1.1.weight": r(TEXT, 4 * VISION), "mlp1.1.bias": r(TEXT),
        "mlp1.3.weight": r(TEXT, TEXT), "mlp1.3.bias": r(TEXT),
        "language_model.model.embed_tokens.weight": r(vocab, TEXT),
        "language_model.model.norm.weight": 1 + r(TEXT),
        "language_model.lm_head.weight": r(vocab, TEXT),
    }
    for i in range(LAYERS):
        v = f"vision_model.encoder.layers.{i}."
        w |= {v + "ls1": r(VISION), v + "ls2": r(VISION),
              v + "attn.qkv.weight": r(3 * VISION, VISION), v + "attn.qkv.bias": r(3 * VISION),
              v + "attn.proj.weight": r(VISION, VISION), v + "attn.proj.bias": r(VISION),
              v + "mlp.fc1.weight": r(2 * VISION, VISION), v + "mlp.fc1.bias": r(2 * VISION),
              v + "mlp.fc2.weight": r(VISION, 2 * VISION), v + "mlp.fc2.bias": r(VISION),
              v + "norm1.weight": 1 + r(VISION), v + "norm1.bias": r(VISION),
              v + "norm2.weight": 1 + r(VISION), v + "norm2.bias": r(VISION)}
        t = f"language_model.model.layers.{i}."
        w |= {t + "self_attn.q_proj.weight": r(TEXT, TEXT), t + "self_attn.q_proj.bias": r(TEXT),
              t + "self_attn.k_proj.weight": r(TEXT // 2, TEXT), t + "self_attn.k_proj.bias": r(TEXT // 2),
              t + "self_attn.v_proj.weight": r(TEXT // 2, TEXT), t + "self_attn.v_proj.bias": r(TEXT // 2),
              t + "self_attn.o_proj.weight": r(TEXT, TEXT),
              t + "mlp.gate_proj.weight": r(3 * TEXT, TEXT), t + "mlp.up_proj.weight": r(3 * TEXT, TEXT),
              t + "mlp.down_proj.weight": r(TEXT, 3 * TEXT),
              t + "input_layernorm.weight": 1 + r(TEXT), t + "post_attention_layernorm.weight": 1 + r(TEXT)}
    return w


def release_config(vocab: int) -> dict:
    """A config.json as the release writes it (InternVLChatConfig), at the tiny size."""
    return {
        "architectures": ["InternVLChatModel"], "model_type": "internvl_chat", "downsample_ratio": 0.5,
        "select_layer": -1, "template": "internvl2_5", "ps_version": "v2", "force_image_size": IMAGE,
        "vision_config": {
            "architectures": ["InternVisionModel"], "model_type": "intern_vit_6b", "hidden_size": VISION,
            "image_size": IMAGE, "patch_size": PATCH, "intermediate_size": 2 * VISION, "num_attention_heads": 4,
            "num_hidden_layers": LAYERS, "qkv_bias": True, "qk_normalization": False, "layer_norm_eps": 1e-6,
            "norm_type": "layer_norm", "hidden_act": "gelu", "drop_path_rate": 0.0, "initializer_factor": 1.0,
            "use_flash_attn": False, "num_channels": 3,
        },
        "llm_config": {
            "architectures": ["Qwen2ForCausalLM"], "model_type": "qwen2", "hidden_size": TEXT,
            "intermediate_size": 3 * TEXT, "num_attention_heads": 4, "num_key_value_heads": 2,
            "num_hidden_layers": LAYERS, "vocab_size": vocab, "max_position_embeddings": 2048,
            "rope_theta": 10000.0, "rms_norm_eps": 1e-6, "tie_word_embeddings": False, "hidden_act": "silu",
            "torch_dtype": "bfloat16",
        },
    }


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    """A release folder with its weights in two shards and an index, as the 4B release ships them."""
    folder = tmp_path_factory.mktemp("release") / "InternVL2_5-tiny"
    folder.mkdir()
    tok = build_offline_tokenizer(1024)
    tok.save_pretrained(folder)
    weights = release_weights(len(tok))
    names = sorted(weights)
    shards = {"model-00001-of-00002.safetensors": names[: len(names) // 2],
              "model-00002-of-00002.safetensors": names[len(names) // 2 :]}
    for shard, keys in shards.items():
        save_file({k: weights[k] for k in keys}, str(folder / shard))
    index = {"metadata": {}, "weight_map": {k: s for s, keys in shards.items() for k in keys}}
    (folder / "model.safetensors.index.json").write_text(json.dumps(index))
    (folder / "config.json").write_text(json.dumps(release_config(len(tok))))
    return folder, weights


def test_every_release_weight_lands_on_its_native_name(release, tmp_path):
    src, weights = release
    dst = convert_backbone(src, tmp_path / "native")
    model, info = InternVLForConditionalGeneration.from_pretrained(dst, local_files_only=True, output_loading_info=True)
    assert not info["missing_keys"] and not info["unexpected_keys"] and not info["mismatched_keys"]
    state = model.state_dict()
    assert sum(v.numel() for v in state.values()) == sum(v.numel() for v in weights.values())
    for i in range(LAYERS):
        qkv = weights[f"vision_model.encoder.layers.{i}.attn.qkv.weight"]
        attn = f"model.vision_tower.encoder.layer.{i}.attention."
        for j, name in enumerate(("q_proj", "k_proj", "v_proj")):  # the packed rows are q, k, v in that order
            torch.testing.assert_close(state[attn + name + ".weight"], qkv[j * VISION : (j + 1) * VISION])
        torch.testing.assert_close(state[attn + "projection_layer.weight"],
                                   weights[f"vision_model.encoder.layers.{i}.attn.proj.weight"])
        torch.testing.assert_close(state[f"model.vision_tower.encoder.layer.{i}.lambda_2"],
                                   weights[f"vision_model.encoder.layers.{i}.ls2"])
    pairs = {"model.vision_tower.embeddings.cls_token": "vision_model.embeddings.class_embedding",
             "model.multi_modal_projector.layer_norm.weight": "mlp1.0.weight",
             "model.multi_modal_projector.linear_2.weight": "mlp1.3.weight",
             "model.language_model.layers.1.mlp.down_proj.weight": "language_model.model.layers.1.mlp.down_proj.weight",
             "lm_head.weight": "language_model.lm_head.weight"}
    for native, original in pairs.items():
        torch.testing.assert_close(state[native], weights[original])
    assert model.config.vision_config.attention_bias and model.config.vision_feature_layer == -1
    assert len(load_file(str(dst / "model-00002-of-00002.safetensors"))) > 0  # the shards are kept


def test_the_converted_folder_is_a_collabvla_backbone_with_its_own_tokenizer(release, tmp_path):
    src, _ = release
    dst = tmp_path / "native"
    assert main(["convert-backbone", str(src), str(dst)]) == 0
    base = CollabVLAConfig.preset("tiny")
    text = dataclasses.replace(base.backbone.text, num_layers=LAYERS)
    cfg = dataclasses.replace(base, backbone=dataclasses.replace(
        base.backbone, pretrained_path=str(dst), text=text, train_vision=False, train_embeddings=False))
    model = CollabVLA(cfg).eval()
    assert model.base_vocab_size == len(build_offline_tokenizer(1024))
    prediction = model.predict_step(make_sample(np.random.default_rng(0), cfg), torch.Generator().manual_seed(0))
    assert prediction.actions.shape == (cfg.chunk_size, cfg.action_dim) and torch.isfinite(prediction.actions).all()


def test_the_release_layout_is_refused_where_the_native_one_is_expected(release, tmp_path, capsys):
    src, weights = release
    cfg = CollabVLAConfig.preset("tiny")
    cfg = dataclasses.replace(cfg, backbone=dataclasses.replace(cfg.backbone, pretrained_path=str(src)))
    with pytest.raises(CheckpointError, match="convert-backbone"):
        build_backbone(cfg, 1024)
    assert main(["convert-backbone", str(tmp_path), str(tmp_path / "out")]) == 2
    assert "not an InternVL release folder" in capsys.readouterr().err
    odd = tmp_path / "odd"
    odd.mkdir()
    (odd / "config.json").write_text(json.dumps(release_config(8)))
    save_file({"vision_model.surprise.weight": torch.zeros(1)}, str(odd / "model.safetensors"))
    with pytest.raises(CheckpointError, match="no rule for the weight 'vision_model.surprise.weight'"):
        convert_backbone(odd, tmp_path / "odd-out")
    assert not (tmp_path / "odd-out").exists()  # nothing half-written
    partial = tmp_path / "partial"
    partial.mkdir()
    (partial / "config.json").write_text((src / "config.json").read_text())
    (partial / "tokenizer_config.json").write_text((src / "tokenizer_config.json").read_text())
    save_file({k: v for k, v in weights.items() if "lm_head" not in k}, str(partial / "model.safetensors"))
    with pytest.raises(CheckpointError, match=r"missing \['lm_head.weight'\]"):
        convert_backbone(partial, tmp_path / "partial-out")


def test_a_tied_lm_head_is_kept_once(release, tmp_path):
    """Qwen2.5-3B (InternVL2.5-4B's LM) ties its head to the embeddings."""
    src, weights = release
    tied = tmp_path / "tied"
    tied.mkdir()
    config = release_config(weights["language_model.lm_head.weight"].shape[0])
    config["llm_config"]["tie_word_embeddings"] = True
    (tied / "config.json").write_text(json.dumps(config))
    (tied / "tokenizer_config.json").write_text((src / "tokenizer_config.json").read_text())
    (tied / "tokenizer.json").write_text((src / "tokenizer.json").read_text())
    save_file(weights, str(tied / "model.safetensors"))
    dst = convert_backbone(tied, tmp_path / "tied-native")
    assert "lm_head.weight" not in load_file(str(dst / "model.safetensors"))
    model = InternVLForConditionalGeneration.from_pretrained(dst, local_files_only=True)
    assert model.lm_head.weight is model.get_input_embeddings().weight
    torch.testing.assert_close(model.lm_head.weight, weights["language_model.model.embed_tokens.weight"])
