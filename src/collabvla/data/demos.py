"""Demo episodes as the training-data pipeline sees them, and the ``Recipe`` of one training sample.

A ``Demo`` is one decoded episode of a LeRobot v3 dataset (``collabvla collect`` output or a user's), with its
frames resized to ``config.image_size`` and its actions / proprioception normalised to [-1, 1] with the
``NormStats`` pooled over all the datasets of a mixture. Ours also carry the expert annotations (plan string,
subgoal index, ask event), the hidden script and per-frame object boxes; a user's dataset has none of those
and gets its task string as the plan.

A ``Recipe`` says how to build one ``Sample`` from the demos (which frames, which goal, which reflection):
cheap to store and pickle, so a ``StageDataset`` holds one recipe per sample and decodes nothing at
``__getitem__``. Every augmentation module (goals, reflection, scene_qa) emits recipes.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from PIL import Image

from collabvla.data import lerobot_layout as L
from collabvla.data.lerobot_reader import Episode, LeRobotEpisodes
from collabvla.data.norm_stats import MODES as NORM_MODES
from collabvla.data.norm_stats import NormStats

if TYPE_CHECKING:  # pragma: no cover
    from collabvla.data.data_config import DataConfig

REACHING, HOLDING = 1, 2  # Demo.phase values
GRIPPER_DIM = -1  # Collab-Sim actions are [dx, dy, dz, g] (g < 0: closed), both robots (docs/sim.md)


@dataclass
class Demo:
    """One episode, decoded once and kept in memory (frames are (T, S, S, 3) uint8 at the config's size)."""

    key: str  # "<dataset folder name>/<episode index>": unique within a mixture
    root: str
    index: int
    instruction: str
    frames: np.ndarray  # (T, S, S, 3) uint8
    proprio: np.ndarray  # (T, proprio_dim) float32 in [-1, 1]
    actions: np.ndarray  # (T, action_dim) float32 in [-1, 1]
    raw_gripper: np.ndarray  # (T,) the unnormalised gripper command (sign: open/closed)
    plans: list[str]
    subgoal_index: np.ndarray  # (T,) int
    ask: np.ndarray  # (T,) bool: the expert asks at this frame
    questions: list[str]
    answers: list[str]
    family: str = ""
    variant: str = ""
    seed: int | None = None
    success: bool = True
    subgoal_fraction: float = 1.0
    script: dict[str, Any] | None = None
    boxes: list[dict[str, tuple[int, int, int, int]]] | None = None  # per frame, at the resized scale
    # a fault of the episode ("drop", "drop2": injected; "miss": of the expert's plan; ``collabvla.sim.faults``)
    fault: str | None = None
    # (T,) int: failures of the frame's subgoal noticed before it ("drop2": 1 after the first drop, 2 after the
    # second); None when the dataset does not say (zero everywhere)
    failures: np.ndarray | None = None
    # (T, S, S, 3) uint8: the wrist camera's frames (``observation.images.wrist``), resized as ``frames``; only
    # with ``load_demos(wrist_camera=True)``, else None
    wrist_frames: np.ndarray | None = None
    # per frame, the object boxes in the wrist frames, at their resized scale (``collect --wrist-camera``
    # records them); None when not loaded or not recorded
    wrist_boxes: list[dict[str, tuple[int, int, int, int]]] | None = None

    @property
    def length(self) -> int:
        return int(self.frames.shape[0])

    @property
    def imitable(self) -> bool:
        """Whether the episode is a demo to imitate: it succeeded, and no fault was injected (a faulted episode's
        recorded actions are the executed ones, forced gripper openings included), or its fault was a "miss" the
        expert noticed and recovered from (then only its frames outside ``fault_frames`` are imitated)."""
        if self.fault == "miss":
            return self.success and bool(self.fault_frames.any())
        return self.success and self.fault is None

    @functools.cached_property
    def fault_frames(self) -> np.ndarray:
        """(T,) bool: the frames of a "miss" demo's missed attempt, not to imitate: the frames of the subgoal whose
        failure the expert noticed, up to the notice (its approach to the wrong place and the empty close); all
        False for any other demo, and for a miss the expert never noticed (then ``imitable`` is False)."""
        out = np.zeros(self.length, bool)
        onsets = self.failure_onsets(1)
        if self.fault != "miss" or not onsets:
            return out
        onset = onsets[0]
        same = self.subgoal_index[:onset] == self.subgoal_index[onset]
        out[:onset] = same & (self.failures[:onset] == 0)
        return out

    def imitable_frame(self, t: int, k: int = 1) -> bool:
        """Whether frame ``t`` is one to imitate with a chunk of ``k`` actions: the demo is ``imitable`` and no
        action of the chunk (frames t .. t+k-1) belongs to a missed attempt (``fault_frames``)."""
        return self.imitable and not self.fault_frames[t : t + k].any()

    def failures_at(self, t: int) -> int:
        """Failures of frame ``t``'s subgoal noticed before frame ``t`` (0 without the annotation)."""
        return 0 if self.failures is None else int(self.failures[t])

    def failure_onsets(self, count: int) -> list[int]:
        """The frames at which a subgoal's ``count``-th failure is first counted (the frame just after it)."""
        if self.failures is None:
            return []
        return [
            t
            for t in range(self.length)
            if self.failures[t] == count
            and (t == 0 or self.failures[t - 1] < count or self.subgoal_index[t - 1] != self.subgoal_index[t])
        ]

    @property
    def ask_frames(self) -> list[int]:
        return [int(t) for t in np.flatnonzero(self.ask)]

    @property
    def ambiguity(self) -> dict[str, Any] | None:
        return (self.script or {}).get("ambiguity") or None

    @property
    def objects(self) -> list[dict[str, Any]]:
        objs = (self.script or {}).get("objects") or []
        return [o for o in objs if isinstance(o, dict) and "name" in o]

    @property
    def subgoals(self) -> list[dict[str, Any]]:
        subs = (self.script or {}).get("subgoals") or []
        return [s for s in subs if isinstance(s, dict) and "text" in s]

    def subgoal(self, t: int) -> dict[str, Any] | None:
        subs = self.subgoals
        i = int(self.subgoal_index[t])
        return subs[i] if 0 <= i < len(subs) else None

    def gripper_closed(self, t: int) -> bool:
        return bool(self.raw_gripper[t] < 0)

    @functools.cached_property
    def phase(self) -> np.ndarray:
        """Per frame: ``REACHING`` for the subgoal's item (gripper open, before the subgoal's first close),
        ``HOLDING`` it (gripper closed), or 0 (ask frames, after letting go)."""
        out = np.zeros(self.length, np.int8)
        closed = self.raw_gripper < 0
        for i in np.unique(self.subgoal_index):
            closed_once = False
            for t in np.flatnonzero(self.subgoal_index == i):
                closed_once = closed_once or bool(closed[t])
                if not self.ask[t]:
                    out[t] = HOLDING if closed[t] else REACHING if not closed_once else 0
        return out

    def action_chunk(self, t: int, k: int) -> np.ndarray:
        """Actions t .. t+k-1; past the episode's end the last action is repeated (LeRobot's padding)."""
        idx = np.minimum(np.arange(t, t + k), self.length - 1)
        return self.actions[idx]

    def next_plan(self, t: int) -> str:
        """The first plan after frame t that differs from frame t's (or frame t's own at the end)."""
        for u in range(t + 1, self.length):
            if self.plans[u] != self.plans[t]:
                return self.plans[u]
        return self.plans[t]


@dataclass(frozen=True)
class ImageRef:
    """An image a recipe uses: frame ``t`` of demo ``demo``, optionally only the pixel box ``crop``."""

    demo: int
    t: int
    crop: tuple[int, int, int, int] | None = None


@dataclass(frozen=True)
class Paste:
    """An edit of the [NOW] frame: a copy of the object in ``box`` recoloured to ``rgb``, pasted at ``at``."""

    box: tuple[int, int, int, int]
    at: tuple[int, int]  # (x0, y0) of the pasted copy
    rgb: tuple[int, int, int]


@dataclass(frozen=True)
class Recipe:
    """How to build one training ``Sample`` (see the module docstring).

    ``past``: the [PAST] frame (None: the episode's first frame, o^t is used). ``actions``: ``"chunk"`` the
    demo's next ``chunk_size`` actions; ``"perturbed"`` that chunk perturbed (a failure's action trace, seeded
    by ``noise_seed``); ``"zeros"`` none recorded (LLaVA data). ``llava``: index of a LLaVA item, whose image
    then replaces the frame; ``dialogue``: index of a ready-made dialogue-log sample. ``info``: provenance for
    tests and ``collabvla data inspect``.
    """

    source: str
    demo: int
    t: int
    goal_text: str
    reflection: str
    ask: int = 0
    past: ImageRef | None = None
    goal_images: tuple[ImageRef, ...] = ()
    human_tip: str | None = None
    actions: str = "chunk"
    noise_seed: int = 0
    paste: Paste | None = None
    llava: int | None = None
    dialogue: int | None = None  # index of a dialogue-log sample (``data.dialogue``), which is then the sample
    info: dict[str, Any] = field(default_factory=dict, compare=False, hash=False)


@dataclass
class Context:
    """What the recipe makers need: the demos, the config's sizes, the data options and the mixture seed."""

    demos: list[Demo]
    chunk_size: int
    image_size: int
    data: DataConfig
    past_gap: int  # env steps from [PAST] to [NOW]: the model config's execute_steps (what the runtime executes)
    seed: int = 0

    def rng(self, *salt: int) -> np.random.Generator:
        """A generator that depends only on the seed and ``salt`` (e.g. a kind id, demo and frame)."""
        return np.random.default_rng([int(self.seed), *(int(s) for s in salt)])

    def past(self, d: int, t: int) -> ImageRef | None:
        """The usual [PAST] frame of frame ``t``: ``past_gap`` steps back, the runtime's previous step (None at the
        start)."""
        u = t - self.past_gap
        return ImageRef(d, u) if u >= 0 else None


# ---------------------------------------------------------------------------------------------- loading
def resize_frames(frames: np.ndarray, size: int) -> np.ndarray:
    if frames.shape[1] == size and frames.shape[2] == size:
        return frames
    return np.stack([np.asarray(Image.fromarray(f).resize((size, size), Image.BILINEAR)) for f in frames])


def _scale_boxes(boxes, sx: float, sy: float) -> list[dict[str, tuple[int, int, int, int]]]:
    return [
        {k: (int(b[0] * sx), int(b[1] * sy), int(np.ceil(b[2] * sx)), int(np.ceil(b[3] * sy))) for k, b in d.items()}
        for d in boxes
    ]


def pool_norm_stats(stats: list[NormStats]) -> NormStats:
    """Exact statistics of the union of several datasets' samples (count-weighted mean and variance)."""
    if not stats:
        raise ValueError("pool_norm_stats: no statistics")
    counts = np.array([s.count for s in stats], dtype=np.float64)
    w = counts[:, None] / counts.sum()
    means = np.stack([s.mean for s in stats])
    mean = (w * means).sum(0)
    var = (w * (np.stack([s.std for s in stats]) ** 2 + (means - mean) ** 2)).sum(0)
    return NormStats(
        min=np.stack([s.min for s in stats]).min(0),
        max=np.stack([s.max for s in stats]).max(0),
        mean=mean,
        std=np.sqrt(np.maximum(var, 0.0)),
        count=int(counts.sum()),
    )


def _dataset_stamp(root: Path) -> tuple[str, float, int]:
    info = root / L.INFO_PATH
    st = os.stat(info) if info.exists() else None
    return (str(root.resolve()), st.st_mtime if st else 0.0, st.st_size if st else 0)


@functools.lru_cache(maxsize=16)
def _decoded(stamp: tuple[str, float, int]) -> tuple[LeRobotEpisodes, tuple[Episode, ...]]:
    """Decode every episode of a dataset once per process (keyed by its path and info.json's stamp)."""
    ds = LeRobotEpisodes(stamp[0])
    return ds, tuple(ds)


def open_dataset(root: str | Path) -> tuple[LeRobotEpisodes, tuple[Episode, ...]]:
    """The dataset at ``root`` and all its decoded episodes (cached: decoding happens once per process)."""
    return _decoded(_dataset_stamp(Path(root)))


def main_camera(camera_keys: list[str]) -> str:
    """The camera whose frames a demo is made of: the first one that is not the wrist camera (or the only one)."""
    return next((k for k in camera_keys if k != L.WRIST_KEY), camera_keys[0])


def _strings(episode: Episode, key: str, default: str) -> list[str]:
    col = episode.columns.get(key)
    if col is None:
        return [default] * episode.length
    return [str(v) if v is not None else "" for v in col]


def _failures(episode: Episode) -> np.ndarray | None:
    """The sidecar's per-frame ``subgoal_failures`` (``collabvla collect`` writes it), or None."""
    values = (episode.sidecar or {}).get("subgoal_failures")
    if values is None:
        return None
    if len(values) != episode.length:
        raise ValueError(
            f"episode {episode.index}: subgoal_failures has {len(values)} entries for {episode.length} frames"
        )
    return np.asarray(values, dtype=np.int64)


def data_norm_stats(roots: list[Path]) -> dict[str, NormStats]:
    """The action and proprio statistics pooled over the datasets at ``roots`` (``{"action", "proprio"}``)."""
    found: dict[str, list[NormStats]] = {"action": [], "proprio": []}
    for root in roots:
        ds, _ = open_dataset(root)
        found["action"].append(ds.norm_stats[ds.action_key])
        found["proprio"].append(ds.norm_stats[ds.state_key])
    return {k: pool_norm_stats(v) for k, v in found.items()}


def outside_range(model: dict[str, NormStats], data: dict[str, NormStats], slack: float = 0.25) -> list[str]:
    """Where ``data``'s values leave ``model``'s min/max range by more than ``slack`` of its span (one entry per
    feature and dimension, e.g. ``"proprio[2]: 0.31..0.72 against 0.30..0.55"``); empty when it covers them.
    New data read in a trained model's units lies in [-1 - 2 slack, 1 + 2 slack] after normalisation."""
    problems = []
    for key in ("action", "proprio"):
        m, d = model[key], data[key]
        span = np.maximum(m.max - m.min, 1e-8)
        for i in np.flatnonzero((m.min - d.min > slack * span) | (d.max - m.max > slack * span)):
            problems.append(f"{key}[{i}]: {d.min[i]:.3g}..{d.max[i]:.3g} against {m.min[i]:.3g}..{m.max[i]:.3g}")
    return problems


def load_demos(
    roots: list[Path],
    image_size: int,
    proprio_dim: int,
    action_dim: int,
    camera: str | None = None,
    stats: dict[str, NormStats] | None = None,
    proprio_normalization: str = "min_max",
    wrist_camera: bool = False,
    proprio_keep: Sequence[int] = (),
) -> tuple[list[Demo], dict[str, NormStats]]:
    """Every episode of ``roots`` as ``Demo``s, normalised with the statistics pooled over the roots, or with
    ``stats`` (``{"action", "proprio"}``) when given: a trained model's own, so that a subset of its training data
    is read in the units the model was trained in (the given statistics' own ``mode`` then applies).

    ``proprio_normalization`` (``DataConfig.proprio_normalization``): the proprio's bounds when the statistics
    are computed here, ``"min_max"`` (pooled exactly from the datasets' statistics) or ``"quantile"`` (the 1st and
    99th percentiles of every frame of ``roots`` together, ``NormStats.from_samples``). Actions always use min/max.
    ``proprio_keep`` (``DataConfig.proprio_keep``): when the statistics are computed here, the proprio dimensions
    passed on (``NormStats.keeping``; the others read 0); ``()``: all. Given ``stats`` keep their own.

    ``camera``: the camera feature whose frames are ``Demo.frames``; when None (or not in a dataset), the dataset's
    first camera other than the wrist camera (so a dataset that also records the wrist gives the same frames).
    ``wrist_camera``: also read the wrist camera (``observation.images.wrist``, ``collabvla collect --wrist-camera``)
    into ``Demo.wrist_frames``, resized as the frames.

    Raises ``ValueError`` naming the dataset and the field when its action or proprio size differs from the
    config's (``config.action_dim`` / ``config.proprio_dim``), it has no camera, or ``wrist_camera`` is set and it
    has no wrist camera.
    """
    opened = [(root, *open_dataset(root)) for root in roots]
    for root, ds, _ in opened:
        a, p = ds.norm_stats[ds.action_key], ds.norm_stats[ds.state_key]
        if a.dim != action_dim:
            raise ValueError(
                f"{root}: feature '{ds.action_key}' has {a.dim} dims but config.action_dim is {action_dim}"
            )
        if p.dim != proprio_dim:
            raise ValueError(
                f"{root}: feature '{ds.state_key}' has {p.dim} dims but config.proprio_dim is {proprio_dim} "
                f"(build the config with proprio_dim={p.dim})"
            )
        if not ds.camera_keys:
            raise ValueError(f"{root}: no camera feature (dtype video or image) in meta/info.json")
        if wrist_camera and L.WRIST_KEY not in ds.camera_keys:
            raise ValueError(
                f"{root}: no wrist camera feature '{L.WRIST_KEY}' in meta/info.json (cameras: "
                f"{', '.join(ds.camera_keys)}); collect the dataset with `collabvla collect --wrist-camera`"
            )
    if proprio_normalization not in NORM_MODES:
        raise ValueError(f"proprio_normalization: expected one of {NORM_MODES}, got {proprio_normalization!r}")
    pooled = data_norm_stats(roots)
    if proprio_normalization == "quantile" and stats is None:  # percentiles do not pool: read every frame
        pooled["proprio"] = NormStats.from_samples(np.concatenate([
            np.asarray(ep.columns[ds.state_key], dtype=np.float64).reshape(ep.length, -1)
            for _, ds, episodes in opened for ep in episodes
        ]), mode="quantile")
    if proprio_keep and stats is None:
        pooled["proprio"] = pooled["proprio"].keeping(proprio_keep)
    if stats is not None:
        for key in ("action", "proprio"):
            if key not in stats or stats[key].dim != pooled[key].dim:
                raise ValueError(f"stats: expected {key!r} statistics of {pooled[key].dim} dims")
        pooled = {"action": stats["action"], "proprio": stats["proprio"]}
    demos: list[Demo] = []
    for root, ds, episodes in opened:
        cam = camera if camera in ds.camera_keys else main_camera(ds.camera_keys)
        for ep in episodes:
            raw = ep.frames[cam]
            frames = resize_frames(raw, image_size)
            wrist = resize_frames(ep.frames[L.WRIST_KEY], image_size) if wrist_camera else None
            wrist_boxes = None
            if wrist_camera and ep.wrist_object_boxes is not None:
                shape = ep.frames[L.WRIST_KEY].shape
                wrist_boxes = _scale_boxes(ep.wrist_object_boxes, image_size / shape[2], image_size / shape[1])
            actions_raw = np.asarray(ep.columns[ds.action_key], dtype=np.float32).reshape(ep.length, -1)
            proprio_raw = np.asarray(ep.columns[ds.state_key], dtype=np.float32).reshape(ep.length, -1)
            boxes = None
            if ep.object_boxes is not None:
                boxes = _scale_boxes(ep.object_boxes, image_size / raw.shape[2], image_size / raw.shape[1])
            meta = ep.meta
            ask_col = ep.columns.get(L.ASK_KEY)
            sub_col = ep.columns.get(L.SUBGOAL_KEY)
            demos.append(
                Demo(
                    key=f"{root.name}/{ep.index}",
                    root=str(root),
                    index=ep.index,
                    instruction=ep.task,
                    frames=frames,
                    proprio=pooled["proprio"].normalize(proprio_raw),
                    actions=pooled["action"].normalize(actions_raw),
                    raw_gripper=actions_raw[:, GRIPPER_DIM].copy(),
                    plans=[p or ep.task for p in _strings(ep, L.PLAN_KEY, ep.task)],
                    subgoal_index=(np.zeros(ep.length, int) if sub_col is None else np.asarray(sub_col, int)),
                    ask=np.zeros(ep.length, bool) if ask_col is None else np.asarray(ask_col, bool),
                    questions=_strings(ep, L.QUESTION_KEY, ""),
                    answers=_strings(ep, L.ANSWER_KEY, ""),
                    family=str(meta.get("collabvla/family", "")),
                    variant=str(meta.get("collabvla/variant", "")),
                    seed=None if meta.get("collabvla/seed") is None else int(meta["collabvla/seed"]),
                    success=bool(meta.get("collabvla/success", True)),
                    subgoal_fraction=float(meta.get("collabvla/subgoal_fraction", 1.0)),
                    script=ep.script,
                    boxes=boxes,
                    fault=(ep.sidecar or {}).get("fault"),
                    failures=_failures(ep),
                    wrist_frames=wrist,
                    wrist_boxes=wrist_boxes,
                )
            )
    return demos, pooled
