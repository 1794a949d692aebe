"""``collabvla train``: both stages end to end on a LeRobot dataset, resume, and one-line errors (exit 2)."""

from __future__ import annotations

import json

import pytest
import torch

from collabvla import CollabVLA
from collabvla.cli import main


def _error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--stage", "3"], "invalid choice: 3"),
        (["--stage", "1", "--data", "d"], "the following arguments are required: --out"),
        (["--stage", "1", "--data", "d", "--out", "o", "--steps", "0"], "--steps: expected a positive integer"),
        (["--stage", "1", "--data", "d", "--out", "o", "--batch-size", "x"], "--batch-size: expected a positive"),
        (["--stage", "1", "--data", "d", "--out", "o", "--ablation", "no_such"], "--ablation: invalid choice"),
        (["--stage", "1", "--data", "d", "--out", "o", "--mixed-precision", "fp8"], "--mixed-precision: invalid"),
        (["--stage", "1", "--data", "d", "--out", "o", "--minutes", "-1"], "--minutes: expected a positive number"),
    ],
)
def test_bad_flags_are_one_line_and_exit_2(capsys, argv, message):
    with pytest.raises(SystemExit) as exc:
        main(["train", *argv])
    assert exc.value.code == 2
    assert message in _error_line(capsys)


def test_bad_input_is_one_line_and_exit_2(capsys, tmp_path, scene_data):
    base = ["train", "--data", str(scene_data), "--out", str(tmp_path / "o")]
    assert main([*base, "--stage", "1"]) == 2
    assert "--steps or --minutes" in _error_line(capsys)
    assert main([*base, "--stage", "2", "--steps", "1"]) == 2
    assert "starts from a stage-1 checkpoint: pass --init" in _error_line(capsys)
    assert main([*base, "--stage", "1", "--steps", "1", "--data", str(tmp_path / "missing")]) == 2
    assert "dataset folder does not exist" in _error_line(capsys)
    assert main([*base, "--stage", "1", "--steps", "1", "--preset", "nope"]) == 2
    assert "unknown preset 'nope'" in _error_line(capsys)
    assert main([*base, "--stage", "1", "--steps", "4", "--set", "train.action_warmup_steps=2"]) == 2
    assert "set data.action_frames > 0" in _error_line(capsys)
    assert main([*base, "--stage", "1", "--steps", "4", "--set", "model.loss.keypoints=1"]) == 2
    assert "data.action_frames > 0" in _error_line(capsys)
    assert main([*base, "--stage", "1", "--steps", "4", "--set", "model.loss.wrist_keypoints=1"]) == 2
    assert "set action_expert.wrist_camera=true" in _error_line(capsys)


def test_two_stages_end_to_end(capsys, tmp_path, scene_data, config_file):
    common = ["--data", str(scene_data), "--batch-size", "4", "--quiet", "--warmup-steps", "1"]
    s1 = tmp_path / "s1"
    assert main(["train", "--stage", "1", "--out", str(s1), "--config", str(config_file), "--steps", "2", *common]) == 0
    model = CollabVLA.from_pretrained(s1 / "model")
    assert (model.config.proprio_dim, model.config.action_dim) == (4, 4)  # from the data, not the config file
    assert model.stage == 1 and set(model.norm_stats) == {"action", "proprio"}
    # --resume with a larger --steps continues the same run
    assert main(["train", "--stage", "1", "--out", str(s1), "--steps", "3", "--resume", *common]) == 0
    assert "resumed from" in capsys.readouterr().out
    assert [json.loads(r)["step"] for r in (s1 / "metrics.jsonl").read_text().splitlines()] == [1, 2, 3]
    # another config than the checkpoint's is refused, naming the difference
    s2 = tmp_path / "s2"
    argv2 = ["train", "--stage", "2", "--out", str(s2), "--init", str(s1 / "model"), "--steps", "1", *common]
    assert main([*argv2, "--ablation", "no_film"]) == 2
    assert "action_expert.use_film: expected False, found True" in _error_line(capsys)
    assert main(argv2) == 0
    stage2 = CollabVLA.from_pretrained(s2 / "model", expect_config=model.config)
    assert stage2.stage == 2 and stage2.norm_stats == model.norm_stats


