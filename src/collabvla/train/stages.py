"""What each training stage trains, and the checks between stages (paper Sec. 3.4).

* **Stage 1, action grounding**: only the Control expert is active. ``L = λ_lang·L_lang + λ_act·L_diff``
  (eq. 4-6) trains the Control LoRA, the DiT, the ``[ACT]`` queries, the proprio MLP and the added token
  rows (plus the vision tower and projector for ``train_vision`` configs such as ``tiny``). ``W0`` is frozen.
* **Stage 2, reflection tuning**: backbone and DiT frozen. ``L = λ_ref·L_ref + λ_ask·L_ask`` (eq. 7-8)
  trains both LoRA experts and the gate (``L_ref``) and the ask head (``L_ask``, on detached features).
* **Stage 0, visual pre-training** (ours, for random backbones such as ``tiny``; not in the paper, which starts
  from a pretrained InternVL): the whole backbone trains on scene questions (``L_lang``) and the dense
  localisation loss (``L_loc``); its backbone is exported in transformers' native InternVL layout, which stages 1
  and 2 load through ``backbone.pretrained_path`` and keep frozen as ``W0``.

Which parameters require grad is decided by the model itself (``CollabVLA.set_stage``); this module builds or
loads the model for a stage and enforces the recipe's order: stage 2 starts from a stage-1 checkpoint of the
same config, and the No-Tuning ablation has no stage 2. No-MoE (one shared LoRA in both stages, no gate) is a
config flag the model honours in ``set_stage``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from collabvla.config import CollabVLAConfig
from collabvla.errors import CheckpointError, ConfigError
from collabvla.model.collabvla import CONFIG_FILE, META_FILE, CollabVLA

STAGES = (0, 1, 2)
# The loss terms ``CollabVLA.forward`` returns in each stage (besides the weighted total "loss").
# Stage 2's "keep" is L_diff on its manipulation rows, weighted by ``LossWeights.keep_act`` (0: not computed).
# Stage 1's "frames" is L_diff on the extra action frames (``DataConfig.action_frames``; 0 when off), and its
# "keypoints" L_kp on their keypoint targets (``LossWeights.keypoints``; 0 when off), "wrist_keypoints" the wrist
# reader's (``LossWeights.wrist_keypoints``; 0 when off).
STAGE_LOSSES: dict[int, tuple[str, ...]] = {
    0: ("lang", "loc"),
    1: ("lang", "diff", "frames", "keypoints", "wrist_keypoints"),
    2: ("ref", "ask", "keep"),
}
STAGE_NAMES = {0: "visual pre-training", 1: "action grounding", 2: "reflection tuning"}


@dataclass(frozen=True)
class ParameterGroups:
    """Parameter names of a model split by whether the current stage trains them."""

    trainable: tuple[str, ...]
    frozen: tuple[str, ...]

    @classmethod
    def of(cls, model: torch.nn.Module) -> ParameterGroups:
        named = list(model.named_parameters())
        return cls(
            trainable=tuple(n for n, p in named if p.requires_grad),
            frozen=tuple(n for n, p in named if not p.requires_grad),
        )


def check_stage(config: CollabVLAConfig, stage: int) -> None:
    """Refuse a stage the config's recipe does not have (No-Tuning trains stage 1 only)."""
    if stage not in STAGES:
        raise ConfigError(f"stage must be 0, 1 or 2, got {stage!r}")
    if stage == 2 and not config.stage2:
        row = f"the {config.baseline!r} baseline" if config.baseline != "none" else f"the {config.ablation!r} ablation"
        raise ConfigError(
            f"{row} has no stage 2 (config.stage2=False): its stage-1 checkpoint is the final model"
        )


def read_checkpoint_config(path: str | Path) -> tuple[CollabVLAConfig, dict[str, Any]]:
    """The config and metadata of a ``save_pretrained`` folder, without loading its weights."""
    folder = Path(path)
    for name in (CONFIG_FILE, META_FILE):
        if not (folder / name).is_file():
            raise CheckpointError(f"checkpoint {str(folder)!r}: missing {name} (not a CollabVLA checkpoint)")
    try:
        config = CollabVLAConfig.from_json((folder / CONFIG_FILE).read_text())
        meta = json.loads((folder / META_FILE).read_text())
    except (json.JSONDecodeError, ValueError) as exc:
        raise CheckpointError(f"checkpoint {str(folder)!r}: unreadable {CONFIG_FILE}/{META_FILE}: {exc}") from None
    return config, meta


