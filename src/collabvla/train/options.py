"""The choices of the training flags, importable without torch (so ``collabvla train --help`` stays fast)."""

from __future__ import annotations

MIXED_PRECISION = ("auto", "no", "bf16", "fp16")
SCHEDULERS = ("cosine", "linear", "constant", "constant_with_warmup")
REPORT_TO = ("auto", "none", "tensorboard", "wandb")
