"""Training checkpoints: everything ``--resume`` needs to continue a run exactly.

One checkpoint is a folder ``<out>/checkpoints/step-000100/``::

    model/               the CollabVLA checkpoint (``save_pretrained``: safetensors, config, norm stats, tokenizer)
    optimizer.pt         AdamW state          scheduler.pt    LR scheduler state
    rng/rank-<r>.pt      torch (+CUDA) RNG state of process r     rng/rank-<r>.json  Python and NumPy RNG states
    trainer_state.json   step, data position (micro-batches consumed), samples seen, elapsed time, run shape
    run_config.json      the run's whole ``RunConfig`` (``run_config.py``): ``--from-run`` re-creates the run from it
    manifest.json        size and SHA-256 of every file above; written last

It is written into a hidden temp folder and renamed into place (atomic on one filesystem), so a crash leaves
either the previous checkpoint or the new one, never a half-written one under the final name. Loading checks
the manifest first (a missing manifest, a missing file, a wrong size or checksum -> ``CheckpointError``) and
only then touches the model, so a truncated checkpoint is never half-loaded.

Optimizer and scheduler states are saved from the main process: with DDP every process holds the same ones.
Under FSDP (``sharding.py``) the weights and the optimizer state are gathered in full first, so the folder has
the same files (the optimizer's keyed by parameter name, ``trainer_state.json``'s ``sharded``). ``.pt`` files
hold only tensors and plain containers and are read with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import hashlib
import json
import random
import shutil
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file

from collabvla.config import CollabVLAConfig, config_diff
from collabvla.errors import CheckpointError
from collabvla.io import TEMP_PREFIX, atomic_write_json, swap_folder_into_place
from collabvla.model.collabvla import CONFIG_FILE, META_FILE, WEIGHTS_FILE, check_weight_shapes
from collabvla.train import sharding

CHECKPOINTS_DIR = "checkpoints"
PREFIX = "step-"
MODEL_DIR = "model"  # the CollabVLA folder, in a checkpoint and in a finished run
MANIFEST = "manifest.json"
STATE_FILE = "trainer_state.json"
OPTIMIZER_FILE = "optimizer.pt"
SCHEDULER_FILE = "scheduler.pt"
RNG_DIR = "rng"
RUN_CONFIG_FILE = "run_config.json"  # also in the run folder itself (``trainer.train``)


@dataclass
class TrainState:
    """Where a run is: optimizer steps done, data position, and the run shape it was made with."""

    stage: int
    step: int = 0  # optimizer steps done
    micro_batches: int = 0  # data position: per-process micro-batches consumed (the same on every process)
    samples: int = 0  # samples seen, all processes together
    elapsed_s: float = 0.0  # training time so far, over all resumed segments
    world_size: int = 1
    batch_size: int = 1  # per process
    grad_accum: int = 1
    seed: int = 0
    sharded: bool = False  # FSDP (``TrainConfig.fsdp``): the optimizer file is keyed by parameter name

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str) -> TrainState:
        known = {f.name for f in fields(cls)}
        if not isinstance(data, dict) or "stage" not in data or set(data) - known:
            raise CheckpointError(
                f"{where}: not a trainer state (keys {sorted(data) if isinstance(data, dict) else data})"
            )
        return cls(**data)


def step_dir(run_dir: str | Path, step: int) -> Path:
    return Path(run_dir) / CHECKPOINTS_DIR / f"{PREFIX}{step:06d}"


def list_checkpoints(run_dir: str | Path) -> list[Path]:
    """Finished checkpoint folders of a run, oldest first (hidden temp folders are ignored)."""
    root = Path(run_dir) / CHECKPOINTS_DIR
    if not root.is_dir():
        return []
    found = [p for p in root.iterdir() if p.is_dir() and p.name.startswith(PREFIX) and p.name[len(PREFIX) :].isdigit()]
    return sorted(found, key=lambda p: int(p.name[len(PREFIX) :]))


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    found = list_checkpoints(run_dir)
    return found[-1] if found else None


# ---------------------------------------------------------------------------------------------- RNG states
def capture_rng() -> tuple[dict[str, torch.Tensor | list[torch.Tensor]], dict[str, Any]]:
    """(tensor states, JSON states) of torch, CUDA, Python ``random`` and NumPy's global generators."""
    tensors: dict[str, Any] = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        tensors["cuda"] = torch.cuda.get_rng_state_all()
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    version, pystate, pygauss = random.getstate()
    plain = {
        "python": [version, list(pystate), pygauss],
        "numpy": [kind, keys.tolist(), int(pos), int(has_gauss), float(gauss)],
    }
    return tensors, plain


