"""Calibrated asking: a split-conformal threshold for the ask head (KnowNo, Ren et al., CoRL 2023).

The ask head gives every case a score ``s = p(ask)``, and the policy asks when ``s >= threshold``. A user names a
miss level ε; from ``n`` held-out *calibration* cases that need help (ground-truth ask label 1) split conformal
prediction (Vovk, Gammerman & Shafer 2005; Angelopoulos & Bates, "A Gentle Introduction to Conformal
Prediction", 2023) chooses the threshold so that, for a new case that needs help and is exchangeable with them,

    P(s_new >= threshold) >= 1 - k / (n + 1) >= 1 - ε,      k = floor(ε (n + 1)),

where the probability is over the calibration cases and the new case together (marginal coverage). The
threshold is the k-th smallest calibration score. With continuous (tie-free) scores the coverage is exactly
``1 - k / (n + 1)``, which lies in ``[1 - ε, 1 - ε + 1 / (n + 1))``; ties only raise it. ``k = 0`` (fewer than
``1/ε - 1`` calibration cases) leaves no finite threshold with the guarantee, and ``calibrate_ask_threshold``
refuses. The guarantee says nothing about the cases that do not need help: their false-ask rate is the cost, and
``measure_coverage`` reports it beside the miss rate. What it does not promise (per episode, per family, under
shift): docs/runtime.md, "Calibrated asking".

In this module: ``calibrate_ask_threshold`` (the conformal quantile) -> ``AskCalibration``;
``clopper_pearson`` (the exact binomial interval) and ``measure_coverage`` (miss and false-ask rates on held-out
cases) -> ``CoverageCheck``; ``calibrate_and_verify`` (split the needing cases, calibrate on one part for each ε,
check on the other) and ``render_calibration_table``; ``save_ask_calibration`` / ``load_ask_calibration`` (the
``ask_calibration.json`` file of a checkpoint folder, bound to its weights by their SHA-256) and
``resolve_ask_threshold`` (an explicit threshold, else the calibrated one, else the config's). Light: numpy only
(scipy is imported when an interval is computed).
"""

from __future__ import annotations

import hashlib
import json
import math
import numbers
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields, replace
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from collabvla.errors import CheckpointError, ConfigError
from collabvla.io import atomic_write_json

CALIBRATION_FILE = "ask_calibration.json"
CALIBRATION_VERSION = 1
CONFIDENCE = 0.95  # of the Clopper-Pearson intervals the verification prints


class TooFewCasesError(ConfigError):
    """Fewer calibration cases that need help than ε needs for a finite threshold (n < 1/ε - 1)."""


