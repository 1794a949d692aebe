"""CollabVLA: a vision-language-action policy that reflects, asks and acts.

The public names are imported lazily so that light entry points (the CLI's ``--help``, the simulator,
the metrics) do not pay for importing torch and transformers.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

_EXPORTS = {
    "CollabVLA": "collabvla.model.collabvla",
    "CollabVLAConfig": "collabvla.config",
    "Observation": "collabvla.policy.types",
    "StepResult": "collabvla.policy.types",
    "CollabPolicy": "collabvla.policy.policy",
}

__all__ = ["CollabPolicy", "CollabVLA", "CollabVLAConfig", "Observation", "StepResult", "__version__"]

if TYPE_CHECKING:  # pragma: no cover
    from collabvla.config import CollabVLAConfig
    from collabvla.model.collabvla import CollabVLA
    from collabvla.policy.policy import CollabPolicy
    from collabvla.policy.types import Observation, StepResult


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'collabvla' has no attribute {name!r}")
