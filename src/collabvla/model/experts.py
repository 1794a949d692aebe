"""Gated dual-LoRA experts inside the VLM backbone (paper Sec. 3.3, "MoE Adaption", eq. 2-3).

For every target projection ``W0`` (q, k, v, o, gate, up, down of every decoder layer)::

    h = W0 x + lambda_ctrl * alpha * B_ctrl A_ctrl x + lambda_ref * alpha * B_ref A_ref x        (eq. 2)

with one gate per layer and per sequence::

    lambda = softmax(W_g sum_j softmax(w^T h_j) h_j)                                             (eq. 3)

where ``h_j`` are the hidden states entering the layer. ``W0`` stays frozen. peft's X-LoRA computes a
different (per-token, extra-pass) gate, hence this small module.

Our choice where the paper is silent: the gate pools over the *context* tokens (observations, goal, tip,
proprio), i.e. the prompt before the reflection. That is exactly what exists at the inference prefill, so
training (teacher forcing) and cached autoregressive decoding see the same lambda for every token.

Routing modes: ``"control"`` (stage 1: only the Control expert, lambda = (1, 0)), ``"gated"`` (stage 2: both
experts mixed by the gate), ``"shared"`` (No-MoE: one LoRA, no gate). The per-forward routing state lives in a
``RoutingContext`` held by a ``ContextVar`` (per thread), never on the modules.
"""

from __future__ import annotations

import contextlib
import contextvars
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from collabvla.config import LoRAConfig

Routing = Literal["control", "gated", "shared"]
CONTROL, REFLECTION, SHARED = "control", "reflection", "shared"


@dataclass
class RoutingContext:
    """The routing of one forward (or one prefill + its decode steps).

    ``context_mask`` (B, L) marks the tokens the gate pools over; ``lambdas`` keeps each layer's gate
    (B, 2) once computed, so cached decoding reuses the prefill's gate instead of recomputing it.

    ``merged`` (inference only): ``None`` applies the experts as their own matmuls (what training does); a dict
    makes every projection use one merged weight ``W0 + sum_e lambda_e alpha B_e A_e`` (eq. 2 with this
    context's gate, which is fixed for the prefill and every decode step after it), built at its first use and
    kept here, keyed by the projection, for the rest of the context. One matmul per projection instead of
    five: the decode loop of the small presets is bound by the number of ops, not by their size
    (docs/runtime.md, "Latency"). It holds a copy of the language model's projection weights while it lives.
    """

    mode: Routing
    context_mask: torch.Tensor | None = None
    lambdas: dict[int, torch.Tensor] = field(default_factory=dict)
    current: torch.Tensor | None = None  # the gate of the layer being run
    merged: dict[int, torch.Tensor] | None = None


_ROUTING: contextvars.ContextVar[RoutingContext | None] = contextvars.ContextVar(
    "collabvla_routing", default=None
)


@contextlib.contextmanager
def routing(ctx: RoutingContext) -> Iterator[RoutingContext]:
    """Run backbone forwards under ``ctx`` (thread-safe: each thread has its own context)."""
    token = _ROUTING.set(ctx)
    try:
        yield ctx
    finally:
        _ROUTING.reset(token)


def checkpoint_contexts() -> tuple[contextlib.AbstractContextManager, contextlib.AbstractContextManager]:
    """``context_fn`` of ``torch.utils.checkpoint`` (non-reentrant) for the gated decoder layers.

    Gradient checkpointing re-runs a layer's ``forward`` in the backward pass, after ``routing(ctx)`` has exited
    and after later layers moved ``ctx.current``. This takes the routing as it is when the layer first runs (its
    gate already computed by ``_gate_hook``, which stays outside the checkpoint) and re-enters it for the
    recomputation, so the recomputed layer mixes its experts exactly as the original forward did.
    """
    ctx = _ROUTING.get()
    if ctx is None:
        return contextlib.nullcontext(), contextlib.nullcontext()
    frozen = RoutingContext(ctx.mode, ctx.context_mask, dict(ctx.lambdas), ctx.current)
    return contextlib.nullcontext(), routing(frozen)


class LoRA(nn.Module):
    """One low-rank expert ``alpha * B A`` (A: r x d_in, B: d_out x r; B starts at zero)."""

    def __init__(self, d_in: int, d_out: int, rank: int, alpha: float, dropout: float):
        super().__init__()
        self.A = nn.Parameter(torch.empty(rank, d_in))
        self.B = nn.Parameter(torch.zeros(d_out, rank))
        nn.init.kaiming_uniform_(self.A, a=math.sqrt(5))
        self.scale = alpha / rank
        self.dropout = nn.Dropout(dropout) if dropout > 0 else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.linear(F.linear(self.dropout(x), self.A), self.B) * self.scale


