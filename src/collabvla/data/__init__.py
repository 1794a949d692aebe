"""Training data: LeRobot v3 episodes, multimodal goals, Context Reflection (paper Sec. 3.2).

The public front (see docs/training_data.md)::

    from collabvla.data import DataConfig, heldout_split, stage_dataset

These names are imported lazily, like ``collabvla``'s own, so importing a light submodule (the LeRobot
layout, the errors) does not import torch, the model's processor and the whole mixture.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

_EXPORTS = {
    "DataConfig": "collabvla.data.data_config",
    "heldout_split": "collabvla.data.heldout",
    "stage_dataset": "collabvla.data.mixture",
}

__all__ = ["DataConfig", "heldout_split", "stage_dataset"]

if TYPE_CHECKING:  # pragma: no cover
    from collabvla.data.data_config import DataConfig
    from collabvla.data.heldout import heldout_split
    from collabvla.data.mixture import stage_dataset


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'collabvla.data' has no attribute {name!r}")
