"""Gated dual-LoRA experts (eq. 2-3): gates, identity at init, frozen W0, routing by stage."""

from __future__ import annotations

import numpy as np
import torch

from collabvla.model.backbone import build_backbone
from collabvla.model.experts import GatedLoRALinear, RoutingContext


def _lm_hidden(model, batch, mode):
    feats = model.encode_images(batch["pixel_values"])
    emb = model.embed(batch["input_ids"], feats, batch["proprio"])
    ctx = RoutingContext(mode, context_mask=batch["context_mask"])
    return model.run_language_model(emb, ctx, attention_mask=batch["attention_mask"]), ctx


def test_every_target_projection_of_every_layer_is_wrapped(tiny_model):
    cfg = tiny_model.config
    for layer in tiny_model.language_model.layers:
        wrapped = {n.split(".")[-1] for n, m in layer.named_modules() if isinstance(m, GatedLoRALinear)}
        assert wrapped == set(cfg.lora.targets)
    assert len(tiny_model.gates) == cfg.backbone.text.num_layers


def test_gates_sum_to_one_and_move_with_the_input(tiny_model, toy_batch):
    tiny_model.set_stage(2)
    with torch.no_grad():
        _, ctx = _lm_hidden(tiny_model, toy_batch, "gated")
    assert len(ctx.lambdas) == tiny_model.config.backbone.text.num_layers
    for lam in ctx.lambdas.values():
        assert lam.shape == (4, 2)
        torch.testing.assert_close(lam.sum(-1), torch.ones(4))
        assert (lam > 0).all()
    # different sequences in the batch get different gates, and changing the input changes them
    lam0 = ctx.lambdas[1]
    assert not torch.allclose(lam0[0], lam0[1])
    other = dict(toy_batch)
    other["pixel_values"] = torch.randn_like(toy_batch["pixel_values"])
    with torch.no_grad():
        _, ctx2 = _lm_hidden(tiny_model, other, "gated")
    assert not torch.allclose(ctx2.lambdas[1], lam0)


def test_gate_pools_only_over_context_tokens(tiny_model, toy_batch):
    with torch.no_grad():
        _, ctx = _lm_hidden(tiny_model, toy_batch, "gated")
        changed = dict(toy_batch)
        labels = toy_batch["labels"]
        ids = toy_batch["input_ids"].clone()
        target = (labels != -100) & (ids != tiny_model.processor.act_id)
        ids[target] = 7  # change reflection tokens only
        changed["input_ids"] = ids
        _, ctx2 = _lm_hidden(tiny_model, changed, "gated")
    torch.testing.assert_close(ctx.lambdas[0], ctx2.lambdas[0])


def test_at_init_the_adapted_backbone_equals_the_base(tiny_config, tiny_model, toy_batch):
    torch.manual_seed(0)  # the fixture built the model from this seed, so the backbone weights match
    base = build_backbone(tiny_config, vocab_size=tiny_model.base_vocab_size)
    assert torch.equal(
        base.model.language_model.layers[0].self_attn.q_proj.weight,
        tiny_model.language_model.layers[0].self_attn.q_proj.weight,
    )
    emb = tiny_model.embed(
        toy_batch["input_ids"], tiny_model.encode_images(toy_batch["pixel_values"]), toy_batch["proprio"]
    )
    with torch.no_grad():
        ref = base.model.language_model(
            inputs_embeds=emb, attention_mask=toy_batch["attention_mask"]
        ).last_hidden_state
        for mode in ("control", "gated"):
            got = tiny_model.run_language_model(
                emb, RoutingContext(mode, toy_batch["context_mask"]), toy_batch["attention_mask"]
            )
            torch.testing.assert_close(got, ref)
        # once B is non-zero the experts change the output
        for n, p in tiny_model.named_parameters():
            if n.endswith(".B"):
                p.normal_(std=0.05)
        got = tiny_model.run_language_model(
            emb, RoutingContext("gated", toy_batch["context_mask"]), toy_batch["attention_mask"]
        )
    assert not torch.allclose(got, ref, atol=1e-3)


def _grads(model):
    return {n: p.grad for n, p in model.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}


