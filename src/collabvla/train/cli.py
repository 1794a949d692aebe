"""``collabvla train``: one stage of the paper's recipe (Sec. 3.4), from data folders to a checkpoint.

    collabvla train --stage 0 --data demos/ --out runs/s0 --steps 600                       # random backbones only
    collabvla train --stage 1 --data demos/ --backbone runs/s0/backbone --out runs/s1 --steps 2000
    collabvla train --stage 1 --data demos/ --out runs/s1 --steps 2000
    collabvla train --stage 2 --data demos/ --init runs/s1/model --out runs/s2 --steps 1000
    collabvla train --stage 1 --data demos/ --out runs/s1 --steps 2000 --resume      # after a crash / kill
    torchrun --nproc-per-node 2 -m collabvla.cli train --stage 1 ...                 # DDP (gloo on CPU)

The final model is ``OUT/model`` (what ``collabvla eval`` and stage 2's ``--init`` load). Stage 0 (visual
pre-training of a random backbone, ours) also writes ``OUT/backbone``, an InternVL folder in transformers' native
layout that stage 1 loads with ``--backbone`` (as ``backbone.pretrained_path``, frozen as ``W0``), and
``OUT/localisation.json``, the held-out localisation error. Stage 1 from scratch
takes ``proprio_dim``/``action_dim`` from the data (its state and action features); stage 2 takes the whole config
from its ``--init`` checkpoint (``--preset``/``--config``/``--ablation``, when given, must match it).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path

from collabvla.config import ABLATIONS, CollabVLAConfig
from collabvla.errors import CheckpointError, ConfigError

# The module's own imports are deferred to ``run`` so that ``collabvla train --help`` stays fast.


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _non_negative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}")
    return value


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from collabvla.train.options import MIXED_PRECISION, REPORT_TO, SCHEDULERS

    parser.add_argument(
        "--stage",
        type=int,
        choices=(0, 1, 2),
        required=True,
        help="0: visual pre-training (random backbones), 1: action grounding, 2: reflection tuning",
    )
    parser.add_argument("--data", nargs="+", required=True, metavar="DIR", help="LeRobot v3 dataset folder(s)")
    parser.add_argument("--out", required=True, metavar="DIR", help="run folder (checkpoints, logs, final model/)")
    parser.add_argument("--preset", default=None, help="model preset (stage 1 default: tiny)")
    parser.add_argument("--config", default=None, metavar="FILE", help="model config JSON (instead of --preset)")
    parser.add_argument("--ablation", default=None, choices=ABLATIONS, help="a Sec. 4 ablation")
    parser.add_argument(
        "--init", default=None, metavar="CKPT", help="start from this model checkpoint (stage 2: required)"
    )
    parser.add_argument(
        "--backbone",
        default=None,
        metavar="DIR",
        help="stage 1: a local InternVL folder in transformers' layout (e.g. stage 0's OUT/backbone), kept frozen",
    )
    bound = parser.add_argument_group("run length (at least one)")
    bound.add_argument("--steps", type=_positive_int, default=None, help="optimizer steps")
    bound.add_argument("--minutes", type=_positive_float, default=None, help="wall-clock budget")
    parser.add_argument("--batch-size", type=_positive_int, default=8, help="samples per process per micro-batch")
    parser.add_argument("--grad-accum", type=_positive_int, default=1, help="micro-batches per optimizer step")
    parser.add_argument("--lr", type=_positive_float, default=3e-4, help="peak AdamW learning rate")
    parser.add_argument("--weight-decay", type=float, default=0.01)
    parser.add_argument("--warmup-steps", type=_non_negative_int, default=10)
    parser.add_argument(
        "--scheduler",
        choices=SCHEDULERS,
        default=None,
        help="default: cosine (constant_with_warmup with only --minutes)",
    )
    parser.add_argument("--max-grad-norm", type=_positive_float, default=1.0)
    parser.add_argument(
        "--mixed-precision", choices=MIXED_PRECISION, default="auto", help="auto: bf16 on GPU, fp32 on CPU"
    )
    parser.add_argument(
        "--resume",
        nargs="?",
        const=True,
        default=False,
        metavar="CKPT",
        help="continue the newest checkpoint in --out (or CKPT)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=_non_negative_int, default=0, help="DataLoader worker processes")
    parser.add_argument("--threads", type=_positive_int, default=1, help="torch threads per process on CPU")
    parser.add_argument("--save-every", type=_positive_int, default=200, help="steps between training checkpoints")
    parser.add_argument("--keep", type=_non_negative_int, default=2, help="training checkpoints kept (0: all)")
    parser.add_argument("--log-every", type=_positive_int, default=1)
    parser.add_argument("--report-to", choices=REPORT_TO, default="auto", help="auto: TensorBoard when installed")
    parser.add_argument("--split", default="train", help="dataset split")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--find-unused-parameters", action="store_true", help="DDP option (rarely needed)")


def _explicit_config(args: argparse.Namespace) -> CollabVLAConfig | None:
    """The config the flags ask for, or None when no config flag was given."""
    if args.config is None and args.preset is None and args.ablation is None:
        return None
    if args.config is not None and args.preset is not None:
        raise ConfigError("--config and --preset: give one of them")
    if args.config is not None:
        try:
            config = CollabVLAConfig.from_json(Path(args.config).read_text())
        except OSError as exc:
            raise ConfigError(f"--config: cannot read {args.config!r} ({exc.strerror})") from None
    else:
        config = CollabVLAConfig.preset(args.preset or "tiny")
    return config.with_ablation(args.ablation) if args.ablation else config


def _with_dims(config: CollabVLAConfig, dims: dict[str, int]) -> CollabVLAConfig:
    return dataclasses.replace(config, **dims)


def run(args: argparse.Namespace) -> int:
    import torch

    torch.set_num_threads(args.threads)
    try:
        return _run(args)
    except ValueError as exc:  # CollabVLAError (config, checkpoint, input, dataset) and the data's ValueErrors
        sys.stderr.write(f"collabvla train: error: {exc}\n")
        return 2


def _run(args: argparse.Namespace) -> int:
    from collabvla.train.checkpoint import MODEL_DIR
    from collabvla.train.stages import check_stage, fresh_model, prepare_model
    from collabvla.train.trainer import TrainConfig, resume_point, train

    if args.steps is None and args.minutes is None:
        raise ConfigError("--steps or --minutes: give at least one")
    if args.backbone is not None and (args.stage != 1 or args.init is not None):
        raise ConfigError("--backbone: starts a stage-1 run from scratch (not with --stage 0/2 or --init)")
    train_config = TrainConfig(
        stage=args.stage,
        steps=args.steps,
        minutes=args.minutes,
        batch_size=args.batch_size,
        grad_accum=args.grad_accum,
        lr=args.lr,
        weight_decay=args.weight_decay,
        warmup_steps=args.warmup_steps,
        scheduler=args.scheduler or ("cosine" if args.steps is not None else "constant_with_warmup"),
        max_grad_norm=args.max_grad_norm,
        mixed_precision=args.mixed_precision,
        seed=args.seed,
        workers=args.workers,
        threads=args.threads,
        save_every=args.save_every,
        keep_checkpoints=args.keep,
        log_every=args.log_every,
        report_to=args.report_to,
        progress=not args.no_progress,
        find_unused_parameters=args.find_unused_parameters,
    )
    ckpt = resume_point(Path(args.out), args.resume)
    if ckpt is not None:
        # A resumed run takes every weight from its checkpoint; the flags, when given, must match it.
        config = _matching_config(args, ckpt / MODEL_DIR)
        dataset = _dataset(config, args)
        model = fresh_model(config, args.stage, norm_stats=dataset.norm_stats, seed=args.seed)
    elif args.init is not None:
        config = _matching_config(args, Path(args.init))
        check_stage(config, args.stage)
        dataset = _dataset(config, args)
        model = prepare_model(config, args.stage, init=args.init, norm_stats=dataset.norm_stats, seed=args.seed)
    else:
        config = _explicit_config(args) or CollabVLAConfig.preset("tiny")
        check_stage(config, args.stage)
        config = _with_dims(config, data_dims(args.data))
        if args.backbone is not None:
            config = with_backbone(config, args.backbone)
        dataset = _dataset(config, args)
        model = prepare_model(config, args.stage, norm_stats=dataset.norm_stats, seed=args.seed)
    counts = ", ".join(f"{k}={v}" for k, v in sorted(getattr(dataset, "source_counts", {}).items()))
    if int(os.environ.get("RANK", "0")) == 0:  # under torchrun, one line, not one per process
        print(
            f"stage {args.stage}: {len(dataset)} samples ({counts}); "
            f"config {config.name!r}, ablation {config.ablation!r}"
        )
    result = train(model, dataset, train_config, args.out, resume=ckpt if ckpt is not None else False)
    if result.model_dir is not None:
        losses = ", ".join(f"{k}={v:.4f}" for k, v in result.last_loss.items())
        print(
            f"stage {args.stage} done: {result.state.step} steps, {result.samples_per_s:.1f} samples/s, {losses}; "
            f"model -> {result.model_dir}"
        )
        if args.stage == 0:
            _finish_stage0(model, config, args)
    return 0


def with_backbone(config: CollabVLAConfig, folder: str) -> CollabVLAConfig:
    """``config`` on the backbone in ``folder`` (absolute path), its ``W0`` frozen as the paper says."""
    path = Path(folder)
    if not (path / "config.json").is_file():
        raise ConfigError(f"--backbone {folder!r}: no config.json there (expected an InternVL folder, e.g. stage 0's)")
    backbone = dataclasses.replace(
        config.backbone, pretrained_path=str(path.resolve()), train_vision=False, train_embeddings=False
    )
    return dataclasses.replace(config, backbone=backbone)


def _finish_stage0(model, config: CollabVLAConfig, args: argparse.Namespace) -> None:
    """Export the trained backbone and measure its held-out localisation error (stage 0's outputs)."""
    from collabvla.data.mixture import stage_dataset
    from collabvla.eval.localisation import localisation_error
    from collabvla.io import atomic_write_json

    out = Path(args.out)
    folder = model.export_backbone(out / "backbone")
    try:
        heldout = stage_dataset(config, [Path(d) for d in args.data], 0, split="heldout", seed=args.seed)
    except ValueError as exc:
        print(f"stage 0: no held-out localisation check ({exc})")
        heldout = None
    if heldout is not None:
        report = localisation_error(model, heldout)
        atomic_write_json(out / "localisation.json", report, indent=2, end="\n")
        print(
            f"stage 0: held-out localisation on {report['objects']} objects: centre error "
            f"{report['centre_error_px']:.2f} px (mean), recall {report['recall']:.2f}, colour accuracy "
            f"{report['colour_accuracy']:.2f}; -> {out / 'localisation.json'}"
        )
    print(f"stage 0: backbone -> {folder} (stage 1: --backbone {folder})")


def _matching_config(args: argparse.Namespace, checkpoint: Path) -> CollabVLAConfig:
    """The checkpoint's config; what the config flags ask for, if any, must equal it.

    ``--preset``/``--config`` name a whole config (its dims are taken from the checkpoint); ``--ablation`` alone
    is applied to the checkpoint's own config.
    """
    from collabvla.config import config_diff
    from collabvla.train.stages import read_checkpoint_config

    saved, _ = read_checkpoint_config(checkpoint)
    if args.config is None and args.preset is None and args.ablation is None:
        return saved
    if args.config is None and args.preset is None:
        wanted = saved.with_ablation(args.ablation)
    else:
        wanted = _with_dims(_explicit_config(args), dims_of(saved))
    if wanted != saved:
        raise CheckpointError(
            f"checkpoint {str(checkpoint)!r} has another config than the flags ask for: "
            f"{config_diff(wanted.to_dict(), saved.to_dict())}"
        )
    return saved


def data_dims(roots: list[str]) -> dict[str, int]:
    """``proprio_dim``/``action_dim`` of the datasets' state and action features (all roots must agree)."""
    import numpy as np

    from collabvla.data.lerobot_io import LeRobotEpisodes

    found: dict[str, dict[str, int]] = {}
    for root in roots:
        ds = LeRobotEpisodes(root)
        shape = {k: int(np.prod(ds.features[k]["shape"])) for k in (ds.state_key, ds.action_key)}
        found[root] = {"proprio_dim": shape[ds.state_key], "action_dim": shape[ds.action_key]}
    first = found[roots[0]]
    for root, dims in found.items():
        if dims != first:
            raise ConfigError(f"--data: {root!r} has {dims}, {roots[0]!r} has {first}; all datasets must agree")
    return first


def dims_of(config: CollabVLAConfig) -> dict[str, int]:
    return {"proprio_dim": config.proprio_dim, "action_dim": config.action_dim}


def _dataset(config: CollabVLAConfig, args: argparse.Namespace):
    from collabvla.data.mixture import stage_dataset

    return stage_dataset(config, [Path(d) for d in args.data], args.stage, split=args.split, seed=args.seed)
