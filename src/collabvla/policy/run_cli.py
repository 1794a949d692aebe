"""``collabvla run``: one Collab-Sim episode, printing each reflection, question and reply as it happens."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from collabvla.sim.names import TASKS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, help="a trained CollabVLA checkpoint folder")
    parser.add_argument("--task", required=True, choices=TASKS)
    parser.add_argument("--variant", default="ambiguous", help="basic, long_horizon, ambiguous, clutter or mix")
    parser.add_argument("--seed", type=int, default=100_000)
    parser.add_argument("--human", default="terminal", choices=("terminal", "scripted", "llm", "none"))
    parser.add_argument("--timeout", type=float, default=60.0, help="seconds a terminal human has to reply")
    parser.add_argument("--out", default="runs/run", help="folder for the mp4 and the episode log")
    parser.add_argument("--no-video", action="store_true", help="do not save an mp4")
    parser.add_argument("--execute-steps", type=int, default=4)
    parser.add_argument("--max-steps", type=int, default=None, help="cap on control steps (default: the script's)")
    parser.add_argument("--llm-url", default=None)
    parser.add_argument("--llm-model", default=None)


def run(args: argparse.Namespace) -> int:
    if not (Path(args.checkpoint) / "config.json").is_file():
        sys.stderr.write(f"collabvla run: error: no checkpoint at {args.checkpoint!r} (missing config.json)\n")
        return 2
    from collabvla.eval.runner import EvalConfig, _Job, load_worker, run_episode
    from collabvla.policy.human import TerminalHuman

    try:
        config = EvalConfig(
            tasks=(args.task,),
            episodes=1,
            variant=args.variant,
            human="none" if args.human in ("terminal", "none") else args.human,
            execute_steps=args.execute_steps,
            video=not args.no_video,
            max_steps=args.max_steps,
            llm_url=args.llm_url,
            llm_model=args.llm_model,
        )
    except ValueError as exc:
        sys.stderr.write(f"collabvla run: error: {exc}\n")
        return 2
    out = Path(args.out)
    worker = load_worker(args.checkpoint, config, str(out))
    human = TerminalHuman(timeout_s=args.timeout, frame_dir=out / "questions") if args.human == "terminal" else None

    def show(step: int, res) -> None:
        line = f"[step {step:3d}] reflection: {res.reflection or '(empty)'}"
        if res.asked:
            line += f"\n           asked: {res.question}\n           human: {res.human_reply or '(no answer)'}"
        print(line, flush=True)

    log = run_episode(worker, _Job(args.task, 0, args.seed), human=human, on_step=show)
    print(
        f"success: {log.success}  subgoals: {log.subgoal_fraction:.2f}  asks: {log.num_asks}  "
        f"time: {log.wall_time_s:.1f}s" + (f"\nvideo: {log.video}" if log.video else "")
    )
    if log.error:
        print(f"error: {log.error}", file=sys.stderr)
        return 1
    return 0
