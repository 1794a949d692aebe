"""Slow: the Panda families' experts succeed on >= 90% of 10 seeds per variant (the experts' acceptance bar).

Run with ``.venv/bin/pytest tests/sim/test_panda_experts_slow.py -m slow`` (about 2-4 min per family here).
"""

from __future__ import annotations

import pytest

from collabvla.sim.names import VARIANTS, WIDOWX_TASKS

SEEDS = range(10)


@pytest.mark.slow
@pytest.mark.parametrize("task", WIDOWX_TASKS)
@pytest.mark.parametrize("variant", VARIANTS)
def test_expert_success_rate(task, variant):
    import torch

    from collabvla.sim.experts import close_cached_envs, run_expert

    torch.set_num_threads(1)
    results = {seed: run_expert(task, variant, seed) for seed in SEEDS}
    close_cached_envs()
    failed = {s: round(r.subgoal_fraction, 2) for s, r in results.items() if not r.success}
    print(f"{task}/{variant}: {len(results) - len(failed)}/{len(results)} succeeded; failed (LEN): {failed}")
    for r in results.values():
        if r.success:
            assert r.subgoal_fraction == 1.0
    assert len(failed) <= 1, f"{task}/{variant}: failed seeds (LEN) {failed}"
