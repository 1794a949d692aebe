"""CollabPolicy contract: step() outputs, input validation naming the field, asking and the tip's path."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from collabvla import CollabPolicy, Observation, StepResult


class RecordingHuman:
    def __init__(self, reply):
        self.reply, self.questions = reply, []

    def answer(self, question, image):
        self.questions.append(question)
        return self.reply


def _obs(cfg, seed=0, **kw):
    rng = np.random.default_rng(seed)
    s = cfg.image_size
    return Observation(
        image=rng.integers(0, 256, (s, s, 3), dtype=np.uint8),
        proprio=rng.normal(size=cfg.proprio_dim).astype(np.float32),
        **kw,
    )


def _always_ask(model):
    with torch.no_grad():
        model.ask_head.net[-1].bias.fill_(20.0)


def test_step_returns_the_contract_fields(tiny_model):
    policy = CollabPolicy(tiny_model)
    policy.reset("pick up the red cube")
    res = policy.step(_obs(tiny_model.config))
    assert isinstance(res, StepResult)
    assert res.actions.shape == (tiny_model.config.chunk_size, tiny_model.config.action_dim)
    assert isinstance(res.reflection, str) and isinstance(res.asked, bool)
    assert {"prefill", "reflect", "act", "dit", "total"} <= set(res.timing)
    assert all(v >= 0 for v in res.timing.values())


@pytest.mark.parametrize(
    "change, field",
    [
        (dict(image=np.zeros((64, 64), np.uint8)), "image"),
        (dict(image=np.zeros((64, 64, 3), np.float64)), "image"),
        (dict(proprio=np.full(8, np.inf, np.float32)), "proprio"),
        (dict(proprio=np.zeros(5, np.float32)), "proprio"),
    ],
)
def test_bad_observations_raise_value_error_naming_the_field(tiny_model, change, field):
    policy = CollabPolicy(tiny_model)
    policy.reset("pick up the red cube")
    obs = _obs(tiny_model.config)
    for k, v in change.items():
        setattr(obs, k, v)
    with pytest.raises(ValueError, match=field):
        policy.step(obs)


def test_empty_instruction_is_refused(tiny_model):
    with pytest.raises(ValueError, match="instruction"):
        CollabPolicy(tiny_model).reset("   ")


def test_asking_sends_the_reflection_and_the_tip_reaches_the_second_pass(tiny_model, monkeypatch):
    _always_ask(tiny_model)
    human = RecordingHuman("the blue one on the left")
    policy = CollabPolicy(tiny_model, human=human)
    policy.reset("pick up the cube")
    contexts = []
    real = tiny_model.processor.context_ids
    monkeypatch.setattr(tiny_model.processor, "context_ids", lambda *a, **k: contexts.append((a, k)) or real(*a, **k))
    res = policy.step(_obs(tiny_model.config))
    assert res.asked and res.question == human.questions[0] and res.human_reply == "the blue one on the left"
    assert len(contexts) == 2  # first pass without the tip, second pass with it
    tip_ids = tiny_model.processor._text("the blue one on the left", user=True)
    second = real(*contexts[1][0], **contexts[1][1])
    start = second.index(tiny_model.processor.token_ids["<HumanTip>"])
    assert second[start + 1 : start + 1 + len(tip_ids)] == tip_ids


def test_no_answer_proceeds_autonomously(tiny_model):
    _always_ask(tiny_model)
    policy = CollabPolicy(tiny_model, human=RecordingHuman(None))
    policy.reset("pick up the cube")
    res = policy.step(_obs(tiny_model.config))
    assert res.asked and res.human_reply is None and res.actions.shape[0] == tiny_model.config.chunk_size


def test_no_ask_ablation_never_asks(tiny_config):
    from collabvla import CollabVLA

    torch.manual_seed(0)
    model = CollabVLA(tiny_config.with_ablation("no_ask"))
    _always_ask(model)
    human = RecordingHuman("left")
    policy = CollabPolicy(model, human=human)
    policy.reset("pick up the cube")
    assert not policy.step(_obs(tiny_config)).asked and not human.questions
