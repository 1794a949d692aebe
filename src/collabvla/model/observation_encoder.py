"""A convolutional reader of the current frame for the action expert's observation memory (our addition).

``ActionExpertConfig.observation_encoder = "conv"`` replaces the vision tower's patch features in the DiT's
memory by what this module reads from the [NOW] frame's pixels: a small convolutional trunk with two
coordinate channels (CoordConv), whose C output maps each become one keypoint by a spatial soft-argmax (the
expected (x, y) under the map's softmax, as in Levine et al.'s visuomotor policies and Chi et al.'s diffusion
policy). The memory then holds C keypoint tokens (a linear code of the keypoint plus a learned code of which
map it came from) and one summary token of all keypoints together.

Why: on ``put_carrot_on_plate`` a regressor on the frame through this trunk predicted the action chunk nearly as
well as one given the true object positions, far better than ``tiny`` through its vision-tower patches
(docs/benchmark.md, "Where the precision is lost"): a 2-layer ViT trained on a few hundred demos does not turn
an image into coordinates finely enough, while convolutions with a soft-argmax do so by construction. The paper's
expert reads the image through z only; this reader is off in the paper's preset and trained with the DiT (stages
1 and 2 train the action expert; it never touches ``W0``).
"""

from __future__ import annotations

import torch
from torch import nn


def spatial_soft_argmax(maps: torch.Tensor) -> torch.Tensor:
    """(B, C, H, W) feature maps -> (B, C, 2) expected (x, y) in [-1, 1] under each map's spatial softmax."""
    b, c, h, w = maps.shape
    prob = maps.flatten(2).softmax(-1).view(b, c, h, w)
    xs = torch.linspace(-1.0, 1.0, w, device=maps.device, dtype=maps.dtype)
    ys = torch.linspace(-1.0, 1.0, h, device=maps.device, dtype=maps.dtype)
    return torch.stack([(prob.sum(2) * xs).sum(-1), (prob.sum(3) * ys).sum(-1)], dim=-1)


def keypoint_loss(points: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """L_kp (our addition, ``LossWeights.keypoints``): the mean squared distance of the first keypoints of
    ``points`` (B, C, 2) to ``targets`` (B, n, 3) rows ``[x, y, visible]`` (``data.keypoint_targets``: the
    subgoal's object and target), over the visible rows; 0 when none is visible."""
    n = targets.shape[1]
    visible = targets[..., 2].to(points.dtype)
    err = ((points[:, :n] - targets[..., :2].to(points.dtype)) ** 2).sum(-1) * visible
    return err.sum() / visible.sum().clamp(min=1.0)


def coordinate_channels(x: torch.Tensor) -> torch.Tensor:
    """(B, C, H, W) -> (B, C + 2, H, W): x and y in [-1, 1] appended as two channels (CoordConv)."""
    b, _, h, w = x.shape
    ys, xs = torch.meshgrid(
        torch.linspace(-1.0, 1.0, h, device=x.device, dtype=x.dtype),
        torch.linspace(-1.0, 1.0, w, device=x.device, dtype=x.dtype),
        indexing="ij",
    )
    return torch.cat([x, xs.expand(b, 1, h, w), ys.expand(b, 1, h, w)], dim=1)


class KeypointEncoder(nn.Module):
    """Pixels (B, 3, S, S) -> memory tokens (B, keypoints + 1, hidden): C soft-argmax keypoints and a summary."""

    def __init__(self, hidden: int, channels: int = 32, keypoints: int = 64):
        super().__init__()
        groups = 8 if channels % 8 == 0 else 1
        self.trunk = nn.Sequential(
            nn.Conv2d(5, channels, 3, stride=2, padding=1),
            nn.GroupNorm(groups, channels),
            nn.ReLU(),
            nn.Conv2d(channels, channels, 3, padding=1),
            nn.GroupNorm(groups, channels),
            nn.ReLU(),
            nn.Conv2d(channels, keypoints, 3, padding=1),
        )
        self.keypoint_in = nn.Linear(2, hidden)
        self.keypoint_id = nn.Parameter(torch.randn(keypoints, hidden) * 0.02)
        self.summary = nn.Sequential(nn.Linear(2 * keypoints, hidden), nn.SiLU(), nn.Linear(hidden, hidden))

    @property
    def num_tokens(self) -> int:
        return self.keypoint_id.shape[0] + 1

    def locate(self, pixels: torch.Tensor) -> torch.Tensor:
        """Pixels (B, 3, S, S) in [-1, 1] -> the keypoints (B, C, 2), (x, y) in [-1, 1]."""
        if pixels.ndim != 4 or pixels.shape[1] != 3:
            raise ValueError(f"observation: the conv observation encoder needs (B, 3, S, S) pixels, got "
                             f"{tuple(pixels.shape)}")
        return spatial_soft_argmax(self.trunk(coordinate_channels(pixels.to(self.keypoint_id.dtype))))

    def forward(self, pixels: torch.Tensor | None = None, points: torch.Tensor | None = None) -> torch.Tensor:
        """Memory tokens of ``pixels``, or of their keypoints ``points`` when already located (``locate``)."""
        if points is None:
            if pixels is None:
                raise ValueError("observation: the conv observation encoder needs pixels or their keypoints")
            points = self.locate(pixels)
        tokens = self.keypoint_in(points) + self.keypoint_id[None]
        return torch.cat([tokens, self.summary(points.flatten(1))[:, None]], dim=1)
