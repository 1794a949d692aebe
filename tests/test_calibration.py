"""Calibrated asking: the split-conformal threshold, its coverage on synthetic scores, the binomial check."""

from __future__ import annotations

import json

import numpy as np
import pytest

from collabvla.calibration import (
    AskCalibration,
    TooFewCasesError,
    calibrate_and_verify,
    calibrate_ask_threshold,
    clopper_pearson,
    conformal_rank,
    measure_coverage,
    min_calibration_cases,
    render_calibration_table,
    resolve_ask_threshold,
)
from collabvla.errors import ConfigError


def _simulated_coverage(rng, draw, n: int, epsilon: float, trials: int) -> np.ndarray:
    """Per trial: calibrate on n fresh needing scores, then whether one new exchangeable needing case is asked.

    Vectorised (the k-th smallest of each row); the first trials also go through ``calibrate_ask_threshold``.
    """
    scores = draw(rng, (trials, n + 1))
    thresholds = np.sort(scores[:, :n], axis=1)[:, conformal_rank(n, epsilon) - 1]
    for t in range(20):
        assert calibrate_ask_threshold(scores[t, :n], epsilon).threshold == thresholds[t]
    return scores[:, n] >= thresholds


@pytest.mark.parametrize("epsilon", [0.05, 0.1, 0.2])
@pytest.mark.parametrize("a, b, n", [(2.0, 5.0, 40), (5.0, 1.5, 99)])
def test_coverage_over_many_splits_is_at_least_one_minus_epsilon_and_not_much_more(epsilon, a, b, n):
    rng = np.random.default_rng([int(1000 * epsilon), n])
    trials = 20000
    asked = _simulated_coverage(rng, lambda r, m: r.beta(a, b, m), n, epsilon, trials)
    k = conformal_rank(n, epsilon)
    exact = 1 - k / (n + 1)  # continuous scores: the coverage is exactly this
    assert 1 - epsilon <= exact < 1 - epsilon + 1 / (n + 1)
    slack = 4 * np.sqrt(exact * (1 - exact) / trials)  # Monte Carlo error, 4 sd
    assert asked.mean() >= 1 - epsilon - slack
    assert asked.mean() < 1 - epsilon + 1 / (n + 1) + slack
    assert abs(asked.mean() - exact) < slack


def test_ties_only_raise_coverage():
    """Scores on a coarse grid (many ties): the coverage is still at least 1 - ε."""
    rng = np.random.default_rng(3)
    asked = _simulated_coverage(rng, lambda r, m: r.integers(0, 5, m) / 4, 30, 0.2, 20000)
    assert asked.mean() >= 0.8 - 4 * np.sqrt(0.16 / 20000)


def test_miss_rate_on_a_big_heldout_set_matches_the_promise_over_random_splits():
    """The command's way: split one pool, calibrate on one part, measure misses on the other; averaged over seeds."""
    rng = np.random.default_rng(7)
    scores = rng.beta(3, 2, 600)
    labels = np.ones(600, dtype=bool)
    misses = [
        calibrate_and_verify(scores, labels, [0.1], heldout_fraction=0.5, seed=s).rows[0].check.misses.rate
        for s in range(100)
    ]
    assert np.mean(misses) <= 0.1 + 0.008  # 100 splits: Monte Carlo sd about 0.002


def test_threshold_is_the_kth_smallest_score():
    scores = np.arange(1, 20) / 20  # n = 19
    cal = calibrate_ask_threshold(scores, 0.1)
    assert cal.rank == 2 and cal.threshold == pytest.approx(0.1) and cal.n == 19
    assert cal.coverage_lower == pytest.approx(1 - 2 / 20) and cal.coverage_upper == pytest.approx(0.9 + 1 / 20)
    assert calibrate_ask_threshold(scores[::-1], 0.1).threshold == cal.threshold  # order does not matter


def test_too_few_cases_raise_naming_how_many_epsilon_needs():
    assert min_calibration_cases(0.1) == 9 and min_calibration_cases(0.05) == 19 and min_calibration_cases(0.3) == 3
    calibrate_ask_threshold(np.linspace(0, 1, 9), 0.1)  # exactly enough
    with pytest.raises(TooFewCasesError, match="at least 9"):
        calibrate_ask_threshold(np.linspace(0, 1, 8), 0.1)
    with pytest.raises(ConfigError, match="at least 19"):
        calibrate_ask_threshold([], 0.05)


@pytest.mark.parametrize("epsilon", [0.0, 1.0, -0.1, 1.5, float("nan"), "0.1", True])
def test_epsilon_outside_the_unit_interval_is_refused(epsilon):
    with pytest.raises(ConfigError, match="epsilon"):
        calibrate_ask_threshold(np.linspace(0, 1, 50), epsilon)


