"""Reads a LeRobot v3.0 dataset from local disk - ours (``collabvla collect``) or a user's.

``LeRobotEpisodes(root)`` checks the layout when it opens (every declared file present, data columns equal
to the declared non-video features, episode lengths adding up) and decodes frames when an episode is
asked for. Everything wrong with the dataset raises ``DatasetError`` naming the file and the field: a
missing file, an unknown or missing feature, mismatched lengths, a corrupt frame (never zeros).
Normalisation statistics of the action and proprioception features are computed once over all frames and
kept in ``meta/norm_stats.json`` (recomputed when the dataset's frame count changed).
"""

from __future__ import annotations

import io
import json
import logging
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image, UnidentifiedImageError

from collabvla.data import lerobot_layout as L
from collabvla.data.errors import DatasetError
from collabvla.data.norm_stats import NormStats
from collabvla.data.video import decode_video
from collabvla.io import atomic_write_json

log = logging.getLogger(__name__)

_REQUIRED_INFO = ("codebase_version", "fps", "features", "total_episodes", "total_frames", "data_path")
_REQUIRED_EPISODE_COLUMNS = (
    "episode_index",
    "length",
    "data/chunk_index",
    "data/file_index",
    "dataset_from_index",
    "dataset_to_index",
)


@dataclass
class Episode:
    """One decoded episode: frames per camera, the other per-frame columns, and our sidecar if present."""

    index: int
    task: str  # the LeRobot task string (our instruction)
    length: int
    frames: dict[str, np.ndarray]  # camera key -> (T, H, W, 3) uint8
    columns: dict[str, np.ndarray]  # feature key -> (T, ...) array (strings as an object array)
    meta: dict[str, Any] = field(default_factory=dict)  # the meta/episodes row (without stats/ columns)
    script: dict[str, Any] | None = None  # ours: the hidden script (None for a user's dataset)
    object_boxes: list[dict[str, tuple[int, int, int, int]]] | None = None  # ours: per-frame pixel boxes
    # ours: per-frame pixel boxes in the wrist camera's frame (``collect --wrist-camera``), when recorded
    wrist_object_boxes: list[dict[str, tuple[int, int, int, int]]] | None = None
    sidecar: dict[str, Any] | None = None  # ours: the whole meta/scripts JSON

    def frame(self, t: int) -> dict[str, Any]:
        """Frame ``t`` as one dict: every column's value and every camera's image."""
        if not 0 <= t < self.length:
            raise IndexError(f"frame {t} out of range for episode {self.index} of length {self.length}")
        out: dict[str, Any] = {k: v[t] for k, v in self.columns.items()}
        out.update({k: v[t] for k, v in self.frames.items()})
        return out


