"""Stand-in policies with controlled behaviour, request builders and the bad requests every test reuses.

The stand-ins follow ``CollabPolicy``'s interface (``reset(instruction, goal_images)``, ``step(obs)``) and
are used where a test needs behaviour a random tiny model cannot promise: ``EchoPolicy`` answers with
values that reveal its own state (to prove per-connection state and the collaboration flow), ``SlowPolicy``
keeps a request in flight (drain on shutdown, disconnect mid-request). The real tiny model is served in
``test_real_model.py``.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from collabvla.policy.types import Observation, StepResult
from collabvla.serving.protocol import ObservationSpec

SPEC = ObservationSpec(image_size=32, proprio_dim=8, action_dim=4, chunk_size=8)


class EchoPolicy:
    """Actions filled with the step count plus ``proprio[0]``; the reflection echoes instruction and tip.

    It asks (once per episode, on the first step) when the instruction contains "which", as an ambiguous
    instruction would make CollabPolicy ask.
    """

    def __init__(self, spec: ObservationSpec = SPEC) -> None:
        self.spec = spec
        self.instruction: str | None = None
        self.goal_count = 0
        self.steps = 0

    def reset(self, instruction: str, goal_images: tuple[np.ndarray, ...] = ()) -> None:
        self.instruction, self.goal_count, self.steps = instruction, len(goal_images), 0

    def step(self, obs: Observation) -> StepResult:
        if obs.image.shape != self.spec.image_shape:
            raise ValueError(f"image: expected {self.spec.image_shape}, got {obs.image.shape}")
        self.steps += 1
        actions = np.full((self.spec.chunk_size, self.spec.action_dim), self.steps + obs.proprio[0], np.float32)
        asks = "which" in (self.instruction or "") and self.steps == 1 and obs.human_tip is None
        self.goal_count += len(obs.goal_images)  # like CollabPolicy: given goal images join the episode's goals
        reflection = f"{self.instruction} | step {self.steps} | goals {self.goal_count} | tip {obs.human_tip}"
        return StepResult(
            actions=actions,
            reflection=reflection,
            asked=asks,
            question="Which cube do you mean?" if asks else None,
            human_reply=obs.human_tip,
            ask_probability=0.9 if asks else 0.1,
            timing={"reflect": 0.001},
        )


class SlowPolicy(EchoPolicy):
    """An EchoPolicy whose ``step`` takes ``delay_s``, or waits until ``release`` is set when given one.

    ``entered`` is set when a step has begun, ``finished`` when one has returned.
    """

    def __init__(self, delay_s: float = 0.5, release: threading.Event | None = None) -> None:
        super().__init__()
        self.delay_s, self.release = delay_s, release
        self.entered = threading.Event()
        self.finished = threading.Event()

    def step(self, obs: Observation) -> StepResult:
        self.entered.set()
        if self.release is not None:
            if not self.release.wait(30):
                raise RuntimeError("SlowPolicy was never released")
        else:
            time.sleep(self.delay_s)
        result = super().step(obs)
        self.finished.set()
        return result


def frame(seed: int = 0, spec: ObservationSpec = SPEC) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, spec.image_shape, dtype=np.uint8)


def observation(prompt: str | None = "pick the red cube", proprio0: float = 0.0, **extra) -> dict:
    obs = {"observation/image": frame(), "observation/state": np.full(SPEC.proprio_dim, proprio0, np.float32)}
    if prompt is not None:
        obs["prompt"] = prompt
    return {**obs, **extra}


def _packed(obj) -> bytes:
    from collabvla.serving import msgpack_numpy

    return msgpack_numpy.packb(obj)


# (id, raw message, expected error code, expected field): every kind of bad input the server must name
BAD_REQUESTS = [
    ("text_frame", "hello", "text_frame", None),
    ("not_msgpack", b"\xc1\xc1\xc1", "malformed_message", None),
    ("not_a_map", _packed([1, 2, 3]), "malformed_message", None),
    (
        "truncated_array",
        _packed({"observation/image": np.zeros(5, np.uint8)})[:-3],
        "malformed_message",
        None,
    ),
    ("unknown_key", _packed(observation(camera2=frame())), "unknown_key", "camera2"),
    ("alias_conflict", _packed(observation(image=frame())), "conflicting_keys", "image"),
    (
        "image_channels",
        _packed(observation(**{"observation/image": np.zeros((16, 16, 4), np.uint8)})),
        "bad_image",
        "observation/image",
    ),
    (
        "image_too_small",
        _packed(observation(**{"observation/image": np.zeros((4, 32, 3), np.uint8)})),
        "bad_image",
        "observation/image",
    ),
    (
        "image_dtype",
        _packed(observation(**{"observation/image": frame().astype(np.float32)})),
        "bad_image",
        "observation/image",
    ),
    (
        "image_not_array",
        _packed(observation(**{"observation/image": "a picture"})),
        "bad_image",
        "observation/image",
    ),
    (
        "wrist_shape",
        _packed(observation(**{"observation/wrist_image": np.zeros((32, 32), np.uint8)})),
        "bad_image",
        "observation/wrist_image",
    ),
    (
        "state_size",
        _packed(observation(**{"observation/state": np.zeros(3, np.float32)})),
        "bad_state",
        "observation/state",
    ),
    (
        "state_nan",
        _packed(observation(**{"observation/state": np.full(SPEC.proprio_dim, np.nan)})),
        "bad_state",
        "observation/state",
    ),
    (
        "missing_state",
        _packed({"observation/image": frame(), "prompt": "x"}),
        "missing_key",
        "observation/state",
    ),
    ("empty_prompt", _packed(observation(prompt="  ")), "bad_value", "prompt"),
    (
        "goal_shape",
        _packed(observation(goal_images=[np.zeros((8, 8), np.uint8)])),
        "bad_image",
        "goal_images[0]",
    ),
    ("point_negative", _packed({"human_tip": "there", "tip_point": [-1, 3]}), "bad_cue", "tip_point"),
    ("box_inverted", _packed({"tip_box": [10, 10, 5, 20]}), "bad_cue", "tip_box"),
    ("reset_not_bool", _packed({"reset": "yes", "prompt": "x"}), "bad_value", "reset"),
    ("nothing_to_do", _packed({"request_id": 5}), "missing_key", "observation/image"),
]

# bad requests that decode but that the session refuses (it knows the frame and the episode)
SESSION_BAD_REQUESTS = [
    ("point_outside", _packed(observation(tip_point=[40, 3])), "bad_cue", "tip_point"),
    ("box_outside", _packed(observation(tip_box=[0, 0, 10, 33])), "bad_cue", "tip_box"),
    ("no_prompt_yet", _packed(observation(None)), "missing_key", "prompt"),
]
