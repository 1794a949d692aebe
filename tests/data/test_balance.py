"""``DataConfig.balance_families``: every task family is drawn equally often, whatever its frame count."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
import torch

from collabvla.data.lerobot_writer import LeRobotWriter, WriterConfig
from collabvla.data.mixture import DataConfig, family_weights, stage_dataset
from tests.data.scenes import make_scene_record, scene_config, shared_scene_dataset


@pytest.fixture(scope="module")
def roots(tmp_path_factory):
    """The standard scenes (18 carrot episodes) and 4 episodes of a second family: ~4.5x fewer frames."""
    other = tmp_path_factory.mktemp("spoon") / "d"
    writer = LeRobotWriter(other, WriterConfig(image_format="png"))
    for seed in range(4):
        writer.add_episode(make_scene_record(60 + seed, "basic", family="put_spoon_on_cloth"))
    return [shared_scene_dataset(tmp_path_factory), other]


def test_family_weights_give_every_family_the_same_mass():
    families = ["a"] * 30 + ["b"] * 5 + ["c"] * 1
    w = family_weights(families)
    assert w.sum() == pytest.approx(1.0)
    mass = Counter()
    for f, v in zip(families, w, strict=True):
        mass[f] += v
    assert all(m == pytest.approx(1 / 3) for m in mass.values())


def _family_counts(ds):
    return Counter(ds.demos[r.demo].family for r in ds.recipes)


def test_stage1_samples_are_balanced_only_when_asked(roots):
    plain = stage_dataset(scene_config(), roots, 1)
    counts = _family_counts(plain)
    assert counts["put_carrot_on_plate"] > 3 * counts["put_spoon_on_cloth"]  # proportional to frames
    even = stage_dataset(scene_config(), roots, 1, data=DataConfig(balance_families=True))
    balanced = _family_counts(even)
    assert balanced["put_carrot_on_plate"] == balanced["put_spoon_on_cloth"] == counts["put_carrot_on_plate"]
    # every frame of the smaller family is still there, each at least once
    spoon = {(r.demo, r.t) for r in plain.recipes if plain.demos[r.demo].family == "put_spoon_on_cloth"}
    assert spoon <= {(r.demo, r.t) for r in even.recipes}


def test_extra_action_frames_are_drawn_per_family(roots):
    data = DataConfig(balance_families=True, action_frames=4)
    ds = stage_dataset(scene_config(), roots, 1, data=data)
    fam = np.array([ds.demos[d].family for d, _ in ds.frame_pool])
    assert (fam == "put_spoon_on_cloth").mean() < 0.3  # the pool itself is proportional
    torch.manual_seed(0)
    picks = torch.multinomial(ds.frame_weights, 4000, replacement=True).numpy()
    assert (fam[picks] == "put_spoon_on_cloth").mean() == pytest.approx(0.5, abs=0.05)
    assert stage_dataset(scene_config(), roots, 1, data=DataConfig(action_frames=4)).frame_weights is None


def test_stage2_manipulation_samples_are_balanced(roots):
    ds = stage_dataset(scene_config(), roots, 2, data=DataConfig(balance_families=True))
    counts = Counter(ds.demos[r.demo].family for r in ds.recipes if r.source == "manipulation")
    assert counts["put_spoon_on_cloth"] == pytest.approx(counts["put_carrot_on_plate"], rel=0.35)
