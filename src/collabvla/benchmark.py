"""``collabvla benchmark`` (behind ``make benchmark``): one multi-task CollabVLA on all eight Collab-Sim families.

The whole recipe, each step an ordinary CLI command printed before it runs:

1. ``collabvla collect``: expert demos of every family, ``mix`` episodes (the paper's 50/30/20 variants) and
   ``ambiguous`` ones, into ``OUT/data/{mix,ambiguous}`` (one LeRobot dataset per robot); with ``--miss-demos
   N`` also N demos per pick-and-place family of a missed grasp and its recovery (``OUT/data/miss``, read by
   stages 1 and 2); with ``--scene-frames N`` also ``collabvla scene-frames`` of N new scenes per pick-and-place
   family (``OUT/data/scenes.npz``: the arm driven around the item, labelled for the reader's keypoint loss, read
   by stage 1 through ``data.keypoint_scenes``);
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
work (demos, steps, episodes), never the wall time. The step machinery (printing, records, skipping, resuming)
is ``collabvla.steps``; ``collabvla table2`` runs this recipe for every row of Table 2 (its pieces below:
``collect_steps``, ``stage0_args``, ``stage1_args``, ``stage2_args``, ``eval_command``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from collabvla.cli_args import (
    add_task,
    non_negative_float,
    non_negative_int,
    positive_float,
    positive_int,
    usage_error,
)
from collabvla.errors import ConfigError
from collabvla.io import atomic_write_json, atomic_write_text
from collabvla.sim.names import TASKS
from collabvla.steps import AblationCopy, Step, Steps, dataset_roots, expected_roots, train_command

DEFAULT_MINUTES = 150.0
EVAL_SEED = 100_000  # evaluation episodes play seeds from here; collection uses seeds below it
AMBIGUOUS_SEED = 50_000  # the ambiguous demos' seeds (the mix demos start at 0)
MISS_SEED = 60_000  # the missed-grasp demos' seeds (``--miss-demos``)
SCENE_SEED = 70_000  # the scene frames' seeds (``--scene-frames``)
WRIST_COLLECT_FLAGS = ("--wrist-camera",)  # --wrist-camera: what every collection adds
WRIST_STAGE1_SETTING = "model.action_expert.wrist_camera=true"  # and stage 1's --set (stage 2 by --init)
SCENE_FRAMES_PER_SAMPLE = 8  # data.keypoint_scene_frames with --scene-frames (64 per step at batch 8)
DEMO_VARIANTS = ("mix", "ambiguous")  # what `collect` records, one dataset folder each
MISS_FOLDER = "miss"  # OUT/data/miss: ``mix`` demos whose first grasp of a subgoal misses and is made again
# Work per nominal minute (rates measured on a quiet 2-core machine, see docs/benchmark.md). Stage 1's share was
# re-sized from the first complete run at the default budget (2026-12-19: 4200 stage-1 steps, 75% warm-up, left
# ~50 of the 150 minutes unused and reached 10% basic SR) towards the longest recipe measured (10000 steps, 40%
# warm-up: 39%): 7800 steps, 40% warm-up, about 86 minutes at that run's 0.53 / 0.75 s per warm-up / joint step.
DEMOS_PER_MINUTE = 0.4  # demos per family and variant (60 at 150 minutes)
STEPS = {0: 8.0, 1: 52.0, 2: 10.0}  # optimiser steps per nominal minute, per stage
# Stage 1's recipe for the random tiny backbone (docs/benchmark.md, "A keypoint label for the reader"): the DiT
# reads the frame through the conv reader, sees 8 extra demo frames per sample (batch 8: 64 per step), trains
# alone on them for the first WARMUP_FRACTION of its steps, with its condition gated shut at first, a keypoint
# label from simulator state on those frames, and the goal reader, through which the human's answer reaches the
# reader ("A goal reader: the answer steers the arm"); every family's frames drawn equally often, whatever the
# length of its demos (``DataConfig.balance_families``).
STAGE1_BATCH_SIZE = "8"
STAGE1_SETTINGS = (
    "model.action_expert.observation_encoder=conv",
    "model.action_expert.condition_gate=true",
    "data.action_frames=8",
    "data.image_shift=2",
    "model.loss.keypoints=5",
    "model.action_expert.goal_reader=true",
    "data.balance_families=true",
)
WARMUP_FRACTION = 0.4
EPISODES_PER_MINUTE = 0.067  # eval episodes per family and variant (10 at 150 minutes)
LR, BATCH_SIZE = "1e-3", "16"
SCHEDULER = "constant_with_warmup"
MODELS = ("collabvla", "no_ask")
EVAL_VARIANTS = {"collabvla": ("basic", "mix", "ambiguous"), "no_ask": ("mix", "ambiguous")}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_recipe_arguments(parser, DEFAULT_MINUTES, "runs/benchmark")
    parser.add_argument(
        "--set", action="append", default=[], dest="stage1_settings", metavar="PATH=VALUE",
        help="one more stage-1 setting after the recipe's (repeatable; as `collabvla train --set`), to measure a "
        "change of recipe; stage 2 inherits it through --init. A changed setting restarts stage 1 and what follows",
    )
    parser.add_argument(
        "--miss-demos", type=non_negative_int, default=0, metavar="N",
        help="also collect N demos per pick-and-place family of a missed grasp and its recovery (`collect --fault "
        "miss --fault-fraction 1`, OUT/data/miss) and train stages 1 and 2 on them too (default 0: none)",
    )
    parser.add_argument(
        "--wrist-camera", action="store_true",
        help="also record a camera on the gripper (`collect --wrist-camera`) and give stages 1 and 2 a reader of its "
        "frames (model.action_expert.wrist_camera=true); the evaluations then render it too",
    )
    parser.add_argument(
        "--random-start", type=non_negative_float, nargs=2, default=None, metavar=("REACH", "LIFT"),
        help="the mix and ambiguous demos start from the rest pose plus a random offset (`collect --random-start "
        "REACH LIFT`, metres, e.g. 0.08 0.06), so a grasp's time varies between demos (default: the rest pose)",
    )
    parser.add_argument(
        "--scene-frames", type=non_negative_int, default=0, metavar="N",
        help="also render N new scenes per pick-and-place family with the arm around the item (`collabvla "
        f"scene-frames`, OUT/data/scenes.npz) and add {SCENE_FRAMES_PER_SAMPLE} of their frames to every stage-1 "
        "sample for the reader's keypoint loss (default 0: none)",
    )


def add_recipe_arguments(parser: argparse.ArgumentParser, minutes: float, out: str) -> None:
    """The flags ``benchmark`` and ``table2`` share, with their own default budget and output folder."""
    parser.add_argument(
        "--minutes",
        type=positive_float,
        default=minutes,
        help=f"nominal budget on a quiet 2-core machine (default {minutes:g}); fixes the work, not wall time",
    )
    add_task(parser, default=TASKS, help=f"families, or all (default): {', '.join(TASKS)}")
    parser.add_argument(
        "--demos", type=positive_int, default=None, help="demos per family and variant (default: --minutes)"
    )
    parser.add_argument("--episodes", type=positive_int, default=None, help="eval episodes per family and variant")
    parser.add_argument("--workers", type=positive_int, default=2, help="processes for collection and evaluation")
    parser.add_argument("--out", default=out, help=f"output folder (default {out})")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--dry-run", action="store_true", help="print the commands, run nothing")


def plan_sizes(minutes: float, demos: int | None = None, episodes: int | None = None) -> dict[str, Any]:
    """The work a nominal budget of ``minutes`` buys: demos, steps per stage (``warmup``: stage 1's DiT-only
    steps among them), eval episodes."""
    steps = {stage: max(10, round(minutes * rate)) for stage, rate in STEPS.items()}
    return {
        "demos": demos or max(4, round(minutes * DEMOS_PER_MINUTE)),
        "steps": steps,
        "warmup": warmup_steps(steps[1], WARMUP_FRACTION),
        "episodes": episodes or max(2, round(minutes * EPISODES_PER_MINUTE)),
    }


def warmup_steps(steps: int, fraction: float) -> int:
    """Stage 1's DiT-only steps: ``fraction`` of its ``steps``, leaving at least one joint step."""
    return min(steps - 1, round(steps * fraction))


