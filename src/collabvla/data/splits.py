"""Which episodes are held out of training: the train / held-out split by episode identity.

An episode's identity is its task family and seed (``collabvla/family``, ``collabvla/seed`` in meta/episodes:
the seed fixes the scene and script), or, for a user's dataset, its folder and index. An identity is held out
when a stable hash of it falls below ``DataConfig.heldout_fraction``, so the same seed of a family is held out
in every dataset and every run, whatever else the datasets hold. When the hash holds out nothing, the
``heldout_min_episodes`` identities with the smallest hashes are held out instead; one identity always stays
in training.

``mixture.build_dataset`` keeps the demos of its split with ``split_indices``; ``heldout.heldout_split`` is
the evaluation set built from the held-out ones.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence

from collabvla.data.demos import Demo

SPLITS = ("train", "heldout")


def episode_identity(demo: Demo) -> str:
    """What must never be shared between training and the held-out split: family and seed (or the key)."""
    if demo.family and demo.seed is not None:
        return f"{demo.family}/seed-{demo.seed}"
    return demo.key


def heldout_score(identity: str) -> float:
    """A stable number in [0, 1) for ``identity`` (the first 8 bytes of its SHA-256)."""
    return int.from_bytes(hashlib.sha256(identity.encode()).digest()[:8], "big") / 2.0**64


def heldout_identities(demos: Sequence[Demo], fraction: float, min_episodes: int) -> set[str]:
    """The identities held out of ``demos`` (see the module docstring)."""
    identities = sorted({episode_identity(d) for d in demos}, key=heldout_score)
    if len(identities) < 2:
        return set()
    held = [i for i in identities if heldout_score(i) < fraction]
    if len(held) < min_episodes:
        held = identities[:min_episodes]
    return set(held[: len(identities) - 1])


def split_indices(demos: Sequence[Demo], split: str, fraction: float, min_episodes: int) -> list[int]:
    """Indices of the demos in ``split`` ("train" or "heldout")."""
    if split not in SPLITS:
        raise ValueError(f"split: expected one of {SPLITS}, got {split!r}")
    held = heldout_identities(demos, fraction, min_episodes)
    return [i for i, d in enumerate(demos) if (episode_identity(d) in held) == (split == "heldout")]
