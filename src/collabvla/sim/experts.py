"""Scripted experts: the demonstrators of Collab-Sim and the ``run_expert`` API.

An expert reads privileged simulator state (object poses) and the hidden script, and emits, per control
step, an action plus what the training data needs: the current subgoal as a short plan string and, in
ambiguous variants, an *ask event* at the decision point — a question, and the simulated human's answer
taken from the script — after which it acts on the answer (it parses the answer; it does not peek).

Writing an expert: subclass :class:`ScriptedExpert` and write :meth:`ScriptedExpert.solve`, a generator
that yields commands — :class:`Move` (go to a point, gripper open/closed), :class:`Hold` (stay for a few
steps) and :class:`Ask` (``answer = yield Ask(...)`` gets the human's reply). The base turns commands into
end-effector-delta actions (``pd_ee_delta_pos`` + gripper: ``[dx, dy, dz, g]``, each in [-1, 1], 1 = 0.1 m;
g = 1 open, -1 closed). A robot with another action layout overrides :meth:`ScriptedExpert.compose_action`
and ``noise_mask``.

``run_expert(task, variant, seed, ...)`` plays one episode and returns an
:class:`~collabvla.sim.episode.EpisodeRecord`. It records the clean expert action while executing a slightly
noisy one (Gaussian, ``action_noise`` in action units, on the motion dimensions only), so the demos show
recoveries from small errors (a learnability probe needed this: without recoveries a cloned policy drifts).
Steps that grasp, release or ask (``Hold`` / ``Ask``) and the final approach of a grasp or placement
(``Move(noisy=False)``) are executed without noise: a jolt there drops the item beside its place.
"""

from __future__ import annotations

from collections.abc import Generator
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from collabvla.sim.episode import EpisodeRecord, StepRecord
from collabvla.sim.faults import (  # noqa: F401 (DROP_STEPS re-exported)
    DROP_STEPS,
    DROPS,
    DropInjector,
    MissPlan,
    check_fault,
    extra_steps,
)
from collabvla.sim.human import SimulatedHuman
from collabvla.sim.names import EXPERT_FAULTS, FAULTS, MISS_TASKS, REPLANNING_TASKS  # noqa: F401 (FAULTS: re-exported)

GRIPPER_OPEN, GRIPPER_CLOSED = 1.0, -1.0
ACTION_SCALE = 0.1  # metres per unit action (pd_ee_delta_pos)
DEFAULT_ACTION_NOISE = 0.1


class ItemDropped(Exception):
    """Thrown into an expert's :meth:`ScriptedExpert.solve` when the item it carries is no longer in the hand
    (``watch_drops``): the generator catches it and re-plans the subgoal (re-grasps)."""

    def __init__(self, item: str, subgoal_index: int, failures: int) -> None:
        super().__init__(f"dropped the {item} (subgoal {subgoal_index}, failure {failures})")
        self.item, self.subgoal_index, self.failures = item, subgoal_index, failures


@dataclass
class Move:
    """Go to ``target`` (world xyz, the tool centre point) with the gripper at ``gripper``.

    Done when within ``tol`` metres, or after ``max_steps`` steps (then the expert goes on from wherever it is).
    ``noisy``: whether ``run_expert`` may perturb it (transit moves yes; the last centimetres of a grasp or a
    placement no).
    """

    target: np.ndarray
    gripper: float
    plan: str
    subgoal_index: int
    tol: float = 0.01
    max_steps: int = 30
    noisy: bool = True
    carrying: str | None = None  # the item the gripper holds on this move (watched for drops)


@dataclass
class Hold:
    """Stay where the target was, gripper at ``gripper``, for ``steps`` steps (to close or open the gripper)."""

    gripper: float
    steps: int
    plan: str
    subgoal_index: int


@dataclass
class Ask:
    """Ask the human ``question`` (one recorded step with a still robot); ``yield`` returns the answer."""

    question: str
    plan: str
    subgoal_index: int


@dataclass
class ExpertStep:
    """What an expert emits at one control step."""

    action: np.ndarray
    plan: str
    subgoal_index: int
    ask: bool = False
    question: str | None = None
    answer: str | None = None
    noisy: bool = True  # whether run_expert may perturb the executed action (not while grasping/releasing)
    failures: int = 0  # failures of this subgoal the expert has noticed so far (0: its first attempt)


