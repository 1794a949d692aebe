"""Small heads around the backbone (paper Sec. 3.3): the proprio MLP, the [ACT] queries, the ask head; and stage
0's localisation head (ours)."""

from __future__ import annotations

import torch
from torch import nn

# Class slots of the LocalisationHead: the data side maps each colour of its catalogue to one (docs/model.md).
LOCALISATION_CLASSES = 16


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
        return self.net(pooled_reflection.detach().to(self.net[1].weight.dtype)).squeeze(-1)


class LocalisationHead(nn.Module):
    """Stage 0's dense localisation head over the vision tower's patch grid (our addition; docs/model.md).

    A pretrained InternVL arrives knowing where things are; a random ``tiny`` tower does not. Stage 0 teaches it
    with a CenterNet-style target read from simulator state: for every patch, whether an object's centre falls in
    it (``objectness``), where in the patch (``offset``, in patch units), the object's size (fractions of the
    image) and its colour (``classes``). Only stage 0 trains or uses it; it is not part of the policy.
    """

    def __init__(self, vision_size: int, num_classes: int):
        super().__init__()
        self.num_classes = num_classes
        # Built without drawing from the global RNG and zero-initialised, so that adding the head changes no other
        # module's initialisation and every model holds the same head until stage 0 trains it.
        with torch.random.fork_rng(devices=[]):
            self.net = nn.Sequential(nn.LayerNorm(vision_size), nn.Linear(vision_size, 5 + num_classes))
        nn.init.zeros_(self.net[1].weight)
        nn.init.zeros_(self.net[1].bias)

    def forward(self, patches: torch.Tensor) -> dict[str, torch.Tensor]:
        """Per-patch predictions for (B, P, d_vision) patch features."""
        out = self.net(patches)
        return {
            "objectness": out[..., 0],
            "offset": torch.sigmoid(out[..., 1:3]),
            "size": torch.sigmoid(out[..., 3:5]),
            "classes": out[..., 5:],
        }

    @staticmethod
    def targets(objects: torch.Tensor, mask: torch.Tensor, grid: int) -> dict[str, torch.Tensor]:
        """Dense targets on a ``grid`` x ``grid`` patch grid from (B, M, 5) objects ``[cx, cy, w, h, class]``
        (centre and size as fractions of the image) and their (B, M) validity ``mask``."""
        b, m = mask.shape
        cells = grid * grid
        centre = torch.zeros(b, cells, dtype=torch.bool, device=objects.device)
        offset = torch.zeros(b, cells, 2, device=objects.device)
        size = torch.zeros(b, cells, 2, device=objects.device)
        classes = torch.zeros(b, cells, dtype=torch.long, device=objects.device)
        scaled = objects[..., :2].clamp(0.0, 1.0 - 1e-6) * grid
        col, row = scaled[..., 0].floor().long(), scaled[..., 1].floor().long()
        index = row * grid + col
        for i, j in mask.nonzero().tolist():  # later objects win a shared cell (rare at these sizes)
            k = int(index[i, j])
            centre[i, k] = True
            offset[i, k] = scaled[i, j] - scaled[i, j].floor()
            size[i, k] = objects[i, j, 2:4]
            classes[i, k] = int(objects[i, j, 4])
        return {"centre": centre, "offset": offset, "size": size, "classes": classes}

    def loss(self, patches: torch.Tensor, objects: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Objectness BCE over every patch (positives weighted up to balance the grid) plus, at the centre
        patches, L1 on offset and size and cross-entropy on the colour."""
        grid = int(round(patches.shape[1] ** 0.5))
        if grid * grid != patches.shape[1]:
            raise ValueError(f"patches: {patches.shape[1]} patches do not form a square grid")
        pred = self(patches.float())
        tgt = self.targets(objects.to(patches.device).float(), mask.to(patches.device), grid)
        pos = tgt["centre"]
        weight = (pos.numel() - pos.sum()).clamp(min=1) / pos.sum().clamp(min=1)
        obj = nn.functional.binary_cross_entropy_with_logits(
            pred["objectness"], pos.float(), pos_weight=weight.clamp(max=100.0)
        )
        if not bool(pos.any()):
            return obj
        reg = (pred["offset"][pos] - tgt["offset"][pos]).abs().mean()
        reg = reg + (pred["size"][pos] - tgt["size"][pos]).abs().mean()
        cls = nn.functional.cross_entropy(pred["classes"][pos], tgt["classes"][pos])
        return obj + 5.0 * reg + cls

    @torch.no_grad()
    def locate(self, patches: torch.Tensor, threshold: float = 0.5) -> list[list[tuple[float, float, int]]]:
        """Detected objects per image: ``(cx, cy, class)`` (centre as fractions of the image) at every patch whose
        objectness passes ``threshold`` (for measuring localisation error)."""
        grid = int(round(patches.shape[1] ** 0.5))
        pred = self(patches.float())
        out = []
        for b in range(patches.shape[0]):
            found = []
            for k in torch.nonzero(torch.sigmoid(pred["objectness"][b]) > threshold).flatten().tolist():
                row, col = divmod(k, grid)
                dx, dy = pred["offset"][b, k].tolist()
                found.append(((col + dx) / grid, (row + dy) / grid, int(pred["classes"][b, k].argmax())))
            out.append(found)
        return out
