"""Whether an ordering the paper claims holds in a set of evaluated rows, read from 95% intervals.

Each row's numbers come with their 95% intervals (:func:`row_stats`: SR pooled over the row's episodes with a
Wilson interval, Time and Dream as Table 2 computes them with bootstrap intervals, ``collabvla.eval.intervals``).
A :class:`Claim` says that one row is better than each of some others on one metric (SR: higher is better; Time
and Dream: lower is better). The rule (docs/table2.md, "The ordering rule"), per pair:

- ``true`` when the better row's interval lies wholly on the better side of the other's (no overlap);
- ``false`` when it lies wholly on the worse side;
- ``"undecided"`` when the two intervals overlap, or either row has no number (no successful episode: no Time,
  no Dream).

A claim over several rows holds (``true``) when every pair does, fails (``false``) when any pair fails, and is
``"undecided"`` otherwise. Non-overlap of two 95% intervals is a conservative reading (it is stricter than a 5%
test of the difference), so ``true`` and ``false`` are strong statements and ``"undecided"`` is common at small
episode counts.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from collabvla.eval.intervals import BOOTSTRAP_REPLICATES, bootstrap_time_dream, by_task, row_numbers, wilson_interval
from collabvla.eval.metrics import EpisodeLog

UNDECIDED = "undecided"
HIGHER_IS_BETTER = {"sr": True, "time": False, "dream": False}
Verdict = bool | str  # True, False or UNDECIDED


@dataclass(frozen=True)
class Claim:
    """``better`` beats each row of ``than`` on ``metric`` (``sr``, ``time`` or ``dream``)."""

    text: str
    metric: str
    better: str
    than: tuple[str, ...]

    def __post_init__(self) -> None:
        if self.metric not in HIGHER_IS_BETTER:
            raise ValueError(f"Claim.metric: expected one of {', '.join(HIGHER_IS_BETTER)}, got {self.metric!r}")


def compare(a: Mapping[str, float] | None, b: Mapping[str, float] | None, metric: str) -> Verdict:
    """Whether ``a`` beats ``b`` on ``metric``: numbers with ``low``/``high`` 95% bounds (``None``: no number)."""
    if a is None or b is None:
        return UNDECIDED
    if HIGHER_IS_BETTER[metric]:
        a, b = {"low": -a["high"], "high": -a["low"]}, {"low": -b["high"], "high": -b["low"]}
    if a["high"] < b["low"]:
        return True
    if a["low"] > b["high"]:
        return False
    return UNDECIDED


def combine(verdicts: Sequence[Verdict]) -> Verdict:
    """A claim over several pairs: false if any pair is false, true if every pair is true, else undecided."""
    if any(v is False for v in verdicts):
        return False
    if verdicts and all(v is True for v in verdicts):
        return True
    return UNDECIDED


def evaluate(claim: Claim, stats: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """The claim with its verdict, and the verdict of each pair (rows in ``stats``; unknown rows raise)."""
    missing = [r for r in (claim.better, *claim.than) if r not in stats]
    if missing:
        raise ValueError(f"claim {claim.text!r}: no such row(s): {', '.join(missing)}")
    pairs = [
        {"than": r, "holds": compare(stats[claim.better][claim.metric], stats[r][claim.metric], claim.metric)}
        for r in claim.than
    ]
    return {
        "claim": claim.text,
        "metric": claim.metric,
        "better": claim.better,
        "than": list(claim.than),
        "holds": combine([p["holds"] for p in pairs]),
        "pairs": pairs,
    }


def row_stats(
    results: Mapping[str, Mapping[str, Any]], replicates: int = BOOTSTRAP_REPLICATES, seed: int = 0
) -> dict[str, dict[str, Any]]:
    """Per row (``results[row]``: a ``results.json`` with ``episode_logs``): whether it asks, its episodes and
    successes, and ``sr``, ``time``, ``dream`` as ``{"value", "low", "high"}`` (``None``: no number)."""
    logs: dict[str, dict[str, list[EpisodeLog]]] = {}
    for row, r in results.items():
        episodes = r.get("episode_logs")
        if not episodes:
            raise ValueError(f"row {row!r}: its results.json has no episode_logs (intervals need the episodes)")
        logs[row] = by_task([EpisodeLog.from_dict(e) for e in episodes])
    asks = {row: bool(r.get("collaborative", False)) for row, r in results.items()}
    points = row_numbers(logs, asks)
    bounds = bootstrap_time_dream(logs, asks, replicates, seed)
    stats = {}
    for row, tasks in logs.items():
        n = sum(len(g) for g in tasks.values())
        k = sum(e.success for g in tasks.values() for e in g)
        low, high = wilson_interval(k, n)
        stats[row] = {
            "asks": asks[row],
            "episodes": n,
            "successes": k,
            "sr": {"value": 100.0 * k / n, "low": low, "high": high},
            **{key: _number(points[row][key], bounds[row][key]) for key in ("time", "dream")},
        }
    return stats


def _number(value: float | None, bounds: tuple[float, float] | None) -> dict[str, float] | None:
    if value is None or bounds is None:
        return None
    return {"value": value, "low": bounds[0], "high": bounds[1]}
