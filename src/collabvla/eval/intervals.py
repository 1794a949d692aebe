"""95% intervals for Table 2's numbers: Wilson for success rates, a seeded bootstrap over episodes for Time and Dream.

- :func:`wilson_interval`: the Wilson score interval of ``successes`` out of ``episodes`` (in percent), which
  stays inside [0, 100] and is not degenerate at 0 or n successes (where the normal approximation is).
- :func:`row_numbers`: Table 2's Time (normalised across the rows, ``metrics.normalize_time``) and Dream (mean
  of the per-task Dreams) of several rows from their episode logs, the same numbers ``collabvla report`` shows.
- :func:`bootstrap_time_dream`: a percentile bootstrap of those two. One replicate resamples, with replacement,
  each row's episodes *within each task* (the same count), recomputes every row's raw times and Dreams, and
  normalises Time across the replicate's rows, since Time is only defined relative to the other rows. The
  interval is the 2.5th-97.5th percentile of the replicates where the number exists (a replicate without a
  successful episode has no Time). Seeded: the same logs and seed give the same interval.

Numpy only, like the rest of ``collabvla.eval``'s metrics (no torch, no simulator).
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Mapping, Sequence

import numpy as np

from collabvla.eval.metrics import EpisodeLog, _mean_or_none, dream, mean_time, normalize_time

Z95 = 1.959963984540054  # the standard normal's 97.5th percentile
BOOTSTRAP_REPLICATES = 1000


def wilson_interval(successes: int, episodes: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a success rate, in percent: ``(low, high)``."""
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes <= 0:
        raise ValueError(f"wilson_interval: episodes must be a positive integer, got {episodes!r}")
    if isinstance(successes, bool) or not isinstance(successes, int) or not 0 <= successes <= episodes:
        raise ValueError(f"wilson_interval: successes must be an integer in [0, {episodes}], got {successes!r}")
    p = successes / episodes
    denom = 1 + z * z / episodes
    centre = (p + z * z / (2 * episodes)) / denom
    half = z * math.sqrt(p * (1 - p) / episodes + z * z / (4 * episodes * episodes)) / denom
    return 100.0 * max(0.0, centre - half), 100.0 * min(1.0, centre + half)


def by_task(logs: Sequence[EpisodeLog]) -> dict[str, list[EpisodeLog]]:
    groups: dict[str, list[EpisodeLog]] = defaultdict(list)
    for log in logs:
        groups[log.task].append(log)
    return dict(groups)


def row_numbers(
    logs: Mapping[str, Mapping[str, Sequence[EpisodeLog]]], collaborative: Mapping[str, bool]
) -> dict[str, dict[str, float | None]]:
    """``{row: {"time", "dream"}}`` of rows given as ``logs[row][task]`` (episode logs): Time is the mean over
    tasks of ``normalize_time`` across the rows, Dream the mean of the per-task Dreams (``None``: the paper's "-")."""
    if not logs:
        raise ValueError("row_numbers: expected at least one row")
    raw = {row: {t: mean_time(g) for t, g in tasks.items()} for row, tasks in logs.items()}
    norm = normalize_time(raw)
    return {
        row: {
            "time": norm[row]["mean"],
            "dream": _mean_or_none(dream(g, collaborative[row]) for g in tasks.values()),
        }
        for row, tasks in logs.items()
    }


def bootstrap_time_dream(
    logs: Mapping[str, Mapping[str, Sequence[EpisodeLog]]],
    collaborative: Mapping[str, bool],
    replicates: int = BOOTSTRAP_REPLICATES,
    seed: int = 0,
) -> dict[str, dict[str, tuple[float, float] | None]]:
    """``{row: {"time": (low, high) | None, "dream": (low, high) | None}}``: 95% percentile-bootstrap intervals
    over episodes (resampled within each row and task; Time normalised across each replicate's rows)."""
    if replicates < 1:
        raise ValueError(f"bootstrap_time_dream: replicates must be >= 1, got {replicates}")
    rng = np.random.default_rng(seed)
    draws: dict[str, dict[str, list[float]]] = {row: {"time": [], "dream": []} for row in logs}
    for _ in range(replicates):
        sample = {
            row: {t: [g[i] for i in rng.integers(0, len(g), len(g))] for t, g in tasks.items()}
            for row, tasks in logs.items()
        }
        for row, numbers in row_numbers(sample, collaborative).items():
            for key, value in numbers.items():
                if value is not None:
                    draws[row][key].append(value)
    return {
        row: {key: _percentile_interval(values) for key, values in numbers.items()}
        for row, numbers in draws.items()
    }


def _percentile_interval(values: list[float]) -> tuple[float, float] | None:
    if not values:
        return None
    low, high = np.percentile(values, [2.5, 97.5])
    return float(low), float(high)
