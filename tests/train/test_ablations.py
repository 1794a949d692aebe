"""Ablations of Sec. 4 as named configs: they differ exactly where they should, and each trains into a
checkpoint that ``CollabVLA.from_pretrained`` loads (No-Tuning: stage 1 only)."""

from __future__ import annotations

import pytest

from collabvla import CollabVLA
from collabvla.config import ABLATIONS
from collabvla.errors import ConfigError
from collabvla.train.stages import fresh_model, prepare_model
from collabvla.train.trainer import train
from tests.train.helpers import make_dataset, small_config, small_train_config

EXPECTED_DIFF = {  # No-Tuning, No-Ref and No-MoE do not ask either (Table 2's note)
    "no_tuning": {"stage2": False, "use_ask": False},
    "no_ref": {"reflection_data": False, "use_ask": False},
    "no_film": {"action_expert.use_film": False},
    "no_ask": {"use_ask": False},
    "no_moe": {"lora.experts": "shared", "use_ask": False},
    "no_mg": {"multimodal_goals": False},
}


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


def test_every_ablation_is_covered():
    assert set(EXPECTED_DIFF) == set(ABLATIONS) - {"none"}


@pytest.mark.parametrize("ablation", sorted(EXPECTED_DIFF))
def test_ablation_config_differs_exactly_where_it_should(ablation):
    base = _flat(small_config().to_dict())
    changed = _flat(small_config().with_ablation(ablation).to_dict())
    diff = {k: v for k, v in changed.items() if base[k] != v}
    assert diff == {"ablation": ablation, **EXPECTED_DIFF[ablation]}


@pytest.mark.parametrize("ablation", sorted(EXPECTED_DIFF))
def test_ablation_trains_into_a_loadable_checkpoint(tmp_path, ablation):
    config = small_config().with_ablation(ablation)
    dataset = make_dataset(config, 4)
    model = fresh_model(config, 1, norm_stats=dataset.norm_stats)
    names = {n for n, _ in model.named_parameters()}
    base_names = {n for n, _ in fresh_model(small_config(), 1).named_parameters()}
    if ablation == "no_film":
        assert {n for n in base_names - names} and all(".film." in n for n in base_names - names)
    elif ablation == "no_moe":
        assert not any(".experts.control." in n or ".experts.reflection." in n or ".expert_gate." in n for n in names)
        assert any(".experts.shared." in n for n in names)
    else:
        assert names == base_names

    s1 = train(model, dataset, small_train_config(1, steps=1), tmp_path / "s1")
    loaded = CollabVLA.from_pretrained(s1.model_dir)
    assert loaded.config == config and loaded.stage == 1
    if not config.stage2:
        with pytest.raises(ConfigError, match="no stage 2"):
            prepare_model(config, 2, init=s1.model_dir, norm_stats=dataset.norm_stats)
        return
    stage2 = prepare_model(config, 2, init=s1.model_dir, norm_stats=dataset.norm_stats)
    s2 = train(stage2, dataset, small_train_config(2, steps=1), tmp_path / "s2")
    loaded = CollabVLA.from_pretrained(s2.model_dir, expect_config=config)
    assert loaded.stage == 2 and loaded.norm_stats == dataset.norm_stats
