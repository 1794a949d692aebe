"""The reflect-ask/act runtime: latency features give the same results, smoothing, humans, state."""

from __future__ import annotations

import io
import threading

import numpy as np
import pytest
import torch

from collabvla import CollabPolicy, Observation
from collabvla.policy.config import PolicyConfig
from collabvla.policy.ensemble import ActionEnsemble, ensemble_weights
from collabvla.policy.human import HumanReply, TerminalHuman


def _obs(cfg, seed):
    rng = np.random.default_rng(seed)
    s = cfg.image_size
    return Observation(
        image=rng.integers(0, 256, (s, s, 3), dtype=np.uint8),
        proprio=rng.normal(size=cfg.proprio_dim).astype(np.float32),
    )


def _run(model, config, steps=3, human=None, instruction="put the red cube on the plate"):
    policy = CollabPolicy(model, human=human, config=config, seed=3)
    policy.reset(instruction)
    return [policy.step(_obs(model.config, i)) for i in range(steps)], policy


def _same(a, b, atol=1e-5):
    for x, y in zip(a, b, strict=True):
        np.testing.assert_allclose(x.actions, y.actions, atol=atol)
        assert x.reflection == y.reflection


def test_parallel_act_equals_token_by_token(live_model):
    _same(_run(live_model, PolicyConfig())[0], _run(live_model, PolicyConfig(parallel_act=False))[0])


def test_cached_past_frame_equals_recomputing(live_model):
    _same(_run(live_model, PolicyConfig())[0], _run(live_model, PolicyConfig(cache_past_frame=False))[0])


def test_kv_cache_equals_recomputing(live_model):
    _same(_run(live_model, PolicyConfig())[0], _run(live_model, PolicyConfig(use_kv_cache=False))[0], atol=1e-4)


@pytest.mark.parametrize("stage", [1, 2])
@pytest.mark.parametrize("switch", ["merge_experts", "fused_decode"])
def test_inference_shortcuts_change_no_result(live_model, stage, switch):
    """Each shortcut switched off gives the same reflections and actions, in stage 1 (control expert alone) and
    stage 2 (gated), re-reflecting or not: ``merge_experts`` (one merged weight per projection, eq. 2 under the
    step's gate, against the experts' own matmuls) and ``fused_decode`` (model/fused_decoder.py, against
    transformers' forward on the same merged weights)."""
    live_model.set_stage(stage)
    live_model.eval()
    for every in (1, 2):
        on = _run(live_model, PolicyConfig(reflect_every=every), steps=3)[0]
        off = _run(live_model, PolicyConfig(reflect_every=every, **{switch: False}), steps=3)[0]
        _same(on, off, atol=1e-4)


def test_a_merged_weight_is_w0_plus_the_gated_experts(live_model):
    from collabvla.model.experts import GatedLoRALinear, RoutingContext

    layer = next(m for m in live_model.modules() if isinstance(m, GatedLoRALinear))
    lam = torch.tensor([[0.3, 0.7]])
    ctx = RoutingContext("gated", current=lam, merged={})
    c, r = layer.experts["control"], layer.experts["reflection"]
    expected = layer.weight + 0.3 * c.scale * c.B @ c.A + 0.7 * r.scale * r.B @ r.A
    torch.testing.assert_close(layer.merged_weight(ctx), expected, rtol=1e-5, atol=1e-6)
    assert layer.merged_weight(RoutingContext("gated", current=lam.expand(2, 2), merged={})) is None  # 2 gates


def test_reflect_every_reuses_the_reflection(live_model):
    results, policy = _run(live_model, PolicyConfig(reflect_every=4), steps=5)
    assert policy.stats["reflections"] == 2  # steps 0 and 4
    assert "reflect" not in results[1].timing and "act" in results[1].timing
    assert results[1].reflection == results[0].reflection
    # reusing the [ACT] states too leaves only the DiT
    results, _ = _run(live_model, PolicyConfig(reflect_every=4, refresh_act_states=False), steps=2)
    assert "act" not in results[1].timing


