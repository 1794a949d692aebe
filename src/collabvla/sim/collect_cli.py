"""``collabvla collect``: run the scripted experts and write a LeRobot v3 dataset.

collabvla collect --task stack_block put_carrot_on_plate --variant mix --episodes 50 \
        --workers 2 --out runs/demos
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from collabvla.sim import MAX_IMAGE_SIZE, MIN_IMAGE_SIZE
from collabvla.sim.names import TASKS
from collabvla.sim.variants import VARIANT_CHOICES


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--task", nargs="+", required=True, metavar="T", help=f"task families, or 'all': {', '.join(TASKS)}"
    )
    parser.add_argument(
        "--variant",
        default="mix",
        choices=VARIANT_CHOICES,
        help="episode variant; 'mix' draws per episode by the paper's proportions (default)",
    )
    parser.add_argument(
        "--episodes",
        type=int,
        required=True,
        metavar="N",
        help="successful demos per task (failed expert episodes are dropped and retried)",
    )
    parser.add_argument("--workers", type=int, default=1, metavar="W", help="expert processes (default 1)")
    parser.add_argument(
        "--out",
        type=Path,
        required=True,
        metavar="DIR",
        help="dataset folder (DIR/fetch and DIR/panda when the tasks span both robots)",
    )
    parser.add_argument("--image-size", type=int, default=64, metavar="PX", help="camera image size (default 64)")
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="first episode seed (default 0)")
    parser.add_argument(
        "--image-format",
        choices=("mp4", "png"),
        default="mp4",
        help="frames as lossless MP4 (default) or PNG inside the data parquet",
    )
    parser.add_argument(
        "--fault-fraction",
        type=float,
        default=0.0,
        metavar="P",
        help="share of episodes played with an injected fault (the gripper drops the item) and kept as real "
        "failures for the Context Reflection data (default 0)",
    )
    parser.add_argument(
        "--max-failures",
        type=int,
        default=None,
        metavar="F",
        help="give a task up after F failed expert episodes (default max(10, N))",
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="add to an existing dataset in DIR, skipping the seeds it already holds",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def _tasks(parser: argparse.ArgumentParser, names: list[str]) -> tuple[str, ...]:
    if names == ["all"]:
        return TASKS
    if "all" in names:
        parser.error("--task: 'all' cannot be combined with task names")
    unknown = [n for n in names if n not in TASKS]
    if unknown:
        parser.error(f"--task: unknown task {unknown[0]!r}; choose from {', '.join(TASKS)} or all")
    if len(set(names)) != len(names):
        parser.error("--task: a task is named twice")
    return tuple(names)


def run(args: argparse.Namespace) -> int:
    from collabvla.cli import ArgumentParser

    parser = ArgumentParser(prog="collabvla collect")
    tasks = _tasks(parser, args.task)
    for name in ("episodes", "workers"):
        if getattr(args, name) < 1:
            parser.error(f"--{name}: expected a positive integer, got {getattr(args, name)}")
    if not MIN_IMAGE_SIZE <= args.image_size <= MAX_IMAGE_SIZE:
        parser.error(f"--image-size: expected {MIN_IMAGE_SIZE}..{MAX_IMAGE_SIZE}, got {args.image_size}")
    if not 0.0 <= args.fault_fraction < 1.0:
        parser.error(f"--fault-fraction: expected a number in [0, 1), got {args.fault_fraction}")
    if args.max_failures is not None and args.max_failures < 0:
        parser.error(f"--max-failures: expected >= 0, got {args.max_failures}")

    from collabvla.sim.collect import CollectConfig, collect, dataset_dirs

    if not args.resume:
        for path in dataset_dirs(tasks, args.out).values():
            if path.exists() and any(path.iterdir()):
                sys.stderr.write(
                    f"collabvla collect: {path} is not empty; pass --resume to add to its dataset "
                    "or choose another --out\n"
                )
                return 2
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
    )
    try:
        report = collect(config, progress=not args.quiet)
    except (ValueError, FileExistsError, FileNotFoundError) as exc:
        sys.stderr.write(f"collabvla collect: {exc}\n")
        return 2
    print(report.summary())
    if report.interrupted:
        return 130
    return 0 if report.ok else 1
