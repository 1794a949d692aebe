"""Writes Collab-Sim ``EpisodeRecord``s as a LeRobot v3.0 dataset, one finished episode at a time.

Cameras: the steps' ``image`` is the main camera, ``observation.images.<WriterConfig.camera>``; when the steps
also carry ``wrist_image`` (``collabvla collect --wrist-camera``) it is a second camera,
``observation.images.wrist``, stored the same way. A dataset's camera set is fixed by its first episode.

Design (docs/data.md, "Crash safety"): every episode gets its own data parquet (and MP4 per camera), at
``chunk = index // 1000, file = index % 1000`` - a valid v3 layout, since LeRobot locates each episode's
rows and frames through ``meta/episodes``. After an episode's files are in place, ``meta/episodes``,
``meta/tasks.parquet``, ``meta/stats.json`` and ``meta/info.json`` are rewritten, every file through a
temporary file and a rename. So after each ``add_episode`` the folder is a complete dataset that
``LeRobotDataset`` loads; an exception (or Ctrl-C) inside ``add_episode`` removes that episode's files and
leaves the earlier ones untouched. ``meta/episodes`` is the commit record: reopening with ``resume=True``
deletes files of episodes it does not list (left by a hard kill between two renames) and rewrites the other
meta files from it.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

from collabvla.data import lerobot_layout as L
from collabvla.data.lerobot_stats import Stats, aggregate_stats, feature_stats, image_stats, stats_to_json
from collabvla.data.video import encode_video
from collabvla.io import atomic_write, atomic_write_json, remove_temp_files
from collabvla.sim.episode import EpisodeRecord

ImageFormat = Literal["mp4", "png"]


@dataclass(frozen=True)
class WriterConfig:
    """How frames are stored: ``mp4`` (lossless H.264 under ``videos/``) or ``png`` (in the data parquet)."""

    image_format: ImageFormat = "mp4"
    camera: str = "front"  # the feature key becomes ``observation.images.<camera>``

    def __post_init__(self) -> None:
        if self.image_format not in ("mp4", "png"):
            raise ValueError(f"image_format: expected 'mp4' or 'png', got {self.image_format!r}")
        if not self.camera or "/" in self.camera:
            raise ValueError(f"camera: expected a non-empty name without '/', got {self.camera!r}")
        if self.camera == L.WRIST_CAMERA:
            raise ValueError(f"camera: {L.WRIST_CAMERA!r} is the wrist camera's name (StepRecord.wrist_image)")

    @property
    def camera_key(self) -> str:
        return L.camera_key(self.camera)

    @property
    def camera_fields(self) -> dict[str, str]:
        """``StepRecord`` frame field -> the camera feature key it is written as (the main camera first)."""
        return {"image": self.camera_key, "wrist_image": L.WRIST_KEY}


class LeRobotWriter:
    """Appends episodes to a LeRobot v3.0 dataset at ``root`` (created on the first episode)."""

    def __init__(self, root: str | Path, config: WriterConfig | None = None, *, resume: bool = False) -> None:
        self.root = Path(root)
        self.config = config or WriterConfig()
        self._info: dict[str, Any] | None = None
        self._episodes: list[dict[str, Any]] = []  # rows of meta/episodes, without the stats/ columns
        self._stats: list[Stats] = []  # per-episode stats, same order
        self._tasks: dict[str, int] = {}
        info_path = self.root / L.INFO_PATH
        if info_path.exists() or (self.root / L.EPISODES_DIR).exists():
            if not resume:
                raise FileExistsError(f"{self.root} already holds a dataset; resume it or choose another folder")
            self._load_existing()

    # -- public ----------------------------------------------------------------------------------------
    @property
    def num_episodes(self) -> int:
        return len(self._episodes)

    @property
    def num_frames(self) -> int:
        return int(self._episodes[-1]["dataset_to_index"]) if self._episodes else 0

    @property
    def camera_keys(self) -> list[str]:
        """The dataset's camera feature keys (fixed by its first episode; empty before it)."""
        if self._info is None:
            return []
        return [k for k, ft in self._info["features"].items() if ft["dtype"] in L.VISUAL_DTYPES]

    def episode_rows(self) -> list[dict[str, Any]]:
        """meta/episodes rows written so far (with our ``collabvla/*`` columns: family, variant, seed...)."""
        return [dict(r) for r in self._episodes]

    def add_episode(self, record: EpisodeRecord) -> int:
        """Write one finished episode; returns its ``episode_index``. Atomic: all of it or none of it."""
        arrays = _episode_arrays(record)
        if self._info is None:
            self._info = self._new_info(record, arrays)
        self._check_compatible(record, arrays)
        index = self.num_episodes
        placed: list[Path] = []
        try:
            row, stats = self._write_episode_files(index, record, arrays, placed)
            self._episodes.append(row)
            self._stats.append(stats)
            try:
                self._write_meta()
            except BaseException:
                self._episodes.pop()
                self._stats.pop()
                raise
        except BaseException:
            for path in placed:
                path.unlink(missing_ok=True)
            if self._episodes:
                self._write_meta()  # the meta of the episodes before, in case a meta file was replaced
            raise
        return index

    # -- episode files ----------------------------------------------------------------------------------
    def _write_episode_files(
        self, index: int, record: EpisodeRecord, arrays: dict[str, np.ndarray], placed: list[Path]
    ) -> tuple[dict[str, Any], Stats]:
        assert self._info is not None
        cf = L.chunk_and_file(index, self._info["chunks_size"])
        length = len(record.steps)
        start = self.num_frames
        fps = self._info["fps"]
        task_index = self._tasks.setdefault(record.instruction, len(self._tasks))
        cameras = self._cameras(arrays)  # camera key -> (T, H, W, 3) frames

        columns: dict[str, pa.Array] = {}
        frame_index = np.arange(length, dtype=np.int64)
        columns["timestamp"] = pa.array((frame_index / fps).astype(np.float32))
        columns["frame_index"] = pa.array(frame_index)
        columns["episode_index"] = pa.array(np.full(length, index, dtype=np.int64))
        columns["index"] = pa.array(start + frame_index)
        columns["task_index"] = pa.array(np.full(length, task_index, dtype=np.int64))
        for name in (L.STATE_KEY, L.ACTION_KEY):
            values = arrays[name].astype(np.float32)
            columns[name] = pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), values.shape[1])
        columns[L.PLAN_KEY] = pa.array([s.plan for s in record.steps], pa.string())
        columns[L.SUBGOAL_KEY] = pa.array(arrays[L.SUBGOAL_KEY])
        columns[L.ASK_KEY] = pa.array(arrays[L.ASK_KEY])
        columns[L.QUESTION_KEY] = pa.array([s.question or "" for s in record.steps], pa.string())
        columns[L.ANSWER_KEY] = pa.array([s.answer or "" for s in record.steps], pa.string())
        if self.config.image_format == "png":
            for key, frames in cameras.items():
                columns[key] = pa.array(
                    [{"bytes": _png_bytes(f), "path": None} for f in frames],
                    pa.struct([("bytes", pa.binary()), ("path", pa.string())]),
                )
        table = pa.table({name: columns[name] for name in self._data_columns()})

        data_path = self.root / L.DATA_PATH.format(**cf)
        atomic_write(data_path, lambda tmp: pq.write_table(table, tmp), fsync=True)
        placed.append(data_path)

        row: dict[str, Any] = {
            "episode_index": index,
            "tasks": [record.instruction],
            "length": length,
            "data/chunk_index": cf["chunk_index"],
            "data/file_index": cf["file_index"],
            "dataset_from_index": start,
            "dataset_to_index": start + length,
        }
        if self.config.image_format == "mp4":
            for key, frames in cameras.items():
                video_path = self.root / L.VIDEO_PATH.format(video_key=key, **cf)
                atomic_write(video_path, lambda tmp, frames=frames: encode_video(tmp, frames, fps), fsync=True)
                placed.append(video_path)
                row[f"videos/{key}/chunk_index"] = cf["chunk_index"]
                row[f"videos/{key}/file_index"] = cf["file_index"]
                row[f"videos/{key}/from_timestamp"] = 0.0
                row[f"videos/{key}/to_timestamp"] = length / fps
        row["meta/episodes/chunk_index"] = 0
        row["meta/episodes/file_index"] = 0
        row.update(
            {
                "collabvla/family": record.task,
                "collabvla/variant": record.variant,
                "collabvla/seed": int(record.seed),
                "collabvla/success": bool(record.success),
                "collabvla/subgoal_fraction": float(record.subgoal_fraction),
            }
        )

        script_path = self.root / L.SCRIPT_PATH.format(episode_index=index)
        sidecar = {
            "episode_index": index,
            **record.meta(),
            "object_boxes": [_boxes(s.object_boxes) for s in record.steps],
            # per frame, the boxes in the wrist camera's frame (``StepRecord.wrist_object_boxes``), when recorded
            **({"wrist_object_boxes": [_boxes(s.wrist_object_boxes) for s in record.steps]}
               if record.steps and record.steps[0].wrist_object_boxes is not None else {}),
            # per frame: failures of its subgoal noticed before it (an injected "drop2"; ``failures`` lists them)
            "subgoal_failures": [int(s.failures) for s in record.steps],
        }
        atomic_write_json(script_path, sidecar, indent=2, end="\n", fsync=True)
        placed.append(script_path)

        stats: Stats = {
            "timestamp": feature_stats(frame_index / fps),
            "frame_index": feature_stats(frame_index),
            "episode_index": feature_stats(np.full(length, index)),
            "index": feature_stats(start + frame_index),
            "task_index": feature_stats(np.full(length, task_index)),
            L.STATE_KEY: feature_stats(arrays[L.STATE_KEY]),
            L.ACTION_KEY: feature_stats(arrays[L.ACTION_KEY]),
            L.SUBGOAL_KEY: feature_stats(arrays[L.SUBGOAL_KEY]),
            L.ASK_KEY: feature_stats(arrays[L.ASK_KEY]),
            **{key: image_stats(frames) for key, frames in cameras.items()},
        }
        return row, stats

    def _cameras(self, arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The episode's frames per camera feature key, for the frame fields ``arrays`` holds."""
        return {key: arrays[name] for name, key in self.config.camera_fields.items() if name in arrays}

    def _data_columns(self) -> list[str]:
        assert self._info is not None
        return [k for k, ft in self._info["features"].items() if ft["dtype"] != "video"]

    # -- meta ---------------------------------------------------------------------------------------------
    def _write_meta(self) -> None:
        assert self._info is not None
        rows = []
        for row, stats in zip(self._episodes, self._stats, strict=True):
            full = dict(row)
            for key, st in stats.items():
                for name, value in st.items():
                    full[f"stats/{key}/{name}"] = np.asarray(value).tolist()
            rows.append(full)
        episodes_table = pa.Table.from_pylist(rows)
        atomic_write(
            self.root / L.EPISODES_PATH.format(chunk_index=0, file_index=0),
            lambda tmp: pq.write_table(episodes_table, tmp),
            fsync=True,
        )
        tasks = sorted(self._tasks, key=self._tasks.get)
        # LeRobot's shape: the task strings are the pandas index named "task", plus a task_index column
        tasks_df = pd.DataFrame({"task_index": [self._tasks[t] for t in tasks]}, index=pd.Index(tasks, name="task"))
        atomic_write(self.root / L.TASKS_PATH, lambda tmp: tasks_df.to_parquet(tmp), fsync=True)
        stats_json = stats_to_json(aggregate_stats(self._stats))
        atomic_write_json(self.root / L.STATS_PATH, stats_json, indent=2, end="\n", fsync=True)
        info = dict(self._info)
        info["total_episodes"] = self.num_episodes
        info["total_frames"] = self.num_frames
        info["total_tasks"] = len(self._tasks)
        info["splits"] = {"train": f"0:{self.num_episodes}"}
        atomic_write_json(self.root / L.INFO_PATH, info, indent=2, end="\n", fsync=True)

    def _new_info(self, record: EpisodeRecord, arrays: dict[str, np.ndarray]) -> dict[str, Any]:
        cam_dtype = "video" if self.config.image_format == "mp4" else "image"
        features: dict[str, Any] = json.loads(json.dumps(L.DEFAULT_FEATURES))
        features[L.STATE_KEY] = {"dtype": "float32", "shape": [arrays[L.STATE_KEY].shape[1]], "names": None}
        features[L.ACTION_KEY] = {"dtype": "float32", "shape": [arrays[L.ACTION_KEY].shape[1]], "names": None}
        features[L.PLAN_KEY] = {"dtype": "string", "shape": [1], "names": None}
        features[L.SUBGOAL_KEY] = {"dtype": "int64", "shape": [1], "names": None}
        features[L.ASK_KEY] = {"dtype": "bool", "shape": [1], "names": None}
        features[L.QUESTION_KEY] = {"dtype": "string", "shape": [1], "names": None}
        features[L.ANSWER_KEY] = {"dtype": "string", "shape": [1], "names": None}
        for key, frames in self._cameras(arrays).items():
            height, width = frames.shape[1:3]
            video_info = None
            if cam_dtype == "video":
                video_info = {
                    "video.height": int(height),
                    "video.width": int(width),
                    "video.codec": "h264",
                    "video.pix_fmt": "rgb24",
                    "video.is_depth_map": False,
                    "video.fps": int(record.fps),
                    "video.channels": 3,
                    "has_audio": False,
                }
            features[key] = L.camera_feature(cam_dtype, int(height), int(width), video_info)
        return {
            "codebase_version": L.CODEBASE_VERSION,
            "robot_type": record.robot,
            "fps": int(record.fps),
            "features": features,
            "total_episodes": 0,
            "total_frames": 0,
            "total_tasks": 0,
            "chunks_size": L.CHUNKS_SIZE,
            "data_files_size_in_mb": L.DATA_FILES_SIZE_IN_MB,
            "video_files_size_in_mb": L.VIDEO_FILES_SIZE_IN_MB,
            "data_path": L.DATA_PATH,
            "video_path": L.VIDEO_PATH if cam_dtype == "video" else None,
            "splits": {},
        }

    def _check_compatible(self, record: EpisodeRecord, arrays: dict[str, np.ndarray]) -> None:
        assert self._info is not None
        features = self._info["features"]
        cameras = self.camera_keys
        fields = self.config.camera_fields  # step field -> camera key
        for name, key in fields.items():
            if (name in arrays) != (key in cameras):
                what = (
                    f"this episode records camera {key!r}, the dataset at {self.root} does not"
                    if name in arrays
                    else f"missing, but the dataset at {self.root} records camera {key!r} at every frame"
                )
                raise ValueError(
                    f"EpisodeRecord.steps[*].{name}: {what} (its cameras: {', '.join(cameras)}); a dataset keeps the "
                    "cameras of its first episode: write this episode to another folder"
                )
        expected = {name: tuple(features[fields[name]]["shape"]) for name in fields if name in arrays}
        expected[L.STATE_KEY] = tuple(features[L.STATE_KEY]["shape"])
        expected[L.ACTION_KEY] = tuple(features[L.ACTION_KEY]["shape"])
        for name, shape in expected.items():
            got = arrays[name].shape[1:]
            if got != shape:
                field = {L.STATE_KEY: "proprio", L.ACTION_KEY: "action"}.get(name, name)
                other = "image size" if name in fields else "embodiment"
                raise ValueError(
                    f"EpisodeRecord.steps[*].{field}: shape {got} differs from this dataset's {shape} "
                    f"({self.root}); write another {other} to another folder"
                )
        if int(record.fps) != self._info["fps"]:
            raise ValueError(f"EpisodeRecord.fps: {record.fps} differs from this dataset's {self._info['fps']}")

    # -- resume -------------------------------------------------------------------------------------------
    def _load_existing(self) -> None:
        info_path = self.root / L.INFO_PATH
        episodes_path = self.root / L.EPISODES_PATH.format(chunk_index=0, file_index=0)
        if not info_path.exists():
            raise FileNotFoundError(f"{info_path}: missing; cannot resume this folder")
        info = json.loads(info_path.read_text())
        want = "video" if self.config.image_format == "mp4" else "image"
        features = info.get("features", {})
        cameras = [k for k, ft in features.items() if ft.get("dtype") in L.VISUAL_DTYPES]
        for key in dict.fromkeys([self.config.camera_key, *cameras]):  # the main camera, then every other
            got = features.get(key, {}).get("dtype")
            if got != want:
                raise ValueError(
                    f"{info_path}: field {key!r}: dataset stores frames as {got!r}, this writer as {want!r}"
                )
        self._info = info
        remove_temp_files(self.root)
        if episodes_path.exists():
            table = pq.read_table(episodes_path)
            for full in table.to_pylist():
                row = {k: v for k, v in full.items() if not k.startswith("stats/")}
                stats: Stats = {}
                for k, v in full.items():
                    if k.startswith("stats/"):
                        feat, name = k[len("stats/") :].rsplit("/", 1)
                        stats.setdefault(feat, {})[name] = np.asarray(v, dtype=np.float64)
                self._episodes.append(row)
                self._stats.append(stats)
                for task in row["tasks"]:
                    self._tasks.setdefault(task, len(self._tasks))
        tasks_path = self.root / L.TASKS_PATH
        if tasks_path.exists():  # keep the recorded task indices
            t = pq.read_table(tasks_path).to_pydict()
            self._tasks = {task: int(i) for task, i in zip(t["task"], t["task_index"], strict=True)}
        self._remove_uncommitted_files()
        if self._episodes:
            self._write_meta()

    def _remove_uncommitted_files(self) -> None:
        """Delete data/video/script files of episodes that meta/episodes does not list."""
        assert self._info is not None
        n = self.num_episodes
        video_keys = [k for k, ft in self._info["features"].items() if ft["dtype"] == "video"]
        keep = set()
        for i in range(n):
            cf = L.chunk_and_file(i, self._info["chunks_size"])
            keep.add(self.root / L.DATA_PATH.format(**cf))
            keep.add(self.root / L.SCRIPT_PATH.format(episode_index=i))
            keep.update(self.root / L.VIDEO_PATH.format(video_key=key, **cf) for key in video_keys)
        candidates = [
            *(self.root / "data").glob("chunk-*/file-*.parquet"),
            *(self.root / "videos").glob("*/chunk-*/file-*.mp4"),
            *(self.root / "meta" / "scripts").glob("episode_*.json"),
        ]
        for path in candidates:
            if path not in keep:
                path.unlink()


def _png_bytes(frame: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def _episode_arrays(record: EpisodeRecord) -> dict[str, np.ndarray]:
    """The per-step arrays of ``record``, validated (ValueError naming the step and field): ``image`` and, when the
    steps carry it, ``wrist_image`` (T, H, W, 3) uint8, then the feature arrays."""
    if not isinstance(record, EpisodeRecord):
        raise ValueError(f"record: expected an EpisodeRecord, got {type(record).__name__}")
    if not record.steps:
        raise ValueError("EpisodeRecord.steps: empty episode")
    if not isinstance(record.instruction, str) or not record.instruction:
        raise ValueError("EpisodeRecord.instruction: expected a non-empty string")
    if int(record.fps) <= 0:
        raise ValueError(f"EpisodeRecord.fps: expected a positive integer, got {record.fps}")
    arrays = {"image": _frames(record, "image")}
    if any(s.wrist_image is not None for s in record.steps):
        arrays["wrist_image"] = _frames(record, "wrist_image")
    first = record.steps[0]
    dims = {"proprio": np.shape(first.proprio), "action": np.shape(first.action)}
    for name, shape in dims.items():
        if len(shape) != 1 or shape[0] == 0:
            raise ValueError(f"EpisodeRecord.steps[0].{name}: expected a non-empty 1-D array, got shape {shape}")
    for i, s in enumerate(record.steps):
        for name, shape in dims.items():
            value = np.asarray(getattr(s, name))
            if value.shape != shape:
                raise ValueError(f"EpisodeRecord.steps[{i}].{name}: expected shape {shape}, got {value.shape}")
            if not np.all(np.isfinite(value)):
                raise ValueError(f"EpisodeRecord.steps[{i}].{name}: contains NaN or inf")
        if not isinstance(s.plan, str):
            raise ValueError(f"EpisodeRecord.steps[{i}].plan: expected a string, got {type(s.plan).__name__}")
    return {
        **arrays,
        L.STATE_KEY: np.stack([np.asarray(s.proprio, dtype=np.float32) for s in record.steps]),
        L.ACTION_KEY: np.stack([np.asarray(s.action, dtype=np.float32) for s in record.steps]),
        L.SUBGOAL_KEY: np.array([int(s.subgoal_index) for s in record.steps], dtype=np.int64),
        L.ASK_KEY: np.array([bool(s.ask) for s in record.steps], dtype=bool),
    }


def _frames(record: EpisodeRecord, name: str) -> np.ndarray:
    """The camera frames of step field ``name`` (``image``, ``wrist_image``), (T, H, W, 3) uint8: every step must
    have one, of step 0's shape (ValueError naming the step and field)."""
    values = [getattr(s, name) for s in record.steps]
    if any(v is None for v in values):
        i = next(t for t, v in enumerate(values) if v is None)
        j = next((t for t, v in enumerate(values) if v is not None), None)
        also = "" if j is None else f" while steps[{j}] has one (a camera is recorded at every step or at none)"
        raise ValueError(f"EpisodeRecord.steps[{i}].{name}: missing (None){also}")
    shape = np.shape(values[0])
    if len(shape) != 3 or shape[2] != 3:
        raise ValueError(f"EpisodeRecord.steps[0].{name}: expected (H, W, 3), got {shape}")
    for i, value in enumerate(values):
        image = np.asarray(value)
        if image.shape != shape or image.dtype != np.uint8:
            raise ValueError(
                f"EpisodeRecord.steps[{i}].{name}: expected {shape} uint8, got {image.shape} {image.dtype}"
            )
    return np.stack([np.asarray(v) for v in values])


def _boxes(boxes: dict[str, tuple[int, int, int, int]] | None) -> dict[str, list[int]]:
    """One frame's pixel boxes as JSON (``{name: [x0, y0, x1, y1]}``); none recorded is none in view."""
    return {k: list(map(int, v)) for k, v in (boxes or {}).items()}