class LeRobotEpisodes:
    """A LeRobot v3.0 dataset on disk, episode by episode.

    ``action_key`` / ``state_key`` name the features whose ``NormStats`` are computed (LeRobot's usual
    ``action`` and ``observation.state``); ``tolerance_s`` bounds timestamp mismatches (LeRobot's 1e-4 s).
    """

    def __init__(
        self,
        root: str | Path,
        *,
        action_key: str = L.ACTION_KEY,
        state_key: str = L.STATE_KEY,
        tolerance_s: float = 1e-4,
    ) -> None:
        self.root = Path(root)
        self.tolerance_s = tolerance_s
        if not self.root.is_dir():
            raise DatasetError(self.root, None, "dataset folder does not exist")
        self.info = self._load_info()
        self.fps: int = self.info["fps"]
        self.features: dict[str, dict[str, Any]] = self.info["features"]
        for key in (action_key, state_key):
            if key not in self.features:
                raise DatasetError(
                    self.root / L.INFO_PATH, key, f"feature not declared; features: {list(self.features)}"
                )
        self.action_key, self.state_key = action_key, state_key
        self.camera_keys = [k for k, ft in self.features.items() if ft["dtype"] in L.VISUAL_DTYPES]
        self.video_keys = [k for k, ft in self.features.items() if ft["dtype"] == "video"]
        self.tasks = self._load_tasks()
        self._episodes = self._load_episodes()
        self._check_data_files()
        self._table_cache: tuple[Path, pa.Table] | None = None
        self._norm_stats: dict[str, NormStats] | None = None

    # -- public -------------------------------------------------------------------------------------------
    @property
    def num_episodes(self) -> int:
        return len(self._episodes)

    @property
    def num_frames(self) -> int:
        return int(self.info["total_frames"])

    def __len__(self) -> int:
        return self.num_episodes

    def __iter__(self) -> Iterator[Episode]:
        for i in range(self.num_episodes):
            yield self[i]

    def __getitem__(self, i: int) -> Episode:
        if not -self.num_episodes <= i < self.num_episodes:
            raise IndexError(f"episode {i} out of range ({self.num_episodes} episodes)")
        return self._read_episode(self._episodes[i % self.num_episodes])

    def episode_meta(self, i: int) -> dict[str, Any]:
        """The meta/episodes row of episode ``i`` (cheap: nothing decoded)."""
        return dict(self._episodes[i])

    def iter_frames(self) -> Iterator[dict[str, Any]]:
        """Every frame of every episode, in order, as dicts (see ``Episode.frame``)."""
        for episode in self:
            for t in range(episode.length):
                yield episode.frame(t)

    @property
    def norm_stats(self) -> dict[str, NormStats]:
        """``{action_key: NormStats, state_key: NormStats}``, from meta/norm_stats.json or computed once."""
        if self._norm_stats is None:
            self._norm_stats = self._load_or_compute_norm_stats()
        return self._norm_stats

    # -- meta ---------------------------------------------------------------------------------------------
    def _load_info(self) -> dict[str, Any]:
        path = self.root / L.INFO_PATH
        info = _read_json(path)
        for key in _REQUIRED_INFO:
            if key not in info:
                raise DatasetError(path, key, "required key missing")
        if not str(info["codebase_version"]).startswith("v3"):
            raise DatasetError(path, "codebase_version", f"expected v3.x, got {info['codebase_version']!r}")
        if not isinstance(info["fps"], int) or info["fps"] <= 0:
            raise DatasetError(path, "fps", f"expected a positive integer, got {info['fps']!r}")
        features = info["features"]
        if not isinstance(features, dict):
            raise DatasetError(path, "features", "expected an object of feature specs")
        for key in L.DEFAULT_FEATURES:
            if key not in features:
                raise DatasetError(path, f"features.{key}", "default LeRobot feature missing")
        for key, ft in features.items():
            if not isinstance(ft, dict) or "dtype" not in ft or "shape" not in ft:
                raise DatasetError(path, f"features.{key}", "expected an object with 'dtype' and 'shape'")
            if ft["dtype"] not in L.KNOWN_DTYPES:
                raise DatasetError(path, f"features.{key}", f"unknown dtype {ft['dtype']!r}")
            if ft["dtype"] in L.VISUAL_DTYPES and (len(ft["shape"]) != 3 or ft["shape"][2] != 3):
                raise DatasetError(path, f"features.{key}", f"expected an [H, W, 3] camera, got {ft['shape']}")
        if any(ft["dtype"] == "video" for ft in features.values()) and not info.get("video_path"):
            raise DatasetError(path, "video_path", "video features are declared but no video_path template")
        return info

    def _load_tasks(self) -> list[str]:
        path = self.root / L.TASKS_PATH
        if not path.exists():
            raise DatasetError(path, None, "tasks file is missing")
        table = _read_parquet(path)
        columns = table.column_names
        # LeRobot writes the task strings as a pandas index "task" (an unnamed one reads as __index_level_0__)
        name_col = "task" if "task" in columns else "__index_level_0__" if "__index_level_0__" in columns else None
        if name_col is None or "task_index" not in columns:
            raise DatasetError(path, "task" if name_col is None else "task_index", f"column missing; has {columns}")
        names = table.column(name_col).to_pylist()
        indices = table.column("task_index").to_pylist()
        tasks = [""] * len(names)
        for name, idx in zip(names, indices, strict=True):
            if not 0 <= idx < len(names):
                raise DatasetError(path, "task_index", f"index {idx} out of range for {len(names)} tasks")
            tasks[idx] = name
        return tasks

    def _load_episodes(self) -> list[dict[str, Any]]:
        directory = self.root / L.EPISODES_DIR
        paths = sorted(directory.glob("*/*.parquet"))
        if not paths:
            raise DatasetError(directory, None, "no episodes parquet file (meta/episodes/chunk-*/file-*.parquet)")
        rows: list[dict[str, Any]] = []
        for path in paths:
            table = _read_parquet(path)
            keep = [c for c in table.column_names if not c.startswith("stats/")]
            for col in _REQUIRED_EPISODE_COLUMNS + tuple(
                f"videos/{k}/{s}" for k in self.video_keys for s in ("chunk_index", "file_index", "from_timestamp")
            ):
                if col not in keep:
                    raise DatasetError(path, col, "required episodes column missing")
            for row in table.select(keep).to_pylist():
                row["_file"] = path
                rows.append(row)
        rows.sort(key=lambda r: r["episode_index"])
        info_path = self.root / L.INFO_PATH
        if len(rows) != self.info["total_episodes"]:
            raise DatasetError(
                info_path,
                "total_episodes",
                f"says {self.info['total_episodes']}, meta/episodes lists {len(rows)} episodes",
            )
        total = 0
        for expected_index, row in enumerate(rows):
            path = row["_file"]
            if row["episode_index"] != expected_index:
                raise DatasetError(path, "episode_index", f"expected {expected_index}, got {row['episode_index']}")
            length = row["length"]
            if row["dataset_to_index"] - row["dataset_from_index"] != length or length <= 0:
                raise DatasetError(
                    path,
                    "length",
                    f"episode {expected_index}: length {length} does not match "
                    f"dataset_from_index..dataset_to_index {row['dataset_from_index']}.."
                    f"{row['dataset_to_index']}",
                )
            total += length
        if total != self.info["total_frames"]:
            raise DatasetError(
                info_path,
                "total_frames",
                f"says {self.info['total_frames']}, episode lengths add up to {total}",
            )
        return rows

    def _data_path(self, row: dict[str, Any]) -> Path:
        return self.root / self.info["data_path"].format(
            chunk_index=row["data/chunk_index"], file_index=row["data/file_index"]
        )

    def _check_data_files(self) -> None:
        """Every referenced data file exists with exactly the declared non-video columns; no orphan files."""
        expected = [k for k, ft in self.features.items() if ft["dtype"] != "video"]
        referenced = {self._data_path(r) for r in self._episodes}
        for path in sorted(referenced):
            if not path.exists():
                raise DatasetError(path, None, "data file listed in meta/episodes is missing")
            try:
                schema = pq.read_schema(path)
            except (pa.ArrowException, OSError) as exc:
                raise DatasetError(path, None, f"cannot read parquet: {exc}") from exc
            names = [n for n in schema.names if n != "__index_level_0__"]
            unknown = [n for n in names if n not in self.features]
            if unknown:
                raise DatasetError(path, unknown[0], f"column is not a feature declared in {L.INFO_PATH}")
            missing = [k for k in expected if k not in names]
            if missing:
                raise DatasetError(path, missing[0], "declared feature has no column in the data file")
        for path in sorted((self.root / "data").glob("*/*.parquet")):
            if path not in referenced:
                raise DatasetError(
                    path,
                    None,
                    "data file not listed in meta/episodes (left by an interrupted "
                    "write? `collabvla collect --resume` removes it)",
                )
        for row in self._episodes:
            for key in self.video_keys:
                path = self._video_path(row, key)
                if not path.exists():
                    raise DatasetError(path, key, "video file listed in meta/episodes is missing")

    def _video_path(self, row: dict[str, Any], key: str) -> Path:
        return self.root / self.info["video_path"].format(
            video_key=key,
            chunk_index=row[f"videos/{key}/chunk_index"],
            file_index=row[f"videos/{key}/file_index"],
        )

    # -- episodes -----------------------------------------------------------------------------------------
    def _table(self, path: Path) -> pa.Table:
        if self._table_cache is None or self._table_cache[0] != path:
            self._table_cache = (path, _read_parquet(path))
        return self._table_cache[1]

    def _episode_table(self, row: dict[str, Any]) -> tuple[Path, pa.Table]:
        path = self._data_path(row)
        table = self._table(path)
        index = row["episode_index"]
        ep = table.column("episode_index").to_numpy()
        rows = np.flatnonzero(ep == index)
        if len(rows) != row["length"]:
            raise DatasetError(
                path,
                "episode_index",
                f"episode {index} has {len(rows)} rows, meta/episodes length says {row['length']}",
            )
        sub = table.take(pa.array(rows))
        frame_index = sub.column("frame_index").to_numpy()
        order = np.argsort(frame_index, kind="stable")
        sub = sub.take(pa.array(order))
        frame_index = frame_index[order]
        if not np.array_equal(frame_index, np.arange(len(rows))):
            raise DatasetError(path, "frame_index", f"episode {index}: expected 0..{len(rows) - 1}")
        timestamps = sub.column("timestamp").to_numpy().astype(np.float64)
        bad = np.abs(timestamps - frame_index / self.fps) > self.tolerance_s
        if bad.any():
            t = int(np.flatnonzero(bad)[0])
            raise DatasetError(
                path,
                "timestamp",
                f"episode {index} frame {t}: {timestamps[t]:.6f} s is not frame_index / fps = {t / self.fps:.6f} s",
            )
        return path, sub

    def _read_episode(self, row: dict[str, Any]) -> Episode:
        path, sub = self._episode_table(row)
        index, length = row["episode_index"], row["length"]
        columns: dict[str, np.ndarray] = {}
        frames: dict[str, np.ndarray] = {}
        for key in sub.column_names:
            if key == "__index_level_0__":
                continue
            ft = self.features[key]
            if ft["dtype"] == "image":
                frames[key] = _decode_pngs(sub.column(key).to_pylist(), path, key, ft["shape"], index)
            else:
                columns[key] = _column_array(sub.column(key), ft, path, key)
        for key in self.video_keys:
            shape = tuple(self.features[key]["shape"])
            video = decode_video(
                self._video_path(row, key),
                key,
                float(row[f"videos/{key}/from_timestamp"]),
                length,
                self.fps,
                self.tolerance_s,
            )
            if video.shape[1:] != shape:
                raise DatasetError(
                    self._video_path(row, key),
                    key,
                    f"frames are {video.shape[1:]}, info.json declares {shape}",
                )
            frames[key] = video
        task_index = int(columns["task_index"][0])
        if not 0 <= task_index < len(self.tasks):
            raise DatasetError(path, "task_index", f"{task_index} out of range for {len(self.tasks)} tasks")
        meta = {k: v for k, v in row.items() if k != "_file"}
        sidecar = self._read_sidecar(index)
        boxes, wrist_boxes = (self._sidecar_boxes(sidecar, field, index, length)
                              for field in ("object_boxes", "wrist_object_boxes"))
        return Episode(
            index=index,
            task=self.tasks[task_index],
            length=length,
            frames=frames,
            columns=columns,
            meta=meta,
            script=None if sidecar is None else sidecar.get("script"),
            object_boxes=boxes,
            wrist_object_boxes=wrist_boxes,
            sidecar=sidecar,
        )

    def _sidecar_boxes(self, sidecar: dict[str, Any] | None, field: str, index: int,
                       length: int) -> list[dict[str, tuple[int, int, int, int]]] | None:
        """The sidecar's per-frame boxes under ``field`` (None when it has none), one dict per frame."""
        if sidecar is None or field not in sidecar:
            return None
        boxes = [{k: tuple(v) for k, v in d.items()} for d in sidecar[field]]
        if len(boxes) != length:
            raise DatasetError(self.root / L.SCRIPT_PATH.format(episode_index=index), field,
                               f"{len(boxes)} entries for an episode of {length} frames")
        return boxes

    def _read_sidecar(self, index: int) -> dict[str, Any] | None:
        path = self.root / L.SCRIPT_PATH.format(episode_index=index)
        if not path.exists():
            return None
        return _read_json(path)

    # -- normalisation statistics -------------------------------------------------------------------------
    def _load_or_compute_norm_stats(self) -> dict[str, NormStats]:
        path = self.root / L.NORM_STATS_PATH
        keys = (self.action_key, self.state_key)
        if path.exists():
            saved = _read_json(path)
            if saved.get("total_frames") == self.num_frames and all(k in saved.get("features", {}) for k in keys):
                try:
                    return {k: NormStats.from_dict(saved["features"][k]) for k in keys}
                except ValueError as exc:
                    raise DatasetError(path, "features", str(exc)) from exc
            log.info("%s is out of date (dataset changed); recomputing", path)
        samples: dict[str, list[np.ndarray]] = {k: [] for k in keys}
        for data_path in sorted({self._data_path(r) for r in self._episodes}):
            table = pq.read_table(data_path, columns=list(keys))
            for k in keys:
                samples[k].append(
                    _column_array(table.column(k), self.features[k], data_path, k).reshape(table.num_rows, -1)
                )
        stats = {k: NormStats.from_samples(np.concatenate(v)) for k, v in samples.items()}
        record = {"total_frames": self.num_frames, "features": {k: s.to_dict() for k, s in stats.items()}}
        try:
            atomic_write_json(path, record, indent=2, end="\n", fsync=True)
        except OSError as exc:  # a read-only user dataset: keep them in memory
            log.warning("cannot store normalisation stats at %s (%s); computed in memory only", path, exc)
        return stats