def cli() -> list[str]:
    """How a step calls ``collabvla``: this interpreter, so the steps run in the same environment."""
    return [sys.executable, "-m", "collabvla.cli"]


def collect_steps(out: Path, tasks: list[str], demos: int, workers: int, seed: int,
                  flags: tuple[str, ...] = ()) -> list[Step]:
    """``collabvla collect`` of every family, ``mix`` demos from ``seed`` and ``ambiguous`` ones from ``seed +
    AMBIGUOUS_SEED``, into ``out/data/<variant>`` (resumed when a folder already holds episodes); ``flags``: more
    collect flags (``--wrist-camera``)."""
    seeds = {"mix": seed, "ambiguous": seed + AMBIGUOUS_SEED}
    return [collect_step(f"collect_{v}", out / "data" / v, tasks, v, demos, workers, seeds[v], flags)
            for v in DEMO_VARIANTS]


def collect_step(name: str, folder: Path, tasks: list[str], variant: str, demos: int, workers: int, seed: int,
                 flags: tuple[str, ...] = ()) -> Step:
    """One ``collabvla collect`` into ``folder`` (``flags``: its fault or camera flags), resumed when it already
    holds episodes."""
    cmd = cli() + ["collect", "--task", *tasks, "--variant", variant, *flags, "--episodes", str(demos),
                   "--workers", str(workers), "--out", str(folder), "--seed", str(seed), "--quiet"]
    return Step(name, tuple(cmd + (["--resume"] if dataset_roots(folder) else [])))


