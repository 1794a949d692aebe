"""``collabvla benchmark``: the work a budget buys, steps that resume, results merged per model."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from collabvla.benchmark import MISS_SEED, SCENE_SEED, STEPS, merged_results, plan_sizes
from collabvla.steps import Steps, stable_command


def test_the_budget_fixes_the_work():
    sizes = plan_sizes(150.0)
    assert sizes == plan_sizes(150.0)
    assert sizes["steps"] == {stage: round(150.0 * rate) for stage, rate in STEPS.items()}
    assert plan_sizes(300.0)["demos"] > sizes["demos"]
    assert plan_sizes(150.0, demos=7, episodes=3)["demos"] == 7
    small = plan_sizes(0.1)
    assert small["demos"] >= 4 and min(small["steps"].values()) >= 10 and small["episodes"] >= 2
    for minutes in (0.1, 1.0, 150.0):  # stage 1's DiT-only warm-up leaves it joint steps at every budget
        sizes = plan_sizes(minutes)
        assert 0 < sizes["warmup"] < sizes["steps"][1]


def test_stage_1_runs_the_measured_recipe(tmp_path, capsys):
    """The dry run prints stage 1 with the recipe docs/benchmark.md measured: conv reader, extra frames, the
    DiT-only warm-up (its share of the steps), gates, the keypoint label and the goal reader; stage 0 and 2 keep
    batch 16."""
    from collabvla.cli import main

    assert main(["benchmark", "--dry-run", "--minutes", "150", "--task", "put_carrot_on_plate",
                 "--out", str(tmp_path / "b")]) == 0
    lines = {ln.split("]")[0].lstrip("["): ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("[")}
    stage1 = lines["stage1"]
    for setting in ("observation_encoder=conv", "condition_gate=true", "data.action_frames=8", "goal_reader=true",
                    "model.loss.keypoints=5", f"train.action_warmup_steps={plan_sizes(150.0)['warmup']}"):
        assert f"--set model.action_expert.{setting}" in stage1 or f"--set {setting}" in stage1, setting
    assert "--batch-size 8" in stage1 and "--batch-size 16" in lines["stage0"] and "--batch-size 16" in lines["stage2"]


def test_extra_stage_1_settings_follow_the_recipe_and_a_bad_one_fails_at_once(tmp_path, capsys):
    """``--set`` appends to stage 1's recipe only (stage 2 inherits it through --init); a path the model does not
    have is refused before anything runs."""
    from collabvla.cli import main

    extra = "model.action_expert.detach_labelled_keypoints=true"
    assert main(["benchmark", "--dry-run", "--task", "put_carrot_on_plate", "--out", str(tmp_path / "b"),
                 "--set", extra]) == 0
    lines = {ln.split("]")[0].lstrip("["): ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("[")}
    assert f"train.action_warmup_steps={plan_sizes(150.0)['warmup']} --set {extra} --out" in lines["stage1"]
    assert extra not in lines["stage0"] and extra not in lines["stage2"]
    assert main(["benchmark", "--dry-run", "--out", str(tmp_path / "c"), "--set", "model.action_expert.nope=1"]) == 2
    assert "unknown key 'nope'" in capsys.readouterr().err
    assert not (tmp_path / "c").exists()


def dry_run_steps(out, capsys, *argv: str) -> dict[str, str]:
    """``collabvla benchmark --dry-run --out OUT ARGV``'s printed steps: {step name: its command line}."""
    from collabvla.cli import main

    assert main(["benchmark", "--dry-run", "--out", str(out), *argv]) == 0
    printed = capsys.readouterr().out
    return {ln.split("]")[0].lstrip("["): ln for ln in printed.splitlines() if ln.startswith("[")}


