"""Demos of a missed grasp and its recovery (``collect --fault miss``): the missed attempt is never imitated, what
follows it is, and the retry says the grasp was missed."""

from __future__ import annotations

import numpy as np
import pytest

from collabvla.data.data_config import DataConfig
from collabvla.data.demos import Context, load_demos
from collabvla.data.lerobot_writer import LeRobotWriter, WriterConfig
from collabvla.data.mixture import stage1_recipes, stage_dataset
from tests.data.scenes import make_scene_record, scene_config


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    """Two clean episodes, one recovered miss (a failure noticed once) and one miss never noticed."""
    out = tmp_path_factory.mktemp("miss") / "d"
    writer = LeRobotWriter(out, WriterConfig(image_format="png"))
    for seed, drops, fault in ((0, 0, None), (1, 0, None), (2, 1, "miss"), (4, 0, "miss")):
        writer.add_episode(make_scene_record(seed, drops=drops, fault=fault))
    return out


def test_a_miss_demo_leaves_out_its_missed_attempt_only(root):
    demos, _ = load_demos([root], 32, 4, 4)
    clean, miss, unnoticed = demos[0], demos[2], demos[3]
    assert clean.imitable and not clean.fault_frames.any()
    onset = miss.failure_onsets(1)[0]
    same = miss.subgoal_index[:onset] == miss.subgoal_index[onset]
    assert miss.imitable and miss.fault_frames[:onset].tolist() == same.tolist() and not miss.fault_frames[onset:].any()
    assert not miss.imitable_frame(onset - 1) and miss.imitable_frame(onset)
    mask = np.zeros(miss.length, bool)
    mask[5] = True
    miss.__dict__["fault_frames"] = mask  # a chunk that reaches into a missed attempt is not imitated either
    assert [miss.imitable_frame(t, 4) for t in (1, 2, 5, 6)] == [True, False, False, True]
    assert unnoticed.fault == "miss" and not unnoticed.imitable  # a miss the expert never noticed: no demo


def test_stage_1_and_the_extra_frames_skip_the_missed_attempt(root):
    demos, _ = load_demos([root], 32, 4, 4)
    config = scene_config()
    ctx = Context(demos, 8, 32, DataConfig(), 4)
    recipes = stage1_recipes(ctx, config, np.random.default_rng(0))
    miss = next(d for d, demo in enumerate(demos) if demo.fault == "miss" and demo.imitable)
    used = {r.t for r in recipes if r.demo == miss}
    assert used and not any(demos[miss].fault_frames[t : t + config.chunk_size].any() for t in used)
    assert any(demos[miss].failures[t] >= 1 for t in used)  # the recovery is imitated
    assert not any(r.demo == 3 for r in recipes)
    ds = stage_dataset(config, [root], 1, seed=0, data=DataConfig(action_frames=2))
    pool = [(d, t) for d, t in ds.frame_pool if ds.demos[d].fault == "miss"]
    assert pool and not any(ds.demos[d].fault_frames[t] for d, t in pool)


def test_the_retry_after_a_miss_says_it_missed(root):
    from collabvla.data import reflection as R

    demos, _ = load_demos([root], 32, 4, 4)
    ctx = Context(demos, 8, 32, DataConfig(), 4)
    miss = next(d for d, demo in enumerate(demos) if demo.fault == "miss" and demo.imitable)
    t = demos[miss].failure_onsets(1)[0]
    texts = {R._make_retry(ctx, miss, t, np.random.default_rng(s)).reflection for s in range(12)}
    assert texts and all("miss" in x.lower() or "closed on nothing" in x for x in texts)
