"""The people a ``CollabPolicy`` can ask (paper Sec. 3.3 "Inference" and Sec. 4 "hidden script").

A human is any object with ``answer(question, image) -> str | HumanReply | None`` (``None``: no answer, go on
autonomously). Three come with the package:

* ``TerminalHuman`` — a person at a terminal: prints the question and where the current frame was saved,
  reads one line; a timeout means "proceed autonomously".
* ``ScriptedHuman`` — the simulated human of Collab-Sim: answers from an episode's hidden script (the object,
  order or place the question is about), "I don't know" when the script is silent; counts queries. With
  ``wording`` it words its answer to the ambiguity as the training data does ("train"), in held-out free-form
  words ("heldout") or by the object's name alone ("name") (``collabvla.sim.paraphrase``).
* ``LLMHuman`` — an LLM given the question and the hidden script, as the paper's evaluation does; any
  OpenAI-compatible chat endpoint, off unless configured.

``HUMANS`` names who can answer in Collab-Sim (the ``--human`` choices of ``collabvla eval`` and ``collabvla run``)
and ``make_human`` builds one for an episode.

A reply may carry a visual cue (a clicked point or a box on the current image): ``HumanReply``.
"""

from __future__ import annotations

import json
import queue
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np
from PIL import Image, ImageDraw

from collabvla.llm import ChatEndpoint, chat

CUE_COLOUR = (255, 0, 255)  # magenta: rare in tabletop scenes
DONT_KNOW = "I don't know"
CUE_ONLY_TIP = "look at the marked spot"  # the tip a visual cue that comes without words becomes

# Who answers a Collab-Sim episode's questions: ``--human`` of ``collabvla eval`` and ``collabvla run``.
# "misleading": the scripted human answering for another candidate (``sim.scripts.decoy_script``): does the hint
# steer the actions? "paraphrase" / "name": the scripted human in held-out free-form words, or saying the name
# alone (``sim.paraphrase``). "terminal": a person at this terminal (one episode at a time). "web": a person at the
# operator console's web page (``serving.console``; ``collabvla run --human web``).
HUMANS: tuple[str, ...] = ("scripted", "paraphrase", "name", "misleading", "llm", "terminal", "web", "none")
HUMAN_HELP = (
    "who answers questions: scripted (the hidden script, in the training data's words), paraphrase (the same "
    "facts in held-out free-form words), name (the meant object's name alone), misleading (the script's words "
    "for another candidate), llm (an LLM given the script; --llm-url, --llm-model), terminal (you, at this "
    "terminal), web (you, on the operator console's web page: text, a click or a box on the frame; collabvla run), "
    "none (nobody)"
)
PARAPHRASE_SEED = 0x9A7A  # mixed with the episode's seed: the paraphrasing human's draws


@dataclass(frozen=True)
class HumanReply:
    """A reply with an optional visual cue in pixel coordinates of the image the question came with."""

    text: str = ""
    point: tuple[float, float] | None = None  # (x, y)
    box: tuple[float, float, float, float] | None = None  # (x0, y0, x1, y1)

    def draw(self, image: np.ndarray) -> np.ndarray | None:
        """The image with the cue drawn on it (a disc for a point, an outline for a box), or None."""
        if self.point is None and self.box is None:
            return None
        h, w = image.shape[:2]
        coords = list(self.point or ()) + list(self.box or ())
        if not all(0 <= x < w for x in coords[0::2]) or not all(0 <= y < h for y in coords[1::2]):
            raise ValueError(f"human reply cue {coords}: lies outside the {w}x{h} image")
        canvas = Image.fromarray(np.ascontiguousarray(image))
        draw = ImageDraw.Draw(canvas)
        side = min(h, w)
        if self.point is not None:
            x, y = self.point
            r = max(2.0, side / 32)
            draw.ellipse((x - r, y - r, x + r, y + r), fill=CUE_COLOUR)
        if self.box is not None:
            draw.rectangle(self.box, outline=CUE_COLOUR, width=max(1, round(side / 64)))
        return np.asarray(canvas, dtype=np.uint8)


