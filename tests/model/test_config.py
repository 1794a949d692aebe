"""Configs: presets, ablations, serialisation, and the full-size preset built on the meta device."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from collabvla.config import ABLATIONS, CollabVLAConfig
from collabvla.errors import ConfigError


def test_presets_and_contract_fields():
    cfg = CollabVLAConfig.preset("tiny")
    for name in ("image_size", "proprio_dim", "action_dim", "chunk_size", "num_act_queries"):
        assert getattr(cfg, name) > 0
    assert 64 <= cfg.image_size <= 128
    assert set(CollabVLAConfig.presets()) >= {"tiny", "internvl2_5_4b"}
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.image_size = 3  # type: ignore[misc]


def test_unknown_preset_lists_valid_ones():
    with pytest.raises(ConfigError, match="tiny") as err:
        CollabVLAConfig.preset("huge")
    assert "internvl2_5_4b" in str(err.value) and "huge" in str(err.value)


def test_overrides_and_validation():
    assert CollabVLAConfig.preset("tiny", proprio_dim=9).proprio_dim == 9
    with pytest.raises(ConfigError, match="proprio_dim"):
        CollabVLAConfig.preset("tiny", proprio_dim=0)
    with pytest.raises(ConfigError, match="image_size"):
        CollabVLAConfig.preset("tiny", image_size=60)


def test_json_round_trip_and_unknown_keys():
    cfg = CollabVLAConfig.preset("internvl2_5_4b").with_ablation("no_moe")
    assert CollabVLAConfig.from_json(cfg.to_json()) == cfg
    data = cfg.to_dict()
    data["lora"]["bogus"] = 1
    with pytest.raises(ConfigError, match="lora"):
        CollabVLAConfig.from_dict(data)


def test_ablations_change_exactly_their_switch():
    base = CollabVLAConfig.preset("tiny")
    expected = {
        "no_tuning": {"stage2": False, "use_ask": False},  # Table 2's note: these three do not ask
        "no_ref": {"reflection_data": False, "use_ask": False},
        "no_film": {"action_expert": dataclasses.replace(base.action_expert, use_film=False)},
        "no_ask": {"use_ask": False},
        "no_moe": {"lora": dataclasses.replace(base.lora, experts="shared"), "use_ask": False},
        "no_mg": {"multimodal_goals": False},
    }
    assert set(expected) == set(ABLATIONS) - {"none"}
    for name, changes in expected.items():
        assert base.with_ablation(name) == dataclasses.replace(base, ablation=name, **changes)
    with pytest.raises(ConfigError, match="no_such"):
        base.with_ablation("no_such")


def test_full_size_preset_builds_on_meta_device():
    from transformers import InternVLForConditionalGeneration

    from collabvla.model.backbone import internvl_config, tokens_per_image

    cfg = CollabVLAConfig.preset("internvl2_5_4b")
    hf = internvl_config(cfg, cfg.backbone.text.vocab_size)
    with torch.device("meta"):
        backbone = InternVLForConditionalGeneration(hf)
    n = sum(p.numel() for p in backbone.parameters())
    assert 3.5e9 < n < 4.2e9, n  # InternVL2.5-4B: ~3.7B parameters
    assert tokens_per_image(backbone, cfg.image_size) == 256  # 448 px, patch 14, pixel shuffle 0.5
    assert all(p.device.type == "meta" for p in backbone.parameters())


def test_detached_labelled_keypoints_need_the_keypoint_label():
    cfg = CollabVLAConfig.preset("tiny")
    detached = dataclasses.replace(cfg.action_expert, detach_labelled_keypoints=True)
    with pytest.raises(ConfigError, match="detach_labelled_keypoints: needs loss.keypoints"):
        dataclasses.replace(cfg, action_expert=detached)
    ok = dataclasses.replace(cfg, action_expert=detached, loss=dataclasses.replace(cfg.loss, keypoints=5.0))
    assert ok.action_expert.detach_labelled_keypoints