# ---------------------------------------------------------------------------------------------- the calibration
@dataclass(frozen=True)
class AskCalibration:
    """A calibrated ask threshold and the finite-sample guarantee it carries (see the module docstring).

    ``rank`` is k, the calibration score the threshold is (the k-th smallest of ``n``); ``coverage_lower`` =
    1 - k/(n+1) >= 1 - ε is the promised share of needing cases that get a question; ``coverage_upper`` =
    1 - ε + 1/(n+1) bounds it from above when the scores have no ties. ``source`` says what was calibrated on;
    ``weights_sha256`` binds the calibration to the checkpoint weights it was measured with.
    """

    threshold: float
    epsilon: float
    n: int
    rank: int
    coverage_lower: float
    coverage_upper: float
    source: str = ""
    weights_sha256: str | None = None

    def __post_init__(self) -> None:
        check_epsilon(self.epsilon)
        if not math.isfinite(self.threshold):
            raise ConfigError(f"ask calibration: threshold must be finite, got {self.threshold}")
        if not 1 <= self.rank <= self.n:
            raise ConfigError(f"ask calibration: rank must be in 1..n={self.n}, got {self.rank}")
        if self.rank != conformal_rank(self.n, self.epsilon):
            raise ConfigError(
                f"ask calibration: rank {self.rank} is not floor(ε (n + 1)) = {conformal_rank(self.n, self.epsilon)} "
                f"for ε={self.epsilon}, n={self.n}"
            )
        expected = (1.0 - self.rank / (self.n + 1), 1.0 - self.epsilon + 1.0 / (self.n + 1))
        if not np.allclose((self.coverage_lower, self.coverage_upper), expected, rtol=0.0, atol=1e-12):
            raise ConfigError(
                f"ask calibration: coverage bounds {(self.coverage_lower, self.coverage_upper)} are not "
                f"(1 - k/(n+1), 1 - ε + 1/(n+1)) = {expected}"
            )

    @property
    def guarantee(self) -> str:
        """The finite-sample statement, in words."""
        return (
            f"on a new case that needs help, exchangeable with the {self.n} calibration cases, "
            f"P(ask) >= 1 - {self.rank}/{self.n + 1} = {self.coverage_lower:.4f} >= 1 - ε = {1 - self.epsilon:.4f} "
            f"(marginal over calibration and new case; < {self.coverage_upper:.4f} when scores have no ties)"
        )

    def to_dict(self) -> dict[str, Any]:
        return {"version": CALIBRATION_VERSION, **asdict(self), "guarantee": self.guarantee}

    @classmethod
    def from_dict(cls, data: Any) -> AskCalibration:
        """Rebuild from ``to_dict`` (``version`` and the derived ``guarantee`` are checked and dropped)."""
        if not isinstance(data, dict):
            raise ConfigError(f"ask calibration: expected an object, got {type(data).__name__}")
        data = dict(data)
        version = data.pop("version", CALIBRATION_VERSION)
        if version != CALIBRATION_VERSION:
            raise ConfigError(f"ask calibration: version {version!r} is not {CALIBRATION_VERSION}")
        data.pop("guarantee", None)
        known = {f.name for f in fields(cls)}
        if set(data) - known or {"threshold", "epsilon", "n", "rank"} - set(data):
            raise ConfigError(
                f"ask calibration: unknown keys {sorted(set(data) - known)}, "
                f"missing {sorted({'threshold', 'epsilon', 'n', 'rank'} - set(data))}"
            )
        try:
            return cls(**data)
        except TypeError as exc:
            raise ConfigError(f"ask calibration: {exc}") from None


def check_epsilon(epsilon: float) -> float:
    """``epsilon`` if it is a miss level in (0, 1), else a ``ConfigError``."""
    if isinstance(epsilon, bool) or not isinstance(epsilon, numbers.Real) or not 0.0 < epsilon < 1.0:
        raise ConfigError(f"epsilon: expected a miss level in (0, 1), got {epsilon!r}")
    return float(epsilon)


def conformal_rank(n: int, epsilon: float) -> int:
    """k = floor(ε (n + 1)), computed exactly for ε as written in decimal (0.1 is 1/10, not 0.1000000000000000055)."""
    return math.floor(Fraction(repr(float(epsilon))) * (n + 1))


def min_calibration_cases(epsilon: float) -> int:
    """The fewest needing cases for which ε has a finite threshold: the smallest n with floor(ε (n + 1)) >= 1."""
    return math.ceil(1 / Fraction(repr(check_epsilon(epsilon)))) - 1


def _scores(scores: Sequence[float] | np.ndarray, name: str) -> np.ndarray:
    values = np.asarray(scores, dtype=np.float64)
    if values.ndim != 1:
        raise ConfigError(f"{name}: expected a 1-D sequence of scores, got shape {values.shape}")
    if not np.all(np.isfinite(values)):
        raise ConfigError(f"{name}: scores must be finite")
    return values


