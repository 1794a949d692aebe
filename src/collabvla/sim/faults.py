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

Pure numpy (no simulator import).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from collabvla.sim.names import FAULTS

DROP_STEPS = 6  # control steps the gripper is forced open for a drop
DROP_DELAY = (2, 6)  # a drop starts after this many carrying steps (drawn per drop, low inclusive, high exclusive)
DROPS: dict[str, int] = {"drop": 1, "drop2": 2}  # drops per fault kind
# control steps a recovered drop costs (noticing, settling, the re-grasp and the carry again: about 20 for the
# Panda expert); a "drop2" episode's step budget grows by this per drop, so the recovery fits in it
REGRASP_STEPS = 30
GRIPPER_OPEN = 1.0


def check_fault(fault: str | None, field_name: str = "fault") -> None:
    """Raise ``ValueError`` naming ``field_name`` unless ``fault`` is one of ``FAULTS`` or None."""
    if fault is not None and fault not in FAULTS:
        raise ValueError(f"{field_name}: expected one of {FAULTS} or None, got {fault!r}")


def extra_steps(fault: str | None) -> int:
    """Control steps added to an episode's budget for ``fault``: the re-grasps of a recoverable one ("drop2");
    none for "drop", which the expert does not recover from, nor for no fault."""
    check_fault(fault)
    return DROPS[fault] * REGRASP_STEPS if fault == "drop2" else 0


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
