"""The operator console's state: every robot session an operator watches, its questions, answers and tips.

A :class:`Console` is shared by the threads of one process: the policy server (or ``collabvla run``) reports
each policy step (:meth:`Console.observe`) and blocks on a question (:meth:`Console.ask`) until the operator
answers or ``timeout_s`` passes (``None``: the policy goes on autonomously, as with ``TerminalHuman``); the
web page (``serving.console_http``) reads :meth:`Console.snapshot` and delivers answers and tips
(:meth:`Console.answer`). A tip the operator volunteers while no question is open waits for the session's
next step (:meth:`Console.take_tip`). Replies are ``HumanReply`` objects: text, a point or a box in pixels of
the frame the operator saw.

Every turn (question or tip) is logged per session and episode with ``collabvla.data.dialogue.DialogueWriter``;
a turn that got an answer is written at the next step, with the frame and reflection of the first policy pass
that had the answer (``after_frame``, ``after_reflection``), so that the log reads back as training samples.
"""

from __future__ import annotations

import io
import itertools
import threading
import time
import zipfile
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from collabvla.data.dialogue import DialogueWriter
from collabvla.policy.human import HumanReply

MAX_REFLECTIONS = 200  # per session, shown on the page
MAX_SESSIONS = 32  # disconnected sessions beyond this are forgotten (their logs stay on disk)
MAX_TEXT_CHARS = 4000  # as over the wire (``serving.protocol``)


@dataclass
class _Question:
    id: int
    text: str
    frame: np.ndarray
    reflection: str
    ask_probability: float
    step: int
    asked_at: float
    timeout_s: float
    reply: HumanReply | None = None
    answered_at: float | None = None
    done: threading.Event = field(default_factory=threading.Event)


@dataclass
class _Tip:
    reply: HumanReply
    frame: np.ndarray
    step: int
    reflection: str
    ask_probability: float


@dataclass
class ConsoleSession:
    """One robot session as the operator sees it."""

    id: str
    label: str
    instruction: str | None = None
    episode: int = 0
    step: int = 0
    frame: np.ndarray | None = None
    frame_png: bytes | None = None
    frame_version: int = 0
    ask_probability: float = 0.0
    reflection: str = ""
    connected: bool = True
    takes_tips: bool = True
    reflections: deque = field(default_factory=lambda: deque(maxlen=MAX_REFLECTIONS))
    question: _Question | None = None
    tips: list[_Tip] = field(default_factory=list)
    writer: DialogueWriter | None = None
    pending: list[tuple[dict, np.ndarray]] = field(default_factory=list)  # answered turns awaiting the next step
    dialogue: list[dict] = field(default_factory=list)  # this episode's written lines, for the page


def validate_reply(text: Any, point: Any, box: Any, frame_size: tuple[int, int] | None) -> HumanReply:
    """A ``HumanReply`` from the page's JSON, or ``ValueError`` naming the field."""
    if text is not None and not isinstance(text, str):
        raise ValueError("text: expected a string")
    text = (text or "").strip()
    if len(text) > MAX_TEXT_CHARS:
        raise ValueError(f"text: {len(text)} characters; the limit is {MAX_TEXT_CHARS}")
    if point is not None and box is not None:
        raise ValueError("give either a point or a box, not both")
    cue = {}
    for name, value, n in (("point", point, 2), ("box", box, 4)):
        if value is None:
            continue
        ok = isinstance(value, list) and len(value) == n
        if not ok or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
            raise ValueError(f"{name}: expected {n} pixel coordinates")
        xy = tuple(float(v) for v in value)
        if frame_size is None:
            raise ValueError(f"{name}: there is no frame to mark yet")
        w, h = frame_size
        if not all(0 <= x < w for x in xy[0::2]) or not all(0 <= y < h for y in xy[1::2]):
            raise ValueError(f"{name}: {list(xy)} lies outside the {w}x{h} frame")
        if n == 4 and not (xy[0] < xy[2] and xy[1] < xy[3]):
            raise ValueError("box: expected [x0, y0, x1, y1] with x0 < x1 and y0 < y1")
        cue[name] = xy
    if not text and not cue:
        raise ValueError("text: type a tip, or click or drag on the frame")
    return HumanReply(text=text, **cue)


