"""decode_request: every bad input raises a ProtocolError naming its field; good ones decode."""

from __future__ import annotations

import numpy as np
import pytest

from collabvla.serving import msgpack_numpy
from collabvla.serving.protocol import ProtocolError, decode_request
from tests.serving.serving_fakes import BAD_REQUESTS, SPEC, frame, observation

LIMIT = 2**20


@pytest.mark.parametrize(("raw", "code", "field"), [c[1:] for c in BAD_REQUESTS], ids=[c[0] for c in BAD_REQUESTS])
def test_bad_request_names_the_problem(raw, code, field) -> None:
    with pytest.raises(ProtocolError) as info:
        decode_request(raw, SPEC, LIMIT)
    assert (info.value.code, info.value.field) == (code, field)
    if field:
        assert field in str(info.value)


def test_payload_limit() -> None:
    raw = msgpack_numpy.packb(observation())
    with pytest.raises(ProtocolError, match="limit is 100") as info:
        decode_request(raw, SPEC, 100)
    assert info.value.code == "payload_too_large"


def test_openpi_keys_decode_to_a_step() -> None:
    req = decode_request(msgpack_numpy.packb(observation(request_id="r1")), SPEC, LIMIT)
    assert req.kind == "step" and req.prompt == "pick the red cube" and req.request_id == "r1"
    assert req.proprio.dtype == np.float32 and req.image.shape == SPEC.image_shape


def test_our_aliases_and_collaboration_keys() -> None:
    msg = {
        "image": frame(),
        "proprio": [0.0] * SPEC.proprio_dim,
        "instruction": "stack them",
        "goal_images": [frame(1)],
        "human_tip": "the left one",
        "tip_box": [1, 2, 30, 31],
    }
    req = decode_request(msgpack_numpy.packb(msg), SPEC, LIMIT)
    assert req.prompt == "stack them" and len(req.goal_images) == 1
    assert req.cue.kind == "box" and req.cue.xy == (1.0, 2.0, 30.0, 31.0)


def test_tip_alone_is_an_answer_and_reset_alone_is_a_reset() -> None:
    assert decode_request(msgpack_numpy.packb({"tip_point": [3, 4]}), SPEC, LIMIT).kind == "answer"
    req = decode_request(msgpack_numpy.packb({"reset": True, "prompt": "go"}), SPEC, LIMIT)
    assert req.kind == "reset" and req.reset


def test_real_time_chunking_keys_decode_and_are_checked() -> None:
    committed = np.full((3, SPEC.action_dim), 0.2, np.float32)
    msg = observation(executed_actions=2, committed_actions=committed, frozen_steps=2)
    req = decode_request(msgpack_numpy.packb(msg), SPEC, LIMIT)
    assert req.executed_actions == 2 and req.frozen_steps == 2
    np.testing.assert_array_equal(req.committed_actions, committed)
    bad = [({"executed_actions": -1}, "executed_actions"), ({"executed_actions": True}, "executed_actions"),
           ({"committed_actions": np.zeros((3, 2))}, "committed_actions"),
           ({"committed_actions": np.zeros((SPEC.chunk_size + 1, SPEC.action_dim))}, "committed_actions"),
           ({"committed_actions": committed, "frozen_steps": 4}, "frozen_steps"),
           ({"frozen_steps": 1}, "frozen_steps")]
    for extra, field in bad:
        with pytest.raises(ProtocolError) as info:
            decode_request(msgpack_numpy.packb(observation(**extra)), SPEC, LIMIT)
        assert (info.value.code, info.value.field) == ("bad_value", field)
