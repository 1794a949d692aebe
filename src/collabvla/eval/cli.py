"""``collabvla eval``: closed-loop evaluation of a checkpoint in Collab-Sim (writes ``results.json``)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from collabvla.eval.runner import HUMANS
from collabvla.sim.names import TASKS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, help="a folder written by `collabvla train`")
    parser.add_argument("--tasks", nargs="+", default=["all"], help=f"task names or 'all' ({', '.join(TASKS)})")
    parser.add_argument("--episodes", type=int, default=10, help="episodes per task (fixed seeds)")
    parser.add_argument("--variant", default="mix", help="basic, long_horizon, ambiguous, clutter or mix")
    parser.add_argument(
        "--human",
        default="scripted",
        choices=HUMANS,
        help="who answers questions: the script, an LLM, nobody, or a misleading script (names another candidate)",
    )
    parser.add_argument("--out", required=True, help="output folder (results.json, episodes.jsonl, videos/)")
    parser.add_argument("--workers", type=int, default=1, help="parallel worker processes")
    parser.add_argument("--seed", type=int, default=100_000, help="base seed; episode i plays seed + i")
    parser.add_argument("--execute-steps", type=int, default=4, help="actions executed open-loop per chunk")
    parser.add_argument("--reflect-every", type=int, default=1, help="decode a new reflection every N steps")
    parser.add_argument("--video", action="store_true", help="save an mp4 per episode with the reflection")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per worker")
    parser.add_argument("--name", default=None, help="model name in the results (default: checkpoint folder)")
    parser.add_argument("--max-steps", type=int, default=None, help="cap control steps per episode (smoke tests)")
    parser.add_argument(
        "--context-reflection",
        nargs="+",
        metavar="DATA",
        default=None,
        help="instead of closed-loop runs: score reflections and asks on the held-out split of "
        "these datasets (and scene-question retention); writes context_reflection.json",
    )
    parser.add_argument(
        "--open-loop",
        nargs="+",
        metavar="DATA",
        default=None,
        help="instead of closed-loop runs: the action error on the held-out split of the datasets the model "
        "was trained on, per action dimension, beside no-vision baselines; writes open_loop.json",
    )
    parser.add_argument("--llm-url", default=None, help="OpenAI-compatible endpoint for --human llm / the judge")
    parser.add_argument("--llm-model", default=None, help="model name at --llm-url")


def run(args: argparse.Namespace) -> int:
    from collabvla.eval.runner import EvalConfig, evaluate

    if not (Path(args.checkpoint) / "config.json").is_file():
        sys.stderr.write(f"collabvla eval: error: no checkpoint at {args.checkpoint!r} (missing config.json)\n")
        return 2
    for datasets in (args.context_reflection, args.open_loop):
        missing = [d for d in datasets or () if not (Path(d) / "meta" / "info.json").is_file()]
        if missing:
            sys.stderr.write(f"collabvla eval: error: not a LeRobot dataset: {missing[0]!r} (no meta/info.json)\n")
            return 2
    if args.context_reflection:
        return _context_reflection(args)
    if args.open_loop:
        return _open_loop(args)
    tasks = TASKS if args.tasks == ["all"] else tuple(args.tasks)
    try:
        config = EvalConfig(
            tasks=tuple(tasks),
            episodes=args.episodes,
            variant=args.variant,
            human=args.human,
            base_seed=args.seed,
            workers=args.workers,
            execute_steps=args.execute_steps,
            reflect_every=args.reflect_every,
            video=args.video,
            threads=args.threads,
            llm_url=args.llm_url,
            llm_model=args.llm_model,
            name=args.name,
        )
    except ValueError as exc:
        sys.stderr.write(f"collabvla eval: error: {exc}\n")
        return 2
    results = evaluate(args.checkpoint, config, args.out)
    from collabvla.eval.report import build_sim_table, render_sim_markdown, render_variants_markdown

    table = build_sim_table([results])
    print(render_sim_markdown(table))
    print(render_variants_markdown(table))
    print(f"results: {Path(args.out) / 'results.json'}")
    return 0


def _context_reflection(args: argparse.Namespace) -> int:
    import json

    from collabvla.eval.context_reflection import evaluate_context_reflection, write_context_reflection
    from collabvla.eval.judge import JudgeConfig, LLMJudge
    from collabvla.model.collabvla import CollabVLA

    judge = LLMJudge(JudgeConfig(args.llm_url, args.llm_model)) if args.llm_url and args.llm_model else None
    model = CollabVLA.from_pretrained(args.checkpoint)
    results = evaluate_context_reflection(model, args.context_reflection, judge=judge, seed=args.seed)
    path = write_context_reflection(results, args.out)
    print(json.dumps({k: v for k, v in results.items() if k != "examples"}, indent=2))
    print(f"results: {path}")
    return 0


def _open_loop(args: argparse.Namespace) -> int:
    from collabvla.eval.open_loop import evaluate_open_loop, render_open_loop, write_open_loop
    from collabvla.model.collabvla import CollabVLA

    model = CollabVLA.from_pretrained(args.checkpoint)
    try:
        results = evaluate_open_loop(model, args.open_loop, seed=args.seed % 2**31)
    except ValueError as exc:
        sys.stderr.write(f"collabvla eval: error: {exc}\n")
        return 2
    path = write_open_loop(results, args.out)
    print(render_open_loop(results))
    print(f"results: {path}")
    return 0