def prepare_model(
    config: CollabVLAConfig,
    stage: int,
    *,
    init: str | Path | None = None,
    norm_stats: dict[str, Any] | None = None,
    seed: int = 0,
) -> CollabVLA:
    """The model a stage starts from, with ``set_stage(stage)`` applied.

    Stage 1: a fresh model seeded by ``seed`` (or ``init``, a checkpoint of the same config, to continue
    grounding). Stage 2: ``init`` is required and must be a stage-1 checkpoint of exactly ``config``.
    ``norm_stats`` (the dataset's) are stored in a fresh model; a loaded model keeps its own, and a
    different set from the data is refused (the frozen proprio MLP and DiT were trained in those units).
    """
    check_stage(config, stage)
    if init is None:
        if stage == 2:
            raise CheckpointError("stage 2 (reflection tuning) starts from a stage-1 checkpoint: pass --init CKPT")
        return fresh_model(config, stage, norm_stats=norm_stats, seed=seed)
    else:
        _, meta = read_checkpoint_config(init)
        saved_stage = int(meta.get("stage", 1))
        if stage == 2 and saved_stage != 1:
            raise CheckpointError(
                f"checkpoint {str(init)!r} is a stage-{saved_stage} checkpoint; stage 2 starts from a stage-1 one "
                "(to continue an interrupted stage-2 run use --resume)"
            )
        if stage in (0, 1) and saved_stage != stage:
            raise CheckpointError(
                f"checkpoint {str(init)!r} is a stage-{saved_stage} checkpoint; stage {stage} cannot continue from it"
                + (" (start stage 1 from stage 0's exported backbone: --backbone DIR)" if stage == 1 else "")
            )
        model = CollabVLA.from_pretrained(init, expect_config=config)
        if (
            norm_stats is not None
            and model.norm_stats is not None
            and not same_norm_stats(model.norm_stats, norm_stats)
        ):
            raise CheckpointError(
                f"checkpoint {str(init)!r} was trained with other normalisation statistics than this data's "
                "(train both stages on data with the same action/proprio ranges)"
            )
        if model.norm_stats is None:
            model.norm_stats = norm_stats
    model.set_stage(stage)
    model.ask_head_trained = stage == 2  # what this stage's checkpoint will say (stage 2 trains L_ask)
    return model


def fresh_model(
    config: CollabVLAConfig, stage: int, *, norm_stats: dict[str, Any] | None = None, seed: int = 0
) -> CollabVLA:
    """A newly initialised model set to ``stage`` (seeded by ``seed``).

    Stage 1 starts here; a resumed run of either stage also starts here and then takes every weight from its
    training checkpoint (``checkpoint.load_checkpoint``).
    """
    check_stage(config, stage)
    torch.manual_seed(seed)
    model = CollabVLA(config)
    model.norm_stats = norm_stats
    model.set_stage(stage)
    model.ask_head_trained = stage == 2
    return model


def same_norm_stats(a: dict[str, Any], b: dict[str, Any], tol: float = 1e-6) -> bool:
    """Whether two ``{"action": ..., "proprio": ...}`` records give the same min/max normalisation."""
    for key in ("action", "proprio"):
        if (key in a) != (key in b):
            return False
        if key not in a:
            continue
        for bound in ("min", "max"):
            x, y = a[key].get(bound), b[key].get(bound)
            if x is None or y is None or len(x) != len(y):
                return False
            if any(abs(float(u) - float(v)) > tol * max(1.0, abs(float(u))) for u, v in zip(x, y, strict=True)):
                return False
    return True


__all__ = [
    "STAGES",
    "STAGE_LOSSES",
    "STAGE_NAMES",
    "ParameterGroups",
    "check_stage",
    "fresh_model",
    "prepare_model",
    "read_checkpoint_config",
    "same_norm_stats",
]
