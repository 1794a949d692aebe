"""Hidden scripts: what an episode really asks for, known to the simulated human and the evaluator only.

Paper Sec. 4 ("Simpler-Collab"): every episode carries a hidden script. The policy sees only the instruction
(which, in ambiguous variants, leaves out what the script knows) and its observations; the script holds the
scene, the objects, the true goal, the ordered subgoals and the facts the human can tell — which object,
which order, where. Saved as JSON with every episode.

Pure Python (no simulator import).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from typing import Any

from collabvla.sim.catalogue import SceneObject

# Relations a subgoal can ask for; each task env decides them from simulator state (CollabSimEnv.subgoal_done).
RELATIONS = ("on", "in", "near", "lifted", "open", "closed")


@dataclass
class Subgoal:
    """One step of the goal: ``object`` must end up ``relation`` ``target`` (target None for lifted/open/closed).

    ``text`` is the short plan string for it ("put the red spoon on the blue cloth"). ``slot`` is an optional
    (dx, dy) offset from the target's centre where the object should go (several items on one cloth).
    ``persistent``: the relation must still hold at the end for the episode to succeed (False for e.g. "lifted").
    """

    relation: str
    object: str
    target: str | None
    text: str
    slot: tuple[float, float] = (0.0, 0.0)
    persistent: bool = True

    def __post_init__(self) -> None:
        if self.relation not in RELATIONS:
            raise ValueError(f"Subgoal.relation must be one of {RELATIONS}, got {self.relation!r}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["slot"] = [float(v) for v in self.slot]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Subgoal:
        return cls(relation=d["relation"], object=d["object"], target=d.get("target"), text=d["text"],
                   slot=tuple(d.get("slot", (0.0, 0.0))), persistent=bool(d.get("persistent", True)))


@dataclass
class Ambiguity:
    """What the instruction leaves out, and where the expert must ask (ambiguous variants only).

    ``kind``: "which" (which object to take), "where" (which target) or "order". ``subgoal_index``: the subgoal
    whose execution needs the answer. ``phase``: "start" (ask before reaching for the object) or "place" (ask
    after grasping, before moving to the target). ``candidates``: the plausible objects' names; ``answer_object``:
    the one the script means. ``question``: what the expert asks; ``answer``: what the simulated human replies.
    """

    kind: str
    subgoal_index: int
    phase: str
    candidates: list[str]
    answer_object: str
    question: str
    answer: str

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Ambiguity:
        return cls(**{k: d[k] for k in ("kind", "subgoal_index", "phase", "candidates", "answer_object",
                                        "question", "answer")})


@dataclass
class HiddenScript:
    """One episode's hidden script (see the module docstring).

    ``facts`` are what the simulated human holds, as short answers keyed by what they answer:
    ``"which_object"``, ``"order"``, ``"where"`` (only the keys that apply to the episode).
    """

    task: str
    variant: str
    seed: int
    robot: str
    scene: str  # a one-line description of the scene
    objects: list[SceneObject]
    goal: str  # the true goal, fully specified
    instruction: str  # what the policy is told
    subgoals: list[Subgoal]
    facts: dict[str, str] = field(default_factory=dict)
    ambiguity: Ambiguity | None = None
    max_steps: int = 120  # the episode's step budget (control steps)

    def __post_init__(self) -> None:
        names = [o.name for o in self.objects]
        if len(set(names)) != len(names):
            raise ValueError(f"HiddenScript.objects: names must be unique, got {names}")
        for sg in self.subgoals:
            for ref in (sg.object, sg.target):
                if ref is not None and ref not in names:
                    raise ValueError(f"HiddenScript.subgoals: {ref!r} is not an object of the scene {names}")
        if not self.subgoals:
            raise ValueError("HiddenScript.subgoals: at least one subgoal is required")

    def object(self, name: str) -> SceneObject:
        for o in self.objects:
            if o.name == name:
                return o
        raise KeyError(f"no object {name!r} in the scene; objects: {[o.name for o in self.objects]}")

    def to_dict(self) -> dict[str, Any]:
        return {
            "task": self.task,
            "variant": self.variant,
            "seed": int(self.seed),
            "robot": self.robot,
            "scene": self.scene,
            "objects": [o.to_dict() for o in self.objects],
            "goal": self.goal,
            "instruction": self.instruction,
            "subgoals": [s.to_dict() for s in self.subgoals],
            "facts": dict(self.facts),
            "ambiguity": self.ambiguity.to_dict() if self.ambiguity else None,
            "max_steps": int(self.max_steps),
        }

    def to_json(self, indent: int | None = 2) -> str:
        return json.dumps(self.to_dict(), indent=indent)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> HiddenScript:
        return cls(
            task=d["task"], variant=d["variant"], seed=int(d["seed"]), robot=d["robot"], scene=d["scene"],
            objects=[SceneObject.from_dict(o) for o in d["objects"]], goal=d["goal"],
            instruction=d["instruction"], subgoals=[Subgoal.from_dict(s) for s in d["subgoals"]],
            facts=dict(d.get("facts", {})),
            ambiguity=Ambiguity.from_dict(d["ambiguity"]) if d.get("ambiguity") else None,
            max_steps=int(d.get("max_steps", 120)),
        )

    @classmethod
    def from_json(cls, text: str) -> HiddenScript:
        return cls.from_dict(json.loads(text))


# ---------------------------------------------------------------------------------------------- place hints
# Words for where a candidate stands among the others, from the robot's point of view (every Collab-Sim robot
# stands at -x facing +x, so its left is +y). Ordered by rising y, or by rising x (distance from the robot).
HINT_SEP = ", the one "  # between the name and the place in a hinted answer
SIDE_WORDS = ("on your right", "in the middle", "on your left")
DEPTH_WORDS = ("nearest to you", "in the middle", "furthest from you")


def place_hint(target: SceneObject, candidates: list[SceneObject]) -> str:
    """Where ``target`` stands among ``candidates`` (itself included), as a person would point it out:
    "on your left" / "in the middle" / "on your right", or by distance when the candidates spread more along
    the robot's line of sight than across it. Empty when there is nothing to tell apart."""
    if len(candidates) < 2:
        return ""
    ys, xs = [c.xy[1] for c in candidates], [c.xy[0] for c in candidates]
    axis, words = (1, SIDE_WORDS) if max(ys) - min(ys) >= max(xs) - min(xs) else (0, DEPTH_WORDS)
    rank = sorted(candidates, key=lambda c: c.xy[axis]).index(target)
    return words[0] if rank == 0 else words[2] if rank == len(candidates) - 1 else words[1]