def random_start_flags(random_start: tuple[float, float] | None) -> tuple[str, ...]:
    """``collect --random-start REACH LIFT`` for ``--random-start``; checked here, before anything runs (a missed
    grasp's demos keep the rest pose: ``collect`` refuses a random start with ``--fault-fraction``)."""
    if random_start is None:
        return ()
    from collabvla.sim.random_start import RandomStart

    RandomStart(*random_start)  # ValueError on a zero offset
    return ("--random-start", *(f"{v:g}" for v in random_start))


def data_roots(out: Path, tasks: list[str]) -> list[str]:
    """The dataset folders :func:`collect_steps` writes under ``out/data``."""
    return [str(r) for v in DEMO_VARIANTS for r in expected_roots(out / "data" / v, tasks)]


def miss_tasks(tasks: list[str]) -> list[str]:
    """The families among ``tasks`` whose expert can miss a grasp and recover (all but the drawer)."""
    from collabvla.sim.names import MISS_TASKS

    return [t for t in tasks if t in MISS_TASKS]


def miss_step(out: Path, tasks: list[str], demos: int, workers: int, seed: int, flags: tuple[str, ...] = ()) -> Step:
    """``collabvla collect --fault miss --fault-fraction 1`` of the pick-and-place families among ``tasks``: every
    demo's first grasp of one subgoal closes short of its item and the expert grasps again (docs/sim.md, "A
    missed grasp and its recovery"); ``mix`` episodes from ``seed + MISS_SEED`` into ``out/data/miss``; ``flags``:
    more collect flags (``--wrist-camera``)."""
    return collect_step("collect_miss", out / "data" / MISS_FOLDER, miss_tasks(tasks), "mix", demos, workers,
                        seed + MISS_SEED, ("--fault", "miss", "--fault-fraction", "1", *flags))


def miss_roots(out: Path, tasks: list[str]) -> list[str]:
    """The dataset folders :func:`miss_step` writes."""
    return [str(r) for r in expected_roots(out / "data" / MISS_FOLDER, miss_tasks(tasks))]


