"""``collabvla report RUN_DIR... [--out DIR] [--real-world SHEET.csv]``.

Reads each run's ``results.json`` and prints Table 2 (per task sr/len, then Time/Dream; models as rows) as
Markdown, and writes ``table2.md``, ``table2.tex``, ``sr_per_task.png`` and ``sr_vs_dream.png`` (and
``faults.md`` when a run was played with injected faults, ``collabvla eval --fault``). With
``--real-world SHEET.csv`` it also scores a filled-in real-world sheet (columns in ``docs/metrics.md``) and
prints and writes the paper's real-world table. With ``--ask-sweep DIR...`` (folders written by ``collabvla eval
--ask-thresholds``) it prints the asking trade-off and writes ``ask_tradeoff.md`` and ``ask_tradeoff.png``: SR and
asks per episode against the ask threshold, per episode variant, the calibrated point starred. Unknown or
malformed files: one line on stderr, exit 2.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from collabvla.io import atomic_write_text


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "runs", nargs="*", metavar="RUN_DIR", help="run folders holding results.json (or results.json files)"
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="where to write the report (default: a 'report' folder beside the first run, "
        "or beside the sheet)",
    )
    parser.add_argument(
        "--real-world",
        type=Path,
        default=None,
        metavar="SHEET.csv",
        help="score a filled-in real-world sheet",
    )
    parser.add_argument(
        "--ask-sweep",
        nargs="+",
        type=Path,
        default=None,
        metavar="DIR",
        help="plot the asking trade-off of these `collabvla eval --ask-thresholds` folders (e.g. one of basic and "
        "one of ambiguous episodes)",
    )
    parser.add_argument(
        "--labels", default=None, help="comma-separated row names, one per RUN_DIR (default: model)"
    )


def _default_out(args: argparse.Namespace) -> Path:
    if args.runs:
        first = Path(args.runs[0])
        run_dir = first if first.is_dir() else first.parent
        return run_dir.parent / "report"
    if args.ask_sweep:
        return Path(args.ask_sweep[0]).parent / "report"
    return Path(args.real_world).parent / "report"


def run(args: argparse.Namespace) -> int:
    from collabvla.eval import report
    from collabvla.eval.metrics import score_real_world

    if not args.runs and args.real_world is None and not args.ask_sweep:
        sys.stderr.write(
            "collabvla report: error: give at least one RUN_DIR, --real-world SHEET.csv or --ask-sweep DIR\n"
        )
        return 2
    labels = None
    if args.labels is not None:
        labels = [s.strip() for s in args.labels.split(",")]
        if len(labels) != len(args.runs):
            sys.stderr.write(
                f"collabvla report: error: --labels has {len(labels)} names for {len(args.runs)} RUN_DIRs\n"
            )
            return 2
    out = args.out if args.out is not None else _default_out(args)
    try:
        written = {}
        if args.runs:
            results = [report.load_results(r) for r in args.runs]
            table = report.build_sim_table(results, labels)
            print(report.render_sim_markdown(table))
            variants = report.render_variants_markdown(table)
            if variants:
                print("SR by episode variant (pooled over tasks; episodes in parentheses):\n")
                print(variants)
            written.update(report.write_sim_report(table, out))
            faults = report.render_faults_markdown(results)
            if faults:  # runs of `collabvla eval --fault`: asking on repeated failure
                print("Injected faults (episodes with every drop: tested):\n")
                print(faults)
                written["faults"] = atomic_write_text(Path(out) / "faults.md", faults)
        if args.real_world is not None:
            scores = score_real_world(report.read_real_world_sheet(args.real_world))
            print(report.render_real_markdown(scores))
            written.update({f"real_world_{k}": v for k, v in report.write_real_report(scores, out).items()})
        if args.ask_sweep:
            from collabvla.eval import ask_sweep

            sweeps = [ask_sweep.load_sweep(d) for d in args.ask_sweep]
            print("Asking trade-off (the same episodes at each ask threshold):\n")
            print(ask_sweep.render_sweep_markdown(sweeps))
            written.update(ask_sweep.write_sweep_report(sweeps, out))
    except (OSError, ValueError) as exc:
        sys.stderr.write(f"collabvla report: error: {exc}\n")
        return 2
    print(f"report written to {os.fspath(out)}: " + ", ".join(p.name for p in written.values()))
    return 0
