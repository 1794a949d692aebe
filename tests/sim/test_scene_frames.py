"""``collabvla scene-frames`` (``sim.scene_frames``): new scenes with the arm driven around the subgoal's item, each
frame labelled from simulator state; the file stage 1 reads through ``DataConfig.keypoint_scenes``."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

import collabvla.sim.random_start as rs
import collabvla.sim.scene_frames as sf
from collabvla.cli import main
from collabvla.data.scene_frames import load_scene_frames


class _Base:
    """What ``reach_point`` and ``drive`` read of an env: the tool centre point, the objects and their boxes."""

    image_size = 64

    def __init__(self, boxes):
        self.tcp = np.zeros(3)
        self.boxes = boxes

    def tcp_position(self):
        return self.tcp.copy()

    def object_position(self, name):
        return np.array([0.1, -0.2, 0.02])

    def object_top_z(self, name):
        return 0.04

    def object_boxes(self):
        return dict(self.boxes)


class _Env:
    """Moves the tool centre point by 0.1 m per unit action, as ``pd_ee_delta_pos``; records the actions."""

    action_space = SimpleNamespace(shape=(4,))

    def __init__(self, base):
        self.unwrapped, self.actions = base, []

    def step(self, action):
        self.actions.append(action.copy())
        self.unwrapped.tcp += action[:3] * rs.ACTION_SCALE
        return {"image": np.full((64, 64, 3), len(self.actions), np.uint8)}, 0.0, False, False, {}


def test_reach_points_lie_beside_and_above_the_item():
    base, rng = _Base({}), np.random.default_rng(0)
    points = np.stack([sf.reach_point(base, "item", rng) for _ in range(500)])
    beside = np.linalg.norm(points[:, :2] - [0.1, -0.2], axis=1)
    assert beside.min() >= 0.015 and beside.max() <= 0.10
    above = points[:, 2] - 0.04
    assert above.min() >= 0.01 and above.max() <= 0.12
    assert beside.std() > 0.02 and above.std() > 0.02  # spread over the ranges, not one point


def test_drive_caps_the_speed_and_labels_the_frames_after_its_first_step():
    boxes = {"carrot": (10, 20, 30, 40), "plate": (40, 40, 60, 60), "spoon": (0, 0, 8, 8)}
    env = _Env(_Base(boxes))
    subgoal = SimpleNamespace(object="carrot", target="plate")
    rows = sf.drive(env, subgoal, np.array([0.3, 0.0, 0.0]), -1.0, 6, record=True)
    steps = np.stack(env.actions)
    assert len(steps) == 6 and np.allclose(np.linalg.norm(steps[:, :3], axis=1) * rs.ACTION_SCALE, rs.MAX_SPEED)
    assert (steps[:, 3] == -1.0).all()
    assert len(rows) == 5 and rows[0]["image"][0, 0, 0] == 2  # the frame after the second step comes first
    assert rows[0]["item"] == [40 / 64 - 1, 60 / 64 - 1, 1.0]  # the box (10, 20, 30, 40)'s centre
    assert rows[0]["target"] == [100 / 64 - 1, 100 / 64 - 1, 1.0]
    others = np.array(rows[0]["others"])
    assert others.shape == (sf.MAX_OTHERS, 3) and others[0, 2] == 1.0 and not others[1:].any()


def test_drive_skips_frames_whose_item_has_no_box_and_an_approach_stops_near():
    env = _Env(_Base({"plate": (40, 40, 60, 60)}))
    subgoal = SimpleNamespace(object="carrot", target="plate")
    assert sf.drive(env, subgoal, np.array([0.1, 0.0, 0.0]), 1.0, 6, record=True) == []
    env = _Env(_Base({"carrot": (10, 20, 30, 40)}))
    assert sf.drive(env, subgoal, np.array([0.065, 0.0, 0.0]), 1.0, 15, record=False) == []
    assert len(env.actions) == 2  # 3 + 3 cm, then within 2 cm of the point: it stops
    assert np.linalg.norm(env.unwrapped.tcp - [0.065, 0, 0]) < 0.02


def test_config_refuses_unknown_families_and_empty_work():
    with pytest.raises(ValueError, match="tasks"):
        sf.SceneFramesConfig(("pick_everything",), 3)
    with pytest.raises(ValueError, match="scenes"):
        sf.SceneFramesConfig(("pick_item",), 0)


def test_cli_refuses_the_drawer_and_a_file_that_is_not_npz(tmp_path, capsys):
    assert main(["scene-frames", "--task", "open_close_drawer", "--scenes", "2", "--out", str(tmp_path / "a.npz")]) == 2
    assert "open_close_drawer has no item" in capsys.readouterr().err
    assert main(["scene-frames", "--task", "pick_item", "--scenes", "2", "--out", str(tmp_path / "a.json")]) == 2
    assert "expected a .npz file" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_rendered_scenes_are_labelled_and_the_same_however_they_are_split(tmp_path, monkeypatch):
    config = sf.SceneFramesConfig(("put_carrot_on_plate",), 2, seed=70_000, image_size=32)
    arrays = sf.scene_frames(config)
    n = len(arrays["images"])
    assert arrays["images"].shape == (n, 32, 32, 3) and arrays["images"].dtype == np.uint8
    assert n > 0 and set(arrays["family"]) == {"put_carrot_on_plate"}
    visible = arrays["item"][:, 2] == 1
    assert visible.all() and (np.abs(arrays["item"][:, :2]) <= 1).all()
    assert 1 <= len(set(arrays["instruction"])) <= 2  # one per scene used (an ambiguous one is skipped)
    assert n % (sf.REACHES * (sf.REACH_STEPS - 1)) == 0 or not visible.all()  # 15 frames per scene with its item
    assert len({image.tobytes() for image in arrays["images"]}) > n // 2  # the arm moves from frame to frame
    monkeypatch.setattr(sf, "SCENES_PER_JOB", 1)
    again = sf.scene_frames(config)
    for key in arrays:
        np.testing.assert_array_equal(arrays[key], again[key])
    path = tmp_path / "scenes.npz"
    sf.save_scene_frames(path, arrays)
    frames = load_scene_frames([path], 32)
    assert len(frames) == n and list(path.parent.iterdir()) == [path]
    np.testing.assert_allclose(frames.targets[:, 0], arrays["item"])
