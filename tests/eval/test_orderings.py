"""95% intervals (Wilson, bootstrap over episodes) and the ordering rule, on hand-made numbers and episodes."""

from __future__ import annotations

import pytest

from collabvla.eval.intervals import bootstrap_time_dream, row_numbers, wilson_interval
from collabvla.eval.metrics import EpisodeLog, results_from_episodes
from collabvla.eval.orderings import UNDECIDED, Claim, combine, compare, evaluate, row_stats


def test_wilson_interval_matches_the_formula_and_stays_in_range():
    low, high = wilson_interval(5, 10)
    assert low == pytest.approx(23.66, abs=0.01) and high == pytest.approx(76.34, abs=0.01)
    assert wilson_interval(0, 20)[0] == 0.0 and wilson_interval(0, 20)[1] == pytest.approx(16.11, abs=0.01)
    assert wilson_interval(20, 20)[1] == 100.0 and wilson_interval(20, 20)[0] == pytest.approx(83.89, abs=0.01)
    for bad in ((3, 2), (-1, 4), (1, 0)):
        with pytest.raises(ValueError, match="wilson_interval"):
            wilson_interval(*bad)


def _n(value: float, low: float, high: float) -> dict[str, float]:
    return {"value": value, "low": low, "high": high}


def test_a_pair_holds_only_when_the_intervals_do_not_overlap():
    assert compare(_n(80, 70, 90), _n(40, 30, 50), "sr") is True  # higher SR is better
    assert compare(_n(40, 30, 50), _n(80, 70, 90), "sr") is False
    assert compare(_n(60, 45, 75), _n(50, 35, 65), "sr") == UNDECIDED
    assert compare(_n(10, 8, 12), _n(50, 40, 60), "time") is True  # lower Time and Dream are better
    assert compare(_n(2.0, 1.5, 2.5), _n(1.0, 0.5, 1.2), "dream") is False
    assert compare(None, _n(1, 0, 2), "time") == UNDECIDED  # no number: nothing to decide
    assert compare(_n(50, 40, 60), _n(40, 30, 40), "sr") == UNDECIDED  # touching bounds overlap


def test_a_claim_over_several_rows_combines_its_pairs():
    assert combine([True, True]) is True
    assert combine([True, UNDECIDED]) == UNDECIDED
    assert combine([UNDECIDED, False, True]) is False
    assert combine([]) == UNDECIDED
    stats = {"a": {"time": _n(5, 5, 6)}, "b": {"time": _n(50, 40, 60)}, "c": {"time": _n(7, 4, 9)}}
    verdict = evaluate(Claim("a fastest", "time", "a", ("b", "c")), stats)
    assert verdict["holds"] == UNDECIDED
    assert [p["holds"] for p in verdict["pairs"]] == [True, UNDECIDED]
    with pytest.raises(ValueError, match="no such row"):
        evaluate(Claim("a fastest", "time", "a", ("z",)), stats)
    with pytest.raises(ValueError, match="metric"):
        Claim("x", "len", "a", ("b",))


def _logs(task: str, outcomes: list[tuple[bool, float, int]]) -> list[EpisodeLog]:
    return [EpisodeLog(task, "mix", i, ok, 1.0 if ok else 0.0, t, num_asks=asks)
            for i, (ok, t, asks) in enumerate(outcomes)]


def test_bootstrap_is_seeded_and_brackets_time_and_dream():
    fast = {"t": _logs("t", [(True, 1.0 + 0.1 * i, i % 3) for i in range(10)])}
    slow = {"t": _logs("t", [(True, 9.0 + 0.1 * i, 2) for i in range(10)])}
    logs, asks = {"fast": fast, "slow": slow}, {"fast": True, "slow": False}
    a = bootstrap_time_dream(logs, asks, replicates=200, seed=3)
    assert a == bootstrap_time_dream(logs, asks, replicates=200, seed=3)
    assert a != bootstrap_time_dream(logs, asks, replicates=200, seed=4)
    points = row_numbers(logs, asks)
    assert points["fast"]["time"] == 5 and points["slow"]["time"] == 95  # normalised across the two rows
    assert a["fast"]["time"] == (5.0, 5.0) and a["slow"]["time"] == (95.0, 95.0)  # never overlapping here
    low, high = a["fast"]["dream"]
    assert points["fast"]["dream"] == pytest.approx(0.9) and low <= points["fast"]["dream"] <= high and low < high
    assert points["slow"]["dream"] is None and a["slow"]["dream"] is None  # a row that does not ask: no Dream


def test_row_stats_pool_sr_over_tasks_with_its_wilson_interval():
    logs = _logs("pick_item", [(True, 2.0, 1)] * 3 + [(False, 5.0, 0)]) + _logs("move_near", [(False, 5.0, 0)] * 4)
    results = {"r": results_from_episodes("r", logs, collaborative=True)}
    stats = row_stats(results, replicates=50, seed=0)["r"]
    assert stats["asks"] is True and (stats["successes"], stats["episodes"]) == (3, 8)
    assert stats["sr"]["value"] == pytest.approx(37.5)
    assert (stats["sr"]["low"], stats["sr"]["high"]) == pytest.approx(wilson_interval(3, 8))
    assert stats["dream"]["value"] == 1.0 and stats["time"]["value"] == 5  # one row: Time scores 5
    with pytest.raises(ValueError, match="episode_logs"):
        row_stats({"r": {**results["r"], "episode_logs": []}})