class Console:
    """The hub between robot sessions and the operator's page (see the module docstring)."""

    def __init__(self, log_dir: str | Path = "runs/console", timeout_s: float = 30.0) -> None:
        if not timeout_s > 0:
            raise ValueError(f"timeout_s: expected > 0, got {timeout_s}")
        self.log_dir = Path(log_dir)
        self.timeout_s = timeout_s
        self._cond = threading.Condition()
        self._sessions: dict[str, ConsoleSession] = {}
        self._ids = itertools.count(1)
        self._question_ids = itertools.count(1)
        self._stamp = time.strftime("%Y%m%d-%H%M%S")
        self.closed = False

    # ------------------------------------------------------------------ the robot's side
    def open(self, label: str = "", takes_tips: bool = True) -> str:
        """A new session; returns its id."""
        with self._cond:
            sid = f"s{next(self._ids)}"
            self._sessions[sid] = ConsoleSession(sid, label or sid, takes_tips=takes_tips)
            gone = [k for k, s in self._sessions.items() if not s.connected]
            for k in gone[: max(0, len(self._sessions) - MAX_SESSIONS)]:
                del self._sessions[k]
            return sid

    def close(self, sid: str) -> None:
        """The session ended: its open question is dropped and its answered turns are written as they are."""
        with self._cond:
            s = self._sessions.get(sid)
            if s is None:
                return
            s.connected = False
            if s.question is not None:
                s.question.done.set()
            self._flush(s, None, None)
            s.tips.clear()
            self._cond.notify_all()

    def shutdown(self) -> None:
        """Close every session (questions waiting get no answer)."""
        self.closed = True
        for sid in list(self._sessions):
            self.close(sid)

    def observe(
        self,
        sid: str,
        *,
        instruction: str | None,
        episode: int,
        step: int,
        image: np.ndarray,
        reflection: str,
        ask_probability: float,
        asked: bool = False,
        question: str | None = None,
    ) -> None:
        """One policy step of session ``sid``: its frame, reflection and p(ask)."""
        png = _png(image)
        with self._cond:
            s = self._sessions.get(sid)
            if s is None:
                return
            self._show(s, instruction, episode, step, image, png, reflection)
            s.reflection, s.ask_probability = reflection or "", float(ask_probability)
            s.reflections.append(
                {
                    "step": step,
                    "reflection": reflection or "",
                    "ask_probability": float(ask_probability),
                    "asked": bool(asked),
                    "question": question,
                }
            )
            self._cond.notify_all()

    def show_frame(self, sid: str, *, instruction: str | None, episode: int, step: int, image: np.ndarray) -> None:
        """The frame a policy step is about to see (before its result; ``collabvla run``)."""
        png = _png(image)
        with self._cond:
            s = self._sessions.get(sid)
            if s is None:
                return
            self._show(s, instruction, episode, step, image, png)
            self._cond.notify_all()

    def _show(self, s: ConsoleSession, instruction: str | None, episode: int, step: int, image: np.ndarray,
              png: bytes, reflection: str | None = None) -> None:
        """Session ``s`` is at ``step`` of ``episode`` with ``image`` (a new episode opens its log; with the step's
        ``reflection``, the turn answered at the previous step is written with this frame). Holds the lock."""
        if episode != s.episode or s.writer is None:
            self._new_episode(s, episode)
        elif reflection is not None:
            self._flush(s, image, reflection)
        s.instruction, s.episode, s.step = instruction, episode, step
        s.frame, s.frame_png = np.array(image), png
        s.frame_version += 1

    def ask(
        self,
        sid: str,
        question: str,
        image: np.ndarray,
        reflection: str | None = None,
        ask_probability: float | None = None,
        timeout_s: float | None = None,
    ) -> HumanReply | None:
        """Show ``question`` to the operator and wait for the answer; None when none comes in time."""
        timeout = self.timeout_s if timeout_s is None else timeout_s
        with self._cond:
            s = self._sessions.get(sid)
            if s is None or not s.connected or self.closed:
                return None
            q = _Question(
                next(self._question_ids),
                question,
                np.array(image),
                reflection if reflection is not None else question,
                float(s.ask_probability if ask_probability is None else ask_probability),
                s.step,
                time.monotonic(),
                timeout,
            )
            s.question = q
            self._cond.notify_all()
        q.done.wait(timeout)
        with self._cond:
            if s.question is q:
                s.question = None
            turn = {
                "kind": "question",
                "instruction": s.instruction or "",
                "step": q.step,
                "question": q.text,
                "reflection": q.reflection,
                "ask_probability": q.ask_probability,
                **_reply_fields(q.reply),
                "latency_s": None if q.answered_at is None else round(q.answered_at - q.asked_at, 3),
                "timed_out": q.reply is None,
            }
            if q.reply is None:
                self._write(s, turn, q.frame, None, None)
            else:
                s.pending.append((turn, q.frame))
            self._cond.notify_all()
            return q.reply

    def take_tip(self, sid: str) -> HumanReply | None:
        """The oldest tip the operator volunteered for session ``sid`` (for its next step), or None."""
        with self._cond:
            s = self._sessions.get(sid)
            if s is None or not s.tips:
                return None
            tip = s.tips.pop(0)
            turn = {
                "kind": "tip",
                "instruction": s.instruction or "",
                "step": tip.step,
                "question": None,
                "reflection": tip.reflection,
                "ask_probability": tip.ask_probability,
                **_reply_fields(tip.reply),
                "latency_s": None,
                "timed_out": False,
            }
            s.pending.append((turn, tip.frame))
            return tip.reply

    # ------------------------------------------------------------------ the operator's side
    def answer(self, sid: str, text: Any = None, point: Any = None, box: Any = None, question: Any = None) -> str:
        """Deliver the operator's reply: to the open question (returns "answer") or as a tip for the next
        step (returns "tip"). ``KeyError``: no such session; ``ValueError``: a bad reply."""
        with self._cond:
            s = self._sessions.get(sid)
            if s is None:
                raise KeyError(sid)
            if not s.connected:
                raise ValueError("the session has ended")
            size = None if s.frame is None else (s.frame.shape[1], s.frame.shape[0])
            q = s.question
            if q is not None and (question is None or question == q.id):
                reply = validate_reply(text, point, box, (q.frame.shape[1], q.frame.shape[0]))
                q.reply, q.answered_at = reply, time.monotonic()
                s.question = None
                q.done.set()
                return "answer"
            if not s.takes_tips:
                raise ValueError("this session takes answers to its questions only (no question is open)")
            reply = validate_reply(text, point, box, size)
            s.tips.append(_Tip(reply, np.array(s.frame), s.step, s.reflection, s.ask_probability))
            return "tip"

    def snapshot(self) -> dict[str, Any]:
        """What the page shows, as plain JSON-ready data (text is data: the page renders it as text)."""
        now = time.monotonic()
        with self._cond:
            sessions = []
            for s in self._sessions.values():
                q = s.question
                sessions.append(
                    {
                        "id": s.id,
                        "label": s.label,
                        "connected": s.connected,
                        "takes_tips": s.takes_tips,
                        "instruction": s.instruction,
                        "episode": s.episode,
                        "step": s.step,
                        "frame_version": s.frame_version,
                        "frame_size": None if s.frame is None else [s.frame.shape[1], s.frame.shape[0]],
                        "ask_probability": s.ask_probability,
                        "reflections": list(s.reflections)[-50:],
                        "question": None
                        if q is None
                        else {
                            "id": q.id,
                            "text": q.text,
                            "remaining_s": max(0.0, q.timeout_s - (now - q.asked_at)),
                            "frame_size": [q.frame.shape[1], q.frame.shape[0]],
                        },
                        "tips_waiting": len(s.tips),
                        "dialogue": list(s.dialogue),
                    }
                )
            return {"sessions": sessions, "timeout_s": self.timeout_s}

    def frame_png(self, sid: str, question: bool = False) -> bytes | None:
        """The session's latest frame (or its open question's frame) as PNG."""
        with self._cond:
            s = self._sessions.get(sid)
            if s is None:
                return None
            if question and s.question is not None:
                return _png(s.question.frame)
            return s.frame_png

    def dialogue_zip(self, sid: str) -> bytes | None:
        """Every episode log of session ``sid`` (JSONL and frames) as one zip; None if it has none."""
        with self._cond:
            s = self._sessions.get(sid)
            folder = None if s is None or s.writer is None else s.writer.folder.parent
        if folder is None or not folder.is_dir():
            return None
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
            for path in sorted(folder.rglob("*")):
                if path.is_file():
                    z.write(path, path.relative_to(folder.parent).as_posix())
        return buf.getvalue()

    def wait_for(self, predicate, timeout_s: float = 10.0) -> bool:
        """Block until ``predicate(snapshot)`` holds (tests and tools); False on timeout."""
        deadline = time.monotonic() + timeout_s
        while not predicate(self.snapshot()):
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            with self._cond:
                self._cond.wait(min(remaining, 0.1))
        return True

    # ------------------------------------------------------------------ logging
    def _new_episode(self, s: ConsoleSession, episode: int) -> None:
        self._flush(s, None, None)
        s.episode = episode
        s.writer = DialogueWriter(self._episode_dir(s, episode))
        s.dialogue, s.reflections = [], deque(maxlen=MAX_REFLECTIONS)

    def _episode_dir(self, s: ConsoleSession, episode: int) -> Path:
        return self.log_dir / f"{self._stamp}-{s.id}" / f"episode_{episode:04d}"

    def _flush(self, s: ConsoleSession, image: np.ndarray | None, reflection: str | None) -> None:
        for turn, frame in s.pending:
            self._write(s, turn, frame, image, reflection)
        s.pending = []

    def _write(self, s, turn: dict, frame: np.ndarray, after: np.ndarray | None, after_reflection: str | None):
        if s.writer is None:
            s.writer = DialogueWriter(self._episode_dir(s, s.episode))
        line = s.writer.write(
            {**turn, "after_reflection": after_reflection if after is not None else None}, frame, after
        )
        s.dialogue.append(line)


