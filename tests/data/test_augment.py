"""Random-shift augmentation: same shift for [PAST] and [NOW], training split and imitation rows only."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from collabvla.data import augment
from collabvla.data.augment import random_shift, random_shift_moved
from collabvla.data.keypoint_targets import subgoal_keypoints
from collabvla.data.mixture import DataConfig, stage_dataset
from tests.data.scenes import _rgb, scene_config, shared_scene_dataset


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return shared_scene_dataset(tmp_path_factory)


def test_shift_moves_content_and_keeps_shape():
    image = np.zeros((16, 16, 3), np.uint8)
    image[8, 8] = 255
    torch.manual_seed(0)
    seen = set()
    for _ in range(50):
        (out,) = random_shift([image], 2)
        assert out.shape == image.shape and out.dtype == np.uint8
        ys, xs = np.nonzero(out[..., 0])
        assert len(ys) == 1 and abs(int(ys[0]) - 8) <= 2 and abs(int(xs[0]) - 8) <= 2
        seen.add((int(ys[0]), int(xs[0])))
    assert len(seen) > 10  # the offsets vary over the whole (2 * 2 + 1)^2 range
    assert random_shift([image], 0)[0] is image


def test_past_and_now_share_the_shift():
    rng = np.random.default_rng(0)
    now = rng.integers(0, 255, (16, 16, 3), dtype=np.uint8)
    past = now.copy()
    for _ in range(20):
        a, b, c = random_shift([now, past, None], 3)
        np.testing.assert_array_equal(a, b)
        assert c is None


def test_dataset_shifts_training_imitation_frames_only(root):
    cfg = scene_config()
    plain = stage_dataset(cfg, [root], 1, seed=0)
    shifted = stage_dataset(cfg, [root], 1, seed=0, data=DataConfig(image_shift=3))
    held = stage_dataset(cfg, [root], 1, seed=0, split="heldout", data=DataConfig(image_shift=3))
    held_plain = stage_dataset(cfg, [root], 1, seed=0, split="heldout")
    torch.manual_seed(0)
    moved = sum(not np.array_equal(plain[i].image, shifted[i].image) for i in range(0, len(plain), 7))
    assert moved > 0.5 * len(range(0, len(plain), 7))
    for i in range(0, len(held), 5):  # the held-out split is never shifted
        np.testing.assert_array_equal(held[i].image, held_plain[i].image)
        np.testing.assert_array_equal(held[i].actions, held_plain[i].actions)
    with pytest.raises(ValueError, match="image_shift"):
        DataConfig(image_shift=-1)


def test_extra_action_frames_come_from_training_demos_of_stage_1_only(root):
    """DataConfig.action_frames: every stage-1 training sample carries that many extra demo frames, each with the
    proprio and chunk of the same demo frame (non-ask frames of successful demos); the held-out split and the
    other stages have none."""
    cfg = scene_config()
    ds = stage_dataset(cfg, [root], 1, seed=0, data=DataConfig(action_frames=3))
    images, proprio, chunks = ds[0].action_frames[:3]
    assert images.shape == (3, cfg.image_size, cfg.image_size, 3) and images.dtype == np.uint8
    assert proprio.shape == (3, cfg.proprio_dim) and chunks.shape == (3, cfg.chunk_size, cfg.action_dim)
    frames = {(d, t): demo for d, demo in enumerate(ds.demos) for t in range(demo.length)}
    for d, t in ds.frame_pool:
        assert ds.demos[d].success and not ds.demos[d].ask[t] and (d, t) in frames
    for image, state, chunk in zip(images, proprio, chunks, strict=True):  # image, proprio and chunk match
        hits = [(d, t) for d, t in ds.frame_pool if np.array_equal(ds.demos[d].frames[t], image)]
        assert hits and any(np.allclose(ds.demos[d].proprio[t], state) for d, t in hits)
        assert any(np.allclose(ds.demos[d].action_chunk(t, cfg.chunk_size), chunk) for d, t in hits)
    held = stage_dataset(cfg, [root], 1, seed=0, split="heldout", data=DataConfig(action_frames=3))
    assert held[0].action_frames is None
    assert stage_dataset(cfg, [root], 1, seed=0)[0].action_frames is None
    with pytest.raises(ValueError, match="action_frames"):
        DataConfig(action_frames=-1)


def _colour_centre(image: np.ndarray, rgb: np.ndarray) -> tuple[float, float] | None:
    """The centre (x, y), in pixels, of the box of ``image``'s pixels of colour ``rgb`` (None: none)."""
    ys, xs = np.nonzero((image == rgb).all(-1))
    if not len(ys):
        return None
    return (xs.min() + xs.max() + 1) / 2, (ys.min() + ys.max() + 1) / 2


