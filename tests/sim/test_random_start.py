"""Random start poses (``collabvla collect --random-start``): the unrecorded reach, the expert playing from there."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from collabvla.cli import main as cli_main
from collabvla.sim.experts import run_expert
from collabvla.sim.random_start import GRIPPER_OPEN, MAX_SPEED, TOLERANCE, RandomStart, ReachPrefix


class _Env:
    """Moves the tool centre point by 0.1 m per unit action, as ``pd_ee_delta_pos``; records the actions."""

    action_space = SimpleNamespace(shape=(4,))

    def __init__(self) -> None:
        self.tcp, self.actions = np.array([0.0, 0.0, 0.2]), []
        self.unwrapped = self

    def tcp_position(self):
        return self.tcp.copy()

    def step(self, action):
        self.actions.append(action.copy())
        self.tcp = self.tcp + action[:3] * 0.1
        return {"step": len(self.actions)}, 0.0, False, False, {}


def test_the_reach_goes_to_the_offset_at_the_experts_top_speed_with_the_gripper_open():
    env = _Env()
    obs, taken = ReachPrefix(np.array([0.08, -0.05, 0.06]))(env, {"step": 0}, 0)
    assert np.linalg.norm(env.tcp - [0.08, -0.05, 0.2 + 0.06]) <= TOLERANCE
    assert taken == len(env.actions) == obs["step"] == 4  # 11.2 cm at 3 cm per step, the last one shorter
    speeds = np.linalg.norm(np.stack(env.actions)[:, :3], axis=1) * 0.1
    assert np.all(speeds <= MAX_SPEED + 1e-6) and np.allclose(speeds[:-1], MAX_SPEED)
    assert all(a[3] == GRIPPER_OPEN for a in env.actions)
    _, none = ReachPrefix(np.zeros(3))(_Env(), {}, 0)
    assert none == 0
    _, capped = ReachPrefix(np.array([1.0, 0.0, 0.0]), max_steps=4)(_Env(), {}, 0)
    assert capped == 4


def test_offsets_are_drawn_per_seed_within_their_bounds():
    start = RandomStart(reach=0.08, lift=0.06)
    offsets = np.stack([start.offset(s) for s in range(300)])
    assert np.all(np.abs(offsets[:, :2]) <= 0.08) and np.all((offsets[:, 2] >= 0) & (offsets[:, 2] <= 0.06))
    assert offsets[:, :2].std() > 0.03 and offsets[:, 2].std() > 0.01
    np.testing.assert_array_equal(start.offset(7), RandomStart(0.08, 0.06).offset(7))
    assert np.all(RandomStart(0.0, 0.05).offset(3)[:2] == 0)
    for bad in ((-0.01, 0.05), (0.0, 0.0)):
        with pytest.raises(ValueError, match="random start"):
            RandomStart(*bad)


def test_the_expert_plays_from_the_random_start():
    plain = run_expert("put_carrot_on_plate", "basic", 3, image_size=32)
    start = RandomStart(0.08, 0.06)
    moved = start("put_carrot_on_plate", "basic", 3, image_size=32)
    assert plain.success and moved.success and moved.takeover_step > 0
    first_tcp = lambda record: np.asarray(record.steps[0].proprio[9:12])  # noqa: E731 (proprio: 7 joints, 2 fingers, tcp)
    np.testing.assert_allclose(first_tcp(moved) - first_tcp(plain), start.offset(3), atol=0.015)


def test_collect_with_random_start(tmp_path):
    out = tmp_path / "rs"
    code = cli_main(["collect", "--task", "put_carrot_on_plate", "--variant", "basic", "--episodes", "1",
                     "--out", str(out), "--random-start", "0.05", "0.03", "--quiet"])
    assert code == 0
    (script,) = sorted((out / "meta" / "scripts").glob("*.json"))
    meta = json.loads(script.read_text())
    assert meta["takeover_step"] > 0 and meta["success"]


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--random-start", "0", "0"], "not both 0"),
        (["--random-start", "0.05", "0.03", "--fault-fraction", "0.5"], "--random-start: not with"),
        (["--random-start", "0.05", "0.03", "--takeover", "X"], "--random-start: not with"),
    ],
)
def test_collect_random_start_usage_errors(tmp_path, capsys, extra, message):
    code = cli_main(["collect", "--task", "put_carrot_on_plate", "--episodes", "1", "--out", str(tmp_path / "o"),
                     *extra])
    assert code == 2 and message in capsys.readouterr().err
