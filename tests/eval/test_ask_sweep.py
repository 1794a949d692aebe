"""The asking trade-off: ``collabvla eval --ask-thresholds`` plays the same episodes per threshold, and
``collabvla report --ask-sweep`` tabulates and plots them with the default (calibrated) point marked."""

from __future__ import annotations

import json

import pytest
import torch

from collabvla import CollabVLA, CollabVLAConfig
from collabvla.cli import main
from collabvla.eval import ask_sweep
from collabvla.eval.metrics import EpisodeLog


def _log(variant: str, success: bool, asks: int, candidates: int | None = None, seed: int = 0) -> EpisodeLog:
    return EpisodeLog(
        task="open_close_drawer",
        variant=variant,
        seed=seed,
        success=success,
        subgoal_fraction=float(success),
        wall_time_s=1.0,
        num_asks=asks,
        num_candidates=candidates,
    )


def test_a_point_pools_and_splits_by_variant():
    logs = [_log("ambiguous", True, 2, candidates=2), _log("ambiguous", False, 0, candidates=2)]
    logs.append(_log("basic", False, 1))
    point = ask_sweep.sweep_point(0.5, logs)
    pooled, amb, basic = point["groups"]["all"], point["groups"]["ambiguous"], point["groups"]["basic"]
    assert pooled["episodes"] == 3 and pooled["sr"] == pytest.approx(100 / 3) and pooled["asks_per_episode"] == 1.0
    assert pooled["unambiguous_episodes"] == 1 and pooled["asks_per_unambiguous_episode"] == 1.0
    assert amb["sr"] == 50.0 and amb["asks_per_episode"] == 1.0 and amb["asks_per_unambiguous_episode"] is None
    assert basic["asks_per_episode"] == 1.0 and point["folder"] == "threshold_0.5"


def test_the_default_threshold_is_always_a_point():
    assert ask_sweep.sweep_thresholds([0.9, 0.1, 0.9], default=0.5) == [0.1, 0.5, 0.9]
    points = {t: [_log("basic", True, int(t < 0.5))] for t in (0.1, 0.5)}
    sweep = ask_sweep.build_sweep("m", points, {"value": 0.5, "source": "calibrated"}, {})
    assert [p["default"] for p in sweep["points"]] == [False, True]
    with pytest.raises(ValueError, match="default threshold"):
        ask_sweep.build_sweep("m", points, {"value": 0.7, "source": "config"}, {})


def test_report_refuses_a_folder_without_a_sweep(tmp_path):
    with pytest.raises(FileNotFoundError, match="ask-thresholds"):
        ask_sweep.load_sweep(tmp_path)
    (tmp_path / ask_sweep.SWEEP_FILE).write_text('{"points": []}')
    with pytest.raises(ValueError, match="not an ask sweep"):
        ask_sweep.load_sweep(tmp_path)


def test_eval_refuses_both_threshold_flags(tmp_path, capsys):
    argv = ["eval", "--checkpoint", str(tmp_path), "--out", str(tmp_path / "o"), "--ask-threshold", "0.5",
            "--ask-thresholds", "0.1,0.9"]
    assert main(argv) == 2
    assert "give one of them" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["eval", "--checkpoint", str(tmp_path), "--out", "o", "--ask-thresholds", "0.1,,2"])


def test_sweep_end_to_end_moves_asking_on_the_same_episodes(tmp_path, capsys):
    """Threshold 0 asks at every step, threshold 1 never (p < 1 for a random head); same seeds at each."""
    torch.manual_seed(0)
    config = CollabVLAConfig.preset("tiny", proprio_dim=12, max_reflection_tokens=2)
    checkpoint = CollabVLA(config).save_pretrained(tmp_path / "ckpt")
    out = tmp_path / "sweep"
    argv = ["eval", "--checkpoint", str(checkpoint), "--task", "open_close_drawer", "--variant", "basic",
            "--episodes", "2", "--max-steps", "8", "--out", str(out), "--ask-thresholds", "0,1", "--quiet"]
    assert main(argv) == 0
    sweep = json.loads((out / ask_sweep.SWEEP_FILE).read_text())
    by_t = {p["threshold"]: p for p in sweep["points"]}
    assert set(by_t) == {0.0, 1.0, config.ask_threshold}
    assert by_t[config.ask_threshold]["default"] and sweep["default"]["source"] == "config"
    assert by_t[0.0]["groups"]["basic"]["asks_per_episode"] > 0
    assert by_t[1.0]["groups"]["basic"]["asks_per_episode"] == 0
    seeds = {}
    for t, point in by_t.items():
        results = json.loads((out / point["folder"] / "results.json").read_text())
        assert results["ask_threshold"] == {"value": t, "source": "explicit"}
        seeds[t] = sorted(e["seed"] for e in results["episode_logs"])
        assert all(0 < e["max_ask_probability"] < 1 for e in results["episode_logs"])  # recorded per episode
        assert len((out / point["folder"] / "episodes.jsonl").read_text().splitlines()) == 2
    assert len({tuple(s) for s in seeds.values()}) == 1
    capsys.readouterr()
    assert main(["report", "--ask-sweep", str(out), "--out", str(tmp_path / "report")]) == 0
    printed = capsys.readouterr().out
    assert f"| basic | {config.ask_threshold:.6g} * |" in printed
    assert (tmp_path / "report" / "ask_tradeoff.png").stat().st_size > 0
    assert (tmp_path / "report" / "ask_tradeoff.md").read_text().count("| basic |") == 3
