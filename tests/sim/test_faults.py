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
    every = CollectConfig(tasks=("stack_block",), variant="basic", episodes=1, out=tmp_path, fault_fraction=1.0,
                          fault="miss")  # a collection of recovery demos only
    assert every.fault_fraction == 1.0 and all(faulted(s, 1.0) for s in range(200))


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


# ------------------------------------------------------------------ repeated failures ("drop2")
def test_the_injector_drops_the_first_carries_only():
    from collabvla.sim.faults import DROP_STEPS, DropInjector

    inject = DropInjector(delays=(2, 3))
    closed = np.array([0.0, 0.0, 0.0, -1.0], np.float32)
    carrying = [True] * 12 + [False] * 2 + [True] * 12 + [False] * 2 + [True] * 12
    executed = [inject(closed, c)[-1] for c in carrying]
    opened = [i for i, g in enumerate(executed) if g > 0]
    first, second = 1, 14 + 2  # the 2nd carrying step of the first carry, the 3rd of the second
    assert opened == [*range(first, first + DROP_STEPS), *range(second, second + DROP_STEPS)]
    assert inject.injected == 2 and inject.done and inject.at == [first, second]
    assert closed[-1] == -1.0  # the caller's action is never modified in place
    with pytest.raises(ValueError, match="fault"):
        DropInjector.for_fault("explode", np.random.default_rng(0))
    assert DropInjector.for_fault("drop2", np.random.default_rng(0)).drops == 2


def test_drop2_is_refused_where_no_expert_regrasps(tmp_path):
    from collabvla.sim.experts import run_expert

    with pytest.raises(ValueError, match="drop2.*pick_item"):
        run_expert("pick_item", "basic", 0, fault="drop2")
    with pytest.raises(ValueError, match="fault.*drop2.*move_near"):
        CollectConfig(
            tasks=("stack_block", "move_near"),
            variant="basic",
            episodes=1,
            out=tmp_path,
            fault_fraction=0.5,
            fault="drop2",
        )
    with pytest.raises(ValueError, match="fault: expected one of"):
        CollectConfig(tasks=("stack_block",), variant="basic", episodes=1, out=tmp_path, fault="explode")


def test_collect_plays_the_fault_kind_asked_for(tmp_path):
    config = CollectConfig(
        tasks=("stack_block",),
        variant="basic",
        episodes=8,
        out=tmp_path / "d",
        image_size=32,
        fault_fraction=0.3,
        fault="drop2",
    )
    report = collect(config, expert_fn=faulty_expert, progress=False)
    assert report.ok
    ds = LeRobotEpisodes(tmp_path / "d")
    faults = {int(ep.meta["collabvla/seed"]): ep.sidecar["fault"] for ep in ds}
    assert faults == {s: "drop2" if faulted(s, 0.3) else None for s in range(8)} and "drop2" in faults.values()


def test_the_record_says_where_each_failure_happened(tmp_path):
    """The sidecar holds the per-frame failure counts and the list of noticed failures; Demo reads them back."""
    from collabvla.data.demos import load_demos
    from collabvla.data.lerobot_writer import LeRobotWriter, WriterConfig
    from tests.data.scenes import make_scene_record

    record = make_scene_record(5, "where", drops=2)
    LeRobotWriter(tmp_path / "d", WriterConfig(image_format="png")).add_episode(record)
    ep = next(iter(LeRobotEpisodes(tmp_path / "d")))
    assert ep.sidecar["subgoal_failures"] == [s.failures for s in record.steps]
    onsets = [[s.failures for s in record.steps].index(n) for n in (1, 2)]
    assert [(f["attempt"], f["step"]) for f in ep.sidecar["failures"]] == [(1, onsets[0]), (2, onsets[1])]
    assert 0 < onsets[0] < onsets[1]
    demo = load_demos([tmp_path / "d"], 32, 4, 4)[0][0]
    assert demo.fault == "drop2" and not demo.imitable and demo.success
    assert demo.failure_onsets(1) == onsets[:1] and demo.failure_onsets(2) == onsets[1:]
    assert demo.failures_at(onsets[1] - 1) == 1 and demo.failures_at(demo.length - 1) == 2


def test_the_real_expert_regrasps_after_each_drop_and_recovers():
    from collabvla.sim.experts import close_cached_envs, run_expert

    rec = run_expert("put_carrot_on_plate", "basic", 1, fault="drop2")
    close_cached_envs()
    item = rec.script["subgoals"][0]["object"]
    assert rec.fault == "drop2" and rec.success  # the third, fault-free attempt succeeds
    assert [(f["subgoal_index"], f["attempt"], f["object"]) for f in rec.failures] == [(0, 1, item), (0, 2, item)]
    counts = [s.failures for s in rec.steps]
    assert counts == sorted(counts) and set(counts) == {0, 1, 2}
    assert [counts.index(n) for n in (1, 2)] == [f["step"] for f in rec.failures]
    # each failure is noticed after a forced opening while carrying, and is followed by a re-grasp
    grip = np.array([s.action[-1] for s in rec.steps])
    for f in rec.failures:
        before = grip[max(0, f["step"] - 8) : f["step"]]
        assert (before > 0).any() and rec.steps[f["step"]].plan == f"pick up the {item}"
    assert len(rec.steps) > rec.script["max_steps"]  # the budget grew for the re-grasps (sim.faults.extra_steps)


