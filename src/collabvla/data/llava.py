"""A loader for user-supplied LLaVA-style conversation data (JSONL) for the stage-2 general mixture.

One JSON object per line, as in LLaVA's instruction-tuning files::

    {"id": "0001", "image": "images/0001.png",
     "conversations": [{"from": "human", "value": "<image>\\nWhat is on the table?"},
                       {"from": "gpt", "value": "A red block."}, ...]}

``image`` is relative to the JSONL file's folder (or absolute). Every human -> gpt turn pair becomes one
item: the question (``<image>`` marks removed: the image is the sample's [NOW] frame) and the answer. Items
have no robot state: proprio and actions are zeros (the normalised mid-range) and ask is 0. A bad line raises
``ValueError`` naming the file, the line and the field.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from collabvla.data.jsonl import jsonl_objects
from collabvla.prompts import GOAL_IMAGE_MARK

HUMAN_ROLES = ("human", "user")
ASSISTANT_ROLES = ("gpt", "assistant")


@dataclass(frozen=True)
class LlavaItem:
    """One question-answer pair about one image (the image already resized to the config's size)."""

    image: np.ndarray  # (S, S, 3) uint8
    question: str
    answer: str
    where: str  # "<file>:<line>" for messages


def _load_image(path: Path, size: int, where: str) -> np.ndarray:
    if not path.exists():
        raise ValueError(f"{where}: field 'image': file {path} does not exist")
    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB").resize((size, size), Image.BILINEAR))
    except (UnidentifiedImageError, OSError) as exc:
        raise ValueError(f"{where}: field 'image': cannot read {path}: {exc}") from exc


def load_llava_jsonl(path: str | Path, image_size: int, image_folder: str | Path | None = None) -> list[LlavaItem]:
    """Every human/assistant turn pair of the JSONL file at ``path`` (see the module docstring)."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: LLaVA JSONL file does not exist")
    folder = Path(image_folder) if image_folder is not None else path.parent
    items: list[LlavaItem] = []
    images: dict[Path, np.ndarray] = {}
    for where, record in jsonl_objects(path):
        if not isinstance(record.get("image"), str):
            raise ValueError(f"{where}: field 'image': expected an image path string")
        turns = record.get("conversations")
        if not isinstance(turns, list) or not turns:
            raise ValueError(f"{where}: field 'conversations': expected a non-empty list of turns")
        image_path = Path(record["image"])
        image_path = image_path if image_path.is_absolute() else folder / image_path
        if image_path not in images:
            images[image_path] = _load_image(image_path, image_size, where)
        pending: str | None = None
        for i, turn in enumerate(turns):
            if not isinstance(turn, dict) or not isinstance(turn.get("value"), str) or "from" not in turn:
                raise ValueError(f"{where}: field 'conversations[{i}]': expected {{'from': ..., 'value': str}}")
            role, value = str(turn["from"]).lower(), turn["value"]
            if role in HUMAN_ROLES:
                pending = " ".join(value.replace(GOAL_IMAGE_MARK, " ").split())
            elif role in ASSISTANT_ROLES:
                if pending is None:
                    raise ValueError(f"{where}: field 'conversations[{i}]': an answer without a question before it")
                if pending and value.strip():
                    items.append(LlavaItem(images[image_path], pending, value.strip(), where))
                pending = None
            else:
                raise ValueError(
                    f"{where}: field 'conversations[{i}].from': unknown role {turn['from']!r}; "
                    f"expected one of {HUMAN_ROLES + ASSISTANT_ROLES}"
                )
    return items