def scene_frames_step(out: Path, tasks: list[str], scenes: int, workers: int, seed: int) -> Step:
    """``collabvla scene-frames`` of the pick-and-place families among ``tasks``, ``scenes`` new scenes each from
    ``seed + SCENE_SEED``, into ``out/data/scenes.npz``."""
    cmd = cli() + ["scene-frames", "--task", *miss_tasks(tasks), "--scenes", str(scenes), "--seed",
                   str(seed + SCENE_SEED), "--workers", str(workers), "--out", str(scene_frames_path(out)), "--quiet"]
    return Step("scene_frames", tuple(cmd))


def scene_frames_path(out: Path) -> Path:
    return out / "data" / "scenes.npz"


def scene_frames_settings(out: Path) -> list[str]:
    """Stage 1's flags that read :func:`scene_frames_step`'s file."""
    return ["--set", f"data.keypoint_scenes={scene_frames_path(out)}",
            "--set", f"data.keypoint_scene_frames={SCENE_FRAMES_PER_SAMPLE}"]


def stage_step(name: str, stage: int, out: Path, steps: int, threads: str, seed: int, extra: list[str]) -> Step:
    """One ``collabvla train`` step of this recipe (its scheduler; ``--resume`` when interrupted)."""
    return Step(name, tuple(train_command(cli(), stage, out, steps, threads, seed, extra, SCHEDULER)))


def stage0_args(roots: list[str]) -> list[str]:
    """Stage 0 (visual pre-training) of the random ``tiny`` backbone on the demos' renderings."""
    return ["--data", *roots, "--preset", "tiny", "--lr", LR, "--batch-size", BATCH_SIZE]


DIT_ONLY_SETTINGS = ("data.action_frames", "model.loss.keypoints")  # what only a DiT-style action head reads


def stage1_args(roots: list[str], backbone: Path, warmup: int, dit: bool = True) -> list[str]:
    """Stage 1 on the stage-0 backbone (frozen ``W0``) with the measured recipe (``STAGE1_SETTINGS``) and its
    first ``warmup`` steps DiT-only. ``dit=False`` (the token head, which has no DiT): without the DiT's extra
    action frames, keypoint label and warm-up."""
    return ["--data", *roots, "--preset", "tiny", "--backbone", str(backbone), "--lr", LR,
            *stage1_recipe_args(warmup, dit)]


def stage1_recipe_args(warmup: int, dit: bool = True) -> list[str]:
    """Stage 1's batch size and ``--set`` flags (``STAGE1_SETTINGS``, the first ``warmup`` steps DiT-only);
    ``dit=False``: without what only a DiT reads (``DIT_ONLY_SETTINGS``) and without the warm-up."""
    settings = [s for s in STAGE1_SETTINGS if dit or not s.startswith(DIT_ONLY_SETTINGS)]
    recipe = [a for s in (*settings, f"train.action_warmup_steps={warmup if dit else 0}") for a in ("--set", s)]
    return ["--batch-size", STAGE1_BATCH_SIZE, *recipe]


def check_stage1_settings(settings: list[str]) -> None:
    """Fail at once (``ConfigError``, by path) when a ``--set`` of stage 1 cannot apply to the recipe's ``tiny``
    model: a typo would otherwise surface only after the collections and stage 0."""
    from collabvla.config import CollabVLAConfig
    from collabvla.train.run_config import apply_overrides, parse_overrides

    overrides = parse_overrides([*STAGE1_SETTINGS, *settings])
    apply_overrides(CollabVLAConfig.preset("tiny"), [o for o in overrides if o.under("model")], prefix="model")


def stage2_args(roots: list[str], init: Path) -> list[str]:
    """Stage 2 (reflection tuning) from the stage-1 checkpoint ``init`` (its config, ablation included)."""
    return ["--data", *roots, "--init", str(init), "--batch-size", BATCH_SIZE]