def test_the_families_that_regrasp_are_the_ones_named():
    from collabvla.sim.names import MISS_TASKS, REPLANNING_TASKS, TASKS
    from collabvla.sim.tasks import family_module

    assert REPLANNING_TASKS == tuple(t for t in TASKS if family_module(t).EXPERT.replans_drops)
    assert MISS_TASKS == tuple(t for t in TASKS if family_module(t).EXPERT.recovers_misses)
    assert set(REPLANNING_TASKS) <= set(MISS_TASKS)


# ------------------------------------------------------------------ a missed grasp ("miss", the expert's own)
def test_a_missed_grasp_aims_short_of_the_item_towards_the_hand():
    from collabvla.sim.faults import MISS_DISTANCE, MissPlan

    plan = MissPlan(subgoal_index=0, distance=0.04)
    aim = plan.aim(np.array([0.1, 0.0]), np.array([0.1, 0.3]))
    np.testing.assert_allclose(aim, [0.1, 0.04])
    np.testing.assert_allclose(plan.aim(np.zeros(2), np.zeros(2)), [-0.04, 0.0])  # hand right above: along -x
    drawn = [MissPlan.draw(3, np.random.default_rng(s)) for s in range(20)]
    assert {p.subgoal_index for p in drawn} == {0, 1, 2}
    assert all(MISS_DISTANCE[0] <= p.distance < MISS_DISTANCE[1] for p in drawn)


@pytest.mark.parametrize(("task", "seed"), [("put_carrot_on_plate", 0), ("pick_item", 1)])
def test_the_real_expert_notices_a_missed_grasp_and_grasps_again(task, seed):
    """fault="miss" (a Panda and a Fetch family): the first close of the subgoal holds nothing, the expert notices
    it as it would lift, opens and grasps again, and the episode succeeds; its recorded actions are the commanded
    ones (nothing forced)."""
    from collabvla.sim.experts import close_cached_envs, run_expert

    clean = run_expert(task, "basic", seed)
    rec = run_expert(task, "basic", seed, fault="miss")
    close_cached_envs()
    item = rec.script["subgoals"][0]["object"]
    assert rec.fault == "miss" and rec.success
    assert [(f["subgoal_index"], f["attempt"], f["object"]) for f in rec.failures] == [(0, 1, item)]
    grip = np.array([s.action[-1] for s in rec.steps])
    first_close = int(np.argmax(grip < 0))
    notice = rec.failures[0]["step"]
    assert 0 < notice - first_close <= 6 and grip[notice] > 0  # closed on nothing, then opened again
    assert len(rec.steps) > len(clean.steps)  # the second grasp costs steps
    assert all(s.failures == 0 for s in rec.steps[:notice]) and all(s.failures == 1 for s in rec.steps[notice:])


def test_a_miss_is_refused_where_no_expert_regrasps_and_in_eval(tmp_path):
    from collabvla.eval.runner import EvalConfig
    from collabvla.sim.experts import run_expert

    with pytest.raises(ValueError, match="'miss' needs an expert that grasps again"):
        run_expert("open_close_drawer", "basic", 0, fault="miss")
    with pytest.raises(ValueError, match="'miss' needs an expert that re-grasps after a missed grasp"):
        CollectConfig(tasks=("pick_item", "open_close_drawer"), variant="basic", episodes=1, out=tmp_path,
                      fault_fraction=0.5, fault="miss")
    with pytest.raises(ValueError, match="fault"):  # a policy cannot be made to miss: eval injects drops only
        EvalConfig(tasks=("put_carrot_on_plate",), fault="miss")


def test_a_miss_episode_that_fails_is_dropped_like_a_failed_demo(tmp_path):
    """A miss is a demo of its recovery, so a failed one is dropped (and replaced) as a clean demo's failure is,
    where an injected drop's failure is kept."""
    from collabvla.cli import main

    config = CollectConfig(tasks=("stack_block",), variant="basic", episodes=6, out=tmp_path / "d", image_size=32,
                           fault_fraction=0.3, fault="miss")
    report = collect(config, expert_fn=faulty_expert, progress=False)  # the stub fails every faulted episode
    assert report.ok and report.written["stack_block"] == 6
    dropped = report.failed_seeds["stack_block"]
    assert dropped and all(faulted(s, 0.3) for s in dropped)
    assert all(ep.meta["collabvla/success"] for ep in LeRobotEpisodes(tmp_path / "d"))
    assert main(["collect", "--task", "open_close_drawer", "--fault", "miss", "--fault-fraction", "0.2",
                 "--episodes", "1", "--out", str(tmp_path / "e")]) == 2  # a knob is no item to grasp again