def test_keypoint_targets_sit_on_the_subgoal_object_and_move_with_the_shift(root, monkeypatch):
    """subgoal_keypoints: rows [x, y, visible] at the centres of the frame's subgoal object and target, in the
    soft-argmax's [-1, 1] coordinates; after a shift they still sit on the drawn objects of the shifted frame."""
    cfg = scene_config()
    demo = stage_dataset(cfg, [root], 1, seed=0).demos[0]
    names = [o["colour"] for o in demo.objects]
    colours = {o["name"]: _rgb(o["colour"]) for o in demo.objects if names.count(o["colour"]) == 1}
    size, checked = demo.frames.shape[1], 0
    for t in range(0, demo.length, 3):
        subgoal = demo.subgoal(t)
        for offset in ((0, 0), (4, 0), (1, 3)):
            monkeypatch.setattr(augment, "draw_shift", lambda max_shift, o=offset: o)
            (image,), moved = random_shift_moved([demo.frames[t]], 2)
            assert moved == (2 - offset[0], 2 - offset[1])
            rows = subgoal_keypoints(demo, t, moved)
            for row, field in zip(rows, ("object", "target"), strict=True):
                box = demo.boxes[t].get(subgoal.get(field)) if subgoal.get(field) else None
                assert row[2] == (box is not None)
                if box is None or colours.get(subgoal[field]) is None:
                    continue
                found = _colour_centre(image, colours[subgoal[field]])
                if found is None:  # covered by the gripper
                    continue
                x, y = (row[:2] + 1) * size / 2
                assert abs(x - found[0]) <= 1 and abs(y - found[1]) <= 1, (t, offset, field)
                checked += 1
    assert checked >= 4
    blind = dataclasses.replace(demo, boxes=None)
    assert not subgoal_keypoints(blind, 0).any()  # no recorded boxes: nothing visible


def test_extra_action_frames_carry_the_keypoint_targets_of_their_shift(root, monkeypatch):
    """Each extra action frame's keypoint targets are its demo frame's, moved by the frame's own shift."""
    cfg = scene_config()
    ds = stage_dataset(cfg, [root], 1, seed=0, data=DataConfig(action_frames=6, image_shift=2))
    monkeypatch.setattr(augment, "draw_shift", lambda max_shift: (0, 1))  # every pixel moves 2 down, 1 right
    frames = ds[0].action_frames
    images, proprio, targets = frames.images, frames.proprio, frames.keypoints
    assert targets.shape == (6, 2, 3) and targets[..., 2].any()
    for image, state, rows in zip(images, proprio, targets, strict=True):
        hits = [(d, t) for d, t in ds.frame_pool if np.array_equal(ds.demos[d].proprio[t], state)
                and np.array_equal(image, random_shift([ds.demos[d].frames[t]], 2)[0])]
        assert hits and any(np.allclose(rows, subgoal_keypoints(ds.demos[d], t, (2, 1))) for d, t in hits)


def test_keypoint_targets_hide_the_candidates_until_the_human_answers(root):
    """Before an ambiguous demo's answer the frame cannot say which candidate the subgoal means: that row is not
    a label; the row of what the instruction does name stays one, and after the answer both are labels."""
    demos = stage_dataset(scene_config(), [root], 1, seed=0).demos
    for kind, hidden_row in (("which", 0), ("where", 1)):
        demo = next(d for d in demos if (d.ambiguity or {}).get("kind") == kind)
        ask = demo.ask_frames[0]
        before, after = subgoal_keypoints(demo, ask), subgoal_keypoints(demo, demo.length - 1)
        assert before[hidden_row, 2] == 0 and before[1 - hidden_row, 2] == 1, kind
        assert after[:, 2].all(), kind


