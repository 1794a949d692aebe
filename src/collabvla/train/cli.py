"""``collabvla train``: one stage of the paper's recipe (Sec. 3.4), from data folders to a checkpoint.

    collabvla train --stage 0 --data demos/ --out runs/s0 --steps 600                       # random backbones only
    collabvla train --stage 1 --data demos/ --backbone runs/s0/backbone --out runs/s1 --steps 2000
    collabvla train --stage 1 --data demos/ --out runs/s1 --steps 2000
    collabvla train --stage 2 --data demos/ --init runs/s1/model --out runs/s2 --steps 1000
    collabvla train --stage 1 --data demos/ --out runs/s1 --steps 2000 --resume      # after a crash / kill
    torchrun --nproc-per-node 2 -m collabvla.cli train --stage 1 ...                 # DDP (gloo on CPU)
    collabvla train --stage 1 --data demos/ --out runs/s1 --steps 2000 --set train.lr=1e-3 --set data.ask_fraction=0.4
    collabvla train --from-run runs/s1 --out runs/s1b                       # the same run again, from its folder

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
import json
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from collabvla.cli_args import add_ablation, add_dtype, add_quiet
from collabvla.cli_args import non_negative_int as _non_negative_int
from collabvla.cli_args import positive_float as _positive_float
from collabvla.cli_args import positive_int as _positive_int
from collabvla.config import CollabVLAConfig
from collabvla.errors import CheckpointError, ConfigError

if TYPE_CHECKING:
    from collabvla.train.run_config import Override, RunConfig
    from collabvla.train.trainer import TrainConfig

# The module's own imports are deferred to ``run`` so that ``collabvla train --help`` stays fast.


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from collabvla.train.options import MIXED_PRECISION, REPORT_TO, SCHEDULERS

    # The flags of the run's RunConfig default to None: left out, a field keeps --from-run's value or
    # TrainConfig's default (the defaults in the help texts and docs/training.md).
    parser.add_argument(
        "--stage",
        type=int,
        choices=(0, 1, 2),
        default=None,
        help="0: visual pre-training (random backbones), 1: action grounding, 2: reflection tuning "
        "(required unless --from-run)",
    )
    parser.add_argument(
        "--data",
        nargs="+",
        default=None,
        metavar="DIR",
        help="LeRobot v3 dataset folder(s) (required unless --from-run)",
    )
    parser.add_argument("--out", required=True, metavar="DIR", help="run folder (checkpoints, logs, final model/)")
    parser.add_argument(
        "--from-run",
        default=None,
        metavar="DIR",
        help="re-create a run from its run_config.json (a run folder, one of its checkpoints/step-*, or the file); "
        "the flags and --set given change it",
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        dest="overrides",
        metavar="PATH=VALUE",
        help="set one field of the run config by its dotted path, after the flags (repeatable): "
        "model.<field>, data.<field>, train.<field>, data_dirs, split, init; e.g. --set train.lr=1e-3",
    )
    parser.add_argument("--preset", default=None, help="model preset (stage 1 default: tiny)")
    parser.add_argument("--config", default=None, metavar="FILE", help="model config JSON (instead of --preset)")
    add_ablation(parser, None)
    from collabvla.config import BASELINES

    parser.add_argument("--baseline", default=None, choices=BASELINES[1:],
                        help="one of the paper's baselines as a row of Table 2 (config.with_baseline; docs/model.md)")
    add_dtype(parser, "the model's parameter dtype (model.dtype; default float32; a checkpoint's weights are cast)")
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
    parser.add_argument(
        "--batch-size", type=_positive_int, default=None, help="samples per process per micro-batch (8)"
    )
    parser.add_argument("--grad-accum", type=_positive_int, default=None, help="micro-batches per optimizer step (1)")
    parser.add_argument("--lr", type=_positive_float, default=None, help="peak AdamW learning rate (3e-4)")
    parser.add_argument("--weight-decay", type=float, default=None, help="AdamW weight decay (0.01)")
    parser.add_argument("--warmup-steps", type=_non_negative_int, default=None, help="(10)")
    parser.add_argument(
        "--scheduler",
        choices=SCHEDULERS,
        default=None,
        help="default: cosine (constant_with_warmup with only --minutes)",
    )
    parser.add_argument("--max-grad-norm", type=_positive_float, default=None, help="gradient clipping (1.0)")
    parser.add_argument(
        "--mixed-precision", choices=MIXED_PRECISION, default=None, help="auto (default): bf16 on GPU, fp32 on CPU"
    )
    parser.add_argument(
        "--resume",
        nargs="?",
        const=True,
        default=False,
        metavar="CKPT",
        help="continue the newest checkpoint in --out (or CKPT)",
    )
    parser.add_argument("--seed", type=int, default=None, help="(0)")
    parser.add_argument("--workers", type=_non_negative_int, default=None, help="DataLoader worker processes (0)")
    parser.add_argument("--threads", type=_positive_int, default=None, help="torch threads per process on CPU (1)")
    parser.add_argument(
        "--save-every", type=_positive_int, default=None, help="steps between training checkpoints (200)"
    )
    parser.add_argument("--keep", type=_non_negative_int, default=None, help="training checkpoints kept (2; 0: all)")
    parser.add_argument("--log-every", type=_positive_int, default=None, help="(1)")
    parser.add_argument(
        "--report-to", choices=REPORT_TO, default=None, help="auto (default): TensorBoard when installed"
    )
    parser.add_argument("--split", default=None, help="dataset split (train)")
    add_quiet(parser)
    parser.add_argument(
        "--find-unused-parameters", action="store_true", default=None, help="DDP option (rarely needed)"
    )
    parser.add_argument(
        "--fsdp",
        action="store_true",
        default=None,
        help="shard weights, gradients and optimizer state over the processes (FSDP2) instead of DDP replicas; "
        "launch with torchrun or accelerate launch",
    )


# argparse dest -> TrainConfig field, for the flags that fill the run's TrainConfig (same names but --keep).
TRAIN_FLAGS = {
    **{
        name: name
        for name in (
            "stage", "steps", "minutes", "batch_size", "grad_accum", "lr", "weight_decay", "warmup_steps",
            "scheduler", "max_grad_norm", "mixed_precision", "seed", "workers", "threads", "save_every",
            "log_every", "report_to", "find_unused_parameters", "fsdp",
        )
    },
    "keep": "keep_checkpoints",
}


def run(args: argparse.Namespace) -> int:
    try:
        return _run(args)
    except ValueError as exc:  # CollabVLAError (config, checkpoint, input, dataset) and the data's ValueErrors
        sys.stderr.write(f"collabvla train: error: {exc}\n")
        return 2


def _run(args: argparse.Namespace) -> int:
    import torch

    from collabvla.train.stages import prepare_model
    from collabvla.train.trainer import resume_point, train

    base = _saved_run(args)
    run_config = _run_fields(args, base)
    if run_config.train.threads is not None:
        torch.set_num_threads(run_config.train.threads)
    stage = run_config.train.stage
    ckpt = resume_point(Path(args.out), args.resume)
    run_config = dataclasses.replace(run_config, model=_model_config(args, base, run_config, ckpt))
    for weight in ("keypoints", "wrist_keypoints"):
        if stage == 1 and getattr(run_config.model.loss, weight) and not run_config.data.action_frames:
            # (stages 0 and 2 have no extra frames: there the weight, carried in the stage-1 config, does nothing)
            raise ConfigError(
                f"model.loss.{weight}: pulls the conv reader's keypoints on stage 1's extra action frames; set "
                "data.action_frames > 0 (and model.action_expert.observation_encoder=conv)"
            )
    if stage == 1 and run_config.data.keypoint_scene_frames and not (
            run_config.model.loss.keypoints and run_config.data.action_frames):
        raise ConfigError(
            "data.keypoint_scene_frames: the scene frames train L_kp beside the extra action frames; set "
            "model.loss.keypoints > 0 and data.action_frames > 0"
        )
    dataset = _dataset(run_config)
    if ckpt is not None:  # a resumed run takes every weight from its checkpoint
        from collabvla.train.stages import fresh_model

        model = fresh_model(run_config.model, stage, norm_stats=dataset.norm_stats, seed=run_config.train.seed)
    else:
        model = prepare_model(
            run_config.model,
            stage,
            init=run_config.init,
            norm_stats=dataset.norm_stats,
            seed=run_config.train.seed,
        )
    config = run_config.model
    counts = ", ".join(f"{k}={v}" for k, v in sorted(getattr(dataset, "source_counts", {}).items()))
    if int(os.environ.get("RANK", "0")) == 0:  # under torchrun, one line, not one per process
        print(f"stage {stage}: {len(dataset)} samples ({counts}); config {config.name!r}, ablation {config.ablation!r}")
    result = train(
        model,
        dataset,
        run_config.train,
        args.out,
        resume=ckpt if ckpt is not None else False,
        run_config=run_config,
    )
    if result.model_dir is not None:
        losses = ", ".join(f"{k}={v:.4f}" for k, v in result.last_loss.items())
        print(
            f"stage {stage} done: {result.state.step} steps, {result.samples_per_s:.1f} samples/s, {losses}; "
            f"model -> {result.model_dir}"
        )
        if stage == 0:
            _finish_stage0(model, run_config, args.out)
    return 0


# ---------------------------------------------------------------------------------------------- the RunConfig
def _saved_run(args: argparse.Namespace) -> RunConfig | None:
    """``--from-run``'s RunConfig, or None."""
    from collabvla.train.run_config import read_run_config

    return None if args.from_run is None else read_run_config(args.from_run)


