"""``collabvla benchmark`` (behind ``make benchmark``): one multi-task CollabVLA on all eight Collab-Sim families.

The whole recipe, each step an ordinary CLI command printed before it runs:

1. ``collabvla collect``: expert demos of every family, ``mix`` episodes (the paper's 50/30/20 variants) and
   ``ambiguous`` ones, into ``OUT/data/{mix,ambiguous}`` (one LeRobot dataset per robot);
2. ``collabvla train --stage 0``: visual pre-training of the random ``tiny`` backbone on those renderings
   (``OUT/stage0/backbone``), then ``--stage 1`` on it (frozen ``W0``) and ``--stage 2``;
3. the No-Ask model (the stage-2 weights, question triggering disabled), in ``OUT/models/no_ask``;
4. ``collabvla eval`` of CollabVLA on ``basic``, ``mix`` and ``ambiguous`` episodes of every family, and of No-Ask
   on ``mix`` and ``ambiguous`` ones (the same seeds, never seen in training: from ``EVAL_SEED``);
5. each model's ``OUT/<model>/results.json`` (Table 2's tasks from the ``mix`` episodes, plus SR per family and
   variant) and ``collabvla report`` into ``OUT/report``.

A step that finished is skipped when the benchmark runs again with the same command (its record is in
``OUT/steps/``), and an interrupted collection or training resumes where it stopped: an interrupted benchmark
resumes. ``--minutes`` names the nominal budget on a quiet 2-core machine; like the quickstart's it fixes the
work (demos, steps, episodes), never the wall time.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from collabvla.cli_args import add_task, positive_float, positive_int
from collabvla.io import atomic_write_json, atomic_write_text
from collabvla.sim.names import TASKS

DEFAULT_MINUTES = 150.0
EVAL_SEED = 100_000  # evaluation episodes play seeds from here; collection uses seeds below it
AMBIGUOUS_SEED = 50_000  # the ambiguous demos' seeds (the mix demos start at 0)
# Work per nominal minute (rates measured on a quiet 2-core machine, see docs/benchmark.md).
DEMOS_PER_MINUTE = 0.4  # demos per family and variant (60 at 150 minutes)
STEPS = {0: 8.0, 1: 28.0, 2: 10.0}  # optimiser steps per nominal minute, per stage
# Stage 1's recipe for the random tiny backbone (docs/benchmark.md, "A keypoint label for the reader"): the DiT
# reads the frame through the conv reader, sees 8 extra demo frames per sample (batch 8: 64 per step), trains
# alone on them for the first WARMUP_FRACTION of its steps, with its condition gated shut at first, a keypoint
# label from simulator state on those frames, and the goal reader, through which the human's answer reaches the
# reader ("A goal reader: the answer steers the arm").
STAGE1_BATCH_SIZE = "8"
STAGE1_SETTINGS = (
    "model.action_expert.observation_encoder=conv",
    "model.action_expert.condition_gate=true",
    "data.action_frames=8",
    "data.image_shift=2",
    "model.loss.keypoints=5",
    "model.action_expert.goal_reader=true",
)
WARMUP_FRACTION = 0.75
EPISODES_PER_MINUTE = 0.067  # eval episodes per family and variant (10 at 150 minutes)
LR, BATCH_SIZE = "1e-3", "16"
SCHEDULER = "constant_with_warmup"
MODELS = ("collabvla", "no_ask")
RENAMED = {"--tasks": "--task"}  # retired spellings (docs/architecture.md, the CLI convention) -> today's
EVAL_VARIANTS = {"collabvla": ("basic", "mix", "ambiguous"), "no_ask": ("mix", "ambiguous")}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--minutes",
        type=positive_float,
        default=DEFAULT_MINUTES,
        help=f"nominal budget on a quiet 2-core machine (default {DEFAULT_MINUTES:g}); fixes the work, not wall time",
    )
    add_task(parser, default=TASKS, help=f"families, or all (default): {', '.join(TASKS)}")
    parser.add_argument(
        "--demos", type=positive_int, default=None, help="demos per family and variant (default: --minutes)"
    )
    parser.add_argument("--episodes", type=positive_int, default=None, help="eval episodes per family and variant")
    parser.add_argument("--workers", type=positive_int, default=2, help="processes for collection and evaluation")
    parser.add_argument("--out", default="runs/benchmark", help="output folder (default runs/benchmark)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--dry-run", action="store_true", help="print the commands, run nothing")


def plan_sizes(minutes: float, demos: int | None = None, episodes: int | None = None) -> dict[str, Any]:
    """The work a nominal budget of ``minutes`` buys: demos, steps per stage (``warmup``: stage 1's DiT-only
    steps among them), eval episodes."""
    steps = {stage: max(10, round(minutes * rate)) for stage, rate in STEPS.items()}
    return {
        "demos": demos or max(4, round(minutes * DEMOS_PER_MINUTE)),
        "steps": steps,
        "warmup": min(steps[1] - 1, round(steps[1] * WARMUP_FRACTION)),
        "episodes": episodes or max(2, round(minutes * EPISODES_PER_MINUTE)),
    }


class Steps:
    """Runs CLI steps in order, skipping those recorded as finished with the same command."""

    def __init__(self, out: Path, dry_run: bool = False):
        self.records = out / "steps"
        self.dry_run = dry_run
        self.records.mkdir(parents=True, exist_ok=True)

    def done(self, name: str, cmd: list[str]) -> bool:
        record = self.records / f"{name}.json"
        if not record.is_file():
            return False
        try:
            return _stable(json.loads(record.read_text()).get("cmd") or []) == _stable(cmd)
        except json.JSONDecodeError:
            return False

    def run(self, name: str, cmd: list[str]) -> None:
        if self.done(name, cmd):
            print(f"\n[{name}] done already, skipped: {shlex.join(cmd)}", flush=True)
            return
        print(f"\n[{name}] $ {shlex.join(cmd)}", flush=True)
        if self.dry_run:
            return
        start = time.monotonic()
        proc = subprocess.run(cmd)
        if proc.returncode != 0:
            raise SystemExit(f"benchmark: step {name!r} failed (exit {proc.returncode}): {shlex.join(cmd)}")
        record = {"cmd": _stable(cmd), "seconds": round(time.monotonic() - start, 1)}
        atomic_write_json(self.records / f"{name}.json", record, indent=2, end="\n")


def _stable(cmd: list[str]) -> list[str]:
    """The command without the flags that only say how to continue (``--resume``), how fast to run
    (``--threads``) or whether to draw progress bars (``--quiet``, train's ``--no-progress``), with retired flag
    spellings renamed (``RENAMED``), so that a record written before a rename still matches."""
    out, skip = [], False
    for i, part in enumerate(cmd):
        if skip:
            skip = False
            continue
        if part in ("--resume", "--quiet", "--no-progress"):
            continue
        if part == "--threads":
            skip = True
            continue
        out.append(RENAMED.get(part, part) if i else "python")
    return out


def _roots(folder: Path) -> list[Path]:
    """The dataset folders ``collect`` wrote: ``folder`` itself, or one per robot beneath it."""
    if (folder / "meta" / "info.json").is_file():
        return [folder]
    return sorted(p for p in folder.iterdir() if (p / "meta" / "info.json").is_file()) if folder.is_dir() else []


def _expected_roots(folder: Path, tasks: list[str]) -> list[Path]:
    from collabvla.sim.names import FETCH_TASKS

    robots = {"fetch" if t in FETCH_TASKS else "panda" for t in tasks}
    return [folder] if len(robots) == 1 else [folder / r for r in sorted(robots)]


def _train_cmd(exe: list[str], stage: int, out: Path, steps: int, threads: str, seed: int, extra: list[str]):
    from collabvla.train.checkpoint import list_checkpoints

    cmd = exe + ["train", "--stage", str(stage), *extra, "--out", str(out), "--steps", str(steps),
                 "--scheduler", SCHEDULER, "--threads", threads, "--seed", str(seed), "--quiet"]
    return cmd + (["--resume"] if out.is_dir() and list_checkpoints(out) else [])


def merged_results(model: str, runs: dict[str, Path]) -> dict[str, Any]:
    """One model's results: Table 2's tasks from its ``mix`` run (the paper's suite), and ``by_variant``: SR, LEN
    and episodes per family for every variant run (``basic``, ``mix``, ``ambiguous``)."""
    loaded = {v: json.loads((p / "results.json").read_text()) for v, p in runs.items()}
    base = dict(loaded.get("mix") or next(iter(loaded.values())))
    base.pop("episode_logs", None)
    base["model"] = model
    base["by_variant"] = {
        v: {t: {k: r["tasks"][t][k] for k in ("sr", "len", "episodes")} for t in r["tasks"]}
        for v, r in loaded.items()
    }
    base["runs"] = {v: str(p) for v, p in runs.items()}
    return base


def run(args: argparse.Namespace) -> int:
    from collabvla.quickstart import choose_threads, idle_cpus, no_ask_copy

    tasks = list(args.task)  # the parser has checked every flag
    sizes = plan_sizes(args.minutes, args.demos, args.episodes)
    out = Path(args.out)
    steps = Steps(out, args.dry_run)
    exe = [sys.executable, "-m", "collabvla.cli"]
    start = time.monotonic()
    print(
        f"CollabVLA benchmark: {len(tasks)} families, {sizes['demos']} demos per family and variant (mix, ambiguous), "
        f"steps {sizes['steps'][0]}/{sizes['steps'][1]}/{sizes['steps'][2]} (stages 0/1/2; the first "
        f"{sizes['warmup']} of stage 1 train the DiT alone), {sizes['episodes']} eval "
        f"episodes per family and variant; a {args.minutes:g}-minute budget on a quiet 2-core machine"
    )
    data: dict[str, Path] = {"mix": out / "data" / "mix", "ambiguous": out / "data" / "ambiguous"}
    seeds = {"mix": args.seed, "ambiguous": args.seed + AMBIGUOUS_SEED}
    for variant, folder in data.items():
        cmd = exe + ["collect", "--task", *tasks, "--variant", variant, "--episodes", str(sizes["demos"]),
                     "--workers", str(args.workers), "--out", str(folder), "--seed", str(seeds[variant]), "--quiet"]
        steps.run(f"collect_{variant}", cmd + (["--resume"] if _roots(folder) else []))
    roots = [str(r) for v in data.values() for r in _expected_roots(v, tasks)]
    threads = str(choose_threads(idle_cpus()))
    common = ["--lr", LR, "--batch-size", BATCH_SIZE]
    steps.run("stage0", _train_cmd(exe, 0, out / "stage0", sizes["steps"][0], threads, args.seed,
                                   ["--data", *roots, "--preset", "tiny", *common]))
    recipe = [a for s in (*STAGE1_SETTINGS, f"train.action_warmup_steps={sizes['warmup']}") for a in ("--set", s)]
    steps.run("stage1", _train_cmd(exe, 1, out / "stage1", sizes["steps"][1], threads, args.seed,
                                   ["--data", *roots, "--preset", "tiny", "--backbone",
                                    str(out / "stage0" / "backbone"), "--lr", LR,
                                    "--batch-size", STAGE1_BATCH_SIZE, *recipe]))
    steps.run("stage2", _train_cmd(exe, 2, out / "stage2", sizes["steps"][2], threads, args.seed,
                                   ["--data", *roots, "--init", str(out / "stage1" / "model"),
                                    "--batch-size", BATCH_SIZE]))
    checkpoints = {"collabvla": out / "stage2" / "model", "no_ask": out / "models" / "no_ask"}
    if not args.dry_run:
        print(f"\n[no_ask] the stage-2 weights with question triggering off -> {checkpoints['no_ask']}", flush=True)
        no_ask_copy(checkpoints["collabvla"], checkpoints["no_ask"])
    for model in MODELS:
        runs = {}
        for variant in EVAL_VARIANTS[model]:
            run_dir = out / model / variant
            runs[variant] = run_dir
            steps.run(
                f"eval_{model}_{variant}",
                exe + ["eval", "--checkpoint", str(checkpoints[model]), "--task", *tasks, "--variant", variant,
                       "--episodes", str(sizes["episodes"]), "--human", "scripted", "--workers", str(args.workers),
                       "--seed", str(EVAL_SEED), "--out", str(run_dir), "--name", model],
            )
        if not args.dry_run:
            merged = merged_results(model, runs)
            atomic_write_json(out / model / "results.json", merged, indent=2, end="\n")
    steps.run("report", exe + ["report", *(str(out / m) for m in MODELS), "--out", str(out / "report")])
    if args.dry_run:
        return 0
    summary = summary_table(out, tasks)
    atomic_write_text(out / "summary.md", summary + "\n")
    print(summary)
    print(f"\nTotal time: {(time.monotonic() - start) / 60:.1f} min; results: {out}/<model>/results.json")
    return 0


def summary_table(out: Path, tasks: list[str]) -> str:
    """Per family: basic SR, mix SR of both models, ambiguous SR of both and the lift of asking."""
    res = {m: json.loads((out / m / "results.json").read_text())["by_variant"] for m in MODELS}

    def sr(model: str, variant: str, task: str) -> float | None:
        return res[model].get(variant, {}).get(task, {}).get("sr")

    def fmt(v: float | None) -> str:
        return "–" if v is None else f"{v:.1f}"

    lines = [
        "| family | basic SR | mix SR CollabVLA | mix SR No-Ask | ambiguous SR CollabVLA | ambiguous SR No-Ask | "
        "lift of asking |",
        "|---|---|---|---|---|---|---|",
    ]
    for t in tasks:
        a, b = sr("collabvla", "ambiguous", t), sr("no_ask", "ambiguous", t)
        lift = None if a is None or b is None else a - b
        lines.append(
            f"| {t} | {fmt(sr('collabvla', 'basic', t))} | {fmt(sr('collabvla', 'mix', t))} | "
            f"{fmt(sr('no_ask', 'mix', t))} | {fmt(a)} | {fmt(b)} | {'–' if lift is None else f'{lift:+.1f}'} |"
        )
    return "\n".join(lines)