def test_ensemble_matches_eq9_on_hand_made_vectors():
    cur = np.array([1.0, 0.0])
    cands = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    w = ensemble_weights(cur, cands, alpha=0.1)
    expected = np.exp(0.1 * np.array([1.0, 0.0, -1.0]))
    np.testing.assert_allclose(w, expected / expected.sum())

    ens = ActionEnsemble(window=2, alpha=0.1)
    a = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]], np.float32)
    b = np.array([[0.0, 2.0], [3.0, 0.0], [5.0, 5.0]], np.float32)
    np.testing.assert_allclose(ens(a, t=0), a)  # nothing cached yet
    out = ens(b, t=1)  # b[0] is time 1 (a[1]); b[1] is time 2 (a[2]); b[2] is time 3 (only b)
    for j, prev in ((0, a[1]), (1, a[2])):
        stack = np.stack([b[j], prev])
        np.testing.assert_allclose(out[j], ensemble_weights(b[j], stack, 0.1) @ stack, rtol=1e-6)
    np.testing.assert_allclose(out[2], b[2])
    ens.reset()
    np.testing.assert_allclose(ens(b, t=1), b)


def test_ensemble_off_returns_raw_chunks(live_model):
    on, _ = _run(live_model, PolicyConfig(ensemble=True), steps=2)
    off, _ = _run(live_model, PolicyConfig(ensemble=False), steps=2)
    np.testing.assert_allclose(on[0].actions, off[0].actions, atol=1e-6)  # first step: nothing to blend
    assert not np.allclose(on[1].actions, off[1].actions)
    assert on[1].timing["ensemble"] < 0.05 * on[1].timing["total"]


def _force_ask(model, on=True):
    with torch.no_grad():
        model.ask_head.net[-1].bias.fill_(20.0 if on else -20.0)


def test_terminal_human_timeout_proceeds(live_model, tmp_path):
    _force_ask(live_model)
    blocker = threading.Event()
    human = TerminalHuman(
        timeout_s=0.2, frame_dir=tmp_path, read_line=lambda: blocker.wait(5) and "", out=io.StringIO()
    )
    results, _ = _run(live_model, PolicyConfig(), steps=1, human=human)
    blocker.set()
    assert results[0].asked and results[0].human_reply is None
    assert (tmp_path / "question_0001.png").exists()
    assert "[robot asks]" in human.out.getvalue()


def test_terminal_human_reply_is_a_tip(live_model, tmp_path):
    _force_ask(live_model)
    human = TerminalHuman(timeout_s=5, frame_dir=tmp_path, read_line=lambda: "the left one\n", out=io.StringIO())
    results, policy = _run(live_model, PolicyConfig(), steps=1, human=human)
    assert results[0].human_reply == "the left one"
    assert policy._state.tips == ["the left one"]


def test_long_and_empty_replies_are_handled(live_model):
    _force_ask(live_model)

    class Human:
        def __init__(self, reply):
            self.reply = reply

        def answer(self, q, image):
            return self.reply

    results, policy = _run(live_model, PolicyConfig(), steps=1, human=Human("   "))
    assert results[0].human_reply is None and not policy._state.tips
    results, policy = _run(live_model, PolicyConfig(), steps=1, human=Human("left " * 1000))
    assert len(results[0].human_reply) <= 300


def test_visual_cue_becomes_a_goal_image(live_model):
    _force_ask(live_model)

    class Clicker:
        def answer(self, q, image):
            return HumanReply("this one", point=(10.0, 20.0))

    results, policy = _run(live_model, PolicyConfig(), steps=1, human=Clicker())
    assert len(policy._state.goal_images) == 1
    cue = policy._state.goal_images[0]
    assert tuple(cue[20, 10]) == (255, 0, 255)
    with pytest.raises(ValueError, match="outside"):
        HumanReply(point=(500.0, 1.0)).draw(cue)


def test_state_does_not_leak_between_episodes(live_model):
    _force_ask(live_model)

    class Human:
        def answer(self, q, image):
            return "the blue one"

    policy = CollabPolicy(live_model, human=Human(), seed=3)
    policy.reset("pick the cube")
    for i in range(3):
        policy.step(_obs(live_model.config, 100 + i))
    _force_ask(live_model, on=False)
    policy.reset("put the red cube on the plate")
    reused = [policy.step(_obs(live_model.config, i)) for i in range(3)]
    fresh, _ = _run(live_model, PolicyConfig())
    _same(reused, fresh, atol=0)
    assert policy.stats == {"steps": 3, "asks": 0, "reflections": 3, "control_steps": 0, "stalls": 0}


def test_policies_in_threads_keep_their_own_state(live_model):
    expected = {k: _run(live_model, PolicyConfig(), instruction=k)[0] for k in ("pick the cube", "open the drawer")}
    got = {}

    def worker(instr):
        got[instr] = _run(live_model, PolicyConfig(), instruction=instr)[0]

    threads = [threading.Thread(target=worker, args=(k,)) for k in expected]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for k in expected:
        _same(got[k], expected[k], atol=1e-5)
