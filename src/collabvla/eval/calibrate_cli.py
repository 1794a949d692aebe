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

``--rollouts TASK...`` calibrates on closed-loop episodes instead (``rollout_scores``): ``--episodes`` ambiguous
episodes per family (they need help) and as many basic ones (they do not), played with nobody to answer
(``--human none``), from ``--rollout-seed``. An episode's score is its highest p(ask). With nobody answering, a
question changes nothing, so the episode is the one a policy with any threshold plays until its first question;
such a policy therefore asks at least once in the episode exactly when the score reaches its threshold, and the
guarantee holds per episode: it asks at least once in at least 1 - ε of new ambiguous episodes.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

from collabvla.cli_args import (
    add_quiet,
    add_task,
    fraction,
    miss_level,
    model_folder_problem,
    positive_int,
    usage_error,
)

PROG = "collabvla calibrate"
ROLLOUT_SEED = 300_000  # episodes for calibration: away from demos (0, 50000, ...) and evaluation (100000, ...)
ROLLOUT_FOLDER = "calibration_rollouts"  # under --out: one eval folder per variant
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
        default=None,
        metavar="DATA",
        help="LeRobot datasets; their held-out Context Reflection samples are scored (the training datasets: "
        "the held-out split is the episodes training never saw). Give this or --rollouts",
    )
    add_task(
        parser,
        flag="--rollouts",
        help="calibrate on closed-loop episodes of these families instead (or all): ambiguous episodes need help, "
        "basic ones do not; each episode is scored by its highest p(ask), with nobody answering",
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
        "--samples", type=positive_int, default=None, help="--data: held-out Context Reflection samples to score (400)"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the samples drawn and of the split (default 0)")
    parser.add_argument(
        "--episodes", type=positive_int, default=None, help="--rollouts: episodes per family and variant (default 20)"
    )
    parser.add_argument(
        "--rollout-seed",
        type=int,
        default=None,
        help=f"--rollouts: episode i plays this + i (default {ROLLOUT_SEED}, away from demo and eval seeds)",
    )
    parser.add_argument("--workers", type=positive_int, default=None, help="--rollouts: parallel episode workers (1)")
    parser.add_argument(
        "--out", default=None, help=f"output folder for the JSON report, {REPORT_FILE} (default: the checkpoint)"
    )
    parser.add_argument("--threads", type=positive_int, default=None, help="torch threads (default: torch's own)")
    add_quiet(parser)


def _input_error(args: argparse.Namespace) -> str | None:
    problem = model_folder_problem("--checkpoint", args.checkpoint)
    if problem:
        return problem
    if (args.data is None) == (args.rollouts is None):
        return "give --data DATA... (held-out samples) or --rollouts TASK... (closed-loop episodes), not both"
    given = [f for f, v in (("--samples", args.samples), ("--episodes", args.episodes),
                            ("--rollout-seed", args.rollout_seed), ("--workers", args.workers)) if v is not None]
    wrong = [f for f in given if (f == "--samples") == (args.rollouts is not None)]
    if wrong:
        mode = "--rollouts" if args.rollouts is not None else "--data"
        return f"{wrong[0]} does not apply to {mode}"
    missing = [d for d in args.data or () if not (Path(d) / "meta" / "info.json").is_file()]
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


class Scored(NamedTuple):
    """What calibration reads: a score and a needs-help label per case, how many cases of each label (``samples``,
    distinct ``cases``, ``episodes``), the calibration's ``source`` line, and the inputs for the JSON report."""

    scores: Any
    labels: Any
    needing: dict[str, int]
    other: dict[str, int]
    source: str
    inputs: dict[str, Any]


def calibrate_checkpoint(model: Any, args: argparse.Namespace) -> tuple[CalibrationRun, dict[str, Any]]:
    """Score, split, calibrate and check (see the module docstring): the run and its JSON report."""
    from collabvla.calibration import calibrate_and_verify

    scored = rollout_scores(args) if args.rollouts is not None else heldout_scores(model, args)
    run_ = calibrate_and_verify(
        scored.scores,
        scored.labels,
        args.epsilon,
        heldout_fraction=args.heldout_fraction,
        seed=args.seed,
        source=scored.source,
    )
    report = {
        "checkpoint": str(args.checkpoint),
        **scored.inputs,
        "samples": int(len(scored.scores)),
        "needing_help": scored.needing,
        "not_needing_help": scored.other,
        "config_ask_threshold": model.config.ask_threshold,
        **run_.to_dict(),
        "all_ok": all(r.check.ok for r in run_.rows if r.check is not None),
    }
    return run_, report


def heldout_scores(model: Any, args: argparse.Namespace) -> Scored:
    """The ask head's scores of ``--samples`` held-out Context Reflection samples of ``--data``, with their labels."""
    from collabvla.eval.context_reflection import heldout_ask_scores

    samples = args.samples or 400
    scored = heldout_ask_scores(model, args.data, samples=samples, seed=args.seed, progress=not args.quiet)
    needing, other = scored.distinct(True), scored.distinct(False)
    source = (
        f"held-out Context Reflection samples of {', '.join(str(d) for d in args.data)} (seed {args.seed}): "
        f"{needing['samples']} need help, from {needing['cases']} frames of {needing['episodes']} episodes"
    )
    inputs = {"unit": "sample", "data": [str(d) for d in args.data]}
    return Scored(scored.scores, scored.labels, needing, other, source, inputs)


def rollout_scores(args: argparse.Namespace) -> Scored:
    """Play ``--episodes`` ambiguous and basic episodes of each ``--rollouts`` family with nobody answering
    (``collabvla eval --human none``, written under ``--out``/calibration_rollouts/) and score each episode by
    its highest p(ask); an episode needs help when its hidden script is ambiguous."""
    import numpy as np

    from collabvla.eval.metrics import EpisodeLog
    from collabvla.eval.runner import EvalConfig, evaluate

    episodes = args.episodes or 20
    seed = ROLLOUT_SEED if args.rollout_seed is None else args.rollout_seed
    root = (Path(args.out) if args.out else Path(args.checkpoint)) / ROLLOUT_FOLDER
    logs: list[EpisodeLog] = []
    for variant in ("ambiguous", "basic"):
        config = EvalConfig(
            tasks=tuple(args.rollouts), episodes=episodes, variant=variant, human="none", base_seed=seed,
            workers=args.workers or 1, threads=args.threads or 1, name=f"calibration-{variant}",
        )
        results = evaluate(args.checkpoint, config, root / variant, progress=not args.quiet)
        logs += [EpisodeLog.from_dict(d) for d in results["episode_logs"]]
    crashed = [lg for lg in logs if lg.error is not None]
    if crashed:
        raise ValueError(f"{len(crashed)} calibration episodes crashed (first: {crashed[0].error.splitlines()[0]}); "
                         f"see {root}")
    scores = np.array([lg.max_ask_probability for lg in logs])
    labels = np.array([lg.num_candidates is not None for lg in logs])
    count = lambda n: {"samples": n, "cases": n, "episodes": n}  # noqa: E731 - one episode is one case
    needing, other = count(int(labels.sum())), count(int((~labels).sum()))
    source = (
        f"closed-loop rollouts of {', '.join(args.rollouts)} with nobody answering "
        f"(seeds {seed}-{seed + episodes - 1}): {needing['episodes']} ambiguous episodes need help, "
        f"{other['episodes']} basic ones do not; an episode's score is its highest p(ask)"
    )
    inputs = {"unit": "episode", "rollouts": list(args.rollouts), "episodes": episodes, "rollout_seed": seed,
              "rollout_folder": str(root)}
    return Scored(scores, labels, needing, other, source, inputs)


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
        report["stored"] = {"path": str(path), **json.loads(path.read_text())}  # as written: with the weights' SHA
    else:
        report["stored"] = None
    out = (Path(args.out) if args.out else checkpoint) / REPORT_FILE
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out, report, indent=2, end="\n")
    need, other = report["needing_help"], report["not_needing_help"]
    if report["unit"] == "episode":
        print(
            f"{report['samples']} closed-loop episodes: {need['episodes']} ambiguous (need help), "
            f"{other['episodes']} basic (do not); {run_.calibration_cases} calibrate, {run_.heldout_cases} check "
            f"(seed {run_.seed}); the guarantee is per episode (asks at least once)"
        )
    else:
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
