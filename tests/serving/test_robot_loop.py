"""examples/robot_loop.py: chunks are executed and questions relayed (a scripted terminal, a stand-in server)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from collabvla.serving.client import CollabClient

_PATH = Path(__file__).resolve().parents[2] / "examples" / "robot_loop.py"
_spec = importlib.util.spec_from_file_location("robot_loop_example", _PATH)
robot_loop = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(robot_loop)


def test_parse_answer() -> None:
    assert robot_loop.parse_answer("the red one") == {"tip": "the red one"}
    assert robot_loop.parse_answer("point 12 30 that one") == {"point": (12.0, 30.0), "tip": "that one"}
    assert robot_loop.parse_answer("box 1 2 3 4") == {"box": (1.0, 2.0, 3.0, 4.0), "tip": None}
    assert robot_loop.parse_answer("   ") == {"tip": None}
    with pytest.raises(ValueError, match="point: expected 2 numbers"):
        robot_loop.parse_answer("point 12")


def test_episode_executes_chunks_and_relays_the_question(serve) -> None:
    server = serve()
    questions: list[str] = []
    answers = iter(["point 99", "point 3 4 the red one"])  # a typo first: it is reported and asked again

    def terminal(question: str) -> str:
        questions.append(question)
        return next(answers)

    robot = robot_loop.FakeRobot(image_size=32, proprio_dim=8)
    with CollabClient(port=server.port) as client:
        chunks = robot_loop.run_episode(client, robot, "pick which cube?", max_chunks=3, ask=terminal)
    assert chunks == 3
    assert questions == ["Which cube do you mean?"] * 2  # asked once per episode by the stand-in
    assert not np.allclose(robot.state, 0.0)  # the actions were executed