def test_no_tuning_stops_after_stage1(capsys, tmp_path, scene_data, config_file):
    s1 = tmp_path / "s1"
    argv = ["train", "--stage", "1", "--out", str(s1), "--config", str(config_file), "--ablation", "no_tuning"]
    assert main([*argv, "--data", str(scene_data), "--steps", "1", "--batch-size", "4", "--quiet"]) == 0
    assert CollabVLA.from_pretrained(s1 / "model").config.ablation == "no_tuning"
    argv2 = ["train", "--stage", "2", "--out", str(tmp_path / "s2"), "--init", str(s1 / "model")]
    assert main([*argv2, "--data", str(scene_data), "--steps", "1"]) == 2
    assert "'no_tuning' ablation has no stage 2" in _error_line(capsys)


def test_dtype_flag_trains_in_bfloat16_and_stage_2_casts_a_float32_init(tmp_path, scene_data, config_file):
    common = ["--data", str(scene_data), "--batch-size", "2", "--quiet", "--warmup-steps", "1", "--steps", "1"]
    s1 = tmp_path / "s1"
    assert main(["train", "--stage", "1", "--out", str(s1), "--config", str(config_file), *common]) == 0
    s2 = tmp_path / "s2"
    argv = ["train", "--stage", "2", "--out", str(s2), "--init", str(s1 / "model"), "--dtype", "bfloat16", *common]
    assert main(argv) == 0
    model = CollabVLA.from_pretrained(s2 / "model")
    assert model.config.dtype == "bfloat16" and model.dtype == torch.bfloat16
    assert model.ask_head.net[1].weight.dtype == torch.float32
    assert json.loads((s2 / "run_config.json").read_text())["model"]["dtype"] == "bfloat16"


def test_baselines_train_as_their_rows(capsys, tmp_path, scene_data, config_file):
    from collabvla.data.mixture import stage_dataset

    common = ["--data", str(scene_data), "--batch-size", "2", "--quiet", "--warmup-steps", "1", "--steps", "1"]
    pi0 = tmp_path / "pi0"
    assert main(["train", "--stage", "1", "--out", str(pi0), "--config", str(config_file), "--baseline", "pi0",
                 *common]) == 0
    model = CollabVLA.from_pretrained(pi0 / "model")
    assert model.config.baseline == "pi0" and model.config.action_head == "flow"
    assert all(s.reflection == "" for s in stage_dataset(model.config, [scene_data], 1))  # nothing to reflect
    argv2 = ["train", "--stage", "2", "--out", str(tmp_path / "pi0-s2"), "--init", str(pi0 / "model"), *common]
    assert main(argv2) == 2 and "'pi0' baseline has no stage 2" in _error_line(capsys)
    collab = tmp_path / "collab"
    assert main(["train", "--stage", "1", "--out", str(collab), "--config", str(config_file), "--baseline",
                 "pi0_collab", *common]) == 0
    assert main(["train", "--stage", "2", "--out", str(tmp_path / "collab-s2"), "--init", str(collab / "model"),
                 *common]) == 0
    assert CollabVLA.from_pretrained(tmp_path / "collab-s2" / "model").config.baseline == "pi0_collab"
    openvla = tmp_path / "openvla"
    assert main(["train", "--stage", "1", "--out", str(openvla), "--config", str(config_file), "--baseline", "openvla",
                 *common]) == 0
    model = CollabVLA.from_pretrained(openvla / "model")
    assert model.config.action_head == "tokens" and len(model.norm_stats["action_bins"]) == model.config.action_dim