Command = Move | Hold | Ask


class ScriptedExpert:
    """Base of the experts: drives a :meth:`solve` generator of commands (see the module docstring)."""

    gain: float = 1.0  # proportional gain from position error to action
    action_scale: float = ACTION_SCALE
    # Top speed of the tool centre point (metres per control step); None: only the action bound limits it.
    # A speed limit makes transit moves long runs of one steady action instead of a jump of two or three
    # saturated steps, which is what a learned policy can imitate (docs/sim.md, "Expert speed").
    max_speed: float | None = None
    noise_mask: tuple[float, ...] = (1.0, 1.0, 1.0, 0.0)
    settle_steps: int = 5  # still steps after the last command, for the last object to come to rest
    # whether solve() catches ItemDropped and re-grasps (run_expert refuses fault="drop2" for experts without)
    replans_drops: bool = False
    # whether solve() notices an empty hand after a grasp and grasps again (fault="miss"; every expert that
    # re-plans drops does)
    recovers_misses: bool = False

    def __init__(self, env, human: SimulatedHuman) -> None:
        self.env = env  # the unwrapped CollabSimEnv
        self.human = human
        self.script = env.hidden_script
        self._gen: Generator[Command, Any, None] = self.solve()
        self._cmd: Command | None = None
        self._cmd_steps = 0
        self._target: np.ndarray = env.tcp_position()
        self._gripper = GRIPPER_OPEN
        self._pending_answer: Any = None
        self._last_plan, self._last_index = "", 0
        self.finished = False
        self.watch_drops = False  # notice drops on carrying moves (run_expert sets it for "drop2" and "miss")
        self.miss: MissPlan | None = None  # fault="miss": the grasp that aims short of its item (run_expert)
        self._missed = False  # that grasp has been planned
        self.failures: dict[int, int] = {}  # subgoal index -> noticed failures
        self.failure_events: list[dict[str, Any]] = []  # one per noticed failure: subgoal_index, attempt, object

    # -------------------------------------------------------------- what a family writes
    def solve(self) -> Generator[Command, Any, None]:
        raise NotImplementedError(f"{type(self).__name__} must implement solve()")

    def compose_action(self, delta: np.ndarray, gripper: float) -> np.ndarray:
        """The robot action for a desired tool-centre-point displacement ``delta`` (metres) and gripper."""
        delta = np.asarray(delta, dtype=np.float64)
        norm = float(np.linalg.norm(delta))
        if self.max_speed is not None and norm > self.max_speed:
            delta = delta * (self.max_speed / norm)
        a = np.clip(self.gain * delta / self.action_scale, -1.0, 1.0)
        return np.array([a[0], a[1], a[2], gripper], dtype=np.float32)

    # -------------------------------------------------------------- helpers for solve()
    def miss_offset(self, subgoal_index: int, item: str) -> np.ndarray:
        """(3,) world offset to add to a grasp of ``item`` for subgoal ``subgoal_index``: zeros, except for the
        first grasp of the subgoal ``self.miss`` names (fault="miss"), which then aims short of the item
        (``MissPlan.aim``, from where the hand is now). An expert that supports "miss" adds it to its grasp points."""
        if self.miss is None or self._missed or subgoal_index != self.miss.subgoal_index:
            return np.zeros(3)
        self._missed = True
        item_xy = self.env.object_position(item)[:2]
        aim = self.miss.aim(item_xy, self.env.tcp_position()[:2])
        return np.array([aim[0] - item_xy[0], aim[1] - item_xy[1], 0.0])

    @staticmethod
    def resolve_answer(answer: str | None, candidates: list[str]) -> str:
        """The candidate object an answer names: the one whose name, or failing that whose colour, it mentions."""
        text = (answer or "").lower()
        named = [c for c in candidates if c.lower() in text]
        if len(named) == 1:
            return named[0]
        by_colour = [c for c in candidates if c.split()[0].lower() in text.split()]
        if len(by_colour) == 1:
            return by_colour[0]
        raise ValueError(f"the answer {answer!r} does not single out one of {candidates}")

    # -------------------------------------------------------------- the driver
    def _next_command(self, dropped: ItemDropped | None = None) -> Command | None:
        if self.finished:
            return None
        try:
            if dropped is not None:
                cmd = self._gen.throw(dropped)
            elif self._pending_answer is not None:
                answer, self._pending_answer = self._pending_answer, None
                cmd = self._gen.send(answer)
            else:
                cmd = next(self._gen)
        except StopIteration:
            self.finished = True
            # stay still a few steps so the last placed object settles (success needs it at rest)
            cmd = Hold(self._gripper, self.settle_steps, self._last_plan, self._last_index)
        self._cmd_steps = 0
        self._last_plan, self._last_index = cmd.plan, cmd.subgoal_index
        return cmd

    def _dropped(self, cmd: Command) -> bool:
        """Whether ``cmd`` carries an item that simulator state says is no longer in the hand."""
        return (
            self.watch_drops
            and isinstance(cmd, Move)
            and cmd.carrying is not None
            and not self.env.object_in_hand(cmd.carrying)
        )

    def _notice_drop(self, cmd: Move) -> Command | None:
        """Count the failure of ``cmd``'s subgoal and let solve() re-plan it; the command it re-plans with."""
        i = cmd.subgoal_index
        self.failures[i] = self.failures.get(i, 0) + 1
        self.failure_events.append({"subgoal_index": i, "attempt": self.failures[i], "object": cmd.carrying})
        return self._next_command(ItemDropped(str(cmd.carrying), i, self.failures[i]))

    def _step(self, action: np.ndarray, cmd: Command, **kw: Any) -> ExpertStep:
        failures = self.failures.get(cmd.subgoal_index, 0)
        return ExpertStep(action, cmd.plan, cmd.subgoal_index, failures=failures, **kw)

    def act(self) -> ExpertStep | None:
        """The next step's action and annotations, or None when the expert has finished."""
        for _ in range(1000):  # skip commands that are already satisfied
            if self._cmd is None:
                self._cmd = self._next_command()
                if self._cmd is None:
                    return None
            cmd = self._cmd
            if self._dropped(cmd):
                self._target = self.env.tcp_position()  # re-plan from where the hand is
                self._cmd = self._notice_drop(cmd)
                if self._cmd is None:
                    return None
                continue
            if isinstance(cmd, Ask):
                answer = self.human.answer(cmd.question, None)
                self._pending_answer = answer if answer is not None else ""
                self._cmd = None
                action = self.compose_action(np.zeros(3), self._gripper)
                return self._step(action, cmd, ask=True, question=cmd.question, answer=answer, noisy=False)
            if isinstance(cmd, Hold):
                if self._cmd_steps >= cmd.steps:
                    self._cmd = None
                    continue
                self._cmd_steps += 1
                self._gripper = cmd.gripper
                delta = self._target - self.env.tcp_position()
                return self._step(self.compose_action(delta, cmd.gripper), cmd, noisy=False)
            # Move
            delta = np.asarray(cmd.target, dtype=np.float64) - self.env.tcp_position()
            if np.linalg.norm(delta) < cmd.tol or self._cmd_steps >= cmd.max_steps:
                self._target = np.asarray(cmd.target, dtype=np.float64)
                self._cmd = None
                continue
            self._cmd_steps += 1
            self._gripper = cmd.gripper
            return self._step(self.compose_action(delta, cmd.gripper), cmd, noisy=cmd.noisy)
        raise RuntimeError(f"{type(self).__name__}: more than 1000 commands in one step")


