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

Goal reader (``ActionExpertConfig.goal_reader``, our addition): ``GoalEncoder`` turns the goal text (the
instruction and the human's tips so far, ``prompts.reader_goal``) into a code that FiLMs the trunk's two hidden
layers, ``h * (1 + gamma) + beta`` after each GroupNorm, as RT-1 FiLMs its image encoder with the instruction.
Without it the keypoints cannot tell the red carrot from the green one, so an answer the human gives cannot steer
where the arm goes unless z carries it, and a VLM trained from scratch does not route it there (docs/model.md).

Deeper trunk (``ActionExpertConfig.conv_blocks``, our addition): residual blocks of a dilated 3x3 convolution,
GroupNorm (FiLMed by the goal code like the trunk's) and ReLU, between the trunk's second layer and its keypoint
maps. Each keypoint map then sees 39 input pixels rather than 11 with 3 blocks: the item's kind as well as its
colour (the red carrot, not the red block beside it), and the arm around it. Trained alone on the benchmark's
demos it generalised no better than the 3-layer trunk (docs/benchmark.md, "The reader on the states the policy
visits"), so it is off by default.
"""

from __future__ import annotations

import torch
from torch import nn

from collabvla.prompts import MAX_READER_GOAL_TOKENS

# Keypoints 0 and 1 are L_kp's: the subgoal's object and target (``data.keypoint_targets.KEYPOINT_TARGETS``).
LABELLED_KEYPOINTS = 2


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


class GoalEncoder(nn.Module):
    """Goal-token embeddings (B, L, d_embed) with their mask (B, L) -> a goal code (B, dim): a linear map, learned
    positions (so "the red carrot on the blue plate" differs from "the blue carrot on the red plate"), one
    transformer layer and the mean over the goal's tokens. The embeddings are the language model's own (frozen
    ``W0``), so the code reads the goal in the VLM's vocabulary."""

    def __init__(self, embed_dim: int, dim: int = 64, max_tokens: int = MAX_READER_GOAL_TOKENS):
        super().__init__()
        self.max_tokens = max_tokens
        self.embed_in = nn.Linear(embed_dim, dim)
        self.position = nn.Parameter(torch.randn(max_tokens, dim) * 0.02)
        self.layer = nn.TransformerEncoderLayer(dim, 4, 2 * dim, dropout=0.0, batch_first=True, norm_first=True)
        self.norm = nn.LayerNorm(dim)

    def forward(self, embeds: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        if embeds.ndim != 3 or mask.shape != embeds.shape[:2]:
            raise ValueError(f"goal: expected embeddings (B, L, d) and a mask (B, L), got {tuple(embeds.shape)} and "
                             f"{tuple(mask.shape)}")
        embeds, mask = embeds[:, : self.max_tokens], mask[:, : self.max_tokens].bool()
        mask = mask | ~mask.any(1, keepdim=True)  # an empty goal reads its padding rather than nothing
        x = self.embed_in(embeds.to(self.position.dtype)) + self.position[None, : embeds.shape[1]]
        x = self.layer(x, src_key_padding_mask=~mask)
        weights = mask[..., None].to(x.dtype)
        return self.norm((x * weights).sum(1) / weights.sum(1))


class ResidualBlock(nn.Module):
    """x + ReLU(FiLM(GroupNorm(dilated 3x3 conv(x)))): one block of the reader's deeper trunk."""

    def __init__(self, channels: int, groups: int, dilation: int):
        super().__init__()
        self.conv = nn.Conv2d(channels, channels, 3, padding=dilation, dilation=dilation)
        self.norm = nn.GroupNorm(groups, channels)

    def forward(self, x: torch.Tensor, film: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        h = self.norm(self.conv(x))
        if film is not None:
            h = h * (1 + film[0]) + film[1]
        return x + torch.relu(h)


BLOCK_DILATIONS = (2, 4, 1)  # block i of the deeper trunk has dilation BLOCK_DILATIONS[i % 3]


class KeypointEncoder(nn.Module):
    """Pixels (B, 3, S, S) -> C soft-argmax keypoints (``locate``) -> memory tokens (B, C + 1, hidden): one per
    keypoint and a summary (``forward``).

    ``goal_dim``: the trunk's hidden layers are FiLMed by a goal code (B, goal_dim) (``GoalEncoder``); its
    projection starts at zero, so an untrained goal path leaves the reader as it is without one. ``blocks``:
    residual dilated blocks (``ResidualBlock``) before the keypoint maps (``ActionExpertConfig.conv_blocks``)."""

    FILM_AFTER = (1, 4)  # the trunk's two GroupNorms
    MAPS = 6  # the trunk's last layer, which makes the keypoint maps

    def __init__(self, hidden: int, channels: int = 32, keypoints: int = 64, goal_dim: int | None = None,
                 blocks: int = 0):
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
        self.blocks = nn.ModuleList(
            ResidualBlock(channels, groups, BLOCK_DILATIONS[i % len(BLOCK_DILATIONS)]) for i in range(blocks)
        )
        self.keypoint_in = nn.Linear(2, hidden)
        self.keypoint_id = nn.Parameter(torch.randn(keypoints, hidden) * 0.02)
        self.summary = nn.Sequential(nn.Linear(2 * keypoints, hidden), nn.SiLU(), nn.Linear(hidden, hidden))
        self.goal_film = None
        if goal_dim:
            self.goal_film = nn.Linear(goal_dim, 2 * channels * (len(self.FILM_AFTER) + blocks))
            nn.init.zeros_(self.goal_film.weight)
            nn.init.zeros_(self.goal_film.bias)

    @property
    def num_tokens(self) -> int:
        return self.keypoint_id.shape[0] + 1

    def locate(self, pixels: torch.Tensor, goal: torch.Tensor | None = None) -> torch.Tensor:
        """Pixels (B, 3, S, S) in [-1, 1] -> the keypoints (B, C, 2), (x, y) in [-1, 1]. ``goal``: the goal code
        (B, goal_dim), required when built with ``goal_dim`` and refused otherwise."""
        if pixels.ndim != 4 or pixels.shape[1] != 3:
            raise ValueError(f"observation: the conv observation encoder needs (B, 3, S, S) pixels, got "
                             f"{tuple(pixels.shape)}")
        if (goal is None) != (self.goal_film is None):
            raise ValueError("goal: the goal reader needs a goal code (B, goal_dim)" if goal is None else
                             "goal: this reader was built without a goal reader (action_expert.goal_reader)")
        x = coordinate_channels(pixels.to(self.keypoint_id.dtype))
        films = () if goal is None else self.goal_film(goal.to(x.dtype))[..., None, None].chunk(
            2 * (len(self.FILM_AFTER) + len(self.blocks)), dim=1)
        for i, layer in enumerate(self.trunk):
            if i == self.MAPS:
                for b, block in enumerate(self.blocks):
                    j = 2 * (len(self.FILM_AFTER) + b)
                    x = block(x, (films[j], films[j + 1]) if films else None)
            x = layer(x)
            if films and i in self.FILM_AFTER:
                j = 2 * self.FILM_AFTER.index(i)
                x = x * (1 + films[j]) + films[j + 1]
        return spatial_soft_argmax(x)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """Memory tokens (B, C + 1, hidden) of keypoints (B, C, 2) that ``locate`` found."""
        tokens = self.keypoint_in(points) + self.keypoint_id[None]
        return torch.cat([tokens, self.summary(points.flatten(1))[:, None]], dim=1)
