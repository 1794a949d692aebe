"""Context Reflection: each synthetic hard case is what it claims, ask labels are balanced, tips are used."""

from __future__ import annotations

import numpy as np
import pytest

from collabvla.data import reflection as R
from collabvla.data.demos import Context
from collabvla.data.mixture import DataConfig, build_dataset, stage_dataset
from tests.data.scenes import scene_config, shared_drop_dataset, shared_scene_dataset


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    """Only the Context Reflection corpus of the training split (every kind, 600 samples), from the standard
    episodes and the ones with dropped items."""
    data = DataConfig(heldout_samples=600)
    roots = [shared_scene_dataset(tmp_path_factory), shared_drop_dataset(tmp_path_factory)]
    ds = build_dataset(scene_config(), roots, 2, data=data, seed=0, only_reflection=True)
    ds.split = "train"
    return ds


@pytest.fixture(scope="module")
def train_corpus(tmp_path_factory):
    root = shared_scene_dataset(tmp_path_factory)
    return stage_dataset(scene_config(), [root], 2, seed=0)


def _of(ds, kind):
    return [(i, r) for i, r in enumerate(ds.recipes) if r.source == R.PREFIX + kind]


def test_every_kind_is_made(corpus):
    made = {s.removeprefix(R.PREFIX) for s in corpus.source_counts}
    assert made == set(R.KINDS), corpus.source_counts


def test_ask_labels_are_balanced(corpus, train_corpus):
    asks = np.array([r.ask for r in corpus.recipes])
    assert abs(asks.mean() - 0.5) < 0.05
    cr = [r.ask for r in train_corpus.recipes if r.source.startswith(R.PREFIX)]
    assert abs(np.mean(cr) - 0.5) < 0.05 and len(cr) > 50
    for r in corpus.recipes:
        assert r.ask == R.KINDS[r.source.removeprefix(R.PREFIX)].ask


def test_shuffled_frames_break_order(corpus):
    items = _of(corpus, "shuffled")
    assert items
    for i, r in items[:30]:
        assert r.past.demo == r.demo and r.past.t >= r.t + DataConfig().shuffle_min_gap
        s = corpus[i]
        np.testing.assert_array_equal(s.past_image, corpus.demos[r.demo].frames[r.past.t])


def test_irrelevant_past_frame_is_from_another_episode(corpus):
    items = _of(corpus, "irrelevant")
    assert items
    for _, r in items:
        assert corpus.demos[r.past.demo].key != corpus.demos[r.demo].key


def test_perturbed_actions_differ_from_the_source(corpus):
    items = _of(corpus, "perturbed_action")
    assert items
    for i, r in items[:30]:
        source = corpus.demos[r.demo].action_chunk(r.t, corpus.chunk_size)
        s = corpus[i]
        assert s.actions.shape == source.shape
        assert np.abs(s.actions[:, :-1] - source[:, :-1]).mean() > 0.05
        np.testing.assert_array_equal(s.actions[:, -1], source[:, -1])  # the gripper is not perturbed
        assert r.past.t > r.t  # [PAST] is where the robot was before it moved back


def test_perturbed_goal_names_another_object_and_is_diagnosed(corpus):
    items = _of(corpus, "perturbed_goal")
    assert items
    for _, r in items:
        have, want = r.info["have"], r.info["want"]
        assert want in r.goal_text and have not in r.goal_text
        assert want in r.reflection and have in r.reflection
        assert corpus.demos[r.demo].gripper_closed(r.t)


def test_ambiguity_asks_which_of_the_candidates(corpus):
    items = _of(corpus, "ambiguity")
    assert items
    pasted = 0
    for i, r in items[:60]:
        names = r.info["candidates"]
        assert r.ask == 1 and r.human_tip is None and len(names) >= 2
        assert r.info["answer"] not in r.goal_text  # the goal names only the category
        assert r.reflection.endswith("?")
        if r.paste is not None:
            pasted += 1
            s, frame = corpus[i], corpus.demos[r.demo].frames[r.t]
            ax, ay = r.paste.at
            x0, y0, x1, y1 = r.paste.box
            region = s.image[ay : ay + y1 - y0, ax : ax + x1 - x0].astype(int)
            before = frame[ay : ay + y1 - y0, ax : ax + x1 - x0].astype(int)
            assert np.abs(region - before).sum() > 0  # a copy was pasted
            changed = np.abs(region - before).sum(-1) > 0
            assert np.abs(region[changed].mean(0) - np.array(r.paste.rgb)).max() < 60  # in the new colour
    assert pasted > 0


