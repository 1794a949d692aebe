"""A robot-side loop against ``collabvla serve``: execute action chunks, relay the policy's questions.

Start a server (``collabvla serve --checkpoint CKPT``), then run one of:

    python examples/robot_loop.py --prompt "pick the red cube"                 # a fake robot (no simulator)
    python examples/robot_loop.py --task TASK --variant ambiguous              # a Collab-Sim env as the robot

Each reply carries an action chunk (chunk_size x action_dim); the robot executes its first ``execute_steps``
(the server metadata: the [PAST] gap the model was trained on) step by step, then
sends its next observation. When the reply says ``asked``, the question is printed and the terminal's answer
goes back to the server, which runs the second pass on the same frame; the new chunk is executed instead.
Answers: free text; ``point X Y`` or ``box X0 Y0 X1 Y1`` (pixels of the current image, optionally followed
by text); an empty line to let the policy go on by itself.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from typing import Any

import numpy as np

from collabvla.serving.client import CollabClient


class FakeRobot:
    """Stands in for real hardware: random frames, a state that integrates the executed actions."""

    def __init__(self, image_size: int, proprio_dim: int, seed: int = 0) -> None:
        self.rng = np.random.default_rng(seed)
        self.image_size, self.state = image_size, np.zeros(proprio_dim, np.float32)

    def observe(self) -> tuple[np.ndarray, np.ndarray]:
        image = self.rng.integers(0, 256, (self.image_size, self.image_size, 3), dtype=np.uint8)
        return image, self.state.copy()

    def execute(self, action: np.ndarray) -> bool:
        """Apply one action; returns True when the episode is over (never, for the fake robot)."""
        n = min(len(action), len(self.state))
        self.state[:n] += 0.01 * action[:n]
        return False


class SimRobot:
    """A Collab-Sim environment (``collabvla.sim.make``) used as the robot."""

    def __init__(self, task: str, variant: str, seed: int, image_size: int) -> None:
        from collabvla.sim import make

        self.env = make(task, variant=variant, seed=seed, image_size=image_size)
        self.obs, _ = self.env.reset(seed=seed)
        self.instruction = self.obs["instruction"]

    def observe(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(self.obs["image"], np.uint8), np.asarray(self.obs["proprio"], np.float32)

    def execute(self, action: np.ndarray) -> bool:
        self.obs, _, terminated, truncated, info = self.env.step(action)
        return bool(terminated or truncated)


def parse_answer(line: str) -> dict[str, Any]:
    """``"point 12 30 the red one"`` -> ``{"point": (12.0, 30.0), "tip": "the red one"}``; text stays text."""
    words = line.split()
    for kind, n in (("point", 2), ("box", 4)):
        if words and words[0].lower() == kind:
            try:
                coords = tuple(float(w) for w in words[1 : 1 + n])
            except ValueError:
                coords = ()
            if len(coords) != n:
                raise ValueError(f"{kind}: expected {n} numbers, e.g. '{kind} {' '.join(['10'] * n)}'")
            return {kind: coords, "tip": " ".join(words[1 + n :]) or None}
    return {"tip": line.strip() or None}


def ask_terminal(question: str) -> str:
    return input(f"\nrobot asks: {question}\nyour answer (text | point X Y | box X0 Y0 X1 Y1 | empty): ")


def run_episode(
    client: CollabClient, robot: Any, prompt: str, max_chunks: int, ask: Callable[[str], str] = ask_terminal
) -> int:
    """Drive one episode; returns the number of chunks executed."""
    client.reset(prompt)
    for chunk_index in range(max_chunks):
        image, state = robot.observe()
        reply = client.step(image, state, prompt=prompt)
        print(f"[chunk {chunk_index}] reflection: {reply['reflection']!r}")
        while reply["asked"]:
            try:
                answer = parse_answer(ask(reply["question"] or "(no question text)"))
            except ValueError as exc:
                print(f"  {exc}")
                continue
            if answer["tip"] is None and "point" not in answer and "box" not in answer:
                break  # no answer: the policy goes on by itself with the chunk it already gave
            reply = client.answer(answer["tip"], point=answer.get("point"), box=answer.get("box"))
            print(f"  second pass: {reply['reflection']!r}")
        # the server's execute_steps: its model's [PAST] frame is that many steps before [NOW]
        for action in reply["actions"][: client.metadata.get("execute_steps", len(reply["actions"]))]:
            if robot.execute(action):
                return chunk_index + 1
    return max_chunks


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Execute action chunks from collabvla serve.")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8000)
    parser.add_argument("--api-key", default=None)
    parser.add_argument("--prompt", default=None, help="the instruction (default: the sim task's)")
    parser.add_argument("--task", default=None, help="drive a Collab-Sim env instead of the fake robot")
    parser.add_argument("--variant", default="basic")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-chunks", type=int, default=20)
    args = parser.parse_args(argv)
    with CollabClient(args.host, args.port, api_key=args.api_key) as client:
        side = client.metadata["image_shape"][0]
        if args.task:
            robot: Any = SimRobot(args.task, args.variant, args.seed, side)
            prompt = args.prompt or robot.instruction
        elif args.prompt:
            robot, prompt = FakeRobot(side, client.metadata["proprio_dim"], args.seed), args.prompt
        else:
            parser.error("give --prompt (fake robot) or --task (Collab-Sim)")
        chunks = run_episode(client, robot, prompt, args.max_chunks)
    print(f"done: {chunks} chunk(s) executed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
