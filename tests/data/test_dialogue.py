"""Dialogue logs (the operator console's) read back as Context Reflection samples, and ``collabvla data dialogue``."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from collabvla.cli import main
from collabvla.data.dialogue import DialogueWriter, dialogue_samples, read_turns
from collabvla.policy.human import CUE_ONLY_TIP, HumanReply


def _frame(value: int) -> np.ndarray:
    return np.full((24, 24, 3), value, np.uint8)


def _turn(kind, question=None, answer=None, point=None, box=None, latency=None, timed_out=False, after=None):
    return {
        "kind": kind,
        "instruction": "put the cup on the plate",
        "step": 3,
        "question": question,
        "reflection": question or "moving to the cup",
        "ask_probability": 0.9 if question else 0.1,
        "answer": answer,
        "point": point,
        "box": box,
        "latency_s": latency,
        "timed_out": timed_out,
        "after_reflection": after,
    }


@pytest.fixture
def logs(tmp_path):
    one = DialogueWriter(tmp_path / "s1" / "episode_0001")
    one.write(_turn("question", "Which cup?", timed_out=True), _frame(10))
    answered = _turn("question", "Which cup, the red or the blue?", "the blue one", latency=3.5, after="OK, the blue")
    one.write(answered, _frame(20), _frame(21))
    one.write(_turn("tip", box=[2, 2, 10, 12], after="Going to the marked plate"), _frame(30), _frame(31))
    two = DialogueWriter(tmp_path / "s2" / "episode_0001")
    two.write(
        _turn("question", "Which plate?", point=[4, 5], latency=1.0, after="The marked plate"), _frame(40), _frame(41)
    )
    return tmp_path


def test_turns_become_ask_and_tip_samples_as_the_policy_saw_them(logs):
    turns = read_turns(logs)
    assert [t.kind for t in turns] == ["question", "question", "tip", "question"]
    assert turns[0].timed_out and not turns[0].answered and turns[0].after_frame is None
    assert turns[1].latency_s == 3.5 and turns[2].box == (2.0, 2.0, 10.0, 12.0)
    samples = dialogue_samples(turns, proprio_dim=6, chunk_size=4, action_dim=3)
    assert [src for src, _ in samples] == [
        "dialogue/ask",
        "dialogue/ask",
        "dialogue/tip",
        "dialogue/tip",
        "dialogue/ask",
        "dialogue/tip",
    ]
    (_, timed_out), (_, asked), (_, tip), (_, cue_tip), (_, other_ask), (_, other_tip) = samples
    assert timed_out.ask == 1.0 and timed_out.reflection == "Which cup?" and timed_out.human_tip is None
    assert int(timed_out.image[0, 0, 0]) == 10 and timed_out.goal_text == "put the cup on the plate"
    assert asked.reflection == "Which cup, the red or the blue?" and asked.human_tip is None
    # the answer is the <HumanTip> of the frame after it; [PAST] is the question's frame
    assert tip.ask == 0.0 and tip.human_tip == "the blue one" and tip.reflection == "OK, the blue"
    assert int(tip.image[0, 0, 0]) == 21 and int(tip.past_image[0, 0, 0]) == 20 and tip.goal_images == ()
    # tips add up within an episode, and a cue's marked frame is a goal image (as HumanReply.draw marks it)
    assert cue_tip.human_tip == f"the blue one {CUE_ONLY_TIP}" and len(cue_tip.goal_images) == 1
    np.testing.assert_array_equal(cue_tip.goal_images[0], HumanReply(box=(2, 2, 10, 12)).draw(_frame(30)))
    # another episode starts afresh
    assert other_ask.human_tip is None and other_tip.human_tip == CUE_ONLY_TIP and len(other_tip.goal_images) == 1
    for _, s in samples:
        assert not s.imitate and s.actions.shape == (4, 3) and s.proprio.shape == (6,) and not s.actions.any()


def test_the_log_is_jsonl_with_png_frames(logs):
    path = logs / "s1" / "episode_0001" / "dialogue.jsonl"
    lines = [json.loads(line) for line in path.read_text().splitlines()]
    assert [line["turn"] for line in lines] == [1, 2, 3]
    assert lines[1]["frame"] == "frames/0002.png" and lines[1]["after_frame"] == "frames/0002_after.png"
    assert lines[0]["after_frame"] is None and "time" in lines[0]
    assert Image.open(path.parent / lines[1]["frame"]).size == (24, 24)


def test_bad_logs_are_named(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        read_turns(tmp_path / "nowhere")
    with pytest.raises(ValueError, match="no dialogue.jsonl"):
        read_turns(tmp_path)
    (tmp_path / "dialogue.jsonl").write_text('{"kind": "question", "frame": "frames/missing.png"}\n')
    with pytest.raises(ValueError, match=r"dialogue.jsonl:1: field 'frame': cannot read"):
        read_turns(tmp_path)
    (tmp_path / "dialogue.jsonl").write_text("{not json\n")
    with pytest.raises(ValueError, match="dialogue.jsonl:1: not valid JSON"):
        read_turns(tmp_path)
    with pytest.raises(ValueError, match="kind"):
        DialogueWriter(tmp_path / "x").write({"kind": "chat"}, _frame(1))


def test_collabvla_data_dialogue_prints_and_draws(logs, tmp_path, capsys):
    sheet = tmp_path / "sheet.png"
    assert main(["data", "dialogue", str(logs), "--out", str(sheet)]) == 0
    out = capsys.readouterr().out
    assert "2 episode(s), 4 turn(s): 3 question(s) (2 answered, 1 timed out), 1 tip(s)" in out
    assert "median 3.5 s" in out and "ask=1: 3" in out
    assert "dialogue/ask" in out and "dialogue/tip" in out
    assert np.asarray(Image.open(sheet)).shape[0] == 6 * 96
    assert main(["data", "dialogue", str(tmp_path / "nowhere"), "--out", str(tmp_path / "s.png")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("collabvla data dialogue:") and len(err.splitlines()) == 1


def test_dialogue_logs_join_the_stage2_mixture_once_each(logs, tmp_path_factory):
    from collabvla.data.mixture import DataConfig, stage_dataset
    from tests.data.scenes import scene_config, shared_scene_dataset

    root = shared_scene_dataset(tmp_path_factory)
    plain = stage_dataset(scene_config(), [root], 2)
    ds = stage_dataset(scene_config(), [root], 2, data=DataConfig(dialogue_logs=(str(logs),)))
    assert ds.source_counts["dialogue/ask"] == 3 and ds.source_counts["dialogue/tip"] == 3
    assert len(ds) == len(plain) + 6
    for i, r in enumerate(ds.recipes):
        if r.source.startswith("dialogue/"):
            s = ds[i]
            assert s.image.shape == (32, 32, 3) and all(g.shape == (32, 32, 3) for g in s.goal_images)
            assert s.ask == r.ask and s.reflection == r.reflection and not s.imitate
            assert s.proprio.shape == (4,) and s.actions.shape == (ds.chunk_size, 4)
    stage1 = stage_dataset(scene_config(), [root], 1, data=DataConfig(dialogue_logs=(str(logs),)))
    assert not any(src.startswith("dialogue/") for src in stage1.source_counts)  # stage 2 only