def calibrate_ask_threshold(
    scores: Sequence[float] | np.ndarray, epsilon: float, *, source: str = ""
) -> AskCalibration:
    """The split-conformal ask threshold for miss level ``epsilon`` from ``scores`` of needing calibration cases.

    With the n scores sorted, the threshold is the k-th smallest, k = floor(ε (n + 1)). Asking when
    ``score >= threshold`` then misses a new exchangeable needing case with probability k/(n+1) <= ε for
    continuous scores (at most that with ties): coverage in [1 - ε, 1 - ε + 1/(n+1)). Raises ``ConfigError``
    when k = 0, i.e. n < 1/ε - 1, naming how many cases ε needs (``TooFewCasesError``).
    """
    epsilon = check_epsilon(epsilon)
    values = np.sort(_scores(scores, "calibration scores"))
    n = int(values.size)
    k = conformal_rank(n, epsilon)
    if k == 0:
        raise TooFewCasesError(
            f"epsilon={epsilon}: {n} calibration cases that need help are too few for a finite threshold; "
            f"split conformal needs n >= 1/ε - 1, i.e. at least {min_calibration_cases(epsilon)}"
        )
    return AskCalibration(
        threshold=float(values[k - 1]),
        epsilon=epsilon,
        n=n,
        rank=k,
        coverage_lower=1.0 - k / (n + 1),
        coverage_upper=1.0 - epsilon + 1.0 / (n + 1),
        source=source,
    )


# ---------------------------------------------------------------------------------------------- verification
def clopper_pearson(successes: int, trials: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """The exact (Clopper-Pearson) two-sided binomial interval for ``successes`` of ``trials``.

    lower = Beta quantile α/2 of Beta(x, n - x + 1) (0 when x = 0), upper = quantile 1 - α/2 of Beta(x + 1, n - x)
    (1 when x = n), α = 1 - ``confidence``; it covers the true rate with probability >= ``confidence``.
    """
    from scipy.stats import beta

    if trials < 1 or not 0 <= successes <= trials:
        raise ValueError(
            f"clopper_pearson: expected 0 <= successes <= trials and trials >= 1, got {successes}/{trials}"
        )
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"clopper_pearson: confidence must be in (0, 1), got {confidence}")
    alpha = 1.0 - confidence
    lower = 0.0 if successes == 0 else float(beta.ppf(alpha / 2, successes, trials - successes + 1))
    upper = 1.0 if successes == trials else float(beta.ppf(1 - alpha / 2, successes + 1, trials - successes))
    return lower, upper


@dataclass(frozen=True)
class RateCheck:
    """A measured rate: ``count`` of ``cases``, the rate and its Clopper-Pearson interval (None: no cases)."""

    cases: int
    count: int
    rate: float | None
    interval: tuple[float, float] | None

    @classmethod
    def of(cls, hits: np.ndarray, confidence: float) -> RateCheck:
        cases, count = int(hits.size), int(np.count_nonzero(hits))
        if cases == 0:
            return cls(0, 0, None, None)
        return cls(cases, count, count / cases, clopper_pearson(count, cases, confidence))


@dataclass(frozen=True)
class CoverageCheck:
    """A threshold measured on held-out cases: misses among the needing cases, false asks among the others.

    ``ok``: ε is at or above the lower end of the miss rate's interval, i.e. the measured miss rate is <= ε within
    its binomial interval (no evidence at ``confidence`` that the promise is broken).
    """

    epsilon: float
    threshold: float
    confidence: float
    misses: RateCheck
    false_asks: RateCheck

    @property
    def ok(self) -> bool:
        return self.misses.interval is not None and self.misses.interval[0] <= self.epsilon

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "ok": self.ok}


def measure_coverage(
    threshold: float,
    epsilon: float,
    needing: Sequence[float] | np.ndarray,
    not_needing: Sequence[float] | np.ndarray = (),
    confidence: float = CONFIDENCE,
) -> CoverageCheck:
    """Miss rate (needing cases scored below ``threshold``) and false-ask rate (other cases at or above it)."""
    need = _scores(needing, "held-out needing scores")
    if need.size == 0:
        raise ConfigError("held-out needing scores: at least one case that needs help is required")
    other = _scores(not_needing, "not-needing scores")
    return CoverageCheck(
        epsilon=check_epsilon(epsilon),
        threshold=float(threshold),
        confidence=confidence,
        misses=RateCheck.of(need < threshold, confidence),
        false_asks=RateCheck.of(other >= threshold, confidence),
    )