def test_a_gripper_camera_is_recorded_by_every_collection_and_read_from_stage_1_on(tmp_path, capsys):
    """``--wrist-camera``: every demo collection records it, stage 1 builds its reader (stage 2 inherits it through
    ``--init``), stage 0 does not read it; without it (the default) nothing names it."""
    lines = dry_run_steps(tmp_path / "b", capsys, "--task", "put_carrot_on_plate", "--miss-demos", "2",
                          "--wrist-camera")
    for step in ("collect_mix", "collect_ambiguous", "collect_miss"):
        assert "--wrist-camera" in lines[step]
    assert "--set model.action_expert.wrist_camera=true" in lines["stage1"]
    assert "wrist_camera" not in lines["stage0"] + lines["stage2"]
    default = "".join(dry_run_steps(tmp_path / "b", capsys, "--task", "put_carrot_on_plate").values())
    assert "wrist-camera" not in default and "wrist_camera" not in default


def test_a_wrist_option_of_set_is_checked_against_the_wrist_camera(tmp_path, capsys):
    """``--set model.action_expert.wrist_pool=2`` needs the wrist camera: with ``--wrist-camera`` it reaches stage 1
    after the camera's own setting; without it the benchmark refuses it before anything runs (exit 2, by name)."""
    from collabvla.cli import main

    pool = "model.action_expert.wrist_pool=2"
    lines = dry_run_steps(tmp_path / "b", capsys, "--task", "put_carrot_on_plate", "--wrist-camera", "--set", pool)
    assert "--set model.action_expert.wrist_camera=true --set " + pool in lines["stage1"]
    assert main(["benchmark", "--dry-run", "--out", str(tmp_path / "c"), "--task", "put_carrot_on_plate",
                 "--set", pool]) == 2
    assert "wrist_pool" in capsys.readouterr().err
    assert not (tmp_path / "c").exists()


def test_random_start_poses_reach_the_mix_and_ambiguous_collections_only(tmp_path, capsys):
    """``--random-start REACH LIFT``: the mix and ambiguous demos start from a random pose (``collect
    --random-start``); the missed-grasp demos keep the rest pose (collect refuses both at once); a zero offset is
    refused before anything runs; without it (the default) nothing names it."""
    from collabvla.cli import main

    lines = dry_run_steps(tmp_path / "b", capsys, "--task", "put_carrot_on_plate", "--miss-demos", "2",
                          "--wrist-camera", "--random-start", "0.08", "0.06")
    for step in ("collect_mix", "collect_ambiguous"):
        assert "--wrist-camera --random-start 0.08 0.06 --episodes" in lines[step]
    assert "random-start" not in lines["collect_miss"] + lines["stage0"] + lines["stage1"] + lines["stage2"]
    default = "".join(dry_run_steps(tmp_path / "b", capsys, "--task", "put_carrot_on_plate").values())
    assert "random-start" not in default
    assert main(["benchmark", "--dry-run", "--out", str(tmp_path / "c"), "--random-start", "0", "0"]) == 2
    assert "not both 0" in capsys.readouterr().err
    assert not (tmp_path / "c").exists()


def test_missed_grasp_demos_are_collected_for_the_pick_and_place_families_and_train_stages_1_and_2(tmp_path, capsys):
    """``--miss-demos N``: one more collection (the families whose expert can miss, never the drawer), read by
    stages 1 and 2 and not by stage 0; without it (the default) no such step runs."""
    def dry_run(*argv: str) -> dict[str, str]:
        return dry_run_steps(tmp_path / "b", capsys, *argv)

    lines = dry_run("--task", "open_close_drawer", "put_carrot_on_plate", "--miss-demos", "5")
    miss = lines["collect_miss"]
    assert "--task put_carrot_on_plate --variant mix --fault miss --fault-fraction 1 --episodes 5" in miss
    assert f"--seed {MISS_SEED}" in miss and str(tmp_path / "b" / "data" / "miss") in miss
    folder = str(tmp_path / "b" / "data" / "miss")  # one robot: the dataset is the folder itself
    assert folder in lines["stage1"] and folder in lines["stage2"] and "data/miss" not in lines["stage0"]
    assert "collect_miss" not in dry_run("--task", "open_close_drawer", "put_carrot_on_plate")
    assert "collect_miss" not in dry_run("--task", "open_close_drawer", "--miss-demos", "5")  # no family can miss


