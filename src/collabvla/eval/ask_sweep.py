"""The asking trade-off: success and help rate against the ask threshold (``collabvla eval --ask-thresholds``).

One sweep plays the *same* episodes (same tasks, seeds and sampler noise) once per threshold, so the points
differ only in where the policy asked. Each point reports, per episode variant and pooled:

- ``sr``: success rate (%);
- ``asks_per_episode``: questions put to the human per episode (the help rate);
- ``asks_per_unambiguous_episode``: the same over the episodes whose hidden script has no ambiguity (questions
  the episode did not need; ``None`` when the sweep has no such episode).

The threshold the checkpoint asks at by default (its calibrated one, ``collabvla calibrate``, else its config's)
is always one of the points, marked ``default`` with its ``source``, so a plot shows the calibrated point as a
measured one. ``ask_sweep.json`` is what ``collabvla report --ask-sweep`` reads; its plot draws SR and asks per
episode against the threshold, one line per variant.
"""

from __future__ import annotations

import json
import os
from collections import defaultdict
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from collabvla.eval.metrics import EpisodeLog, success_rate

SWEEP_FILE = "ask_sweep.json"
ALL = "all"  # the pooled group's name beside the variants


def threshold_folder(threshold: float) -> str:
    """The sub-folder of a sweep that holds one threshold's ``results.json`` and ``episodes.jsonl``."""
    return f"threshold_{threshold:.6g}"


def sweep_thresholds(thresholds: Sequence[float], default: float) -> list[float]:
    """The thresholds to play, ascending and without repeats, with the checkpoint's default one added."""
    return sorted({float(t) for t in thresholds} | {float(default)})


def _group_stats(logs: Sequence[EpisodeLog]) -> dict[str, Any]:
    unambiguous = [lg for lg in logs if lg.num_candidates is None]
    return {
        "episodes": len(logs),
        "sr": success_rate(logs),
        "asks_per_episode": float(np.mean([lg.num_asks for lg in logs])),
        "unambiguous_episodes": len(unambiguous),
        "asks_per_unambiguous_episode": float(np.mean([lg.num_asks for lg in unambiguous])) if unambiguous else None,
    }


def sweep_point(threshold: float, logs: Sequence[EpisodeLog]) -> dict[str, Any]:
    """One threshold's point: the pooled stats and one entry per episode variant."""
    if not logs:
        raise ValueError(f"ask sweep: threshold {threshold} has no episodes")
    by_variant: dict[str, list[EpisodeLog]] = defaultdict(list)
    for log in logs:
        by_variant[log.variant].append(log)
    groups = {ALL: _group_stats(logs)} | {v: _group_stats(g) for v, g in sorted(by_variant.items())}
    return {"threshold": float(threshold), "folder": threshold_folder(threshold), "groups": groups}


def build_sweep(
    model: str,
    points: Mapping[float, Sequence[EpisodeLog]],
    default: Mapping[str, Any],
    eval_config: Mapping[str, Any],
) -> dict[str, Any]:
    """``ask_sweep.json``'s dictionary: ``default`` is ``{"value", "source"[, "calibration"]}`` (the threshold the
    checkpoint asks at unless overridden, from ``eval.runner``); ``points`` maps each threshold to its episodes."""
    value = float(default["value"])
    if value not in points:
        raise ValueError(f"ask sweep: the default threshold {value} is not among the points {sorted(points)}")
    return {
        "model": model,
        "default": dict(default),
        "eval_config": dict(eval_config),
        "points": [sweep_point(t, points[t]) | {"default": t == value} for t in sorted(points)],
    }


