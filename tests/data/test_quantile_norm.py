"""Quantile normalisation of the proprio (``NormStats.mode="quantile"``, ``DataConfig.proprio_normalization``):
a few outlying frames do not stretch the bounds every other frame is read with, and the mode travels with the
statistics into the checkpoint and back to inference."""

from __future__ import annotations

import numpy as np
import pytest

from collabvla.data.demos import open_dataset
from collabvla.data.mixture import DataConfig, stage_dataset
from collabvla.data.norm_stats import NormStats
from tests.data.scenes import scene_config, shared_scene_dataset


def _with_outliers() -> np.ndarray:
    x = np.random.default_rng(0).normal(size=(1000, 3)) * 0.1
    x[:5, 0] = 5.0  # five drifting frames, 50 standard deviations out
    return x


def test_quantile_bounds_are_the_percentiles_and_ignore_outliers():
    x = _with_outliers()
    quantile = NormStats.from_samples(x, mode="quantile")
    min_max = quantile.with_mode("min_max")
    lo, hi = np.quantile(x, [0.01, 0.99], axis=0)
    np.testing.assert_allclose(quantile.bounds[0], lo)
    np.testing.assert_allclose(quantile.bounds[1], hi)
    np.testing.assert_allclose(quantile.normalize(np.stack([lo, hi])), [[-1] * 3, [1] * 3], atol=1e-6)
    typical = x[5:, 0]
    # min/max: the five outliers squeeze the other 995 frames of dimension 0 into a small part of [-1, 1]
    assert np.ptp(min_max.normalize(x)[5:, 0]) < 0.3
    assert np.ptp(quantile.normalize(x)[5:, 0]) > 1.9 and np.ptp(typical) > 0
    inside = np.abs(quantile.normalize(x)) <= 1 + 1e-6
    assert 0.97 <= inside.mean() < 1.0  # ~2% of the values lie beyond the percentiles, unclipped
    assert quantile.normalize(x)[:5, 0].min() > 10  # the outliers stay far out, not clipped
    np.testing.assert_allclose(quantile.unnormalize(quantile.normalize(x)), x, atol=1e-5)


def test_mode_is_saved_and_old_records_read_as_min_max():
    stats = NormStats.from_samples(_with_outliers(), mode="quantile")
    record = stats.to_dict()
    assert record["mode"] == "quantile" and len(record["q01"]) == len(record["q99"]) == 3
    back = NormStats.from_dict(record)
    assert back.mode == "quantile" and back.to_dict() == record
    old = {k: record[k] for k in ("min", "max", "mean", "std", "count")}  # a checkpoint saved before the option
    assert NormStats.from_dict(old).mode == "min_max"
    np.testing.assert_allclose(NormStats.from_dict(old).bounds[1], stats.max)
    assert "mode" not in stats.with_mode("min_max").to_dict()
    with pytest.raises(ValueError, match="needs q01 and q99"):
        NormStats.from_dict({**old, "mode": "quantile"})
    with pytest.raises(ValueError, match="expected one of"):
        NormStats.from_dict({**record, "mode": "zscore"})
    with pytest.raises(ValueError, match="both percentiles"):
        NormStats.from_dict({**old, "q01": record["q01"]})
    with pytest.raises(ValueError, match="smaller than q01"):
        NormStats.from_dict({**record, "q01": record["q99"], "q99": record["q01"]})


def test_data_config_names_its_modes():
    with pytest.raises(ValueError, match="proprio_normalization"):
        DataConfig(proprio_normalization="zscore")


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return shared_scene_dataset(tmp_path_factory)


def test_stage_dataset_reads_proprio_with_pooled_percentiles(root):
    ds = stage_dataset(scene_config(), [root], 1, data=DataConfig(proprio_normalization="quantile"))
    saved = ds.norm_stats["proprio"]
    assert saved["mode"] == "quantile"
    reader, episodes = open_dataset(root)
    raw = np.concatenate([np.asarray(ep.columns[reader.state_key], np.float64).reshape(ep.length, -1)
                          for ep in episodes])
    np.testing.assert_allclose(saved["q01"], np.quantile(raw, 0.01, axis=0))
    np.testing.assert_allclose(saved["q99"], np.quantile(raw, 0.99, axis=0))
    assert "mode" not in ds.norm_stats["action"]  # actions keep min/max (the DiT's targets stay in [-1, 1])
    by_key = {ep.index: ep for ep in episodes}
    demo = ds.demos[0]
    raw_demo = np.asarray(by_key[demo.index].columns[reader.state_key], np.float32).reshape(demo.length, -1)
    np.testing.assert_allclose(demo.proprio, NormStats.from_dict(saved).normalize(raw_demo), atol=1e-6)
    # a model's own statistics (here: this one's) are read back in their own mode, whatever DataConfig says
    again = stage_dataset(scene_config(), [root], 1, norm_stats=ds.norm_stats)
    assert again.norm_stats["proprio"] == saved
    np.testing.assert_allclose(again.demos[0].proprio, demo.proprio)
    # ... also when the run's own DataConfig asks for quantiles (a fine-tune, --init, of a quantile run)
    resumed = stage_dataset(scene_config(), [root], 1, data=DataConfig(proprio_normalization="quantile"),
                            norm_stats={**ds.norm_stats, "proprio": default_proprio(root)})
    assert "mode" not in resumed.norm_stats["proprio"]
    default = stage_dataset(scene_config(), [root], 1)
    assert default.norm_stats["proprio"].get("mode", "min_max") == "min_max"


def default_proprio(root) -> dict:
    """The min/max proprio statistics of the scene dataset (a model trained without the option)."""
    return stage_dataset(scene_config(), [root], 1).norm_stats["proprio"]


def test_policy_normalises_proprio_in_the_checkpoints_mode(root):
    from collabvla.model.collabvla import CollabVLA
    from collabvla.policy.policy import CollabPolicy

    ds = stage_dataset(scene_config(), [root], 1)
    x = np.random.default_rng(1).normal(size=(500, 4))
    stats = NormStats.from_samples(x, mode="quantile")
    model = CollabVLA(scene_config())
    model.norm_stats = {"action": ds.norm_stats["action"], "proprio": stats.to_dict()}
    policy = CollabPolicy(model, human=None)
    lo, hi = stats.bounds
    assert np.all(hi < stats.max)  # the percentiles, not the max, map to 1
    np.testing.assert_allclose(policy._normalise_proprio(np.asarray(hi, np.float32)), np.ones(4), atol=1e-5)
    np.testing.assert_allclose(policy._normalise_proprio(np.asarray(lo, np.float32)), -np.ones(4), atol=1e-5)
