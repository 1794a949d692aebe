"""``collabvla quickstart`` (behind ``make quickstart``): the whole pipeline on this CPU, in one command.

1. ``collabvla collect``: scripted-expert demos of one Collab-Sim family, ``ambiguous`` and ``basic`` episodes;
2. ``collabvla train --stage 1`` (action grounding) and ``--stage 2`` (reflection tuning) of ``tiny``;
3. the No-Ask model: the same trained weights with question triggering disabled (the paper's No-Ask);
4. ``collabvla eval`` of both on the same ``ambiguous`` episodes with the scripted human;
5. ``collabvla report``: the Table 2-style comparison, plus the SR of a competent policy that picks one of the
   plausible targets at random (from the episodes' hidden scripts), so the gain of asking is read against it.

Every step is an ordinary CLI command, printed before it runs, so the quickstart is also a recipe to copy.
Output: ``runs/quickstart/{data,stage1,stage2,collabvla,no_ask,report}``; each evaluated model's
``results.json`` is in ``runs/quickstart/<model>/``. The time budget (``--minutes``) is split across stages.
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

from collabvla.sim.names import TASKS

DEFAULT_TASK = "put_carrot_on_plate"
# Shares of the time budget: stage 1, stage 2 (collection and evaluation are sized by episode counts).
STAGE1_SHARE, STAGE2_SHARE = 0.42, 0.10
# Stage-1 optimiser settings for tiny (LoRA, DiT and vision tower from scratch learn faster at 1e-3 than at 3e-4).
STAGE1_LR, BATCH_SIZE = "1e-3", "16"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--minutes", type=float, default=30.0, help="overall time budget (default 30)")
    parser.add_argument("--episodes", type=int, default=20, help="evaluation episodes per model (ambiguous)")
    parser.add_argument("--demos", type=int, default=None, help="expert demos per variant (default from --minutes)")
    parser.add_argument("--task", default=DEFAULT_TASK, choices=TASKS, help="the Collab-Sim family to use")
    parser.add_argument("--workers", type=int, default=2, help="processes for collection and evaluation")
    parser.add_argument("--out", default="runs/quickstart", help="output folder")
    parser.add_argument("--seed", type=int, default=0)


def _threads() -> int:
    """torch threads per training process: 1 on a small or busy machine, where 2 threads collapse throughput
    (measured on 2 cores under load: 11.7 -> 1.5 steps/s with 2 threads; 1 thread held 6.2)."""
    cpus = os.cpu_count() or 1
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else 0.0
    return 2 if cpus >= 4 and load < cpus / 2 else 1


def _run(cmd: list[str], log: Path) -> None:
    print(f"\n$ {shlex.join(cmd)}", flush=True)
    t = time.monotonic()
    proc = subprocess.run(cmd)
    if proc.returncode != 0:
        raise SystemExit(f"quickstart: step failed (exit {proc.returncode}): {shlex.join(cmd)}")
    with log.open("a") as f:
        f.write(json.dumps({"cmd": cmd, "seconds": round(time.monotonic() - t, 1)}) + "\n")


def _no_ask_copy(checkpoint: Path, target: Path) -> Path:
    """The No-Ask model: the trained weights, with ``use_ask`` off (Sec. 4: question triggering disabled)."""
    from collabvla import CollabVLA

    model = CollabVLA.from_pretrained(checkpoint)
    model.config = model.config.with_ablation("no_ask")
    return model.save_pretrained(target)


def random_choice_sr(run_dir: Path) -> float | None:
    """SR (%) of a competent policy choosing among each ambiguous episode's candidates at random."""
    logs = [json.loads(line) for line in (run_dir / "episodes.jsonl").read_text().splitlines() if line.strip()]
    odds = [1.0 / e["num_candidates"] for e in logs if e.get("num_candidates")]
    return 100.0 * sum(odds) / len(odds) if odds else None


def run(args: argparse.Namespace) -> int:
    if args.minutes <= 0 or args.episodes < 1 or args.workers < 1:
        sys.stderr.write("collabvla quickstart: error: --minutes, --episodes and --workers must be positive\n")
        return 2
    start = time.monotonic()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log = out / "steps.jsonl"
    exe = [sys.executable, "-m", "collabvla.cli"]
    demos = args.demos or max(6, round(args.minutes * 1.6))
    threads = str(_threads())
    print(
        f"CollabVLA quickstart: task {args.task}, {demos} demos per variant, budget {args.minutes:g} min, "
        f"{args.episodes} eval episodes per model, torch threads per process {threads}"
    )

    data = [out / "data" / v for v in ("ambiguous", "basic")]
    for root, variant in zip(data, ("ambiguous", "basic")):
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
    minutes = args.minutes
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
            "--minutes",
            f"{minutes * STAGE1_SHARE:.2f}",
            "--threads",
            threads,
            "--seed",
            str(args.seed),
            "--no-progress",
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
            "--minutes",
            f"{minutes * STAGE2_SHARE:.2f}",
            "--threads",
            threads,
            "--seed",
            str(args.seed),
            "--no-progress",
        ],
        log,
    )
    models = {
        "collabvla": out / "stage2" / "model",
        "no_ask": _no_ask_copy(out / "stage2" / "model", out / "models" / "no_ask"),
    }
    for name, ckpt in models.items():
        _run(
            exe
            + [
                "eval",
                "--checkpoint",
                str(ckpt),
                "--tasks",
                args.task,
                "--variant",
                "ambiguous",
                "--episodes",
                str(args.episodes),
                "--human",
                "scripted",
                "--workers",
                str(args.workers),
                "--out",
                str(out / name),
                "--name",
                name,
            ],
            log,
        )
    _run(exe + ["report", str(out / "collabvla"), str(out / "no_ask"), "--out", str(out / "report")], log)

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
        f"| competent policy choosing a candidate at random | {chance:.1f} |" if chance is not None else "",
        "",
        f"Asking changes SR by {sr['collabvla'] - sr['no_ask']:+.1f} points over No-Ask (measured, not asserted).",
        f"Report (Markdown, LaTeX, plots): {out / 'report'}; results: {out}/<model>/results.json",
        f"Total time: {(time.monotonic() - start) / 60:.1f} min",
    ]
    summary = "\n".join(line for line in lines if line is not None)
    print(summary)
    (out / "summary.md").write_text(summary + "\n")
    return 0