def test_tip_partner_shares_the_scene_and_uses_the_answer(corpus):
    gap = scene_config().execute_steps
    ctx = Context(corpus.demos, corpus.chunk_size, corpus.image_size, DataConfig(), gap, seed=0)
    rng = np.random.default_rng(0)
    for d, t in R.KINDS["ambiguity"].candidates(ctx)[:40]:
        ask = R.KINDS["ambiguity"].make(ctx, d, t, rng)
        tip = R.KINDS["ambiguity_tip"].make(ctx, d, t, rng)
        if ask is None:
            assert tip is None
            continue
        assert ask.paste == tip.paste and ask.goal_text == tip.goal_text
        assert tip.ask == 0 and tip.human_tip
        answer = ask.info["answer"]
        colour = answer.split()[0]
        assert colour in tip.human_tip and answer in tip.reflection


def test_real_ask_and_tip_follow_the_expert(corpus):
    for _, r in _of(corpus, "real_ask"):
        demo = corpus.demos[r.demo]
        assert demo.ask[r.t] and r.ask == 1 and r.human_tip is None and r.goal_text == demo.instruction
        candidates = demo.ambiguity["candidates"]
        category = candidates[0].split()[-1]
        assert r.reflection.endswith("?") and category in r.reflection.lower()
    tips = _of(corpus, "tip")
    assert tips
    for _, r in tips:
        demo = corpus.demos[r.demo]
        answer = demo.answers[demo.ask_frames[0]]
        assert r.ask == 0 and r.human_tip == answer
        assert demo.ambiguity["answer_object"] in r.reflection


def test_real_failures_come_from_failed_episodes(corpus):
    items = _of(corpus, "real_failure")
    assert items
    for _, r in items:
        demo = corpus.demos[r.demo]
        assert not demo.success and r.t >= demo.length - DataConfig().failure_tail


def test_reflection_styles_vary(corpus):
    for kind in ("shuffled", "irrelevant", "perturbed_action", "real_ask"):
        texts = {r.reflection.split(":")[0].split(",")[0][:20] for _, r in _of(corpus, kind)}
        assert len(texts) >= 2, (kind, texts)


def test_reflections_fit_the_decoder(corpus, train_corpus):
    from collabvla.model.tokenizer import build_offline_tokenizer

    tok = build_offline_tokenizer(scene_config().backbone.tokenizer_vocab_size)
    limit = scene_config().max_reflection_tokens
    texts = {r.reflection for ds in (corpus, train_corpus) for r in ds.recipes}
    lengths = {t: len(tok.encode(t, add_special_tokens=False)) for t in texts}
    too_long = {t: n for t, n in lengths.items() if n > limit}
    assert not too_long


def test_no_ref_drops_the_corpus(tmp_path_factory):
    cfg = scene_config().with_ablation("no_ref")
    ds = stage_dataset(cfg, [shared_scene_dataset(tmp_path_factory)], 2)
    assert not any(s.startswith(R.PREFIX) for s in ds.source_counts)
    assert {"manipulation", "scene_qa", "caption"} <= set(ds.source_counts)


def test_unknown_kind_is_rejected():
    with pytest.raises(ValueError, match="reflection_weights"):
        DataConfig(reflection_weights=(("hallucination", 1.0),))
    with pytest.raises(ValueError, match="DataConfig.failure_window: expected a positive int"):
        DataConfig(failure_window=0)


def test_which_questions_ask_for_what_the_subgoal_does():
    """A drawer question asks which one to open / close, an item question which one to pick up."""
    from types import SimpleNamespace

    def demo(relation: str, category: str) -> SimpleNamespace:
        names = [f"white {category}", f"blue {category}"]
        script = {
            "ambiguity": {"kind": "which", "candidates": names, "subgoal_index": 0},
            "subgoals": [{"relation": relation, "object": names[0], "target": None, "text": "x"}],
            "objects": [{"name": n, "category": category} for n in names],
        }
        return SimpleNamespace(
            ambiguity=script["ambiguity"], questions=["Which one?"], subgoals=script["subgoals"],
            objects=script["objects"], script=script,
        )

    for relation, category, verb in (("open", "drawer", "open"), ("closed", "drawer", "close"),
                                     ("lifted", "spoon", "pick up")):
        asked = {R.real_question(demo(relation, category), 0, np.random.default_rng(s)) for s in range(40)}
        with_verb = [q for q in asked if "should I" in q]
        assert with_verb and all(f"should I {verb}" in q for q in with_verb), asked
        assert not any("pick up" in q for q in asked) or verb == "pick up"