def test_scene_frames_are_rendered_for_the_pick_and_place_families_and_read_by_stage_1_only(tmp_path, capsys):
    """``--scene-frames N``: one ``collabvla scene-frames`` step (never the drawer) before stage 0, whose file
    stage 1 reads as ``data.keypoint_scenes``; without it (the default) no such step runs."""
    def dry_run(*argv: str) -> dict[str, str]:
        return dry_run_steps(tmp_path / "b", capsys, *argv)

    lines = dry_run("--task", "open_close_drawer", "put_carrot_on_plate", "--scene-frames", "7", "--seed", "3")
    path = tmp_path / "b" / "data" / "scenes.npz"
    step = lines["scene_frames"]
    assert f"scene-frames --task put_carrot_on_plate --scenes 7 --seed {SCENE_SEED + 3}" in step and str(path) in step
    assert f"--set data.keypoint_scenes={path} --set data.keypoint_scene_frames=8" in lines["stage1"]
    assert "scenes.npz" not in lines["stage0"] + lines["stage2"]
    assert list(lines).index("scene_frames") < list(lines).index("stage0")
    assert "scene_frames" not in dry_run("--task", "open_close_drawer", "put_carrot_on_plate")
    assert "scene_frames" not in dry_run("--task", "open_close_drawer", "--scene-frames", "7")  # no item to label


def test_a_finished_step_is_skipped_and_a_changed_one_runs_again(tmp_path, capsys):
    marker = tmp_path / "ran.txt"
    cmd = [sys.executable, "-c", f"open({str(marker)!r}, 'a').write('x')"]
    steps = Steps(tmp_path, "benchmark")
    steps.run("one", cmd)
    steps.run("one", cmd + ["--resume"])  # how to continue is not part of what the step is
    assert marker.read_text() == "x"
    assert "done already, skipped" in capsys.readouterr().out
    steps.run("one", cmd[:2] + [f"open({str(marker)!r}, 'a').write('y')"])
    assert marker.read_text() == "xy"
    failing = [sys.executable, "-c", "raise SystemExit(3)"]
    with pytest.raises(SystemExit, match="failed"):
        steps.run("two", failing)
    assert not steps.done("two", failing)  # a failed step is never recorded as done


def test_a_finished_training_whose_command_changed_trains_afresh_beside_the_old_run(tmp_path, capsys):
    from collabvla.steps import train_command

    out = tmp_path / "stage1"
    ran: list[list[str]] = []
    steps = Steps(tmp_path, "benchmark", runner=lambda cmd: ran.append(list(cmd)) or 0)
    steps.run("stage1", train_command(["collabvla"], 1, out, 4200, "2", 0, [], "constant"))
    (out / "checkpoints" / "step-004200").mkdir(parents=True)  # what the finished run left
    steps.run("stage1", train_command(["collabvla"], 1, out, 4200, "2", 0, [], "constant"))  # unchanged: skipped
    assert len(ran) == 1
    resized = train_command(["collabvla"], 1, out, 7800, "2", 0, [], "constant")
    assert "--resume" in resized  # the folder holds checkpoints: train_command would resume the old run
    steps.run("stage1", resized)
    assert ran[-1] == [a for a in resized if a != "--resume"] and "7800" in ran[-1]
    assert (tmp_path / "stage1.replaced-1" / "checkpoints" / "step-004200").is_dir() and not out.exists()
    assert "its command changed since it finished" in capsys.readouterr().out
    # the old record goes with the old folder, so a re-sized run interrupted mid-way resumes next time
    old = stable_command(train_command(["collabvla"], 1, out, 4200, "2", 0, [], "constant"))
    (tmp_path / "steps" / "stage1.json").write_text(json.dumps({"cmd": old}))
    (out / "checkpoints" / "step-004200").mkdir(parents=True)
    with pytest.raises(SystemExit, match="failed"):
        Steps(tmp_path, "benchmark", runner=lambda cmd: 1).run("stage1", resized)  # moved aside, then interrupted
    assert not (tmp_path / "steps" / "stage1.json").exists() and (tmp_path / "stage1.replaced-2").is_dir()
    (out / "checkpoints" / "step-000200").mkdir(parents=True, exist_ok=True)
    steps.run("stage1", train_command(["collabvla"], 1, out, 7800, "2", 0, [], "constant"))
    assert "--resume" in ran[-1] and not (tmp_path / "stage1.replaced-3").exists()
    # an interrupted run (no record of a finish) still resumes
    (out / "checkpoints" / "step-000200").mkdir(parents=True, exist_ok=True)
    steps.run("other", train_command(["collabvla"], 1, out, 7800, "2", 0, [], "constant"))
    assert "--resume" in ran[-1]


