"""``DataConfig.keypoint_scenes`` / ``keypoint_scene_frames``: frames of new scenes that train the conv reader's
L_kp alone (``data.scene_frames``), from the file to the loss."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from collabvla.data.mixture import DataConfig, stage_dataset
from collabvla.data.scene_frames import load_scene_frames
from collabvla.model.collabvla import CollabVLA
from collabvla.model.observation_encoder import keypoint_loss
from tests.conftest import conv_config
from tests.data.scenes import scene_config, shared_scene_dataset


def write_scenes(path, n: int = 6, size: int = 32, seed: int = 0):
    """``n`` frames, each black but for one white pixel at the item's centre (the item's label) and a target out of
    view; the instruction names the frame."""
    rng = np.random.default_rng(seed)
    images = np.zeros((n, size, size, 3), np.uint8)
    item = np.zeros((n, 3), np.float32)
    for i in range(n):
        x, y = rng.integers(6, size - 6, 2)
        images[i, y, x] = 255
        item[i] = [(2 * x + 1) / size - 1, (2 * y + 1) / size - 1, 1.0]  # the pixel's centre, as a 1-px box's
    np.savez(path, images=images, item=item, target=np.zeros((n, 3), np.float32),
             instruction=np.array([f"pick up thing {i}" for i in range(n)]))
    return path


def test_draw_moves_each_label_with_its_shifted_image(tmp_path):
    frames = load_scene_frames([write_scenes(tmp_path / "s.npz")], 32)
    assert len(frames) == 6 and frames.targets.shape == (6, 2, 3)
    torch.manual_seed(0)
    images, targets, goals = frames.draw(40, max_shift=3)
    assert images.shape == (40, 32, 32, 3) and targets.shape == (40, 2, 3) and goals.shape == (40,)
    moved = 0
    for image, target in zip(images, targets, strict=True):
        y, x = np.argwhere(image[..., 0] == 255)[0]
        np.testing.assert_allclose(target[0, :2], [(2 * x + 1) / 32 - 1, (2 * y + 1) / 32 - 1], atol=1e-6)
        np.testing.assert_array_equal(target[1], 0.0)  # an invisible row stays zero
        moved += not any(np.allclose(target[0], row) for row in frames.targets[:, 0])
    assert moved > 20  # most draws were shifted
    assert all(g.startswith("pick up thing") for g in goals)


def test_bad_files_are_named(tmp_path):
    with pytest.raises(ValueError, match="no such scene-frames file"):
        load_scene_frames([tmp_path / "none.npz"], 32)
    np.savez(tmp_path / "bad.npz", images=np.zeros((2, 32, 32, 3), np.uint8))
    with pytest.raises(ValueError, match=r"bad.npz: not a scene-frames file, missing \['item'"):
        load_scene_frames([tmp_path / "bad.npz"], 32)
    with pytest.raises(ValueError, match="image_size"):
        load_scene_frames([write_scenes(tmp_path / "s.npz")], 64)
    with pytest.raises(ValueError, match="needs keypoint_scenes"):
        DataConfig(keypoint_scene_frames=2)


def test_stage1_samples_carry_scene_frames_only_beside_action_frames(tmp_path, tmp_path_factory):
    root = shared_scene_dataset(tmp_path_factory)
    scenes = str(write_scenes(tmp_path / "s.npz"))
    cfg = conv_config(scene_config())
    data = DataConfig(action_frames=2, keypoint_scenes=(scenes,), keypoint_scene_frames=3)
    ds = stage_dataset(cfg, [root], 1, data=data)
    sample = ds[0]
    assert sample.keypoint_frames[0].shape == (3, 32, 32, 3) and sample.keypoint_frames[1].shape == (3, 2, 3)
    model = CollabVLA(cfg)
    batch = model.processor.collate([sample, ds[1]])
    assert batch["scene_pixels"].shape == (6, 3, 32, 32) and batch["scene_keypoints"].shape == (6, 2, 3)
    no_frames = dataclasses.replace(data, action_frames=0)
    assert stage_dataset(cfg, [root], 1, data=no_frames)[0].keypoint_frames is None
    assert stage_dataset(cfg, [root], 1, data=data, split="heldout")[0].keypoint_frames is None
    assert stage_dataset(cfg, [root], 2, data=data)[0].keypoint_frames is None


def test_scene_frames_join_l_kp_and_reach_only_the_reader(tmp_path, tmp_path_factory):
    """L_kp with scene frames is one mean over the extra frames' and the scene frames' visible rows; the scene
    frames' gradient reaches the reader's trunk and its goal reader, nothing else."""
    root = shared_scene_dataset(tmp_path_factory)
    base = conv_config(scene_config())
    cfg = dataclasses.replace(
        base, loss=dataclasses.replace(base.loss, keypoints=2.0),
        action_expert=dataclasses.replace(base.action_expert, goal_reader=True))
    data = DataConfig(action_frames=2, keypoint_scenes=(str(write_scenes(tmp_path / "s.npz")),),
                      keypoint_scene_frames=3)
    ds = stage_dataset(cfg, [root], 1, data=data)
    torch.manual_seed(0)
    model = CollabVLA(cfg).eval()
    model.set_stage(1)
    model.action_expert.keypoints.goal_film.weight.data.normal_(std=0.5)  # the goal code moves the keypoints
    batch = model.processor.collate([ds[0], ds[1]])
    out = model(batch)
    frame_points = model.action_expert.locate(batch["frame_pixels"], model._batch_goal(batch, "frame_goal"))
    scene_points = model.action_expert.locate(batch["scene_pixels"], model._batch_goal(batch, "scene_goal"))
    expected = keypoint_loss(torch.cat([frame_points, scene_points]),
                             torch.cat([batch["frame_keypoints"], batch["scene_keypoints"]]))
    torch.testing.assert_close(out["keypoints"], expected)
    without = {k: v for k, v in batch.items() if not k.startswith("scene_")}
    assert not torch.allclose(model(without)["keypoints"], expected)
    model.zero_grad()
    keypoint_loss(scene_points, batch["scene_keypoints"]).backward()
    touched = {n for n, p in model.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
    assert any(n.startswith("action_expert.keypoints.trunk.") for n in touched)
    assert any(n.startswith("action_expert.goal_encoder.") for n in touched)
    assert all(n.startswith(("action_expert.keypoints.", "action_expert.goal_encoder.")) for n in touched)


def test_train_refuses_scene_frames_without_l_kp(capsys, tmp_path, tmp_path_factory):
    from collabvla.cli import main

    root = shared_scene_dataset(tmp_path_factory)
    scenes = str(write_scenes(tmp_path / "s.npz"))
    args = ["train", "--stage", "1", "--data", str(root), "--out", str(tmp_path / "o"), "--steps", "2",
            "--set", f"data.keypoint_scenes={scenes}", "--set", "data.keypoint_scene_frames=2"]
    assert main(args) == 2
    assert "set model.loss.keypoints > 0 and data.action_frames > 0" in capsys.readouterr().err
