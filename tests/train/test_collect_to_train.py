"""Slow end to end: ``collabvla collect`` demos -> stage 1 lowers its losses -> stage 2 -> a loadable model."""

from __future__ import annotations

import json

import pytest

from collabvla import CollabVLA
from collabvla.cli import main


@pytest.mark.slow
def test_collected_demos_train_through_both_stages(tmp_path):
    data = tmp_path / "demos"
    assert (
        main(["collect", "--task", "pick_item", "--variant", "basic", "--episodes", "2", "--out", str(data), "--quiet"])
        == 0
    )
    s1, s2 = tmp_path / "s1", tmp_path / "s2"
    common = ["--data", str(data), "--batch-size", "4", "--warmup-steps", "3", "--quiet"]
    assert main(["train", "--stage", "1", "--out", str(s1), "--steps", "30", "--lr", "1e-3", *common]) == 0
    rows = [json.loads(line) for line in (s1 / "metrics.jsonl").read_text().splitlines()]
    # Measured here: loss 7.33 -> 5.52, lang 6.26 -> 5.13, diff 1.06 -> 0.40 (first vs last 5 of 30 steps).
    for key, factor in (("loss", 0.9), ("lang", 0.95), ("diff", 0.7)):
        first = sum(r[key] for r in rows[:5]) / 5
        last = sum(r[key] for r in rows[-5:]) / 5
        assert last < factor * first, (key, first, last)
    assert main(["train", "--stage", "2", "--out", str(s2), "--init", str(s1 / "model"), "--steps", "3", *common]) == 0
    model = CollabVLA.from_pretrained(s2 / "model")
    assert model.stage == 2 and model.config.name == "tiny" and model.norm_stats is not None
