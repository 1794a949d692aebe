"""The held-out ContextReflection evaluation split: episodes (and seeds) never used in training.

Which episodes are held out is decided in ``splits`` (a stable hash of each episode's family and seed, or
folder and index; see there); its names are re-exported here.

``heldout_split(config, roots)`` is the evaluation set: Context Reflection samples of the held-out episodes
only, each with its ground-truth ask label (``sample.ask``) and reference reflection (``sample.reflection``),
balanced in ask like the training corpus; ``dataset.recipes[i].source`` says which kind a sample is.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from collabvla.data.data_config import DataConfig
from collabvla.data.mixture import StageDataset, build_dataset
from collabvla.data.splits import SPLITS, episode_identity, heldout_identities, heldout_score, split_indices

if TYPE_CHECKING:  # pragma: no cover
    from collabvla.config import CollabVLAConfig


def heldout_split(
    config: CollabVLAConfig,
    roots: Sequence[str | Path],
    *,
    data: DataConfig | None = None,
    seed: int = 0,
    norm_stats: dict | None = None,
) -> StageDataset:
    """The held-out ContextReflection evaluation set (``data.heldout_samples`` samples); see the docstring.
    ``norm_stats``: normalise with these (a trained model's) instead of the statistics pooled over ``roots``."""
    return build_dataset(
        config, roots, 2, split="heldout", data=data or DataConfig(), seed=seed, only_reflection=True,
        norm_stats=norm_stats,
    )


__all__ = ["SPLITS", "episode_identity", "heldout_identities", "heldout_score", "heldout_split", "split_indices"]
