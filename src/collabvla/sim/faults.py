"""Injected faults: a gripper that opens while an item is carried (a real failure to diagnose or ask about).

One injector serves both sides: ``run_expert`` (``collabvla collect --fault-fraction P --fault KIND``) injects it
into the scripted expert's executed actions, and the closed-loop evaluator (``collabvla eval --fault KIND``) into
the policy's. The caller says per step whether the robot carries an item (the expert: its gripper is commanded
closed on a transit move; the evaluator: simulator state, an item grasped and lifted); after a few carrying
steps the executed gripper action is forced open for ``DROP_STEPS`` steps, so the item falls.

* ``"drop"``: once. The expert goes on as if it still held the item: the episode fails.
* ``"drop2"``: on two successive carries (the expert re-grasps after the first drop, ``ScriptedExpert``'s
  ``watch_drops``); the third carry is left alone, so the episode can still succeed (the recovery). The expert
  injects both on the same subgoal: the carries after the first drop are re-grasps of that subgoal's item.

And one fault of the expert's own plan, not of its executed actions (``collect --fault miss``; the experts only,
never ``collabvla eval``): ``"miss"``, the first grasp of one subgoal (``MissPlan``, drawn per episode) aims
``MISS_DISTANCE`` short of the item, on the way from where the hand was, as a policy whose reader lost the item
does (docs/benchmark.md, "How the grasps fail"); the expert notices the empty hand as it lifts (``watch_drops``),
opens and grasps again. The episode is a demo of that recovery: the frames of the missed attempt are not imitated
(``Demo.fault_frames``), the ones after it are.

Pure numpy (no simulator import).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from collabvla.sim.names import EXPERT_FAULTS, FAULTS

DROP_STEPS = 6  # control steps the gripper is forced open for a drop
DROP_DELAY = (2, 6)  # a drop starts after this many carrying steps (drawn per drop, low inclusive, high exclusive)
DROPS: dict[str, int] = {"drop": 1, "drop2": 2}  # drops per fault kind
MISS_DISTANCE = (0.03, 0.05)  # metres (low inclusive, high exclusive): how far short of the item a miss aims
RECOVERED = {"drop2": 2, "miss": 1}  # the faults an expert recovers from, with the re-grasps each costs
# control steps a recovered drop costs (noticing, settling, the re-grasp and the carry again: about 20 for the
# Panda expert); a "drop2" episode's step budget grows by this per drop, so the recovery fits in it
REGRASP_STEPS = 30
GRIPPER_OPEN = 1.0


def check_fault(fault: str | None, field_name: str = "fault", allowed: tuple[str, ...] = FAULTS) -> None:
    """Raise ``ValueError`` naming ``field_name`` unless ``fault`` is one of ``allowed`` (the injected ``FAULTS``;
    an expert's: ``EXPERT_FAULTS``) or None."""
    if fault is not None and fault not in allowed:
        raise ValueError(f"{field_name}: expected one of {allowed} or None, got {fault!r}")


def extra_steps(fault: str | None) -> int:
    """Control steps added to an episode's budget for ``fault``: the re-grasps of a recovered one ("drop2",
    "miss"); none for "drop", which the expert does not recover from, nor for no fault."""
    check_fault(fault, allowed=EXPERT_FAULTS)
    return RECOVERED.get(fault or "", 0) * REGRASP_STEPS


@dataclass(frozen=True)
class MissPlan:
    """A ``"miss"`` fault of one episode: the first grasp of subgoal ``subgoal_index`` aims ``distance`` metres
    short of its item, towards where the hand was when the grasp began."""

    subgoal_index: int
    distance: float

    @classmethod
    def draw(cls, subgoals: int, rng: np.random.Generator) -> MissPlan:
        """Which of ``subgoals`` subgoals misses, and by how much, from ``rng``."""
        return cls(int(rng.integers(max(1, subgoals))), float(rng.uniform(*MISS_DISTANCE)))

    def aim(self, item_xy: np.ndarray, hand_xy: np.ndarray) -> np.ndarray:
        """The (x, y) the missed grasp aims at: ``distance`` from the item towards the hand (or along -x when the
        hand is right above it)."""
        away = np.asarray(hand_xy, np.float64) - np.asarray(item_xy, np.float64)
        norm = float(np.linalg.norm(away))
        unit = away / norm if norm > 1e-6 else np.array([-1.0, 0.0])
        return np.asarray(item_xy, np.float64) + self.distance * unit


@dataclass
class DropInjector:
    """Forces the gripper open while carrying, ``drops`` times (see the module docstring).

    ``delays``: carrying steps before each drop. ``injected`` counts the drops started, ``steps`` the control
    steps seen, ``at`` the step at which each drop started.
    """

    delays: tuple[int, ...]
    carrying: int = 0
    left: int = 0
    injected: int = 0
    steps: int = 0
    at: list[int] = field(default_factory=list)

    @classmethod
    def for_fault(cls, fault: str, rng: np.random.Generator) -> DropInjector:
        """The injector of fault kind ``fault``, its delays drawn from ``rng``."""
        check_fault(fault)
        return cls(tuple(int(rng.integers(*DROP_DELAY)) for _ in range(DROPS[fault])))

    @property
    def drops(self) -> int:
        return len(self.delays)

    @property
    def done(self) -> bool:
        """Every drop has been injected (and the last has finished)."""
        return self.injected == self.drops and self.left == 0

    def __call__(self, action: np.ndarray, carrying: bool) -> np.ndarray:
        """The action to execute: ``action``, or a copy with its gripper (last entry) forced open."""
        self.steps += 1
        self.carrying = self.carrying + 1 if carrying else 0
        if self.left == 0 and self.injected < self.drops and self.carrying == self.delays[self.injected]:
            self.left = DROP_STEPS
            self.injected += 1
            self.at.append(self.steps - 1)
        if self.left == 0:
            return action
        self.left -= 1
        out = np.array(action, dtype=np.float32, copy=True)
        out[-1] = GRIPPER_OPEN
        return out
