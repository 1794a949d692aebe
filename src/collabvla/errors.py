"""The project's error types. All are ``ValueError`` subclasses, so callers may catch either."""

from __future__ import annotations


class CollabVLAError(ValueError):
    """Base class: bad input that the message names (the field and what was expected)."""


class ConfigError(CollabVLAError):
    """An invalid configuration or an unknown preset/ablation name."""


class InputError(CollabVLAError):
    """A bad observation or batch (wrong shape, dtype, NaN/inf, empty goal, ...)."""


class CheckpointError(CollabVLAError):
    """A checkpoint folder that is missing, truncated, corrupt or of another config."""