def _run_fields(args: argparse.Namespace, base: RunConfig | None) -> RunConfig:
    """The run's RunConfig but for its model (``base``'s, or the tiny preset): flags over ``base``, then ``--set``.

    The ``model.*`` overrides are applied later, by ``_model_config``, once the model config is resolved.
    """
    from collabvla.data.data_config import DataConfig
    from collabvla.train.run_config import Override, RunConfig, apply_overrides, parse_overrides

    overrides = [o for o in parse_overrides(args.overrides) if not o.under("model")]
    if base is None:
        train_config = _train_config(args)
    else:  # the flags go in with the --set overrides, so values valid only together (a shorter --steps and a
        # smaller train.action_warmup_steps) are checked together, once; --set still wins over a flag
        train_config = base.train
        overrides = [Override(f"train.{k}", json.dumps(v)) for k, v in _train_flags(args).items()] + overrides
    data_dirs = tuple(args.data) if args.data is not None else (() if base is None else base.data_dirs)
    run_config = RunConfig(
        model=CollabVLAConfig.preset("tiny") if base is None else base.model,
        train=train_config,
        data=DataConfig() if base is None else base.data,
        data_dirs=data_dirs,
        split=args.split or ("train" if base is None else base.split),
        init=args.init if args.init is not None else (None if base is None else base.init),
    )
    run_config = _absolute_paths(apply_overrides(run_config, overrides))
    if not run_config.data_dirs:
        raise ConfigError("--data: give the dataset folder(s) (or --from-run a run that names them)")
    if args.backbone is not None and (run_config.train.stage != 1 or run_config.init is not None):
        raise ConfigError("--backbone: starts a stage-1 run from scratch (not with --stage 0/2 or --init)")
    if run_config.train.action_warmup_steps and not run_config.data.action_frames:
        raise ConfigError(
            "train.action_warmup_steps: trains the DiT on the extra action frames; set data.action_frames > 0 "
            "(and model.action_expert.observation_encoder=conv)"
        )
    return run_config


