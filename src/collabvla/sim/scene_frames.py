"""Scene frames: new scenes with the arm driven around the subgoal's item, labelled from simulator state (our addition).

What ``collabvla scene-frames`` writes and stage 1 reads through ``DataConfig.keypoint_scenes``
(``collabvla.data.scene_frames``). The action expert's conv reader learns where the subgoal's item is (L_kp) from
the demos' frames, which show the gripper low only over the item and only the scenes collected; on the states a
trained policy visits (the arm beside the item, or between the camera and it) and on new scenes it lands far
from the item (docs/benchmark.md, "The reader on the states the policy visits"). Here every scene is new (one
reset per seed, apart from the collections' seeds) and the arm is driven, with no expert, towards random points
around the first subgoal's item (1.5-10 cm to its side, 1-12 cm above its top, the gripper open or closed): the
item is seen with the arm beside it, above it and in front of it. Each recorded frame keeps the image and the
image-plane centres of the item and the subgoal's target (the projected boxes' centres, as the demos' keypoint
labels), the other objects' centres, the instruction and the family. Scenes with an ambiguity (the instruction
cannot say which item) and families whose item has no box (the drawer's knob) are skipped.

File format (``.npz``): ``images`` (N, S, S, 3) uint8; ``item`` and ``target`` (N, 3) rows ``[x, y, visible]``
in [-1, 1]; ``others`` (N, MAX_OTHERS, 3) padded with zero rows; ``instruction`` and ``family`` (N,) strings.
Scene ``s`` of family ``f`` draws its reaches from ``numpy.random.default_rng((s, TASKS.index(f)))``, so a file
is the same whatever the number of workers.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from collabvla.data.keypoint_targets import box_centre
from collabvla.sim.collect import init_worker
from collabvla.sim.names import TASKS
from collabvla.sim.random_start import step_towards

REACHES = 3  # reaches per scene
REACH_STEPS = 6  # control steps per reach; the frames after steps 2..6 are recorded
APPROACH_STEPS = 15  # at most, unrecorded, from the rest pose to the first reach's point
MAX_OTHERS = 12
SCENES_PER_JOB = 10  # scenes one worker renders in one environment before it hands them back
ARRAY_KEYS = ("item", "target", "others")


@dataclass(frozen=True)
class SceneFramesConfig:
    """``tasks``: the families; ``scenes``: seeds per family, from ``seed``; ``workers``: render processes."""

    tasks: tuple[str, ...]
    scenes: int
    seed: int = 70_000
    image_size: int = 64
    workers: int = 1

    def __post_init__(self) -> None:
        unknown = [t for t in self.tasks if t not in TASKS]
        if not self.tasks or unknown:
            raise ValueError(f"tasks: expected some of {', '.join(TASKS)}, got {list(self.tasks)}")
        if self.scenes < 1 or self.workers < 1:
            raise ValueError(f"scenes and workers: expected >= 1, got {self.scenes} and {self.workers}")


def reach_point(base, item: str, rng: np.random.Generator) -> np.ndarray:
    """A random point 1.5-10 cm beside the item and 1-12 cm above its top."""
    angle, radius = rng.uniform(0, 2 * np.pi), rng.uniform(0.015, 0.10)
    pos = base.object_position(item)
    return np.array([pos[0] + radius * np.cos(angle), pos[1] + radius * np.sin(angle),
                     base.object_top_z(item) + rng.uniform(0.01, 0.12)])


def drive(env, subgoal, goal: np.ndarray, gripper: float, steps: int, record: bool) -> list[dict]:
    """Move the tool centre point towards ``goal`` for ``steps`` control steps (unrecorded: until within 2 cm)
    and return the labelled frames after its second step on where ``subgoal``'s item has a box."""
    base, size, rows = env.unwrapped, env.unwrapped.image_size, []
    for step in range(steps):
        if not record and float(np.linalg.norm(goal - base.tcp_position())) < 0.02:
            break
        obs = step_towards(env, goal, gripper)
        boxes = base.object_boxes()
        if not record or step < 1 or subgoal.object not in boxes:
            continue
        others = [[*box_centre(b, size), 1.0] for n, b in boxes.items() if n not in (subgoal.object, subgoal.target)]
        rows.append({
            "image": obs["image"],
            "item": [*box_centre(boxes[subgoal.object], size), 1.0],
            "target": [*box_centre(boxes[subgoal.target], size), 1.0] if subgoal.target in boxes else [0.0, 0.0, 0.0],
            "others": (others + [[0.0, 0.0, 0.0]] * MAX_OTHERS)[:MAX_OTHERS],
        })
    return rows


