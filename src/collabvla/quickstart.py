"""``collabvla quickstart`` (behind ``make quickstart``): the whole pipeline on this CPU, in one command.

1. ``collabvla collect``: scripted-expert demos of one Collab-Sim family, ``ambiguous`` and ``basic`` episodes;
2. ``collabvla train --stage 1`` (action grounding) and ``--stage 2`` (reflection tuning) of ``tiny``;
3. the No-Ask model: the same trained weights with question triggering disabled (the paper's No-Ask);
4. ``collabvla eval --open-loop`` of the stage-1 and stage-2 models: the held-out action error per dimension
   beside no-vision baselines (what the action path learned, and whether stage 2 kept it);
5. ``collabvla eval`` of both models on the same ``ambiguous`` episodes with the scripted human, and of
   CollabVLA once more with a *misleading* human (``--human misleading``: the same words for another candidate),
   which shows whether the actions follow the answer at all;
6. ``collabvla report``: the Table 2-style comparison, plus the SR of a competent policy that picks one of the
   plausible targets at random (from the episodes' hidden scripts), so the gain of asking is read against it.

Every step is an ordinary CLI command, printed before it runs, so the quickstart is also a recipe to copy.
Output: ``runs/quickstart/{data,stage1,stage2,open_loop,collabvla,no_ask,misleading,report}``; each evaluated
model's ``results.json`` is in ``runs/quickstart/<model>/``.

The budget fixes the *work*, never the wall time: ``--minutes`` names how long the run takes on a quiet 2-core
machine and sets the demos per variant, the optimiser steps of each stage and nothing else, so a slower or busier
machine trains the same model, only later (``STEPS_PER_MINUTE`` holds the rates measured here).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

from collabvla.cli_args import add_task, positive_float, positive_int
from collabvla.io import atomic_write_text

# The drawer family: its ambiguity (which of two drawers) is a choice between two fixed places, and `tiny` learns its
# motions within the budget (basic SR 60-90%). The pick-and-place families also need a grasp precise to ~1.5 cm, which
# neither `tiny` nor a CNN probe got within this budget (docs/quickstart.md, "Why the default family is the drawer").
DEFAULT_TASK = "open_close_drawer"
# Shares of the time budget: stage 1, stage 2 (collection and evaluation are sized by episode counts).
STAGE1_SHARE, STAGE2_SHARE = 0.48, 0.10
# Optimiser steps per minute of each stage on a quiet 2-core machine (measured: 1662 stage-1 steps of batch 16 in
# 14.4 min, 818 stage-2 steps in 3.0 min; the reader recipe's 1656 stage-1 steps of batch 8 took 15.5 min).
# They turn the nominal budget into a fixed number of steps.
STEPS_PER_MINUTE = {1: 115.0, 2: 270.0}
# Constant learning rate after warm-up: the schedule the measured quickstart results were trained with.
SCHEDULER = "constant_with_warmup"
# The ablations an existing checkpoint can be copied into (their switches change no parameter; ablation_copy).
COPYABLE_ABLATIONS = ("no_ask", "no_tuning", "no_ref")
# Stage-1 optimiser settings for tiny (LoRA, DiT and vision tower from scratch learn faster at 1e-3 than at 3e-4).
STAGE1_LR, BATCH_SIZE = "1e-3", "16"
# Stage-1 recipes (``--recipe``). "reader" (default): the action path of ``collabvla benchmark`` (conv reader,
# condition gates, 8 extra action frames per sample, keypoint label, goal reader; batch 8), its first
# READER_WARMUP_FRACTION of the steps DiT-only (docs/quickstart.md, "The reader recipe"). "plain": the paper's model
# as configured by ``tiny``, batch 16 (the recipe of the quickstart's runs before 2026-12-20). The backbone stays
# the random ``tiny`` one (no stage 0) in both.
RECIPES = ("reader", "plain")
READER_WARMUP_FRACTION = 0.25


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--minutes",
        type=positive_float,
        default=30.0,
        help="nominal budget on a quiet 2-core machine (default 30); fixes demos and steps, not wall time",
    )
    parser.add_argument("--episodes", type=positive_int, default=20, help="evaluation episodes per model (ambiguous)")
    parser.add_argument(
        "--demos", type=positive_int, default=None, help="expert demos per variant (default from --minutes)"
    )
    add_task(parser, many=False, default=DEFAULT_TASK, help=f"the Collab-Sim family to use (default {DEFAULT_TASK})")
    parser.add_argument("--workers", type=positive_int, default=2, help="processes for collection and evaluation")
    parser.add_argument("--out", default="runs/quickstart", help="output folder")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--recipe", choices=RECIPES, default="reader",
                        help="stage-1 recipe: reader (default: the benchmark's action path, i.e. conv reader, "
                        "keypoint label, goal reader) or plain (tiny as configured)")


def stage_steps(minutes: float) -> dict[int, int]:
    """Optimiser steps of stage 1 and stage 2 for a nominal budget of ``minutes`` (at least 10 each)."""
    shares = {1: STAGE1_SHARE, 2: STAGE2_SHARE}
    return {stage: max(10, round(minutes * shares[stage] * STEPS_PER_MINUTE[stage])) for stage in (1, 2)}


def stage1_recipe(recipe: str, steps: int) -> list[str]:
    """The stage-1 flags of ``recipe`` (``RECIPES``) for a run of ``steps`` optimiser steps."""
    if recipe == "plain":
        return ["--batch-size", BATCH_SIZE]
    from collabvla.benchmark import stage1_recipe_args, warmup_steps

    return stage1_recipe_args(warmup_steps(steps, READER_WARMUP_FRACTION))


def idle_cpus(interval: float = 1.0) -> float:
    """CPUs idle right now: measured from ``/proc/stat`` over ``interval`` seconds (Linux), else from the
    1-minute load average. (The load average lags: just after collection it still counts the finished workers.)"""
    cpus = os.cpu_count() or 1

    def read() -> tuple[int, int] | None:
        try:
            fields = [int(v) for v in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
        except (OSError, ValueError, IndexError):
            return None
        return sum(fields), fields[3] + (fields[4] if len(fields) > 4 else 0)  # total, idle + iowait

    a = read()
    if a is None:
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else 0.0
        return max(0.0, cpus - load)
    time.sleep(interval)
    b = read() or a
    total = b[0] - a[0]
    return cpus * (b[1] - a[1]) / total if total > 0 else float(cpus)


def choose_threads(idle: float) -> int:
    """torch threads for the one training process: the CPUs that are idle, at least 1.

    Oversubscribing collapses throughput (measured on 2 busy cores: 11.7 -> 1.5 steps/s with 2 threads where
    1 held 6.2); on 2 idle cores 2 threads ran a tiny stage-1 step 1.4x faster than 1 (0.44 vs 0.63 s).
    """
    return max(1, int(idle + 0.25))


def _run(cmd: list[str], log: Path, required: bool = True) -> None:
    """Run one CLI step; a failed ``required`` step stops the quickstart, a failed diagnostic only warns."""
    print(f"\n$ {shlex.join(cmd)}", flush=True)
    t = time.monotonic()
    proc = subprocess.run(cmd)
    if proc.returncode != 0 and required:
        raise SystemExit(f"quickstart: step failed (exit {proc.returncode}): {shlex.join(cmd)}")
    if proc.returncode != 0:
        print(f"quickstart: diagnostic step failed (exit {proc.returncode}); going on", flush=True)
    with log.open("a") as f:
        f.write(json.dumps({"cmd": cmd, "seconds": round(time.monotonic() - t, 1)}) + "\n")


def no_ask_copy(checkpoint: Path, target: Path) -> Path:
    """The No-Ask model: the trained weights, with ``use_ask`` off (Sec. 4: question triggering disabled)."""
    return ablation_copy(checkpoint, target, "no_ask")


def ablation_copy(checkpoint: Path, target: Path, ablation: str) -> Path:
    """The weights of ``checkpoint`` (and its stage) saved at ``target`` under its config with ``ablation`` on
    (``CollabVLAConfig.with_ablation``). Only for ablations whose switches change no parameter: No-Ask (asking
    off), No-Tuning (a stage-1 model as final) and No-Ref (a stage-1 model whose stage 2 drops the reflection data)."""
    from collabvla import CollabVLA

    if ablation not in COPYABLE_ABLATIONS:
        raise ValueError(
            f"ablation_copy: {ablation!r} changes what is trained (train it with --ablation); a copy can switch on "
            f"{', '.join(COPYABLE_ABLATIONS)}"
        )
    model = CollabVLA.from_pretrained(checkpoint)
    model.config = model.config.with_ablation(ablation)
    return model.save_pretrained(target)


def random_choice_sr(run_dir: Path) -> float | None:
    """SR (%) of a competent policy choosing among each ambiguous episode's candidates at random."""
    logs = [json.loads(line) for line in (run_dir / "episodes.jsonl").read_text().splitlines() if line.strip()]
    odds = [1.0 / e["num_candidates"] for e in logs if e.get("num_candidates")]
    return 100.0 * sum(odds) / len(odds) if odds else None


