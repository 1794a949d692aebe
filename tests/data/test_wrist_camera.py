"""A second camera, the wrist's (``StepRecord.wrist_image``): written as ``observation.images.wrist`` next to the
main camera, read back by the reader and ``load_demos(wrist_camera=True)``; a dataset keeps its first episode's
cameras; without wrist frames nothing changes."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from collabvla.data import lerobot_layout as L
from collabvla.data.demos import load_demos
from collabvla.data.lerobot_io import LeRobotEpisodes, LeRobotWriter, WriterConfig
from collabvla.data.synthetic import make_record

FRONT, WRIST = "observation.images.front", "observation.images.wrist"


def _records(n: int = 2, wrist: bool = True) -> list:
    return [make_record(seed=i, length=6 + 2 * i, wrist_camera=wrist) for i in range(n)]


def _write(root: Path, records: list, image_format: str = "mp4") -> Path:
    writer = LeRobotWriter(root, WriterConfig(image_format=image_format))
    for r in records:
        writer.add_episode(r)
    return root


def test_layout_names_the_wrist_camera():
    assert L.WRIST_KEY == WRIST == L.camera_key(L.WRIST_CAMERA)
    with pytest.raises(ValueError, match="wrist camera"):
        WriterConfig(camera="wrist")


@pytest.mark.parametrize("image_format", ["mp4", "png"])
def test_two_camera_round_trip_through_reader_and_load_demos(tmp_path, image_format):
    records = _records()
    root = _write(tmp_path / "ds", records, image_format)
    ds = LeRobotEpisodes(root)
    assert ds.camera_keys == [FRONT, WRIST]
    info = json.loads((root / L.INFO_PATH).read_text())
    dtype = "video" if image_format == "mp4" else "image"
    assert info["features"][WRIST]["dtype"] == dtype and info["features"][WRIST]["shape"] == [32, 32, 3]
    for r, ep in zip(records, ds, strict=True):
        # lossless H.264 (libx264rgb, crf 0) and PNG both give the frames back bit for bit
        np.testing.assert_array_equal(ep.frames[FRONT], np.stack([s.image for s in r.steps]))
        np.testing.assert_array_equal(ep.frames[WRIST], np.stack([s.wrist_image for s in r.steps]))
    if image_format == "mp4":
        for i in range(len(records)):
            assert (root / f"videos/{WRIST}/chunk-000/file-{i:03d}.mp4").exists()
        row = pq.read_table(root / L.EPISODES_PATH.format(chunk_index=0, file_index=0)).to_pylist()[1]
        assert row[f"videos/{WRIST}/from_timestamp"] == 0.0 and row[f"videos/{WRIST}/to_timestamp"] == 0.8
    else:
        assert not (root / "videos").exists()
    stats = json.loads((root / L.STATS_PATH).read_text())
    wrist = np.concatenate([np.stack([s.wrist_image for s in r.steps]) for r in records]) / 255.0
    np.testing.assert_allclose(np.ravel(stats[WRIST]["mean"]), wrist.reshape(-1, 3).mean(0), rtol=1e-9)
    assert stats[WRIST]["count"] == [len(wrist)]

    demos, _ = load_demos([root], 32, 9, 7, wrist_camera=True)
    for r, demo in zip(records, demos, strict=True):
        np.testing.assert_array_equal(demo.frames, np.stack([s.image for s in r.steps]))  # still the main camera
        np.testing.assert_array_equal(demo.wrist_frames, np.stack([s.wrist_image for s in r.steps]))
    small, _ = load_demos([root], 16, 9, 7, wrist_camera=True)
    assert small[0].wrist_frames.shape == small[0].frames.shape == (6, 16, 16, 3)
    without, _ = load_demos([root], 32, 9, 7)
    assert without[0].wrist_frames is None and without[0].wrist_boxes is None
    np.testing.assert_array_equal(without[0].frames, demos[0].frames)


def test_the_wrist_boxes_round_trip_and_scale_with_the_frames(tmp_path):
    """``StepRecord.wrist_object_boxes`` are written to the sidecar as ``wrist_object_boxes``, read back per
    frame, and loaded into ``Demo.wrist_boxes`` at the loaded size; a dataset without them has none."""
    records = _records()
    root = _write(tmp_path / "ds", records, "png")
    for r, ep in zip(records, LeRobotEpisodes(root), strict=True):
        assert ep.wrist_object_boxes == [s.wrist_object_boxes for s in r.steps]
        assert ep.wrist_object_boxes != ep.object_boxes
    demo = load_demos([root], 32, 9, 7, wrist_camera=True)[0][0]
    assert demo.wrist_boxes == [s.wrist_object_boxes for s in records[0].steps]
    half = load_demos([root], 16, 9, 7, wrist_camera=True)[0][0]
    (x0, y0, x1, y1), = records[0].steps[0].wrist_object_boxes.values()
    assert half.wrist_boxes[0]["carrot"] == (x0 // 2, y0 // 2, -(-x1 // 2), -(-y1 // 2))
    plain = _write(tmp_path / "plain", _records(1, wrist=False), "png")
    assert LeRobotEpisodes(plain)[0].wrist_object_boxes is None
    assert "wrist_object_boxes" not in json.loads((plain / L.SCRIPT_PATH.format(episode_index=0)).read_text())


def test_main_camera_is_never_the_wrist(tmp_path):
    root = _write(tmp_path / "ds", _records(1), "png")
    # a dataset whose features list the wrist camera first still gives the front frames as Demo.frames
    info_path = root / L.INFO_PATH
    info = json.loads(info_path.read_text())
    features = info["features"]
    info["features"] = {WRIST: features.pop(WRIST), **features}
    info_path.write_text(json.dumps(info))
    demo = load_demos([root], 32, 9, 7)[0][0]
    np.testing.assert_array_equal(demo.frames, np.stack([s.image for s in _records(1)[0].steps]))
    # an explicit camera is still honoured
    wrist = load_demos([root], 32, 9, 7, camera=WRIST)[0][0]
    np.testing.assert_array_equal(wrist.frames, np.stack([s.wrist_image for s in _records(1)[0].steps]))


def test_default_dataset_has_no_wrist_camera(tmp_path):
    root = _write(tmp_path / "ds", _records(2, wrist=False))
    assert make_record().steps[0].wrist_image is None
    info = json.loads((root / L.INFO_PATH).read_text())
    assert list(info["features"]) == [
        *L.DEFAULT_FEATURES,
        L.STATE_KEY,
        L.ACTION_KEY,
        "plan",
        "subgoal_index",
        "ask",
        "question",
        "answer",
        FRONT,
    ]
    assert sorted(p.name for p in (root / "videos").iterdir()) == [FRONT]
    columns = pq.read_schema(root / L.EPISODES_PATH.format(chunk_index=0, file_index=0)).names
    assert not any("wrist" in c for c in columns)
    assert WRIST not in json.loads((root / L.STATS_PATH).read_text())
    assert LeRobotEpisodes(root).camera_keys == [FRONT]
    with pytest.raises(ValueError, match=rf"{re.escape(str(root))}.*'{WRIST}'"):
        load_demos([root], 32, 9, 7, wrist_camera=True)


@pytest.mark.parametrize("first_wrist", [True, False])
def test_writer_refuses_another_camera_set(tmp_path, first_wrist):
    root = tmp_path / "ds"
    writer = LeRobotWriter(root, WriterConfig(image_format="png"))
    writer.add_episode(make_record(seed=0, wrist_camera=first_wrist))
    other = make_record(seed=1, wrist_camera=not first_wrist)
    with pytest.raises(ValueError, match=r"EpisodeRecord\.steps\[\*\]\.wrist_image: .*another folder"):
        writer.add_episode(other)
    resumed = LeRobotWriter(root, WriterConfig(image_format="png"), resume=True)  # also after a resume
    with pytest.raises(ValueError, match=r"steps\[\*\]\.wrist_image"):
        resumed.add_episode(other)
    assert len(LeRobotEpisodes(root)) == 1  # nothing of the refused episodes was written


def test_writer_refuses_another_wrist_size_and_bad_wrist_frames(tmp_path):
    writer = LeRobotWriter(tmp_path / "ds")
    writer.add_episode(make_record(seed=0, wrist_camera=True))
    bigger = make_record(seed=1, wrist_camera=True)
    for s in bigger.steps:
        s.wrist_image = np.zeros((40, 40, 3), np.uint8)
    with pytest.raises(ValueError, match=r"steps\[\*\]\.wrist_image: shape \(40, 40, 3\) differs"):
        writer.add_episode(bigger)
    some = make_record(seed=2, wrist_camera=True)
    some.steps[3].wrist_image = None
    with pytest.raises(ValueError, match=r"steps\[3\]\.wrist_image: missing .*steps\[0\] has one"):
        writer.add_episode(some)
    late = make_record(seed=2)
    late.steps[2].wrist_image = np.zeros((32, 32, 3), np.uint8)
    with pytest.raises(ValueError, match=r"steps\[0\]\.wrist_image: missing .*steps\[2\] has one"):
        writer.add_episode(late)
    wrong = make_record(seed=3, wrist_camera=True)
    wrong.steps[4].wrist_image = wrong.steps[4].wrist_image.astype(np.float32)
    with pytest.raises(ValueError, match=r"steps\[4\]\.wrist_image: expected \(32, 32, 3\) uint8"):
        writer.add_episode(wrong)
    flat = make_record(seed=4, wrist_camera=True)
    for s in flat.steps:
        s.wrist_image = s.wrist_image[..., 0]
    with pytest.raises(ValueError, match=r"steps\[0\]\.wrist_image: expected \(H, W, 3\)"):
        writer.add_episode(flat)
    assert len(LeRobotEpisodes(tmp_path / "ds")) == 1


def test_resume_removes_an_uncommitted_wrist_video_and_keeps_committed_ones(tmp_path):
    root = _write(tmp_path / "ds", _records(2))
    orphan = root / f"videos/{WRIST}/chunk-000/file-002.mp4"  # a hard kill after the wrist video was placed
    shutil.copy(root / f"videos/{WRIST}/chunk-000/file-001.mp4", orphan)
    writer = LeRobotWriter(root, resume=True)
    assert writer.num_episodes == 2 and writer.camera_keys == [FRONT, WRIST] and not orphan.exists()
    assert (root / f"videos/{WRIST}/chunk-000/file-001.mp4").exists()
    writer.add_episode(make_record(seed=5, wrist_camera=True))
    ds = LeRobotEpisodes(root)
    assert len(ds) == 3 and ds[2].frames[WRIST].shape == (12, 32, 32, 3)


def test_resume_refuses_another_image_format_for_the_wrist(tmp_path):
    root = _write(tmp_path / "ds", _records(1), "png")
    info_path = root / L.INFO_PATH
    info = json.loads(info_path.read_text())
    info["features"][WRIST]["dtype"] = "video"  # as if the wrist were stored otherwise than the main camera
    info_path.write_text(json.dumps(info))
    with pytest.raises(ValueError, match=rf"field '{WRIST}': dataset stores frames as 'video'"):
        LeRobotWriter(root, WriterConfig(image_format="png"), resume=True)
