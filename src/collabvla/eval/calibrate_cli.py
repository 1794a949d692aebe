"""``collabvla calibrate``: a calibrated ask threshold for a checkpoint, with its coverage checked (KnowNo-style).

The ask head scores held-out Context Reflection samples of the datasets (episodes never trained on; their ask
label says where asking was needed: ``eval.context_reflection.heldout_ask_scores``). The samples that need help
are split at random (``--seed``) into a calibration part and a held-out part (``--heldout-fraction``); for each
``--epsilon`` the split-conformal threshold is set on the first (``collabvla.calibration``), and its miss rate on
the second, with a 95% Clopper-Pearson interval, is measured beside its false-ask rate on the samples that need
no help (all of them: they never set a threshold). The table is printed, the whole run written to
``--out``/ask_calibration_report.json (default: the checkpoint folder), and the calibration of one ε
(``--store``, default the first) written into the checkpoint as ``ask_calibration.json``, where
``CollabPolicy`` finds it; ``collabvla eval --ask-threshold`` still overrides it. docs/runtime.md, "Calibrated
asking", says what the guarantee covers and what it does not.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from collabvla.cli_args import add_quiet, fraction, miss_level, positive_int, usage_error

PROG = "collabvla calibrate"
REPORT_FILE = "ask_calibration_report.json"  # the default --out, in the checkpoint folder
NONE = "none"

if TYPE_CHECKING:  # pragma: no cover
    from collabvla.calibration import AskCalibration, CalibrationRun


def _store(text: str) -> float | str:
    """``--store``: a miss level, or ``none``."""
    return NONE if text == NONE else miss_level(text)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, help="a model folder (config.json inside)")
    parser.add_argument(
        "--data",
        nargs="+",
        required=True,
        metavar="DATA",
        help="LeRobot datasets; their held-out Context Reflection samples are scored (the training datasets: "
        "the held-out split is the episodes training never saw)",
    )
    parser.add_argument(
        "--epsilon",
        type=miss_level,
        nargs="+",
        action="extend",
        required=True,
        metavar="E",
        help="miss levels ε in (0, 1): ask in at least 1 - ε of the cases that need it (several: one row each)",
    )
    parser.add_argument(
        "--store",
        type=_store,
        default=None,
        metavar="E",
        help=f"the ε whose calibration goes into the checkpoint (default: the first --epsilon; {NONE}: only report)",
    )
    parser.add_argument(
        "--heldout-fraction",
        type=fraction,
        default=0.5,
        help="share of the needing samples kept out of calibration to check coverage on (default 0.5; 0: "
        "calibrate on all of them, check nothing)",
    )
    parser.add_argument(
        "--samples", type=positive_int, default=400, help="held-out Context Reflection samples to score (400)"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the samples drawn and of the split (default 0)")
    parser.add_argument(
        "--out", default=None, help=f"output folder for the JSON report, {REPORT_FILE} (default: the checkpoint)"
    )
    parser.add_argument("--threads", type=positive_int, default=None, help="torch threads (default: torch's own)")
    add_quiet(parser)


def _input_error(args: argparse.Namespace) -> str | None:
    checkpoint = Path(args.checkpoint)
    for name in ("config.json", "model.safetensors"):
        if not (checkpoint / name).is_file():
            return f"--checkpoint {args.checkpoint!r}: not a checkpoint folder (missing {name})"
    missing = [d for d in args.data if not (Path(d) / "meta" / "info.json").is_file()]
    if missing:
        return f"--data: not a LeRobot dataset: {missing[0]!r} (no meta/info.json)"
    if len(set(args.epsilon)) != len(args.epsilon):
        return "--epsilon: a level is given twice"
    if args.store not in (None, NONE) and args.store not in args.epsilon:
        return f"--store {args.store}: not one of --epsilon {' '.join(f'{e:g}' for e in args.epsilon)}"
    return None


def run(args: argparse.Namespace) -> int:
    problem = _input_error(args)
    if problem:
        return usage_error(PROG, problem)
    import torch

    from collabvla.model.collabvla import CollabVLA

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    try:  # an old ask_calibration.json is not read: it is about to be replaced
        model = CollabVLA.from_pretrained(args.checkpoint, with_calibration=False)
    except ValueError as exc:  # CheckpointError names the file and the problem
        return _fail(str(exc))
    if not model.config.use_ask:
        return _fail(f"--checkpoint {args.checkpoint!r}: a No-Ask model (config.use_ask=false) never asks")
    from collabvla.calibration import TooFewCasesError

    try:
        run_, report = calibrate_checkpoint(model, args)
    except TooFewCasesError as exc:
        return _fail(f"{exc} (score more with --samples, or hold out less with --heldout-fraction)")
    except ValueError as exc:  # no held-out episodes, a dataset of another robot, ...
        return _fail(str(exc))
    return _write(args, run_, report)


def calibrate_checkpoint(model: Any, args: argparse.Namespace) -> tuple[CalibrationRun, dict[str, Any]]:
    """Score, split, calibrate and check (see the module docstring): the run and its JSON report."""
    from collabvla.calibration import calibrate_and_verify
    from collabvla.eval.context_reflection import heldout_ask_scores

    scored = heldout_ask_scores(model, args.data, samples=args.samples, seed=args.seed, progress=not args.quiet)
    needing, other = scored.distinct(True), scored.distinct(False)
    source = (
        f"held-out Context Reflection samples of {', '.join(str(d) for d in args.data)} (seed {args.seed}): "
        f"{needing['samples']} need help, from {needing['cases']} frames of {needing['episodes']} episodes"
    )
    run_ = calibrate_and_verify(
        scored.scores,
        scored.labels,
        args.epsilon,
        heldout_fraction=args.heldout_fraction,
        seed=args.seed,
        source=source,
    )
    report = {
        "checkpoint": str(args.checkpoint),
        "data": [str(d) for d in args.data],
        "samples": int(scored.scores.size),
        "needing_help": needing,
        "not_needing_help": other,
        "config_ask_threshold": model.config.ask_threshold,
        **run_.to_dict(),
        "all_ok": all(r.check.ok for r in run_.rows if r.check is not None),
    }
    return run_, report


def _stored_calibration(args: argparse.Namespace, run_: CalibrationRun) -> AskCalibration | None:
    if args.store == NONE:
        return None
    return run_.row(args.epsilon[0] if args.store is None else args.store).calibration


def _write(args: argparse.Namespace, run_: CalibrationRun, report: dict[str, Any]) -> int:
    from collabvla.calibration import CALIBRATION_FILE, render_calibration_table, save_ask_calibration
    from collabvla.io import atomic_write_json
    from collabvla.model.collabvla import WEIGHTS_FILE

    checkpoint = Path(args.checkpoint)
    calibration = _stored_calibration(args, run_)
    if calibration is not None:
        path = save_ask_calibration(checkpoint, calibration, checkpoint / WEIGHTS_FILE)
        report["stored"] = {"path": str(path), **calibration.to_dict()}
    else:
        report["stored"] = None
    out = (Path(args.out) if args.out else checkpoint) / REPORT_FILE
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out, report, indent=2, end="\n")
    need, other = report["needing_help"], report["not_needing_help"]
    print(
        f"{report['samples']} held-out samples: {need['samples']} need help ({need['cases']} distinct frames of "
        f"{need['episodes']} episodes), {other['samples']} do not; {run_.calibration_cases} calibrate, "
        f"{run_.heldout_cases} check (seed {run_.seed})"
    )
    print(render_calibration_table(run_))
    if not report["all_ok"]:
        print("warning: a held-out miss rate is above its ε beyond its 95% interval (docs/runtime.md)")
    if calibration is not None:
        print(f"stored: ε = {calibration.epsilon:g}, threshold {calibration.threshold:.4f} in {CALIBRATION_FILE}")
        print(f"guarantee: {calibration.guarantee}")
    else:
        print(f"stored: nothing (--store {NONE})")
    print(f"report: {out}")
    return 0


def _fail(message: str) -> int:
    sys.stderr.write(f"{PROG}: error: {message}\n")
    return 2
