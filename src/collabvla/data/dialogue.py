"""Dialogue logs: an operator's help to a robot, one folder per episode, read back as training samples.

The operator console (``collabvla.serving.console``) writes, per robot session and episode, a folder::

    <root>/<session>/episode_0001/dialogue.jsonl
    <root>/<session>/episode_0001/frames/0001.png        # the frame the question (or tip) was about
    <root>/<session>/episode_0001/frames/0001_after.png  # the frame of the first policy pass with the answer

One JSON object per line, one line per turn::

    {"turn": 1, "kind": "question" | "tip", "instruction": "...", "step": 3, "question": "Which cube?" | null,
     "reflection": "...", "ask_probability": 0.91, "frame": "frames/0001.png",
     "answer": "the red one" | null, "point": [x, y] | null, "box": [x0, y0, x1, y1] | null,
     "latency_s": 4.2 | null, "timed_out": false, "time": "2026-01-01T12:00:00+00:00",
     "after_frame": "frames/0001_after.png" | null, "after_reflection": "..." | null}

``kind`` "question": the policy asked (``reflection`` is its reflection at that step; ``question`` what it
asked); "tip": the operator volunteered a tip unasked. ``answer`` is the text as the operator typed it
(``null`` with a cue alone or no answer); ``point`` / ``box`` a visual cue in pixels of ``frame``.

As Context Reflection samples (:func:`dialogue_samples`, source ``dialogue/<kind>``):

* ``dialogue/ask`` (ask 1): every question, at its frame; the reflection target is the question.
* ``dialogue/tip`` (ask 0): every answered turn, at its ``after_frame`` ([PAST] is the question's frame), with
  the answer as ``<HumanTip>`` (a cue alone: ``CUE_ONLY_TIP``) and a cue's marked frame as a goal image, the
  way the policy sees a reply; the reflection target is the policy's own reflection with the answer
  (``after_reflection``).

Within one log (one episode) answers and marks add up, as the policy keeps them: a later sample's
``<HumanTip>`` holds every earlier answer and its goal images every earlier marked frame.

A log has no robot state or expert actions: proprio and actions are zeros (the normalised mid-range) and the
samples never train the action expert (``imitate`` False), as with the other Context Reflection kinds.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from PIL import Image

from collabvla.data.jsonl import jsonl_objects

if TYPE_CHECKING:  # pragma: no cover
    from collabvla.model.processor import Sample

LOG_NAME = "dialogue.jsonl"
KINDS = ("question", "tip")
SOURCES = ("dialogue/ask", "dialogue/tip")


@dataclass(frozen=True)
class Turn:
    """One line of a dialogue log, its frames loaded."""

    kind: str
    instruction: str
    step: int
    question: str | None
    reflection: str
    ask_probability: float
    frame: np.ndarray
    answer: str | None = None
    point: tuple[float, float] | None = None
    box: tuple[float, float, float, float] | None = None
    latency_s: float | None = None
    timed_out: bool = False
    after_frame: np.ndarray | None = None
    after_reflection: str | None = None
    log: str = ""  # the log file: the turns of one file are one episode
    where: str = ""  # "<file>:<line>"

    @property
    def answered(self) -> bool:
        return bool(self.answer and self.answer.strip()) or self.point is not None or self.box is not None


class DialogueWriter:
    """Appends the turns of one episode to ``folder`` (created on the first turn); each line is flushed."""

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        self.turns = 0

    @property
    def path(self) -> Path:
        return self.folder / LOG_NAME

    def write(self, turn: dict[str, Any], frame: np.ndarray, after_frame: np.ndarray | None = None) -> dict:
        """Write one turn (the keys of the module docstring but ``turn``/``frame``/``after_frame``/``time``)."""
        if turn.get("kind") not in KINDS:
            raise ValueError(f"kind: expected one of {KINDS}, got {turn.get('kind')!r}")
        self.turns += 1
        (self.folder / "frames").mkdir(parents=True, exist_ok=True)
        name = f"frames/{self.turns:04d}.png"
        Image.fromarray(np.ascontiguousarray(frame)).save(self.folder / name)
        after = None
        if after_frame is not None:
            after = f"frames/{self.turns:04d}_after.png"
            Image.fromarray(np.ascontiguousarray(after_frame)).save(self.folder / after)
        line = {
            "turn": self.turns,
            **turn,
            "frame": name,
            "after_frame": after,
            "time": turn.get("time") or datetime.now(timezone.utc).isoformat(timespec="seconds"),
        }
        with self.path.open("a", encoding="utf-8") as f:
            f.write(json.dumps(line, ensure_ascii=False) + "\n")
            f.flush()
        return line


def log_files(root: str | Path) -> list[Path]:
    """Every dialogue log under ``root`` (a log file, an episode folder or a folder of them), sorted."""
    root = Path(root)
    if root.is_file():
        return [root]
    if not root.is_dir():
        raise ValueError(f"{root}: no dialogue log (does not exist)")
    files = sorted(root.rglob(LOG_NAME))
    if not files:
        raise ValueError(f"{root}: no {LOG_NAME} under it")
    return files


def _image(folder: Path, name: Any, where: str, field: str) -> np.ndarray:
    if not isinstance(name, str) or not name:
        raise ValueError(f"{where}: field {field!r}: expected a frame path, got {name!r}")
    path = folder / name
    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB"))
    except OSError as exc:
        raise ValueError(f"{where}: field {field!r}: cannot read {path}: {exc}") from exc


def _coords(value: Any, n: int, where: str, field: str) -> tuple[float, ...] | None:
    if value is None:
        return None
    if not isinstance(value, list) or len(value) != n or not all(isinstance(v, (int, float)) for v in value):
        raise ValueError(f"{where}: field {field!r}: expected {n} numbers, got {value!r}")
    return tuple(float(v) for v in value)


def read_turns(root: str | Path) -> list[Turn]:
    """The turns of every log under ``root``, in file and line order; a bad line raises ``ValueError``."""
    turns: list[Turn] = []
    for path in log_files(root):
        for where, raw in jsonl_objects(path):
            if raw.get("kind") not in KINDS:
                raise ValueError(f"{where}: field 'kind': expected one of {KINDS}")
            after = raw.get("after_frame")
            turns.append(
                Turn(
                    kind=raw["kind"],
                    instruction=str(raw.get("instruction") or ""),
                    step=int(raw.get("step") or 0),
                    question=raw.get("question"),
                    reflection=str(raw.get("reflection") or ""),
                    ask_probability=float(raw.get("ask_probability") or 0.0),
                    frame=_image(path.parent, raw.get("frame"), where, "frame"),
                    answer=raw.get("answer"),
                    point=_coords(raw.get("point"), 2, where, "point"),
                    box=_coords(raw.get("box"), 4, where, "box"),
                    latency_s=raw.get("latency_s"),
                    timed_out=bool(raw.get("timed_out")),
                    after_frame=None if after is None else _image(path.parent, after, where, "after_frame"),
                    after_reflection=raw.get("after_reflection"),
                    log=str(path),
                    where=where,
                )
            )
    return turns


def dialogue_samples(
    turns: Iterable[Turn], proprio_dim: int, chunk_size: int, action_dim: int, image_size: int | None = None
) -> list[tuple[str, Sample]]:
    """``(source, Sample)`` pairs of the turns (see the module docstring); with ``image_size`` every image is
    resized to that square (after a cue is drawn at the logged frame's own scale), as the training data is."""
    from collabvla.model.processor import Sample
    from collabvla.policy.human import CUE_ONLY_TIP, HumanReply

    zeros = dict(proprio=np.zeros(proprio_dim, np.float32), actions=np.zeros((chunk_size, action_dim), np.float32))
    out: list[tuple[str, Sample]] = []
    tips: dict[str, list[str]] = {}  # per episode, as the policy keeps them: every earlier answer and cue
    cues: dict[str, list[np.ndarray]] = {}
    for t in turns:
        before, marks = tips.setdefault(t.log, []), cues.setdefault(t.log, [])
        if t.kind == "question" and t.question:
            sample = Sample(
                image=t.frame,
                goal_text=t.instruction,
                goal_images=tuple(marks),
                human_tip=" ".join(before) or None,
                reflection=t.question,
                ask=1.0,
                imitate=False,
                **zeros,
            )
            out.append(("dialogue/ask", sample))
        if not t.answered:
            continue
        marked = HumanReply(point=t.point, box=t.box).draw(t.frame)
        before.append((t.answer or "").strip() or CUE_ONLY_TIP)
        if marked is not None:
            marks.append(marked)
        if t.after_frame is not None and t.after_reflection:
            out.append(
                (
                    "dialogue/tip",
                    Sample(
                        image=t.after_frame,
                        past_image=t.frame,
                        goal_text=t.instruction,
                        goal_images=tuple(marks),
                        human_tip=" ".join(before),
                        reflection=t.after_reflection,
                        ask=0.0,
                        imitate=False,
                        **zeros,
                    ),
                )
            )
    if image_size is not None:
        out = [(src, _resized(s, image_size)) for src, s in out]
    return out


def _resized(s: Sample, size: int) -> Sample:
    import dataclasses

    def fit(image: np.ndarray | None) -> np.ndarray | None:
        if image is None or image.shape[:2] == (size, size):
            return image
        return np.asarray(Image.fromarray(image).resize((size, size), Image.BILINEAR))

    return dataclasses.replace(
        s, image=fit(s.image), past_image=fit(s.past_image), goal_images=tuple(fit(g) for g in s.goal_images)
    )