def _train_flags(args: argparse.Namespace) -> dict[str, Any]:
    """The TrainConfig fields the flags give (those left out are None and not here)."""
    given = {field: getattr(args, dest) for dest, field in TRAIN_FLAGS.items() if getattr(args, dest) is not None}
    if args.quiet:
        given["progress"] = False
    return given


def _train_config(args: argparse.Namespace) -> TrainConfig:
    """The TrainConfig of a new run (no --from-run): the flags given over TrainConfig's defaults."""
    from collabvla.train.trainer import TrainConfig

    given = _train_flags(args)
    if args.stage is None:
        raise ConfigError("--stage: give 0, 1 or 2 (or --from-run DIR)")
    if args.steps is None and args.minutes is None:
        raise ConfigError("--steps or --minutes: give at least one")
    given.setdefault("scheduler", "cosine" if args.steps is not None else "constant_with_warmup")
    return TrainConfig(**given)


def _absolute_paths(run_config: RunConfig) -> RunConfig:
    """The run's own paths (data folders, ``init``, LLaVA files, scene frames) made absolute, so its folder
    re-creates it anywhere."""

    def absolute(path: str) -> str:
        return str(Path(path).resolve())

    data = dataclasses.replace(
        run_config.data,
        llava_files=tuple(map(absolute, run_config.data.llava_files)),
        dialogue_logs=tuple(map(absolute, run_config.data.dialogue_logs)),
        keypoint_scenes=tuple(map(absolute, run_config.data.keypoint_scenes)),
    )
    return dataclasses.replace(
        run_config,
        data=data,
        data_dirs=tuple(map(absolute, run_config.data_dirs)),
        init=None if run_config.init is None else absolute(run_config.init),
    )


