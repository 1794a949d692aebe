"""``collabvla eval``: closed-loop evaluation of a checkpoint in Collab-Sim (writes ``results.json``).

Two other modes score a checkpoint on held-out data instead: ``--open-loop DATA...`` (the action error) and
``--context-reflection DATA...`` (reflections, asks and scene questions). They play no episodes, so they refuse
the closed-loop flags (``--task``, ``--human``, ``--video``, ...) rather than ignore them; those flags default to
None in the parser so that a given one can be told from an absent one, and ``CLOSED_LOOP`` holds their defaults.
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
    add_quiet,
    add_task,
    add_variant,
    add_video,
    model_folder_problem,
    non_negative_float,
    non_negative_int,
    positive_int,
    probabilities,
    probability,
    usage_error,
)
from collabvla.errors import ConfigError
from collabvla.sim.names import TASKS

PROG = "collabvla eval"
# The closed-loop settings (argparse dest -> default); the modes that play no episodes refuse each of them.
CLOSED_LOOP: dict[str, object] = {
    "task": TASKS,
    "episodes": 10,
    "variant": "mix",
    "human": "scripted",
    "timeout": 60.0,
    "workers": 1,
    "execute_steps": None,  # None: the checkpoint's config.execute_steps (its [PAST] gap)
    "reflect_every": 1,
    "noise_scale": 1.0,
    "no_ensemble": False,
    "video": False,
    "name": None,
    "max_steps": None,
    "ask_threshold": None,  # None: the checkpoint's calibrated threshold, else its config's
    "ask_thresholds": None,  # a sweep: the same episodes once per threshold (eval.ask_sweep)
    "fault": None,  # an injected fault in the policy's actions (sim.faults)
    "async_chunks": None,  # one action per step through select_action: off / naive / rtc (policy/rtc.py)
    "delay": None,  # control steps each chunk takes (simulated inference delay); None: none, chunks in place
    "ray": None,  # a Ray cluster's address: the workers run there (eval/ray_workers.py)
}
# Flags a mode uses besides --checkpoint, --out, --seed, --threads and --quiet (the rest of CLOSED_LOOP it refuses).
MODE_USES = {"open_loop": set(), "context_reflection": {"llm_url", "llm_model", "ask_threshold"}}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, help="a folder written by `collabvla train`")
    parser.add_argument("--out", required=True, help="output folder (results.json, episodes.jsonl, videos/)")
    parser.add_argument("--seed", type=int, default=100_000, help="base seed; episode i plays seed + i")
    parser.add_argument(
        "--threads",
        type=positive_int,
        default=None,
        help="torch threads per worker (default 1; the held-out modes: torch's own default)",
    )
    add_quiet(parser)
    add_dtype(parser)
    add_llm(parser)
    parser.add_argument(
        "--ask-threshold",
        type=probability,
        default=None,
        help="ask when p(ask) >= this (closed loop and --context-reflection; default: the checkpoint's calibrated "
        "threshold from `collabvla calibrate`, else its config's ask_threshold)",
    )
    loop = parser.add_argument_group("closed loop (refused by --open-loop and --context-reflection)")
    add_task(loop, help=f"task families, or all (default): {', '.join(TASKS)}")
    loop.add_argument("--episodes", type=positive_int, help="episodes per task, fixed seeds (default 10)")
    add_variant(loop, None, help="episode variant (default mix: drawn per episode by the paper's proportions)")
    add_human(loop, None, shown=str(CLOSED_LOOP["human"]))
    add_human_timeout(loop, None)
    loop.add_argument("--workers", type=positive_int, help="parallel worker processes (default 1)")
    loop.add_argument(
        "--ray",
        metavar="ADDRESS",
        default=None,
        help="run the --workers as actors on a Ray cluster: auto, HOST:PORT (ray start --head), ray://HOST:10001 "
        "or local; the checkpoint and --out on paths every node sees (needs the ray extra)",
    )
    loop.add_argument(
        "--execute-steps",
        type=positive_int,
        help="actions executed open-loop per chunk (default: the checkpoint's config.execute_steps, the [PAST] gap "
        "it was trained on; tiny: 4)",
    )
    loop.add_argument("--reflect-every", type=positive_int, help="decode a new reflection every N steps (default 1)")
    loop.add_argument("--noise-scale", type=non_negative_float,
                      help="scale of the DiT sampler's initial noise (default 1; 0: deterministic chunks)")
    loop.add_argument("--no-ensemble", action="store_const", const=True, default=None,
                      help="execute each chunk as sampled, without the similarity-weighted ensemble (eq. 9)")
    loop.add_argument("--async-chunks", choices=("off", "naive", "rtc"), default=None,
                      help="with --delay: off (the robot waits for each chunk), naive (the next chunk is computed "
                      "while the current one runs) or rtc (and inpainted to continue it); docs/runtime.md")
    loop.add_argument("--delay", type=non_negative_int, default=None,
                      help="a simulated inference delay: each chunk takes this many control steps (default: none)")
    add_video(loop, default=None)
    loop.add_argument("--name", default=None, help="model name in the results (default: checkpoint folder)")
    loop.add_argument("--max-steps", type=positive_int, help="cap control steps per episode (smoke tests)")
    loop.add_argument(
        "--ask-thresholds",
        type=probabilities,
        default=None,
        metavar="T1,T2,...",
        help="the asking trade-off: play the same episodes once per threshold (the checkpoint's default one is "
        "added) into OUT/threshold_<t>/, and write OUT/ask_sweep.json for `collabvla report --ask-sweep`",
    )
    add_fault(
        loop,
        None,
        help="inject a fault into the policy's executed actions: drop (the gripper opens the first time it carries "
        "an item) or drop2 (the first two times: a repeated failure); results.json then has a faults block (SR, "
        "asks after the drops); compare --human scripted with --human none (default: no fault)",
    )
    modes = parser.add_argument_group("other modes (held-out data instead of episodes; give one)")
    modes.add_argument(
        "--context-reflection",
        nargs="+",
        metavar="DATA",
        default=None,
        help="score reflections and asks on the held-out split of these datasets (and scene-question "
        "retention; --llm-url/--llm-model add the judge); writes context_reflection.json",
    )
    modes.add_argument(
        "--open-loop",
        nargs="+",
        metavar="DATA",
        default=None,
        help="the action error on the held-out split of the datasets the model was trained on, per action "
        "dimension, beside no-vision baselines; writes open_loop.json",
    )


def mode_error(args: argparse.Namespace) -> str | None:
    """Why the flags cannot go together (a mode given a flag it would ignore, or two modes), or None."""
    if args.ask_threshold is not None and args.ask_thresholds is not None:
        return "--ask-threshold and --ask-thresholds: give one of them"
    modes = [m for m in MODE_USES if getattr(args, m) is not None]
    if len(modes) > 1:
        return f"{_flag(modes[0])} and {_flag(modes[1])}: give one of them"
    if not modes:
        return None
    refused = (set(CLOSED_LOOP) | {"llm_url", "llm_model"}) - MODE_USES[modes[0]]
    given = [name for name in sorted(refused) if getattr(args, name) is not None]
    if not given:
        return None
    flags = ", ".join(_flag(name) for name in given)
    return f"{_flag(modes[0])} plays no episodes and would ignore {flags}; drop {'them' if given[1:] else 'it'}"


def _flag(dest: str) -> str:
    return "--" + dest.replace("_", "-")


def run(args: argparse.Namespace) -> int:
    problem = mode_error(args)
    if problem:
        return usage_error(PROG, problem)
    problem = model_folder_problem("--checkpoint", args.checkpoint)
    if problem:
        return usage_error(PROG, problem)
    for datasets in (args.context_reflection, args.open_loop):
        missing = [d for d in datasets or () if not (Path(d) / "meta" / "info.json").is_file()]
        if missing:
            sys.stderr.write(f"{PROG}: error: not a LeRobot dataset: {missing[0]!r} (no meta/info.json)\n")
            return 2
    if args.context_reflection:
        return _context_reflection(args)
    if args.open_loop:
        return _open_loop(args)
    return _closed_loop(args)


def closed_loop_settings(args: argparse.Namespace) -> dict[str, object]:
    """The closed-loop flags with their defaults filled in."""
    return {k: default if getattr(args, k) is None else getattr(args, k) for k, default in CLOSED_LOOP.items()}


def _closed_loop(args: argparse.Namespace) -> int:
    from collabvla.eval.runner import EvalConfig, evaluate

    s = closed_loop_settings(args)
    try:
        config = EvalConfig(
            tasks=tuple(s["task"]),
            episodes=s["episodes"],
            variant=s["variant"],
            human=s["human"],
            human_timeout_s=s["timeout"],
            base_seed=args.seed,
            workers=s["workers"],
            execute_steps=s["execute_steps"],
            reflect_every=s["reflect_every"],
            noise_scale=s["noise_scale"],
            ensemble=not s["no_ensemble"],
            video=s["video"],
            threads=args.threads or 1,
            llm_url=args.llm_url,
            llm_model=args.llm_model,
            name=s["name"],
            max_steps=s["max_steps"],
            ask_threshold=s["ask_threshold"],
            fault=s["fault"],
            dtype=args.dtype,
            async_chunks=s["async_chunks"],
            delay=s["delay"],
            ray=s["ray"],
        )
    except ValueError as exc:
        sys.stderr.write(f"{PROG}: error: {exc}\n")
        return 2
    if s["ask_thresholds"] is not None:
        return _ask_sweep(args, config, s["ask_thresholds"])
    try:
        results = evaluate(args.checkpoint, config, args.out, progress=not args.quiet)
    except ConfigError as exc:  # e.g. --ray: no cluster at that address, too few CPUs, Ray not installed
        sys.stderr.write(f"{PROG}: error: {exc}\n")
        return 2
    from collabvla.eval.report import (
        build_sim_table,
        render_faults_markdown,
        render_sim_markdown,
        render_variants_markdown,
    )

    table = build_sim_table([results])
    print(render_sim_markdown(table))
    print(render_variants_markdown(table))
    if results.get("faults"):
        print(render_faults_markdown([results]))
    print(f"results: {Path(args.out) / 'results.json'}")
    return 0


def _ask_sweep(args: argparse.Namespace, config, thresholds: list[float]) -> int:
    from collabvla.eval.ask_sweep import SWEEP_FILE, render_sweep_markdown
    from collabvla.eval.runner import evaluate_ask_thresholds

    try:
        sweep = evaluate_ask_thresholds(args.checkpoint, config, thresholds, args.out, progress=not args.quiet)
    except ValueError as exc:
        sys.stderr.write(f"{PROG}: error: {exc}\n")
        return 2
    print(render_sweep_markdown([sweep]))
    print(f"results: {Path(args.out) / SWEEP_FILE}")
    return 0


def _load_model(args: argparse.Namespace):
    import torch

    from collabvla.model.collabvla import CollabVLA

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    return CollabVLA.from_pretrained(args.checkpoint, dtype=args.dtype)


def _context_reflection(args: argparse.Namespace) -> int:
    import json

    from collabvla.eval.context_reflection import evaluate_context_reflection, write_context_reflection
    from collabvla.eval.judge import JudgeConfig, LLMJudge

    judge = LLMJudge(JudgeConfig(args.llm_url, args.llm_model)) if args.llm_url and args.llm_model else None
    model = _load_model(args)
    results = evaluate_context_reflection(
        model,
        args.context_reflection,
        judge=judge,
        seed=args.seed,
        progress=not args.quiet,
        ask_threshold=args.ask_threshold,
    )
    path = write_context_reflection(results, args.out)
    print(json.dumps({k: v for k, v in results.items() if k != "examples"}, indent=2))
    print(f"results: {path}")
    return 0


def _open_loop(args: argparse.Namespace) -> int:
    from collabvla.eval.open_loop import evaluate_open_loop, render_open_loop, write_open_loop

    model = _load_model(args)
    try:
        results = evaluate_open_loop(model, args.open_loop, seed=args.seed % 2**31, progress=not args.quiet)
    except ValueError as exc:
        sys.stderr.write(f"{PROG}: error: {exc}\n")
        return 2
    path = write_open_loop(results, args.out)
    print(render_open_loop(results))
    print(f"results: {path}")
    return 0
