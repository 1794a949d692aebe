"""What the ``collabvla`` commands share: one spelling, one meaning and one validator per argument.

The convention (the table in docs/architecture.md, "The `collabvla` command"):

* ``--task NAME [NAME ...]``: task families from ``collabvla.sim.names.TASKS``, or ``all``; a command that
  plays one family (``run``, ``quickstart``) takes exactly one.
* ``--variant``: one of ``collabvla.sim.variants.VARIANT_CHOICES``; ``--human``: one of
  ``collabvla.policy.human.HUMANS`` (the same list for ``eval`` and ``run``); ``--ablation``: one of
  ``collabvla.config.ABLATIONS``.
* ``--quiet``: no progress bars; ``--video``: save an mp4 per episode (off unless given).
* ``--fault``: the kind of injected fault, one of ``collabvla.sim.names.FAULTS``.
* Counts are validated while parsing (``positive_int`` and friends), so a bad value is argparse's one line.

A usage error is one line on stderr and exit code 2 (``ArgumentParser.error``, ``usage_error``). Importing this
module is light: the modules that hold the names are imported only when a parser is built.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

ALL = "all"


class ArgumentParser(argparse.ArgumentParser):
    """argparse, but a usage error is one line on stderr and exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise SystemExit(usage_error(self.prog, message))


def usage_error(prog: str, message: str) -> int:
    """Write ``prog``'s one-line usage error on stderr and return the exit code, 2."""
    sys.stderr.write(f"{prog}: error: {message} (see --help)\n")
    return 2


# ---- validators (``type=`` of add_argument): a bad value is argparse's one-line error --------------------------


def _number(text: str, kind: type, expected: str) -> Any:
    try:
        return kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None


def positive_int(text: str) -> int:
    value = _number(text, int, "a positive integer")
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def non_negative_int(text: str) -> int:
    value = _number(text, int, "a non-negative integer")
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}")
    return value


def positive_float(text: str) -> float:
    value = _number(text, float, "a positive number")
    if not 0 < value < math.inf:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def non_negative_float(text: str) -> float:
    value = _number(text, float, "a non-negative number")
    if not 0 <= value < math.inf:
        raise argparse.ArgumentTypeError(f"expected a non-negative number, got {text!r}")
    return value


def _in_interval(text: str, shown: str, low_open: bool, high_open: bool) -> float:
    """``text`` as a number in the interval ``shown`` ("[0, 1)" and the like) between 0 and 1."""
    value = _number(text, float, f"a number in {shown}")
    if not ((0 < value) if low_open else (0 <= value)) or not ((value < 1) if high_open else (value <= 1)):
        raise argparse.ArgumentTypeError(f"expected a number in {shown}, got {text!r}")
    return value


def fraction(text: str) -> float:
    """A share in [0, 1)."""
    return _in_interval(text, "[0, 1)", low_open=False, high_open=True)


def probability(text: str) -> float:
    """A probability in [0, 1] (an ask threshold)."""
    return _in_interval(text, "[0, 1]", low_open=False, high_open=False)


def probabilities(text: str) -> list[float]:
    """Comma-separated probabilities in [0, 1] (``collabvla eval --ask-thresholds``)."""
    items = [item.strip() for item in text.split(",")]
    if not all(items):
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers in [0, 1], got {text!r}")
    return [probability(item) for item in items]


def miss_level(text: str) -> float:
    """A miss level ε in (0, 1) (``collabvla calibrate --epsilon``)."""
    return _in_interval(text, "(0, 1)", low_open=True, high_open=True)


def int_range(low: int, high: int) -> Callable[[str], int]:
    """A validator for integers in ``low..high`` (both included)."""

    def check(text: str) -> int:
        value = _number(text, int, "an integer")
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"expected {low}..{high}, got {value}")
        return value

    return check


def port(text: str) -> int:
    value = _number(text, int, "an integer")
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"expected a port in 0..65535, got {value}")
    return value


# ---- a model folder ---------------------------------------------------------------------------------------------

# What ``CollabVLA.save_pretrained`` writes and ``from_pretrained`` needs (``collabvla.model.collabvla``'s
# CONFIG_FILE and WEIGHTS_FILE, spelt here so that checking a path stays light).
MODEL_FILES = ("config.json", "model.safetensors")


def model_folder_problem(flag: str, folder: str | Path) -> str | None:
    """The one-line usage error for a ``flag`` that names no saved model, or None when ``folder`` is one."""
    for name in MODEL_FILES:
        if not (Path(folder) / name).is_file():
            return f"{flag} {str(folder)!r}: not a model folder (missing {name})"
    return None


# ---- task families ---------------------------------------------------------------------------------------------


