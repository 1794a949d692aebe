"""ContextReflection evaluation on the held-out split (paper Sec. 4, Table 1's ConRef column).

On episodes never seen in training (``collabvla.data.heldout``) the model reflects on each Context Reflection
sample; we score

* the ask decision against the ground-truth label: accuracy, precision, recall, F1, at the threshold the policy
  asks at (an explicit one, else the checkpoint's calibrated one, else the config's: ``collabvla.calibration``);
* the reflection against the reference: ROUGE-L F and token F1 (automatic), and an LLM judge's score when an
  OpenAI-compatible endpoint is configured;
* multimodal retention: exact-match accuracy on held-out simulator-scene questions (colours, counts,
  left/right, what is in the gripper), so the claim that stage 2 keeps multimodal understanding can be checked
  against No-Tuning (a stage-1 checkpoint).

``heldout_ask_scores`` gives the ask head's raw scores and labels on the same split, which ``collabvla
calibrate`` turns into a calibrated threshold.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from collabvla.calibration import resolve_ask_threshold
from collabvla.eval.judge import LLMJudge
from collabvla.eval.metrics import ask_metrics, reflection_text_metrics, scene_qa_accuracy
from collabvla.io import atomic_write_json

SCENE_QA_SOURCE = "scene_qa"


def evaluate_context_reflection(
    model: Any,
    roots: Sequence[str | Path],
    *,
    judge: LLMJudge | None = None,
    max_samples: int = 100,
    max_questions: int = 50,
    seed: int = 0,
    progress: bool = True,
    ask_threshold: float | None = None,
) -> dict[str, Any]:
    """Metrics of ``model`` (a ``CollabVLA``) on the held-out split of the datasets at ``roots``.

    Asks are scored at ``ask_threshold`` when given, else at the checkpoint's calibrated threshold, else at the
    config's (``out["ask_threshold"]`` says which).
    """
    from collabvla.data.heldout import heldout_split
    from collabvla.data.mixture import stage_dataset

    model.eval()
    threshold, threshold_source = resolve_ask_threshold(
        model.config.ask_threshold, model.ask_calibration, ask_threshold
    )
    refl_set = heldout_split(model.config, roots, seed=seed, norm_stats=model.norm_stats)
    n = min(len(refl_set), max_samples)
    labels, asks, predictions, references = [], [], [], []
    for i in tqdm(range(n), desc="context reflection", disable=not progress):
        sample = refl_set[i]
        pred = model.predict_step(sample, with_actions=False)
        labels.append(bool(sample.ask))
        asks.append(model.config.use_ask and pred.ask_probability >= threshold)
        predictions.append(pred.reflection)
        references.append(sample.reflection)
    out: dict[str, Any] = {
        "samples": n,
        "ask": ask_metrics(labels, asks) if n else None,
        "ask_threshold": {"value": threshold, "source": threshold_source},
        "reflection": reflection_text_metrics(predictions, references) if n else None,
    }
    if judge is not None and n:
        out["judge"] = judge.mean_score(predictions, references)

    qa_set = stage_dataset(model.config, roots, 2, split="heldout", seed=seed, norm_stats=model.norm_stats)
    qa_idx = [i for i, r in enumerate(qa_set.recipes) if r.source == SCENE_QA_SOURCE][:max_questions]
    answers, truths = [], []
    for i in tqdm(qa_idx, desc="scene questions", disable=not progress):
        sample = qa_set[i]
        answers.append(model.predict_step(sample, with_actions=False).reflection)
        truths.append(sample.reflection)
    out["multimodal_retention"] = {
        "questions": len(qa_idx),
        "accuracy": scene_qa_accuracy(answers, truths) if qa_idx else None,
    }
    out["examples"] = [
        {"reference": r, "prediction": p, "ask_label": y, "asked": a}
        for r, p, y, a in list(zip(references, predictions, labels, asks, strict=True))[:20]
    ]
    return out


@dataclass(frozen=True)
class AskScores:
    """The ask head's scores on held-out samples: ``scores[i]`` = p(ask), ``labels[i]`` = asking was needed, and
    where each sample comes from (``episodes[i]``, ``frames[i]``: its demo index and timestep in the split)."""

    scores: np.ndarray
    labels: np.ndarray
    episodes: np.ndarray
    frames: np.ndarray

    def distinct(self, label: bool) -> dict[str, int]:
        """How many samples of ``label``, and how many distinct episodes and (episode, frame) cases they come from."""
        keep = self.labels == label
        cases = set(zip(self.episodes[keep].tolist(), self.frames[keep].tolist(), strict=True))
        return {"samples": int(keep.sum()), "episodes": len({e for e, _ in cases}), "cases": len(cases)}


def heldout_ask_scores(
    model: Any, roots: Sequence[str | Path], *, samples: int, seed: int = 0, progress: bool = True
) -> AskScores:
    """The ask head's score p(ask) and the ground-truth ask label (True: asking was needed) of ``samples`` held-out
    Context Reflection samples of the datasets at ``roots`` (episodes never trained on; ``heldout_split``).

    Each score is what ``CollabPolicy`` compares with its threshold: ``ask_probability`` of the pooled reflection
    the model decodes for the sample (``predict_step``).
    """
    from collabvla.data.data_config import DataConfig
    from collabvla.data.heldout import heldout_split

    model.eval()
    refl_set = heldout_split(
        model.config, roots, data=DataConfig(heldout_samples=samples), seed=seed, norm_stats=model.norm_stats
    )
    scores, labels = [], []
    for i in tqdm(range(len(refl_set)), desc="ask scores", disable=not progress):
        sample = refl_set[i]
        scores.append(model.predict_step(sample, with_actions=False).ask_probability)
        labels.append(bool(sample.ask))
    recipes = refl_set.recipes[: len(scores)]
    return AskScores(
        scores=np.asarray(scores, dtype=np.float64),
        labels=np.asarray(labels, dtype=bool),
        episodes=np.asarray([r.demo for r in recipes], dtype=np.int64),
        frames=np.asarray([r.t for r in recipes], dtype=np.int64),
    )


def write_context_reflection(results: dict[str, Any], out_dir: str | Path) -> Path:
    return atomic_write_json(Path(out_dir) / "context_reflection.json", results, indent=2)
