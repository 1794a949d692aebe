"""Per-dimension normalisation statistics of a vector feature (actions, proprioception).

The policy predicts actions in [-1, 1] (the DiT's diffusion targets, paper Sec. 3.3) and reads proprioception
in [-1, 1]; ``NormStats`` maps between those and the dataset's units with per-dimension bounds ``lo``, ``hi``:
``x_n = 2 (x - lo) / (hi - lo) - 1``. The paper does not say which bounds; ours are the min and max (``mode``
``"min_max"``, the default, and the only mode of checkpoints saved before the option) or the 1st and 99th
percentiles (``"quantile"``, openpi's choice for its FAST tokenizer), which a few outlying frames cannot
stretch: with min/max, one demo whose joint drifts to 5x the others' range squeezes every other frame's
reading of that joint into a fifth of [-1, 1] (docs/benchmark.md, "Missed-grasp demos"). Mean and std are kept
too. A dimension that never changes (``hi - lo < eps``) maps to 0 and back to its constant value. Values outside
the bounds are not clipped (with quantile bounds 2% of them lie beyond [-1, 1]).

``keep`` (``DataConfig.proprio_keep``; None: every dimension) withholds dimensions from the policy: a dimension
not kept maps to 0 whatever its value, as a constant one does, and back to its mean. Saved with the statistics,
so inference withholds the same ones (docs/data.md, "Withholding proprio dimensions").
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

_EPS = 1e-8
MODES = ("min_max", "quantile")


@dataclass(frozen=True)
class NormStats:
    """min / max / mean / std (and, when known, the 1st / 99th percentiles q01 / q99) per dimension (float64
    arrays of one shape) over ``count`` samples; ``mode`` names the bounds ``normalize`` uses (``MODES``)."""

    min: np.ndarray
    max: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    count: int
    q01: np.ndarray | None = None
    q99: np.ndarray | None = None
    mode: str = "min_max"
    keep: np.ndarray | None = None  # (dim,) bool: the dimensions normalize passes on; None: all

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"NormStats.mode: expected one of {MODES}, got {self.mode!r}")
        if (self.q01 is None) != (self.q99 is None):
            raise ValueError("NormStats.q01 / q99: give both percentiles or neither")
        if self.mode == "quantile" and self.q01 is None:
            raise ValueError("NormStats.mode 'quantile': needs q01 and q99 (NormStats.from_samples computes them)")
        shape = np.shape(self.min)
        names = ("min", "max", "mean", "std") + (() if self.q01 is None else ("q01", "q99"))
        for name in names:
            value = np.asarray(getattr(self, name), dtype=np.float64)
            if value.shape != shape or value.ndim != 1:
                raise ValueError(f"NormStats.{name}: expected a 1-D array of shape {shape}, got {value.shape}")
            if not np.all(np.isfinite(value)):
                raise ValueError(f"NormStats.{name}: contains NaN or inf")
            object.__setattr__(self, name, value)
        if np.any(self.max < self.min):
            raise ValueError("NormStats.max: smaller than min in some dimension")
        if self.q01 is not None and np.any(self.q99 < self.q01):
            raise ValueError("NormStats.q99: smaller than q01 in some dimension")
        if int(self.count) <= 0:
            raise ValueError(f"NormStats.count: expected a positive sample count, got {self.count}")
        if self.keep is not None:
            keep = np.asarray(self.keep)
            if keep.shape != shape or keep.dtype != bool:
                raise ValueError(f"NormStats.keep: expected a bool array of shape {shape}, got {keep.dtype} "
                                 f"{keep.shape}")
            if not keep.any():
                raise ValueError("NormStats.keep: keeps no dimension")
            object.__setattr__(self, "keep", keep)

    @property
    def dim(self) -> int:
        return int(self.min.shape[0])

    @classmethod
    def from_samples(cls, samples: np.ndarray, mode: str = "min_max") -> NormStats:
        """Exact statistics of ``samples`` (N, dim), percentiles included (linear interpolation, numpy's
        default); std is the population std (ddof=0), as in LeRobot."""
        x = np.asarray(samples, dtype=np.float64)
        if x.ndim != 2 or x.shape[0] == 0:
            raise ValueError(f"samples: expected a non-empty (N, dim) array, got shape {x.shape}")
        q01, q99 = np.quantile(x, [0.01, 0.99], axis=0)
        return cls(min=x.min(0), max=x.max(0), mean=x.mean(0), std=x.std(0), count=x.shape[0], q01=q01, q99=q99,
                   mode=mode)

    def with_mode(self, mode: str) -> NormStats:
        """The same statistics normalising with ``mode``'s bounds."""
        return dataclasses.replace(self, mode=mode)

    def keeping(self, dims: Sequence[int]) -> NormStats:
        """The same statistics passing on only the dimensions ``dims`` (indices, at least one); the others
        normalise to 0 (``keep``)."""
        dims = [int(d) for d in dims]
        bad = [d for d in dims if not 0 <= d < self.dim]
        if not dims or bad:
            raise ValueError(f"keep: expected indices in [0, {self.dim}), got {dims}")
        keep = np.zeros(self.dim, dtype=bool)
        keep[dims] = True
        return dataclasses.replace(self, keep=keep)

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi): the values that map to -1 and 1, (min, max) or (q01, q99) by ``mode``."""
        return (self.q01, self.q99) if self.mode == "quantile" else (self.min, self.max)

    def _span(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        lo, hi = self.bounds
        span = hi - lo
        constant = span < _EPS
        return lo, np.where(constant, 1.0, span), constant

    def _check(self, x: np.ndarray, what: str) -> np.ndarray:
        x = np.asarray(x)
        if x.shape[-1:] != (self.dim,):
            raise ValueError(f"{what}: expected last dimension {self.dim}, got shape {x.shape}")
        return x

    def normalize(self, x: np.ndarray) -> np.ndarray:
        """Map ``x`` (..., dim) from dataset units to [-1, 1] (float32)."""
        x = self._check(x, "normalize(x)")
        lo, span, constant = self._span()
        out = 2.0 * (x.astype(np.float64) - lo) / span - 1.0
        return np.where(constant | ~self._kept, 0.0, out).astype(np.float32)

    def unnormalize(self, x: np.ndarray) -> np.ndarray:
        """Map ``x`` (..., dim) from [-1, 1] back to dataset units (float32)."""
        x = self._check(x, "unnormalize(x)")
        lo, span, constant = self._span()
        out = (x.astype(np.float64) + 1.0) / 2.0 * span + lo
        out = np.where(constant, lo, out)
        return np.where(self._kept, out, self.mean).astype(np.float32)

    @property
    def _kept(self) -> np.ndarray:
        return np.ones(self.dim, dtype=bool) if self.keep is None else self.keep

    def to_dict(self) -> dict[str, Any]:
        """The record as JSON-able lists; the percentiles and ``mode`` only when they are not the defaults, so
        a min/max record is LeRobot's stats.json entry as before."""
        d: dict[str, Any] = {
            "min": self.min.tolist(),
            "max": self.max.tolist(),
            "mean": self.mean.tolist(),
            "std": self.std.tolist(),
            "count": int(self.count),
        }
        if self.q01 is not None:
            d["q01"], d["q99"] = self.q01.tolist(), self.q99.tolist()
        if self.mode != "min_max":
            d["mode"] = self.mode
        if self.keep is not None:
            d["keep"] = [int(i) for i in np.flatnonzero(self.keep)]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> NormStats:
        missing = [k for k in ("min", "max", "mean", "std", "count") if k not in d]
        if missing:
            raise ValueError(f"NormStats: missing keys {missing}")
        stats = cls(
            min=np.asarray(d["min"], dtype=np.float64),
            max=np.asarray(d["max"], dtype=np.float64),
            mean=np.asarray(d["mean"], dtype=np.float64),
            std=np.asarray(d["std"], dtype=np.float64),
            count=int(d["count"]),
            q01=None if d.get("q01") is None else np.asarray(d["q01"], dtype=np.float64),
            q99=None if d.get("q99") is None else np.asarray(d["q99"], dtype=np.float64),
            mode=str(d.get("mode", "min_max")),
        )
        return stats if d.get("keep") is None else stats.keeping(d["keep"])