def run(args: argparse.Namespace) -> int:  # the parser has checked every flag
    start = time.monotonic()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log = out / "steps.jsonl"
    exe = [sys.executable, "-m", "collabvla.cli"]
    demos = args.demos or max(6, round(args.minutes * 3.2))
    steps = stage_steps(args.minutes)
    print(
        f"CollabVLA quickstart: task {args.task}, {demos} demos per variant, {steps[1]} stage-1 ({args.recipe} "
        f"recipe) and {steps[2]} stage-2 steps (a {args.minutes:g}-minute budget on a quiet 2-core machine), "
        f"{args.episodes} eval episodes per model"
    )

    data = [out / "data" / v for v in ("ambiguous", "basic")]
    for root, variant in zip(data, ("ambiguous", "basic"), strict=True):
        _run(
            exe
            + [
                "collect",
                "--task",
                args.task,
                "--variant",
                variant,
                "--episodes",
                str(demos),
                "--workers",
                str(args.workers),
                "--out",
                str(root),
                "--seed",
                str(args.seed),
                "--quiet",
            ]
            + (["--resume"] if (root / "meta" / "info.json").exists() else []),
            log,
        )
    roots = [str(p) for p in data]
    threads = str(choose_threads(idle_cpus()))
    print(f"training with {threads} torch thread(s): the CPUs idle now")
    _run(
        exe
        + [
            "train",
            "--stage",
            "1",
            "--data",
            *roots,
            "--out",
            str(out / "stage1"),
            "--preset",
            "tiny",
            "--lr",
            STAGE1_LR,
            *stage1_recipe(args.recipe, steps[1]),
            "--steps",
            str(steps[1]),
            "--scheduler",
            SCHEDULER,
            "--threads",
            threads,
            "--seed",
            str(args.seed),
            "--quiet",
        ],
        log,
    )
    _run(
        exe
        + [
            "train",
            "--stage",
            "2",
            "--data",
            *roots,
            "--init",
            str(out / "stage1" / "model"),
            "--out",
            str(out / "stage2"),
            "--steps",
            str(steps[2]),
            "--scheduler",
            SCHEDULER,
            "--threads",
            threads,
            "--seed",
            str(args.seed),
            "--quiet",
        ],
        log,
    )
    for stage in ("stage1", "stage2"):  # what the action path learned, and whether stage 2 kept it (Sec. 3.4)
        _run(
            exe
            + ["eval", "--checkpoint", str(out / stage / "model"), "--open-loop", *roots, "--out",
               str(out / "open_loop" / stage), "--seed", str(args.seed)],
            log,
            required=False,
        )
    # name -> (checkpoint, who answers): the same ambiguous episodes for all three
    models = {
        "collabvla": (out / "stage2" / "model", "scripted"),
        "no_ask": (no_ask_copy(out / "stage2" / "model", out / "models" / "no_ask"), "scripted"),
        "misleading": (out / "stage2" / "model", "misleading"),
    }
    for name, (ckpt, human) in models.items():
        _run(
            exe
            + [
                "eval",
                "--checkpoint",
                str(ckpt),
                "--task",
                args.task,
                "--variant",
                "ambiguous",
                "--episodes",
                str(args.episodes),
                "--human",
                human,
                "--workers",
                str(args.workers),
                "--out",
                str(out / name),
                "--name",
                name,
            ],
            log,
        )
    _run(exe + ["report", *(str(out / n) for n in models), "--out", str(out / "report")], log)

    sr = {n: json.loads((out / n / "results.json").read_text())["variants"]["ambiguous"]["sr"] for n in models}
    chance = random_choice_sr(out / "no_ask")
    lines = [
        "",
        f"## Collaboration effect on `ambiguous` {args.task} episodes ({args.episodes} per model, same seeds)",
        "",
        "| model | SR (%) |",
        "|---|---|",
        f"| CollabVLA (asks the scripted human) | {sr['collabvla']:.1f} |",
        f"| No-Ask (same weights, never asks) | {sr['no_ask']:.1f} |",
        f"| CollabVLA asking a misleading human (names another candidate) | {sr['misleading']:.1f} |",
        f"| competent policy choosing a candidate at random | {chance:.1f} |" if chance is not None else "",
        "",
        f"Asking changes SR by {sr['collabvla'] - sr['no_ask']:+.1f} points over No-Ask (measured, not asserted).",
        f"A misleading answer changes it by {sr['misleading'] - sr['no_ask']:+.1f} points: below No-Ask, the actions "
        "follow the answer; level with it, they ignore it.",
        f"Report (Markdown, LaTeX, plots): {out / 'report'}; results: {out}/<model>/results.json",
        f"Total time: {(time.monotonic() - start) / 60:.1f} min",
    ]
    summary = "\n".join(line for line in lines if line is not None)
    print(summary)
    atomic_write_text(out / "summary.md", summary + "\n")
    return 0