class TerminalHuman:
    """Asks a person at a terminal; no reply within ``timeout_s`` seconds means "go on autonomously"."""

    def __init__(
        self,
        timeout_s: float = 30.0,
        frame_dir: str | Path = "runs/questions",
        read_line: Callable[[], str] | None = None,
        out: TextIO | None = None,
    ):
        self.timeout_s = timeout_s
        self.frame_dir = Path(frame_dir)
        self.read_line = read_line or sys.stdin.readline
        self.out = out or sys.stdout
        self.num_queries = 0

    def answer(self, question: str, image: np.ndarray | None) -> str | None:
        self.num_queries += 1
        where = ""
        if image is not None:
            self.frame_dir.mkdir(parents=True, exist_ok=True)
            path = self.frame_dir / f"question_{self.num_queries:04d}.png"
            Image.fromarray(image).save(path)
            where = f" (current frame: {path})"
        print(f"[robot asks]{where} {question}", file=self.out)
        print(f"[your reply, {self.timeout_s:.0f}s; empty = no answer] ", end="", file=self.out, flush=True)
        replies: queue.Queue[str] = queue.Queue()
        threading.Thread(target=lambda: replies.put(self.read_line()), daemon=True).start()
        try:
            reply = replies.get(timeout=self.timeout_s).strip()
        except queue.Empty:
            print("\n[no reply: proceeding autonomously]", file=self.out)
            return None
        return reply or None


class ScriptedHuman:
    """Answers from a hidden script (``collabvla.sim.scripts.HiddenScript``); counts the questions."""

    def __init__(self, script: Any, wording: str = "train"):
        from collabvla.sim.human import SimulatedHuman  # task side: knows how scripts are written
        from collabvla.sim.paraphrase import WORDINGS

        if wording not in WORDINGS:
            raise ValueError(f"wording: expected one of {WORDINGS}, got {wording!r}")
        self._human = SimulatedHuman(script)
        self.script, self.wording = script, wording
        self._rng = np.random.default_rng([int(getattr(script, "seed", 0)), PARAPHRASE_SEED])
        self.questions: list[str] = []

    @property
    def num_queries(self) -> int:
        return len(self.questions)

    def answer(self, question: str, image: np.ndarray | None = None) -> str:
        from collabvla.sim.paraphrase import paraphrase

        self.questions.append(question)
        reply = self._human.answer(question, image)
        return paraphrase(self.script, reply, self.wording, self._rng) if reply else DONT_KNOW


LLM_HUMAN_PROMPT = (
    "You are the person helping a robot with a manipulation task. You know the hidden script of the episode "
    "(below, as JSON). Answer the robot's question in one short sentence using only the script's facts. If "
    "the script does not say, answer exactly: I don't know."
)


class LLMHuman:
    """An LLM plays the human: it gets the question and the hidden script (paper Sec. 4)."""

    def __init__(self, endpoint: ChatEndpoint, script: Any):
        self.endpoint = endpoint
        self.script = script.to_dict() if hasattr(script, "to_dict") else dict(script)
        self.num_queries = 0

    def answer(self, question: str, image: np.ndarray | None = None) -> str | None:
        self.num_queries += 1
        messages = [
            {"role": "system", "content": LLM_HUMAN_PROMPT},
            {"role": "user", "content": f"Hidden script:\n{json.dumps(self.script)}\n\nRobot: {question}"},
        ]
        return chat(self.endpoint, messages, who="LLM human").strip() or None


def make_human(
    kind: str,
    script: Any,
    *,
    llm_url: str | None = None,
    llm_model: str | None = None,
    timeout_s: float = 60.0,
    frame_dir: str | Path = "runs/questions",
    console: Any = None,
) -> Any:
    """The human ``kind`` names (one of ``HUMANS``) for an episode with hidden ``script``; None for "none".

    "web" answers on ``console`` (a ``collabvla.serving.console.Console``), which the caller serves."""
    if kind not in HUMANS:
        raise ValueError(f"human: expected one of {HUMANS}, got {kind!r}")
    if kind in ("scripted", "paraphrase", "name"):
        return ScriptedHuman(script, {"scripted": "train", "paraphrase": "heldout"}.get(kind, kind))
    if kind == "misleading":
        from collabvla.sim.scripts import decoy_script

        return ScriptedHuman(decoy_script(script))
    if kind == "llm":
        if not (llm_url and llm_model):
            raise ValueError("human=llm needs llm_url and llm_model (an OpenAI-compatible chat endpoint)")
        return LLMHuman(ChatEndpoint(llm_url, llm_model), script)
    if kind == "terminal":
        return TerminalHuman(timeout_s=timeout_s, frame_dir=frame_dir)
    if kind == "web":
        if console is None:
            raise ValueError("human=web needs the operator console (collabvla run --human web serves one)")
        from collabvla.serving.console import WebHuman

        return WebHuman(console, timeout_s=timeout_s)
    return None