def render_scenes(task: str, seeds: list[int], image_size: int) -> tuple[int, list[dict]]:
    """The labelled frames of the scenes ``seeds`` of ``task`` (in seed order) and how many scenes were used."""
    from collabvla.sim import make

    env = make(task, variant="mix", seed=seeds[0], image_size=image_size)
    base, rows, used = env.unwrapped, [], 0
    try:
        for seed in seeds:
            env.reset(seed=seed)
            script = base.hidden_script
            subgoal = script.subgoals[0]
            if script.ambiguity is not None or subgoal.object not in base.actors:
                continue
            used += 1
            rng = np.random.default_rng((seed, TASKS.index(task)))
            # unrecorded: the arm comes from its rest pose to the first point (Fetch's rest is far from the table)
            drive(env, subgoal, reach_point(base, subgoal.object, rng), 1.0, APPROACH_STEPS, record=False)
            for _ in range(REACHES):
                gripper = float(rng.choice([1.0, -1.0]))
                for row in drive(env, subgoal, reach_point(base, subgoal.object, rng), gripper, REACH_STEPS,
                                 record=True):
                    rows.append({**row, "instruction": script.instruction, "family": task})
    finally:
        env.close()
    return used, rows


def _job(args: tuple[str, list[int], int]) -> tuple[int, list[dict]]:
    return render_scenes(*args)


def scene_frames(config: SceneFramesConfig, on_job: Callable[[int], None] | None = None) -> dict[str, np.ndarray]:
    """Render every family's scenes (``config.workers`` processes) into the file format's arrays, families in
    ``config.tasks`` order and scenes in seed order. ``on_job(scenes)`` is called as each job of scenes ends."""
    seeds = list(range(config.seed, config.seed + config.scenes))
    jobs = [(task, seeds[i:i + SCENES_PER_JOB], config.image_size)
            for task in config.tasks for i in range(0, len(seeds), SCENES_PER_JOB)]
    rows: list[dict] = []

    def take(result: tuple[int, list[dict]], job: tuple[str, list[int], int]) -> None:
        rows.extend(result[1])
        if on_job is not None:
            on_job(len(job[1]))

    if config.workers == 1:
        for job in jobs:
            take(_job(job), job)
    else:
        pool = mp.get_context("spawn").Pool(config.workers, initializer=init_worker)
        try:
            for job, result in zip(jobs, pool.imap(_job, jobs), strict=True):  # in order, whoever finishes first
                take(result, job)
            pool.close()
            pool.join()
        finally:
            pool.terminate()
    if not rows:
        raise ValueError(f"no frame recorded for {', '.join(config.tasks)}: every scene ambiguous, or no item "
                         "with a box (the drawer's knob has none)")
    return {
        "images": np.stack([r["image"] for r in rows]),
        **{k: np.array([r[k] for r in rows], np.float32) for k in ARRAY_KEYS},
        "instruction": np.array([r["instruction"] for r in rows]),
        "family": np.array([r["family"] for r in rows]),
    }


def save_scene_frames(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write ``arrays`` to ``path`` (``.npz``, compressed) atomically: a crash leaves the old file or none."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)
