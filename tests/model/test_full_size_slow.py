"""The ``internvl2_5_4b`` preset built for real (random weights) and stepped once (slow: ``pytest -m slow``).

Full widths, two LM and two vision layers, float32: on a CPU without native bfloat16 a full-size bfloat16 step
would take hours (``benchmarks/full_size.py`` measures the matmul ratio); the widths, the 448 px frame, the
151 674-token head and every code path are the paper size's.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
from collabvla import CollabPolicy, CollabVLA, Observation  # noqa: E402
from full_size import _config, parameter_counts  # noqa: E402

pytestmark = pytest.mark.slow


def test_full_size_counts_and_one_policy_step_at_full_width():
    counts = parameter_counts(_config("bfloat16", None, None))
    assert 3.8e9 < counts["total"] < 4.0e9 and 1.2e8 < counts["trainable_stage1"] < 1.8e8
    assert 1.0e8 < counts["trainable_stage2"] < counts["trainable_stage1"]
    cfg = _config("float32", 2, 2)
    model = CollabVLA(cfg).eval()
    assert model.backbone.lm_head.weight.shape == (151674, 2048)
    policy = CollabPolicy(model, human=None)
    policy.reset("put the red cube on the blue plate")
    rng = np.random.default_rng(0)
    result = policy.step(Observation(image=rng.integers(0, 256, (448, 448, 3), dtype=np.uint8),
                                     proprio=rng.normal(size=cfg.proprio_dim).astype(np.float32)))
    assert result.actions.shape == (16, cfg.action_dim) and np.isfinite(result.actions).all()
    assert 0.0 <= result.ask_probability <= 1.0
