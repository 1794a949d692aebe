"""Feature statistics in LeRobot's ``stats.json`` form: per episode, then aggregated over episodes.

Per episode and numeric feature: ``min``, ``max``, ``mean``, ``std`` (population, ddof=0) over the frames,
per dimension, and ``count`` (frames). Camera features are summarised per channel on pixels scaled to
[0, 1], shape (3, 1, 1), as LeRobot does. Aggregation is exact: the pooled mean is the count-weighted mean
and the pooled variance ``sum_i n_i (s_i^2 + (m_i - m)^2) / N``. String features have no statistics.
LeRobot 0.6 also writes quantiles (q01..q99) for its quantile normalisation; we leave them out (they cannot
be aggregated exactly from per-episode summaries), which LeRobot's loader accepts.
"""

from __future__ import annotations

from typing import Any

import numpy as np

Stats = dict[str, dict[str, np.ndarray]]


def feature_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """Stats of one feature over the first axis (frames): ``values`` is (T,) or (T, D)."""
    x = np.asarray(values, dtype=np.float64)
    x = x.reshape(x.shape[0], -1)
    return {
        "min": x.min(0),
        "max": x.max(0),
        "mean": x.mean(0),
        "std": x.std(0),
        "count": np.array([x.shape[0]]),
    }


def image_stats(frames: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel stats of (T, H, W, 3) uint8 frames on [0, 1], each of shape (3, 1, 1)."""
    x = np.asarray(frames, dtype=np.float64).reshape(-1, frames.shape[-1]) / 255.0
    stats = {k: v.reshape(-1, 1, 1) for k, v in feature_stats(x).items() if k != "count"}
    stats["count"] = np.array([frames.shape[0]])
    return stats


def aggregate_stats(per_episode: list[Stats]) -> Stats:
    """Exact pooled stats of several episodes' stats (all with the same features)."""
    if not per_episode:
        raise ValueError("aggregate_stats: no episodes")
    out: Stats = {}
    for key in per_episode[0]:
        parts = [s[key] for s in per_episode]
        counts = np.array([float(p["count"][0]) for p in parts])
        total = counts.sum()
        w = (counts / total).reshape((-1,) + (1,) * np.ndim(parts[0]["mean"]))
        means = np.stack([p["mean"] for p in parts])
        mean = (w * means).sum(0)
        var = (w * (np.stack([p["std"] for p in parts]) ** 2 + (means - mean) ** 2)).sum(0)
        out[key] = {
            "min": np.stack([p["min"] for p in parts]).min(0),
            "max": np.stack([p["max"] for p in parts]).max(0),
            "mean": mean,
            "std": np.sqrt(np.maximum(var, 0.0)),
            "count": np.array([int(total)]),
        }
    return out


def stats_to_json(stats: Stats) -> dict[str, dict[str, Any]]:
    return {k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in stats.items()}
