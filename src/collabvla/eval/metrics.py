"""The paper's metrics (Sec. 4, Table 2 and Table "real"), computed from plain Python data.

Four groups, in the order a reader meets them in the paper:

1. **Closed-loop simulation** (Table 2): an ``EpisodeLog`` per evaluated episode; **SR** (success rate, %),
   **LEN** (mean fraction of subgoals completed), **Time** (mean wall time of successful episodes,
   normalised across models per task by :func:`normalize_time`) and **Dream** (asks per episode for
   collaborative models, explicit reasoning generations for the others, successful episodes only);
   :func:`results_from_episodes` turns a model's logs into the ``results.json`` dictionary.
2. **ContextReflection** (Sec. 4, Table 1's ConRef column): ask-decision accuracy / precision / recall / F1
   (:func:`ask_metrics`) and reflection text quality against a reference (:func:`rouge_l_f`,
   :func:`token_f1`, :func:`reflection_text_metrics`; an LLM judge lives in ``collabvla.eval.judge``).
3. **Multimodal retention**: exact-match accuracy on held-out simulator-scene questions
   (:func:`scene_qa_accuracy`), to compare stage 2 against No-Tuning.
4. **Real-world scoring** (Sec. 4.3): four credit tiers per task family (:func:`score_real_world`).

Every edge case (one model, p95 == p5, no successful episodes, a model missing a task, ...) is defined
here and in ``docs/metrics.md``. Only numpy is needed; nothing from ``collabvla.sim``'s simulator is
imported.
"""

from __future__ import annotations

import math
import re
from collections import Counter, defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from collabvla.sim.names import TASKS

# --------------------------------------------------------------------------------------------------------
# 1. Closed-loop simulation: one log per episode
# --------------------------------------------------------------------------------------------------------


@dataclass
class EpisodeLog:
    """What the evaluator records about one closed-loop episode (filled by ``collabvla eval``).

    ``subgoal_fraction`` is the fraction of the hidden script's subgoals completed (Table 2's LEN for this
    episode). ``num_asks`` counts questions put to the human; ``num_reasoning_generations`` counts explicit
    reasoning generations (reflections decoded), or is ``None`` when the model produces none at inference
    time. An episode that crashed is a failure: ``success`` is False and ``error`` holds the message.
    """

    task: str
    variant: str
    seed: int
    success: bool
    subgoal_fraction: float
    wall_time_s: float
    num_asks: int = 0
    num_reasoning_generations: int | None = None
    reflections: list[str] = field(default_factory=list)
    questions: list[str] = field(default_factory=list)
    replies: list[str | None] = field(default_factory=list)
    error: str | None = None
    video: str | None = None  # path of the episode's mp4, when one was recorded
    num_candidates: int | None = None  # plausible targets of an ambiguous episode (from its hidden script)
    # the highest p(ask) of the episode's steps (``collabvla calibrate --rollouts`` scores episodes by it)
    max_ask_probability: float = 0.0
    # an injected fault (``collabvla eval --fault``; ``collabvla.sim.faults``): its kind, the drops injected, and
    # the asks after the last of its drops (None unless all of them were injected: the policy never carried
    # an item often enough)
    fault: str | None = None
    faults_injected: int = 0
    asks_after_faults: int | None = None
    # a run under a simulated inference delay (``collabvla eval --delay D --async-chunks M``): the mode, the delay,
    # the control steps the episode took, the mean jerk at chunk boundaries (``boundary_jerk``) and the stalls
    async_chunks: str | None = None
    delay: int | None = None
    control_steps: int | None = None
    boundary_jerk: float | None = None
    stalls: int | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.task, str) or not self.task:
            raise ValueError(f"EpisodeLog.task: expected a non-empty task name, got {self.task!r}")
        if not isinstance(self.variant, str) or not self.variant:
            raise ValueError(f"EpisodeLog.variant: expected a non-empty variant name, got {self.variant!r}")
        if not isinstance(self.success, (bool, np.bool_)):
            raise ValueError(f"EpisodeLog.success: expected a bool, got {self.success!r}")
        self.success = bool(self.success)
        frac = float(self.subgoal_fraction)
        if not (math.isfinite(frac) and 0.0 <= frac <= 1.0):
            raise ValueError(f"EpisodeLog.subgoal_fraction: expected a number in [0, 1], got {frac!r}")
        self.subgoal_fraction = frac
        wall = float(self.wall_time_s)
        if not (math.isfinite(wall) and wall >= 0.0):
            raise ValueError(f"EpisodeLog.wall_time_s: expected a finite number >= 0, got {wall!r}")
        self.wall_time_s = wall
        _check_count("num_asks", self.num_asks)
        _check_count("faults_injected", self.faults_injected)
        if self.asks_after_faults is not None:
            _check_count("asks_after_faults", self.asks_after_faults)
            if self.asks_after_faults > self.num_asks:
                raise ValueError(f"EpisodeLog.asks_after_faults: {self.asks_after_faults} is more than num_asks "
                                 f"({self.num_asks})")
        if self.num_reasoning_generations is not None:
            _check_count("num_reasoning_generations", self.num_reasoning_generations)
        if self.error is not None and self.success:
            raise ValueError("EpisodeLog.success: an episode with an error must be recorded as a failure")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> EpisodeLog:
        known = {f for f in cls.__dataclass_fields__}
        unknown = set(d) - known
        if unknown:
            raise ValueError(
                f"EpisodeLog: unknown field(s) {sorted(unknown)}; expected some of {sorted(known)}"
            )
        return cls(**d)


