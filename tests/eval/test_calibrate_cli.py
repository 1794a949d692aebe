"""``collabvla calibrate`` on a tiny random checkpoint and the drawn scene dataset (no simulator)."""

from __future__ import annotations

import json

import pytest
import torch

from collabvla import CollabPolicy, CollabVLA
from collabvla.calibration import CALIBRATION_FILE
from collabvla.cli import main
from tests.data.scenes import scene_config, shared_scene_dataset


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return shared_scene_dataset(tmp_path_factory)


@pytest.fixture
def checkpoint(tmp_path):
    torch.manual_seed(0)
    return CollabVLA(scene_config(max_reflection_tokens=2)).save_pretrained(tmp_path / "ckpt")


def _calibrate(checkpoint, dataset, *extra: str) -> int:
    argv = ["calibrate", "--checkpoint", str(checkpoint), "--data", str(dataset), "--samples", "40", "--quiet"]
    try:
        return main(argv + list(extra))
    except SystemExit as exc:
        return int(exc.code)


def test_calibrate_checks_each_epsilon_and_stores_the_first(checkpoint, dataset, tmp_path, capsys):
    assert _calibrate(checkpoint, dataset, "--epsilon", "0.2", "--epsilon", "0.3", "--out", str(tmp_path / "o")) == 0
    out = tmp_path / "o" / "ask_calibration_report.json"
    printed = capsys.readouterr().out
    assert "| 0.2 |" in printed and "| 0.3 |" in printed and "guarantee:" in printed
    report = json.loads(out.read_text())
    assert report["samples"] == 40 and report["needing_help"]["samples"] + report["not_needing_help"]["samples"] == 40
    assert report["calibration_cases"] + report["heldout_cases"] == report["needing_help"]["samples"]
    first = report["rows"][0]
    assert first["calibration"]["epsilon"] == 0.2 and first["check"]["misses"]["cases"] == report["heldout_cases"]
    assert first["check"]["false_asks"]["cases"] == report["not_needing_help"]["samples"]
    assert report["stored"]["epsilon"] == 0.2 and len(report["stored"]["weights_sha256"]) == 64
    loaded = CollabVLA.from_pretrained(checkpoint)
    assert loaded.ask_calibration.threshold == first["calibration"]["threshold"]
    assert CollabPolicy(loaded).ask_threshold_source == "calibrated"


def test_store_names_the_epsilon_kept_or_none(checkpoint, dataset, capsys):
    assert _calibrate(checkpoint, dataset, "--epsilon", "0.2", "0.3", "--store", "0.3") == 0
    assert CollabVLA.from_pretrained(checkpoint).ask_calibration.epsilon == 0.3
    assert json.loads((checkpoint / "ask_calibration_report.json").read_text())["stored"]["epsilon"] == 0.3
    (checkpoint / CALIBRATION_FILE).unlink()
    assert _calibrate(checkpoint, dataset, "--epsilon", "0.2", "--store", "none", "--heldout-fraction", "0") == 0
    assert not (checkpoint / CALIBRATION_FILE).exists() and "stored: nothing" in capsys.readouterr().out


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--epsilon", "0"], "--epsilon: expected a number in (0, 1)"),
        (["--epsilon", "1.5"], "--epsilon: expected a number in (0, 1)"),
        (["--epsilon", "0.2", "--store", "0.1"], "--store 0.1: not one of --epsilon 0.2"),
        (["--epsilon", "0.2", "0.2"], "given twice"),
        (["--epsilon", "0.2", "--heldout-fraction", "1"], "--heldout-fraction: expected a number in [0, 1)"),
    ],
)
def test_bad_arguments_are_one_line_and_exit_2(checkpoint, dataset, capsys, extra, message):
    assert _calibrate(checkpoint, dataset, *extra) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err
    assert not (checkpoint / CALIBRATION_FILE).exists()


def test_a_folder_that_is_not_a_checkpoint_or_a_dataset_is_refused(tmp_path, dataset, checkpoint, capsys):
    assert _calibrate(tmp_path, dataset, "--epsilon", "0.1") == 2
    assert "not a model folder" in capsys.readouterr().err
    assert _calibrate(checkpoint, tmp_path, "--epsilon", "0.1") == 2
    assert "not a LeRobot dataset" in capsys.readouterr().err


