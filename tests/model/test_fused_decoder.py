"""The fused decoder computes what transformers' Qwen2 layers compute on the merged weights."""

from __future__ import annotations

import pytest
import torch

from collabvla.model.fused_decoder import FusedDecoder


def _prefill(model, fuse, seed=0):
    torch.manual_seed(seed)
    cfg = model.config
    ids = model.processor.context_ids("put the red cube on the plate", 0, None)
    features = torch.randn(2, model.processor.tokens_per_image, model.hidden_size)  # [PAST] and [NOW]
    proprio = torch.randn(cfg.proprio_dim)
    return model.prefill(ids, features, proprio, merge_experts=True, fuse=fuse)


def test_tiny_decodes_on_the_fused_decoder(live_model):
    fused = _prefill(live_model, fuse=True)
    assert fused.fused is not None and fused.cache is None and fused.routing.merged is None
    assert _prefill(live_model, fuse=False).fused is None
    ids = live_model.processor.context_ids("open the drawer", 0, None)
    features = torch.randn(2, live_model.processor.tokens_per_image, live_model.hidden_size)
    proprio = torch.zeros(live_model.config.proprio_dim)
    unmerged = live_model.prefill(ids, features, proprio, merge_experts=False, fuse=True)
    assert unmerged.fused is None  # nothing merged: nothing to fuse, transformers' forward decodes


@pytest.mark.parametrize("stage", [1, 2])
def test_fused_hidden_states_equal_transformers_forward(live_model, stage):
    """One token at a time, then blocks of 4 ([ACT]-like, causal among themselves), past the initial capacity of
    the preallocated cache (it grows): the same hidden states and logits as the unfused merged decode."""
    live_model.set_stage(stage)
    live_model.eval()
    fused, plain = _prefill(live_model, fuse=True), _prefill(live_model, fuse=False)
    torch.testing.assert_close(fused.last_logits, plain.last_logits)
    torch.manual_seed(1)
    d = live_model.hidden_size
    for n in [1] * 40 + [4] * 10:  # 80 tokens after the prompt: the cache outgrows its first 64 free slots
        embeds = torch.randn(n, d)
        a, b = live_model._feed(fused, embeds), live_model._feed(plain, embeds)
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(fused.last_logits, plain.last_logits, rtol=1e-4, atol=1e-5)
    assert fused.length == plain.length == fused.fused.length


def test_build_declines_what_it_cannot_reproduce(live_model):
    lm = live_model.language_model
    state = _prefill(live_model, fuse=False)
    assert FusedDecoder.build(lm, None, state.cache, state.length) is None  # no merged weights
    assert FusedDecoder.build(lm, state.routing.merged, None, state.length) is None  # no cache to continue
    assert FusedDecoder.build(lm, state.routing.merged, state.cache, state.length + 1) is None  # wrong length
    partial = dict(state.routing.merged)
    partial.pop(id(lm.layers[0].mlp.down_proj))
    assert FusedDecoder.build(lm, partial, state.cache, state.length) is None  # a projection left unmerged
    k_proj = lm.layers[0].self_attn.k_proj
    bias, k_proj.bias = k_proj.bias, None
    assert FusedDecoder.build(lm, state.routing.merged, state.cache, state.length) is None  # q, v biased, k not
    k_proj.bias = bias
    assert FusedDecoder.build(lm, state.routing.merged, state.cache, state.length) is not None
