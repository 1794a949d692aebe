"""The LeRobot v3.0 on-disk layout: file paths and the ``features`` schema (files are written with ``collabvla.io``).

Read off lerobot 0.6.1 (``lerobot/datasets/utils.py``, ``feature_utils.py``); see docs/data.md::

    meta/info.json                      codebase_version "v3.0", fps, features, totals, path templates
    meta/stats.json                     min/max/mean/std/count per numeric feature (images per channel)
    meta/tasks.parquet                  task strings as the pandas index "task", column task_index
    meta/episodes/chunk-000/file-000.parquet   one row per episode: length, tasks, where its rows/frames are
                                        (+ ours, which LeRobot keeps and ignores: collabvla/family,
                                        collabvla/variant, collabvla/seed, collabvla/success,
                                        collabvla/subgoal_fraction)
    data/chunk-XXX/file-YYY.parquet     one row per frame, columns exactly the non-video features
    videos/<camera key>/chunk-XXX/file-YYY.mp4   camera streams (``dtype: "video"``), one folder per camera:
                                        observation.images.front, and observation.images.wrist when the
                                        episodes carry the wrist camera (``collabvla collect --wrist-camera``)
    meta/scripts/episode_NNNNNN.json    ours: the hidden script, episode meta and object boxes
"""

from __future__ import annotations

from typing import Any

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000  # files per chunk folder (LeRobot's DEFAULT_CHUNK_SIZE)
DATA_FILES_SIZE_IN_MB = 100
VIDEO_FILES_SIZE_IN_MB = 200

INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_DIR = "meta/episodes"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
SCRIPT_PATH = "meta/scripts/episode_{episode_index:06d}.json"
NORM_STATS_PATH = "meta/norm_stats.json"  # ours: NormStats of action/proprio, computed once by the reader

# the five columns every LeRobot frame has
DEFAULT_FEATURES: dict[str, dict[str, Any]] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}

# our feature keys
CAMERA_KEY_PREFIX = "observation.images."
WRIST_CAMERA = "wrist"  # the camera on the gripper (``StepRecord.wrist_image``), beside the writer's main camera
STATE_KEY = "observation.state"  # proprioception p^t
ACTION_KEY = "action"
# per-frame training annotations from the scripted experts (string/int/bool columns)
PLAN_KEY = "plan"  # the current subgoal as a short plan string
SUBGOAL_KEY = "subgoal_index"
ASK_KEY = "ask"  # the expert asks at this frame
QUESTION_KEY = "question"  # "" where it does not ask
ANSWER_KEY = "answer"  # the simulated human's answer, "" where nobody was asked

NUMERIC_DTYPES = {
    "float16",
    "float32",
    "float64",
    "int8",
    "int16",
    "int32",
    "int64",
    "uint8",
    "uint16",
    "uint32",
    "uint64",
    "bool",
}
VISUAL_DTYPES = {"video", "image"}
KNOWN_DTYPES = NUMERIC_DTYPES | VISUAL_DTYPES | {"string"}


def chunk_and_file(index: int, chunks_size: int = CHUNKS_SIZE) -> dict[str, int]:
    """Our files hold one episode each: episode ``index`` lives in chunk ``index // chunks_size``."""
    return {"chunk_index": index // chunks_size, "file_index": index % chunks_size}


def camera_key(camera: str) -> str:
    """The feature key of camera ``camera``: ``observation.images.<camera>``."""
    return CAMERA_KEY_PREFIX + camera


WRIST_KEY = camera_key(WRIST_CAMERA)  # "observation.images.wrist"


def camera_feature(dtype: str, height: int, width: int, video_info: dict[str, Any] | None = None) -> dict:
    """A camera feature; LeRobot stores camera shapes as [H, W, C]."""
    feature: dict[str, Any] = {
        "dtype": dtype,
        "shape": [height, width, 3],
        "names": ["height", "width", "channels"],
    }
    if video_info is not None:
        feature["info"] = video_info
    return feature