class GatedLoRALinear(nn.Module):
    """A frozen linear ``W0`` plus LoRA experts mixed by the current layer's gate (eq. 2).

    Keeps the base layer's ``weight``/``bias`` under their original names, so a pretrained state dict still
    loads into a wrapped backbone.
    """

    def __init__(self, base: nn.Linear, config: LoRAConfig):
        super().__init__()
        self.in_features, self.out_features = base.in_features, base.out_features
        self.weight = base.weight
        self.bias = base.bias
        names = (CONTROL, REFLECTION) if config.experts == "dual" else (SHARED,)
        self.experts = nn.ModuleDict(
            {
                n: LoRA(base.in_features, base.out_features, config.rank, config.alpha, config.dropout)
                for n in names
            }
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        ctx = _ROUTING.get()
        if ctx is not None and ctx.merged is not None and not self.training and not torch.is_grad_enabled():
            weight = ctx.merged.get(id(self))
            if weight is None:
                weight = self.merged_weight(ctx)
                if weight is not None:
                    ctx.merged[id(self)] = weight
            if weight is not None:
                return F.linear(x, weight, self.bias)
        out = F.linear(x, self.weight, self.bias)
        mode = ctx.mode if ctx is not None else ("shared" if SHARED in self.experts else "control")
        if mode == "shared":
            return out + self.experts[SHARED](x)
        if mode == "control":
            return out + self.experts[CONTROL](x)
        lam = ctx.current  # (B, 2)
        if lam is None:
            raise RuntimeError(
                "gated routing without a gate: GatedLoRALinear used outside a gated decoder layer"
            )
        lam = lam.to(x.dtype)[:, :, None, None]  # (B, 2, 1, 1) against x (B, L, d)
        return out + lam[:, 0] * self.experts[CONTROL](x) + lam[:, 1] * self.experts[REFLECTION](x)

    def merged_weight(self, ctx: RoutingContext) -> torch.Tensor | None:
        """``W0 + sum_e lambda_e * alpha * B_e A_e`` under ``ctx``'s routing (eq. 2 as one matrix), or ``None``
        where one matrix cannot stand for it (a gated batch of several sequences, each with its own gate)."""
        if ctx.mode == "gated":
            lam = ctx.current
            if lam is None or lam.shape[0] != 1:
                return None
            coefs = {CONTROL: lam[0, 0], REFLECTION: lam[0, 1]}
        else:
            coefs = {SHARED if ctx.mode == "shared" else CONTROL: None}
        delta = sum(
            (self.experts[n].B.float() @ self.experts[n].A.float()) * self.experts[n].scale * (1.0 if c is None else c)
            for n, c in coefs.items()
        )
        return (self.weight.float() + delta).to(self.weight.dtype)

    def extra_repr(self) -> str:
        return f"in={self.in_features}, out={self.out_features}, experts={list(self.experts)}"


class ExpertGate(nn.Module):
    """The per-layer, per-sequence gate of eq. 3: attention pooling (vector ``w``), then ``W_g``, softmax."""

    def __init__(self, hidden_size: int, init_bias: float):
        super().__init__()
        self.w = nn.Parameter(torch.randn(hidden_size) * hidden_size**-0.5)
        self.W_g = nn.Linear(hidden_size, 2)
        nn.init.normal_(self.W_g.weight, std=hidden_size**-0.5)
        with torch.no_grad():
            self.W_g.bias.copy_(torch.tensor([init_bias, -init_bias]))

    def forward(self, h: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """h: (B, L, d), mask: (B, L) bool of tokens to pool; returns lambda (B, 2), rows summing to one."""
        scores = h.float() @ self.w.float()  # (B, L)
        if mask is not None:
            scores = scores.masked_fill(~mask.to(torch.bool), torch.finfo(scores.dtype).min)
        weights = torch.softmax(scores, dim=-1)
        pooled = torch.einsum("bl,bld->bd", weights, h.float())
        return torch.softmax(self.W_g(pooled.to(self.W_g.weight.dtype)).float(), dim=-1)


def _gate_hook(module: nn.Module, args: tuple, kwargs: dict) -> None:
    """Forward pre-hook on a decoder layer: compute (or reuse) its gate before its projections run."""
    ctx = _ROUTING.get()
    if ctx is None or ctx.mode != "gated":
        return None
    idx = module.expert_gate_index
    lam = ctx.lambdas.get(idx)
    if lam is None:
        hidden = args[0] if args else kwargs["hidden_states"]
        mask = ctx.context_mask
        if mask is not None and mask.shape[1] != hidden.shape[1]:
            raise RuntimeError(
                f"context_mask covers {mask.shape[1]} tokens but layer {idx} sees {hidden.shape[1]}"
            )
        lam = module.expert_gate(hidden, mask)
        ctx.lambdas[idx] = lam
    ctx.current = lam
    return None


def inject_gated_lora(
    decoder_layers: nn.ModuleList, hidden_size: int, config: LoRAConfig
) -> list[ExpertGate]:
    """Wrap every target projection of every decoder layer and, in dual mode, give each layer its gate.

    The gate is registered on its layer (``layer.expert_gate``), so copies of the model stay consistent.
    """
    gates = []
    for idx, layer in enumerate(decoder_layers):
        wrapped = 0
        for parent in list(layer.modules()):
            for name, child in list(parent.named_children()):
                if name in config.targets and isinstance(child, nn.Linear):
                    setattr(parent, name, GatedLoRALinear(child, config))
                    wrapped += 1
        if wrapped != len(config.targets):
            raise ValueError(f"decoder layer {idx}: wrapped {wrapped} projections, expected {config.targets}")
        if config.experts == "dual":
            layer.expert_gate = ExpertGate(hidden_size, config.gate_init_bias)
            layer.expert_gate_index = idx
            layer.register_forward_pre_hook(_gate_hook, with_kwargs=True)
            gates.append(layer.expert_gate)
    return gates