def _read_json(path: Path) -> dict[str, Any]:
    if not path.exists():
        raise DatasetError(path, None, "file is missing")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DatasetError(path, None, f"not valid JSON: {exc}") from exc
    if not isinstance(data, dict):
        raise DatasetError(path, None, "expected a JSON object")
    return data


def _read_parquet(path: Path) -> pa.Table:
    if not path.exists():
        raise DatasetError(path, None, "file is missing")
    try:
        return pq.read_table(path)
    except (pa.ArrowException, OSError) as exc:
        raise DatasetError(path, None, f"cannot read parquet: {exc}") from exc


def _column_array(column: pa.ChunkedArray, ft: dict[str, Any], path: Path, key: str) -> np.ndarray:
    """A data column as a numpy array of the declared shape (T, *shape) or (T,) for [1]-shaped features."""
    if ft["dtype"] == "string":
        return np.array(column.to_pylist(), dtype=object)
    values = column.to_pylist()
    try:
        arr = np.asarray(values, dtype=np.dtype(ft["dtype"]))
    except (ValueError, TypeError) as exc:
        raise DatasetError(path, key, f"values are not {ft['dtype']} of shape {ft['shape']}: {exc}") from exc
    shape = tuple(ft["shape"])
    if shape == (1,) and arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    want = (len(values),) if shape == (1,) else (len(values), *shape)
    if arr.shape != want:
        raise DatasetError(path, key, f"values have shape {arr.shape[1:]}, info.json declares {list(shape)}")
    return arr


def _decode_pngs(cells: list[Any], path: Path, key: str, shape: list[int], episode: int) -> np.ndarray:
    out = []
    for t, cell in enumerate(cells):
        data = cell.get("bytes") if isinstance(cell, dict) else None
        if not data:
            raise DatasetError(path, key, f"episode {episode} frame {t}: no embedded image bytes")
        try:
            with Image.open(io.BytesIO(data)) as im:
                arr = np.asarray(im.convert("RGB"))
        except (UnidentifiedImageError, OSError, SyntaxError) as exc:
            raise DatasetError(path, key, f"episode {episode} frame {t}: corrupt image ({exc})") from exc
        if list(arr.shape) != list(shape):
            raise DatasetError(path, key, f"episode {episode} frame {t}: image {arr.shape}, declared {shape}")
        out.append(arr)
    return np.stack(out)
