"""The flow head (``CollabVLAConfig.action_head="flow"``): pi0-style conditional flow matching on the DiT."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from collabvla.config import ActionExpertConfig, CollabVLAConfig
from collabvla.errors import ConfigError
from collabvla.model.action_expert import ActionExpert
from collabvla.model.collabvla import CollabVLA
from collabvla.policy.rtc import rtc_weights
from tests.conftest import make_sample


def flow_expert(**config) -> ActionExpert:
    torch.manual_seed(0)
    return ActionExpert(ActionExpertConfig(**config), 4, 8, 4, cond_dim=32, head="flow")


def test_action_head_is_checked():
    assert CollabVLAConfig.preset("tiny").action_head == "dit"
    with pytest.raises(ConfigError, match="action_head"):
        CollabVLAConfig.preset("tiny", action_head="diffusion")
    with pytest.raises(ConfigError, match="action_bins"):
        CollabVLAConfig.preset("tiny", action_head="tokens", action_bins=1)
    with pytest.raises(ConfigError, match="flow_steps"):
        ActionExpertConfig(flow_steps=0)


def test_flow_times_follow_pis_beta_and_stay_in_range():
    expert = flow_expert()
    tau = expert.flow_times(torch.arange(100))
    assert 0.001 <= float(tau.min()) and float(tau.max()) <= 1.0 and bool((tau.diff() > 0).all())
    assert float((tau > 0.5).float().mean()) > 0.6  # Beta(1.5, 1): more weight on the noisier half


def test_the_flow_head_learns_a_conditional_chunk():
    expert = flow_expert(noise_samples=4)
    g = torch.Generator().manual_seed(0)
    latent = torch.randn(2, 4, 32, generator=g)
    chunks = torch.stack([torch.full((8, 4), 0.5), torch.full((8, 4), -0.5)])
    opt = torch.optim.Adam(expert.parameters(), lr=2e-3)
    losses = []
    for _ in range(150):
        opt.zero_grad()
        loss = expert.loss(chunks, latent, None, g)
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert np.mean(losses[-10:]) < 0.5 * np.mean(losses[:10])
    sampled = expert.sample(latent, None, torch.Generator().manual_seed(1))
    assert sampled.shape == (2, 8, 4) and float(sampled.abs().max()) <= 1.0
    assert float((sampled - chunks).abs().mean()) < 0.25  # each latent gets its own chunk back


def test_the_flow_integration_is_deterministic_for_a_seed_and_inpaints():
    expert = flow_expert().eval()
    latent, refl = torch.randn(1, 4, 32), torch.randn(1, 32)
    a = expert.sample(latent, refl, torch.Generator().manual_seed(3))
    b = expert.sample(latent, refl, torch.Generator().manual_seed(3))
    c = expert.sample(latent, refl, torch.Generator().manual_seed(4))
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert not torch.equal(expert.sample(latent, refl, torch.Generator().manual_seed(3), num_steps=3), a)
    prefix = torch.full((1, 5, 4), 0.3)
    guided = expert.sample(latent, refl, torch.Generator().manual_seed(3), prefix=prefix,
                           prefix_weights=torch.as_tensor(rtc_weights(2, 5)))
    assert torch.equal(guided[:, :2], prefix[:, :2])
    assert (guided[:, 2] - 0.3).abs().mean() < (a[:, 2] - 0.3).abs().mean()


def test_a_flow_model_trains_in_stage_1_and_round_trips(tmp_path):
    cfg = CollabVLAConfig.preset("tiny", action_head="flow")
    torch.manual_seed(0)
    model = CollabVLA(cfg)
    rng = np.random.default_rng(0)
    batch = model.processor.collate([make_sample(rng, cfg) for _ in range(2)])
    out = model(batch, torch.Generator().manual_seed(0))
    assert torch.isfinite(out["diff"]) and out["diff"] > 0
    out["loss"].backward()
    assert model.action_expert.action_out.weight.grad.abs().sum() > 0
    model.eval()
    sample = make_sample(rng, cfg)
    before = model.predict_step(sample, torch.Generator().manual_seed(5)).actions
    loaded = CollabVLA.from_pretrained(model.save_pretrained(tmp_path / "flow")).eval()
    assert loaded.config.action_head == "flow" and loaded.action_expert.head == "flow"
    after = loaded.predict_step(sample, torch.Generator().manual_seed(5)).actions
    assert torch.equal(before, after) and after.shape == (cfg.chunk_size, cfg.action_dim)
    dit = dataclasses.replace(cfg, action_head="dit")
    with pytest.raises(Exception, match="action_head"):
        CollabVLA.from_pretrained(tmp_path / "flow", expect_config=dit)