def eval_command(checkpoint: Path, tasks: list[str], variant: str, episodes: int, human: str, workers: int,
                 out: Path, name: str) -> list[str]:
    """``collabvla eval`` on the evaluation seeds (from ``EVAL_SEED``: never collected), the same for every model."""
    return cli() + ["eval", "--checkpoint", str(checkpoint), "--task", *tasks, "--variant", variant,
                    "--episodes", str(episodes), "--human", human, "--workers", str(workers),
                    "--seed", str(EVAL_SEED), "--out", str(out), "--name", name]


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
    from collabvla.quickstart import choose_threads, idle_cpus

    tasks = list(args.task)  # the parser has checked every flag
    # stage 1's own --set flags: the wrist camera's first, so a wrist option of --set checks against it
    stage1_settings = [*([WRIST_STAGE1_SETTING] if args.wrist_camera else []), *args.stage1_settings]
    try:
        check_stage1_settings(stage1_settings)
        starts = random_start_flags(args.random_start)  # collect flags of the mix and ambiguous demos
    except (ConfigError, ValueError) as exc:
        return usage_error("collabvla benchmark", str(exc))
    extra_stage1 = [a for setting in stage1_settings for a in ("--set", setting)]
    camera = WRIST_COLLECT_FLAGS if args.wrist_camera else ()  # collect flags of every demo collection
    misses = args.miss_demos if miss_tasks(tasks) else 0
    scenes = args.scene_frames if miss_tasks(tasks) else 0
    sizes = plan_sizes(args.minutes, args.demos, args.episodes)
    out = Path(args.out)
    steps = Steps(out, "benchmark", args.dry_run)
    start = time.monotonic()
    print(
        f"CollabVLA benchmark: {len(tasks)} families, {sizes['demos']} demos per family and variant (mix, ambiguous), "
        f"steps {sizes['steps'][0]}/{sizes['steps'][1]}/{sizes['steps'][2]} (stages 0/1/2; the first "
        f"{sizes['warmup']} of stage 1 train the DiT alone), {sizes['episodes']} eval "
        f"episodes per family and variant; a {args.minutes:g}-minute budget on a quiet 2-core machine"
        + (f"; {misses} missed-grasp demos per pick-and-place family" if misses else "")
        + (f"; {scenes} scenes of scene frames per pick-and-place family" if scenes else "")
        + ("; with a wrist camera" if args.wrist_camera else "")
        + ("; demos from random start poses" if starts else "")
    )
    roots = data_roots(out, tasks)  # stage 0 reads these; stages 1 and 2 also the missed-grasp demos
    policy_roots = roots + (miss_roots(out, tasks) if misses else [])
    threads = str(choose_threads(idle_cpus()))
    stage_steps = sizes["steps"]
    checkpoints = {"collabvla": out / "stage2" / "model", "no_ask": out / "models" / "no_ask"}
    steps.execute([
        *collect_steps(out, tasks, sizes["demos"], args.workers, args.seed, (*camera, *starts)),
        *([miss_step(out, tasks, misses, args.workers, args.seed, camera)] if misses else []),
        *([scene_frames_step(out, tasks, scenes, args.workers, args.seed)] if scenes else []),
        stage_step("stage0", 0, out / "stage0", stage_steps[0], threads, args.seed, stage0_args(roots)),
        stage_step("stage1", 1, out / "stage1", stage_steps[1], threads, args.seed,
                   stage1_args(policy_roots, out / "stage0" / "backbone", sizes["warmup"])
                   + (scene_frames_settings(out) if scenes else []) + extra_stage1),
        stage_step("stage2", 2, out / "stage2", stage_steps[2], threads, args.seed,
                   stage2_args(policy_roots, out / "stage1" / "model")),
        Step("no_ask", copy=AblationCopy(checkpoints["collabvla"], checkpoints["no_ask"], "no_ask",
                                         "the stage-2 weights with question triggering off")),
    ])
    for model in MODELS:
        runs = {}
        for variant in EVAL_VARIANTS[model]:
            run_dir = out / model / variant
            runs[variant] = run_dir
            steps.run(f"eval_{model}_{variant}", eval_command(checkpoints[model], tasks, variant, sizes["episodes"],
                                                              "scripted", args.workers, run_dir, model))
        if not args.dry_run:
            merged = merged_results(model, runs)
            atomic_write_json(out / model / "results.json", merged, indent=2, end="\n")
    steps.run("report", cli() + ["report", *(str(out / m) for m in MODELS), "--out", str(out / "report")],
              record=False)  # cheap, and it must read the results of a step that ran again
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
