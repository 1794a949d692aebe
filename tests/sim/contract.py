"""Checks every Collab-Sim family must pass (shared by the Panda and Fetch test files)."""

from __future__ import annotations

import json

import numpy as np


def check_builds_renders_and_hides_the_script(env) -> None:
    """The observation/info contract, a real rendered frame, and no hidden-script fact in obs or info."""
    obs, info = env.reset(seed=3)
    assert set(obs) == {"image", "proprio", "instruction"}
    assert obs["image"].shape == (64, 64, 3) and obs["image"].dtype == np.uint8
    assert obs["image"].std() > 5  # a real frame, not blank
    assert obs["proprio"].shape == (12,) and obs["proprio"].dtype == np.float32
    assert env.action_space.shape == (4,)
    assert set(info) == {"success", "subgoal_fraction", "subgoals_done", "elapsed_steps"}
    assert not info["success"] and info["subgoal_fraction"] == 0.0
    script = env.unwrapped.hidden_script
    assert obs["instruction"] == script.instruction
    obs2, _, _, truncated, info2 = env.step(np.zeros(4, np.float32))
    assert set(info2) == set(info) and not truncated
    # nothing the human knows beyond the instruction leaks into obs or info
    leak_text = json.dumps({k: v for k, v in obs2.items() if k != "image"}, default=str) + json.dumps(info2)
    for fact in script.facts.values():
        assert fact not in leak_text
    if script.ambiguity is not None:
        assert script.ambiguity.answer not in leak_text


def check_seeding_is_deterministic(env) -> tuple[dict, dict]:
    """The same seed gives the same episode (script, instruction, frame); another seed another one.

    Returns the observations of seeds 7 and 8."""
    o1, _ = env.reset(seed=7)
    s1 = env.unwrapped.hidden_script.to_dict()
    o2, _ = env.reset(seed=8)
    o3, _ = env.reset(seed=7)
    assert env.unwrapped.hidden_script.to_dict() == s1 and o3["instruction"] == o1["instruction"]
    np.testing.assert_array_equal(o1["image"], o3["image"])
    assert not np.array_equal(o1["image"], o2["image"])
    return o1, o2
