"""Frames of new scenes with the arm reaching somewhere near the subgoal's item, labelled from simulator state.

    .venv/bin/python scripts/scene_frames.py --task pick_item put_carrot_on_plate --scenes 200 --seed 70000 \
        --out runs/scenes.npz

A probe of what the action expert's conv reader lacks (docs/benchmark.md, "The reader on the states the policy
visits"): on the states a trained policy visits (the arm low beside the item, or in front of it) its keypoint 0
lands twice as far from the item as on demo frames, and on new scenes it is off more than on its training
scenes. The scripted demos show the gripper low only over the item, and only the ~800 scenes collected. Here
every scene is new (one reset per seed, never collected when the seeds are apart from the collections') and the
arm is driven, with no expert, towards random points around the first subgoal's item (1.5-10 cm to its side,
1-12 cm above it, the gripper open or closed), so the item is seen with the arm beside it, above it, or in front
of it. Each recorded frame keeps what ``scripts/reader_probe.py --scenes`` trains a reader on: the image, the
image-plane centres of the item and the subgoal's target (from the projected boxes, as the demos' keypoint
labels), the other objects' centres, the instruction and the family. Scenes with an ambiguity (the instruction
cannot say which item) and families whose item has no box (the drawer's knob) are skipped.

Writes one ``.npz``: ``images`` (N, S, S, 3) uint8, ``item`` and ``target`` (N, 3) rows ``[x, y, visible]`` in
[-1, 1], ``others`` (N, M, 3) padded with zero rows, ``instruction`` and ``family`` (N,) strings.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from tqdm import tqdm

from collabvla.cli_args import positive_int

REACHES = 3  # reaches per scene
REACH_STEPS = 6  # control steps per reach; the frames after steps 2..6 are recorded
APPROACH_STEPS = 15  # at most, unrecorded, from the rest pose to the first reach's point
MAX_SPEED = 0.03  # metres per control step (the experts' top speed, experts_panda.MAX_SPEED)
ACTION_SCALE = 0.1  # metres per unit action (pd_ee_delta_pos, as the experts)
MAX_OTHERS = 12


def centre(box, size: int) -> list[float]:
    x0, y0, x1, y1 = box
    return [(x0 + x1) / size - 1.0, (y0 + y1) / size - 1.0, 1.0]


def reach_point(base, item: str, rng: np.random.Generator) -> np.ndarray:
    """A random point 1.5-10 cm beside the item and 1-12 cm above its top."""
    angle, radius = rng.uniform(0, 2 * np.pi), rng.uniform(0.015, 0.10)
    pos = base.object_position(item)
    return np.array([pos[0] + radius * np.cos(angle), pos[1] + radius * np.sin(angle),
                     base.object_top_z(item) + rng.uniform(0.01, 0.12)])


def drive(env, sg, goal: np.ndarray, gripper: float, steps: int, record: bool) -> list[dict]:
    """Move the tool centre point towards ``goal`` for ``steps`` control steps (unrecorded: until within 2 cm) and
    return the frames after its second step on where the subgoal ``sg``'s item has a box."""
    base, size, rows = env.unwrapped, env.unwrapped.image_size, []
    for step in range(steps):
        delta = goal - base.tcp_position()
        norm = float(np.linalg.norm(delta))
        if not record and norm < 0.02:
            break
        if norm > MAX_SPEED:
            delta *= MAX_SPEED / norm
        action = np.zeros(env.action_space.shape, np.float32)
        action[:3] = np.clip(delta / ACTION_SCALE, -1.0, 1.0)
        action[3] = gripper
        obs, *_ = env.step(action)
        boxes = base.object_boxes()
        if not record or step < 1 or sg.object not in boxes:
            continue
        others = [centre(b, size) for n, b in boxes.items() if n not in (sg.object, sg.target)]
        rows.append({
            "image": obs["image"],
            "item": centre(boxes[sg.object], size),
            "target": centre(boxes[sg.target], size) if sg.target in boxes else [0.0, 0.0, 0.0],
            "others": (others + [[0.0, 0.0, 0.0]] * MAX_OTHERS)[:MAX_OTHERS],
        })
    return rows


def scene_frames(task: str, seeds: range, image_size: int, rng: np.random.Generator) -> list[dict]:
    from collabvla.sim import make

    env = make(task, variant="mix", seed=seeds.start, image_size=image_size)
    base, rows = env.unwrapped, []
    try:
        for seed in tqdm(seeds, desc=task, leave=False):
            env.reset(seed=seed)
            script = base.hidden_script
            sg = script.subgoals[0]
            if script.ambiguity is not None or sg.object not in base.actors:
                continue
            # unrecorded: the arm comes from its rest pose to the first point (Fetch's rest is far from the table)
            drive(env, sg, reach_point(base, sg.object, rng), 1.0, APPROACH_STEPS, record=False)
            for _ in range(REACHES):
                for row in drive(env, sg, reach_point(base, sg.object, rng), float(rng.choice([1.0, -1.0])),
                                 REACH_STEPS, record=True):
                    rows.append({**row, "instruction": script.instruction, "family": task})
    finally:
        env.close()
    return rows


def main() -> int:
    from collabvla.sim import TASKS

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", nargs="+", default=list(TASKS), choices=TASKS)
    parser.add_argument("--scenes", type=positive_int, default=100, help="scenes (seeds) per family")
    parser.add_argument("--seed", type=int, default=70000, help="the first scene's seed (keep apart from collections')")
    parser.add_argument("--image-size", type=positive_int, default=64)
    parser.add_argument("--out", required=True, help="the .npz to write")
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    start, rows = time.time(), []
    for task in args.task:
        rows += scene_frames(task, range(args.seed, args.seed + args.scenes), args.image_size, rng)
    if not rows:
        raise SystemExit("no frame recorded (every scene ambiguous, or no item with a box)")
    np.savez_compressed(
        args.out, images=np.stack([r["image"] for r in rows]),
        **{k: np.array([r[k] for r in rows], np.float32) for k in ("item", "target", "others")},
        instruction=np.array([r["instruction"] for r in rows]), family=np.array([r["family"] for r in rows]))
    print(f"{args.out}: {len(rows)} frames of {len(args.task)} families ({time.time() - start:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
