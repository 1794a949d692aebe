"""The calibrated ask threshold in a checkpoint and in the policy: stored, loaded, used, overridden."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from collabvla import CollabPolicy, CollabVLA, CollabVLAConfig, Observation
from collabvla.calibration import CALIBRATION_FILE, calibrate_ask_threshold, save_ask_calibration
from collabvla.errors import CheckpointError
from collabvla.model.collabvla import WEIGHTS_FILE
from collabvla.policy.config import PolicyConfig

P = 0.3125  # the ask head's score in these tests (exact in binary)


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return CollabVLA(CollabVLAConfig.preset("tiny", max_reflection_tokens=2))


@pytest.fixture(scope="module")
def checkpoint(model, tmp_path_factory):
    return model.save_pretrained(tmp_path_factory.mktemp("ckpt") / "model")


def _calibration_at(threshold: float):
    """A calibration whose threshold is ``threshold``: the smallest of 19 needing scores, ε = 0.05 (k = 1)."""
    cal = calibrate_ask_threshold(np.r_[threshold, np.linspace(0.9, 0.99, 18)], 0.05, source="test")
    assert cal.threshold == threshold
    return cal


def _asked(model, monkeypatch, config: PolicyConfig | None = None) -> bool:
    monkeypatch.setattr(model, "ask_probability", lambda pooled: P)
    fast = dataclasses.replace(config or PolicyConfig(), diffusion_steps=1)  # the actions do not matter here
    policy = CollabPolicy(model, human=None, config=fast)
    policy.reset("pick up the red cube")
    s = model.config.image_size
    res = policy.step(Observation(image=np.zeros((s, s, 3), np.uint8), proprio=np.zeros(8, np.float32)))
    assert res.ask_probability == P
    return res.asked


def test_a_checkpoint_without_a_calibration_asks_at_the_config_threshold(model, checkpoint):
    loaded = CollabVLA.from_pretrained(checkpoint)
    assert loaded.ask_calibration is None
    policy = CollabPolicy(loaded)
    assert (policy.ask_threshold, policy.ask_threshold_source) == (loaded.config.ask_threshold, "config")


def test_the_calibration_round_trips_through_the_checkpoint(model, checkpoint):
    cal = _calibration_at(0.4)
    path = save_ask_calibration(checkpoint, cal, checkpoint / WEIGHTS_FILE)
    try:
        assert path == checkpoint / CALIBRATION_FILE
        loaded = CollabVLA.from_pretrained(checkpoint)
        assert loaded.ask_calibration.threshold == 0.4 and loaded.ask_calibration.n == 19
        assert loaded.ask_calibration.weights_sha256 is not None
        assert loaded.ask_calibration == dataclasses.replace(cal, weights_sha256=loaded.ask_calibration.weights_sha256)
        policy = CollabPolicy(loaded)
        assert (policy.ask_threshold, policy.ask_threshold_source) == (0.4, "calibrated")
        assert CollabPolicy(loaded, config=PolicyConfig(ask_threshold=0.7)).ask_threshold == 0.7
        stored = json.loads(path.read_text())
        assert stored["epsilon"] == 0.05 and stored["n"] == 19 and "guarantee" in stored
    finally:
        path.unlink()


def test_a_calibration_of_other_weights_or_an_unreadable_one_is_refused(checkpoint):
    path = save_ask_calibration(checkpoint, _calibration_at(0.4), checkpoint / WEIGHTS_FILE)
    try:
        path.write_text(json.dumps(json.loads(path.read_text()) | {"weights_sha256": "0" * 64}))
        with pytest.raises(CheckpointError, match="other weights"):
            CollabVLA.from_pretrained(checkpoint)
        path.write_text("{not json")
        with pytest.raises(CheckpointError, match=CALIBRATION_FILE):
            CollabVLA.from_pretrained(checkpoint)
    finally:
        path.unlink()


def test_saving_again_drops_the_calibration(model, checkpoint, tmp_path):
    model.ask_calibration = _calibration_at(0.4)
    try:
        folder = model.save_pretrained(tmp_path / "again")
        assert not (folder / CALIBRATION_FILE).exists()
        assert CollabVLA.from_pretrained(folder).ask_calibration is None
    finally:
        model.ask_calibration = None


def test_the_policy_asks_exactly_when_the_score_reaches_the_calibrated_threshold(model, monkeypatch):
    try:
        model.ask_calibration = _calibration_at(P)
        assert _asked(model, monkeypatch)  # score == threshold: asks
        model.ask_calibration = _calibration_at(float(np.nextafter(P, 1.0)))
        assert not _asked(model, monkeypatch)  # the next float up: does not
        model.ask_calibration = _calibration_at(float(np.nextafter(P, 0.0)))
        assert _asked(model, monkeypatch)
    finally:
        model.ask_calibration = None


def test_an_explicit_threshold_wins_over_the_calibrated_one(model, monkeypatch):
    try:
        model.ask_calibration = _calibration_at(P)
        assert not _asked(model, monkeypatch, PolicyConfig(ask_threshold=float(np.nextafter(P, 1.0))))
        model.ask_calibration = _calibration_at(0.5)
        assert _asked(model, monkeypatch, PolicyConfig(ask_threshold=P))
        assert not _asked(model, monkeypatch)  # the calibrated 0.5 alone: no
    finally:
        model.ask_calibration = None


def test_no_ask_models_never_ask_whatever_the_threshold(monkeypatch):
    torch.manual_seed(0)
    no_ask = CollabVLA(CollabVLAConfig.preset("tiny", max_reflection_tokens=2).with_ablation("no_ask"))
    no_ask.ask_calibration = _calibration_at(0.1)
    assert not _asked(no_ask, monkeypatch, PolicyConfig(ask_threshold=0.0))


def test_policy_config_refuses_a_threshold_outside_the_unit_interval():
    with pytest.raises(ValueError, match="ask_threshold"):
        PolicyConfig(ask_threshold=1.5)



def test_a_stage1_checkpoint_asks_only_when_given_a_threshold(monkeypatch, tmp_path):
    """Stage 1 does not train L_ask (eq. 8): its untrained head asked at almost every step, so what stage 1 writes
    does not ask by default; an explicit threshold still makes it ask; stage 2's checkpoints and models built in
    code (ask_head_trained None) ask at their threshold."""
    from collabvla.train.stages import fresh_model

    config = CollabVLAConfig.preset("tiny", max_reflection_tokens=2, ask_threshold=P)
    for stage, asks_by_default in ((1, False), (2, True)):
        model = fresh_model(config, stage)
        loaded = CollabVLA.from_pretrained(model.save_pretrained(tmp_path / f"stage{stage}"))
        assert loaded.ask_head_trained is (stage == 2)
        assert CollabPolicy(loaded).asks is asks_by_default
        assert _asked(loaded, monkeypatch) is asks_by_default
        assert _asked(loaded, monkeypatch, PolicyConfig(ask_threshold=P))
    built = CollabVLA(config)
    assert built.ask_head_trained is None and CollabPolicy(built).asks