# ------------------------------------------------------------------ repeated failures (injected "drop2" faults)
def _window(demo, count: int) -> set[int]:
    """The frames within the failure window of each onset of a subgoal's ``count``-th failure, by hand."""
    window, out = DataConfig().failure_window, set()
    for t in range(demo.length):
        if demo.failures[t] == count and (t == 0 or demo.failures[t - 1] < count):
            out |= {u for u in range(t, t + window) if u < demo.length and demo.failures[u] == count}
    return out


def test_drop_episodes_carry_their_failures_and_are_never_imitated(corpus, tmp_path_factory):
    from collabvla.data.mixture import stage1_recipes

    dropped = [demo for demo in corpus.demos if demo.fault == "drop2"]
    assert dropped and all(demo.failures is not None and demo.success for demo in dropped)
    assert {int(demo.failures.max()) for demo in dropped} == {1, 2}
    assert all(demo.failures is None or not demo.failures.any() for demo in corpus.demos if demo.fault is None)
    ctx = Context(corpus.demos, 8, 32, DataConfig(), 4)
    used = {r.demo for r in stage1_recipes(ctx, scene_config(), np.random.default_rng(0))}
    assert used and not used & {d for d, demo in enumerate(corpus.demos) if not demo.imitable}


def test_repeated_failure_asks_only_after_the_second_failure_of_a_subgoal(corpus):
    from collabvla.sim.human import REPEATED_FAILURE

    items = _of(corpus, "repeated_failure")
    assert items
    for _, r in items:
        demo = corpus.demos[r.demo]
        item = demo.subgoal(r.t)["object"]
        assert r.ask == 1 and demo.failures[r.t] == 2 and r.t in _window(demo, 2)
        assert item in r.reflection and r.reflection.endswith("?") and REPEATED_FAILURE.search(r.reflection.lower())
    asked_at = {(r.demo, r.t) for _, r in items}
    assert not any(corpus.demos[d].failures[t] < 2 for d, t in asked_at)


def test_after_a_first_failure_the_robot_retries_without_asking(corpus):
    retries = _of(corpus, "retry")
    assert retries
    for _, r in retries:
        demo = corpus.demos[r.demo]
        assert r.ask == 0 and demo.failures[r.t] == 1 and r.t in _window(demo, 1)
        assert r.reflection.endswith(".") and demo.subgoal(r.t)["object"] in r.reflection
    # right after a first failure only the ambiguity question (about which object, not the failure) may ask;
    # right after a repeated one no other kind contradicts its ask = 1 (the real ask/tip/failure kinds have
    # their own frames)
    own = {"repeated_failure", "repeated_failure_tip", "real_ask", "tip", "real_failure"}
    checked = 0
    for r in corpus.recipes:
        demo, kind = corpus.demos[r.demo], r.source.removeprefix(R.PREFIX)
        if demo.failures is None:
            continue
        if r.t in _window(demo, 1):
            assert r.ask == 0 or kind == "ambiguity", r
            checked += 1
        if r.t in _window(demo, 2):
            assert kind in own, r
            checked += 1
    assert checked


def test_repeated_failure_tip_gives_the_scripted_hint_and_the_recovery(corpus):
    from collabvla.sim.human import SimulatedHuman
    from collabvla.sim.scripts import HiddenScript

    tips = _of(corpus, "repeated_failure_tip")
    assert tips
    for i, r in tips[:40]:
        demo = corpus.demos[r.demo]
        sg = demo.subgoal(r.t)
        assert r.ask == 0 and demo.failures[r.t] == 2 and r.t in _window(demo, 2)
        # the tip is what the scripted human answers the repeated-failure question, from the hidden script
        question = f"I dropped the {sg['object']} twice. How should I grasp it?"
        hint = SimulatedHuman(HiddenScript.from_dict(demo.script)).answer(question)
        assert r.info["hint"] == hint and r.human_tip.endswith(hint)
        assert sg["object"] in hint and sg["target"] in hint
        sample = corpus[i]
        assert sample.ask == 0 and hint in sample.human_tip
        # the action trace is the recovery: the demo's own chunk from the frame on
        np.testing.assert_allclose(sample.actions, demo.action_chunk(r.t, sample.actions.shape[0]))
