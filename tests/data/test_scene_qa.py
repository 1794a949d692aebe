"""Scene QA and captions answer from simulator state; the LLaVA JSONL loader reads pairs and names bad lines."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from collabvla.data import scene_qa as Q
from collabvla.data.llava import load_llava_jsonl
from collabvla.data.mixture import DataConfig, stage_dataset
from tests.data.scenes import scene_config, shared_scene_dataset


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    return stage_dataset(scene_config(), [shared_scene_dataset(tmp_path_factory)], 1).demos


def _where_demo(demos):
    return next(d for d in demos if d.ambiguity and d.ambiguity["kind"] == "where")


def test_colour_and_count_answers_match_the_script(demos):
    rng = np.random.default_rng(0)
    demo = _where_demo(demos)
    carrot = next(o for o in demo.objects if o["category"] == "carrot")
    answers = {}
    for _ in range(40):
        q, a = Q.question_answer(demo, 0, "colour", rng)
        answers[q] = a
        assert "carrot" in q and a == carrot["colour"]  # the plates are two: only the carrot's colour is asked
        q, a = Q.question_answer(demo, 0, "count", rng)
        assert a == ("two" if "plate" in q else "one")
    assert len(answers) >= 2  # varied phrasings


def test_left_right_answers_match_the_boxes(demos):
    rng = np.random.default_rng(1)
    for demo in demos[:6]:
        for t in (0, demo.length - 1):
            qa = Q.question_answer(demo, t, "left_right", rng)
            if qa is None:
                continue
            q, a = qa
            names = sorted((o["name"] for o in demo.objects if o["name"] in q), key=q.index)
            box = demo.boxes[t]
            left = (box[names[0]][0] + box[names[0]][2]) < (box[names[1]][0] + box[names[1]][2])
            assert a == ("left" if left else "right")


def test_gripper_answer_follows_the_gripper_state(demos):
    rng = np.random.default_rng(2)
    demo = demos[0]
    item = demo.subgoals[0]["object"]
    for t in range(demo.length):
        q, a = Q.question_answer(demo, t, "gripper", rng)
        held = demo.gripper_closed(t)
        assert (item in a) == held and (a in ("nothing", "no")) == (not held)
        assert (f"the {item} is in the gripper" in Q.caption(demo, t)) == held


def test_scene_qa_and_captions_are_in_stage2(tmp_path_factory):
    ds = stage_dataset(scene_config(), [shared_scene_dataset(tmp_path_factory)], 2, seed=3)
    assert ds.source_counts["scene_qa"] > 0 and ds.source_counts["caption"] > 0
    kinds = {r.info["kind"] for r in ds.recipes if r.source == "scene_qa"}
    assert kinds == set(Q.QA_KINDS)
    i = next(i for i, r in enumerate(ds.recipes) if r.source == "scene_qa")
    s, r = ds[i], ds.recipes[i]
    assert s.ask == 0 and s.goal_text == r.goal_text and s.reflection == r.reflection
    np.testing.assert_array_equal(s.actions, ds.demos[r.demo].action_chunk(r.t, ds.chunk_size))


def _llava_file(tmp_path, lines):
    Image.fromarray(np.full((20, 30, 3), 200, np.uint8)).save(tmp_path / "a.png")
    path = tmp_path / "conv.jsonl"
    path.write_text("\n".join(json.dumps(x) if not isinstance(x, str) else x for x in lines) + "\n")
    return path


def test_llava_loader_reads_turn_pairs(tmp_path):
    path = _llava_file(
        tmp_path,
        [
            {
                "id": "1",
                "image": "a.png",
                "conversations": [
                    {"from": "human", "value": "<image>\nWhat is this?"},
                    {"from": "gpt", "value": "A grey square."},
                    {"from": "human", "value": "Colour?"},
                    {"from": "gpt", "value": "Grey."},
                ],
            },
        ],
    )
    items = load_llava_jsonl(path, 32)
    assert [(i.question, i.answer) for i in items] == [("What is this?", "A grey square."), ("Colour?", "Grey.")]
    assert items[0].image.shape == (32, 32, 3)


def test_llava_in_the_stage2_mixture(tmp_path, tmp_path_factory):
    path = _llava_file(
        tmp_path,
        [
            {
                "image": "a.png",
                "conversations": [{"from": "human", "value": "What is this?"}, {"from": "gpt", "value": "A square."}],
            }
        ],
    )
    data = DataConfig(llava_files=(str(path),))
    ds = stage_dataset(scene_config(), [shared_scene_dataset(tmp_path_factory)], 2, data=data)
    i = next(i for i, r in enumerate(ds.recipes) if r.source == "llava")
    s = ds[i]
    assert s.reflection == "A square." and s.ask == 0 and s.past_image is None
    assert not s.actions.any() and not s.proprio.any()


@pytest.mark.parametrize(
    ("line", "message"),
    [
        ("{not json", "not valid JSON"),
        ({"conversations": []}, "field 'image'"),
        ({"image": "missing.png", "conversations": [{"from": "human", "value": "q"}]}, "does not exist"),
        ({"image": "a.png", "conversations": "hi"}, "field 'conversations'"),
        ({"image": "a.png", "conversations": [{"from": "robot", "value": "q"}]}, "unknown role"),
        ({"image": "a.png", "conversations": [{"from": "gpt", "value": "a"}]}, "without a question"),
    ],
)
def test_llava_bad_lines_name_the_line_and_field(tmp_path, line, message):
    path = _llava_file(tmp_path, [line])
    with pytest.raises(ValueError, match=message) as info:
        load_llava_jsonl(path, 32)
    assert f"{path}:1" in str(info.value)
