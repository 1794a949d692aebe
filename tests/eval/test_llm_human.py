"""The LLM human (``--human llm``) against a local OpenAI-compatible stub that plays the LLM: it reads the hidden
script the prompt carries and answers with its ambiguity's answer, as a model following the prompt would."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import torch

from collabvla import CollabVLA, CollabVLAConfig
from collabvla.llm import EndpointUnavailableError
from collabvla.policy.human import LLM_HUMAN_PROMPT, make_human
from collabvla.sim.tasks import family_module
from tests.llm_stub import chat_server

TASK = "put_carrot_on_plate"


def answer_from_the_script(body: dict) -> str:
    """The stub LLM: the answer of the hidden script in the user message, or "I don't know"."""
    user = body["messages"][1]["content"]
    script = json.loads(user.split("Hidden script:\n", 1)[1].split("\n\nRobot:", 1)[0])
    return (script.get("ambiguity") or {}).get("answer") or "I don't know"


def test_llm_human_sends_the_prompt_and_the_script_and_returns_the_reply():
    script = family_module(TASK).ENV.sample_script("ambiguous", 3)
    with chat_server(answer_from_the_script) as (url, handler):
        human = make_human("llm", script, llm_url=url, llm_model="stub")
        assert human.answer(script.ambiguity.question) == script.ambiguity.answer
        body = handler.requests[0]["body"]
        assert handler.requests[0]["path"] == "/v1/chat/completions" and body["model"] == "stub"
        assert body["messages"][0] == {"role": "system", "content": LLM_HUMAN_PROMPT}
        assert script.ambiguity.question in body["messages"][1]["content"]
        handler.status = 500
        with pytest.raises(EndpointUnavailableError, match="LLM human"):
            human.answer("which one?")


def test_eval_with_the_llm_human_end_to_end(tmp_path):
    """``collabvla eval --human llm`` plays an ambiguous episode whose questions the stub answers."""
    torch.manual_seed(0)
    model = CollabVLA(CollabVLAConfig.preset("tiny", proprio_dim=12))
    with torch.no_grad():
        model.ask_head.net[-1].bias.fill_(20.0)  # asks at every step
    checkpoint = model.save_pretrained(tmp_path / "asks")
    with chat_server(answer_from_the_script) as (url, handler):
        proc = subprocess.run(
            [sys.executable, "-m", "collabvla.cli", "eval", "--checkpoint", str(checkpoint), "--task", TASK,
             "--variant", "ambiguous", "--episodes", "1", "--max-steps", "8", "--workers", "1", "--human", "llm",
             "--llm-url", url, "--llm-model", "stub", "--out", str(tmp_path / "run"), "--quiet"],
            capture_output=True, text=True, timeout=600,
        )
        requests = list(handler.requests)
    assert proc.returncode == 0, proc.stderr[-2000:]
    (episode,) = [json.loads(line) for line in (tmp_path / "run" / "episodes.jsonl").read_text().splitlines()]
    assert not episode["error"] and episode["num_asks"] == len(requests) >= 2
    sent = [json.loads(r["body"]["messages"][1]["content"].split("Hidden script:\n", 1)[1].split("\n\nRobot:")[0])
            for r in requests]
    assert {s["seed"] for s in sent} == {episode["seed"]} and all(s["ambiguity"] for s in sent)
    assert episode["replies"] == [s["ambiguity"]["answer"] for s in sent]  # the stub's words reached the policy