def _reply_fields(reply: HumanReply | None) -> dict[str, Any]:
    if reply is None:
        return {"answer": None, "point": None, "box": None}
    return {
        "answer": reply.text or None,
        "point": None if reply.point is None else list(reply.point),
        "box": None if reply.box is None else list(reply.box),
    }


def _png(image: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image)).save(buf, format="PNG")
    return buf.getvalue()


class WebHuman:
    """A person at the console's page (``--human web``): the ``Human`` protocol on top of a :class:`Console`."""

    def __init__(self, console: Console, label: str = "episode", timeout_s: float | None = None) -> None:
        self.console = console
        self.timeout_s = timeout_s
        self.session = console.open(label)
        self.num_queries = 0
        self._steps, self._image, self._instruction = 0, None, None

    def answer(self, question: str, image: np.ndarray | None) -> HumanReply | None:
        self.num_queries += 1
        if image is None:
            return None
        return self.console.ask(self.session, question, image, timeout_s=self.timeout_s)

    def before_step(self, instruction: str, image: np.ndarray) -> HumanReply | None:
        """``run_episode``'s ``on_frame``: show the frame; a tip the operator volunteered, if any."""
        self.console.show_frame(self.session, instruction=instruction, episode=1, step=self._steps, image=image)
        self._image, self._instruction = image, instruction
        return self.console.take_tip(self.session)

    def after_step(self, step: int, result: Any) -> None:
        """``run_episode``'s ``on_step``: show the step's reflection and p(ask)."""
        self._steps = step
        if self._image is None:
            return
        self.console.observe(
            self.session,
            instruction=self._instruction,
            episode=1,
            step=step,
            image=self._image,
            reflection=result.reflection,
            ask_probability=float(result.ask_probability),
            asked=bool(result.asked),
            question=result.question,
        )

    def close(self) -> None:
        self.console.close(self.session)
