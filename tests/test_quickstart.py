"""The quickstart's thread choice: as many torch threads as CPUs are idle, never fewer than one."""

from __future__ import annotations

import os

from collabvla.quickstart import choose_threads, idle_cpus


def test_threads_follow_the_idle_cpus():
    assert choose_threads(0.0) == 1  # a busy machine: one thread (two collapse throughput)
    assert choose_threads(0.6) == 1
    assert choose_threads(1.8) == 2  # two idle cores: two threads
    assert choose_threads(7.9) == 8


def test_idle_cpus_is_measured_within_the_machine():
    idle = idle_cpus(interval=0.2)
    assert 0.0 <= idle <= (os.cpu_count() or 1) + 1e-6


def test_the_budget_fixes_steps_not_wall_time():
    from collabvla.quickstart import STAGE1_SHARE, STAGE2_SHARE, STEPS_PER_MINUTE, stage_steps

    steps = stage_steps(30.0)
    assert steps == {
        1: round(30 * STAGE1_SHARE * STEPS_PER_MINUTE[1]),
        2: round(30 * STAGE2_SHARE * STEPS_PER_MINUTE[2]),
    }
    assert stage_steps(30.0) == steps  # the same budget always gives the same work
    assert stage_steps(0.01) == {1: 10, 2: 10}  # never fewer than 10 steps
    assert stage_steps(60.0)[1] > steps[1]


def test_the_reader_recipe_is_the_benchmarks_action_path_with_a_warm_up():
    from collabvla.benchmark import STAGE1_BATCH_SIZE, STAGE1_SETTINGS
    from collabvla.quickstart import BATCH_SIZE, READER_WARMUP_FRACTION, stage1_recipe

    assert stage1_recipe("plain", 100) == ["--batch-size", BATCH_SIZE]
    flags = stage1_recipe("reader", 100)
    assert flags[:2] == ["--batch-size", STAGE1_BATCH_SIZE]
    sets = [flags[i + 1] for i, f in enumerate(flags) if f == "--set"]
    assert sets == [*STAGE1_SETTINGS, f"train.action_warmup_steps={round(100 * READER_WARMUP_FRACTION)}"]
    assert "model.action_expert.goal_reader=true" in sets  # the answer reaches the action path
    assert stage1_recipe("reader", 1)[-1] == "train.action_warmup_steps=0"  # at least one joint step


def test_the_default_recipe_is_the_reader():
    import argparse

    from collabvla.quickstart import add_arguments

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert parser.parse_args([]).recipe == "reader"
    assert parser.parse_args(["--recipe", "plain"]).recipe == "plain"
