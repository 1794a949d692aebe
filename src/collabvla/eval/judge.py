"""An optional LLM judge of reflection quality over any OpenAI-compatible chat endpoint.

Off by default: nothing here runs unless a caller builds an :class:`LLMJudge` with an endpoint URL and a
model name (e.g. a local vLLM or llama.cpp server: ``JudgeConfig("http://127.0.0.1:8000/v1", "qwen2.5")``).
The judge sees the context (instruction, scene), the reference reflection and the candidate, and answers
with a score from 0 to 10; :meth:`LLMJudge.score` returns it divided by 10, in [0, 1]. Only the standard
library is used (``urllib``), so there is no extra dependency.

An unreachable endpoint, a timeout or an HTTP error raises :class:`JudgeUnavailableError` whose message
names the URL; a reply with no score in it raises ``ValueError``.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from collabvla.llm import ChatEndpoint, EndpointUnavailableError, chat

SYSTEM_PROMPT = (
    "You grade the self-reflection of a robot policy. A reflection states what the robot sees, what went "
    "wrong or is ambiguous, and what to do or ask next. Compare the candidate with the reference: give 10 "
    "when it reaches the same judgement (same problem found, same next step or question), 0 when it is "
    "wrong or irrelevant. Answer with one line: 'Score: N' where N is an integer from 0 to 10."
)

_SCORE = re.compile(r"score\s*[:=]?\s*(\d+(?:\.\d+)?)", re.IGNORECASE)


# The judge's errors and endpoint are the shared chat client's (collabvla.llm).
JudgeUnavailableError = EndpointUnavailableError


@dataclass(frozen=True)
class JudgeConfig(ChatEndpoint):
    """Where the judge lives (see ``ChatEndpoint``) and the top of its score scale."""

    max_score: int = 10


class LLMJudge:
    """Scores reflections against references with a chat model (temperature 0)."""

    def __init__(self, config: JudgeConfig) -> None:
        self.config = config

    def _chat(self, user: str) -> str:
        messages = [{"role": "system", "content": SYSTEM_PROMPT}, {"role": "user", "content": user}]
        return chat(self.config, messages, who="LLM judge")

    def score(self, reflection: str, reference: str, context: str = "") -> float:
        """The judge's score of one reflection, in [0, 1]."""
        user = (
            f"Context: {context or '(none)'}\n"
            f"Reference reflection: {reference}\n"
            f"Candidate reflection: {reflection}"
        )
        reply = self._chat(user)
        match = _SCORE.search(reply) or re.search(r"\b(\d+(?:\.\d+)?)\b", reply)
        if match is None:
            raise ValueError(f"LLM judge: no score in its reply {reply[:200]!r}")
        value = float(match.group(1))
        if not 0 <= value <= self.config.max_score:
            raise ValueError(
                f"LLM judge: score {value} outside 0..{self.config.max_score} in reply {reply[:200]!r}"
            )
        return value / self.config.max_score

    def mean_score(
        self, reflections: Sequence[str], references: Sequence[str], contexts: Sequence[str] | None = None
    ) -> float:
        """Mean :meth:`score` over pairs (``contexts`` optional, one per pair)."""
        if len(reflections) != len(references) or (
            contexts is not None and len(contexts) != len(reflections)
        ):
            raise ValueError(
                "LLMJudge.mean_score: reflections, references (and contexts) must have equal lengths"
            )
        if not reflections:
            raise ValueError("LLMJudge.mean_score: expected at least one pair, got none")
        ctx = contexts if contexts is not None else [""] * len(reflections)
        return float(np.mean([self.score(r, ref, c) for r, ref, c in zip(reflections, references, ctx, strict=True)]))
