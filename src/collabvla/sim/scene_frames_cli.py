"""``collabvla scene-frames``: labelled frames of new scenes for the conv reader's keypoint loss (our addition).

collabvla scene-frames --task pick_item put_carrot_on_plate --scenes 150 --seed 70000 --workers 2 \
        --out runs/scenes/train.npz

Stage 1 reads the file with ``--set data.keypoint_scenes=runs/scenes/train.npz --set
data.keypoint_scene_frames=8`` (docs/data.md, "Scene frames"); ``collabvla.sim.scene_frames`` says what the
frames show and how they are labelled. The drawer has no item with a box and is refused.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tqdm import tqdm

from collabvla.cli_args import add_quiet, add_task, int_range, positive_int, usage_error
from collabvla.sim import MAX_IMAGE_SIZE, MIN_IMAGE_SIZE
from collabvla.sim.names import MISS_TASKS, TASKS

COMMAND = "collabvla scene-frames"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_task(parser, default=MISS_TASKS,
             help=f"pick-and-place families, or all (default: every family but the drawer): {', '.join(MISS_TASKS)}")
    parser.add_argument("--scenes", type=positive_int, default=150, metavar="N",
                        help="scenes (seeds) per family (default 150; the ambiguous ones are skipped)")
    parser.add_argument("--seed", type=int, default=70_000, metavar="S",
                        help="the first scene's seed (default 70000; keep apart from the collections' and the "
                        "evaluation's seeds)")
    parser.add_argument("--workers", type=positive_int, default=1, metavar="W", help="render processes (default 1)")
    parser.add_argument("--image-size", type=int_range(MIN_IMAGE_SIZE, MAX_IMAGE_SIZE), default=64, metavar="PX",
                        help=f"camera image size, {MIN_IMAGE_SIZE}..{MAX_IMAGE_SIZE} (default 64; as the demos')")
    parser.add_argument("--out", type=Path, required=True, metavar="FILE", help="the .npz file to write")
    add_quiet(parser)


def run(args: argparse.Namespace) -> int:
    if tuple(args.task) == TASKS:  # `--task all`: the families that have an item
        tasks = MISS_TASKS
    elif any(t not in MISS_TASKS for t in args.task):
        return usage_error(COMMAND, "--task: open_close_drawer has no item to label (its knob has no box)")
    else:
        tasks = tuple(args.task)
    if args.out.suffix != ".npz":
        return usage_error(COMMAND, f"--out: expected a .npz file, got {args.out}")
    from collabvla.sim.scene_frames import SceneFramesConfig, save_scene_frames, scene_frames

    config = SceneFramesConfig(tasks, args.scenes, args.seed, args.image_size, args.workers)
    with tqdm(total=len(tasks) * args.scenes, desc="scene frames", unit="scene", disable=args.quiet) as bar:
        try:
            arrays = scene_frames(config, on_job=bar.update)
        except ValueError as exc:
            sys.stderr.write(f"{COMMAND}: {exc}\n")
            return 1
    save_scene_frames(args.out, arrays)
    counts = {t: int((arrays["family"] == t).sum()) for t in tasks}
    print(f"{args.out}: {len(arrays['images'])} frames ({', '.join(f'{t} {n}' for t, n in counts.items())})")
    return 0
