"""The model's dtype (``CollabVLAConfig.dtype``), attention kernel and gradient checkpointing (docs/model.md,
"Dtype, attention and memory")."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from collabvla import CollabPolicy, Observation
from collabvla.config import CollabVLAConfig
from collabvla.errors import ConfigError
from collabvla.model.collabvla import CollabVLA
from tests.conftest import conv_config, make_sample, random_action_frames

FLOAT32_MODULES = ("ask_head.", "localisation_head.")  # kept in float32 in a bfloat16 model


def recipe_config(**overrides) -> CollabVLAConfig:
    """``tiny`` with what the benchmark's stage 1 switches on (conv reader, goal reader, gates, keypoints)."""
    cfg = conv_config(CollabVLAConfig.preset("tiny"))
    cfg = dataclasses.replace(
        cfg,
        action_expert=dataclasses.replace(cfg.action_expert, goal_reader=True, condition_gate=True),
        loss=dataclasses.replace(cfg.loss, keypoints=5.0),
    )
    return dataclasses.replace(cfg, **overrides)


def batch_for(model: CollabVLA, seed: int = 0) -> dict[str, torch.Tensor]:
    rng = np.random.default_rng(seed)
    samples = [make_sample(rng, model.config, tip="the red cube", ask=float(i % 2), goal_images=i % 2)
               for i in range(4)]
    for s in samples:
        frames = random_action_frames(rng, model.config, 3)
        keypoints = rng.uniform(0, 1, (3, 2, 3)).astype(np.float32)
        s.action_frames = (*frames, keypoints, np.array(["pick up the cube", "stack it", "the red one"], dtype=object))
    return model.processor.collate(samples)


def test_dtype_and_attention_kernel_are_checked():
    with pytest.raises(ConfigError, match="dtype"):
        CollabVLAConfig.preset("tiny", dtype="float16")
    backbone = CollabVLAConfig.preset("tiny").backbone
    with pytest.raises(ConfigError, match="attn_implementation"):
        dataclasses.replace(backbone, attn_implementation="flash")


def test_a_bfloat16_model_keeps_its_heads_and_losses_in_float32():
    torch.manual_seed(0)
    model = CollabVLA(recipe_config(dtype="bfloat16"))
    assert model.dtype == torch.bfloat16
    for name, p in model.named_parameters():
        want = torch.float32 if name.startswith(FLOAT32_MODULES) else torch.bfloat16
        assert p.dtype == want, name
    batch = batch_for(model)
    out = model(batch)
    for key, value in out.items():
        assert value.dtype == torch.float32 and torch.isfinite(value), key
    assert out["frames"] > 0 and out["keypoints"] > 0
    model.set_stage(2)
    out = model(batch)
    assert all(v.dtype == torch.float32 and torch.isfinite(v) for v in out.values())
    out["loss"].backward()
    assert model.ask_head.net[1].weight.grad.dtype == torch.float32


def test_a_bfloat16_tiny_model_trains_and_samples_finite_actions():
    torch.manual_seed(0)
    model = CollabVLA(recipe_config(dtype="bfloat16"))
    batch = batch_for(model)
    params = [p for p in model.parameters() if p.requires_grad]
    optimiser = torch.optim.AdamW(params, lr=3e-3)
    generator = torch.Generator().manual_seed(0)
    losses = []
    for _ in range(4):  # a bfloat16 backward on a CPU is slow (~4 s here)
        generator.manual_seed(0)  # the same noise each step: the loss falls only by learning
        optimiser.zero_grad()
        loss = model(batch, generator)["loss"]
        loss.backward()
        optimiser.step()
        losses.append(loss.item())
    assert np.isfinite(losses).all() and losses[-1] < 0.9 * losses[0], losses
    policy = CollabPolicy(model.eval(), human=None)
    policy.reset("pick up the red cube")
    rng = np.random.default_rng(1)
    result = policy.step(Observation(image=rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
                                     proprio=rng.normal(size=8).astype(np.float32)))
    assert result.actions.dtype == np.float32 and result.actions.shape == (model.config.chunk_size, 4)
    assert np.isfinite(result.actions).all() and np.abs(result.actions).max() <= 1.0 + 1e-6


def test_stage_0_runs_in_bfloat16():
    torch.manual_seed(0)
    model = CollabVLA(recipe_config(dtype="bfloat16"))
    model.set_stage(0)
    batch = batch_for(model)
    batch["objects"] = torch.tensor([[[0.3, 0.4, 0.1, 0.1, 2.0], [0.7, 0.6, 0.1, 0.2, 5.0]]]).repeat(4, 1, 1)
    batch["objects_mask"] = torch.ones(4, 2, dtype=torch.bool)
    out = model(batch)
    assert out["loc"].dtype == torch.float32 and torch.isfinite(out["loss"])
    out["loss"].backward()
    assert model.backbone.model.vision_tower.embeddings.patch_embeddings.projection.weight.grad is not None


def test_a_float32_checkpoint_loads_into_bfloat16_and_back(tmp_path):
    torch.manual_seed(0)
    model = CollabVLA(recipe_config())
    model.save_pretrained(tmp_path / "f32")
    half = CollabVLA.from_pretrained(tmp_path / "f32", dtype="bfloat16")
    assert half.config.dtype == "bfloat16" and half.dtype == torch.bfloat16
    f32, bf16 = model.state_dict(), half.state_dict()
    for key, value in f32.items():
        if value.is_floating_point():
            torch.testing.assert_close(bf16[key].float(), value, rtol=1e-2, atol=1e-2, msg=key)
    half.save_pretrained(tmp_path / "bf16")
    back = CollabVLA.from_pretrained(tmp_path / "bf16", dtype="float32")
    assert back.dtype == torch.float32
    for key, value in back.state_dict().items():
        if value.is_floating_point():
            assert value.dtype == torch.float32, key
            torch.testing.assert_close(value, bf16[key].float(), rtol=0, atol=0, msg=key)  # exact upcast
    # a training run that asks for bfloat16 resumes a float32 init (expect_config carries the dtype)
    again = CollabVLA.from_pretrained(tmp_path / "f32", expect_config=recipe_config(dtype="bfloat16"))
    assert again.dtype == torch.bfloat16


@pytest.mark.parametrize("stage", [1, 2])
def test_gradient_checkpointing_keeps_losses_and_gradients(stage):
    """Recomputed layers route their experts as the original forward did, gated stage 2 included."""
    grads = []
    for checkpointing in (False, True):
        cfg = recipe_config()
        cfg = dataclasses.replace(cfg, backbone=dataclasses.replace(cfg.backbone, gradient_checkpointing=checkpointing))
        torch.manual_seed(0)
        model = CollabVLA(cfg)
        model.set_stage(stage)
        with torch.no_grad():  # open the reflection expert and the gates so that stage 2's routing matters
            for p in model.expert_parameters("reflection"):
                p.normal_(std=0.05)
        model.train()
        batch = batch_for(model)
        out = model(batch, torch.Generator().manual_seed(0))
        out["loss"].backward()
        grads.append((float(out["loss"]), {n: p.grad.clone() for n, p in model.named_parameters()
                                           if p.grad is not None and (".experts." in n or ".expert_gate." in n)}))
    (loss_plain, plain), (loss_ckpt, ckpt) = grads
    assert loss_ckpt == pytest.approx(loss_plain, rel=1e-5)
    assert plain.keys() == ckpt.keys() and plain
    for name in plain:
        torch.testing.assert_close(ckpt[name], plain[name], rtol=1e-4, atol=1e-6, msg=name)
