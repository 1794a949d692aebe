"""OpenVLA's action tokens (``CollabVLAConfig.action_head="tokens"``; Kim et al. 2024): every action dimension
discretised into ``action_bins`` bins, each bin one token the LM head emits, decoded one token at a time.

OpenVLA bins each dimension uniformly between its 1st and 99th percentile; the bins here are the training data's
quantiles (each bin holds the same share of the training actions, so the bins are fine where actions are dense),
computed over the normalised actions of the training split and stored with the checkpoint
(``norm_stats["action_bins"]``: (action_dim, bins + 1) edges, from the training actions' minimum to their maximum).
A value maps to the bin whose edges enclose it (a value outside the training range to the end bin) and decodes to
that bin's centre, so a round trip is off by at most half a bin (exact where many training actions share one
value, e.g. the gripper's +-1, whose bins collapse to that value). A model
built in code without data uses uniform edges over [-1, 1] until it is trained.
"""

from __future__ import annotations

import numpy as np
import torch

TOKEN_FORMAT = "<a{:03d}>"


def action_token_names(bins: int) -> list[str]:
    """The tokens of the bins, in bin order (``<a000>``, ``<a001>``, ...)."""
    return [TOKEN_FORMAT.format(i) for i in range(bins)]


def quantile_edges(actions: np.ndarray, bins: int) -> np.ndarray:
    """(action_dim, bins + 1) bin edges at the quantiles of ``actions`` (N, action_dim), normalised to [-1, 1]."""
    a = np.clip(np.asarray(actions, dtype=np.float64), -1.0, 1.0)
    if a.ndim != 2 or len(a) == 0:
        raise ValueError(f"actions: expected (N, action_dim) with N > 0, got {a.shape}")
    edges = np.quantile(a, np.linspace(0.0, 1.0, bins + 1), axis=0).T  # (D, bins + 1), from min to max
    return np.maximum.accumulate(edges, axis=1)  # non-decreasing, whatever the float rounding


def uniform_edges(action_dim: int, bins: int) -> np.ndarray:
    return np.tile(np.linspace(-1.0, 1.0, bins + 1), (action_dim, 1))


def to_bins(values: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    """Bin indices (..., D) of normalised values (..., D) under ``edges`` (D, bins + 1)."""
    d, n = edges.shape[0], edges.shape[1] - 1
    flat = values.reshape(-1, d).to(edges.dtype).clamp(-1.0, 1.0)
    inner = edges[:, 1:-1].contiguous()  # (D, bins - 1): bin i is [edges[i], edges[i + 1])
    cols = []
    for j in range(d):
        v = flat[:, j].contiguous()
        right = torch.searchsorted(inner[j], v, right=True)  # inner edges <= v
        left = torch.searchsorted(inner[j], v, right=False)  # inner edges < v
        # v equal to two or more inner edges: a zero-width bin sits at v, whose centre is v itself
        cols.append(torch.where(right - left >= 2, left + 1, right))
    return torch.stack(cols, dim=1).clamp(0, n - 1).reshape(values.shape)


def from_bins(indices: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    """The bin centres (..., D) of bin indices (..., D)."""
    d = edges.shape[0]
    flat = indices.reshape(-1, d).long()
    centres = (edges[:, :-1] + edges[:, 1:]) / 2  # (D, bins)
    out = torch.stack([centres[j, flat[:, j]] for j in range(d)], dim=1)
    return out.reshape(indices.shape).float()


__all__ = ["TOKEN_FORMAT", "action_token_names", "from_bins", "quantile_edges", "to_bins", "uniform_edges"]
