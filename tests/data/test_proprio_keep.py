"""Withholding proprio dimensions (``NormStats.keep``, ``DataConfig.proprio_keep``): a dimension not kept reads 0
whatever its value, in training and at inference, because the choice travels with the saved statistics."""

from __future__ import annotations

import numpy as np
import pytest

from collabvla.data.mixture import DataConfig, stage_dataset
from collabvla.data.norm_stats import NormStats
from tests.data.scenes import scene_config, shared_scene_dataset


def _stats() -> NormStats:
    return NormStats.from_samples(np.random.default_rng(0).normal(size=(200, 4)))


def test_withheld_dimensions_read_zero_and_the_kept_ones_as_before():
    full = _stats()
    kept = full.keeping([0, 2])
    x = np.random.default_rng(1).normal(size=(10, 4))
    np.testing.assert_allclose(kept.normalize(x)[:, [0, 2]], full.normalize(x)[:, [0, 2]])
    assert np.all(kept.normalize(x)[:, [1, 3]] == 0)
    assert not np.allclose(kept.normalize(x + 1.0)[:, [0, 2]], kept.normalize(x)[:, [0, 2]])
    np.testing.assert_array_equal(kept.normalize(x + 1.0)[:, [1, 3]], 0.0)  # the withheld values are invisible
    back = kept.unnormalize(kept.normalize(x))
    np.testing.assert_allclose(back[:, [0, 2]], x[:, [0, 2]], atol=1e-5)
    np.testing.assert_allclose(back[:, [1, 3]], np.broadcast_to(full.mean[[1, 3]], (10, 2)), atol=1e-6)
    assert kept.with_mode("quantile").keep is not None  # the mode and the mask are independent


def test_keep_is_saved_and_records_without_it_keep_everything():
    kept = _stats().keeping([3, 1])
    record = kept.to_dict()
    assert record["keep"] == [1, 3]
    back = NormStats.from_dict(record)
    np.testing.assert_array_equal(back.keep, [False, True, False, True])
    assert back.to_dict() == record
    assert "keep" not in _stats().to_dict() and NormStats.from_dict(_stats().to_dict()).keep is None
    with pytest.raises(ValueError, match=r"indices in \[0, 4\)"):
        _stats().keeping([4])
    with pytest.raises(ValueError, match="indices"):
        _stats().keeping([])
    with pytest.raises(ValueError, match="bool array"):
        NormStats(**{k: getattr(_stats(), k) for k in ("min", "max", "mean", "std", "count")}, keep=np.ones(3, bool))


def test_data_config_checks_the_indices():
    assert DataConfig(proprio_keep=(7, 8)).proprio_keep == (7, 8)
    for bad in ((-1,), (7, 7)):
        with pytest.raises(ValueError, match="proprio_keep"):
            DataConfig(proprio_keep=bad)


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return shared_scene_dataset(tmp_path_factory)


def test_stage_dataset_withholds_the_dimensions_and_saves_the_choice(root):
    full = stage_dataset(scene_config(), [root], 1)
    ds = stage_dataset(scene_config(), [root], 1, data=DataConfig(proprio_keep=(0, 2)))
    assert ds.norm_stats["proprio"]["keep"] == [0, 2]
    for demo, same in zip(ds.demos, full.demos, strict=True):
        assert np.all(demo.proprio[:, [1, 3]] == 0)
        np.testing.assert_allclose(demo.proprio[:, [0, 2]], same.proprio[:, [0, 2]])
    assert np.ptp(full.demos[0].proprio[:, 1]) > 0  # the withheld dimension did vary
    # a model's own statistics win over the run's DataConfig (a fine-tune keeps its checkpoint's choice)
    again = stage_dataset(scene_config(), [root], 1, norm_stats=full.norm_stats, data=DataConfig(proprio_keep=(0,)))
    assert "keep" not in again.norm_stats["proprio"]
    with pytest.raises(ValueError, match="indices"):
        stage_dataset(scene_config(), [root], 1, data=DataConfig(proprio_keep=(9,)))


def test_policy_withholds_what_the_checkpoint_withheld(root):
    from collabvla.model.collabvla import CollabVLA
    from collabvla.policy.policy import CollabPolicy

    ds = stage_dataset(scene_config(), [root], 1, data=DataConfig(proprio_keep=(0, 2)))
    model = CollabVLA(scene_config())
    model.norm_stats = ds.norm_stats
    policy = CollabPolicy(model, human=None)
    p = np.asarray([0.1, 0.2, 0.3, 0.4], np.float32)
    out = policy._normalise_proprio(p)
    assert out[1] == 0 and out[3] == 0
    np.testing.assert_allclose(policy._normalise_proprio(p + [0, 5, 0, 5]), out)
