"""SR, LEN, Time normalisation and Dream (Table 2) against hand-computed values."""

from __future__ import annotations

import json
import math

import pytest

from collabvla.eval.metrics import (
    EpisodeLog,
    dream,
    mean_len,
    mean_time,
    normalize_time,
    results_from_episodes,
    success_rate,
)


def log(task="pick_item", variant="basic", seed=0, success=True, frac=1.0, wall=10.0, **kw) -> EpisodeLog:
    return EpisodeLog(task, variant, seed, success, frac, wall, **kw)


# ---- normalize_time --------------------------------------------------------------------------------------


def test_normalize_time_four_models_two_tasks_by_hand():
    # pick_item: [10, 12, 20, 40] -> p5 = 10 + 0.15*2 = 10.3, p95 = 20 + 0.85*20 = 37
    #   10 -> clip 10.3 -> 5;  12 -> 5 + 90*1.7/26.7 + .5 = 11.23 -> 11;
    #   20 -> 5 + 90*9.7/26.7 + .5 = 38.2 -> 38;  40 -> clip 37 -> 95
    # move_near: [30, 30, 30, 60] -> p5 = 30, p95 = 30 + 0.85*30 = 55.5;  30 -> 5;  60 -> 95
    raw = {
        "m1": {"pick_item": 10.0, "move_near": 30.0},
        "m2": {"pick_item": 12.0, "move_near": 30.0},
        "m3": {"pick_item": 20.0, "move_near": 30.0},
        "m4": {"pick_item": 40.0, "move_near": 60.0},
    }
    out = normalize_time(raw)
    assert {m: (out[m]["pick_item"], out[m]["move_near"]) for m in raw} == {
        "m1": (5, 5),
        "m2": (11, 5),
        "m3": (38, 5),
        "m4": (95, 95),
    }
    assert [out[m]["mean"] for m in raw] == [5.0, 8.0, 21.5, 95.0]
    assert all(isinstance(out[m]["pick_item"], int) for m in raw)


def test_normalize_time_rounds_half_up():
    # 21 models: times 0, 1, 2.5, 3, ..., 20 -> p5 = sorted[1] = 1, p95 = sorted[19] = 19;
    # 2.5 -> 5 + 90*1.5/18 + 0.5 = 13.0 -> 13 (Python's round(12.5) would give 12)
    times = [0.0, 1.0, 2.5] + [float(i) for i in range(3, 21)]
    raw = {f"m{i}": {"stack_item": t} for i, t in enumerate(times)}
    out = normalize_time(raw)
    assert out["m2"]["stack_item"] == 13
    assert out["m0"]["stack_item"] == 5 and out["m1"]["stack_item"] == 5
    assert out["m10"]["stack_item"] == 5 + 5 * 9  # t = 10 -> 5 + 90*9/18 = 50
    assert out["m20"]["stack_item"] == 95


def test_normalize_time_one_model_scores_5():
    out = normalize_time({"only": {"pick_item": 12.3, "stack_block": 40.0}})
    assert out == {"only": {"pick_item": 5, "stack_block": 5, "mean": 5.0}}


def test_normalize_time_p95_equals_p5():
    out = normalize_time({"a": {"move_near": 7.0}, "b": {"move_near": 7.0}, "c": {"move_near": 7.0}})
    assert [out[m]["move_near"] for m in "abc"] == [5, 5, 5]


def test_normalize_time_no_successes_and_missing_task():
    raw = {
        "a": {"pick_item": 10.0, "move_near": 10.0},
        "b": {"pick_item": 30.0, "move_near": None},  # no successful episode on move_near
        "c": {"pick_item": float("nan")},  # NaN also means "no successes"; move_near not evaluated at all
        "d": {"pick_item": None, "move_near": None},  # never succeeded
    }
    out = normalize_time(raw)
    # pick_item percentiles over a and b only: p5 = 11, p95 = 29
    assert out["a"]["pick_item"] == 5 and out["b"]["pick_item"] == 95
    assert out["c"]["pick_item"] is None and out["d"]["pick_item"] is None
    # move_near: only a has a time -> p95 == p5 -> 5; b, c, d have none
    assert out["a"]["move_near"] == 5
    assert out["b"]["move_near"] is None and out["c"]["move_near"] is None
    assert out["a"]["mean"] == 5.0 and out["b"]["mean"] == 95.0
    assert out["c"]["mean"] is None and out["d"]["mean"] is None


@pytest.mark.parametrize("bad", [-1.0, float("inf"), "fast"])
def test_normalize_time_rejects_bad_times(bad):
    with pytest.raises(ValueError, match=r"raw\['a'\]\['pick_item'\]"):
        normalize_time({"a": {"pick_item": bad}})


def test_normalize_time_rejects_empty():
    with pytest.raises(ValueError, match="empty"):
        normalize_time({})


# ---- SR, LEN, Time, Dream on hand-made logs --------------------------------------------------------------


def test_sr_len_time_dream_collaborative():
    logs = [
        log(success=True, frac=1.0, wall=10.0, num_asks=1),
        log(success=True, frac=1.0, wall=20.0, num_asks=3),
        log(success=False, frac=0.5, wall=99.0, num_asks=5),
        log(success=False, frac=0.0, wall=1.0, num_asks=0, error="RuntimeError: physics exploded"),
    ]
    assert success_rate(logs) == 50.0
    assert mean_len(logs) == pytest.approx((1 + 1 + 0.5 + 0) / 4)
    assert mean_time(logs) == 15.0  # successful episodes only
    assert dream(logs, collaborative=True) == 2.0  # (1 + 3) / 2, failures left out


