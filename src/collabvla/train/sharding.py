"""FSDP for ``collabvla train --fsdp``: PyTorch's FSDP2 (``torch.distributed.fsdp.fully_shard``).

Each transformer layer (the backbone's decoder and vision layers, the DiT's blocks: ``SHARDED_LAYERS``) is its
own FSDP unit and the rest of the model (embeddings, token table, heads, ``W0``-frozen parts outside a layer)
is the root unit: every process holds 1/N of every parameter, gradient and AdamW state, and gathers a unit's
full parameters only while that unit runs. Frozen and trainable parameters may share a unit (FSDP2 keeps the
original parameters), so ``W0`` stays frozen exactly as in one process (paper Sec. 3.4).

We shard with torch directly rather than through accelerate's FSDP plugin because accelerate enables FSDP on
GPUs only; torch's ``fully_shard`` runs on CPU over gloo too, so the same code path is tested on this machine
(``tests/train/test_fsdp.py``) and runs over NCCL on a GPU node. The trainer does not hand a sharded model to
``accelerator.prepare`` (that would wrap it in DDP as well).

Checkpoints stay in the one-process format: the weights and the optimizer state are gathered in full
(``full_model_state``, ``full_optimizer_state``: collectives every process calls, rank 0 receives the tensors
on the CPU), so a checkpoint written by N sharded processes loads into one process and the final ``model/`` is
an ordinary ``save_pretrained`` folder. A sharded run resumes only under FSDP with the same number of processes
(the run shape ``checkpoint.load_checkpoint`` checks), since the optimizer file holds FSDP's full-state layout
(keyed by parameter name).
"""

from __future__ import annotations

from typing import Any

import torch

# Module classes that become one FSDP unit each: InternVL2.5's Qwen2 decoder and InternViT layers, our DiT block.
SHARDED_LAYERS = ("Qwen2DecoderLayer", "InternVLVisionLayer", "DiTBlock")


def shard_model(model: torch.nn.Module, *, reduce_dtype: torch.dtype | None = None) -> int:
    """Shard ``model`` in place over the default process group (``torch.distributed`` must be initialised);
    returns how many layers became their own unit. Call it after ``set_stage`` and before building the optimizer,
    so the optimizer holds the sharded parameters. ``reduce_dtype``: the dtype gradients are averaged in
    (float32 keeps a bf16 model's gradient reduction exact to float32 rounding)."""
    from torch.distributed.fsdp import MixedPrecisionPolicy, fully_shard

    policy = MixedPrecisionPolicy(reduce_dtype=reduce_dtype)
    layers = [m for m in model.modules() if type(m).__name__ in SHARDED_LAYERS]
    for layer in layers:
        fully_shard(layer, mp_policy=policy)
    fully_shard(model, mp_policy=policy)
    return len(layers)


def is_sharded(model: torch.nn.Module) -> bool:
    from torch.distributed.fsdp import FSDPModule

    return isinstance(model, FSDPModule)


def _full_options(**extra: Any):
    from torch.distributed.checkpoint.state_dict import StateDictOptions

    return StateDictOptions(full_state_dict=True, cpu_offload=True, **extra)


def full_model_state(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    """The whole model's state dict as plain CPU tensors on rank 0 (``{}`` on the others). A collective."""
    from torch.distributed.checkpoint.state_dict import get_model_state_dict

    return get_model_state_dict(model, options=_full_options())


def full_optimizer_state(model: torch.nn.Module, optimizer: torch.optim.Optimizer) -> dict[str, Any]:
    """The optimizer's whole state keyed by parameter name, on rank 0 (``{}`` on the others). A collective."""
    from torch.distributed.checkpoint.state_dict import get_optimizer_state_dict

    return get_optimizer_state_dict(model, optimizer, options=_full_options())


def load_full_state(
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    weights: dict[str, torch.Tensor],
    optimizer_state: dict[str, Any],
) -> None:
    """Load full (unsharded) weights and optimizer state, as every process read them from a checkpoint, into
    the sharded ``model`` and its ``optimizer``; each process keeps its shard. ``weights`` may omit frozen ones
    (a checkpoint does not repeat the pretrained backbone). A collective."""
    from torch.distributed.checkpoint.state_dict import set_model_state_dict, set_optimizer_state_dict

    set_model_state_dict(model, weights, options=_full_options(strict=False))
    set_optimizer_state_dict(model, optimizer, optim_state_dict=optimizer_state, options=_full_options())


__all__ = ["SHARDED_LAYERS", "full_model_state", "full_optimizer_state", "is_sharded", "load_full_state", "shard_model"]
