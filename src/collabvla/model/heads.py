"""Small heads around the backbone (paper Sec. 3.3): the proprio MLP, the [ACT] queries, the ask head."""

from __future__ import annotations

import torch
from torch import nn


class ProprioEncoder(nn.Module):
    """Projects proprioception p^t into one backbone token ("projected by a small MLP")."""

    def __init__(self, proprio_dim: int, hidden_size: int):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(proprio_dim, hidden_size), nn.GELU(), nn.Linear(hidden_size, hidden_size)
        )

    def forward(self, proprio: torch.Tensor) -> torch.Tensor:
        return self.net(proprio)


class ActQueries(nn.Module):
    """The K learnable [ACT] queries whose final hidden states are the latent action tokens z."""

    def __init__(self, num_queries: int, hidden_size: int):
        super().__init__()
        self.embedding = nn.Parameter(torch.randn(num_queries, hidden_size) * 0.02)

    def forward(self, start: int = 0, count: int | None = None) -> torch.Tensor:
        end = self.embedding.shape[0] if count is None else start + count
        return self.embedding[start:end]


class AskHead(nn.Module):
    """The binary ask indicator q^t: a classifier over the pooled reflection representation.

    Its input is detached, so L_ask (eq. 8) updates only this head and never the backbone or experts.
    """

    def __init__(self, hidden_size: int):
        super().__init__()
        self.net = nn.Sequential(
            nn.LayerNorm(hidden_size),
            nn.Linear(hidden_size, hidden_size),
            nn.GELU(),
            nn.Linear(hidden_size, 1),
        )

    def forward(self, pooled_reflection: torch.Tensor) -> torch.Tensor:
        """Ask logits (B,) from pooled reflection states (B, d); the input is detached here."""
        return self.net(pooled_reflection.detach()).squeeze(-1)
