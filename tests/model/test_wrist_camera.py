"""A reader of a wrist camera's frame (``ActionExpertConfig.wrist_camera``): batches, the model, the policy."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from collabvla.config import CollabVLAConfig, ConfigError
from collabvla.errors import InputError
from collabvla.model.collabvla import CollabVLA
from collabvla.policy.policy import CollabPolicy
from collabvla.policy.types import Observation
from tests.conftest import conv_config, make_sample, random_action_frames, stage1_model


def wrist_config(first_frame: bool = False) -> CollabVLAConfig:
    cfg = conv_config(CollabVLAConfig.preset("tiny"))
    return dataclasses.replace(cfg, action_expert=dataclasses.replace(cfg.action_expert, goal_reader=True,
                                                                      first_frame=first_frame, wrist_camera=True))


@pytest.fixture(scope="module")
def model() -> CollabVLA:
    return stage1_model(wrist_config())


def frames_with_wrists(rng: np.random.Generator, config: CollabVLAConfig, m: int) -> tuple[np.ndarray | None, ...]:
    images, proprio, chunks = random_action_frames(rng, config, m)
    wrists = rng.integers(0, 256, images.shape, dtype=np.uint8)
    firsts = images if config.action_expert.first_frame else None
    return (images, proprio, chunks, np.zeros((m, 2, 3), np.float32), np.array(["pick up the cube"] * m, object),
            firsts, wrists)


def wrist_sample(rng: np.random.Generator, config: CollabVLAConfig, frames: int = 2):
    s = make_sample(rng, config)
    s.wrist_image = rng.integers(0, 256, s.image.shape, dtype=np.uint8)
    s.action_frames = frames_with_wrists(rng, config, frames)
    return s


def test_the_wrist_camera_needs_the_conv_memory():
    with pytest.raises(ConfigError, match="wrist_camera"):
        dataclasses.replace(CollabVLAConfig.preset("tiny").action_expert, wrist_camera=True)


def test_batches_carry_the_wrist_frames(model):
    rng = np.random.default_rng(0)
    sample, plain = wrist_sample(rng, model.config, 3), make_sample(rng, model.config)
    plain.action_frames = frames_with_wrists(rng, model.config, 3)
    batch = model.processor.collate([sample, plain])
    p = model.processor.pixels
    torch.testing.assert_close(batch["wrist_pixels"][0], p([sample.wrist_image])[0])
    assert batch["wrist_pixels"][1].eq(p([np.zeros_like(plain.image)])[0]).all()  # none given: a black frame
    assert batch["frame_wrist_pixels"].shape == batch["frame_pixels"].shape == (6, 3, 64, 64)
    assert "frame_first_pixels" not in batch
    bad = make_sample(rng, model.config)
    bad.wrist_image = np.zeros((64, 64), np.uint8)
    with pytest.raises(InputError, match="wrist_image"):
        model.processor.collate([bad])


def test_the_wrist_reader_trains_and_conditions_the_actions(model):
    rng = np.random.default_rng(1)
    batch = model.processor.collate([wrist_sample(rng, model.config) for _ in range(2)])
    assert model.action_expert.pixel_channels == 6
    for frames_only in (False, True):  # the VLM rows and the extra frames both read the wrist frame
        model.zero_grad()
        model(batch, frames_only=frames_only)["loss"].backward()
        assert model.action_expert.wrist_code.grad.abs().sum() > 0
        assert model.action_expert.wrist_keypoints.trunk[0].weight.grad.abs().sum() > 0
    for key in ("wrist_pixels", "frame_wrist_pixels"):
        with pytest.raises(InputError, match="wrist_image"):
            model({k: v for k, v in batch.items() if k != key})

    sample = wrist_sample(rng, model.config)
    chunks = []
    for _ in range(2):
        sample.wrist_image = rng.integers(0, 256, sample.image.shape, dtype=np.uint8)
        chunks.append(model.predict_step(sample, generator=torch.Generator().manual_seed(0)).actions)
    assert (chunks[0] - chunks[1]).abs().max() > 1e-4
    sample.wrist_image = None
    with pytest.raises(InputError, match="wrist_image"):
        model.predict_step(sample)


def test_the_wrist_frame_comes_after_the_first_frame():
    model = stage1_model(wrist_config(first_frame=True))
    assert model.action_expert.pixel_channels == 9
    rng = np.random.default_rng(3)
    batch = model.processor.collate([wrist_sample(rng, model.config)])
    assert {"first_pixels", "wrist_pixels", "frame_first_pixels", "frame_wrist_pixels"} <= set(batch)
    c = model.config.action_expert.conv_keypoints
    pixels = model.observation_input(batch["pixel_values"][1:2], None, batch["first_pixels"], batch["wrist_pixels"])
    points = model.action_expert.locate(pixels, model._batch_goal(batch, "goal"))
    assert points.shape == (1, 3 * c, 2)
    wrist = model.action_expert.wrist_keypoints.locate(batch["wrist_pixels"], model._batch_goal(batch, "goal"))
    torch.testing.assert_close(points[:, 2 * c:], wrist)  # the wrist's keypoints last, from its own reader
    model(batch)["loss"].backward()


def test_the_policy_needs_and_reads_the_wrist_frame(model):
    policy = CollabPolicy(model, human=None)
    rng = np.random.default_rng(2)
    image = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
    proprio = np.zeros(model.config.proprio_dim, np.float32)
    policy.reset("pick up the red cube")
    with pytest.raises(ValueError, match="wrist_image"):
        policy.step(Observation(image=image, proprio=proprio))
    with pytest.raises(ValueError, match="wrist_image"):
        policy.step(Observation(image=image, proprio=proprio, wrist_image=image[..., 0]))
    torch.manual_seed(0)
    a = policy.step(Observation(image=image, proprio=proprio, wrist_image=image)).actions
    policy.reset("pick up the red cube")
    torch.manual_seed(0)
    b = policy.step(Observation(image=image, proprio=proprio, wrist_image=255 - image)).actions
    assert np.abs(a - b).max() > 1e-4


def test_stage_one_samples_carry_the_wrist_frames_of_their_step(tmp_path):
    from collabvla.data.data_config import DataConfig
    from collabvla.data.lerobot_io import LeRobotWriter
    from collabvla.data.mixture import build_dataset
    from collabvla.data.synthetic import make_record

    writer = LeRobotWriter(tmp_path / "wrist")
    for i in range(2):
        writer.add_episode(make_record(seed=i, length=8, image_size=64, proprio_dim=8, action_dim=4,
                                       wrist_camera=True))
    config = wrist_config()
    ds = build_dataset(config, [tmp_path / "wrist"], 1, data=DataConfig(action_frames=3))
    for sample in (ds[0], ds[len(ds) - 1]):
        assert sample.wrist_image.shape == sample.image.shape
        images, firsts, wrists = (sample.action_frames.images, sample.action_frames.firsts,
                                  sample.action_frames.wrists)
        assert firsts is None and wrists.shape == images.shape
    demo = ds.demos[ds.recipes[0].demo]
    assert np.array_equal(ds[0].wrist_image, demo.wrist_frames[ds.recipes[0].t])  # no image shift by default
    assert not np.array_equal(demo.wrist_frames, demo.frames)
    writer = LeRobotWriter(tmp_path / "plain")
    writer.add_episode(make_record(seed=5, length=8, image_size=64, proprio_dim=8, action_dim=4))
    with pytest.raises(ValueError, match="observation.images.wrist"):
        build_dataset(config, [tmp_path / "plain"], 1)


def wrist_kp_config(weight: float = 2.0) -> CollabVLAConfig:
    cfg = wrist_config()
    return dataclasses.replace(cfg, loss=dataclasses.replace(cfg.loss, wrist_keypoints=weight))


def test_the_wrist_keypoint_loss_needs_the_wrist_camera():
    cfg = conv_config(CollabVLAConfig.preset("tiny"))
    with pytest.raises(ConfigError, match="wrist_keypoints.*wrist_camera"):
        dataclasses.replace(cfg, loss=dataclasses.replace(cfg.loss, wrist_keypoints=1.0))


def test_the_wrist_keypoint_loss_labels_the_wrist_reader_alone():
    """LossWeights.wrist_keypoints: L_kp of the wrist reader's keypoints 0 and 1 on the extra frames' wrist frames
    against ``frame_wrist_keypoints`` (visible rows only), added to the total with its weight; its gradient
    reaches the wrist reader and nothing else; 0 with weight 0; a batch without the targets is refused."""
    from collabvla.model.observation_encoder import keypoint_loss
    from collabvla.model.processor import ActionFrames

    model = stage1_model(wrist_kp_config())
    rng = np.random.default_rng(4)
    targets = np.zeros((2, 2, 3), np.float32)
    targets[:, 0] = [0.25, 0.5, 1.0]  # the item in view, the target not
    samples = [wrist_sample(rng, model.config) for _ in range(2)]
    for s in samples:
        s.action_frames = ActionFrames(*s.action_frames, wrist_keypoints=targets)
    batch = model.processor.collate(samples)
    assert batch["frame_wrist_keypoints"].shape == (4, 2, 3)
    wrist = model.action_expert.wrist_keypoints.locate(batch["frame_wrist_pixels"],
                                                       model._batch_goal(batch, "frame_goal"))
    expected = ((wrist[:, 0] - torch.tensor([0.25, 0.5])) ** 2).sum(-1).mean()
    torch.testing.assert_close(keypoint_loss(wrist, batch["frame_wrist_keypoints"]), expected)
    model.eval()  # no dropout: the same noise for the same generator state
    for frames_only in (False, True):
        out = model(batch, generator=torch.Generator().manual_seed(1), frames_only=frames_only)
        torch.testing.assert_close(out["wrist_keypoints"], expected.detach())
        w = model.config.loss
        torch.testing.assert_close(out["loss"], w.lang * out["lang"] + w.act * (out["diff"] + out["frames"])
                                   + w.keypoints * out["keypoints"] + 2.0 * expected.detach())
    model.zero_grad()
    out["wrist_keypoints"].backward()
    touched = {n for n, p in model.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
    assert touched and all(n.startswith("action_expert.wrist_keypoints.") for n in touched)
    assert any(n.startswith("action_expert.wrist_keypoints.trunk.") for n in touched)
    del batch["frame_wrist_keypoints"]
    with pytest.raises(InputError, match="frame_wrist_keypoints"):
        model(batch)
    off = stage1_model(wrist_config())
    assert float(off(model.processor.collate(samples))["wrist_keypoints"]) == 0.0


def test_extra_frames_carry_the_wrist_keypoint_targets_of_their_own_shift(tmp_path, monkeypatch):
    """With the wrist camera each extra frame also carries the subgoal's object and target in its wrist frame
    (``subgoal_keypoints(wrist=True)``, from ``Demo.wrist_boxes``), moved by the wrist frame's own shift."""
    from collabvla.data import augment
    from collabvla.data.data_config import DataConfig
    from collabvla.data.keypoint_targets import subgoal_keypoints
    from collabvla.data.lerobot_io import LeRobotWriter
    from collabvla.data.mixture import build_dataset
    from collabvla.data.synthetic import make_record

    writer = LeRobotWriter(tmp_path / "wrist")
    writer.add_episode(make_record(seed=0, length=8, image_size=64, proprio_dim=8, action_dim=4, wrist_camera=True))
    ds = build_dataset(wrist_kp_config(), [tmp_path / "wrist"], 1, data=DataConfig(action_frames=4, image_shift=2))
    subgoals = [{"text": "pick up the carrot", "object": "carrot"},
                {"text": "put it on the blue plate", "object": "carrot", "target": "plate_blue"}]
    demo = ds.demos[0] = dataclasses.replace(ds.demos[0], script={**ds.demos[0].script, "subgoals": subgoals})
    shifts = iter([(0, 1), (2, 4)] * 4)  # the front frame's shift, then the wrist frame's
    monkeypatch.setattr(augment, "draw_shift", lambda max_shift: next(shifts))
    frames = ds.extra_frames()
    assert frames.wrist_keypoints.shape == (4, 2, 3) and frames.wrist_keypoints[:, 0, 2].all()
    assert not frames.wrist_keypoints[:, 1, 2].any()  # the plate is never in the synthetic wrist frames
    for state, rows, front in zip(frames.proprio, frames.wrist_keypoints, frames.keypoints, strict=True):
        t = next(t for t in range(demo.length) if np.array_equal(demo.proprio[t], state))
        np.testing.assert_allclose(rows, subgoal_keypoints(demo, t, (0, -2), wrist=True))
        np.testing.assert_allclose(front, subgoal_keypoints(demo, t, (2, 1)))
        assert not np.allclose(rows, front)


