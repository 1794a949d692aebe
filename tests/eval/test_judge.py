"""The optional LLM judge against a tiny OpenAI-compatible server on 127.0.0.1 started by the test."""

from __future__ import annotations

import socket
from collections.abc import Iterator

import pytest

from collabvla.eval.judge import JudgeConfig, JudgeUnavailableError, LLMJudge
from tests.llm_stub import ChatHandler, chat_server


@pytest.fixture()
def server() -> Iterator[tuple[str, type[ChatHandler]]]:
    with chat_server() as served:
        yield served


def test_judge_scores_and_sends_an_openai_chat_request(server):
    url, handler = server
    handler.replies += ["Score: 7", "I would say score = 10.", "3"]
    judge = LLMJudge(JudgeConfig(url, "tiny-judge", api_key="k", timeout_s=5))
    assert (
        judge.score("the red cup is left of the plate", "the red cup is left", context="pick the cup") == 0.7
    )
    assert judge.mean_score(["a", "b"], ["a", "c"]) == pytest.approx((1.0 + 0.3) / 2)
    first = handler.requests[0]
    assert first["path"] == "/v1/chat/completions" and first["auth"] == "Bearer k"
    assert first["body"]["model"] == "tiny-judge" and first["body"]["temperature"] == 0
    assert "the red cup is left of the plate" in first["body"]["messages"][1]["content"]


def test_judge_reply_without_score_is_a_value_error(server):
    url, handler = server
    handler.replies.append("the candidate is fine")
    with pytest.raises(ValueError, match="no score"):
        LLMJudge(JudgeConfig(url, "m", timeout_s=5)).score("a", "b")


def test_judge_http_error_is_reported(server):
    url, handler = server
    handler.status = 503
    with pytest.raises(JudgeUnavailableError, match="HTTP 503"):
        LLMJudge(JudgeConfig(url, "m", timeout_s=5)).score("a", "b")


def test_unreachable_judge_names_the_url():
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    url = f"http://127.0.0.1:{port}/v1"
    with pytest.raises(JudgeUnavailableError, match=f"127.0.0.1:{port}/v1/chat/completions is unreachable"):
        LLMJudge(JudgeConfig(url, "m", timeout_s=2)).score("a", "b")


def test_judge_config_rejects_bad_fields():
    with pytest.raises(ValueError, match="base_url"):
        JudgeConfig("localhost:8000", "m")
    with pytest.raises(ValueError, match="model"):
        JudgeConfig("http://127.0.0.1:1/v1", "")
