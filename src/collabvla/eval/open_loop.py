"""Open-loop check of the action path on held-out demo frames: does the DiT reproduce the expert's chunks?

Closed-loop SR says *whether* a policy works; this says *which part of the action* it has learned, in
seconds instead of minutes. For each held-out stage-1 sample (``collabvla.data.heldout``: episodes never seen
in training) the model samples a chunk after the sample's own reflection text (teacher forcing,
``CollabVLA.teacher_forced_actions``) and we report the L1 error, in normalised action units ([-1, 1]), per
action dimension and for the chunk's first step. Beside it, three baselines that use no image and no goal:

* ``zero``: predict 0 (the error equals the mean |action|);
* ``mean``: predict the training frames' mean chunk;
* ``nearest_proprio``: the chunk of the training frame whose proprioception is closest (Euclidean).

A model that beats ``nearest_proprio`` on the motion dimensions has learned something from the image and the
goal (where the target is); one that only matches it has learned the phase from proprioception (e.g. when to
close the gripper) and nothing else.

``sensitivity`` says which inputs the action path reads: for each of the camera images (``[NOW]`` and
``[PAST]`` together), the goal text and the proprioception, the inputs of every sample are swapped with another
sample's and the chunks sampled again with the same noise; the mean |change| per action dimension is reported
(0: the input is ignored).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from collabvla.io import atomic_write_json

OPEN_LOOP_FILE = "open_loop.json"


def _l1(pred: np.ndarray, gt: np.ndarray) -> dict[str, Any]:
    """Chunk L1, first-step L1 and per-dimension L1 of (N, k, A) predictions."""
    err = np.abs(pred - gt)
    return {
        "chunk_l1": float(err.mean()),
        "first_step_l1": float(err[:, 0].mean()),
        "per_dim_l1": [float(v) for v in err.mean(axis=(0, 1))],
    }


def _proprio_and_actions(dataset) -> tuple[np.ndarray, np.ndarray]:
    proprio = np.stack([dataset.demos[r.demo].proprio[r.t] for r in dataset.recipes]).astype(np.float32)
    actions = np.stack([dataset.demos[r.demo].action_chunk(r.t, dataset.chunk_size) for r in dataset.recipes])
    return proprio, actions.astype(np.float32)


def evaluate_open_loop(
    model: Any,
    roots: Sequence[str | Path],
    *,
    max_samples: int = 256,
    batch_size: int = 32,
    seed: int = 0,
    progress: bool = True,
) -> dict[str, Any]:
    """Open-loop action errors of ``model`` (a ``CollabVLA``) on the held-out split of the datasets at ``roots``."""
    from collabvla.data.mixture import stage_dataset

    if max_samples < 1 or batch_size < 1:
        raise ValueError(f"max_samples and batch_size must be positive, got {max_samples}, {batch_size}")
    model.eval()
    # The model's own statistics: on a subset of its training data the pooled ones would differ (other units).
    stats = model.norm_stats
    heldout = stage_dataset(model.config, roots, 1, split="heldout", seed=seed, norm_stats=stats)
    if len(heldout) == 0:
        raise ValueError("the held-out split has no successful demo frames to compare with (collect more episodes)")
    rng = np.random.default_rng(seed)
    picks = np.sort(rng.choice(len(heldout), size=min(max_samples, len(heldout)), replace=False))
    chosen = [heldout[int(i)] for i in picks]
    generator = torch.Generator().manual_seed(seed)
    preds, gts, proprio = [], [], []
    for start in tqdm(range(0, len(chosen), batch_size), desc="open-loop actions", disable=not progress):
        batch = model.processor.collate(chosen[start : start + batch_size])
        preds.append(model.teacher_forced_actions(batch, generator=generator).float().cpu().numpy())
        gts.append(batch["actions"].numpy())
        proprio.append(batch["proprio"].numpy())
    pred, gt, prop = np.concatenate(preds), np.concatenate(gts), np.concatenate(proprio)

    sensitivity = _sensitivity(model, chosen[:batch_size], seed)
    train_prop, train_act = _proprio_and_actions(stage_dataset(
        model.config, roots, 1, split="train", seed=seed, norm_stats=stats
    ))
    nearest = ((prop[:, None] - train_prop[None]) ** 2).sum(-1).argmin(1)
    mean_chunk = np.broadcast_to(train_act.mean(0), gt.shape)
    return {
        "samples": int(len(gt)),
        "heldout_episodes": len(heldout.demos),
        "mean_abs_action": [float(v) for v in np.abs(gt).mean(axis=(0, 1))],
        "model": _l1(pred, gt),
        "baselines": {
            "zero": _l1(np.zeros_like(gt), gt),
            "mean": _l1(mean_chunk, gt),
            "nearest_proprio": _l1(train_act[nearest], gt),
        },
        "sensitivity": sensitivity,
    }


SWAPS = {"image": ("image", "past_image"), "goal": ("goal_text", "goal_images"), "proprio": ("proprio",)}


def _sensitivity(model: Any, samples: list, seed: int) -> dict[str, list[float]]:
    """Mean |change| of the sampled chunk per action dimension when one input is swapped across samples."""
    if len(samples) < 2:
        return {}

    def sample(batch_samples: list) -> torch.Tensor:
        batch = model.processor.collate(batch_samples)
        return model.teacher_forced_actions(batch, generator=torch.Generator().manual_seed(seed)).float()

    base = sample(samples)
    out = {}
    for name, fields in SWAPS.items():
        swapped = [
            dataclasses.replace(s, **{f: getattr(samples[(i + 1) % len(samples)], f) for f in fields})
            for i, s in enumerate(samples)
        ]
        out[name] = [float(v) for v in (sample(swapped) - base).abs().mean(dim=(0, 1))]
    return out


def render_open_loop(results: dict[str, Any]) -> str:
    """A Markdown table: one row per predictor, chunk/first-step L1 and L1 per action dimension."""
    dims = len(results["mean_abs_action"])
    head = "| predictor | chunk L1 | first-step L1 | " + " | ".join(f"dim {i}" for i in range(dims)) + " |"
    rows = [head, "|---" * (3 + dims) + "|"]
    entries = [("model", results["model"])] + [(f"baseline: {k}", v) for k, v in results["baselines"].items()]
    for name, r in entries:
        cells = " | ".join(f"{v:.3f}" for v in r["per_dim_l1"])
        rows.append(f"| {name} | {r['chunk_l1']:.3f} | {r['first_step_l1']:.3f} | {cells} |")
    mean_abs = " | ".join(f"{v:.3f}" for v in results["mean_abs_action"])
    rows.append(f"| mean abs action | | | {mean_abs} |")
    for name, change in results.get("sensitivity", {}).items():
        rows.append(f"| change when the {name} is swapped | | | " + " | ".join(f"{v:.3f}" for v in change) + " |")
    return "\n".join(rows) + f"\n\n{results['samples']} held-out samples from {results['heldout_episodes']} episodes"


def write_open_loop(results: dict[str, Any], out_dir: str | Path) -> Path:
    """``out_dir/open_loop.json``, written atomically."""
    return atomic_write_json(Path(out_dir) / OPEN_LOOP_FILE, results, indent=2, end="\n")