def test_stable_commands_ignore_resume_threads_and_progress_bars():
    a = ["/x/python", "-m", "collabvla.cli", "train", "--threads", "2", "--steps", "5"]
    b = ["/y/python", "-m", "collabvla.cli", "train", "--threads", "1", "--steps", "5", "--resume"]
    assert stable_command(a) == stable_command(b)
    # progress bars are not the work
    assert stable_command(a + ["--no-progress"]) == stable_command(a + ["--quiet"]) == stable_command(a)
    assert stable_command(["python", "eval", "--tasks", "x"]) == stable_command(["/y/python", "eval", "--task", "x"])
    assert stable_command(a) != stable_command(a[:-1] + ["6"])


def test_a_step_recorded_before_a_flag_rename_is_still_done(tmp_path):
    steps = Steps(tmp_path, "benchmark")
    old = ["python", "-m", "collabvla.cli", "eval", "--tasks", "stack_block", "--human", "scripted"]
    (tmp_path / "steps" / "eval.json").write_text(json.dumps({"cmd": old + ["--no-progress"], "seconds": 1.0}))
    assert steps.done("eval", ["/x/python", *old[1:4], "--task", *old[5:]])
    assert not steps.done("eval", ["/x/python", *old[1:4], "--task", "pick_item", *old[6:]])


def test_merged_results_keep_table2_tasks_from_mix_and_every_variant(tmp_path):
    def write(variant, sr):
        d = tmp_path / variant
        d.mkdir()
        tasks = {"move_near": {"sr": sr, "len": sr / 100, "time_s": 1.0, "dream": None, "episodes": 2}}
        (d / "results.json").write_text(json.dumps({"model": "m", "tasks": tasks, "variants": {}, "episode_logs": []}))
        return d

    runs = {"basic": write("basic", 100.0), "mix": write("mix", 50.0), "ambiguous": write("ambiguous", 0.0)}
    merged = merged_results("collabvla", runs)
    assert merged["model"] == "collabvla" and merged["tasks"]["move_near"]["sr"] == 50.0
    assert {v: merged["by_variant"][v]["move_near"]["sr"] for v in runs} == {"basic": 100.0, "mix": 50.0,
                                                                              "ambiguous": 0.0}
    assert "episode_logs" not in merged


@pytest.mark.slow
def test_benchmark_smallest_budget_runs_end_to_end_and_resumes(tmp_path):
    out = tmp_path / "bench"
    cmd = [sys.executable, "-m", "collabvla.cli", "benchmark", "--minutes", "0.5", "--task", "open_close_drawer",
           "put_carrot_on_plate", "--demos", "3", "--episodes", "1", "--out", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=3600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    for model in ("collabvla", "no_ask"):
        results = json.loads((out / model / "results.json").read_text())
        assert set(results["tasks"]) == {"open_close_drawer", "put_carrot_on_plate"}
        assert "ambiguous" in results["by_variant"]
    assert (out / "report" / "table2.md").is_file() and (out / "stage0" / "backbone" / "config.json").is_file()
    assert "lift of asking" in proc.stdout
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=3600)
    assert again.returncode == 0, again.stderr[-3000:]
    names = [p.stem for p in (out / "steps").glob("*.json")]
    assert all(f"[{n}] done already, skipped" in again.stdout for n in names) and len(names) >= 9
