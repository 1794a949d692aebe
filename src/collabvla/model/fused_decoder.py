"""Fused decoding after a merged prefill: each Qwen2 decoder layer as four matmuls (docs/runtime.md, "Latency").

At inference the gate of eq. 3 is fixed once the prefill has run, so every gated-LoRA projection is one matrix,
``W0 + lambda_ctrl alpha B_ctrl A_ctrl + lambda_ref alpha B_ref A_ref`` (eq. 2 merged: ``RoutingContext.merged``).
Decoding a reflection then feeds one token at a time, and on the small presets each of those forwards is bound by
the *number* of ops, not their size: transformers' Qwen2 forward runs its mask construction, rotary embedding,
cache bookkeeping and seven separate projections for every token. ``FusedDecoder`` runs the same arithmetic on
the merged weights with q/k/v and gate/up each concatenated into one matrix, the rotary tables computed once, and
a preallocated KV cache that starts from the prefill's. Same hidden states to float rounding (tested against the
unfused decode); off with ``PolicyConfig.fused_decode=False``.

It stands in only where it computes exactly what transformers' layer does: a Qwen2-style decoder (the language
model of InternVL2.5 and of ``tiny``) with full attention in every layer, default rotary embeddings and every
projection merged. ``FusedDecoder.build`` returns ``None`` otherwise, and decoding stays on transformers' forward.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn
from transformers import DynamicCache

_ATTENTION = ("q_proj", "k_proj", "v_proj", "o_proj")
_MLP = ("gate_proj", "up_proj", "down_proj")


@dataclass(frozen=True)
class _Layer:
    """One decoder layer's weights, merged and fused."""

    input_norm: torch.Tensor
    input_eps: float
    post_norm: torch.Tensor
    post_eps: float
    qkv: torch.Tensor  # (H*hd + 2*KV*hd, d): q, k and v stacked
    qkv_bias: torch.Tensor | None
    o: torch.Tensor
    o_bias: torch.Tensor | None
    gate_up: torch.Tensor  # (2*I, d): gate and up stacked
    down: torch.Tensor


def _rms_norm(x: torch.Tensor, weight: torch.Tensor, eps: float) -> torch.Tensor:
    """Qwen2's RMSNorm: computed in float32, the weight applied in the input's dtype."""
    h = x.float()
    h = h * torch.rsqrt(h.pow(2).mean(-1, keepdim=True) + eps)
    return weight * h.to(x.dtype)