def test_dream_non_collaborative_counts_reasoning_generations():
    logs = [
        log(num_asks=0, num_reasoning_generations=4),
        log(num_asks=0, num_reasoning_generations=8),
        log(success=False, frac=0.2, num_reasoning_generations=30),
    ]
    assert dream(logs, collaborative=False) == 6.0
    no_traces = [log(num_reasoning_generations=None), log(num_reasoning_generations=None)]
    assert dream(no_traces, collaborative=False) is None  # the paper's "-"


def test_no_successes_gives_none_time_and_dream():
    logs = [log(success=False, frac=0.25, num_asks=2), log(success=False, frac=0.75)]
    assert success_rate(logs) == 0.0
    assert mean_len(logs) == 0.5
    assert mean_time(logs) is None
    assert dream(logs, collaborative=True) is None


def test_metrics_reject_empty_logs():
    with pytest.raises(ValueError, match="at least one"):
        success_rate([])


# ---- EpisodeLog ------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"frac": 1.5}, "subgoal_fraction"),
        ({"wall": -1.0}, "wall_time_s"),
        ({"num_asks": -1}, "num_asks"),
        ({"num_reasoning_generations": 1.5}, "num_reasoning_generations"),
        ({"success": True, "error": "boom"}, "success"),
        ({"task": ""}, "task"),
        ({"faults_injected": -1}, "faults_injected"),
        ({"num_asks": 1, "asks_after_faults": 2}, "asks_after_faults"),
    ],
)
def test_episode_log_rejects_bad_fields(kwargs, field):
    with pytest.raises(ValueError, match=field):
        log(**kwargs)


def test_episode_log_round_trips_through_dict():
    original = log(reflections=["the drawer is closed"], questions=["which cup?"], replies=["the red one"])
    assert EpisodeLog.from_dict(original.to_dict()) == original
    with pytest.raises(ValueError, match="unknown field"):
        EpisodeLog.from_dict({**original.to_dict(), "colour": "red"})


# ---- results_from_episodes -------------------------------------------------------------------------------


def test_results_from_episodes_schema_and_values():
    logs = [
        log("stack_block", "ambiguous", 0, True, 1.0, 30.0, num_asks=1),
        log("stack_block", "ambiguous", 1, False, 0.5, 50.0, num_asks=0),
        log("pick_item", "long_horizon", 2, True, 1.0, 10.0, num_asks=2),
        log("pick_item", "ambiguous", 3, False, 0.0, 5.0, error="ValueError: bad obs"),
    ]
    res = results_from_episodes("collabvla", logs, collaborative=True)
    assert res["model"] == "collabvla"
    assert list(res["tasks"]) == ["pick_item", "stack_block"]  # Table 2 order, not input order
    assert res["tasks"]["pick_item"] == {
        "sr": 50.0,
        "len": 0.5,
        "time_s": 10.0,
        "dream": 2.0,
        "episodes": 2,
        "successes": 1,
        "errors": 1,
    }
    assert res["tasks"]["stack_block"]["sr"] == 50.0 and res["tasks"]["stack_block"]["len"] == 0.75
    assert res["variants"]["ambiguous"] == {"sr": pytest.approx(100 / 3), "len": 0.5, "episodes": 3}
    assert res["variants"]["long_horizon"]["sr"] == 100.0
    assert res["overall"]["sr"] == 50.0 and res["overall"]["dream"] == 1.5 and res["overall"]["errors"] == 1
    assert len(res["episode_logs"]) == 4 and res["episode_logs"][3]["error"] == "ValueError: bad obs"
    json.dumps(res, allow_nan=False)  # strict JSON: no NaN anywhere


def test_results_from_episodes_task_without_successes_is_null():
    res = results_from_episodes("no_ask", [log(success=False, frac=0.3)], collaborative=True)
    task = res["tasks"]["pick_item"]
    assert task["time_s"] is None and task["dream"] is None and math.isclose(task["len"], 0.3)


def test_fault_episodes_report_sr_and_asks_after_the_drops():
    from collabvla.eval.metrics import fault_summary

    drop2 = dict(variant="basic", fault="drop2")
    logs = [
        log("put_carrot_on_plate", seed=0, success=True, num_asks=3, faults_injected=2, asks_after_faults=2, **drop2),
        log(
            "put_carrot_on_plate",
            seed=1,
            success=False,
            frac=0.0,
            num_asks=1,
            faults_injected=2,
            asks_after_faults=0,
            **drop2,
        ),
        # carried only once: not tested on the repeated failure
        log("put_carrot_on_plate", seed=2, success=False, frac=0.0, num_asks=0, faults_injected=1, **drop2),
    ]
    faults = results_from_episodes("collabvla", logs, collaborative=True)["faults"]
    assert faults == {
        "fault": "drop2",
        "episodes": 3,
        "injected": 5,
        "sr": pytest.approx(100 / 3),
        "faulted": {"episodes": 2, "sr": 50.0, "asks": 2.0, "asks_after": 1.0, "asked_after": 50.0},
    }
    assert "faults" not in results_from_episodes("collabvla", [log()], collaborative=True)
    from collabvla.eval.report import render_faults_markdown

    table = render_faults_markdown([results_from_episodes("collabvla", logs, collaborative=True)])
    assert table.splitlines()[2] == "| collabvla | drop2 | 3 | 33.3 | 2 | 50.0 | 2.0 | 1.0 | 50.0 |"
    assert render_faults_markdown([results_from_episodes("collabvla", [log()], collaborative=True)]) == ""
    untested = fault_summary([logs[2]])
    assert untested["faulted"] == {"episodes": 0} and untested["injected"] == 1
    with pytest.raises(ValueError, match="one fault kind"):
        fault_summary([logs[0], log(fault="drop")])