def load_sweep(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a sweep (``ask_sweep.json`` or the folder holding it), with a clear error when it is not one."""
    p = Path(path)
    if p.is_dir():
        p = p / SWEEP_FILE
    if not p.is_file():
        raise FileNotFoundError(f"no {SWEEP_FILE} at {path} (written by `collabvla eval --ask-thresholds`)")
    try:
        sweep = json.loads(p.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{p}: not JSON ({exc})") from exc
    if not isinstance(sweep, dict) or not isinstance(sweep.get("points"), list) or not sweep["points"]:
        raise ValueError(f"{p}: not an ask sweep (no 'points')")
    for point in sweep["points"]:
        if not isinstance(point, dict) or not {"threshold", "groups", "default"} <= set(point):
            raise ValueError(f"{p}: a point lacks 'threshold', 'groups' or 'default'")
    return sweep


def _series(sweeps: Sequence[dict[str, Any]]) -> dict[str, list[tuple[float, dict[str, Any], bool]]]:
    """Per variant (over every sweep given): (threshold, stats, default?) sorted by threshold. ``all`` is kept
    only when no variant is there (a sweep of one variant has ``all`` equal to it)."""
    series: dict[str, list[tuple[float, dict[str, Any], bool]]] = defaultdict(list)
    for sweep in sweeps:
        for point in sweep["points"]:
            for group, stats in point["groups"].items():
                if group != ALL:
                    series[group].append((float(point["threshold"]), stats, bool(point["default"])))
    if not series:
        for sweep in sweeps:
            for point in sweep["points"]:
                series[ALL].append((float(point["threshold"]), point["groups"][ALL], bool(point["default"])))
    return {k: sorted(v, key=lambda item: item[0]) for k, v in sorted(series.items())}


def _fmt(value: float | None, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def render_sweep_markdown(sweeps: Sequence[dict[str, Any]]) -> str:
    """One row per (variant, threshold): SR, asks per episode, asks per unambiguous episode; * marks the default."""
    lines = [
        "| variant | ask threshold | episodes | SR (%) | asks / episode | asks / unambiguous episode |",
        "|---|---|---|---|---|---|",
    ]
    for variant, items in _series(sweeps).items():
        for threshold, stats, default in items:
            lines.append(
                f"| {variant} | {threshold:.6g}{' *' if default else ''} | {stats['episodes']} | "
                f"{_fmt(stats['sr'], 1)} | {_fmt(stats['asks_per_episode'], 2)} | "
                f"{_fmt(stats['asks_per_unambiguous_episode'], 2)} |"
            )
    sources = sorted({s["default"].get("source", "?") for s in sweeps})
    lines.append(f"\n\\* the checkpoint's default threshold ({', '.join(sources)})")
    return "\n".join(lines) + "\n"


def plot_sweep(sweeps: Sequence[dict[str, Any]], path: str | os.PathLike[str]) -> Path:
    """SR (left) and asks per episode (right) against the ask threshold, one line per variant; the default
    (calibrated) point is drawn as a star. Asks on unambiguous episodes are dashed. The thresholds are evenly
    spaced, labelled with their values: the ones that matter for a saturated ask head differ in the 4th decimal."""
    from collabvla.eval.report import new_figure, save_png

    series = _series(sweeps)
    ticks = sorted({t for items in series.values() for t, _, _ in items})
    where = {t: i for i, t in enumerate(ticks)}
    fig = new_figure(max(9.0, 0.9 * len(ticks) * 2), 3.8)
    ax_sr, ax_asks = fig.subplots(1, 2)
    for i, (variant, items) in enumerate(series.items()):
        xs = [where[t] for t, _, _ in items]
        colour = f"C{i}"
        ax_sr.plot(xs, [s["sr"] for _, s, _ in items], marker="o", color=colour, label=variant)
        ax_asks.plot(xs, [s["asks_per_episode"] for _, s, _ in items], marker="o", color=colour, label=variant)
        unamb = [(where[t], s["asks_per_unambiguous_episode"]) for t, s, _ in items if s["unambiguous_episodes"]]
        if unamb and any(s["unambiguous_episodes"] < s["episodes"] for _, s, _ in items):
            ax_asks.plot([x for x, _ in unamb], [a for _, a in unamb], linestyle="--", color=colour,
                         label=f"{variant}: unambiguous episodes")
        for t, s, default in items:
            if default:
                ax_sr.scatter([where[t]], [s["sr"]], marker="*", s=180, color=colour, zorder=3)
                ax_asks.scatter([where[t]], [s["asks_per_episode"]], marker="*", s=180, color=colour, zorder=3)
    sources = ", ".join(sorted({s["default"].get("source", "?") for s in sweeps}))
    for ax, label in ((ax_sr, "SR (%)"), (ax_asks, "asks per episode")):
        ax.set_xticks(range(len(ticks)), [f"{t:.6g}" for t in ticks], rotation=30, ha="right")
        ax.set_xlabel("ask threshold (ask when p(ask) >= it; evenly spaced)")
        ax.set_ylabel(label)
    ax_sr.set_ylim(0, 100)
    ax_asks.set_ylim(bottom=0)
    ax_sr.set_title(f"success (star: default threshold, {sources})", fontsize="medium")
    ax_asks.set_title("help rate", fontsize="medium")
    ax_asks.legend(fontsize="small")
    return save_png(fig, path)


def write_sweep_report(sweeps: Sequence[dict[str, Any]], out_dir: str | os.PathLike[str]) -> dict[str, Path]:
    """Write ``ask_tradeoff.md`` and ``ask_tradeoff.png`` into ``out_dir``."""
    from collabvla.io import atomic_write_text

    out = Path(out_dir)
    return {
        "ask_tradeoff": atomic_write_text(out / "ask_tradeoff.md", render_sweep_markdown(sweeps)),
        "ask_tradeoff_plot": plot_sweep(sweeps, out / "ask_tradeoff.png"),
    }