def _model_config(
    args: argparse.Namespace, base: RunConfig | None, run_config: RunConfig, ckpt: Path | None
) -> CollabVLAConfig:
    """The model config of the run: a checkpoint's (resume, ``init``), checked against the flags, or a fresh one.

    A fresh one is ``--config``/``--preset`` (else ``--from-run``'s, else tiny) with ``--ablation``, the data's
    dims and ``--backbone``; the ``model.*`` overrides apply last.
    """
    from collabvla.train.checkpoint import MODEL_DIR
    from collabvla.train.run_config import apply_overrides, parse_overrides
    from collabvla.train.stages import check_stage

    overrides = [o for o in parse_overrides(args.overrides) if o.under("model")]
    stage = run_config.train.stage
    if ckpt is not None:
        config = _matching_config(args, base, ckpt / MODEL_DIR, overrides)
    elif run_config.init is not None:
        config = _matching_config(args, base, Path(run_config.init), overrides)
    else:
        tiny = CollabVLAConfig.preset("tiny")
        config = _requested_config(args, base, tiny) or tiny
        check_stage(config, stage)
        config = _with_dims(config, data_dims(list(run_config.data_dirs)))
        if args.backbone is not None:
            config = with_backbone(config, args.backbone)
        config = apply_overrides(config, overrides, prefix="model")
    if args.dtype is not None:  # also on resume and --init: the weights are cast on load (CollabVLA.from_pretrained)
        config = dataclasses.replace(config, dtype=args.dtype)
    check_stage(config, stage)
    return config


def _requested_config(
    args: argparse.Namespace, base: RunConfig | None, default: CollabVLAConfig
) -> CollabVLAConfig | None:
    """The model config the flags ask for, or None when they ask for none.

    ``--config``/``--preset`` name a whole config, else ``--from-run``'s is taken; ``--ablation`` is applied to it
    (or, alone, to ``default``).
    """
    if args.config is not None and args.preset is not None:
        raise ConfigError("--config and --preset: give one of them")
    config = None if base is None else base.model
    if args.config is not None:
        try:
            config = CollabVLAConfig.from_json(Path(args.config).read_text())
        except OSError as exc:
            raise ConfigError(f"--config: cannot read {args.config!r} ({exc.strerror})") from None
    elif args.preset is not None:
        config = CollabVLAConfig.preset(args.preset)
    if args.ablation is not None:
        config = (config or default).with_ablation(args.ablation)
    if args.baseline is not None:
        if args.ablation is not None:
            raise ConfigError("--baseline and --ablation: a baseline row carries no ablation; give one of them")
        config = (config or default).with_baseline(args.baseline)
    return config