def _rotate(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    half = x.shape[-1] // 2
    return x * cos + torch.cat((-x[..., half:], x[..., :half]), dim=-1) * sin


class FusedDecoder:
    """Appends tokens to a prefilled sequence and returns their final (normed) hidden states.

    Holds its own KV cache (``(1, KV, capacity, hd)`` per layer, grown by doubling) and the fused weights of one
    context: build a new one after each prefill. Batch 1, inference only.
    """

    def __init__(self, language_model: nn.Module, layers: list[_Layer], cache: DynamicCache, length: int):
        cfg = language_model.config
        self.heads, self.kv_heads = cfg.num_attention_heads, cfg.num_key_value_heads
        self.head_dim = getattr(cfg, "head_dim", None) or cfg.hidden_size // cfg.num_attention_heads
        self.act = language_model.layers[0].mlp.act_fn
        self.norm, self.norm_eps = language_model.norm.weight, language_model.norm.variance_epsilon
        self.rotary = language_model.rotary_emb
        self.layers = layers
        self.length = length
        self.keys = [cache.layers[i].keys for i in range(len(layers))]
        self.values = [cache.layers[i].values for i in range(len(layers))]
        self.cos = self.sin = torch.empty(1, 1, 0, self.head_dim)  # rotary tables, filled by _reserve
        self._reserve(length + 64)

    @classmethod
    def build(
        cls, language_model: nn.Module, merged: dict[int, torch.Tensor] | None, cache: DynamicCache | None, length: int
    ) -> FusedDecoder | None:
        """A fused decoder over ``merged`` (the prefill's ``RoutingContext.merged``) continuing ``cache``, or
        ``None`` where it would not compute what transformers' layers do."""
        if merged is None or cache is None or not _fusable(language_model, merged, cache, length):
            return None
        layers = []
        for layer in language_model.layers:
            attn, mlp = layer.self_attn, layer.mlp
            q, k, v = (merged[id(getattr(attn, n))] for n in _ATTENTION[:3])
            biases = [getattr(attn, n).bias for n in _ATTENTION[:3]]
            layers.append(
                _Layer(
                    input_norm=layer.input_layernorm.weight,
                    input_eps=layer.input_layernorm.variance_epsilon,
                    post_norm=layer.post_attention_layernorm.weight,
                    post_eps=layer.post_attention_layernorm.variance_epsilon,
                    qkv=torch.cat([q, k, v]),
                    qkv_bias=None if biases[0] is None else torch.cat(biases),  # all or none (_fusable)
                    o=merged[id(attn.o_proj)],
                    o_bias=attn.o_proj.bias,
                    gate_up=torch.cat([merged[id(mlp.gate_proj)], merged[id(mlp.up_proj)]]),
                    down=merged[id(mlp.down_proj)],
                )
            )
        return cls(language_model, layers, cache, length)

    def _reserve(self, needed: int) -> None:
        """Grow the KV cache and the rotary tables to hold at least ``needed`` positions."""
        capacity = self.cos.shape[-2]
        if needed <= capacity:
            return
        capacity = max(needed, 2 * capacity)
        for store in (self.keys, self.values):
            for i, old in enumerate(store):
                new = old.new_empty(old.shape[0], old.shape[1], capacity, old.shape[3])
                new[:, :, : self.length] = old[:, :, : self.length]
                store[i] = new
        positions = torch.arange(capacity, device=self.norm.device)[None]
        cos, sin = self.rotary(self.keys[0], positions)  # (1, capacity, hd), as transformers computes them
        self.cos, self.sin = cos[:, None], sin[:, None]  # broadcast over heads

    @torch.no_grad()
    def __call__(self, embeds: torch.Tensor) -> torch.Tensor:
        """Feed ``embeds`` (n, d) after the sequence so far; returns their final hidden states (n, d)."""
        n, start = embeds.shape[0], self.length
        end = start + n
        self._reserve(end)
        cos, sin = self.cos[:, :, start:end], self.sin[:, :, start:end]
        # the new tokens see everything before them and each other causally (None: one token sees all)
        mask = None
        if n > 1:
            mask = torch.ones(n, end, dtype=torch.bool, device=embeds.device).tril(diagonal=start)
        hq, hkv, hd = self.heads * self.head_dim, self.kv_heads * self.head_dim, self.head_dim
        h = embeds[None]
        for i, layer in enumerate(self.layers):
            qkv = F.linear(_rms_norm(h, layer.input_norm, layer.input_eps), layer.qkv, layer.qkv_bias)
            q, k, v = qkv.split((hq, hkv, hkv), dim=-1)
            q = _rotate(q.view(1, n, -1, hd).transpose(1, 2), cos, sin)
            self.keys[i][:, :, start:end] = _rotate(k.view(1, n, -1, hd).transpose(1, 2), cos, sin)
            self.values[i][:, :, start:end] = v.view(1, n, -1, hd).transpose(1, 2)
            attn = F.scaled_dot_product_attention(
                q,
                self.keys[i][:, :, :end],
                self.values[i][:, :, :end],
                attn_mask=mask,
                enable_gqa=self.heads != self.kv_heads,
            )
            h = h + F.linear(attn.transpose(1, 2).reshape(1, n, hq), layer.o, layer.o_bias)
            gate, up = F.linear(_rms_norm(h, layer.post_norm, layer.post_eps), layer.gate_up).chunk(2, dim=-1)
            h = h + F.linear(self.act(gate) * up, layer.down)
        self.length = end
        return _rms_norm(h, self.norm, self.norm_eps)[0]


def _fusable(language_model: nn.Module, merged: dict[int, torch.Tensor], cache: DynamicCache, length: int) -> bool:
    cfg = language_model.config
    layers = getattr(language_model, "layers", None)
    if layers is None or getattr(language_model, "rotary_emb", None) is None:
        return False
    if getattr(language_model.rotary_emb, "rope_type", None) != "default":
        return False
    if any(t != "full_attention" for t in getattr(cfg, "layer_types", ["full_attention"] * len(layers))):
        return False
    if len(getattr(cache, "layers", ())) != len(layers) or cache.get_seq_length() != length:
        return False
    for layer in layers:
        attn, mlp = getattr(layer, "self_attn", None), getattr(layer, "mlp", None)
        if attn is None or mlp is None or getattr(mlp, "act_fn", None) is None:
            return False
        if any(id(getattr(attn, n, None)) not in merged for n in _ATTENTION):
            return False
        if any(id(getattr(mlp, n, None)) not in merged for n in _MLP):
            return False
        if any(getattr(mlp, n).bias is not None for n in _MLP):
            return False
        if len({getattr(attn, n).bias is None for n in _ATTENTION[:3]}) > 1:  # q, k, v: all with a bias or none
            return False
    return True
