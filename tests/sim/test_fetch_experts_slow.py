"""Slow: the Fetch families' experts succeed on >= 90% of 10 seeds per variant (the experts' acceptance bar).

Run with ``.venv/bin/pytest tests/sim/test_fetch_experts_slow.py -m slow`` (about 2-5 min per family here).
"""

from __future__ import annotations

import pytest

from collabvla.sim.names import FETCH_TASKS, VARIANTS

SEEDS = range(10)


@pytest.mark.slow
@pytest.mark.parametrize("task", FETCH_TASKS)
@pytest.mark.parametrize("variant", VARIANTS)
def test_expert_success_rate(task, variant):
    import torch

    from collabvla.sim.experts import close_cached_envs, run_expert

    torch.set_num_threads(1)
    results = {seed: run_expert(task, variant, seed) for seed in SEEDS}
    close_cached_envs()
    failed = {s: round(r.subgoal_fraction, 2) for s, r in results.items() if not r.success}
    for r in results.values():
        assert r.robot == "fetch" and r.steps
        if r.success:
            assert r.subgoal_fraction == 1.0
        if r.variant == "ambiguous":
            assert sum(s.ask for s in r.steps) == 1
    assert len(failed) <= 1, f"{task}/{variant}: failed seeds (LEN) {failed}"
