"""OpenVLA's token head (``CollabVLAConfig.action_head="tokens"``, ``model/action_tokens.py``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from collabvla import CollabPolicy, Observation
from collabvla.config import CollabVLAConfig
from collabvla.errors import InputError
from collabvla.model.action_tokens import from_bins, quantile_edges, to_bins, uniform_edges
from collabvla.model.collabvla import CollabVLA
from tests.conftest import make_sample


def test_binning_round_trips_within_half_a_bin_and_exactly_on_repeated_values():
    rng = np.random.default_rng(0)
    actions = np.concatenate([rng.normal(0, 0.2, (2000, 3)).clip(-1, 1),
                              np.where(rng.random((2000, 1)) < 0.5, -1.0, 1.0)], axis=1)
    edges = torch.as_tensor(quantile_edges(actions, 256))
    assert edges.shape == (4, 257) and bool((edges.diff(dim=1) >= 0).all())
    values = torch.as_tensor(actions[:500])
    bins = to_bins(values, edges)
    assert int(bins.min()) >= 0 and int(bins.max()) <= 255
    back = from_bins(bins, edges)
    width = torch.stack([(edges[j, 1:] - edges[j, :-1])[bins[:, j]] for j in range(4)], dim=1)
    assert bool(((back - values.float()).abs() <= width / 2 + 1e-6).all())
    assert torch.equal(back[:, 3], values[:, 3].float())  # the gripper's +-1: exact
    dense = (edges[0, 129] - edges[0, 128]).item()  # quantile bins are narrow where actions are dense
    assert dense < 2.0 / 256
    u = torch.as_tensor(uniform_edges(2, 4))
    assert to_bins(torch.tensor([[-1.0, 0.99]]), u).tolist() == [[0, 3]]


def tokens_model(**overrides) -> CollabVLA:
    torch.manual_seed(0)
    return CollabVLA(CollabVLAConfig.preset("tiny", action_head="tokens", action_bins=16, **overrides))


def test_the_token_head_trains_on_its_action_tokens_and_not_the_dit():
    model = tokens_model()
    assert model.processor.action_token_count == 8 * 4
    rng = np.random.default_rng(0)
    samples = [make_sample(rng, model.config) for _ in range(2)]
    batch = model.processor.collate(samples)
    assert int(batch["action_slots"].sum()) == 2 * 32
    params = [p for p in model.parameters() if p.requires_grad]
    assert not any(p is q for q in model.action_expert.parameters() for p in params)  # the DiT does not train
    opt = torch.optim.AdamW(params, lr=3e-3)
    losses = []
    for _ in range(30):
        opt.zero_grad()
        out = model(batch)
        out["loss"].backward()
        opt.step()
        losses.append(out["diff"].item())
    assert losses[-1] < 0.5 * losses[0], losses
    with pytest.raises(InputError, match="warm up"):
        model(batch, frames_only=True)


def test_tokens_decode_one_at_a_time_into_chunks_and_round_trip(tmp_path):
    model = tokens_model().eval()
    model.norm_stats = {"action_bins": quantile_edges(np.random.default_rng(1).uniform(-1, 1, (500, 4)), 16).tolist()}
    sample = make_sample(np.random.default_rng(2), model.config)
    a = model.predict_step(sample).actions
    assert a.shape == (8, 4) and float(a.abs().max()) <= 1.0
    centres = (model.action_bin_edges[:, :-1] + model.action_bin_edges[:, 1:]) / 2
    assert all(bool(torch.isclose(a[:, j:j + 1].double(), centres[j][None]).any(1).all()) for j in range(4))
    loaded = CollabVLA.from_pretrained(model.save_pretrained(tmp_path / "tok")).eval()
    assert loaded.config.action_head == "tokens" and torch.equal(loaded.predict_step(sample).actions, a)
    with pytest.raises(InputError, match="token head"):
        model.teacher_forced_actions(model.processor.collate([sample]))


def test_the_policy_decodes_tokens_and_forces_the_committed_rows():
    model = tokens_model().eval()
    policy = CollabPolicy(model, human=None)
    policy.reset("pick up the cube")
    rng = np.random.default_rng(0)
    obs = [Observation(image=rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
                       proprio=rng.normal(size=8).astype(np.float32)) for _ in range(2)]
    first = policy.step(obs[0]).actions
    committed = first[4:7]
    second = policy.step(obs[1], committed=committed, frozen=2).actions
    np.testing.assert_array_equal(second[:2], committed[:2])
    assert second.shape == (8, 4) and np.isfinite(second).all()


def test_openvla_baselines():
    tiny = CollabVLAConfig.preset("tiny")
    plain, collab = tiny.with_baseline("openvla"), tiny.with_baseline("openvla_collab")
    assert plain.action_head == collab.action_head == "tokens"
    assert (plain.reflect, plain.use_ask, plain.stage2) == (False, False, False)
    assert (collab.reflect, collab.use_ask, collab.stage2) == (True, True, True)
    assert plain.lora.experts == collab.lora.experts == "shared"