def restore_rng(tensors: dict[str, Any], plain: dict[str, Any]) -> None:
    torch.set_rng_state(tensors["torch"])
    if "cuda" in tensors and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(tensors["cuda"])
    version, pystate, pygauss = plain["python"]
    random.setstate((version, tuple(pystate), pygauss))
    kind, keys, pos, has_gauss, gauss = plain["numpy"]
    np.random.set_state((kind, np.asarray(keys, dtype=np.uint32), pos, has_gauss, gauss))


# ---------------------------------------------------------------------------------------------- manifest
def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def write_manifest(folder: Path) -> None:
    files = sorted(p for p in folder.rglob("*") if p.is_file() and p.name != MANIFEST)
    entries = {str(p.relative_to(folder)): {"bytes": p.stat().st_size, "sha256": _sha256(p)} for p in files}
    atomic_write_json(folder / MANIFEST, {"files": entries}, indent=2)


def verify_checkpoint(folder: str | Path) -> None:
    """Raise ``CheckpointError`` unless every file the manifest lists is there, complete and unchanged."""
    folder = Path(folder)
    if not folder.is_dir():
        raise CheckpointError(f"training checkpoint {str(folder)!r}: no such folder")
    manifest = folder / MANIFEST
    if not manifest.is_file():
        raise CheckpointError(
            f"training checkpoint {str(folder)!r}: no {MANIFEST}, so it is incomplete (interrupted while saving?)"
        )
    try:
        entries = json.loads(manifest.read_text())["files"]
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise CheckpointError(f"training checkpoint {str(folder)!r}: unreadable {MANIFEST} ({exc})") from None
    for required in (STATE_FILE, OPTIMIZER_FILE, SCHEDULER_FILE, f"{MODEL_DIR}/{WEIGHTS_FILE}"):
        if required not in entries:
            raise CheckpointError(f"training checkpoint {str(folder)!r}: {MANIFEST} does not list {required}")
    for name, entry in entries.items():
        path = folder / name
        if not path.is_file():
            raise CheckpointError(f"training checkpoint {str(folder)!r}: missing {name}")
        size = path.stat().st_size
        if size != entry["bytes"]:
            raise CheckpointError(
                f"training checkpoint {str(folder)!r}: {name} is truncated or changed "
                f"({size} bytes, the manifest says {entry['bytes']})"
            )
        if _sha256(path) != entry["sha256"]:
            raise CheckpointError(f"training checkpoint {str(folder)!r}: {name} is corrupt (SHA-256 mismatch)")


# ---------------------------------------------------------------------------------------------- save / load
def save_checkpoint(
    run_dir: str | Path,
    state: TrainState,
    *,
    model: Any,
    optimizer: torch.optim.Optimizer,
    scheduler: Any,
    rank: int,
    barrier: Callable[[], None],
    keep: int = 2,
    run_config: dict[str, Any] | None = None,
) -> Path:
    """Write a checkpoint of ``state.step`` atomically; every process calls this (it saves its RNG state).

    ``model`` is the unwrapped ``CollabVLA``; ``barrier`` synchronises the processes (a no-op with one).
    The newest ``keep`` checkpoints are kept (``keep <= 0`` keeps all). ``run_config`` (``RunConfig.to_dict()``)
    is saved as ``run_config.json``.
    """
    final = step_dir(run_dir, state.step)
    tmp = final.with_name(f"{TEMP_PREFIX}{final.name}")  # one name every process finds without talking
    if rank == 0:
        shutil.rmtree(tmp, ignore_errors=True)
        (tmp / RNG_DIR).mkdir(parents=True)
    barrier()
    tensors, plain = capture_rng()
    torch.save(tensors, tmp / RNG_DIR / f"rank-{rank}.pt")
    atomic_write_json(tmp / RNG_DIR / f"rank-{rank}.json", plain, indent=2)
    weights = optimizer_state = None
    if sharding.is_sharded(model):  # gathered in full (collectives: every process, before rank 0 writes)
        weights = sharding.full_model_state(model)
        optimizer_state = sharding.full_optimizer_state(model, _torch_optimizer(optimizer))
    barrier()
    if rank == 0:
        model.save_pretrained(tmp / MODEL_DIR, state_dict=weights)
        torch.save(optimizer.state_dict() if optimizer_state is None else optimizer_state, tmp / OPTIMIZER_FILE)
        torch.save(scheduler.state_dict(), tmp / SCHEDULER_FILE)
        atomic_write_json(tmp / STATE_FILE, state.to_dict(), indent=2)
        if run_config is not None:
            atomic_write_json(tmp / RUN_CONFIG_FILE, run_config, indent=2, sort_keys=True, end="\n")
        write_manifest(tmp)
        swap_folder_into_place(tmp, final)  # replaces a re-saved step (a resumed run that stopped at the same step)
        if keep > 0:
            for stale in list_checkpoints(run_dir)[:-keep]:
                shutil.rmtree(stale, ignore_errors=True)
    barrier()
    return final


