"""The trainer's interface: ``stage_dataset`` -> ``StageDataset`` of ``Sample``s, seeded, picklable, split-safe."""

from __future__ import annotations

import pickle
import subprocess
import sys

import numpy as np
import pytest
import torch

from collabvla.data.demos import open_dataset
from collabvla.data.errors import DatasetError
from collabvla.data.heldout import episode_identity, heldout_split
from collabvla.data.mixture import DataConfig, StageDataset, stage_dataset
from collabvla.data.norm_stats import NormStats
from collabvla.model.processor import Sample
from tests.data.scenes import scene_config, shared_scene_dataset, write_scene_dataset


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return shared_scene_dataset(tmp_path_factory)


@pytest.fixture(scope="module")
def stage2(root):
    return stage_dataset(scene_config(), [root], 2, seed=0)


def test_interface(root, stage2):
    cfg = scene_config()
    for ds in (stage_dataset(cfg, [root], 1), stage2):
        assert isinstance(ds, StageDataset) and isinstance(ds, torch.utils.data.Dataset)
        assert len(ds) > 100 and sum(ds.source_counts.values()) == len(ds)
        assert set(ds.norm_stats) == {"action", "proprio"}
        NormStats.from_dict(ds.norm_stats["action"])
        for i in range(0, len(ds), 17):
            s = ds[i]
            assert isinstance(s, Sample)
            assert s.image.shape == (32, 32, 3) and s.image.dtype == np.uint8
            assert s.actions.shape == (cfg.chunk_size, cfg.action_dim) and s.proprio.shape == (cfg.proprio_dim,)
            assert np.abs(s.actions).max() <= 1.0 + 1e-6 and s.ask in (0.0, 1.0)
            assert s.goal_text.count("<image>") <= len(s.goal_images)
    with pytest.raises(IndexError):
        stage2[len(stage2)]


def test_same_seed_same_samples_in_order(root, stage2):
    again = stage_dataset(scene_config(), [root], 2, seed=0)
    other = stage_dataset(scene_config(), [root], 2, seed=1)
    assert again.recipes == stage2.recipes
    for i in range(0, len(stage2), 13):
        a, b = again[i], stage2[i]
        np.testing.assert_array_equal(a.image, b.image)
        np.testing.assert_array_equal(a.actions, b.actions)
    assert other.recipes != stage2.recipes


def test_stage2_mixture_follows_the_ratios(stage2):
    n = len(stage2)
    groups = {"context_reflection": 0, "manipulation": 0, "general": 0}
    for source, count in stage2.source_counts.items():
        key = source.split("/")[0]
        groups["general" if key in ("scene_qa", "caption", "llava") else key] += count
    for key, share in (("context_reflection", 0.5), ("manipulation", 0.3), ("general", 0.2)):
        assert abs(groups[key] / n - share) < 0.03, groups


def test_only_manipulation_rows_are_imitated(root, stage2):
    """Stage 1 imitates every row; stage 2's L_diff (``keep_act``) only its manipulation rows."""
    assert all(s.imitate for s in stage_dataset(scene_config(), [root], 1))
    for i, r in enumerate(stage2.recipes):
        assert stage2[i].imitate == (r.source == "manipulation"), r.source


def test_ask_event_then_tip_in_ambiguous_episodes(root):
    ds = stage_dataset(scene_config(), [root], 1, data=DataConfig(goal_ratios=(("text_goal", 1.0),)))
    for r in ds.recipes:
        demo = ds.demos[r.demo]
        if not demo.ask_frames:
            assert r.ask == 0 and r.human_tip is None
            continue
        t_ask = demo.ask_frames[0]
        if r.t == t_ask:
            assert r.ask == 1 and r.reflection.endswith("?") and r.human_tip is None
        elif r.t > t_ask:
            assert r.ask == 0 and r.human_tip == demo.answers[t_ask]
        else:
            assert r.ask == 0 and r.human_tip is None