def with_place_hint(script: HiddenScript) -> HiddenScript:
    """``script`` with the human's answer to its ambiguity saying where the meant object stands as well as
    naming it ("the white drawer, the one on your left"): the short, free-form hint of the paper (Sec. 3.1).
    The same answer goes into ``facts``. Unambiguous scripts come back unchanged."""
    amb = script.ambiguity
    names = {o.name for o in script.objects}
    if amb is None or not {amb.answer_object, *amb.candidates} <= names:
        return script
    hint = place_hint(script.object(amb.answer_object), [script.object(n) for n in amb.candidates])
    if not hint or HINT_SEP in amb.answer:
        return script
    return _with_answer(script, amb.answer_object, f"{amb.answer}{HINT_SEP}{hint}")


def decoy_script(script: HiddenScript) -> HiddenScript:
    """What a *misleading* human believes: ``script`` with its ambiguity resolved to another candidate (the
    next one in the list), named and placed the same way. Only the human's side changes: the episode is still
    scored against the true script. It checks that the actions follow the answer: a policy that uses the hint
    scores below No-Ask with this human, one that ignores it scores the same (``collabvla eval --human
    misleading``). Unambiguous scripts come back unchanged."""
    amb = script.ambiguity
    if amb is None or len(amb.candidates) < 2 or amb.answer_object not in amb.candidates:
        return script
    decoy = amb.candidates[(amb.candidates.index(amb.answer_object) + 1) % len(amb.candidates)]
    plain = amb.answer.split(HINT_SEP)[0].replace(amb.answer_object, decoy)
    hinted = HINT_SEP in amb.answer
    script = _with_answer(script, decoy, plain)
    return with_place_hint(script) if hinted else script


def _with_answer(script: HiddenScript, answer_object: str, answer: str) -> HiddenScript:
    """``script`` whose ambiguity is answered by ``answer`` (naming ``answer_object``), in ``facts`` too."""
    amb = script.ambiguity
    facts = {k: (answer if v == amb.answer else v) for k, v in script.facts.items()}
    return replace(script, ambiguity=replace(amb, answer_object=answer_object, answer=answer), facts=facts)