# ------------------------------------------------------------------ running experts
class Prefix(Protocol):
    """Someone else's first steps of an episode, before the expert takes over (``run_expert(prefix=...)``).

    ``max_steps``: the most env steps it may take (the episode's step budget grows by as many). Called with the
    gymnasium env just reset, its first observation and the episode seed; steps the env itself and returns the
    last observation and the number of steps it took. It should stop while the expert can still start
    (:func:`startable`: no item in the hand, no subgoal done); ``run_expert`` fails the episode where it did not."""

    max_steps: int

    def __call__(self, env: Any, obs: dict, seed: int) -> tuple[dict, int]: ...


def startable(base: Any) -> bool:
    """Whether an expert can take over the unwrapped env ``base`` as it is (``Prefix``): no item in the hand and
    no subgoal done (the experts plan from the first subgoal with an empty hand)."""
    return base.carried_object() is None and int(base.evaluate()["subgoals_done"][0]) == 0


@dataclass
class _Cache:
    envs: dict[tuple[str, str, int, bool], Any] = field(default_factory=dict)


_CACHE = _Cache()


def _env_for(task: str, variant: str, image_size: int, wrist_camera: bool = False):
    """One env per (task, variant, image size, wrist camera or not) per process, reused across episodes
    (creation takes seconds)."""
    key = (task, variant, image_size, bool(wrist_camera))
    if key not in _CACHE.envs:
        from collabvla.sim import make

        _CACHE.envs[key] = make(task, variant=variant, image_size=image_size, wrist_camera=bool(wrist_camera))
    return _CACHE.envs[key]