def test_w0_never_receives_gradients_in_either_stage(tiny_model, toy_batch):
    base = tiny_model.base_parameter_names()
    embeddings = {n for n in base if ".language_model.embed_tokens." in n}
    lm_w0 = {n for n in base if ".language_model." in n or "lm_head" in n} - embeddings
    assert lm_w0 and embeddings
    for stage in (1, 2):
        tiny_model.zero_grad(set_to_none=True)
        tiny_model.set_stage(stage)
        tiny_model(toy_batch)["loss"].backward()
        got = set(_grads(tiny_model))
        assert not got & lm_w0, f"stage {stage}: W0 got gradients"
        if stage == 1:  # tiny's random word embeddings train in stage 1 (train_embeddings), nothing else of the LM
            assert tiny_model.config.backbone.train_embeddings and embeddings <= got
        if stage == 2:  # the whole backbone is frozen in stage 2, vision and embeddings included
            assert not got & base


def test_word_embeddings_stay_frozen_without_train_embeddings(tiny_model, toy_batch):
    import dataclasses

    c = tiny_model.config
    tiny_model.config = dataclasses.replace(c, backbone=dataclasses.replace(c.backbone, train_embeddings=False))
    tiny_model.set_stage(1)
    tiny_model(toy_batch)["loss"].backward()
    got = set(_grads(tiny_model))
    assert any(".experts.control." in n for n in got) and not any(".embed_tokens." in n for n in got)


def test_stage1_trains_only_the_control_expert(tiny_model, toy_batch):
    tiny_model.set_stage(1)
    names = set(_grads_after(tiny_model, toy_batch))
    assert any(".experts.control." in n for n in names)
    assert not any(".experts.reflection." in n or ".expert_gate." in n for n in names)
    assert not any(n.startswith("ask_head.") for n in names)
    assert any(n.startswith("action_expert.") for n in names)
    assert {"act_queries.embedding", "tokens.new_embed"} <= names
    assert any(n.startswith("proprio_encoder.") for n in names)
    # a few optimiser steps leave the Reflection expert bit-identical
    before = {n: p.detach().clone() for n, p in tiny_model.named_parameters() if ".experts.reflection." in n}
    opt = torch.optim.AdamW([p for p in tiny_model.parameters() if p.requires_grad], lr=1e-2)
    for _ in range(2):
        opt.zero_grad()
        tiny_model(toy_batch)["loss"].backward()
        opt.step()
    for n, p in tiny_model.named_parameters():
        if n in before:
            assert torch.equal(p, before[n]), n


def _grads_after(model, batch, key="loss"):
    model.zero_grad(set_to_none=True)
    model(batch)[key].backward()
    return _grads(model)


def test_stage2_trains_both_experts_gate_and_ask_head_only(tiny_model, toy_batch):
    for n, p in tiny_model.named_parameters():  # give experts a non-zero B so both get gradient signal
        if n.endswith(".B"):
            p.data.normal_(std=0.02)
    tiny_model.set_stage(2)
    names = set(_grads_after(tiny_model, toy_batch))
    assert any(".experts.control." in n for n in names)
    assert any(".experts.reflection." in n for n in names)
    assert any(".expert_gate." in n for n in names)
    assert any(n.startswith("ask_head.") for n in names)
    assert not any(
        n.startswith(("action_expert.", "act_queries", "proprio_encoder", "tokens.")) for n in names
    )


def test_ask_loss_reaches_only_the_ask_head(tiny_model, toy_batch):
    tiny_model.set_stage(2)
    names = set(_grads_after(tiny_model, toy_batch, key="ask"))
    assert names and all(n.startswith("ask_head.") for n in names)


def test_no_moe_uses_one_shared_lora_through_both_stages(tiny_config, toy_batch):
    from collabvla import CollabVLA

    torch.manual_seed(0)
    model = CollabVLA(tiny_config.with_ablation("no_moe"))
    assert not model.gates
    assert not [
        n for n, _ in model.named_parameters() if ".experts.control." in n or ".experts.reflection." in n
    ]
    for stage in (1, 2):
        model.set_stage(stage)
        assert model.routing_mode == "shared"
        names = set(_grads_after(model, toy_batch))
        assert any(".experts.shared." in n for n in names)
    np.testing.assert_equal(model.stage, 2)
