"""Multimodal goals: goal images are later frames of the same episode, interleaved crops show the named object."""

from __future__ import annotations

import numpy as np
import pytest

from collabvla.data import goals as G
from collabvla.data.mixture import DataConfig, stage_dataset
from collabvla.prompts import GOAL_IMAGE_MARK
from collabvla.sim.catalogue import COLOURS
from tests.data.scenes import scene_config, shared_scene_dataset


@pytest.fixture(scope="module")
def stage1(tmp_path_factory):
    return stage_dataset(scene_config(), [shared_scene_dataset(tmp_path_factory)], 1, seed=0)


def test_stage1_has_every_goal_kind_in_ratio(stage1):
    counts = stage1.source_counts
    assert set(counts) == {"text_goal", "goal_image", "interleaved"}
    n = len(stage1)
    assert n == sum(d.length for d in stage1.demos if d.success)  # one sample per frame of a successful demo
    # configured 0.4 / 0.3 / 0.3; interleaved falls back to text where no mention has a box (never here)
    for kind, share in (("text_goal", 0.4), ("goal_image", 0.3), ("interleaved", 0.3)):
        assert abs(counts[kind] / n - share) < 0.1, (kind, counts)


def test_goal_image_is_a_later_frame_of_the_same_episode(stage1):
    seen = 0
    for i, r in enumerate(stage1.recipes):
        if r.source != "goal_image":
            continue
        (ref,) = r.goal_images
        demo = stage1.demos[r.demo]
        assert ref.demo == r.demo and ref.crop is None
        assert ref.t > r.t or ref.t == demo.length - 1
        if seen < 20:
            sample = stage1[i]
            assert GOAL_IMAGE_MARK in sample.goal_text
            np.testing.assert_array_equal(sample.goal_images[0], demo.frames[ref.t])
        seen += 1
    assert seen > 20


def _dominant(image: np.ndarray) -> np.ndarray:
    centre = image[image.shape[0] // 3 : 2 * image.shape[0] // 3, image.shape[1] // 3 : 2 * image.shape[1] // 3]
    return np.median(centre.reshape(-1, 3), axis=0)


def test_interleaved_image_is_the_named_objects_crop(stage1):
    checked = 0
    for i, r in enumerate(stage1.recipes):
        if r.source != "interleaved":
            continue
        sample = stage1[i]
        names = r.info["mentioned"]
        assert sample.goal_text.count(GOAL_IMAGE_MARK) == len(sample.goal_images) == len(names) >= 1
        for name in names:  # the mention is gone from the text, a crop stands in its place
            assert name not in sample.goal_text
        demo = stage1.demos[r.demo]
        for name, ref, crop in zip(names, r.goal_images, sample.goal_images, strict=True):
            assert ref.demo == r.demo and ref.crop == tuple(demo.boxes[ref.t][name])
            colour = next(o["colour"] for o in demo.objects if o["name"] == name)
            want = np.asarray(COLOURS[colour][:3]) * 255
            assert crop.shape == (32, 32, 3)
            assert np.abs(_dominant(crop) - want).max() < 40, (name, _dominant(crop), want)
        checked += 1
    assert checked > 20


def test_no_mg_gives_text_goals_only(tmp_path_factory):
    cfg = scene_config().with_ablation("no_mg")
    ds = stage_dataset(cfg, [shared_scene_dataset(tmp_path_factory)], 1)
    assert set(ds.source_counts) == {"text_goal"}
    assert all(not ds[i].goal_images and GOAL_IMAGE_MARK not in ds[i].goal_text for i in range(0, len(ds), 7))


def test_goal_ratios_from_the_data_config(tmp_path_factory):
    data = DataConfig(goal_ratios=(("goal_image", 1.0),))
    ds = stage_dataset(scene_config(), [shared_scene_dataset(tmp_path_factory)], 1, data=data)
    assert set(ds.source_counts) == {"goal_image"}


def test_mentions_and_interleave():
    text = "put the yellow carrot on the pink plate, then the carrot"
    mentions = G.find_mentions(text, ["carrot", "yellow carrot", "pink plate"])
    assert [m[2] for m in mentions] == ["yellow carrot", "pink plate", "carrot"]
    assert G.interleave(text, mentions[:2]) == "put the <image> on the <image>, then the carrot"


def test_object_crop_window_stays_inside_the_image():
    frame = np.zeros((32, 32, 3), np.uint8)
    frame[28:32, 0:5] = 255
    crop = G.object_crop(frame, (0, 28, 5, 32), 16)
    assert crop.shape == (16, 16, 3) and crop.max() == 255
    assert G.crop_square((0, 28, 5, 32), 32, 32) == (0, 23, 9, 32)


def test_bad_goal_ratios_are_rejected():
    with pytest.raises(ValueError, match="goal_ratios"):
        DataConfig(goal_ratios=(("sketch", 1.0),))