def _check_count(name: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise ValueError(f"EpisodeLog.{name}: expected an integer >= 0, got {value!r}")


def _require_logs(logs: Sequence[EpisodeLog], what: str) -> None:
    if len(logs) == 0:
        raise ValueError(f"{what}: expected at least one EpisodeLog, got none")


def success_rate(logs: Sequence[EpisodeLog]) -> float:
    """SR in percent: ``100 * (# successful episodes) / (# episodes)``; crashed episodes count as failures."""
    _require_logs(logs, "success_rate")
    return 100.0 * sum(log.success for log in logs) / len(logs)


def mean_len(logs: Sequence[EpisodeLog]) -> float:
    """LEN: the mean fraction of subgoals completed, over *all* episodes (failures included), in [0, 1]."""
    _require_logs(logs, "mean_len")
    return float(np.mean([log.subgoal_fraction for log in logs]))


def mean_time(logs: Sequence[EpisodeLog]) -> float | None:
    """Raw Time: mean wall time (s) of the *successful* episodes; ``None`` when none succeeded."""
    _require_logs(logs, "mean_time")
    times = [log.wall_time_s for log in logs if log.success]
    return float(np.mean(times)) if times else None


def dream(logs: Sequence[EpisodeLog], collaborative: bool) -> float | None:
    """Dream (Table 2 note): over the *successful* episodes, the mean number of human-ask calls for a
    collaborative model, or of explicit reasoning generations for a non-collaborative one.

    ``None`` (the paper's "-") when no episode succeeded, or when a non-collaborative model records no
    reasoning generations at all (``num_reasoning_generations is None`` in every successful episode).
    """
    _require_logs(logs, "dream")
    done = [log for log in logs if log.success]
    if not done:
        return None
    if collaborative:
        return float(np.mean([log.num_asks for log in done]))
    counts = [log.num_reasoning_generations for log in done if log.num_reasoning_generations is not None]
    if not counts:
        return None
    if len(counts) != len(done):
        raise ValueError(
            "EpisodeLog.num_reasoning_generations: recorded for some successful episodes but None for others"
        )
    return float(np.mean(counts))


def _task_order(tasks: Iterable[str]) -> list[str]:
    """Table 2 order (``collabvla.sim.names.TASKS``), then any other task names alphabetically."""
    present = set(tasks)
    return [t for t in TASKS if t in present] + sorted(present - set(TASKS))


def _mean_or_none(values: Iterable[float | None]) -> float | None:
    kept = [v for v in values if v is not None]
    return float(np.mean(kept)) if kept else None


def results_from_episodes(model: str, logs: Sequence[EpisodeLog], collaborative: bool) -> dict[str, Any]:
    """A model's ``results.json`` dictionary (schema in docs/metrics.md) from its episode logs.

    ``tasks[task]`` holds ``sr`` (%), ``len`` (fraction), ``time_s`` (raw mean wall time of successful
    episodes, ``None`` without successes), ``dream`` and ``episodes``; extras ``successes`` and ``errors``.
    ``variants[variant]`` pools the episodes of a variant across tasks (``sr``, ``len``, ``episodes``).
    ``overall`` averages the per-task values over tasks (macro mean, as the paper's "Avg." rows), and
    ``episode_logs`` keeps every episode, crashed ones included.
    """
    if not isinstance(model, str) or not model:
        raise ValueError(f"results_from_episodes: model must be a non-empty name, got {model!r}")
    _require_logs(logs, "results_from_episodes")
    by_task: dict[str, list[EpisodeLog]] = defaultdict(list)
    by_variant: dict[str, list[EpisodeLog]] = defaultdict(list)
    for log in logs:
        if not isinstance(log, EpisodeLog):
            raise ValueError(f"results_from_episodes: expected EpisodeLog items, got {type(log).__name__}")
        by_task[log.task].append(log)
        by_variant[log.variant].append(log)

    tasks: dict[str, dict[str, Any]] = {}
    for task in _task_order(by_task):
        group = by_task[task]
        tasks[task] = {
            "sr": success_rate(group),
            "len": mean_len(group),
            "time_s": mean_time(group),
            "dream": dream(group, collaborative),
            "episodes": len(group),
            "successes": sum(log.success for log in group),
            "errors": sum(log.error is not None for log in group),
        }
    variants = {
        v: {"sr": success_rate(g), "len": mean_len(g), "episodes": len(g)}
        for v, g in sorted(by_variant.items())
    }
    overall = {
        "sr": float(np.mean([t["sr"] for t in tasks.values()])),
        "len": float(np.mean([t["len"] for t in tasks.values()])),
        "dream": _mean_or_none(t["dream"] for t in tasks.values()),
        "episodes": len(logs),
        "errors": sum(t["errors"] for t in tasks.values()),
    }
    out = {
        "model": model,
        "collaborative": bool(collaborative),
        "tasks": tasks,
        "variants": variants,
        "overall": overall,
        "episode_logs": [log.to_dict() for log in logs],
    }
    if any(log.fault is not None for log in logs):
        out["faults"] = fault_summary(logs)
    if any(log.delay is not None for log in logs):
        out["execution"] = execution_summary(logs)
    return out


def boundary_jerk(actions: Sequence[np.ndarray], boundaries: Sequence[int], dims: int = 3) -> float | None:
    """The mean jerk at chunk boundaries: ``||a_b - 2 a_{b-1} + a_{b-2}||`` over the first ``dims`` (motion)
    dimensions of the executed actions, at each index ``b >= 2`` where a new chunk's first action ran. The actions
    are end-effector displacements per step (velocities), so this second difference is the change of acceleration
    per step: a chunk that continues the last one smoothly scores near 0, a jump scores high. None without
    boundaries past the first two steps."""
    a = np.asarray(actions, dtype=np.float64)
    values = [float(np.linalg.norm(a[b, :dims] - 2 * a[b - 1, :dims] + a[b - 2, :dims]))
              for b in boundaries if 2 <= b < len(a)]
    return float(np.mean(values)) if values else None


def execution_summary(logs: Sequence[EpisodeLog]) -> dict[str, Any]:
    """SR, control steps and boundary jerk of episodes run under a simulated delay (docs/metrics.md, "execution")."""
    _require_logs(logs, "execution_summary")
    modes = sorted({(log.async_chunks, log.delay) for log in logs}, key=str)
    if len(modes) != 1:
        raise ValueError(f"execution_summary: expected one (async_chunks, delay), got {modes}")
    jerks = [log.boundary_jerk for log in logs if log.boundary_jerk is not None]
    return {
        "async_chunks": modes[0][0],
        "delay": modes[0][1],
        "episodes": len(logs),
        "sr": success_rate(logs),
        "control_steps": float(np.mean([log.control_steps or 0 for log in logs])),
        "boundary_jerk": float(np.mean(jerks)) if jerks else None,
        "stalls": int(sum(log.stalls or 0 for log in logs)),
    }


def fault_summary(logs: Sequence[EpisodeLog]) -> dict[str, Any]:
    """SR and asks of episodes with injected faults (``collabvla eval --fault``; docs/metrics.md, "faults").

    ``faulted`` pools the episodes whose fault kind had all its drops injected (the others never carried an item
    often enough to be tested): their ``sr`` (%), ``asks`` (mean asks per episode), ``asks_after`` (mean asks
    after the last drop) and ``asked_after`` (% of them that asked at least once after it). ``fault`` is the
    kind, ``episodes`` all the episodes, ``injected`` the drops injected in all.
    """
    _require_logs(logs, "fault_summary")
    kinds = sorted({log.fault for log in logs if log.fault is not None})
    if len(kinds) != 1:
        raise ValueError(f"fault_summary: expected the episodes of one fault kind, got {kinds or 'none'}")
    tested = [log for log in logs if log.asks_after_faults is not None]
    faulted: dict[str, Any] = {"episodes": len(tested)}
    if tested:
        faulted.update(
            sr=success_rate(tested),
            asks=float(np.mean([log.num_asks for log in tested])),
            asks_after=float(np.mean([log.asks_after_faults for log in tested])),
            asked_after=100.0 * sum(bool(log.asks_after_faults) for log in tested) / len(tested),
        )
    return {
        "fault": kinds[0],
        "episodes": len(logs),
        "injected": sum(log.faults_injected for log in logs),
        "sr": success_rate(logs),
        "faulted": faulted,
    }


def normalize_time(raw: Mapping[str, Mapping[str, float | None]]) -> dict[str, dict[str, Any]]:
    """Table 2's Time: per task, clipped-percentile scaling of the raw times across models, then the mean.

    ``raw[model][task]`` is the mean raw time of a model's successful episodes on a task. Per task ``t``,
    with ``p5``/``p95`` the 5th/95th percentiles (``numpy.percentile``, linear interpolation) of the raw
    times of the models that have one::

        T~ = clip(T_raw, p5, p95)
        T_norm = floor(5 + 90 * (T~ - p5) / (p95 - p5) + 0.5)        # an int in [5, 95]

    ``out[model]["mean"]`` is the mean of the model's ``T_norm`` over the tasks it has one for.

    Edge cases: a model with no successful episode on a task (``None`` or NaN), or without the task at all,
    gets ``None`` for that task and is left out of that task's percentiles; if it has no value on any task
    its ``mean`` is ``None``. When ``p95 == p5`` (one model, or every model equally fast) every clipped time
    equals ``p5``, so the numerator is 0 and every model scores 5 on that task. Negative or infinite times
    raise ``ValueError``.
    """
    if not isinstance(raw, Mapping) or not raw:
        raise ValueError("normalize_time: raw must map model -> {task: mean time}, got an empty mapping")
    times: dict[str, dict[str, float]] = {}
    for model, per_task in raw.items():
        if not isinstance(per_task, Mapping):
            raise ValueError(
                f"normalize_time: raw[{model!r}] must map task -> time, got {type(per_task).__name__}"
            )
        times[model] = {}
        for task, value in per_task.items():
            if task == "mean":
                raise ValueError(f"normalize_time: raw[{model!r}]: 'mean' is reserved for the average")
            if value is None:
                continue
            try:
                t = float(value)
            except (TypeError, ValueError):
                t = -1.0  # reported just below
            if math.isnan(t):
                continue
            if not math.isfinite(t) or t < 0:
                raise ValueError(
                    f"normalize_time: raw[{model!r}][{task!r}] must be a time >= 0, got {value!r}"
                )
            times[model][task] = t

    all_tasks = _task_order(task for per_task in raw.values() for task in per_task)
    out: dict[str, dict[str, Any]] = {model: {} for model in raw}
    for task in all_tasks:
        values = [times[m][task] for m in raw if task in times[m]]
        p5, p95 = (float(p) for p in np.percentile(values, [5, 95])) if values else (0.0, 0.0)
        for model in raw:
            if task not in times[model]:
                out[model][task] = None  # no successful episode (or not evaluated): no Time
                continue
            clipped = min(max(times[model][task], p5), p95)
            scaled = 0.0 if p95 == p5 else (clipped - p5) / (p95 - p5)
            out[model][task] = int(math.floor(5 + 90 * scaled + 0.5))
    for model in raw:
        out[model]["mean"] = _mean_or_none(out[model][t] for t in all_tasks)
    return out


# --------------------------------------------------------------------------------------------------------
# 2. ContextReflection: ask decisions and reflection text
# --------------------------------------------------------------------------------------------------------


def ask_metrics(labels: Sequence[bool], predictions: Sequence[bool]) -> dict[str, float | int]:
    """Ask-decision quality: accuracy, precision, recall and F1 of "ask" (positive) against the labels.

    A ratio whose denominator is zero (no predicted asks for precision, no labelled asks for recall) is
    0.0, as scikit-learn's default ``zero_division``; the raw counts ``tp``/``fp``/``fn``/``tn`` come along
    so a reader can tell. Items may be bools or 0/1.
    """
    if len(labels) != len(predictions):
        raise ValueError(
            f"ask_metrics: labels ({len(labels)}) and predictions ({len(predictions)}) differ in length"
        )
    if len(labels) == 0:
        raise ValueError("ask_metrics: expected at least one example, got none")
    y = [_as_bool("labels", v) for v in labels]
    p = [_as_bool("predictions", v) for v in predictions]
    tp = sum(a and b for a, b in zip(y, p, strict=True))
    fp = sum((not a) and b for a, b in zip(y, p, strict=True))
    fn = sum(a and (not b) for a, b in zip(y, p, strict=True))
    tn = len(y) - tp - fp - fn
    precision = tp / (tp + fp) if tp + fp else 0.0
    recall = tp / (tp + fn) if tp + fn else 0.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return {
        "accuracy": (tp + tn) / len(y),
        "precision": precision,
        "recall": recall,
        "f1": f1,
        "tp": tp,
        "fp": fp,
        "fn": fn,
        "tn": tn,
        "n": len(y),
    }


def _as_bool(name: str, value: Any) -> bool:
    if isinstance(value, (bool, np.bool_)) or value in (0, 1):
        return bool(value)
    raise ValueError(f"ask_metrics: {name} must hold bools or 0/1, got {value!r}")


_TOKEN = re.compile(r"[a-z0-9]+")


def tokenize(text: str) -> list[str]:
    """Lower-cased alphanumeric words; punctuation and whitespace only separate them."""
    if not isinstance(text, str):
        raise ValueError(f"tokenize: expected a string, got {type(text).__name__}")
    return _TOKEN.findall(text.lower())


def _lcs_length(a: Sequence[str], b: Sequence[str]) -> int:
    """Length of the longest common subsequence (dynamic programming, one row at a time)."""
    if len(a) < len(b):
        a, b = b, a
    row = [0] * (len(b) + 1)
    for x in a:
        prev_diag = 0
        for j, y in enumerate(b, start=1):
            prev_diag, row[j] = row[j], (prev_diag + 1 if x == y else max(row[j], row[j - 1]))
    return row[-1]


def rouge_l_f(prediction: str, reference: str) -> float:
    """ROUGE-L F1 (Lin, 2004) over :func:`tokenize` words: ``2PR/(P+R)`` with ``P = LCS/|pred|``,
    ``R = LCS/|ref|``. Both empty: 1.0; exactly one empty: 0.0."""
    pred, ref = tokenize(prediction), tokenize(reference)
    if not pred or not ref:
        return float(not pred and not ref)
    lcs = _lcs_length(pred, ref)
    if lcs == 0:
        return 0.0
    p, r = lcs / len(pred), lcs / len(ref)
    return 2 * p * r / (p + r)


def token_f1(prediction: str, reference: str) -> float:
    """SQuAD-style bag-of-words F1 over :func:`tokenize` words. Both empty: 1.0; exactly one empty: 0.0."""
    pred, ref = tokenize(prediction), tokenize(reference)
    if not pred or not ref:
        return float(not pred and not ref)
    common = sum((Counter(pred) & Counter(ref)).values())
    if common == 0:
        return 0.0
    p, r = common / len(pred), common / len(ref)
    return 2 * p * r / (p + r)


def reflection_text_metrics(predictions: Sequence[str], references: Sequence[str]) -> dict[str, float | int]:
    """Mean ROUGE-L F and token F1 of generated reflections against reference reflections, pair by pair."""
    if len(predictions) != len(references):
        raise ValueError(
            f"reflection_text_metrics: predictions ({len(predictions)}) and references ({len(references)}) "
            "differ in length"
        )
    if len(predictions) == 0:
        raise ValueError("reflection_text_metrics: expected at least one pair, got none")
    pairs = list(zip(predictions, references, strict=True))
    return {
        "rouge_l_f": float(np.mean([rouge_l_f(p, r) for p, r in pairs])),
        "token_f1": float(np.mean([token_f1(p, r) for p, r in pairs])),
        "n": len(pairs),
    }


# --------------------------------------------------------------------------------------------------------
# 3. Multimodal retention: held-out simulator-scene questions
# --------------------------------------------------------------------------------------------------------


def scene_qa_accuracy(predictions: Sequence[str], answers: Sequence[str]) -> float:
    """Exact-match accuracy (in [0, 1]) after :func:`tokenize` normalisation (case, punctuation, spacing)."""
    if len(predictions) != len(answers):
        raise ValueError(
            f"scene_qa_accuracy: predictions ({len(predictions)}) and answers ({len(answers)}) "
            "differ in length"
        )
    if len(predictions) == 0:
        raise ValueError("scene_qa_accuracy: expected at least one question, got none")
    return float(np.mean([tokenize(p) == tokenize(a) for p, a in zip(predictions, answers, strict=True)]))


# --------------------------------------------------------------------------------------------------------
# 4. Real-world scoring (Sec. 4.3)
# --------------------------------------------------------------------------------------------------------

# The four difficulty tiers of every real-world task family and their credit (sum 100).
REAL_WORLD_TIERS: dict[str, int] = {"basic": 10, "distractors": 20, "clarification": 30, "long_horizon": 40}
# The paper's five families (Task1..Task5 of its table); a sheet may use other names.
REAL_WORLD_FAMILIES: tuple[str, ...] = (
    "pick_place",
    "drawer_store",
    "drawer_retrieve",
    "sort_items",
    "clear_waste",
)


def normalize_tier(name: str) -> str:
    """``"Long-horizon"``, ``"long horizon"`` and ``"long_horizon"`` all name the same tier."""
    key = re.sub(r"[\s\-]+", "_", str(name).strip().lower())
    if key not in REAL_WORLD_TIERS:
        raise ValueError(f"tier: expected one of {', '.join(REAL_WORLD_TIERS)}, got {name!r}")
    return key


@dataclass(frozen=True)
class TierOutcome:
    """One tier instance of one real-world trial.

    ``credit`` is the points earned, from 0 to the tier's credit (partial credit: e.g. 3 of 4 steps of a
    40-point long-horizon instance earn 30); ``completed`` is whether the instance was fully completed.
    Give either or both: ``completed`` alone earns full or no credit; ``credit`` alone counts as completed
    exactly when it is the full credit; both must agree (completed <=> full credit). ``trial`` identifies
    the run of the four tiers (e.g. ``"cr5-3"``: arm and trial number).
    """

    model: str
    family: str
    tier: str
    trial: str = "1"
    credit: float | None = None
    completed: bool | None = None

    def __post_init__(self) -> None:
        for name in ("model", "family", "trial"):
            if not str(getattr(self, name)).strip():
                raise ValueError(f"TierOutcome.{name}: expected a non-empty value")
        object.__setattr__(self, "tier", normalize_tier(self.tier))
        full = REAL_WORLD_TIERS[self.tier]
        credit, completed = self.credit, self.completed
        if credit is None and completed is None:
            raise ValueError(
                f"TierOutcome({self.model}, {self.family}, {self.tier}): give credit or completed"
            )
        if credit is not None:
            credit = float(credit)
            if not (math.isfinite(credit) and 0 <= credit <= full):
                raise ValueError(
                    f"TierOutcome.credit: expected points in [0, {full}] for {self.tier}, got {credit!r}"
                )
        if completed is not None and credit is not None and bool(completed) != (credit == full):
            raise ValueError(
                f"TierOutcome({self.model}, {self.family}, {self.tier}, trial {self.trial}): "
                f"completed={completed} "
                f"disagrees with credit={credit} (full credit is {full})"
            )
        if credit is None:
            credit = float(full) if completed else 0.0
        object.__setattr__(self, "credit", credit)
        object.__setattr__(self, "completed", credit == full)


def score_real_world(outcomes: Iterable[TierOutcome]) -> dict[str, dict[str, dict[str, float | int]]]:
    """Sec. 4.3: per model and family, ``sr`` = mean number of fully completed tier instances per trial
    (0-4) and ``score`` = mean summed credit per trial normalised to [0, 100] (the four credits sum to
    100); ``trials`` counts the trials. ``out[model]["avg"]`` averages ``sr`` and ``score`` over families.

    Every trial must list all four tiers exactly once (a missing tier is an error, not a silent 0).
    Families keep their order of first appearance.
    """
    trials: dict[tuple[str, str, str], dict[str, TierOutcome]] = {}
    for o in outcomes:
        if not isinstance(o, TierOutcome):
            raise ValueError(f"score_real_world: expected TierOutcome items, got {type(o).__name__}")
        tiers = trials.setdefault((o.model, o.family, o.trial), {})
        if o.tier in tiers:
            raise ValueError(
                f"score_real_world: {o.model} / {o.family} / trial {o.trial}: tier {o.tier} given twice"
            )
        tiers[o.tier] = o
    if not trials:
        raise ValueError("score_real_world: expected at least one tier outcome, got none")

    total = sum(REAL_WORLD_TIERS.values())
    per: dict[str, dict[str, list[tuple[int, float]]]] = {}
    for (model, family, trial), tiers in trials.items():
        missing = [t for t in REAL_WORLD_TIERS if t not in tiers]
        if missing:
            raise ValueError(
                f"score_real_world: {model} / {family} / trial {trial}: missing tier(s) {', '.join(missing)}"
            )
        sr = sum(bool(o.completed) for o in tiers.values())
        score = 100.0 * sum(float(o.credit or 0.0) for o in tiers.values()) / total
        per.setdefault(model, {}).setdefault(family, []).append((sr, score))

    out: dict[str, dict[str, dict[str, float | int]]] = {}
    for model, families in per.items():
        out[model] = {
            family: {
                "sr": float(np.mean([s for s, _ in runs])),
                "score": float(np.mean([c for _, c in runs])),
                "trials": len(runs),
            }
            for family, runs in families.items()
        }
        out[model]["avg"] = {
            "sr": float(np.mean([f["sr"] for f in out[model].values()])),
            "score": float(np.mean([f["score"] for f in out[model].values()])),
            "trials": sum(int(f["trials"]) for f in out[model].values()),
        }
    return out
