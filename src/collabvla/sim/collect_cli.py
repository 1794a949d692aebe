"""``collabvla collect``: run the scripted experts and write a LeRobot v3 dataset.

collabvla collect --task stack_block put_carrot_on_plate --variant mix --episodes 50 \
        --workers 2 --out runs/demos
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from collabvla.cli_args import (
    add_fault,
    add_quiet,
    add_task,
    add_variant,
    int_range,
    model_folder_problem,
    non_negative_int,
    positive_int,
    probability,
    usage_error,
)
from collabvla.sim import MAX_IMAGE_SIZE, MIN_IMAGE_SIZE


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_task(parser, required=True)
    add_variant(parser, "mix", help="episode variant; 'mix' draws per episode by the paper's proportions (default)")
    parser.add_argument(
        "--episodes",
        type=positive_int,
        required=True,
        metavar="N",
        help="successful demos per task (failed expert episodes are dropped and retried)",
    )
    parser.add_argument("--workers", type=positive_int, default=1, metavar="W", help="expert processes (default 1)")
    parser.add_argument(
        "--out",
        type=Path,
        required=True,
        metavar="DIR",
        help="dataset folder (DIR/fetch and DIR/panda when the tasks span both robots)",
    )
    parser.add_argument(
        "--image-size",
        type=int_range(MIN_IMAGE_SIZE, MAX_IMAGE_SIZE),
        default=64,
        metavar="PX",
        help=f"camera image size, {MIN_IMAGE_SIZE}..{MAX_IMAGE_SIZE} (default 64)",
    )
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="first episode seed (default 0)")
    parser.add_argument(
        "--image-format",
        choices=("mp4", "png"),
        default="mp4",
        help="frames as lossless MP4 (default) or PNG inside the data parquet",
    )
    parser.add_argument(
        "--wrist-camera",
        action="store_true",
        help="also record a camera on the gripper as observation.images.wrist",
    )
    parser.add_argument(
        "--fault-fraction",
        type=probability,
        default=0.0,
        metavar="P",
        help="share of episodes played with a fault (--fault): the injected drops are kept for the Context "
        "Reflection data and never imitated; a miss is a demo of its recovery (default 0)",
    )
    add_fault(
        parser,
        None,
        help="the fault of those episodes: drop (once; the episode fails, default), drop2 (a repeated failure: "
        "dropped on two successive grasps of one subgoal, the expert re-grasps, the third attempt is fault-free) "
        "or miss (the first grasp of one subgoal closes 3-5 cm short of the item; the expert opens and grasps "
        "again; imitated but for the missed attempt); drop2: the Panda families only; miss: every family but "
        "open_close_drawer; needs --fault-fraction",
        expert=True,
    )
    parser.add_argument(
        "--max-failures",
        type=non_negative_int,
        default=None,
        metavar="F",
        help="give a task up after F failed expert episodes (default max(10, N))",
    )
    parser.add_argument(
        "--takeover",
        type=Path,
        default=None,
        metavar="CKPT",
        help="DAgger data: this trained model plays each episode's first steps, the expert takes over from where "
        "it left the arm and only the expert's steps are recorded (collabvla.eval.takeover)",
    )
    parser.add_argument(
        "--takeover-steps",
        type=non_negative_int,
        nargs=2,
        default=(4, 24),
        metavar=("MIN", "MAX"),
        help="with --takeover: the policy plays between MIN and MAX steps, drawn per episode (default 4 24); it "
        "stops earlier, before it closes the gripper",
    )
    parser.add_argument(
        "--random-start",
        type=float,
        nargs=2,
        default=None,
        metavar=("REACH", "LIFT"),
        help="the arm first moves, unrecorded, to its rest pose plus a random offset (metres: x and y within "
        "+-REACH, z within [0, LIFT]), drawn per episode; the expert plays from there (collabvla.sim.random_start; "
        "e.g. 0.08 0.06)",
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="add to an existing dataset in DIR, skipping the seeds it already holds",
    )
    add_quiet(parser)


def run(args: argparse.Namespace) -> int:
    tasks = args.task
    if args.fault is not None and args.fault_fraction == 0:
        return usage_error("collabvla collect", "--fault: no episode gets a fault without --fault-fraction P > 0")
    if args.takeover is not None and args.fault_fraction > 0:
        return usage_error("collabvla collect", "--takeover: not with --fault-fraction (the injected drops assume "
                           "the expert's own carries)")
    if args.random_start is not None and (args.takeover is not None or args.fault_fraction > 0):
        return usage_error("collabvla collect", "--random-start: not with --takeover or --fault-fraction (each "
                           "plays the episode's first steps its own way)")
    problem = args.takeover and model_folder_problem("--takeover", args.takeover)
    if problem:
        return usage_error("collabvla collect", problem)
    expert_fn = None
    if args.random_start is not None:
        from collabvla.sim.random_start import RandomStart

        try:
            expert_fn = RandomStart(*args.random_start)
        except ValueError as exc:
            return usage_error("collabvla collect", f"--random-start: {exc}")
    if args.takeover is not None:
        from collabvla.eval.takeover import Takeover

        lo, hi = args.takeover_steps
        if lo > hi:
            return usage_error("collabvla collect", f"--takeover-steps: MIN {lo} is above MAX {hi}")
        expert_fn = Takeover(str(args.takeover), min_steps=lo, max_steps=hi)
    from collabvla.sim.collect import CollectConfig, collect, dataset_dirs

    if not args.resume:
        for path in dataset_dirs(tasks, args.out).values():
            if path.exists() and any(path.iterdir()):
                sys.stderr.write(
                    f"collabvla collect: {path} is not empty; pass --resume to add to its dataset "
                    "or choose another --out\n"
                )
                return 2
    try:
        config = CollectConfig(
            tasks=tasks,
            variant=args.variant,
            episodes=args.episodes,
            out=args.out,
            workers=args.workers,
            image_size=args.image_size,
            seed=args.seed,
            image_format=args.image_format,
            max_failures=args.max_failures,
            resume=args.resume,
            fault_fraction=args.fault_fraction,
            fault=args.fault or "drop",
            wrist_camera=args.wrist_camera,
        )
        report = collect(config, expert_fn=expert_fn, progress=not args.quiet)
    except (ValueError, FileExistsError, FileNotFoundError) as exc:
        sys.stderr.write(f"collabvla collect: {exc}\n")
        return 2
    print(report.summary())
    if report.interrupted:
        return 130
    return 0 if report.ok else 1
