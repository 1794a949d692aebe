"""``RunConfig``: the whole configuration of one training run, one nested frozen dataclass saved with the run.

It holds the model (``CollabVLAConfig``), how its samples are made and mixed (``DataConfig``), the optimiser,
schedule and run length (``TrainConfig``) and where the data comes from (``data_dirs``, ``split``, ``init``).
``collabvla train`` fills it from its flags, applies ``--set PATH=VALUE`` overrides on top and writes it to
``OUT/run_config.json`` and into every training checkpoint, so ``collabvla train --from-run DIR`` re-creates the
run from its folder alone (docs/training.md, "Run configs").

A dotted path is the field's path in ``RunConfig``: ``model.<field>`` (``model.backbone.pretrained_path``,
``model.loss.keep_act``), ``data.<field>``, ``train.<field>`` and the top-level ``data_dirs``, ``split``, ``init``.
A value is parsed by the field's type: ints, floats (finite), bools (true/false, yes/no, on/off, 1/0), strings,
``none``/``null`` for a field that may be None, one of the names of a ``Literal``; a tuple is comma-separated
(``data.llava_files=a.jsonl,b.jsonl``, empty for ``()``), its pairs colon-separated
(``data.goal_ratios=text_goal:1,goal_image:0``), or given as a JSON list (``[["text_goal", 1]]``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Literal, TypeVar, Union

from collabvla.config import CollabVLAConfig, assign_path, dataclass_from_dict
from collabvla.data.data_config import DataConfig
from collabvla.data.splits import SPLITS
from collabvla.errors import ConfigError
from collabvla.train.checkpoint import RUN_CONFIG_FILE
from collabvla.train.trainer import TrainConfig

LEGACY_TRAIN_CONFIG_FILE = "train_config.json"  # what runs wrote before run_config.json: model and train only
NONE_WORDS = ("none", "null")
TRUE_WORDS = ("true", "yes", "on", "1")
FALSE_WORDS = ("false", "no", "off", "0")
SEPARATORS = (",", ":")  # between a tuple's items, then between the parts of each item (pairs)

T = TypeVar("T")


@dataclass(frozen=True)
class RunConfig:
    """Everything a training run is made from (model, data, optimiser and schedule), as JSON in the run folder.

    ``data_dirs``: the LeRobot v3 folders (absolute paths when the CLI fills them; empty for a run started from
    Python with its own dataset). ``split``: the split trained on. ``init``: the model checkpoint the run starts
    from (stage 2: the stage-1 model, Sec. 3.4), or None. ``model`` is the resolved model config (dims from the
    data, backbone folder, ablation), so a re-created run builds exactly the same model.
    """

    model: CollabVLAConfig
    train: TrainConfig
    data: DataConfig = field(default_factory=DataConfig)
    data_dirs: tuple[str, ...] = ()
    split: str = "train"
    init: str | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.data_dirs, tuple) or not all(isinstance(d, str) for d in self.data_dirs):
            raise ConfigError(f"data_dirs: expected a tuple of folder paths, got {self.data_dirs!r}")
        if self.split not in SPLITS:
            raise ConfigError(f"split: expected one of {SPLITS}, got {self.split!r}")

    # ------------------------------------------------------------------ (de)serialisation
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, data: Any) -> RunConfig:
        if not isinstance(data, dict):
            raise ConfigError(f"run config: expected an object, got {type(data).__name__}")
        known = {f.name for f in fields(cls)}
        if set(data) - known:
            raise ConfigError(f"run config: unknown keys {sorted(set(data) - known)}")
        missing = {"model", "train"} - set(data)
        if missing:
            raise ConfigError(f"run config: missing {sorted(missing)}")
        if isinstance(data.get("data"), dict) and "past_offset" in data["data"]:
            raise ConfigError(
                "data.past_offset: replaced by the model config's execute_steps, the one setting for the [PAST] gap "
                "of training samples and of the runtime; drop it (and set model.execute_steps if it was not 4)"
            )
        try:
            data_config = dataclass_from_dict(DataConfig, data.get("data", {}), "data")
        except ValueError as exc:  # DataConfig's own checks raise ValueError
            raise ConfigError(f"data: {exc}") from None
        return cls(
            model=CollabVLAConfig.from_dict(data["model"]),
            train=dataclass_from_dict(TrainConfig, data["train"], "train"),
            data=data_config,
            data_dirs=tuple(data.get("data_dirs", ())),
            split=data.get("split", "train"),
            init=data.get("init"),
        )

    @classmethod
    def from_json(cls, text: str) -> RunConfig:
        return cls.from_dict(json.loads(text))

    def with_overrides(self, items: Sequence[str]) -> RunConfig:
        """This config with ``--set PATH=VALUE`` items applied (see the module docstring)."""
        return apply_overrides(self, parse_overrides(items))


# ---------------------------------------------------------------------------------------------- files
def read_run_config(path: str | Path) -> RunConfig:
    """The ``RunConfig`` of a run folder, a training checkpoint folder or a ``run_config.json`` file.

    A run folder written before ``run_config.json`` existed has only ``train_config.json`` (model and train
    config): it reads as a ``RunConfig`` with the default ``DataConfig`` and no data folders.
    """
    path = Path(path)
    if path.is_dir():
        if (path / RUN_CONFIG_FILE).is_file():
            return _read(path / RUN_CONFIG_FILE, RunConfig.from_dict)
        if (path / LEGACY_TRAIN_CONFIG_FILE).is_file():
            return _read(path / LEGACY_TRAIN_CONFIG_FILE, _from_legacy)
        raise ConfigError(
            f"{str(path)!r}: no {RUN_CONFIG_FILE} there (expected a run folder or one of its checkpoints/step-*)"
        )
    if not path.is_file():
        raise ConfigError(f"{str(path)!r}: no such run folder or run config file")
    return _read(path, RunConfig.from_dict)


def _read(path: Path, build) -> RunConfig:
    try:
        data = json.loads(path.read_text())
    except OSError as exc:
        raise ConfigError(f"{str(path)!r}: cannot read it ({exc.strerror})") from None
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{str(path)!r}: not JSON ({exc})") from None
    try:
        return build(data)
    except ValueError as exc:
        raise ConfigError(f"{str(path)!r}: {exc}") from None


def _from_legacy(data: Any) -> RunConfig:
    if not isinstance(data, dict) or not {"model", "train"} <= set(data):
        raise ConfigError(f"expected the keys 'model' and 'train' of a {LEGACY_TRAIN_CONFIG_FILE}")
    return RunConfig.from_dict({"model": data["model"], "train": data["train"]})


# ---------------------------------------------------------------------------------------------- --set overrides
@dataclass(frozen=True)
class Override:
    """One ``--set PATH=VALUE``: a dotted path and the value's text (parsed by the field's type when applied)."""

    path: str
    text: str

    @classmethod
    def parse(cls, item: str) -> Override:
        path, sep, text = item.partition("=")
        path = path.strip()
        if not sep or not path or any(not part for part in path.split(".")):
            raise ConfigError(f"--set {item!r}: expected PATH=VALUE with a dotted PATH (e.g. train.lr=1e-3)")
        return cls(path, text)

    def under(self, prefix: str) -> bool:
        return self.path.startswith(f"{prefix}.")


def parse_overrides(items: Sequence[str]) -> tuple[Override, ...]:
    return tuple(Override.parse(item) for item in items)


def apply_overrides(obj: T, overrides: Sequence[Override], prefix: str = "") -> T:
    """``obj`` (a ``RunConfig``, or with ``prefix="model"`` a ``CollabVLAConfig``) with ``overrides`` applied.

    Every value is parsed by its field's type, then the config is rebuilt once, so overrides that are only
    valid together (``model.image_size`` with ``model.backbone.vision.patch_size``) may be given together.
    An unknown path or a bad value is a ``ConfigError`` naming the dotted path.
    """
    if not overrides:
        return obj
    data = _parsed(obj, overrides, prefix)  # an unknown path or an unparsable value fails here, by its path
    try:
        return type(obj).from_dict(data)
    except ValueError as exc:  # a check of the rebuilt config: name the overrides that fail on their own
        culprits = [o for o in overrides if _fails_alone(obj, o, prefix)] or list(overrides)
        raise ConfigError(f"--set {', '.join(o.path for o in culprits)}: {exc}") from None


def _parsed(obj: Any, overrides: Sequence[Override], prefix: str) -> dict[str, Any]:
    """``obj`` as a dict with every override's value, parsed by its field's type, in place."""
    data = dataclasses.asdict(obj)
    for o in overrides:
        parts = _relative(o.path, prefix)
        hint = _field_type(type(obj), parts, o.path)
        assign_path(data, parts, _coerce(_json_or_text(o.text), hint, o.path, 0))
    return data


def _fails_alone(obj: Any, override: Override, prefix: str) -> bool:
    try:
        type(obj).from_dict(_parsed(obj, [override], prefix))
    except ValueError:
        return True
    return False


def _relative(path: str, prefix: str) -> list[str]:
    parts = path.split(".")
    if not prefix:
        return parts
    if parts[0] != prefix or len(parts) < 2:
        raise ConfigError(f"--set {path}: expected a path under {prefix}.")
    return parts[1:]


def _field_type(kind: type, parts: list[str], path: str) -> Any:
    """The type of the field at ``parts`` under the dataclass ``kind`` (``path`` names it in errors)."""
    hints = typing.get_type_hints(kind)
    names = [f.name for f in fields(kind)]
    name, rest = parts[0], parts[1:]
    if name not in names:
        valid = ", ".join(f"{n}." if _is_group(hints[n]) else n for n in names)
        hint = ""
        if kind is RunConfig and name in {f.name for f in fields(CollabVLAConfig)}:
            hint = f" (model settings are under model.: model.{'.'.join(parts)})"
        raise ConfigError(f"--set {path}: unknown key {name!r}{hint}; valid here: {valid}")
    found = hints[name]
    if not rest:
        if _is_group(found):
            sub = ", ".join(f.name for f in fields(found))
            raise ConfigError(f"--set {path}: a group of settings; set one of its fields ({sub})")
        return found
    if not _is_group(found):
        raise ConfigError(f"--set {path}: {name!r} is a single value, it has no field {rest[0]!r}")
    return _field_type(found, rest, path)


def _is_group(hint: Any) -> bool:
    return typing.get_origin(hint) is None and isinstance(hint, type) and dataclasses.is_dataclass(hint)


def _json_or_text(text: str) -> Any:
    """A JSON list as Python lists; any other text stays text (parsed by the field's type)."""
    if not text.strip().startswith("["):
        return text
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _coerce(value: Any, hint: Any, path: str, depth: int) -> Any:
    """``value`` (text, or a JSON value) as the type ``hint``; ``depth`` picks the tuple separator."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (Union, types.UnionType):
        return _coerce_union(value, args, hint, path, depth)
    if origin is Literal:
        if value in args:
            return value
        raise _bad(path, _expected(hint), value)
    if origin is tuple:
        return _coerce_tuple(value, args, hint, path, depth)
    if hint is bool:
        return _coerce_bool(value, path)
    if hint is int:
        return _coerce_int(value, path)
    if hint is float:
        return _coerce_float(value, path)
    if hint is str:
        if isinstance(value, str):
            return value
        raise _bad(path, _expected(hint), value)
    raise ConfigError(f"--set {path}: a field of type {hint} cannot be set from the command line")


def _coerce_union(value: Any, args: tuple, hint: Any, path: str, depth: int) -> Any:
    if type(None) in args and (value is None or (isinstance(value, str) and value.strip().lower() in NONE_WORDS)):
        return None
    for option in (a for a in args if a is not type(None)):
        try:
            return _coerce(value, option, path, depth)
        except ConfigError:
            continue
    raise _bad(path, _expected(hint), value)


def _coerce_tuple(value: Any, args: tuple, hint: Any, path: str, depth: int) -> tuple:
    if isinstance(value, str):
        sep = SEPARATORS[min(depth, len(SEPARATORS) - 1)]
        items: list[Any] = [] if not value.strip() else [v.strip() for v in value.split(sep)]
    elif isinstance(value, list | tuple):
        items = list(value)
    else:
        raise _bad(path, _expected(hint), value)
    if len(args) == 2 and args[1] is Ellipsis:
        return tuple(_coerce(v, args[0], path, depth + 1) for v in items)
    if len(items) != len(args):
        raise _bad(path, _expected(hint), value)
    return tuple(_coerce(v, a, path, depth + 1) for v, a in zip(items, args, strict=True))


def _coerce_bool(value: Any, path: str) -> bool:
    if isinstance(value, bool):
        return value
    word = value.strip().lower() if isinstance(value, str) else None
    if word in TRUE_WORDS:
        return True
    if word in FALSE_WORDS:
        return False
    raise _bad(path, _expected(bool), value)


def _coerce_int(value: Any, path: str) -> int:
    if isinstance(value, int) and not isinstance(value, bool):
        return value
    if isinstance(value, str):
        try:
            return int(value.strip())
        except ValueError:
            pass
    raise _bad(path, _expected(int), value)


def _coerce_float(value: Any, path: str) -> float:
    number = None
    if isinstance(value, int | float) and not isinstance(value, bool):
        number = float(value)
    elif isinstance(value, str):
        try:
            number = float(value.strip())
        except ValueError:
            number = None
    if number is None or not math.isfinite(number):
        raise _bad(path, _expected(float), value)
    return number


def _bad(path: str, expected: str, value: Any) -> ConfigError:
    return ConfigError(f"--set {path}: expected {expected}, got {value!r}")


def _expected(hint: Any) -> str:
    """What a value of type ``hint`` is written as, for error messages."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (Union, types.UnionType):
        options = [_expected(a) for a in args if a is not type(None)]
        return " or ".join(options + (["none"] if type(None) in args else []))
    if origin is Literal:
        return f"one of {list(args)}"
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of ({_expected(args[0])})"
        return f"{len(args)} items ({', '.join(_expected(a) for a in args)})"
    words = {bool: "true or false", int: "an integer", float: "a finite number", str: "a string"}
    return words.get(hint, str(hint))


__all__ = [
    "RUN_CONFIG_FILE",
    "Override",
    "RunConfig",
    "apply_overrides",
    "parse_overrides",
    "read_run_config",
]