def test_too_few_needing_samples_for_epsilon_say_how_many_it_needs(checkpoint, dataset, capsys):
    assert _calibrate(checkpoint, dataset, "--epsilon", "0.01") == 2
    err = capsys.readouterr().err
    assert "too few" in err and "at least 99" in err and "--samples" in err and len(err.strip().splitlines()) == 1
    assert not (checkpoint / CALIBRATION_FILE).exists()


def test_a_no_ask_model_is_refused(tmp_path, dataset, capsys):
    torch.manual_seed(0)
    ckpt = CollabVLA(scene_config(max_reflection_tokens=2).with_ablation("no_ask")).save_pretrained(tmp_path / "na")
    assert _calibrate(ckpt, dataset, "--epsilon", "0.2") == 2
    assert "never asks" in capsys.readouterr().err


def _rollout_log(variant: str, seed: int, max_ask: float, error: str | None = None):
    from collabvla.eval.metrics import EpisodeLog

    return EpisodeLog(task="open_close_drawer", variant=variant, seed=seed, success=False, subgoal_fraction=0.0,
                      wall_time_s=1.0, num_candidates=2 if variant == "ambiguous" else None,
                      max_ask_probability=max_ask, error=error)


@pytest.fixture
def fake_rollouts(monkeypatch):
    """``evaluate`` replaced by episodes whose highest p(ask) is known: ambiguous ones score 0.6-0.99, basic 0-0.39."""
    from collabvla.eval import runner

    played = []

    def evaluate(checkpoint, config, out_dir, progress=True):
        played.append(config)
        scores = {"ambiguous": (0.6, 0.99), "basic": (0.0, 0.39)}[config.variant]
        logs = [_rollout_log(config.variant, config.base_seed + i, float(s))
                for i, s in enumerate(torch.linspace(*scores, config.episodes).tolist())]
        return {"episode_logs": [lg.to_dict() for lg in logs]}

    monkeypatch.setattr(runner, "evaluate", evaluate)
    return played


def test_rollouts_score_each_episode_by_its_highest_ask_probability(checkpoint, fake_rollouts, tmp_path, capsys):
    argv = ["calibrate", "--checkpoint", str(checkpoint), "--rollouts", "open_close_drawer", "--episodes", "20",
            "--epsilon", "0.1", "--out", str(tmp_path / "o"), "--quiet"]
    assert main(argv) == 0
    assert [(c.variant, c.human, c.base_seed, c.episodes) for c in fake_rollouts] == [
        ("ambiguous", "none", 300_000, 20), ("basic", "none", 300_000, 20)]
    report = json.loads((tmp_path / "o" / "ask_calibration_report.json").read_text())
    assert report["unit"] == "episode" and report["needing_help"]["episodes"] == 20
    assert report["not_needing_help"]["episodes"] == 20
    row = report["rows"][0]
    assert 0.6 <= row["calibration"]["threshold"] <= 0.99  # set by the ambiguous episodes' scores
    assert row["check"]["false_asks"]["rate"] == 0.0  # every basic episode scores below it
    assert "per episode" in capsys.readouterr().out
    assert CollabVLA.from_pretrained(checkpoint).ask_calibration.threshold == row["calibration"]["threshold"]


def test_rollouts_and_data_are_one_or_the_other(checkpoint, dataset, capsys):
    base = ["calibrate", "--checkpoint", str(checkpoint), "--epsilon", "0.2"]
    assert main(base) == 2
    assert "give --data" in capsys.readouterr().err
    assert main([*base, "--data", str(dataset), "--rollouts", "open_close_drawer"]) == 2
    assert "not both" in capsys.readouterr().err
    assert main([*base, "--data", str(dataset), "--episodes", "5"]) == 2
    assert "--episodes does not apply to --data" in capsys.readouterr().err
    assert main([*base, "--rollouts", "open_close_drawer", "--samples", "5"]) == 2
    assert "--samples does not apply to --rollouts" in capsys.readouterr().err


def test_a_crashed_rollout_is_refused_not_scored(checkpoint, monkeypatch, capsys):
    from collabvla.eval import runner

    def evaluate(checkpoint, config, out_dir, progress=True):
        logs = [_rollout_log(config.variant, 0, 0.5), _rollout_log(config.variant, 1, 0.0, error="RuntimeError: x")]
        return {"episode_logs": [lg.to_dict() for lg in logs]}

    monkeypatch.setattr(runner, "evaluate", evaluate)
    argv = ["calibrate", "--checkpoint", str(checkpoint), "--rollouts", "open_close_drawer", "--epsilon", "0.5"]
    assert main(argv) == 2
    assert "calibration episodes crashed" in capsys.readouterr().err
