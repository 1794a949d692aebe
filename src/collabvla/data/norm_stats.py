"""Per-dimension normalisation statistics of a vector feature (actions, proprioception).

The policy predicts actions in [-1, 1] (the DiT's diffusion targets, paper Sec. 3.3) and reads proprioception
in [-1, 1]; ``NormStats`` maps between those and the dataset's units with the per-dimension min/max:
``x_n = 2 (x - min) / (max - min) - 1``. Mean and std are kept too (a checkpoint can embed the whole record
and a user can choose z-scoring later). A dimension that never changes (``max - min < eps``) maps to 0 and
back to its constant value. Values outside the recorded range are not clipped.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

_EPS = 1e-8


@dataclass(frozen=True)
class NormStats:
    """min / max / mean / std per dimension (float64 arrays of one shape) over ``count`` samples."""

    min: np.ndarray
    max: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    count: int

    def __post_init__(self) -> None:
        shape = np.shape(self.min)
        for name in ("min", "max", "mean", "std"):
            value = np.asarray(getattr(self, name), dtype=np.float64)
            if value.shape != shape or value.ndim != 1:
                raise ValueError(f"NormStats.{name}: expected a 1-D array of shape {shape}, got {value.shape}")
            if not np.all(np.isfinite(value)):
                raise ValueError(f"NormStats.{name}: contains NaN or inf")
            object.__setattr__(self, name, value)
        if np.any(self.max < self.min):
            raise ValueError("NormStats.max: smaller than min in some dimension")
        if int(self.count) <= 0:
            raise ValueError(f"NormStats.count: expected a positive sample count, got {self.count}")

    @property
    def dim(self) -> int:
        return int(self.min.shape[0])

    @classmethod
    def from_samples(cls, samples: np.ndarray) -> NormStats:
        """Exact statistics of ``samples`` (N, dim); std is the population std (ddof=0), as in LeRobot."""
        x = np.asarray(samples, dtype=np.float64)
        if x.ndim != 2 or x.shape[0] == 0:
            raise ValueError(f"samples: expected a non-empty (N, dim) array, got shape {x.shape}")
        return cls(min=x.min(0), max=x.max(0), mean=x.mean(0), std=x.std(0), count=x.shape[0])

    def _span(self) -> tuple[np.ndarray, np.ndarray]:
        span = self.max - self.min
        constant = span < _EPS
        return np.where(constant, 1.0, span), constant

    def _check(self, x: np.ndarray, what: str) -> np.ndarray:
        x = np.asarray(x)
        if x.shape[-1:] != (self.dim,):
            raise ValueError(f"{what}: expected last dimension {self.dim}, got shape {x.shape}")
        return x

    def normalize(self, x: np.ndarray) -> np.ndarray:
        """Map ``x`` (..., dim) from dataset units to [-1, 1] (float32)."""
        x = self._check(x, "normalize(x)")
        span, constant = self._span()
        out = 2.0 * (x.astype(np.float64) - self.min) / span - 1.0
        return np.where(constant, 0.0, out).astype(np.float32)

    def unnormalize(self, x: np.ndarray) -> np.ndarray:
        """Map ``x`` (..., dim) from [-1, 1] back to dataset units (float32)."""
        x = self._check(x, "unnormalize(x)")
        span, constant = self._span()
        out = (x.astype(np.float64) + 1.0) / 2.0 * span + self.min
        return np.where(constant, self.min, out).astype(np.float32)

    def to_dict(self) -> dict[str, Any]:
        return {
            "min": self.min.tolist(),
            "max": self.max.tolist(),
            "mean": self.mean.tolist(),
            "std": self.std.tolist(),
            "count": int(self.count),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> NormStats:
        missing = [k for k in ("min", "max", "mean", "std", "count") if k not in d]
        if missing:
            raise ValueError(f"NormStats: missing keys {missing}")
        return cls(
            min=np.asarray(d["min"], dtype=np.float64),
            max=np.asarray(d["max"], dtype=np.float64),
            mean=np.asarray(d["mean"], dtype=np.float64),
            std=np.asarray(d["std"], dtype=np.float64),
            count=int(d["count"]),
        )