def _with_dims(config: CollabVLAConfig, dims: dict[str, int]) -> CollabVLAConfig:
    return dataclasses.replace(config, **dims)


def with_backbone(config: CollabVLAConfig, folder: str) -> CollabVLAConfig:
    """``config`` on the backbone in ``folder`` (absolute path), its ``W0`` frozen as the paper says."""
    path = Path(folder)
    if not (path / "config.json").is_file():
        raise ConfigError(f"--backbone {folder!r}: no config.json there (expected an InternVL folder, e.g. stage 0's)")
    backbone = dataclasses.replace(
        config.backbone, pretrained_path=str(path.resolve()), train_vision=False, train_embeddings=False
    )
    return dataclasses.replace(config, backbone=backbone)


def _finish_stage0(model, run_config: RunConfig, out_dir: str) -> None:
    """Export the trained backbone and measure its held-out localisation error (stage 0's outputs)."""
    from collabvla.eval.localisation import localisation_error
    from collabvla.io import atomic_write_json

    out = Path(out_dir)
    folder = model.export_backbone(out / "backbone")
    try:
        heldout = _dataset(dataclasses.replace(run_config, split="heldout"))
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


def _matching_config(
    args: argparse.Namespace, base: RunConfig | None, checkpoint: Path, overrides: list[Override]
) -> CollabVLAConfig:
    """The checkpoint's config; what the config flags (``--from-run``'s, ``model.*`` overrides) ask for must equal it.

    ``--preset``/``--config`` name a whole config (its dims are taken from the checkpoint); ``--ablation`` alone
    is applied to the checkpoint's own config.
    """
    from collabvla.config import config_diff
    from collabvla.train.run_config import apply_overrides
    from collabvla.train.stages import read_checkpoint_config

    saved, _ = read_checkpoint_config(checkpoint)
    wanted = _requested_config(args, base, saved)
    if wanted is None and not overrides:
        return saved
    wanted = _with_dims(wanted or saved, dims_of(saved))
    if getattr(args, "backbone", None) is not None:  # what a fresh run on these flags would have (resume of stage 1)
        wanted = with_backbone(wanted, args.backbone)
    wanted = apply_overrides(wanted, overrides, prefix="model")
    saved = dataclasses.replace(saved, dtype=wanted.dtype)  # a dtype is a cast on load, not another model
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


def _dataset(run_config: RunConfig):
    """The stage's dataset; continued from ``--init``, read in the checkpoint's normalisation units."""
    from collabvla.data.mixture import stage_dataset

    roots = [Path(d) for d in run_config.data_dirs]
    return stage_dataset(
        run_config.model,
        roots,
        run_config.train.stage,
        split=run_config.split,
        data=run_config.data,
        seed=run_config.train.seed,
        norm_stats=None if run_config.init is None else _init_norm_stats(run_config.init, roots),
    )


def _init_norm_stats(init: str, roots: list[Path]) -> dict[str, Any] | None:
    """The ``--init`` checkpoint's normalisation statistics, which new data is read in (its proprio MLP and DiT
    were trained in those units: a fine-tune on more data, e.g. takeover demos, keeps them), or None when it has
    none. Data that leaves the checkpoint's range by more than 25% of its span is refused: its units would
    not be the model's."""
    from collabvla.data.demos import data_norm_stats, outside_range
    from collabvla.data.norm_stats import NormStats
    from collabvla.train.stages import read_checkpoint_config

    saved = read_checkpoint_config(init)[1].get("norm_stats")
    if saved is None:
        return None
    problems = outside_range({k: NormStats.from_dict(saved[k]) for k in ("action", "proprio")},
                             data_norm_stats(roots))
    if problems:
        raise CheckpointError(
            f"--init {init}: this data leaves the range the checkpoint was trained in ({'; '.join(problems[:4])}"
            f"{'; ...' if len(problems) > 4 else ''}); train on data in the same action/proprio ranges"
        )
    return saved