def _torch_optimizer(optimizer: Any) -> torch.optim.Optimizer:
    """The torch optimizer inside accelerate's wrapper (FSDP's state-dict functions need the optimizer itself)."""
    return getattr(optimizer, "optimizer", optimizer)


def read_state(folder: str | Path) -> TrainState:
    folder = Path(folder)
    try:
        data = json.loads((folder / STATE_FILE).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"training checkpoint {str(folder)!r}: unreadable {STATE_FILE} ({exc})") from None
    return TrainState.from_dict(data, f"training checkpoint {str(folder)!r}: {STATE_FILE}")


def load_checkpoint(
    folder: str | Path,
    *,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: Any,
    rank: int,
    expect: TrainState | None = None,
) -> TrainState:
    """Verify, then restore weights, optimizer, scheduler and this process's RNG state; returns the state.

    The checkpoint's model config must equal ``model.config`` (a ``CheckpointError`` lists the differences),
    and with ``expect`` its run shape (stage, processes, batch size, accumulation, seed) must equal that one's.
    """
    folder = Path(folder)
    verify_checkpoint(folder)
    state = read_state(folder)
    if expect is not None:
        for name in ("stage", "world_size", "batch_size", "grad_accum", "seed", "sharded"):
            if getattr(state, name) != getattr(expect, name):
                raise CheckpointError(
                    f"resume: training checkpoint {str(folder)!r} was made with {name}={getattr(state, name)}, "
                    f"this run has {name}={getattr(expect, name)} (an exact resume needs the same)"
                )
    model_dir = folder / MODEL_DIR
    try:
        saved_config = CollabVLAConfig.from_json((model_dir / CONFIG_FILE).read_text())
    except (OSError, ValueError) as exc:
        raise CheckpointError(f"training checkpoint {str(folder)!r}: unreadable model config ({exc})") from None
    if saved_config != model.config:
        raise CheckpointError(
            f"training checkpoint {str(folder)!r} has another model config: "
            f"{config_diff(model.config.to_dict(), saved_config.to_dict())}"
        )
    rng_tensors = folder / RNG_DIR / f"rank-{rank}.pt"
    if not rng_tensors.is_file():
        raise CheckpointError(
            f"training checkpoint {str(folder)!r} has no RNG state for process {rank} "
            f"(it was written by {state.world_size} process(es))"
        )
    try:
        weights = load_file(str(model_dir / WEIGHTS_FILE))
    except (SafetensorError, OSError) as exc:
        raise CheckpointError(f"training checkpoint {str(folder)!r}: unreadable weights ({exc})") from None
    own = model.state_dict()
    unknown = sorted(set(weights) - set(own))
    missing = sorted(n for n, p in model.named_parameters() if p.requires_grad and n not in weights)
    if unknown or missing:
        raise CheckpointError(
            f"training checkpoint {str(folder)!r}: weights do not match the model "
            f"(unknown {unknown[:5]}, missing trainable {missing[:5]})"
        )
    check_weight_shapes(weights, own, f"training checkpoint {str(folder)!r}")
    optimizer_state = torch.load(folder / OPTIMIZER_FILE, map_location="cpu", weights_only=True)
    scheduler_state = torch.load(folder / SCHEDULER_FILE, map_location="cpu", weights_only=True)
    rng = torch.load(rng_tensors, map_location="cpu", weights_only=True)
    plain = json.loads((folder / RNG_DIR / f"rank-{rank}.json").read_text())
    # Everything is read and checked: now change the live objects.
    if sharding.is_sharded(model):  # every process read the full state; each keeps its shard (a collective)
        sharding.load_full_state(model, _torch_optimizer(optimizer), weights, optimizer_state)
    else:
        model.load_state_dict(weights, strict=False)
        optimizer.load_state_dict(optimizer_state)
    model.norm_stats = json.loads((model_dir / META_FILE).read_text()).get("norm_stats", model.norm_stats)
    scheduler.load_state_dict(scheduler_state)
    restore_rng(rng, plain)
    return state


__all__ = [
    "RUN_CONFIG_FILE",
    "TrainState",
    "latest_checkpoint",
    "list_checkpoints",
    "load_checkpoint",
    "read_state",
    "save_checkpoint",
    "step_dir",
    "verify_checkpoint",
]
