"""Injected faults (e.g. a dropped object) in expert episodes: real failure episodes for the Context Reflection
data."""

from __future__ import annotations

import numpy as np
import pytest

from collabvla.data.lerobot_io import LeRobotEpisodes
from collabvla.data.synthetic import make_record
from collabvla.sim.collect import CollectConfig, collect, faulted


def faulty_expert(task: str, variant: str, seed: int, image_size: int = 64, fault: str | None = None):
    """A stand-in expert: a faulted episode fails, every other succeeds (module level: picklable)."""
    rec = make_record(seed=seed, length=5, image_size=image_size, task=task, variant=variant, success=fault is None)
    rec.fault = fault
    return rec


def test_faulted_episodes_are_kept_as_failures(tmp_path):
    config = CollectConfig(
        tasks=("stack_block",), variant="basic", episodes=12, out=tmp_path / "d", image_size=32, fault_fraction=0.3
    )
    report = collect(config, expert_fn=faulty_expert, progress=False)
    assert report.ok and report.written["stack_block"] == 12
    ds = LeRobotEpisodes(tmp_path / "d")
    metas = [ds.episode_meta(i) for i in range(len(ds))]
    failed = sorted(int(m["collabvla/seed"]) for m in metas if not m["collabvla/success"])
    assert failed == [s for s in range(12) if faulted(s, 0.3)] and failed  # exactly the faulted seeds, kept
    assert not report.num_failed  # nothing was dropped


def test_fault_fraction_is_validated(tmp_path):
    with pytest.raises(ValueError, match="fault_fraction"):
        CollectConfig(tasks=("stack_block",), variant="basic", episodes=1, out=tmp_path, fault_fraction=1.5)


def test_a_drop_fault_makes_the_real_expert_fail():
    from collabvla.sim.experts import close_cached_envs, run_expert

    clean = run_expert("put_carrot_on_plate", "basic", 0)
    dropped = run_expert("put_carrot_on_plate", "basic", 0, fault="drop")
    close_cached_envs()
    assert clean.success and clean.fault is None
    assert dropped.fault == "drop" and not dropped.success
    recorded = np.stack([s.action for s in dropped.steps])
    # the recorded trace shows the fault: the gripper opens while the expert still plans to carry
    carrying = [i for i, s in enumerate(dropped.steps) if "put" in s.plan.lower()]
    assert any(recorded[i, -1] > 0 for i in carrying)
    with pytest.raises(ValueError, match="fault"):
        run_expert("put_carrot_on_plate", "basic", 0, fault="explode")