def check_tasks(names: Sequence[str], many: bool = True) -> tuple[str, ...]:
    """``names`` as task families (``all`` alone: every family); a ValueError names what is wrong."""
    from collabvla.sim.names import TASKS

    names = list(names)
    if not many and len(names) != 1:
        raise ValueError(f"takes one task, got {len(names)}")
    if names == [ALL]:
        if not many:
            raise ValueError(f"takes one task, not {ALL!r}; choose from {', '.join(TASKS)}")
        return TASKS
    if ALL in names:
        raise ValueError(f"{ALL!r} cannot be combined with task names")
    unknown = [n for n in names if n not in TASKS]
    if unknown:
        valid = ", ".join(TASKS) + (f" or {ALL}" if many else "")
        raise ValueError(f"unknown task {unknown[0]!r}; choose from {valid}")
    if len(set(names)) != len(names):
        raise ValueError("a task is named twice")
    return tuple(names)


class TaskAction(argparse.Action):
    """Stores ``--task``'s names checked: a tuple of families, or with ``many=False`` the one family's name."""

    def __init__(self, *args: Any, many: bool = True, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.many = many

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        try:
            tasks = check_tasks(values if self.many else [values], self.many)
        except ValueError as exc:
            raise argparse.ArgumentError(self, str(exc)) from None
        setattr(namespace, self.dest, tasks if self.many else tasks[0])


def add_task(
    parser: argparse.ArgumentParser,
    *,
    many: bool = True,
    default: Any = None,
    required: bool = False,
    help: str | None = None,
    flag: str = "--task",
) -> None:
    """``--task NAME [NAME ...]``: families (a tuple; ``all`` expands to every family), or with ``many=False``
    ``--task NAME``: exactly one (a str; a second name is an unrecognised argument). ``flag`` renames the option
    (``collabvla calibrate --rollouts``).

    ``default`` is stored as given (``add_task(p, default=TASKS)`` for "every family unless told").
    """
    from collabvla.sim.names import TASKS

    names = ", ".join(TASKS)
    text = help or (f"task families, or {ALL}: {names}" if many else f"the task family: {names}")
    parser.add_argument(
        flag,
        nargs="+" if many else None,
        action=TaskAction,
        many=many,
        default=default,
        required=required,
        metavar="NAME",
        help=text,
    )


# ---- the other shared arguments --------------------------------------------------------------------------------


def add_variant(parser: argparse.ArgumentParser, default: str | None, help: str | None = None) -> None:
    from collabvla.sim.variants import VARIANT_CHOICES

    parser.add_argument(
        "--variant",
        default=default,
        choices=VARIANT_CHOICES,
        help=help or "episode variant; mix draws one per episode by the paper's proportions",
    )


def add_human(parser: argparse.ArgumentParser, default: str | None, shown: str | None = None) -> None:
    """``--human``; ``shown``: the default to print when ``default`` is None (filled in later)."""
    from collabvla.policy.human import HUMAN_HELP, HUMANS

    text = f"{HUMAN_HELP} (default {shown or default})"
    parser.add_argument("--human", default=default, choices=HUMANS, help=text)


def add_human_timeout(parser: argparse.ArgumentParser, default: float | None) -> None:
    parser.add_argument(
        "--timeout", type=positive_float, default=default, help="seconds a terminal human has to reply (default 60)"
    )


def add_llm(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--llm-url", default=None, help="an OpenAI-compatible endpoint (--human llm, the judge)")
    parser.add_argument("--llm-model", default=None, help="the model name at --llm-url")


def add_video(parser: argparse.ArgumentParser, default: bool | None = False) -> None:
    parser.add_argument(
        "--video",
        action="store_true",
        default=default,
        help="save an mp4 per episode, captioned with the reflection and any question (default: none)",
    )


def add_dtype(parser: argparse.ArgumentParser, help: str | None = None) -> None:
    """``--dtype float32|bfloat16``: the model's parameter and compute dtype (``CollabVLAConfig.dtype``)."""
    from collabvla.config import DTYPES

    parser.add_argument(
        "--dtype", default=None, choices=DTYPES,
        help=help or "build the model in this dtype, casting the checkpoint's weights (default: the checkpoint's)",
    )


def add_quiet(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def add_ablation(parser: argparse.ArgumentParser, default: str | None) -> None:
    from collabvla.config import ABLATIONS

    parser.add_argument("--ablation", default=default, choices=ABLATIONS, help="one of the paper's Sec. 4 ablations")


def add_fault(parser: argparse.ArgumentParser, default: str | None, help: str, expert: bool = False) -> None:
    """``--fault KIND``: an injected fault, one of ``collabvla.sim.names.FAULTS`` (``collabvla.sim.faults``), or with
    ``expert`` (``collect``) one of ``EXPERT_FAULTS``, which adds the expert's own "miss"."""
    from collabvla.sim.names import EXPERT_FAULTS, FAULTS

    parser.add_argument("--fault", default=default, choices=EXPERT_FAULTS if expert else FAULTS, help=help)
