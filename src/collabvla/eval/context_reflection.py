"""ContextReflection evaluation on the held-out split (paper Sec. 4, Table 1's ConRef column).

On episodes never seen in training (``collabvla.data.heldout``) the model reflects on each Context Reflection
sample; we score

* the ask decision against the ground-truth label: accuracy, precision, recall, F1;
* the reflection against the reference: ROUGE-L F and token F1 (automatic), and an LLM judge's score when an
  OpenAI-compatible endpoint is configured;
* multimodal retention: exact-match accuracy on held-out simulator-scene questions (colours, counts,
  left/right, what is in the gripper), so the claim that stage 2 keeps multimodal understanding can be checked
  against No-Tuning (a stage-1 checkpoint).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from tqdm import tqdm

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
) -> dict[str, Any]:
    """Metrics of ``model`` (a ``CollabVLA``) on the held-out split of the datasets at ``roots``."""
    from collabvla.data.heldout import heldout_split
    from collabvla.data.mixture import stage_dataset

    model.eval()
    threshold = model.config.ask_threshold
    refl_set = heldout_split(model.config, roots, seed=seed)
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
        "reflection": reflection_text_metrics(predictions, references) if n else None,
    }
    if judge is not None and n:
        out["judge"] = judge.mean_score(predictions, references)

    qa_set = stage_dataset(model.config, roots, 2, split="heldout", seed=seed)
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


def write_context_reflection(results: dict[str, Any], out_dir: str | Path) -> Path:
    return atomic_write_json(Path(out_dir) / "context_reflection.json", results, indent=2)
