"""The real ``from_pretrained(local_dir)`` path of the backbone, on an InternVL we save ourselves."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
from transformers import InternVLForConditionalGeneration

from collabvla import CollabVLA
from collabvla.model.backbone import internvl_config
from collabvla.model.tokenizer import build_offline_tokenizer
from tests.conftest import make_sample


def test_backbone_and_tokenizer_load_from_a_local_folder(tiny_config, tmp_path):
    tok = build_offline_tokenizer(tiny_config.backbone.tokenizer_vocab_size)
    torch.manual_seed(0)
    hf = InternVLForConditionalGeneration(internvl_config(tiny_config, len(tok)))
    folder = tmp_path / "internvl-local"
    hf.save_pretrained(folder)
    tok.save_pretrained(folder)
    cfg = dataclasses.replace(
        tiny_config, backbone=dataclasses.replace(tiny_config.backbone, pretrained_path=str(folder))
    )
    model = CollabVLA(cfg)
    w = model.language_model.layers[1].mlp.down_proj.weight
    assert torch.equal(w, hf.model.language_model.layers[1].mlp.down_proj.weight)
    assert model.tokenizer.convert_tokens_to_ids("[ACT]") == len(tok) + 2  # added after the base vocabulary
    # the checkpoint keeps only what is not the pretrained W0, and reloads on top of the local backbone
    model.set_stage(2)
    model.eval()
    ckpt = model.save_pretrained(tmp_path / "ckpt")
    assert (ckpt / "model.safetensors").stat().st_size < 0.8 * sum(p.numel() * 4 for p in model.parameters())
    loaded = CollabVLA.from_pretrained(ckpt).eval()
    sample = make_sample(np.random.default_rng(1), cfg)
    a = model.predict_step(sample, generator=torch.Generator().manual_seed(0)).actions
    b = loaded.predict_step(sample, generator=torch.Generator().manual_seed(0)).actions
    assert torch.equal(a, b)