def test_the_wrist_pool_reads_the_wrist_frame_smaller():
    """action_expert.wrist_pool=2: the wrist reader's keypoints are those of the frame average-pooled 2x (the
    policy camera's reader reads its frame whole); it needs the wrist camera and a positive int."""
    cfg = wrist_config()
    pooled = stage1_model(dataclasses.replace(cfg, action_expert=dataclasses.replace(cfg.action_expert,
                                                                                     wrist_pool=2)))
    rng = np.random.default_rng(5)
    batch = pooled.processor.collate([wrist_sample(rng, pooled.config)])
    goal = pooled._batch_goal(batch, "goal")
    pixels = pooled.observation_input(batch["pixel_values"][1:2], None, None, batch["wrist_pixels"])
    points = pooled.action_expert.locate(pixels, goal)
    c, wrist = pooled.config.action_expert.conv_keypoints, batch["wrist_pixels"]
    expected = pooled.action_expert.wrist_keypoints.locate(torch.nn.functional.avg_pool2d(wrist, 2), goal)
    torch.testing.assert_close(points[:, c:], expected)
    torch.testing.assert_close(pooled.action_expert.locate_wrist(wrist, goal), expected)
    assert not torch.allclose(points[:, c:], pooled.action_expert.wrist_keypoints.locate(wrist, goal))
    torch.testing.assert_close(points[:, :c], pooled.action_expert.keypoints.locate(batch["pixel_values"][1:2], goal))
    pooled(batch)["loss"].backward()
    for bad, match in (({"wrist_pool": 0}, "wrist_pool: must be an int >= 1"),
                       ({"wrist_pool": 2, "wrist_camera": False}, "wrist_pool: pools the wrist camera")):
        with pytest.raises(ConfigError, match=match):
            dataclasses.replace(cfg.action_expert, **bad)