def close_cached_envs() -> None:
    """Close the envs ``run_expert`` keeps for reuse."""
    for env in _CACHE.envs.values():
        env.close()
    _CACHE.envs.clear()


def run_expert(
    task: str,
    variant: str,
    seed: int,
    image_size: int = 64,
    action_noise: float = DEFAULT_ACTION_NOISE,
    reuse_env: bool = True,
    fault: str | None = None,
    prefix: Prefix | None = None,
    wrist_camera: bool = False,
) -> EpisodeRecord:
    """Play one expert episode of ``task``/``variant`` with episode seed ``seed``; return its record.

    ``variant`` may be ``"mix"``: the record's ``variant`` is then the concrete one drawn from the seed.
    ``action_noise``: std of the Gaussian noise added to the executed (not the recorded) motion actions.
    ``reuse_env``: keep the env for the next call in this process (creating one takes seconds).
    Deterministic given its arguments. Failed episodes come back with ``success=False``; never raises for them.
    ``fault="drop"`` injects a real failure: after a few steps of carrying an item (gripper closed, moving), the
    executed gripper action is forced open for ``DROP_STEPS`` steps, so the item falls; the expert goes on as if
    it still held it. The recorded actions are the executed ones (a failure trajectory, not a demo to imitate).
    ``fault="drop2"`` (a repeated failure, ``collabvla.sim.faults``): the item is dropped on two successive carries
    of the same subgoal; the expert notices each drop from simulator state and re-grasps, and its third carry is
    fault-free. Each step's ``failures`` and the record's ``failures`` say where the drops were noticed. Only
    the families of ``REPLANNING_TASKS`` can re-plan; the others raise ``ValueError``.
    ``fault="miss"`` (the expert's own fault, ``collabvla.sim.faults.MissPlan``; the same families): the first grasp
    of one subgoal aims 3-5 cm short of its item and closes on nothing; the expert notices the empty hand as it
    lifts (a failure, counted as a drop's), opens and grasps again. The recorded actions are the commanded ones, as
    in a clean demo: the episode is a recovery to imitate, its missed attempt left out (``Demo.fault_frames``).
    ``prefix`` (a :class:`Prefix`, e.g. a learned policy: ``collabvla.eval.takeover``) plays the first steps; the
    expert takes over from the state it left and only the expert's steps are recorded (``takeover_step``: how
    many steps the prefix took). A prefix that leaves an item in the hand or a subgoal done (``startable``) gets
    a failed record without steps: the expert does not play. Not with ``fault``.
    ``wrist_camera``: also render the camera on the gripper (``collabvla.sim.make(wrist_camera=True)``) and record
    its frame in each step's ``wrist_image`` (else None); a step then takes about twice as long to render.
    """
    from collabvla.sim.tasks import family_module

    if not isinstance(seed, int | np.integer):
        raise ValueError(f"seed must be an int, got {seed!r}")
    if action_noise < 0:
        raise ValueError(f"action_noise must be >= 0, got {action_noise}")
    check_fault(fault, allowed=EXPERT_FAULTS)
    if prefix is not None and fault is not None:
        raise ValueError("run_expert: prefix and fault do not go together (the injected drops assume the expert's "
                         "own carries from the first step)")
    module = family_module(task)
    if fault == "drop2" and not module.EXPERT.replans_drops:
        raise ValueError(
            f"fault: 'drop2' needs an expert that re-grasps a dropped item: {task!r} has none; "
            f"families that can: {', '.join(REPLANNING_TASKS)}"
        )
    if fault == "miss" and not module.EXPERT.recovers_misses:
        raise ValueError(
            f"fault: 'miss' needs an expert that grasps again after a missed grasp: {task!r} has none; "
            f"families that can: {', '.join(MISS_TASKS)}"
        )
    from collabvla.sim.env import WRIST_CAMERA

    env = _env_for(task, variant, image_size, wrist_camera) if reuse_env else None
    if env is None:
        from collabvla.sim import make

        env = make(task, variant=variant, image_size=image_size, wrist_camera=bool(wrist_camera))
    try:
        budget = extra_steps(fault) + (prefix.max_steps if prefix is not None else 0)
        obs, info = env.reset(seed=int(seed), options={"extra_steps": budget})
        taken = None
        if prefix is not None:
            obs, taken = prefix(env, obs, int(seed))
        base = env.unwrapped
        script = base.hidden_script
        if prefix is not None and not startable(base):  # the expert's plan would be wrong here: it does not play
            return EpisodeRecord(task=task, variant=script.variant, seed=int(seed), instruction=script.instruction,
                                 script=script.to_dict(), steps=[], success=False, subgoal_fraction=0.0,
                                 fps=int(base.control_freq), robot=script.robot, takeover_step=taken)
        human = SimulatedHuman(script)
        expert = module.EXPERT(base, human)
        expert.watch_drops = fault in ("drop2", "miss")
        rng = np.random.default_rng([int(seed), 0xA11CE])
        if fault == "miss":
            expert.miss = MissPlan.draw(len(script.subgoals), np.random.default_rng([int(seed), 0x1155]))
        mask = np.asarray(expert.noise_mask, dtype=np.float32)
        steps: list[StepRecord] = []
        names = [o.name for o in script.objects]
        inject = DropInjector.for_fault(fault, rng) if fault in DROPS else None
        faulted_subgoal: int | None = None  # "drop2": both drops on the subgoal of the first
        while True:
            out = expert.act()
            if out is None:
                break
            noise = rng.normal(0.0, action_noise, size=out.action.shape).astype(np.float32) * mask
            if not out.noisy:
                noise[:] = 0.0
            executed = np.clip(out.action + noise, -1.0, 1.0)
            if inject is not None:  # the injected fault: the gripper opens while carrying
                carrying = out.action[-1] <= GRIPPER_CLOSED + 1e-6 and out.noisy
                carrying = carrying and faulted_subgoal in (None, out.subgoal_index)
                executed = inject(executed, carrying)
                if inject.injected and faulted_subgoal is None:
                    faulted_subgoal = out.subgoal_index
            recorded = executed if inject is not None else out.action  # a miss is the expert's own command
            steps.append(
                StepRecord(
                    image=obs["image"],
                    proprio=obs["proprio"],
                    action=recorded.astype(np.float32),
                    plan=out.plan,
                    subgoal_index=out.subgoal_index,
                    ask=out.ask,
                    question=out.question,
                    answer=out.answer,
                    object_boxes=base.object_boxes(names),
                    failures=out.failures,
                    wrist_image=obs.get("wrist_image"),
                    wrist_object_boxes=base.object_boxes(names, WRIST_CAMERA) if base.wrist_camera else None,
                )
            )
            obs, _, terminated, truncated, info = env.step(executed)
            if terminated or truncated:
                break
        return EpisodeRecord(
            task=task,
            variant=script.variant,
            seed=int(seed),
            instruction=script.instruction,
            script=script.to_dict(),
            steps=steps,
            success=bool(info["success"]),
            subgoal_fraction=float(info["subgoal_fraction"]),
            fps=int(base.control_freq),
            robot=script.robot,
            fault=fault,
            failures=[{**event, "step": step} for event, step in _noticed(expert.failure_events, steps)],
            takeover_step=taken,
        )
    finally:
        if not reuse_env:
            env.close()


def _noticed(events: list[dict[str, Any]], steps: list[StepRecord]) -> list[tuple[dict[str, Any], int]]:
    """Each noticed failure with the first recorded step that counts it (the step just after the drop)."""
    out = []
    for event in events:
        i, n = event["subgoal_index"], event["attempt"]
        first = next((t for t, s in enumerate(steps) if s.subgoal_index == i and s.failures >= n), len(steps))
        out.append((event, first))
    return out
