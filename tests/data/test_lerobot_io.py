"""LeRobot v3 writer/reader: round trips, statistics, crash safety, and each bad-dataset error."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from collabvla.data import lerobot_writer
from collabvla.data.lerobot_io import DatasetError, LeRobotEpisodes, LeRobotWriter, NormStats, WriterConfig
from collabvla.data.synthetic import make_record

CAM = "observation.images.front"


def _records(n: int = 3) -> list:
    return [make_record(seed=i, length=8 + 2 * i, instruction=f"task {i % 2}") for i in range(n)]


def _write(root: Path, records: list, image_format: str = "mp4") -> Path:
    writer = LeRobotWriter(root, WriterConfig(image_format=image_format))
    for r in records:
        writer.add_episode(r)
    return root


@pytest.fixture(scope="module")
def mp4_dataset(tmp_path_factory) -> tuple[Path, list]:
    records = _records()
    return _write(tmp_path_factory.mktemp("mp4") / "ds", records), records


def _copy(dataset: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "copy"
    shutil.copytree(dataset, dst)
    return dst


@pytest.mark.parametrize("image_format", ["mp4", "png"])
def test_round_trip(tmp_path, image_format):
    records = _records()
    root = _write(tmp_path / "ds", records, image_format)
    ds = LeRobotEpisodes(root)
    assert len(ds) == 3 and ds.num_frames == sum(len(r.steps) for r in records)
    assert ds.camera_keys == [CAM] and ds.tasks == ["task 0", "task 1"]
    for r, ep in zip(records, ds, strict=True):
        assert ep.task == r.instruction and ep.length == len(r.steps)
        # libx264rgb at crf 0 is lossless: frames come back bit for bit, as PNG does
        np.testing.assert_array_equal(ep.frames[CAM], np.stack([s.image for s in r.steps]))
        np.testing.assert_array_equal(ep.columns["action"], np.stack([s.action for s in r.steps]))
        np.testing.assert_array_equal(ep.columns["observation.state"], np.stack([s.proprio for s in r.steps]))
        assert ep.columns["plan"].tolist() == [s.plan for s in r.steps]
        assert ep.columns["subgoal_index"].tolist() == [s.subgoal_index for s in r.steps]
        assert ep.columns["ask"].tolist() == [s.ask for s in r.steps]
        assert ep.columns["question"].tolist() == [s.question or "" for s in r.steps]
        assert ep.columns["answer"].tolist() == [s.answer or "" for s in r.steps]
        assert ep.script == r.script
        assert ep.object_boxes == [s.object_boxes for s in r.steps]
        assert ep.meta["collabvla/family"] == r.task and ep.meta["collabvla/seed"] == r.seed
        frame = ep.frame(3)
        assert frame[CAM].shape == (32, 32, 3) and frame["frame_index"] == 3
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_episodes"] == 3
    assert (root / "videos").exists() == (image_format == "mp4")
    assert info["features"][CAM]["dtype"] == ("video" if image_format == "mp4" else "image")


def test_stats_json_is_exact(mp4_dataset):
    root, records = mp4_dataset
    stats = json.loads((root / "meta/stats.json").read_text())
    actions = np.concatenate([np.stack([s.action for s in r.steps]) for r in records]).astype(np.float64)
    np.testing.assert_allclose(stats["action"]["mean"], actions.mean(0), rtol=1e-9)
    np.testing.assert_allclose(stats["action"]["std"], actions.std(0), rtol=1e-9)
    np.testing.assert_allclose(stats["action"]["min"], actions.min(0))
    np.testing.assert_allclose(stats["action"]["max"], actions.max(0))
    assert stats["action"]["count"] == [len(actions)]
    frames = np.concatenate([np.stack([s.image for s in r.steps]) for r in records]) / 255.0
    np.testing.assert_allclose(np.ravel(stats[CAM]["mean"]), frames.reshape(-1, 3).mean(0), rtol=1e-9)
    np.testing.assert_allclose(np.ravel(stats[CAM]["std"]), frames.reshape(-1, 3).std(0), rtol=1e-9)


def test_norm_stats_computed_stored_and_reused(mp4_dataset, tmp_path):
    root = _copy(mp4_dataset[0], tmp_path)
    records = mp4_dataset[1]
    ns = LeRobotEpisodes(root).norm_stats
    proprio = np.concatenate([np.stack([s.proprio for s in r.steps]) for r in records]).astype(np.float64)
    np.testing.assert_allclose(ns["observation.state"].mean, proprio.mean(0), rtol=1e-9)
    np.testing.assert_allclose(ns["observation.state"].std, proprio.std(0), rtol=1e-9)
    saved = root / "meta/norm_stats.json"
    assert saved.exists()
    # reused when present: a marked file comes back as is
    record = json.loads(saved.read_text())
    record["features"]["action"]["max"] = [9.0] * len(record["features"]["action"]["max"])
    saved.write_text(json.dumps(record))
    assert LeRobotEpisodes(root).norm_stats["action"].max.tolist() == [9.0] * 7
    # out of date (another frame count) -> recomputed
    record["total_frames"] = 1
    saved.write_text(json.dumps(record))
    assert LeRobotEpisodes(root).norm_stats["action"].max.max() < 1.0


def test_norm_stats_maps_to_unit_range_and_back():
    x = np.random.default_rng(0).normal(size=(200, 4)) * [1, 10, 0.1, 0]
    stats = NormStats.from_samples(x)
    n = stats.normalize(x)
    assert n.min() >= -1 - 1e-6 and n.max() <= 1 + 1e-6
    np.testing.assert_allclose(n[:, 3], 0.0)  # a constant dimension maps to 0 ...
    np.testing.assert_allclose(stats.unnormalize(n), x, atol=1e-5)  # ... and back to its value
    assert NormStats.from_dict(stats.to_dict()).to_dict() == stats.to_dict()
    with pytest.raises(ValueError, match="last dimension 4"):
        stats.normalize(np.zeros(3))


def test_interrupted_write_keeps_finished_episodes(tmp_path, monkeypatch):
    root = tmp_path / "ds"
    records = _records(3)
    writer = LeRobotWriter(root)
    writer.add_episode(records[0])
    writer.add_episode(records[1])
    real_encode = lerobot_writer.encode_video

    def interrupted(path, frames, fps):
        real_encode(path, frames, fps)
        raise KeyboardInterrupt  # Ctrl-C while the third episode's video is being written

    monkeypatch.setattr(lerobot_writer, "encode_video", interrupted)
    with pytest.raises(KeyboardInterrupt):
        writer.add_episode(records[2])
    ds = LeRobotEpisodes(root)  # no orphan file, totals consistent
    assert len(ds) == 2
    np.testing.assert_array_equal(ds[1].columns["action"], np.stack([s.action for s in records[1].steps]))
    monkeypatch.setattr(lerobot_writer, "encode_video", real_encode)
    LeRobotWriter(root, resume=True).add_episode(records[2])
    assert len(LeRobotEpisodes(root)) == 3


def test_hard_kill_orphan_is_named_and_resume_removes_it(mp4_dataset, tmp_path):
    root = _copy(mp4_dataset[0], tmp_path)
    orphan = root / "data/chunk-000/file-003.parquet"
    shutil.copy(root / "data/chunk-000/file-002.parquet", orphan)  # a kill between two renames leaves this
    with pytest.raises(DatasetError) as err:
        LeRobotEpisodes(root)
    assert err.value.path == orphan and "not listed in meta/episodes" in str(err.value)
    writer = LeRobotWriter(root, resume=True)
    assert writer.num_episodes == 3 and not orphan.exists()
    assert len(LeRobotEpisodes(root)) == 3


def test_writer_refuses_existing_dataset_and_other_shapes(mp4_dataset):
    root, _ = mp4_dataset
    with pytest.raises(FileExistsError):
        LeRobotWriter(root)
    writer = LeRobotWriter(root.parent / "other")
    writer.add_episode(make_record(seed=0))
    with pytest.raises(ValueError, match=r"steps\[\*\]\.action: shape \(4,\)"):
        writer.add_episode(make_record(seed=1, action_dim=4))
    bad = make_record(seed=2)
    bad.steps[3].proprio = np.full(9, np.nan, dtype=np.float32)
    with pytest.raises(ValueError, match=r"steps\[3\]\.proprio: contains NaN"):
        writer.add_episode(bad)


# -- bad datasets: each error names the file and the field ------------------------------------------------
def _edit_json(path: Path, edit) -> None:
    d = json.loads(path.read_text())
    edit(d)
    path.write_text(json.dumps(d))


def _edit_parquet(path: Path, edit) -> None:
    pq.write_table(edit(pq.read_table(path)), path)


def _expect(root: Path, rel: str, field: str | None, read_episode: int | None = None) -> DatasetError:
    with pytest.raises(DatasetError) as err:
        ds = LeRobotEpisodes(root)
        if read_episode is not None:
            ds[read_episode]
    assert err.value.path == root / rel, str(err.value)
    assert err.value.field == field, str(err.value)
    assert rel in str(err.value) and (field is None or repr(field) in str(err.value))
    return err.value


def test_missing_files(mp4_dataset, tmp_path):
    root = _copy(mp4_dataset[0], tmp_path)
    (root / "meta/info.json").rename(root / "meta/info.bak")
    _expect(root, "meta/info.json", None)
    (root / "meta/info.bak").rename(root / "meta/info.json")
    (root / "data/chunk-000/file-001.parquet").unlink()
    _expect(root, "data/chunk-000/file-001.parquet", None)


def test_missing_video(mp4_dataset, tmp_path):
    root = _copy(mp4_dataset[0], tmp_path)
    rel = f"videos/{CAM}/chunk-000/file-002.mp4"
    (root / rel).unlink()
    _expect(root, rel, CAM)


def test_mismatched_lengths(mp4_dataset, tmp_path):
    root = _copy(mp4_dataset[0], tmp_path)
    _edit_json(root / "meta/info.json", lambda d: d.update(total_frames=d["total_frames"] + 1))
    _expect(root, "meta/info.json", "total_frames")
    root = _copy(mp4_dataset[0], tmp_path / "b")
    _edit_parquet(root / "data/chunk-000/file-001.parquet", lambda t: t.slice(0, t.num_rows - 1))
    _expect(root, "data/chunk-000/file-001.parquet", "episode_index", read_episode=1)


def test_unknown_and_missing_features(mp4_dataset, tmp_path):
    root = _copy(mp4_dataset[0], tmp_path)
    rel = "data/chunk-000/file-000.parquet"
    _edit_parquet(root / rel, lambda t: t.append_column("reward", pa.array(np.zeros(t.num_rows))))
    _expect(root, rel, "reward")
    root = _copy(mp4_dataset[0], tmp_path / "b")
    _edit_parquet(root / rel, lambda t: t.drop_columns(["plan"]))
    _expect(root, rel, "plan")
    root = _copy(mp4_dataset[0], tmp_path / "c")
    _edit_json(root / "meta/info.json", lambda d: d["features"]["plan"].update(dtype="text"))
    _expect(root, "meta/info.json", "features.plan")
    with pytest.raises(DatasetError, match="feature not declared"):
        LeRobotEpisodes(mp4_dataset[0], state_key="observation.joints")


def test_corrupt_png_frame_raises(tmp_path):
    root = _write(tmp_path / "ds", _records(2), "png")
    rel = "data/chunk-000/file-001.parquet"

    def corrupt(table: pa.Table) -> pa.Table:
        cells = table.column(CAM).to_pylist()
        cells[4] = {"bytes": cells[4]["bytes"][:40], "path": None}  # truncated PNG
        i = table.column_names.index(CAM)
        return table.set_column(i, CAM, pa.array(cells, table.schema.field(CAM).type))

    _edit_parquet(root / rel, corrupt)
    err = _expect(root, rel, CAM, read_episode=1)
    assert "frame 4" in str(err)


def test_corrupt_video_raises_never_zeros(mp4_dataset, tmp_path):
    root = _copy(mp4_dataset[0], tmp_path)
    rel = f"videos/{CAM}/chunk-000/file-001.mp4"
    data = (root / rel).read_bytes()
    (root / rel).write_bytes(data[: len(data) // 3])  # truncated: frames missing at the end
    _expect(root, rel, CAM, read_episode=1)
    (root / rel).write_bytes(b"\x00" * len(data))
    _expect(root, rel, CAM, read_episode=1)
    assert len(LeRobotEpisodes(root)[0].frames[CAM]) == 8  # the other episodes still read
