"""A minimal client for any OpenAI-compatible chat endpoint (standard library only).

Used by the optional LLM judge (``collabvla.eval.judge``) and the LLM-simulated human
(``collabvla.policy.human.LLMHuman``). Off by default everywhere: nothing is contacted unless a caller
configures an endpoint URL and model name (e.g. a local vLLM or llama.cpp server).
"""

from __future__ import annotations

import json
import urllib.error
import urllib.request
from dataclasses import dataclass


class EndpointUnavailableError(RuntimeError):
    """The endpoint could not be reached, timed out, or answered with an HTTP error."""


@dataclass(frozen=True)
class ChatEndpoint:
    """Where a chat model lives. ``base_url`` is the API root (``.../v1``) or the full
    ``.../chat/completions`` URL; ``api_key`` is sent as a Bearer token when given."""

    base_url: str
    model: str
    api_key: str | None = None
    timeout_s: float = 30.0

    def __post_init__(self) -> None:
        if not self.base_url.startswith(("http://", "https://")):
            raise ValueError(f"base_url: expected an http(s):// URL, got {self.base_url!r}")
        if not self.model:
            raise ValueError("model: expected the endpoint's model name, got an empty string")
        if self.timeout_s <= 0:
            raise ValueError(f"timeout_s: expected seconds > 0, got {self.timeout_s!r}")

    @property
    def url(self) -> str:
        base = self.base_url.rstrip("/")
        return base if base.endswith("/chat/completions") else base + "/chat/completions"


def chat(endpoint: ChatEndpoint, messages: list[dict[str, str]], *, temperature: float = 0.0, who: str = "LLM") -> str:
    """The assistant's reply text. Errors name ``who`` and the URL."""
    body = {"model": endpoint.model, "temperature": temperature, "messages": messages}
    headers = {"Content-Type": "application/json"}
    if endpoint.api_key:
        headers["Authorization"] = f"Bearer {endpoint.api_key}"
    request = urllib.request.Request(endpoint.url, data=json.dumps(body).encode(), headers=headers, method="POST")
    try:
        with urllib.request.urlopen(request, timeout=endpoint.timeout_s) as response:
            payload = json.loads(response.read().decode())
    except urllib.error.HTTPError as exc:
        raise EndpointUnavailableError(f"{who} at {endpoint.url} answered HTTP {exc.code}: {exc.reason}") from exc
    except (urllib.error.URLError, TimeoutError, ConnectionError) as exc:
        reason = getattr(exc, "reason", exc)
        raise EndpointUnavailableError(f"{who} at {endpoint.url} is unreachable: {reason}") from exc
    except json.JSONDecodeError as exc:
        raise ValueError(f"{who} at {endpoint.url} did not answer with JSON: {exc}") from exc
    try:
        return str(payload["choices"][0]["message"]["content"])
    except (KeyError, IndexError, TypeError) as exc:
        raise ValueError(
            f"{who} at {endpoint.url}: expected an OpenAI chat completion, got {str(payload)[:200]}"
        ) from exc