def test_extra_action_frames_carry_what_the_goal_reader_reads(root):
    """Each extra frame's goal text is its demo's instruction and the answers given before the frame."""
    from collabvla.data.reflection import tips_before
    from collabvla.prompts import reader_goal

    ds = stage_dataset(scene_config(), [root], 1, seed=0, data=DataConfig(action_frames=64))
    torch.manual_seed(0)
    frames = ds[0].action_frames
    proprio, goals = frames.proprio, frames.goals
    for state, goal in zip(proprio, goals, strict=True):
        hits = [(d, t) for d, t in ds.frame_pool if np.array_equal(ds.demos[d].proprio[t], state)]
        assert goal in {reader_goal(ds.demos[d].instruction, tips_before(ds.demos[d], t)) for d, t in hits}
    answered = [g for g in goals if any(g.endswith(a) for d in ds.demos for a in d.answers if a)]
    assert answered and len(answered) < len(goals)  # some frames come after an answer, some before or without


def test_first_frames_are_the_demos_frame_0_shifted_with_the_frame(root, monkeypatch):
    """action_expert.first_frame: each stage-1 sample and each extra action frame carries its demo's frame 0, moved
    by the same shift as the frame (one camera); without it samples carry none."""
    import dataclasses

    cfg = scene_config()
    cfg = dataclasses.replace(cfg, action_expert=dataclasses.replace(
        cfg.action_expert, observation_memory=True, observation_encoder="conv", first_frame=True))
    monkeypatch.setattr(augment, "draw_shift", lambda max_shift: (0, 2 * max_shift))  # 2 px left, 2 px down
    ds = stage_dataset(cfg, [root], 1, seed=0, data=DataConfig(image_shift=2, action_frames=2))
    for i in range(0, len(ds), max(1, len(ds) // 5)):
        sample, recipe = ds[i], ds.recipes[i]
        demo = ds.demos[recipe.demo]
        (now, first), _ = random_shift_moved([demo.frames[recipe.t], demo.frames[0]], 2)
        np.testing.assert_array_equal(sample.image, now)
        np.testing.assert_array_equal(sample.first_image, first)
        images, firsts = sample.action_frames.images, sample.action_frames.firsts
        assert firsts.shape == images.shape
        for image, first_image in zip(images, firsts, strict=True):
            d = next(d for d, t in ds.frame_pool
                     if np.array_equal(random_shift_moved([ds.demos[d].frames[t]], 2)[0][0], image))
            np.testing.assert_array_equal(first_image, random_shift_moved([ds.demos[d].frames[0]], 2)[0][0])
    plain = stage_dataset(scene_config(), [root], 1, seed=0, data=DataConfig(action_frames=2))
    assert plain[0].first_image is None and plain[0].action_frames.firsts is None


def test_extra_action_frames_goals_lead_with_the_frames_rationale(root):
    """action_expert.goal_reader_reflection: each extra frame's goal text starts with a rationale of that frame (as
    a manipulation sample's reflection: it names the frame's plan, and before an ambiguity's answer it gives away
    nothing more), then the instruction and the answers given before it."""
    import dataclasses

    from collabvla.data.reflection import tips_before
    from collabvla.prompts import reader_goal

    cfg = scene_config()
    cfg = dataclasses.replace(cfg, action_expert=dataclasses.replace(
        cfg.action_expert, observation_memory=True, observation_encoder="conv", goal_reader=True,
        goal_reader_reflection=True))
    ds = stage_dataset(cfg, [root], 1, seed=0, data=DataConfig(action_frames=64))
    torch.manual_seed(0)
    frames = ds[0].action_frames
    proprio, goals = frames.proprio, frames.goals
    for state, goal in zip(proprio, goals, strict=True):
        hits = [(d, t) for d, t in ds.frame_pool if np.array_equal(ds.demos[d].proprio[t], state)]
        ends = {reader_goal(ds.demos[d].instruction, tips_before(ds.demos[d], t)) for d, t in hits}
        end = next(e for e in ends if goal.endswith(" " + e))
        reflection = goal[: -len(end) - 1]
        assert reflection and reflection[0].isupper()  # a rationale, capitalised
        assert any(clause_of(ds.demos[d].plans[t]) in reflection.lower() for d, t in hits)


def clause_of(plan: str) -> str:
    from collabvla.data.phrasing import clause

    return clause(plan).lower()
