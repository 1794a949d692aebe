"""The training loop of every stage: an accelerate ``Accelerator`` over any map-style dataset of ``Sample``s.

One code path for one CPU process, ``torchrun``/``accelerate launch`` DDP (gloo on CPU, NCCL on GPUs), FSDP2
(``TrainConfig.fsdp``, ``sharding.py``; the same launchers and backends), gradient accumulation and mixed
precision. What trains is decided before: ``stages.prepare_model`` calls ``model.set_stage``; this loop
optimises exactly the parameters that require grad.

Reproducibility and exact resume:

* data order: ``DataOrder`` (a pure function of the seed and the micro-batch position);
* diffusion noise and timesteps (stage 1): a generator seeded from (seed, micro-batch, process), so they need
  no saved state;
* everything else random (dropout, ...) draws from the global RNGs, seeded per process at the start and
  saved/restored with each checkpoint; the DataLoader gets its own generator so it never draws from them.

The learning-rate scheduler is stepped here once per optimizer step, not by accelerate (whose wrapper steps it
``num_processes`` times), so the schedule is the same for any number of processes.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import resource
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch.utils.data import DataLoader, Dataset

from collabvla.config import CollabVLAConfig, config_diff
from collabvla.errors import CheckpointError, ConfigError
from collabvla.io import atomic_write_json
from collabvla.train.checkpoint import (
    MODEL_DIR,
    RUN_CONFIG_FILE,
    TrainState,
    latest_checkpoint,
    list_checkpoints,
    load_checkpoint,
    read_state,
    save_checkpoint,
)
from collabvla.train.data_order import DataOrder
from collabvla.train.options import MIXED_PRECISION, REPORT_TO, SCHEDULERS
from collabvla.train.run_log import MetricsLog
from collabvla.train.sharding import full_model_state, shard_model
from collabvla.train.stages import STAGE_LOSSES, STAGE_NAMES

if TYPE_CHECKING:
    from collabvla.train.run_config import RunConfig


@dataclass(frozen=True)
class TrainConfig:
    """How to train one stage. ``steps`` (optimizer steps) or ``minutes`` bounds the run (the first reached)."""

    stage: int
    steps: int | None = None
    minutes: float | None = None
    batch_size: int = 8  # per process
    grad_accum: int = 1
    lr: float = 3e-4
    weight_decay: float = 0.01  # AdamW; not applied to biases, norms and other 1-D parameters
    warmup_steps: int = 10
    scheduler: str = "cosine"  # over ``steps``; with only ``minutes`` a cosine/linear schedule is refused
    max_grad_norm: float | None = 1.0
    mixed_precision: str = "auto"  # auto: bf16 on a GPU that has it, else fp32
    seed: int = 0
    workers: int = 0  # DataLoader worker processes
    threads: int | None = 1  # torch threads per process on CPU (None: torch's default)
    save_every: int = 200  # optimizer steps between checkpoints (also on the last step)
    keep_checkpoints: int = 2
    log_every: int = 1
    report_to: str = "auto"  # auto: TensorBoard when installed; wandb only when asked for
    progress: bool = True
    plot: bool = True
    find_unused_parameters: bool = False  # DDP: needed only if some trainable parameter gets no gradient
    # stage 1: the first N optimizer steps train only the DiT and its pixel reader on the extra action frames
    # (data.action_frames; CollabVLA.forward(frames_only=True)), skipping the VLM (with DDP, set
    # find_unused_parameters). The steps count towards ``steps`` and the learning-rate schedule.
    action_warmup_steps: int = 0
    # shard parameters, gradients and optimizer state over the processes with FSDP2 (``sharding.py``) instead of
    # DDP's full replicas; needs several processes (torchrun / accelerate launch), on CPU (gloo) or GPUs
    fsdp: bool = False

    def __post_init__(self) -> None:
        if self.stage not in (0, 1, 2):
            raise ConfigError(f"stage: expected 0, 1 or 2, got {self.stage!r}")
        if self.steps is None and self.minutes is None:
            raise ConfigError("steps/minutes: give at least one bound on the run")
        if self.steps is not None and (not isinstance(self.steps, int) or self.steps <= 0):
            raise ConfigError(f"steps: expected a positive int, got {self.steps!r}")
        if self.minutes is not None and not self.minutes > 0:
            raise ConfigError(f"minutes: expected a positive number, got {self.minutes!r}")
        for name in ("batch_size", "grad_accum", "save_every", "log_every"):
            value = getattr(self, name)
            if not isinstance(value, int) or value <= 0:
                raise ConfigError(f"{name}: expected a positive int, got {value!r}")
        for name in ("warmup_steps", "workers", "keep_checkpoints", "action_warmup_steps"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 0:
                raise ConfigError(f"{name}: expected a non-negative int, got {value!r}")
        if not self.lr > 0 or not math.isfinite(self.lr):
            raise ConfigError(f"lr: expected a positive number, got {self.lr!r}")
        if self.weight_decay < 0:
            raise ConfigError(f"weight_decay: expected >= 0, got {self.weight_decay!r}")
        if self.max_grad_norm is not None and not self.max_grad_norm > 0:
            raise ConfigError(f"max_grad_norm: expected a positive number or None, got {self.max_grad_norm!r}")
        if self.threads is not None and (not isinstance(self.threads, int) or self.threads <= 0):
            raise ConfigError(f"threads: expected a positive int or None, got {self.threads!r}")
        if self.mixed_precision not in MIXED_PRECISION:
            raise ConfigError(f"mixed_precision: expected one of {MIXED_PRECISION}, got {self.mixed_precision!r}")
        if self.scheduler not in SCHEDULERS:
            raise ConfigError(f"scheduler: expected one of {SCHEDULERS}, got {self.scheduler!r}")
        if self.steps is None and self.scheduler in ("cosine", "linear"):
            raise ConfigError(
                f"scheduler: {self.scheduler!r} decays over --steps; with only --minutes use "
                "'constant' or 'constant_with_warmup'"
            )
        if self.action_warmup_steps and self.stage != 1:
            raise ConfigError(f"action_warmup_steps: a stage-1 option (the DiT alone), not stage {self.stage}")
        if self.action_warmup_steps and self.steps is not None and self.action_warmup_steps >= self.steps:
            raise ConfigError(
                f"action_warmup_steps: {self.action_warmup_steps} leaves none of the {self.steps} steps for the "
                "whole model; give fewer"
            )
        if self.report_to not in REPORT_TO:
            raise ConfigError(f"report_to: expected one of {REPORT_TO}, got {self.report_to!r}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass
class TrainResult:
    """What a finished run leaves behind."""

    model_dir: Path | None  # the final CollabVLA checkpoint (main process only)
    checkpoint: Path | None  # the last training checkpoint
    state: TrainState
    last_loss: dict[str, float]
    samples_per_s: float  # over the whole (resumed) segment, all processes together
    peak_memory_mb: float  # this process: max RSS on CPU, max allocated on GPU


# ---------------------------------------------------------------------------------------------- setup
def resolve_mixed_precision(flag: str, cuda: bool) -> str:
    if flag == "auto":
        return "bf16" if cuda and torch.cuda.is_bf16_supported() else "no"
    if flag == "fp16" and not cuda:
        raise ConfigError("mixed_precision: fp16 needs a GPU (use 'no' or 'bf16' on CPU)")
    return flag


def _trackers(flag: str) -> list[str]:
    import importlib.util

    if flag == "none":
        return []
    if flag == "auto":
        return ["tensorboard"] if importlib.util.find_spec("tensorboard") else []
    if importlib.util.find_spec(flag) is None:
        raise ConfigError(f"report_to: {flag!r} is not installed in this environment")
    return [flag]


def make_accelerator(config: TrainConfig, run_dir: Path):
    """An ``Accelerator`` for this machine: CPU (gloo for several processes) unless CUDA is there."""
    from accelerate import Accelerator
    from accelerate.utils import DistributedDataParallelKwargs, ProjectConfiguration

    cuda = torch.cuda.is_available()
    accelerator = Accelerator(
        cpu=not cuda,
        mixed_precision=resolve_mixed_precision(config.mixed_precision, cuda),
        gradient_accumulation_steps=config.grad_accum,
        log_with=_trackers(config.report_to) or None,
        project_config=ProjectConfiguration(project_dir=str(run_dir), logging_dir=str(run_dir / "trackers")),
        kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=config.find_unused_parameters)],
    )
    if accelerator.distributed_type.value in ("FSDP", "DEEPSPEED"):
        # their sharded states would not fit this trainer's checkpoints; --fsdp shards with torch's FSDP2 instead
        raise ConfigError(
            f"accelerate's {accelerator.distributed_type.value} plugin is not supported: launch plain processes "
            "(torchrun, or accelerate launch --multi_gpu) and pass --fsdp to shard"
        )
    if not cuda and config.threads is not None:
        torch.set_num_threads(config.threads)  # accelerate sets its own count for multi-CPU; ours wins
    return accelerator


def build_optimizer(model: torch.nn.Module, config: TrainConfig) -> torch.optim.AdamW:
    decay, no_decay = [], []
    for _, p in model.named_parameters():
        if p.requires_grad:
            (decay if p.ndim >= 2 else no_decay).append(p)
    if not decay and not no_decay:
        raise ConfigError("model: no parameter requires grad (call model.set_stage first)")
    groups = [{"params": decay, "weight_decay": config.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    return torch.optim.AdamW([g for g in groups if g["params"]], lr=config.lr)


def build_scheduler(optimizer: torch.optim.Optimizer, config: TrainConfig):
    from transformers import get_scheduler

    return get_scheduler(
        config.scheduler,
        optimizer,
        num_warmup_steps=config.warmup_steps,
        num_training_steps=config.steps if config.steps is not None else 0,
    )


def noise_generator(seed: int, micro_batch: int, rank: int, device: torch.device) -> torch.Generator:
    """The generator of the diffusion noise and timesteps of one micro-batch on one process."""
    return torch.Generator(device=device).manual_seed((seed * 1_000_003 + micro_batch * 1_009 + rank) % 2**63)


def diffusion_noise_for(order: DataOrder, micro_batch: int, model, seed: int) -> dict[str, torch.Tensor]:
    """Per-sample diffusion noise and timesteps for L_diff, keyed by (seed, epoch, sample slot).

    Drawn per sample slot rather than per process, so 2 processes with batch B draw exactly what 1 process
    with batch 2B draws, and a resumed run redraws what it would have drawn.
    """
    epoch, positions = order.positions(micro_batch)
    cfg = model.config
    steps, r = cfg.action_expert.train_timesteps, cfg.action_expert.noise_samples
    noise, timesteps = [], []
    for pos in positions:
        g = torch.Generator().manual_seed((seed * 1_000_003 + epoch * 100_003 + pos) % 2**63)
        noise.append(torch.randn(r, cfg.chunk_size, cfg.action_dim, generator=g))
        timesteps.append(torch.randint(0, steps, (r,), generator=g))
    return {"diffusion_noise": torch.stack(noise), "diffusion_timesteps": torch.stack(timesteps)}


def peak_memory_mb(device: torch.device) -> float:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


# ---------------------------------------------------------------------------------------------- the loop
def train(
    model: torch.nn.Module,
    dataset: Dataset,
    config: TrainConfig,
    out_dir: str | Path,
    *,
    resume: bool | str | Path = False,
    save_model: bool = True,
    run_config: RunConfig | None = None,
) -> TrainResult:
    """Train ``model`` (a ``CollabVLA`` after ``set_stage(config.stage)``) on ``dataset`` into ``out_dir``.

    ``out_dir`` receives ``checkpoints/step-*`` (see ``checkpoint.py``), ``metrics.jsonl``/``.csv``,
    ``loss_curve.png``, ``run_config.json`` and, at the end, the final model in ``model/``.
    ``resume``: True continues from the newest checkpoint in ``out_dir``; a path, from that checkpoint.
    A run folder that already holds checkpoints is refused without ``resume``.
    ``run_config``: the whole run's config (``collabvla train`` passes it), saved in ``out_dir`` and in every
    checkpoint; its ``train`` and ``model`` must be ``config`` and the model's. Without it the saved one has
    ``config``, the model's config, the default ``DataConfig`` and no data folders.
    """
    if getattr(model, "stage", None) != config.stage:
        raise ConfigError(
            f"stage: the model is set to stage {getattr(model, 'stage', None)}, the run trains stage {config.stage}"
        )
    run = _checked_run_config(run_config, config, model.config)
    run_dir = Path(out_dir)
    accelerator = make_accelerator(config, run_dir)
    main = accelerator.is_main_process
    rank, world = accelerator.process_index, accelerator.num_processes
    ckpt = resume_point(run_dir, resume)
    if main:
        run_dir.mkdir(parents=True, exist_ok=True)
    accelerator.wait_for_everyone()

    if config.fsdp:
        model = _sharded(model, accelerator)
    optimizer = build_optimizer(model, config)
    scheduler = build_scheduler(optimizer, config)
    if config.fsdp:  # sharded already: accelerate would wrap it in DDP too
        prepared, unwrapped, optimizer = model, model, accelerator.prepare(optimizer)
    else:
        prepared, optimizer = accelerator.prepare(model, optimizer)
        unwrapped = accelerator.unwrap_model(prepared)
    log = MetricsLog(run_dir, enabled=main)
    state = TrainState(
        stage=config.stage,
        world_size=world,
        batch_size=config.batch_size,
        grad_accum=config.grad_accum,
        seed=config.seed,
        sharded=config.fsdp,
    )
    if ckpt is not None:
        state = load_checkpoint(
            ckpt, model=unwrapped, optimizer=optimizer, scheduler=scheduler, rank=rank, expect=state
        )
        log.truncate_after(state.step)
        accelerator.print(f"resumed from {ckpt} at step {state.step} ({state.samples} samples seen)")
    else:
        from accelerate.utils import set_seed

        set_seed(config.seed + rank)
    if main:
        atomic_write_json(run_dir / RUN_CONFIG_FILE, run.to_dict(), indent=2, sort_keys=True, end="\n")
    if accelerator.trackers:
        accelerator.init_trackers("collabvla", config={k: v for k, v in config.to_dict().items() if v is not None})

    order = DataOrder(
        len(dataset), config.batch_size, world_size=world, rank=rank, seed=config.seed, start=state.micro_batches
    )
    loader = DataLoader(
        dataset,
        batch_sampler=order,
        collate_fn=unwrapped.processor.collate,
        num_workers=config.workers,
        generator=torch.Generator().manual_seed(config.seed),
        persistent_workers=False,
    )
    loss_keys = ("loss", *STAGE_LOSSES[config.stage])
    trainable = [p for p in prepared.parameters() if p.requires_grad]
    per_step = config.batch_size * config.grad_accum * world
    bar = _progress(config, state, main)
    start_samples, segment_start = state.samples, time.perf_counter()
    elapsed_before = state.elapsed_s
    window = (time.perf_counter(), state.samples)
    last: dict[str, float] = {}
    batches = iter(loader)
    prepared.train()
    last_ckpt: Path | None = ckpt
    try:
        while True:
            # the time the stop decision reads is the one recorded: a run cut by --minutes reports >= its bound
            state.elapsed_s = elapsed_before + time.perf_counter() - segment_start
            if _finished(config, state, accelerator, state.elapsed_s):
                break
            sums = torch.zeros(len(loss_keys), device=accelerator.device)
            for _ in range(config.grad_accum):
                batch = next(batches)
                if config.stage == 1 or unwrapped.config.loss.keep_act:  # L_diff in stage 1, keep_act's in stage 2
                    batch.update(diffusion_noise_for(order, state.micro_batches, unwrapped, config.seed))
                gen = noise_generator(config.seed, state.micro_batches, rank, accelerator.device)
                # a sharded model is not accelerate-prepared, so its mixed-precision autocast is entered here
                autocast = accelerator.autocast() if config.fsdp else contextlib.nullcontext()
                with accelerator.accumulate(prepared), autocast:
                    out = prepared(batch, generator=gen, frames_only=state.step < config.action_warmup_steps)
                    accelerator.backward(out["loss"])
                    if accelerator.sync_gradients and config.max_grad_norm is not None:
                        accelerator.clip_grad_norm_(trainable, config.max_grad_norm)
                    optimizer.step()
                    optimizer.zero_grad(set_to_none=True)
                sums += torch.stack([out[k].detach().float() for k in loss_keys])
                state.micro_batches += 1
            scheduler.step()
            state.step += 1
            state.samples += per_step
            state.elapsed_s = elapsed_before + time.perf_counter() - segment_start
            means = accelerator.reduce(sums / config.grad_accum, reduction="mean")
            if not torch.isfinite(means).all():
                raise FloatingPointError(f"step {state.step}: the loss is not finite ({means.tolist()})")
            last = {k: float(v) for k, v in zip(loss_keys, means, strict=True)}
            now = time.perf_counter()
            rate = (state.samples - window[1]) / max(now - window[0], 1e-9)
            window = (now, state.samples)
            if state.step % config.log_every == 0:
                row = {
                    "step": state.step,
                    "epoch": order.epoch_of(state.micro_batches - 1),
                    "samples": state.samples,
                    **last,
                    "lr": scheduler.get_last_lr()[0],
                    "samples_per_s": rate,
                    "elapsed_s": state.elapsed_s,
                }
                log.append(row)
                if accelerator.trackers:
                    accelerator.log({k: v for k, v in row.items() if k != "step"}, step=state.step)
            bar.update(1)
            bar.set_postfix(loss=f"{last['loss']:.4f}", samples_s=f"{rate:.1f}")
            if state.step % config.save_every == 0:
                last_ckpt = _save(run_dir, state, unwrapped, optimizer, scheduler, accelerator, run)
    finally:
        bar.close()
    if last_ckpt is None or read_state(last_ckpt).step != state.step:
        last_ckpt = _save(run_dir, state, unwrapped, optimizer, scheduler, accelerator, run)
    model_dir = None
    full = full_model_state(unwrapped) if config.fsdp and save_model else None  # a collective: every process
    if main:
        if save_model:
            model_dir = unwrapped.save_pretrained(run_dir / MODEL_DIR, state_dict=full)
        log.write_csv()
        if config.plot:
            log.plot(STAGE_LOSSES[config.stage], f"stage {config.stage}: {STAGE_NAMES[config.stage]}")
    accelerator.wait_for_everyone()
    if accelerator.trackers:
        accelerator.end_training()
    seconds = max(state.elapsed_s - elapsed_before, 1e-9)
    return TrainResult(
        model_dir=model_dir,
        checkpoint=last_ckpt,
        state=state,
        last_loss=last,
        samples_per_s=(state.samples - start_samples) / seconds,
        peak_memory_mb=peak_memory_mb(accelerator.device),
    )


# ---------------------------------------------------------------------------------------------- helpers
def resume_point(run_dir: Path, resume: bool | str | Path) -> Path | None:
    if resume is False or resume is None:
        if list_checkpoints(run_dir):
            raise CheckpointError(
                f"out: {str(run_dir)!r} already holds a training run; pass --resume to continue it "
                "or choose another --out"
            )
        return None
    if resume is True:
        found = latest_checkpoint(run_dir)
        if found is None:
            raise CheckpointError(f"resume: no checkpoint under {str(run_dir / 'checkpoints')!r}")
        return found
    return Path(resume)


def _finished(config: TrainConfig, state: TrainState, accelerator, elapsed: float) -> bool:
    if config.steps is not None and state.step >= config.steps:
        return True
    if config.minutes is None:
        return False
    # Every process must stop at the same step: agree on the largest elapsed time.
    flag = torch.tensor([elapsed], device=accelerator.device)
    return float(accelerator.reduce(flag, reduction="max")) >= config.minutes * 60


def _checked_run_config(run: RunConfig | None, config: TrainConfig, model_config: CollabVLAConfig) -> RunConfig:
    """The run config to save: ``run``, whose train and model parts must be what this run trains, or one made here."""
    from collabvla.train.run_config import RunConfig  # deferred: run_config imports TrainConfig from this module

    if run is None:
        return RunConfig(model=model_config, train=config)
    if run.train != config:
        raise ConfigError(
            f"run_config.train is not the TrainConfig trained: {config_diff(config.to_dict(), run.train.to_dict())}"
        )
    if run.model != model_config:
        raise ConfigError(
            f"run_config.model is not the model's config: {config_diff(model_config.to_dict(), run.model.to_dict())}"
        )
    return run


def _sharded(model: torch.nn.Module, accelerator) -> torch.nn.Module:
    """``model`` on this process's device, sharded with FSDP2 (``TrainConfig.fsdp``)."""
    if accelerator.num_processes < 2:
        raise ConfigError(
            "fsdp: shards over several processes; launch with torchrun --nproc-per-node N or accelerate launch "
            "(one process trains without it)"
        )
    model.to(accelerator.device)
    shard_model(model, reduce_dtype=torch.float32)
    return model


def _save(run_dir, state, unwrapped, optimizer, scheduler, accelerator, run: RunConfig) -> Path:
    return save_checkpoint(
        run_dir,
        state,
        model=unwrapped,
        optimizer=optimizer,
        scheduler=scheduler,
        rank=accelerator.process_index,
        barrier=accelerator.wait_for_everyone,
        keep=run.train.keep_checkpoints,
        run_config=run.to_dict(),
    )


def _progress(config: TrainConfig, state: TrainState, main: bool):
    from tqdm.auto import tqdm

    return tqdm(
        total=config.steps,
        initial=state.step,
        desc=f"stage {config.stage}",
        unit="step",
        disable=not (main and config.progress),
        file=sys.stderr,
        dynamic_ncols=True,
    )


__all__ = ["MIXED_PRECISION", "REPORT_TO", "SCHEDULERS", "TrainConfig", "TrainResult", "resume_point", "train"]
