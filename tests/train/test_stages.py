"""Per stage, which parameters change under real optimizer steps and which stay bit-identical (Sec. 3.4)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from collabvla import CollabVLA
from collabvla.config import LossWeights
from collabvla.errors import CheckpointError, ConfigError
from collabvla.train.stages import ParameterGroups, fresh_model, prepare_model
from collabvla.train.trainer import TrainConfig, train
from tests.train.helpers import make_dataset, small_config

# Name fragments of each part of the model.
CONTROL, REFLECTION, SHARED, GATE = ".experts.control.", ".experts.reflection.", ".experts.shared.", ".expert_gate."
STAGE1_PARTS = (
    "action_expert.",
    "act_queries.",
    "proprio_encoder.",
    "tokens.",
    "backbone.model.vision_tower.",
    "backbone.model.multi_modal_projector.",
    "backbone.model.language_model.embed_tokens.",  # tiny's random word embeddings (train_embeddings)
)


def _snapshot(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {n: p.detach().clone() for n, p in model.named_parameters()}


def _changed(model: torch.nn.Module, before: dict[str, torch.Tensor]) -> set[str]:
    return {n for n, p in model.named_parameters() if not torch.equal(p.detach(), before[n])}


def _expected_stage1(name: str, experts: str) -> bool:
    lora = (SHARED if experts == "shared" else CONTROL) in name
    return lora or name.startswith(STAGE1_PARTS)


def _expected_stage2(name: str, experts: str) -> bool:
    if experts == "shared":
        return SHARED in name or name.startswith("ask_head.")
    return CONTROL in name or REFLECTION in name or GATE in name or name.startswith("ask_head.")


def _train(model, dataset, tmp_path, stage, steps=3):
    cfg = TrainConfig(stage=stage, steps=steps, batch_size=4, lr=1e-3, warmup_steps=0, progress=False, plot=False)
    return train(model, dataset, cfg, tmp_path / f"s{stage}")


@pytest.mark.parametrize("ablation", ["none", "no_moe"])
def test_each_stage_changes_exactly_its_parameters(tmp_path, ablation):
    config = small_config().with_ablation(ablation)
    experts = config.lora.experts
    dataset = make_dataset(config, 8)

    model = fresh_model(config, 1, norm_stats=dataset.norm_stats)
    groups = ParameterGroups.of(model)
    assert set(groups.trainable) == {n for n in groups.trainable + groups.frozen if _expected_stage1(n, experts)}
    before = _snapshot(model)
    result = _train(model, dataset, tmp_path, 1)
    changed = _changed(model, before)
    assert changed == set(groups.trainable)  # every trained tensor moved; every other one is bit-identical
    assert not any(REFLECTION in n or GATE in n or n.startswith("ask_head.") for n in changed)
    assert not any(
        n in changed
        for n in model.base_parameter_names()
        if "vision_tower" not in n and "projector" not in n and "embed_tokens" not in n
    )

    stage2 = prepare_model(config, 2, init=result.model_dir, norm_stats=dataset.norm_stats)
    for name, tensor in stage2.state_dict().items():  # stage 2 starts from exactly the stage-1 weights
        assert torch.equal(tensor, model.state_dict()[name]), name
    groups2 = ParameterGroups.of(stage2)
    assert set(groups2.trainable) == {n for n in groups2.trainable + groups2.frozen if _expected_stage2(n, experts)}
    before = _snapshot(stage2)
    _train(stage2, dataset, tmp_path, 2)
    changed = _changed(stage2, before)
    assert changed == set(groups2.trainable)
    assert not any(n.startswith(("action_expert.", "act_queries.", "proprio_encoder.", "tokens.")) for n in changed)
    assert not changed & stage2.base_parameter_names()


def test_ask_loss_reaches_only_the_ask_head():
    config = small_config()
    dataset = make_dataset(config, 4)
    model = fresh_model(config, 2, norm_stats=dataset.norm_stats)
    out = model(model.processor.collate(dataset.samples))
    out["ask"].backward()
    touched = {n for n, p in model.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
    assert touched and all(n.startswith("ask_head.") for n in touched)


def _keep(model, samples, seed=0):
    return model(model.processor.collate(samples), generator=torch.Generator().manual_seed(seed))["keep"]


def test_stage2_keep_loss_reaches_only_what_stage2_trains():
    """keep_act: stage 2's L_diff on manipulation rows trains the LoRA experts through the frozen DiT; the DiT,
    the [ACT] queries, the backbone and the ask head get no gradient from it."""
    config = small_config()
    assert config.loss.keep_act > 0 and LossWeights().keep_act == 0  # on in tiny; eq. 7 as written by default
    dataset = make_dataset(config, 4)
    model = fresh_model(config, 2, norm_stats=dataset.norm_stats)
    keep = _keep(model, dataset.samples)
    assert keep > 0
    keep.backward()
    touched = {n for n, p in model.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
    assert any(CONTROL in n for n in touched) and any(REFLECTION in n for n in touched)
    assert all(CONTROL in n or REFLECTION in n or GATE in n for n in touched)
    assert all(p.grad is None for p in model.action_expert.parameters())


def test_stage2_keep_loss_reads_only_the_imitated_rows():
    """Rows with ``imitate=False`` (reflection and LLaVA rows) never feed L_diff; a marked row does."""
    config = small_config()
    samples = make_dataset(config, 3, same_length=True).samples
    samples = [dataclasses.replace(s, imitate=i != 1) for i, s in enumerate(samples)]
    model = fresh_model(config, 2, norm_stats=make_dataset(config, 1).norm_stats).eval()
    with torch.no_grad():
        base = _keep(model, samples)
        other = [dataclasses.replace(s, actions=-s.actions) if i == 1 else s for i, s in enumerate(samples)]
        assert torch.equal(_keep(model, other), base)
        zeroed = dataclasses.replace(samples[0], actions=np.zeros_like(samples[0].actions))
        marked = [zeroed, *samples[1:]]
        assert not torch.equal(_keep(model, marked), base)
        none = [dataclasses.replace(s, imitate=False) for s in samples]
        assert _keep(model, none) == 0


def test_stage2_without_keep_is_eq7():
    config = small_config(loss=LossWeights(keep_act=0.0))
    dataset = make_dataset(config, 4)
    model = fresh_model(config, 2, norm_stats=dataset.norm_stats)
    with torch.no_grad():
        out = model(model.processor.collate(dataset.samples))
    assert out["keep"] == 0
    torch.testing.assert_close(out["loss"], out["ref"] + out["ask"])


def test_stage2_needs_a_stage1_checkpoint_of_the_same_config(tmp_path):
    config = small_config()
    dataset = make_dataset(config, 4)
    with pytest.raises(CheckpointError, match="stage-1 checkpoint"):
        prepare_model(config, 2, norm_stats=dataset.norm_stats)
    stage1 = fresh_model(config, 1, norm_stats=dataset.norm_stats)
    stage1.save_pretrained(tmp_path / "s1")
    with pytest.raises(CheckpointError, match="another config: .*action_expert.use_film: expected False, found True"):
        prepare_model(config.with_ablation("no_film"), 2, init=tmp_path / "s1")
    other = dict(dataset.norm_stats)
    other["action"] = dict(other["action"], max=[2.0] * config.action_dim)
    with pytest.raises(CheckpointError, match="normalisation statistics"):
        prepare_model(config, 2, init=tmp_path / "s1", norm_stats=other)
    stage2 = prepare_model(config, 2, init=tmp_path / "s1", norm_stats=dataset.norm_stats)
    assert stage2.stage == 2 and stage2.norm_stats == dataset.norm_stats
    stage2.save_pretrained(tmp_path / "s2")
    with pytest.raises(CheckpointError, match="stage-2 checkpoint"):
        prepare_model(config, 2, init=tmp_path / "s2")
    with pytest.raises(CheckpointError, match="no such folder|missing config.json"):
        prepare_model(config, 2, init=tmp_path / "nothing")


def test_no_tuning_has_no_stage2(tmp_path):
    config = small_config().with_ablation("no_tuning")
    with pytest.raises(ConfigError, match="no stage 2"):
        fresh_model(config, 2)
    model = fresh_model(config, 1)
    model.save_pretrained(tmp_path / "s1")
    with pytest.raises(ConfigError, match="no stage 2"):
        prepare_model(config, 2, init=tmp_path / "s1")
    assert isinstance(CollabVLA.from_pretrained(tmp_path / "s1"), CollabVLA)
