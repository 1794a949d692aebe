"""``collabvla table2`` (behind ``make table2``): the paper's Table 2, every row trained and evaluated here.

Rows (Sec. 4): CollabVLA, No-MG, No-Ask, No-FiLM, No-Ref, No-MoE, No-Tuning, the baselines pi0, pi0-Collab, OpenVLA
and OpenVLA-Collab (``CollabVLAConfig.with_baseline``), and CollabVLA asking a misleading human. Each trains only
what it needs, sharing the rest:

1. collection and stage 0 once, as the benchmark does (``collabvla.benchmark``; or reused from a finished
   benchmark run with ``--from-benchmark DIR``);
2. CollabVLA's stage 1 (the benchmark's recipe) serves three rows: No-Tuning is that checkpoint as the final model,
   No-Ref runs only stage 2 from it (without the Context Reflection data), and CollabVLA's own stage 2 follows it;
3. No-Ask and the misleading row reuse CollabVLA's stage-2 weights (No-Ask: asking off; misleading: the other
   human at evaluation);
4. No-MG, No-FiLM and No-MoE train both stages themselves: their switch changes stage 1 (text-only goals in its
   data, no FiLM layers in the DiT, one shared LoRA instead of the Control expert); so do the baselines, whose
   action head differs (``--baseline``): pi0 and OpenVLA train stage 1 only (they neither reflect nor ask), their
   Collab versions both (OpenVLA's stage 1 without the DiT's extra frames, keypoints and warm-up);
5. every row ``collabvla eval`` on the same ``mix`` seeds of every family (``OUT/<row>/results.json``), then
   ``collabvla report`` of all eight rows (``OUT/report``: Markdown, LaTeX, plots; Time normalised across all
   rows) and ``OUT/orderings.json``: whether each ordering the paper claims holds here, with every row's numbers
   and 95% intervals (``collabvla.eval.orderings``).

Every step is an ordinary CLI command printed before it runs; a finished one is skipped on a rerun and an
interrupted training resumes (``collabvla.steps``). ``--minutes`` fixes the work, never the wall time.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from collabvla import benchmark
from collabvla.cli_args import positive_int, usage_error
from collabvla.eval.orderings import Claim, combine, evaluate, row_stats
from collabvla.io import atomic_write_json, atomic_write_text
from collabvla.steps import AblationCopy, Step, Steps, dataset_roots

PROG = "collabvla table2"
# A Table 2 minute buys what BENCHMARK_SHARE of a benchmark minute buys per run (demos, steps, episodes): the
# recipe repeats the training (8 stage-1 and 7 stage-2 runs against one each) and evaluates 12 rows. An estimate
# from those counts (docs/table2.md, "Budget"), not a measurement: the default sizes each run as the benchmark's 150.
BENCHMARK_SHARE = 0.25
DEFAULT_MINUTES = 600.0
VARIANT = "mix"  # the paper's suite: 50/30/20 long-horizon / ambiguous / clutter episodes
TRAINED = ("collabvla", "no_mg", "no_film", "no_moe")  # the ablation arms that train their own stage 1 and 2
BASELINE_ARMS = ("pi0", "pi0_collab", "openvla", "openvla_collab")  # their own stage 1, and stage 2 if they reflect
PLAIN_BASELINES = ("pi0", "openvla")  # no reflection, no asking: no stage 2
TOKEN_ARMS = ("openvla", "openvla_collab")  # the token head: no DiT
BENCHMARK_RECORDS = ("collect_mix", "collect_ambiguous", "stage0")  # what --from-benchmark reuses
BENCHMARK_ONLY = ("stage1", "stage2")  # benchmark step records table2 never writes: a benchmark's OUT


@dataclass(frozen=True)
class Row:
    """One row of Table 2: its folder under OUT (and results' model name), its label, the model it evaluates
    (a key of :func:`checkpoints`) and who answers its questions."""

    name: str
    label: str
    model: str
    human: str = "scripted"


ROWS = (
    Row("collabvla", "CollabVLA", "collabvla"),
    Row("no_mg", "No-MG", "no_mg"),
    Row("no_ask", "No-Ask", "no_ask"),
    Row("no_film", "No-FiLM", "no_film"),
    Row("no_ref", "No-Ref", "no_ref"),
    Row("no_moe", "No-MoE", "no_moe"),
    Row("no_tuning", "No-Tuning", "no_tuning"),
    Row("pi0", "pi0", "pi0"),
    Row("pi0_collab", "pi0-Collab", "pi0_collab"),
    Row("openvla", "OpenVLA", "openvla"),
    Row("openvla_collab", "OpenVLA-Collab", "openvla_collab"),
    Row("misleading", "CollabVLA + misleading human", "collabvla", "misleading"),
)
PAPER_ROWS = tuple(r.name for r in ROWS if r.name != "misleading")  # the rows of the paper's Table 2
ABLATION_ROWS = tuple(r for r in PAPER_ROWS if r not in BASELINE_ARMS)  # CollabVLA and its ablations
SR_CHAIN = ("collabvla", "no_mg", "no_ask", "no_film", "no_ref", "no_moe", "no_tuning")  # Sec. 4, on SR


def add_arguments(parser: argparse.ArgumentParser) -> None:
    benchmark.add_recipe_arguments(parser, DEFAULT_MINUTES, "runs/table2")
    parser.add_argument(
        "--from-benchmark",
        type=Path,
        default=None,
        metavar="DIR",
        help="reuse a benchmark run's demos (DIR/data) and stage-0 backbone instead of collecting and pre-training",
    )
    parser.add_argument(
        "--bootstrap", type=positive_int, default=1000, help="bootstrap replicates of the Time/Dream intervals"
    )
    parser.add_argument(
        "--max-steps", type=positive_int, default=None, help="cap control steps per evaluation episode (smoke tests)"
    )


def plan_sizes(minutes: float, demos: int | None = None, episodes: int | None = None) -> dict[str, Any]:
    """The work a nominal Table 2 budget of ``minutes`` buys per run (``benchmark.plan_sizes`` of its share)."""
    return benchmark.plan_sizes(minutes * BENCHMARK_SHARE, demos, episodes)


def checkpoints(out: Path) -> dict[str, Path]:
    """Where each evaluated model lives: the trained arms' stage 2, No-Ref's stage 2 and the two copies."""
    found = {arm: out / "train" / arm / "stage2" / "model"
             for arm in (*TRAINED, "no_ref", *(a for a in BASELINE_ARMS if a not in PLAIN_BASELINES))}
    found.update({name: out / "models" / name for name in ("no_ask", "no_tuning")})
    found.update({a: out / "train" / a / "stage1" / "model" for a in PLAIN_BASELINES})  # they neither reflect nor ask
    return found


def plan(out: Path, tasks: list[str], sizes: dict[str, Any], workers: int, seed: int, threads: str,
         source: Path | None = None, max_steps: int | None = None) -> list[Step]:
    """Every step of the run, in order. ``source``: a benchmark run whose demos and stage 0 are reused;
    ``max_steps``: a cap on each evaluation episode's control steps (smoke tests)."""
    if source is None:
        steps = benchmark.collect_steps(out, tasks, sizes["demos"], workers, seed)
        roots = benchmark.data_roots(out, tasks)
        steps.append(benchmark.stage_step("stage0", 0, out / "stage0", sizes["steps"][0], threads, seed,
                                          benchmark.stage0_args(roots)))
        backbone = out / "stage0" / "backbone"
    else:
        steps = []
        roots = [str(r) for v in benchmark.DEMO_VARIANTS for r in dataset_roots(source / "data" / v)]
        backbone = source / "stage0" / "backbone"
    n1, n2 = sizes["steps"][1], sizes["steps"][2]
    train, models = out / "train", out / "models"
    final = checkpoints(out)

    def arm(name: str) -> list[Step]:
        switch = [] if name == "collabvla" else ["--baseline" if name in BASELINE_ARMS else "--ablation", name]
        stage1 = benchmark.stage1_args(roots, backbone, sizes["warmup"], dit=name not in TOKEN_ARMS) + switch
        steps = [benchmark.stage_step(f"stage1_{name}", 1, train / name / "stage1", n1, threads, seed, stage1)]
        if name in PLAIN_BASELINES:  # a plain baseline has no stage 2
            return steps
        return steps + [benchmark.stage_step(f"stage2_{name}", 2, train / name / "stage2", n2, threads, seed,
                                             benchmark.stage2_args(roots, train / name / "stage1" / "model"))]

    stage1 = train / "collabvla" / "stage1" / "model"
    steps += arm("collabvla")
    steps += [
        Step("no_ask", copy=AblationCopy(final["collabvla"], final["no_ask"], "no_ask",
                                         "CollabVLA's stage-2 weights, question triggering off")),
        Step("no_tuning", copy=AblationCopy(stage1, final["no_tuning"], "no_tuning",
                                            "CollabVLA's stage-1 weights as the final model")),
        Step("no_ref_stage1", copy=AblationCopy(stage1, models / "no_ref_stage1", "no_ref",
                                                "CollabVLA's stage-1 weights, for a stage 2 without reflection data")),
        benchmark.stage_step("stage2_no_ref", 2, train / "no_ref" / "stage2", n2, threads, seed,
                             benchmark.stage2_args(roots, models / "no_ref_stage1")),
    ]
    for name in (*TRAINED[1:], *BASELINE_ARMS):
        steps += arm(name)
    for row in ROWS:
        cmd = benchmark.eval_command(final[row.model], tasks, VARIANT, sizes["episodes"], row.human, workers,
                                     out / row.name, row.name)
        cap = ["--max-steps", str(max_steps)] if max_steps else []
        steps.append(Step(f"eval_{row.name}", tuple(cmd + cap)))
    report = benchmark.cli() + ["report", *(str(out / r.name) for r in ROWS),
                                "--labels", ",".join(r.label for r in ROWS), "--out", str(out / "report")]
    steps.append(Step("report", tuple(report), always=True))
    return steps


def claims(stats: dict[str, dict[str, Any]]) -> list[Claim]:
    """The orderings the paper claims (Sec. 4, Table 2): the SR chain and No-Ask's speed over CollabVLA and its
    ablations, CollabVLA's SR over the baselines and its Dream over every row that asks (the misleading row is
    ours)."""
    label = {r.name: r.label for r in ROWS}
    pairs = zip(SR_CHAIN[:-1], SR_CHAIN[1:], strict=True)
    chain = [Claim(f"SR: {label[a]} > {label[b]}", "sr", a, (b,)) for a, b in pairs]
    others = tuple(r for r in ABLATION_ROWS if r != "no_ask")
    askers = tuple(r for r in PAPER_ROWS if r != "collabvla" and stats[r]["asks"])
    return [
        *chain,
        Claim("No-Ask is the fastest (lowest Time) of CollabVLA and its ablations", "time", "no_ask", others),
        Claim("CollabVLA has the lowest Dream among the rows that ask", "dream", "collabvla", askers),
        Claim("CollabVLA has a higher SR than the baselines", "sr", "collabvla", BASELINE_ARMS),
    ]


def orderings(out: Path, replicates: int, seed: int) -> dict[str, Any]:
    """``orderings.json``'s content from the rows' ``OUT/<row>/results.json``."""
    results = {r.name: json.loads((out / r.name / "results.json").read_text()) for r in ROWS}
    stats = row_stats(results, replicates, seed)
    verdicts = [evaluate(c, stats) for c in claims(stats)]
    chain = [v for v in verdicts if v["metric"] == "sr"]
    verdicts.insert(len(chain), {"claim": "SR chain: " + " > ".join(r.label for r in ROWS if r.name in SR_CHAIN),
                                 "metric": "sr", "holds": combine([v["holds"] for v in chain]),
                                 "of": [v["claim"] for v in chain]})
    return {
        "rule": "per pair, true when the 95% intervals do not overlap and the claimed row is on the better side, "
        "false when they do not overlap and it is on the worse side, undecided when they overlap or a row has no "
        "number; a claim over several rows is false if any pair is, true if every pair is (docs/table2.md)",
        "intervals": {"sr": "Wilson, over the row's pooled episodes", "time_dream": f"percentile bootstrap over "
                      f"episodes within each row and task, {replicates} replicates, seed {seed}"},
        "rows": {r.name: {"label": r.label, "human": r.human, **stats[r.name]} for r in ROWS},
        "claims": verdicts,
    }


def summary(found: dict[str, Any]) -> str:
    """The rows' numbers with their intervals, and each claim's verdict, as Markdown."""
    def cell(n: dict[str, float] | None, digits: int) -> str:
        return "–" if n is None else f"{n['value']:.{digits}f} [{n['low']:.{digits}f}, {n['high']:.{digits}f}]"

    lines = ["| row | asks | SR % [95%] | Time [95%] | Dream [95%] |", "|---|---|---|---|---|"]
    for row in found["rows"].values():
        lines.append(f"| {row['label']} | {'yes' if row['asks'] else 'no'} | {cell(row['sr'], 1)} "
                     f"({row['successes']}/{row['episodes']}) | {cell(row['time'], 1)} | {cell(row['dream'], 2)} |")
    lines += ["", "| claimed ordering | holds here |", "|---|---|"]
    lines += [f"| {c['claim']} | {str(c['holds']).lower()} |" for c in found["claims"]]
    return "\n".join(lines)


def check_sources(out: Path, source: Path | None, tasks: list[str]) -> str | None:
    """What is wrong with ``--out``/``--from-benchmark``, or None."""
    taken = [n for n in BENCHMARK_ONLY if (out / "steps" / f"{n}.json").is_file()]
    if taken:
        return (f"--out {out} holds a benchmark run (steps/{taken[0]}.json): the rows would overwrite its folders; "
                f"give another --out with --from-benchmark {out}")
    if source is None:
        return None
    if source.resolve() == out.resolve():
        return "--from-benchmark: give the benchmark's folder and another --out"
    missing = [n for n in BENCHMARK_RECORDS if not (source / "steps" / f"{n}.json").is_file()]
    if missing or not (source / "stage0" / "backbone").is_dir():
        what = f"steps/{missing[0]}.json" if missing else "stage0/backbone"
        return f"--from-benchmark {source}: not a benchmark whose collection and stage 0 finished (no {what})"
    cmd = json.loads((source / "steps" / "collect_mix.json").read_text()).get("cmd") or []
    start = cmd.index("--task") + 1 if "--task" in cmd else len(cmd)
    collected = []
    for part in cmd[start:]:
        if part.startswith("--"):
            break
        collected.append(part)
    unseen = [t for t in tasks if t not in collected]
    if unseen:
        return f"--from-benchmark {source}: its demos have no {', '.join(unseen)} (it collected {' '.join(collected)})"
    return None


def run(args: argparse.Namespace) -> int:
    from collabvla.quickstart import choose_threads, idle_cpus

    tasks = list(args.task)  # the parser has checked every flag
    out = Path(args.out)
    problem = check_sources(out, args.from_benchmark, tasks)
    if problem:
        return usage_error(PROG, problem)
    sizes = plan_sizes(args.minutes, args.demos, args.episodes)
    start = time.monotonic()
    reuse = f"demos and stage 0 from {args.from_benchmark}" if args.from_benchmark else (
        f"{sizes['demos']} demos per family and variant (mix, ambiguous), {sizes['steps'][0]} stage-0 steps")
    print(
        f"CollabVLA Table 2: {len(ROWS)} rows on {len(tasks)} families; {reuse}; {sizes['steps'][1]} stage-1 steps "
        f"(the first {sizes['warmup']} DiT alone) and {sizes['steps'][2]} stage-2 steps per trained model; "
        f"{sizes['episodes']} {VARIANT} episodes per family and row; a {args.minutes:g}-minute budget on a quiet "
        "2-core machine"
    )
    threads = str(choose_threads(idle_cpus()))
    steps = Steps(out, "table2", args.dry_run)
    steps.execute(plan(out, tasks, sizes, args.workers, args.seed, threads, args.from_benchmark, args.max_steps))
    if args.dry_run:
        return 0
    return finish(out, args.bootstrap, args.seed, start)


def finish(out: Path, replicates: int, seed: int, start: float) -> int:
    """Write ``orderings.json`` and ``summary.md`` from the rows' results, and print the summary."""
    found = orderings(out, replicates, seed)
    atomic_write_json(out / "orderings.json", found, indent=2, end="\n")
    text = summary(found)
    atomic_write_text(out / "summary.md", text + "\n")
    print("\n" + text)
    print(f"\nTotal time: {(time.monotonic() - start) / 60:.1f} min; Table 2: {out / 'report'}; orderings: "
          f"{out / 'orderings.json'} (the same command again skips every finished step)")
    return 0