def test_non_finite_scores_are_refused():
    with pytest.raises(ConfigError, match="finite"):
        calibrate_ask_threshold([0.1, float("nan"), 0.5] * 10, 0.1)


def test_clopper_pearson_matches_scipy_and_its_edges():
    from scipy.stats import binomtest

    for k, n in [(0, 10), (3, 10), (10, 10), (7, 123), (1, 1)]:
        ci = binomtest(k, n).proportion_ci(confidence_level=0.95, method="exact")
        assert clopper_pearson(k, n) == pytest.approx((ci.low, ci.high), abs=1e-9)
    assert clopper_pearson(0, 5)[0] == 0.0 and clopper_pearson(5, 5)[1] == 1.0
    with pytest.raises(ValueError):
        clopper_pearson(3, 0)


def test_clopper_pearson_covers_the_truth_at_least_95_percent():
    rng = np.random.default_rng(1)
    p, n = 0.1, 60
    hits = rng.binomial(n, p, 4000)
    intervals = {int(h): clopper_pearson(int(h), n) for h in np.unique(hits)}
    covered = np.mean([intervals[h][0] <= p <= intervals[h][1] for h in hits.tolist()])
    assert covered >= 0.95 - 0.01


def test_measure_coverage_counts_misses_and_false_asks():
    check = measure_coverage(0.5, 0.1, needing=[0.2, 0.5, 0.9, 0.7], not_needing=[0.1, 0.6, 0.4])
    assert (check.misses.count, check.misses.cases, check.misses.rate) == (1, 4, 0.25)  # 0.5 itself is asked
    assert (check.false_asks.count, check.false_asks.cases) == (1, 3)
    assert check.ok  # 1 of 4 is no evidence against 10%
    many = measure_coverage(0.5, 0.1, needing=[0.2] * 30 + [0.9] * 30)
    assert not many.ok and many.false_asks.rate is None
    assert json.loads(json.dumps(check.to_dict()))["ok"] is True


def test_calibrate_and_verify_splits_the_needing_cases_and_reports_each_epsilon():
    rng = np.random.default_rng(0)
    scores = np.concatenate([rng.beta(5, 2, 200), rng.beta(2, 5, 150)])
    labels = np.array([True] * 200 + [False] * 150)
    run = calibrate_and_verify(scores, labels, [0.05, 0.1, 0.2], heldout_fraction=0.5, seed=4)
    assert (run.needing, run.not_needing, run.calibration_cases, run.heldout_cases) == (200, 150, 100, 100)
    assert [r.calibration.epsilon for r in run.rows] == [0.05, 0.1, 0.2]
    thresholds = [r.calibration.threshold for r in run.rows]
    assert thresholds == sorted(thresholds)  # a looser ε asks less
    assert all(r.check.false_asks.cases == 150 for r in run.rows)
    same = calibrate_and_verify(scores, labels, [0.05, 0.1, 0.2], heldout_fraction=0.5, seed=4)
    assert same.to_dict() == run.to_dict()  # seeded
    table = render_calibration_table(run)
    assert table.count("\n") == 4 and "0.05" in table
    json.dumps(run.to_dict())
    alone = calibrate_and_verify(scores, labels, [0.1], heldout_fraction=0.0)
    assert alone.rows[0].check is None and alone.rows[0].calibration.n == 200
    with pytest.raises(ConfigError, match="too few"):
        calibrate_and_verify(scores[:30], labels[:30], [0.05], heldout_fraction=0.5)


def test_the_calibration_round_trips_through_json_and_checks_itself():
    cal = calibrate_ask_threshold(np.linspace(0.01, 0.99, 50), 0.1, source="unit test")
    again = AskCalibration.from_dict(json.loads(json.dumps(cal.to_dict())))
    assert again == cal and "P(ask) >=" in cal.to_dict()["guarantee"]
    bad = cal.to_dict() | {"rank": cal.rank + 1}
    with pytest.raises(ConfigError, match="rank"):
        AskCalibration.from_dict(bad)
    with pytest.raises(ConfigError, match="unknown keys"):
        AskCalibration.from_dict(cal.to_dict() | {"colour": "red"})


def test_an_explicit_threshold_wins_then_the_calibrated_then_the_config():
    cal = calibrate_ask_threshold(np.linspace(0.01, 0.99, 50), 0.1)
    assert resolve_ask_threshold(0.5, cal, 0.3) == (0.3, "explicit")
    assert resolve_ask_threshold(0.5, cal) == (cal.threshold, "calibrated")
    assert resolve_ask_threshold(0.5, None) == (0.5, "config")