@dataclass(frozen=True)
class CalibrationRow:
    """One ε: the calibration from the calibration part and its check on the held-out part (None: none held out)."""

    calibration: AskCalibration
    check: CoverageCheck | None

    def to_dict(self) -> dict[str, Any]:
        return {
            "calibration": self.calibration.to_dict(),
            "check": None if self.check is None else self.check.to_dict(),
        }


@dataclass(frozen=True)
class CalibrationRun:
    """``calibrate_and_verify``'s result: the split's sizes and one row per ε."""

    needing: int
    not_needing: int
    calibration_cases: int
    heldout_cases: int
    heldout_fraction: float
    seed: int
    rows: tuple[CalibrationRow, ...]

    def row(self, epsilon: float) -> CalibrationRow:
        for r in self.rows:
            if r.calibration.epsilon == epsilon:
                return r
        raise ConfigError(f"epsilon={epsilon}: not one of the calibrated {[r.calibration.epsilon for r in self.rows]}")

    def to_dict(self) -> dict[str, Any]:
        return {
            **{f.name: getattr(self, f.name) for f in fields(self) if f.name != "rows"},
            "rows": [r.to_dict() for r in self.rows],
        }


def split_needing(n: int, heldout_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices 0..n-1 split at random (seeded) into calibration and held-out parts (round(f n) held out)."""
    if not 0.0 <= heldout_fraction < 1.0:
        raise ConfigError(f"heldout_fraction: expected a number in [0, 1), got {heldout_fraction}")
    order = np.random.default_rng(seed).permutation(n)
    heldout = int(round(heldout_fraction * n))
    return np.sort(order[heldout:]), np.sort(order[:heldout])


def calibrate_and_verify(
    scores: Sequence[float] | np.ndarray,
    labels: Sequence[bool] | np.ndarray,
    epsilons: Sequence[float],
    *,
    heldout_fraction: float = 0.5,
    seed: int = 0,
    source: str = "",
    confidence: float = CONFIDENCE,
) -> CalibrationRun:
    """Split the needing cases (label true) once, calibrate each ε on one part and check it on the other.

    The cases that need no help never set a threshold, so all of them measure the false-ask rate. With
    ``heldout_fraction = 0`` every needing case calibrates and nothing is checked (``check`` is None).
    """
    values = _scores(scores, "scores")
    need = np.asarray(labels, dtype=bool)
    if need.shape != values.shape:
        raise ConfigError(f"labels: expected one per score ({values.size}), got shape {need.shape}")
    if not epsilons:
        raise ConfigError("epsilons: expected at least one miss level")
    needing, others = values[need], values[~need]
    cal_idx, held_idx = split_needing(needing.size, heldout_fraction, seed)
    if heldout_fraction > 0 and held_idx.size == 0:
        raise ConfigError(
            f"heldout_fraction={heldout_fraction}: none of the {needing.size} needing cases is held out to check on"
        )
    rows = []
    for epsilon in epsilons:
        calibration = calibrate_ask_threshold(needing[cal_idx], epsilon, source=source)
        check = None
        if held_idx.size:
            check = measure_coverage(calibration.threshold, epsilon, needing[held_idx], others, confidence)
        rows.append(CalibrationRow(calibration, check))
    return CalibrationRun(
        needing=int(needing.size),
        not_needing=int(others.size),
        calibration_cases=int(cal_idx.size),
        heldout_cases=int(held_idx.size),
        heldout_fraction=float(heldout_fraction),
        seed=int(seed),
        rows=tuple(rows),
    )


def _rate(r: RateCheck) -> str:
    if r.rate is None or r.interval is None:
        return "-"
    return f"{r.rate:.3f} [{r.interval[0]:.3f}, {r.interval[1]:.3f}] ({r.count}/{r.cases})"


def render_calibration_table(run: CalibrationRun) -> str:
    """A markdown table: ε, n_cal, threshold, promised coverage, held-out miss rate and its interval, ok, false asks."""
    checks = [r.check for r in run.rows if r.check is not None]
    level = f"{100 * (checks[0].confidence if checks else CONFIDENCE):.0f}% CP"
    lines = [
        f"| ε | n_cal | threshold | promised coverage | held-out miss rate [{level}] | ok | false-ask rate [{level}] |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in run.rows:
        cal, check = row.calibration, row.check
        miss = _rate(check.misses) if check else "-"
        ok = ("yes" if check.ok else "NO") if check else "-"
        false = _rate(check.false_asks) if check else "-"
        promised = f">= {cal.coverage_lower:.3f}"
        lines.append(f"| {cal.epsilon:g} | {cal.n} | {cal.threshold:.4f} | {promised} | {miss} | {ok} | {false} |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------- the checkpoint file
def file_sha256(path: str | Path) -> str:
    digest = hashlib.sha256()
    with Path(path).open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def save_ask_calibration(folder: str | Path, calibration: AskCalibration, weights_file: str | Path) -> Path:
    """Write ``calibration`` as ``folder/ask_calibration.json``, stamped with the SHA-256 of ``weights_file``.

    ``save_pretrained`` never writes this file (a model saved again may carry new weights): calibrate each
    checkpoint folder once its weights are final.
    """
    weights = Path(weights_file)
    if not weights.is_file():
        raise CheckpointError(f"checkpoint {str(folder)!r}: missing {weights.name}")
    stamped = replace(calibration, weights_sha256=file_sha256(weights))
    return atomic_write_json(Path(folder) / CALIBRATION_FILE, stamped.to_dict(), indent=2, end="\n")


def load_ask_calibration(folder: str | Path, weights_file: str | Path) -> AskCalibration | None:
    """The calibration stored in ``folder`` (None when it has none).

    Raises ``CheckpointError`` when the file is unreadable or was made for other weights than ``weights_file``
    (its SHA-256 differs): a threshold calibrated on one model promises nothing for another.
    """
    path = Path(folder) / CALIBRATION_FILE
    if not path.is_file():
        return None
    try:
        calibration = AskCalibration.from_dict(json.loads(path.read_text()))
    except (OSError, json.JSONDecodeError, ValueError) as exc:
        raise CheckpointError(f"checkpoint {str(folder)!r}: unreadable {CALIBRATION_FILE}: {exc}") from None
    if calibration.weights_sha256 is not None and calibration.weights_sha256 != file_sha256(weights_file):
        raise CheckpointError(
            f"checkpoint {str(folder)!r}: {CALIBRATION_FILE} was calibrated on other weights than "
            f"{Path(weights_file).name} (SHA-256 differs); run `collabvla calibrate` again or delete the file"
        )
    return calibration


def resolve_ask_threshold(
    config_threshold: float, calibration: AskCalibration | None, override: float | None = None
) -> tuple[float, str]:
    """The threshold the policy asks at and where it comes from: ``override`` ("explicit"), else the calibrated
    one ("calibrated"), else the model config's ``ask_threshold`` ("config")."""
    if override is not None:
        return float(override), "explicit"
    if calibration is not None:
        return calibration.threshold, "calibrated"
    return float(config_threshold), "config"


def may_ask(use_ask: bool, ask_head_trained: bool | None, threshold_given: bool) -> bool:
    """Whether a policy asks at all: the config's question triggering (``use_ask``), except with an ask head its
    checkpoint says is untrained (``ask_head_trained`` False: stages 0-1, since L_ask belongs to stage 2), unless
    a threshold is given explicitly."""
    return use_ask and (ask_head_trained is not False or threshold_given)


__all__ = [
    "CALIBRATION_FILE",
    "AskCalibration",
    "CalibrationRow",
    "CalibrationRun",
    "CoverageCheck",
    "RateCheck",
    "TooFewCasesError",
    "calibrate_and_verify",
    "calibrate_ask_threshold",
    "check_epsilon",
    "clopper_pearson",
    "conformal_rank",
    "file_sha256",
    "load_ask_calibration",
    "may_ask",
    "measure_coverage",
    "min_calibration_cases",
    "render_calibration_table",
    "resolve_ask_threshold",
    "save_ask_calibration",
]
