"""The wire schema: what a client may send, what the server answers (documented in docs/serving.md).

openpi's protocol is one msgpack map in, one msgpack map out. A request is decoded and checked here into a
:class:`Request`; anything wrong raises :class:`ProtocolError`, whose ``code``, ``field`` and ``message``
become the error reply (a text frame holding JSON, which openpi-client raises as ``RuntimeError``).
Keys follow openpi's examples (``observation/image``, ``observation/state``, ``prompt``) and accept our
own names as aliases (``image``, ``proprio``, ``instruction``). Collaboration adds ``human_tip`` (text)
and a visual cue ``tip_point: [x, y]`` or ``tip_box: [x0, y0, x1, y1]`` in pixels of the current image.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from collabvla.serving import msgpack_numpy

PROTOCOL = "collabvla/1 (openpi websocket + msgpack_numpy)"
IMAGE_KEY = "observation/image"
WRIST_IMAGE_KEY = "observation/wrist_image"
STATE_KEY = "observation/state"
PROMPT_KEY = "prompt"
ALIASES = {"image": IMAGE_KEY, "proprio": STATE_KEY, "instruction": PROMPT_KEY}
OUR_KEYS = ("goal_images", "human_tip", "tip_point", "tip_box", "reset", "request_id", "executed_actions",
            "committed_actions", "frozen_steps")
KNOWN_KEYS = frozenset((IMAGE_KEY, WRIST_IMAGE_KEY, STATE_KEY, PROMPT_KEY, *ALIASES, *OUR_KEYS))
MAX_GOAL_IMAGES = 8
MAX_TEXT_CHARS = 4000


class ProtocolError(ValueError):
    """A request the server cannot serve. ``code`` is a stable identifier, ``field`` the offending key."""

    def __init__(self, code: str, message: str, field: str | None = None) -> None:
        super().__init__(f"{field}: {message}" if field else message)
        self.code, self.field, self.detail = code, field, message

    def to_wire(self, request_id: str | int | None = None) -> str:
        """The error reply: JSON in a text frame (openpi-client raises a text frame as a server error)."""
        body = {"error": self.code, "field": self.field, "message": str(self), "request_id": request_id}
        return json.dumps(body)


@dataclass(frozen=True)
class ObservationSpec:
    """What the served model expects and produces; read off its config."""

    image_size: int  # the model's input side; frames of other sizes are resized by its processor
    proprio_dim: int
    action_dim: int
    chunk_size: int
    min_image_side: int = 8
    max_image_side: int = 2048

    @classmethod
    def from_config(cls, config: Any) -> ObservationSpec:
        return cls(int(config.image_size), int(config.proprio_dim), int(config.action_dim), int(config.chunk_size))

    @property
    def image_shape(self) -> tuple[int, int, int]:
        return (self.image_size, self.image_size, 3)


@dataclass(frozen=True)
class VisualCue:
    """A point ``(x, y)`` or box ``(x0, y0, x1, y1)`` the human marks on the current image, in pixels."""

    kind: Literal["point", "box"]
    xy: tuple[float, ...]


@dataclass
class Request:
    """One decoded, checked request. ``kind`` says what the server does with it."""

    image: np.ndarray | None = None
    proprio: np.ndarray | None = None
    wrist_image: np.ndarray | None = None
    prompt: str | None = None
    goal_images: tuple[np.ndarray, ...] | None = None
    human_tip: str | None = None
    cue: VisualCue | None = None
    reset: bool = False
    request_id: str | int | None = None
    # the client's execution clock and real-time chunking (policy/rtc.py): how many actions of the last chunk ran,
    # the last chunk's actions that will run while this one is computed, and how many of them surely will
    executed_actions: int | None = None
    committed_actions: np.ndarray | None = None
    frozen_steps: int = 0

    @property
    def kind(self) -> Literal["step", "answer", "reset"]:
        """``step``: act on a new frame; ``answer``: a tip for the last frame; ``reset``: new episode only."""
        if self.image is not None:
            return "step"
        if self.human_tip is not None or self.cue is not None:
            return "answer"
        return "reset"


def decode_request(message: bytes | str, spec: ObservationSpec, max_bytes: int) -> Request:
    """Unpack and check one client message; raises :class:`ProtocolError` naming what is wrong."""
    if isinstance(message, str):
        raise ProtocolError("text_frame", "expected a binary frame holding a msgpack map, got a text frame")
    if len(message) > max_bytes:
        raise ProtocolError("payload_too_large", f"message is {len(message)} bytes; the limit is {max_bytes}")
    try:
        raw = msgpack_numpy.unpackb(message)
    except (ValueError, TypeError, KeyError) as exc:  # msgpack's errors subclass ValueError
        raise ProtocolError("malformed_message", f"not a valid msgpack_numpy message ({exc})") from exc
    if not isinstance(raw, dict) or not all(isinstance(k, str) for k in raw):
        raise ProtocolError("malformed_message", "expected a msgpack map with string keys")
    unknown = sorted(set(raw) - KNOWN_KEYS)
    if unknown:
        raise ProtocolError("unknown_key", f"unknown key(s) {unknown}; known keys: {sorted(KNOWN_KEYS)}", unknown[0])
    for alias, key in ALIASES.items():
        if alias in raw and key in raw:
            raise ProtocolError("conflicting_keys", f"give either {alias!r} or {key!r}, not both", alias)
        if alias in raw:
            raw[key] = raw.pop(alias)

    req = Request(request_id=_request_id(raw.get("request_id")))
    if IMAGE_KEY in raw:
        req.image = _image(raw[IMAGE_KEY], IMAGE_KEY, spec)
    if WRIST_IMAGE_KEY in raw:
        req.wrist_image = _image(raw[WRIST_IMAGE_KEY], WRIST_IMAGE_KEY, spec)
    if STATE_KEY in raw:
        req.proprio = _state(raw[STATE_KEY], spec)
    if PROMPT_KEY in raw:
        req.prompt = _text(raw[PROMPT_KEY], PROMPT_KEY)
    if "goal_images" in raw:
        req.goal_images = _goal_images(raw["goal_images"], spec)
    if "human_tip" in raw and raw["human_tip"] is not None:
        req.human_tip = _text(raw["human_tip"], "human_tip")
    if "tip_point" in raw and "tip_box" in raw:
        raise ProtocolError("conflicting_keys", "give either 'tip_point' or 'tip_box', not both", "tip_box")
    if raw.get("tip_point") is not None:
        req.cue = VisualCue("point", _coords(raw["tip_point"], "tip_point", 2))
    if raw.get("tip_box") is not None:
        req.cue = VisualCue("box", _coords(raw["tip_box"], "tip_box", 4))
    _chunking(raw, req, spec)
    if "reset" in raw:
        if not isinstance(raw["reset"], bool):
            raise ProtocolError("bad_value", f"expected true or false, got {type(raw['reset']).__name__}", "reset")
        req.reset = raw["reset"]
    if req.image is not None and req.proprio is None:
        raise ProtocolError(
            "missing_key", f"an observation with an image needs {STATE_KEY!r} (or 'proprio') too", STATE_KEY
        )
    if req.image is None and req.proprio is not None:
        raise ProtocolError("missing_key", f"{STATE_KEY!r} was sent without {IMAGE_KEY!r}", IMAGE_KEY)
    if req.kind == "reset" and not req.reset and req.prompt is None:
        raise ProtocolError(
            "missing_key",
            f"nothing to do: send {IMAGE_KEY!r} + {STATE_KEY!r} to act, "
            "'human_tip'/'tip_point'/'tip_box' to answer, or 'reset'",
            IMAGE_KEY,
        )
    return req


def _image(value: Any, field: str, spec: ObservationSpec) -> np.ndarray:
    lo, hi = spec.min_image_side, spec.max_image_side
    expected = f"a uint8 array (H, W, 3) RGB with {lo} <= H, W <= {hi}"
    if not isinstance(value, np.ndarray):
        raise ProtocolError("bad_image", f"expected {expected}, got {type(value).__name__}", field)
    if (
        value.dtype != np.uint8
        or value.ndim != 3
        or value.shape[2] != 3
        or not all(lo <= side <= hi for side in value.shape[:2])
    ):
        raise ProtocolError("bad_image", f"expected {expected}, got {value.dtype} {tuple(value.shape)}", field)
    return value


def _state(value: Any, spec: ObservationSpec) -> np.ndarray:
    arr = np.asarray(value) if isinstance(value, (list, tuple, np.ndarray)) else None
    if arr is None or arr.dtype.kind not in "fiu" or arr.shape != (spec.proprio_dim,):
        got = f"{arr.dtype} {tuple(arr.shape)}" if arr is not None else type(value).__name__
        raise ProtocolError("bad_state", f"expected {spec.proprio_dim} numbers, got {got}", STATE_KEY)
    arr = arr.astype(np.float32)
    if not np.isfinite(arr).all():
        raise ProtocolError("bad_state", "contains NaN or inf", STATE_KEY)
    return arr


def _count(value: Any, field: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 0:
        raise ProtocolError("bad_value", f"expected an int >= 0, got {value!r}", field)
    return int(value)


def _chunking(raw: dict[str, Any], req: Request, spec: ObservationSpec) -> None:
    """``executed_actions``, ``committed_actions`` and ``frozen_steps`` (real-time chunking on the client side)."""
    if raw.get("executed_actions") is not None:
        req.executed_actions = _count(raw["executed_actions"], "executed_actions")
    if raw.get("committed_actions") is not None:
        arr = np.asarray(raw["committed_actions"]) if isinstance(raw["committed_actions"], list | np.ndarray) else None
        if (arr is None or arr.dtype.kind not in "fiu" or arr.ndim != 2 or arr.shape[1] != spec.action_dim
                or not 1 <= arr.shape[0] <= spec.chunk_size or not np.isfinite(arr).all()):
            got = f"{arr.dtype} {tuple(arr.shape)}" if arr is not None else type(raw["committed_actions"]).__name__
            raise ProtocolError("bad_value", f"expected finite (n <= {spec.chunk_size}, {spec.action_dim}) actions, "
                                f"got {got}", "committed_actions")
        req.committed_actions = arr.astype(np.float32)
    if raw.get("frozen_steps") is not None:
        req.frozen_steps = _count(raw["frozen_steps"], "frozen_steps")
        n = 0 if req.committed_actions is None else len(req.committed_actions)
        if req.frozen_steps > n:
            raise ProtocolError("bad_value", f"{req.frozen_steps} frozen steps but {n} committed actions",
                                "frozen_steps")


def _text(value: Any, field: str) -> str:
    if not isinstance(value, str) or not value.strip():
        raise ProtocolError("bad_value", f"expected non-empty text, got {type(value).__name__}", field)
    if len(value) > MAX_TEXT_CHARS:
        raise ProtocolError("bad_value", f"{len(value)} characters; the limit is {MAX_TEXT_CHARS}", field)
    return value


def _goal_images(value: Any, spec: ObservationSpec) -> tuple[np.ndarray, ...]:
    items = list(value) if isinstance(value, (list, tuple, np.ndarray)) else None
    if items is None or len(items) > MAX_GOAL_IMAGES:
        raise ProtocolError("bad_image", f"expected a list of at most {MAX_GOAL_IMAGES} images", "goal_images")
    return tuple(_image(img, f"goal_images[{i}]", spec) for i, img in enumerate(items))


def _coords(value: Any, field: str, n: int) -> tuple[float, ...]:
    """Pixel coordinates; whether they lie inside the frame is checked against the frame (session.py)."""
    ok = isinstance(value, (list, tuple, np.ndarray)) and len(value) == n
    nums = [float(v) for v in value if isinstance(v, (int, float, np.number))] if ok else []
    if len(nums) != n or not all(math.isfinite(v) and v >= 0 for v in nums):
        raise ProtocolError("bad_cue", f"expected {n} non-negative pixel coordinates, got {value!r}", field)
    if n == 4 and not (nums[0] < nums[2] and nums[1] < nums[3]):
        raise ProtocolError("bad_cue", "a box is [x0, y0, x1, y1] with x0 < x1 and y0 < y1", field)
    return tuple(nums)


def _request_id(value: Any) -> str | int | None:
    if value is None:
        return None
    if isinstance(value, (str, int)) and not isinstance(value, bool) and len(str(value)) <= 128:
        return value
    raise ProtocolError("bad_value", "expected a string or integer of at most 128 characters", "request_id")


def metadata(spec: ObservationSpec, model_config: Any, max_message_bytes: int) -> dict[str, Any]:
    """The first message on every connection (openpi clients read it as the server's metadata)."""
    config = dataclasses.asdict(model_config) if dataclasses.is_dataclass(model_config) else {}
    return {
        "protocol": PROTOCOL,
        "action_dim": spec.action_dim,
        "chunk_size": spec.chunk_size,
        "action_horizon": spec.chunk_size,
        # actions to execute from each chunk before the next request: the [PAST] gap the model was trained on
        "execute_steps": getattr(model_config, "execute_steps", spec.chunk_size),
        "proprio_dim": spec.proprio_dim,
        "image_shape": list(spec.image_shape),  # the model's input; other sizes are resized
        "image_side_range": [spec.min_image_side, spec.max_image_side],
        # a model with a wrist camera's reader (action_expert.wrist_camera) reads, and needs, the wrist frame
        **({"camera_keys": [IMAGE_KEY, WRIST_IMAGE_KEY], "unused_camera_keys": []} if reads_wrist(model_config)
           else {"camera_keys": [IMAGE_KEY], "unused_camera_keys": [WRIST_IMAGE_KEY]}),
        "state_key": STATE_KEY,
        "prompt_key": PROMPT_KEY,
        "request_keys": sorted(KNOWN_KEYS),
        "reply_keys": [
            "actions",
            "reflection",
            "asked",
            "question",
            "human_reply",
            "visual_cue",
            "ask_probability",
            "episode",
            "step",
            "request_id",
            "server_timing",
            "policy_timing",
        ],
        "max_message_bytes": max_message_bytes,
        "model_config": _plain(config),
    }


def reads_wrist(model_config: Any) -> bool:
    """Whether the served model reads a wrist camera's frame (``action_expert.wrist_camera``)."""
    return bool(getattr(getattr(model_config, "action_expert", None), "wrist_camera", False))


def _plain(value: Any) -> Any:
    """Make a config msgpack-safe: containers stay, numbers/text/bools/None stay, anything else is str()."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return str(value)
