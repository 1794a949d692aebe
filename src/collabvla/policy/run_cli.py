"""``collabvla run``: one Collab-Sim episode, printing each reflection, question and reply as it happens.

The episode is played by ``collabvla.eval.runner``'s public API (``load_worker``, ``run_episode``), the same code
``collabvla eval`` plays its episodes with; ``--human`` takes the same choices as ``eval``'s.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from collabvla.cli_args import (
    add_dtype,
    add_fault,
    add_human,
    add_human_timeout,
    add_llm,
    add_task,
    add_variant,
    add_video,
    model_folder_problem,
    port,
    positive_int,
    probability,
    usage_error,
)

PROG = "collabvla run"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, help="a trained CollabVLA checkpoint folder")
    add_task(parser, many=False, required=True)
    add_variant(parser, "ambiguous", help="episode variant (default ambiguous)")
    parser.add_argument("--seed", type=int, default=100_000, help="the episode's seed (default 100000)")
    add_human(parser, "terminal")
    add_human_timeout(parser, 60.0)
    parser.add_argument(
        "--console-port",
        type=port,
        default=8001,
        help="--human web: the operator console's port on loopback (default 8001; 0 picks a free one)",
    )
    parser.add_argument("--out", default="runs/run", help="folder for the mp4 (videos/) and the question frames")
    add_video(parser)
    parser.add_argument(
        "--execute-steps",
        type=positive_int,
        default=None,
        help="actions executed per chunk (default: the checkpoint's config.execute_steps, its [PAST] gap)",
    )
    parser.add_argument("--max-steps", type=positive_int, default=None, help="cap on control steps (default: none)")
    add_dtype(parser)
    parser.add_argument(
        "--ask-threshold",
        type=probability,
        default=None,
        help="ask when p(ask) >= this (default: the checkpoint's calibrated threshold, else its config's)",
    )
    add_llm(parser)
    add_fault(
        parser,
        None,
        help="inject a fault into the policy's executed actions: drop (the gripper opens the first time it carries "
        "an item) or drop2 (the first two times: a repeated failure, to watch it ask); default: none",
    )


def run(args: argparse.Namespace) -> int:
    problem = model_folder_problem("--checkpoint", args.checkpoint)
    if problem:
        return usage_error(PROG, problem)
    from collabvla.eval.runner import EpisodeJob, EvalConfig, close_worker, load_worker, run_episode

    try:
        config = EvalConfig(
            tasks=(args.task,),
            episodes=1,
            variant=args.variant,
            human="none" if args.human == "web" else args.human,  # the web human is built here, with its page
            human_timeout_s=args.timeout,
            execute_steps=args.execute_steps,
            video=args.video,
            max_steps=args.max_steps,
            llm_url=args.llm_url,
            llm_model=args.llm_model,
            ask_threshold=args.ask_threshold,
            dtype=args.dtype,
            fault=args.fault,
        )
    except ValueError as exc:
        return usage_error(PROG, str(exc))
    page = human = None
    if args.human == "web":  # the operator console: a page on loopback, the dialogue logged under --out
        from collabvla.serving.console import Console, WebHuman
        from collabvla.serving.console_http import ConsoleServer

        console = Console(Path(args.out) / "dialogue", timeout_s=args.timeout)
        try:
            page = ConsoleServer(console, "127.0.0.1", args.console_port).start()
        except OSError as exc:
            return usage_error(PROG, f"--console-port {args.console_port}: {exc}")
        human = WebHuman(console, label=f"{args.task} seed {args.seed}")
        print(f"operator console: {page.url}", flush=True)
    worker = load_worker(args.checkpoint, config, args.out)
    try:
        log = run_episode(
            worker,
            EpisodeJob(args.task, 0, args.seed),
            human=human,
            on_step=_show if human is None else _shown_on(human),
            on_frame=None if human is None else human.before_step,
        )
    finally:
        close_worker(worker)
        if page is not None:
            human.close()
            page.stop()
            print(f"dialogue log: {Path(args.out) / 'dialogue'}")
    print(
        f"success: {log.success}  subgoals: {log.subgoal_fraction:.2f}  asks: {log.num_asks}  "
        f"time: {log.wall_time_s:.1f}s"
        + (
            f"\nfault: {log.fault}, drops injected: {log.faults_injected}, asks after the last: "
            f"{'-' if log.asks_after_faults is None else log.asks_after_faults}"
            if log.fault
            else ""
        )
        + (f"\nvideo: {log.video}" if log.video else "")
    )
    if log.error:
        print(f"error: {log.error}", file=sys.stderr)
        return 1
    return 0


def _shown_on(human):
    """``on_step`` for the web human: the step on the console's page, then on the terminal."""

    def on_step(step: int, res) -> None:
        human.after_step(step, res)
        _show(step, res)

    return on_step


def _show(step: int, res) -> None:
    line = f"[step {step:3d}] reflection: {res.reflection or '(empty)'}"
    if res.asked:
        line += f"\n           asked: {res.question}\n           human: {res.human_reply or '(no answer)'}"
    print(line, flush=True)
