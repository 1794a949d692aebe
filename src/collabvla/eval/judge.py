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

import json
import re
import urllib.error
import urllib.request
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

SYSTEM_PROMPT = (
    "You grade the self-reflection of a robot policy. A reflection states what the robot sees, what went "
    "wrong or is ambiguous, and what to do or ask next. Compare the candidate with the reference: give 10 "
    "when it reaches the same judgement (same problem found, same next step or question), 0 when it is "
    "wrong or irrelevant. Answer with one line: 'Score: N' where N is an integer from 0 to 10."
)

_SCORE = re.compile(r"score\s*[:=]?\s*(\d+(?:\.\d+)?)", re.IGNORECASE)


class JudgeUnavailableError(RuntimeError):
    """The judge's endpoint could not be reached or answered with an HTTP error."""


@dataclass(frozen=True)
class JudgeConfig:
    """Where the judge lives. ``base_url`` is the API root (``.../v1``) or the full ``.../chat/completions``
    URL; ``api_key`` is sent as a Bearer token when given."""

    base_url: str
    model: str
    api_key: str | None = None
    timeout_s: float = 30.0
    max_score: int = 10

    def __post_init__(self) -> None:
        if not self.base_url.startswith(("http://", "https://")):
            raise ValueError(f"JudgeConfig.base_url: expected an http(s):// URL, got {self.base_url!r}")
        if not self.model:
            raise ValueError("JudgeConfig.model: expected the endpoint's model name, got an empty string")
        if self.timeout_s <= 0:
            raise ValueError(f"JudgeConfig.timeout_s: expected seconds > 0, got {self.timeout_s!r}")

    @property
    def url(self) -> str:
        base = self.base_url.rstrip("/")
        return base if base.endswith("/chat/completions") else base + "/chat/completions"


class LLMJudge:
    """Scores reflections against references with a chat model (temperature 0)."""

    def __init__(self, config: JudgeConfig) -> None:
        self.config = config

    def _chat(self, user: str) -> str:
        body = {
            "model": self.config.model,
            "temperature": 0,
            "messages": [{"role": "system", "content": SYSTEM_PROMPT}, {"role": "user", "content": user}],
        }
        headers = {"Content-Type": "application/json"}
        if self.config.api_key:
            headers["Authorization"] = f"Bearer {self.config.api_key}"
        request = urllib.request.Request(
            self.config.url, data=json.dumps(body).encode(), headers=headers, method="POST"
        )
        try:
            with urllib.request.urlopen(request, timeout=self.config.timeout_s) as response:
                payload = json.loads(response.read().decode())
        except urllib.error.HTTPError as exc:
            raise JudgeUnavailableError(
                f"LLM judge at {self.config.url} answered HTTP {exc.code}: {exc.reason}"
            ) from exc
        except (urllib.error.URLError, TimeoutError, ConnectionError) as exc:
            reason = getattr(exc, "reason", exc)
            raise JudgeUnavailableError(f"LLM judge at {self.config.url} is unreachable: {reason}") from exc
        except json.JSONDecodeError as exc:
            raise ValueError(f"LLM judge at {self.config.url} did not answer with JSON: {exc}") from exc
        try:
            return str(payload["choices"][0]["message"]["content"])
        except (KeyError, IndexError, TypeError) as exc:
            raise ValueError(
                f"LLM judge at {self.config.url}: expected an OpenAI chat completion, "
                f"got {str(payload)[:200]}"
            ) from exc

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
        return float(np.mean([self.score(r, ref, c) for r, ref, c in zip(reflections, references, ctx)]))