def test_goals_that_show_the_answer_need_no_question(root):
    ds = stage_dataset(scene_config(), [root], 1, data=DataConfig(goal_ratios=(("goal_image", 1.0),)))
    final = [r for r in ds.recipes if ds.demos[r.demo].ask_frames and r.goal_images[0].t == ds.demos[r.demo].length - 1]
    assert final
    assert all(r.ask == 0 and r.human_tip is None for r in final)


def test_dataloader_with_workers_and_collate(stage2):
    from collabvla.model.processor import CollabProcessor
    from collabvla.model.tokenizer import add_special_tokens, build_offline_tokenizer

    cfg = scene_config()
    tok = build_offline_tokenizer(cfg.backbone.tokenizer_vocab_size)
    add_special_tokens(tok)
    processor = CollabProcessor(cfg, tok, tokens_per_image=4)
    assert pickle.loads(pickle.dumps(stage2)).recipes == stage2.recipes
    loader = torch.utils.data.DataLoader(
        stage2,
        batch_size=8,
        num_workers=2,
        collate_fn=processor.collate,
        sampler=list(range(0, len(stage2), max(1, len(stage2) // 24))),
    )
    batches = list(loader)
    assert batches and all(b["actions"].shape[1:] == (cfg.chunk_size, cfg.action_dim) for b in batches)
    assert sum(b["ask_label"].sum().item() for b in batches) > 0


def test_heldout_split_shares_no_episode_with_training(root):
    cfg = scene_config()
    train = {episode_identity(d) for d in stage_dataset(cfg, [root], 1).demos}
    held_ds = heldout_split(cfg, [root])
    held = {episode_identity(d) for d in held_ds.demos}
    assert held and train and not (held & train)
    assert {d.key for d in stage_dataset(cfg, [root], 2, split="heldout").demos} == {d.key for d in held_ds.demos}
    # every variant of a held-out seed is held out (the seed fixes the scene)
    assert len(held_ds.demos) == 3 * len(held)
    assert len(held_ds) == DataConfig().heldout_samples
    asks = np.array([r.ask for r in held_ds.recipes])
    assert abs(asks.mean() - 0.5) < 0.05 and all(r.source.startswith("context_reflection/") for r in held_ds.recipes)
    # references: every sample has its ground-truth label and reflection
    assert all(held_ds[i].reflection for i in range(0, len(held_ds), 11))


def test_images_are_resized_to_the_config(root):
    cfg = scene_config().__class__.preset("tiny", proprio_dim=4)  # 64 px
    ds = stage_dataset(cfg, [root], 1, data=DataConfig(goal_ratios=(("interleaved", 1.0),)))
    s = ds[0]
    assert s.image.shape == (64, 64, 3) and all(g.shape == (64, 64, 3) for g in s.goal_images)
    demo = ds.demos[0]
    assert max(b[2] for b in demo.boxes[0].values()) > 32  # boxes scaled with the frames


def test_several_roots_pool_the_statistics(root, tmp_path):
    other = write_scene_dataset(tmp_path / "other", [(40, "basic"), (41, "where")])
    ds = stage_dataset(scene_config(), [root, other], 1)
    assert {d.root for d in ds.demos} == {str(root), str(other)}
    count = NormStats.from_dict(ds.norm_stats["action"]).count
    assert count == open_dataset(root)[0].num_frames + open_dataset(other)[0].num_frames


def test_given_statistics_replace_the_pooled_ones(root, tmp_path):
    """A model trained on several datasets, checked on one of them, reads it in its own units (open loop)."""
    other = write_scene_dataset(tmp_path / "other", [(40, "basic"), (41, "where")])
    pooled = stage_dataset(scene_config(), [root, other], 1)
    alone = stage_dataset(scene_config(), [other], 1)
    given = stage_dataset(scene_config(), [other], 1, norm_stats=pooled.norm_stats)
    assert given.norm_stats == pooled.norm_stats != alone.norm_stats
    action = NormStats.from_dict(pooled.norm_stats["action"])
    ds, episodes = open_dataset(other)
    first = given.demos[0]
    raw = np.asarray(next(e for e in episodes if e.index == first.index).columns[ds.action_key], np.float32)
    demo = next(d for d in pooled.demos if d.key == first.key)
    np.testing.assert_allclose(first.actions, action.normalize(raw.reshape(len(raw), -1)), atol=1e-6)
    np.testing.assert_allclose(first.actions, demo.actions, atol=1e-6)
    with pytest.raises(ValueError, match="'action' statistics"):
        bad = {"action": {**pooled.norm_stats["action"], "min": [0.0], "max": [1.0], "mean": [0.0], "std": [1.0]},
               "proprio": pooled.norm_stats["proprio"]}
        stage_dataset(scene_config(), [other], 1, norm_stats=bad)


def test_bad_inputs_give_clear_errors(root, tmp_path):
    cfg = scene_config()
    with pytest.raises(ValueError, match="config.proprio_dim"):
        stage_dataset(cfg.__class__.preset("tiny", image_size=32), [root], 1)
    with pytest.raises(DatasetError, match="does not exist"):
        stage_dataset(cfg, [tmp_path / "nowhere"], 1)
    with pytest.raises(ValueError, match="stage"):
        stage_dataset(cfg, [root], 3)
    with pytest.raises(ValueError, match="split"):
        stage_dataset(cfg, [root], 1, split="test")
    with pytest.raises(ValueError, match="roots"):
        stage_dataset(cfg, [], 1)
    with pytest.raises(ValueError, match="ask_fraction"):
        DataConfig(ask_fraction=1.5)
    with pytest.raises(ValueError, match="stage2_mix"):
        DataConfig(stage2_mix=(("vqa", 1.0),))
    single = write_scene_dataset(tmp_path / "single", [(0, "basic")])
    with pytest.raises(ValueError, match="held-out split needs at least two"):
        heldout_split(cfg, [single])


@pytest.mark.slow
def test_end_to_end_on_a_dataset_written_by_collect(tmp_path):
    """A real `collabvla collect` run (Collab-Sim, one ambiguous episode per task) feeds both stages."""
    out = tmp_path / "demos"
    cmd = [
        sys.executable,
        "-m",
        "collabvla.cli",
        "collect",
        "--task",
        "put_carrot_on_plate",
        "--variant",
        "ambiguous",
        "--episodes",
        "2",
        "--out",
        str(out),
        "--quiet",
    ]
    subprocess.run(cmd, check=True, timeout=900)
    ds = open_dataset(out)[0]
    dims = {k: int(np.prod(ds.features[k]["shape"])) for k in (ds.action_key, ds.state_key)}
    cfg = scene_config().__class__.preset("tiny", action_dim=dims[ds.action_key], proprio_dim=dims[ds.state_key])
    s1 = stage_dataset(cfg, [out], 1)
    s2 = stage_dataset(cfg, [out], 2)
    assert set(s1.source_counts) <= {"text_goal", "goal_image", "interleaved"} and "interleaved" in s1.source_counts
    assert any(r.source == "context_reflection/ambiguity" for r in s2.recipes)
    for ds_ in (s1, s2):
        for i in range(0, len(ds_), 5):
            assert ds_[i].image.shape == (cfg.image_size, cfg.image_size, 3)


def test_failed_episodes_never_feed_imitation(tmp_path_factory):
    """Stage-1 and manipulation samples come only from successful episodes; failures feed Context Reflection."""
    from collabvla.data.mixture import stage_dataset
    from tests.data.scenes import scene_config, shared_scene_dataset

    root = shared_scene_dataset(tmp_path_factory)
    config = scene_config()
    for stage in (1, 2):
        ds = stage_dataset(config, [root], stage)
        failed = {d for d, demo in enumerate(ds.demos) if not demo.success}
        assert failed
        imitation = [r for r in ds.recipes if r.source in ("text_goal", "goal_image", "interleaved", "manipulation")]
        assert imitation and not [r for r in imitation if r.demo in failed]
