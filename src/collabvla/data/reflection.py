"""Context Reflection: the reflection-enriched stage-2 data (paper Sec. 3.2, "Reflection-Enriched Tuning").

Each sample is ``{observation sequence ([PAST], [NOW]), instruction, action trace, reflection, ask}``; the
reflection explains the observations and diagnoses uncertainty or failure. Kinds (source names
``context_reflection/<kind>``), each built from the demos and their hidden scripts:

====================  ===  ==================================================================================
kind                  ask  what
====================  ===  ==================================================================================
shuffled               0   (i) [PAST] is a *later* frame of the same episode: order broken; go by [NOW]
irrelevant             0   (i) [PAST] is a frame of another episode; ignore it
ambiguity              1   (ii) the goal names only the category and the scene has several such objects -
                           already there, or a recoloured copy of the object pasted into the frames; the
                           reflection is the question
ambiguity_tip          0   the same case with the human's answer as ``<HumanTip>``: a reflection using it
unambiguous            0   the category-only goal with one such object in the scene: no need to ask
perturbed_action       0   (iii) the robot moved the wrong way ([PAST] later than [NOW] within one motion);
                           the action trace is the expert's chunk with its motion reversed plus noise
perturbed_goal         0   (iii) the goal names another object than the one held / carried to: diagnose
real_ask               1   the expert's real ask event of an ambiguous episode (question phrased variously)
tip                    0   the frames at and right after it, with the human's answer as tip, ask 0
real_failure           0   an episode that failed (``collabvla/success`` false): what is not done yet, retry
retry                  0   just after a subgoal's *first* noticed failure (an injected "drop2" fault, or a
                           "miss" demo's missed grasp): say what fell or was missed and retry on one's own
repeated_failure       1   just after the *second* failure of the same subgoal: the reflection is the question
                           ("I dropped the carrot twice. How should I grasp it?")
repeated_failure_tip   0   the same frame with the human's corrective hint as
                           ``<HumanTip>`` (``sim.human.corrective_hint``); its action trace is the recovery
====================  ===  ==================================================================================

Actions: CR samples carry the (possibly perturbed) action trace of the observations, not a target; stage 2
never trains the DiT on them (paper Sec. 3.4: the action model is frozen). ``real_failure`` uses the failed
episodes a dataset has (``collabvla collect --fault-fraction P``: injected drops). The failure kinds read where a
subgoal failed from the per-frame annotation the expert wrote (``Demo.failures``, ``collect --fault drop2``):
frames within ``DataConfig.failure_window`` of a failure's onset; the paper's model "proactively solicits human
guidance when confronted with uncertainty or repeated failure" (Sec. 1), so one failure is retried alone (ask 0)
and a second one of the same subgoal is asked about (ask 1). Those repeated-failure frames are left out of the
other kinds, whose ask 0 would contradict them.

Every maker is a pure function of (demos, demo, frame, rng); the random choices that an ask sample and its
tip partner must share (which colour is pasted where) come from ``ctx.rng`` keyed by demo and frame only.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from collabvla.data.demos import HOLDING, REACHING, Context, Demo, ImageRef, Paste, Recipe
from collabvla.data.goals import find_mentions, usable_box
from collabvla.data.phrasing import clause, number_word, say
from collabvla.data.rationales import with_place
from collabvla.sim.catalogue import CATEGORIES, COLOURS
from collabvla.sim.human import corrective_hint

PREFIX = "context_reflection/"
MIN_MASK_FILL = 0.3  # a pasted copy needs at least this share of its box to be the object

# ------------------------------------------------------------------------------------------ phrasings
SHUFFLED = (
    "The previous frame does not match; next I will {plan}.",
    "Frames out of order. Then: {plan}.",
    "The previous frame is later. I see: {plan}.",
)
IRRELEVANT = (
    "The previous frame is not this task. I see: {plan}.",
    "The previous frame does not match this scene; {plan}.",
    "Another scene before. Next I will {plan}.",
)
BACKWARDS = (
    "I moved back. Next I will {plan}.",
    "Wrong way. Then: {plan}.",
    "I moved away from the {ref}; {plan}.",
)
WRONG_HELD = (
    "I have the {held}, but the target is the {want}.",
    "The target is the {want}, not the {held}.",
)
WRONG_TARGET = (
    "The target is the {want}, not the {have}.",
    "Not the {have}: the target is the {want}.",
)
FAILED = (
    "The {object} is not {relation} the {target}; retry.",
    "Not done: {plan}. Retry.",
    "That failed. Then: {plan}.",
)
QUESTION_WHICH = (
    "Which {cat} should I {verb}: the {options}?",
    "Which {cat}, the {options}?",
    "There are {n} {cat}s. Which one should I {verb}?",
)
# what a "which" question asks to do with the object, by the relation of the subgoal it decides
WHICH_VERBS = {"open": "open", "closed": "close"}
DEFAULT_WHICH_VERB = "pick up"
QUESTION_WHERE = (
    "Which {cat} should I put it {prep}: the {options}?",
    "Which {cat}, the {options}?",
    "Where should I put the {item}: the {options}?",
)
TIP_WHICH = ("the {name}", "{name}", "the {colour} one", "{colour}")
TIP_WHERE = ("{prep} the {name}", "the {name}", "the {colour} one")
USE_TIP = (
    "OK, the {name}: {plan}.",
    "Use the {name}: {plan}.",
    "The human says the {name}; {plan}.",
)
UNAMBIGUOUS = (
    "Only one {cat}: {plan}.",
    "There is one {cat}; {plan}.",
)
RETRY = (
    "I dropped the {object}; {plan} again.",
    "The {object} fell. Retry: {plan}.",
    "Dropped it. Again: {plan}.",
)
MISSED = (  # the retry after a missed grasp (a "miss" demo): the hand closed beside the item
    "I missed the {object}; {plan} again.",
    "The gripper closed on nothing. Retry: {plan}.",
    "Missed it. Open and again: {plan}.",
)
REPEATED_FAILURE = (  # each says "twice", "again" or "failed": what the scripted human recognises
    "I dropped the {object} twice. How should I grasp it?",
    "The {object} fell again. How do I hold it?",
    "I failed twice to carry the {object}. Can you help?",
)
USE_HINT = (
    "OK, as you say: {plan}.",
    "With your hint: {plan}.",
    "The human says how; {plan}.",
)

def _options(names: list[str]) -> str:
    return " or the ".join(names)


# ------------------------------------------------------------------------------------------ scene helpers
def object_info(demo: Demo, name: str) -> dict | None:
    for o in demo.objects:
        if o["name"] == name:
            return o
    return None


def same_category(demo: Demo, name: str) -> list[str]:
    """Names of the scene objects with the category of ``name`` (itself included), in script order."""
    me = object_info(demo, name)
    if me is None or "category" not in me:
        return [name]
    return [o["name"] for o in demo.objects if o.get("category") == me["category"]]


def _referent(demo: Demo, t: int) -> tuple[str, str] | None:
    """(object name, "which"/"where") the frame's decision is about: the item while reaching, the target
    while holding it. None without a script."""
    sg = demo.subgoal(t)
    if sg is None:
        return None
    if demo.phase[t] == REACHING:
        return sg["object"], "which"
    if demo.phase[t] == HOLDING and sg.get("target"):
        return sg["target"], "where"
    return None


def _goal_with(demo: Demo, t: int, name: str, replacement: str) -> str | None:
    """The instruction (or, when it does not name ``name``, the subgoal text) with ``name`` replaced."""
    sg = demo.subgoal(t)
    for text in (demo.instruction, sg["text"] if sg else ""):
        mentions = [m for m in find_mentions(text, [name]) if m[2] == name]
        if mentions:
            start, end, _ = mentions[0]
            return text[:start] + replacement + text[end:]
    return None


def _category(demo: Demo, name: str) -> str | None:
    info = object_info(demo, name)
    return None if info is None else info.get("category")


# ------------------------------------------------------------------------------------------ pasted copies
def object_mask(frame: np.ndarray, box: tuple[int, int, int, int], threshold: float = 100.0) -> np.ndarray:
    """Pixels of ``box`` that differ (summed over RGB) by more than ``threshold`` from the median colour of a
    2-px ring just outside the box: the object, not the table around it."""
    x0, y0, x1, y1 = box
    h, w = frame.shape[:2]
    outer = frame[max(0, y0 - 2) : min(h, y1 + 2), max(0, x0 - 2) : min(w, x1 + 2)].astype(np.float32)
    ring = np.ones(outer.shape[:2], bool)
    ring[y0 - max(0, y0 - 2) : y1 - max(0, y0 - 2), x0 - max(0, x0 - 2) : x1 - max(0, x0 - 2)] = False
    patch = frame[y0:y1, x0:x1].astype(np.float32)
    if not ring.any():
        return np.ones(patch.shape[:2], bool)
    ref = np.median(outer[ring], axis=0)
    return np.abs(patch - ref).sum(-1) > threshold


def apply_paste(frame: np.ndarray, paste: Paste) -> np.ndarray:
    """``frame`` with the object of ``paste.box`` copied to ``paste.at``, recoloured to ``paste.rgb``."""
    x0, y0, x1, y1 = paste.box
    mask = object_mask(frame, paste.box)
    patch = frame[y0:y1, x0:x1].astype(np.float32)
    shade = patch.mean(-1, keepdims=True) / max(float(patch[mask].mean()) if mask.any() else 1.0, 1.0)
    recoloured = np.clip(shade * np.asarray(paste.rgb, np.float32), 0, 255).astype(np.uint8)
    out = frame.copy()
    ax, ay = paste.at
    region = out[ay : ay + (y1 - y0), ax : ax + (x1 - x0)]
    region[mask] = recoloured[mask]
    return out


def free_spots(boxes, size: int, w: int, h: int, step: int = 2) -> list[tuple[int, int]]:
    """Top-left corners (on a ``step`` grid) where a w x h box overlaps none of ``boxes`` (grown by 1 px)."""
    taken = np.zeros((size + 1, size + 1), np.int32)
    for b in boxes:
        x0, y0, x1, y1 = (int(np.clip(v, 0, size)) for v in (b[0] - 1, b[1] - 1, b[2] + 1, b[3] + 1))
        taken[y0 + 1 : y1 + 1, x0 + 1 : x1 + 1] = 1
    area = taken.cumsum(0).cumsum(1)  # summed-area table: occupied pixels in any window
    ys, xs = np.arange(0, size - h + 1, step), np.arange(0, size - w + 1, step)
    y, x = np.meshgrid(ys, xs, indexing="ij")
    inside = area[y + h, x + w] - area[y, x + w] - area[y + h, x] + area[y, x]
    return [(int(a), int(b)) for b, a in zip(y[inside == 0], x[inside == 0], strict=True)]


def plan_paste(demo: Demo, t: int, name: str, rng: np.random.Generator) -> tuple[Paste, str] | None:
    """Where to paste a recoloured copy of ``name`` in frame ``t`` (clear of every object), and its colour."""
    if demo.boxes is None:
        return None
    size = demo.frames.shape[1]
    box = demo.boxes[t].get(name)
    if not usable_box(box, size):
        return None
    x0, y0, x1, y1 = (max(0, int(box[0])), max(0, int(box[1])), min(size, int(box[2])), min(size, int(box[3])))
    if object_mask(demo.frames[t], (x0, y0, x1, y1)).mean() < MIN_MASK_FILL:
        return None  # too little of the box is the object (thin, occluded, or like the table)
    others = [b for k, b in demo.boxes[t].items() if k != name]
    if any(b[0] < x1 and b[2] > x0 and b[1] < y1 and b[3] > y0 for b in others):
        return None  # another object lies on or across it: its copy would carry that object along
    w, h = x1 - x0, y1 - y0
    spots = free_spots(demo.boxes[t].values(), size, w, h)
    if not spots:
        return None
    category = _category(demo, name)
    used = {o.get("colour") for o in demo.objects if o.get("category") == category}
    palette = list(CATEGORIES[category].colours) if category in CATEGORIES else list(COLOURS)
    colours = [c for c in palette if c not in used] or [c for c in COLOURS if c not in used]
    if not colours:
        return None
    colour = colours[int(rng.integers(len(colours)))]
    rgb = tuple(int(round(v * 255)) for v in COLOURS[colour][:3])
    at = spots[int(rng.integers(len(spots)))]
    return Paste((x0, y0, x1, y1), at, rgb), colour  # type: ignore[arg-type]


# ------------------------------------------------------------------------------------------ the kinds
@dataclass(frozen=True)
class Kind:
    """One Context Reflection kind: its ask label, where it can be made, and how."""

    name: str
    ask: int
    candidates: Callable[[Context], list[tuple[int, int]]]
    make: Callable[[Context, int, int, np.random.Generator], Recipe | None]

    @property
    def source(self) -> str:
        return PREFIX + self.name


def _all_frames(ctx: Context, ok: Callable[[Demo, int], bool]) -> list[tuple[int, int]]:
    """The frames where ``ok`` holds, except those just after a repeated failure (``repeated_failure``'s)."""
    return [
        (d, t)
        for d, demo in enumerate(ctx.demos)
        for t in sorted(set(range(demo.length)) - set(failure_frames(demo, 2, ctx.data.failure_window)))
        if ok(demo, t)
    ]


def _recipe(kind: str, ctx: Context, d: int, t: int, goal: str, reflection: str, ask: int, **kw) -> Recipe:
    kw.setdefault("past", ctx.past(d, t))
    if "human_tip" not in kw and goal == ctx.demos[d].instruction:  # answers given earlier stay in the goal
        kw["human_tip"] = tips_before(ctx.demos[d], t)
    return Recipe(PREFIX + kind, d, t, goal, reflection, ask, **kw)


# (i) shuffled and irrelevant past frames
def _shuffled_candidates(ctx: Context) -> list[tuple[int, int]]:
    gap = ctx.data.shuffle_min_gap
    return _all_frames(ctx, lambda demo, t: t + gap < demo.length and not demo.ask[t])


def _make_shuffled(ctx: Context, d: int, t: int, rng: np.random.Generator) -> Recipe:
    demo = ctx.demos[d]
    u = int(rng.integers(t + ctx.data.shuffle_min_gap, demo.length))
    text = say(rng, SHUFFLED, plan=clause(demo.plans[t]))
    return _recipe("shuffled", ctx, d, t, demo.instruction, text, 0, past=ImageRef(d, u), info={"past_t": u})


def _irrelevant_candidates(ctx: Context) -> list[tuple[int, int]]:
    if len({demo.key for demo in ctx.demos}) < 2:
        return []
    return _all_frames(ctx, lambda demo, t: not demo.ask[t])


def _make_irrelevant(ctx: Context, d: int, t: int, rng: np.random.Generator) -> Recipe:
    demo = ctx.demos[d]
    others = [e for e, other in enumerate(ctx.demos) if other.key != demo.key]
    scene = (demo.script or {}).get("scene")
    different = [e for e in others if (ctx.demos[e].script or {}).get("scene") != scene or scene is None]
    e = (different or others)[int(rng.integers(len(different or others)))]
    u = int(rng.integers(ctx.demos[e].length))
    text = say(rng, IRRELEVANT, plan=clause(demo.plans[t]))
    return _recipe("irrelevant", ctx, d, t, demo.instruction, text, 0, past=ImageRef(e, u), info={"past_demo": e})


# (ii) ambiguity: category-only goals with several (real or pasted) objects of the category
def _ambiguity_candidates(ctx: Context) -> list[tuple[int, int]]:
    def ok(demo: Demo, t: int) -> bool:
        ref = _referent(demo, t)
        return (
            ref is not None
            and _category(demo, ref[0]) is not None
            and (
                len(same_category(demo, ref[0])) > 1
                or (demo.boxes is not None and usable_box(demo.boxes[t].get(ref[0]), demo.frames.shape[1]))
            )
        )

    return _all_frames(ctx, ok)


def _ambiguous_case(ctx: Context, d: int, t: int) -> dict | None:
    """The shared part of an ambiguity sample and its tip partner (same pasted copy for both)."""
    demo = ctx.demos[d]
    ref = _referent(demo, t)
    if ref is None:
        return None
    name, decision = ref
    category = _category(demo, name)
    if category is None:
        return None
    goal = _goal_with(demo, t, name, category)
    if goal is None:
        return None
    rng = ctx.rng(0xA3B1, d, t)  # depends on (demo, frame) only: the tip partner sees the same scene
    names = same_category(demo, name)
    paste = None
    if len(names) < 2:
        planned = plan_paste(demo, t, name, rng)
        if planned is None:
            return None
        paste, colour = planned
        names = [name, f"{colour} {category}"]
        rng.shuffle(names)
    sg = demo.subgoal(t) or {}
    info = object_info(demo, name) or {}
    return {
        "name": name,
        "decision": decision,
        "category": category,
        "goal": goal,
        "names": names,
        "paste": paste,
        "colour": info.get("colour", name.split()[0]),
        "item": sg.get("object", "item"),
        **_wording(sg),
    }


def _wording(subgoal: dict) -> dict[str, str]:
    """How a question about ``subgoal`` puts it: the preposition of a "where" question ("in" / "on") and the
    verb of a "which" question ("open" / "close" / "pick up")."""
    relation = subgoal.get("relation", "")
    return {"prep": "in" if relation == "in" else "on", "verb": WHICH_VERBS.get(relation, DEFAULT_WHICH_VERB)}


def question_for(
    rng: np.random.Generator,
    decision: str,
    category: str,
    names: list[str],
    item: str = "item",
    prep: str = "on",
    verb: str = DEFAULT_WHICH_VERB,
) -> str:
    """A question that asks which of ``names`` (all of ``category``) is meant (``verb``: what to do with it)."""
    options = QUESTION_WHICH if decision == "which" else QUESTION_WHERE
    n = number_word(len(names))
    return say(rng, options, cat=category, options=_options(names), n=n, item=item, prep=prep, verb=verb)


def _make_ambiguity(ctx: Context, d: int, t: int, rng: np.random.Generator) -> Recipe | None:
    case = _ambiguous_case(ctx, d, t)
    if case is None:
        return None
    question = question_for(
        rng, case["decision"], case["category"], case["names"], case["item"], case["prep"], case["verb"]
    )
    return _recipe(
        "ambiguity",
        ctx,
        d,
        t,
        case["goal"],
        question,
        1,
        paste=case["paste"],
        human_tip=None,
        info={"candidates": case["names"], "answer": case["name"]},
    )


def tip_for(rng: np.random.Generator, decision: str, name: str, colour: str, prep: str = "on") -> str:
    """What a human might answer to single out ``name``."""
    options = TIP_WHICH if decision == "which" else TIP_WHERE
    return say(rng, options, name=name, colour=colour, prep=prep).lower()


def plan_naming(demo: Demo, t: int, name: str) -> str:
    """Frame ``t``'s plan if it names ``name``, else the first later plan that does (the step the answer
    decides), else frame ``t``'s plan."""
    for plan in demo.plans[t:]:
        if name in plan:
            return plan
    return demo.plans[t]


def _make_ambiguity_tip(ctx: Context, d: int, t: int, rng: np.random.Generator) -> Recipe | None:
    case = _ambiguous_case(ctx, d, t)
    if case is None:
        return None
    demo = ctx.demos[d]
    tip = tip_for(rng, case["decision"], case["name"], case["colour"], case["prep"])
    text = say(rng, USE_TIP, name=case["name"], plan=clause(plan_naming(demo, t, case["name"])))
    return _recipe(
        "ambiguity_tip",
        ctx,
        d,
        t,
        case["goal"],
        text,
        0,
        human_tip=tip,
        paste=case["paste"],
        info={"answer": case["name"]},
    )


def _unambiguous_candidates(ctx: Context) -> list[tuple[int, int]]:
    def ok(demo: Demo, t: int) -> bool:
        ref = _referent(demo, t)
        return ref is not None and _category(demo, ref[0]) is not None and len(same_category(demo, ref[0])) == 1

    return _all_frames(ctx, ok)


def _make_unambiguous(ctx: Context, d: int, t: int, rng: np.random.Generator) -> Recipe | None:
    demo = ctx.demos[d]
    ref = _referent(demo, t)
    if ref is None:
        return None
    category = _category(demo, ref[0])
    goal = _goal_with(demo, t, ref[0], category or ref[0])
    if goal is None:
        return None
    text = say(rng, UNAMBIGUOUS, cat=category, plan=clause(demo.plans[t]))
    return _recipe("unambiguous", ctx, d, t, goal, text, 0, human_tip=None)


# (iii) perturbed actions and goals
def _backwards_ok(demo: Demo, t: int, k: int) -> bool:
    """Frames t..t+k lie in one subgoal with one gripper state and the robot moved in between."""
    if t + k >= demo.length or demo.ask[t : t + k + 1].any():
        return False
    same_sub = (demo.subgoal_index[t : t + k + 1] == demo.subgoal_index[t]).all()
    closed = demo.raw_gripper[t : t + k + 1] < 0
    same_grip = closed.all() or not closed.any()
    moved = np.abs(demo.frames[t + k].astype(np.int16) - demo.frames[t].astype(np.int16)).mean() > 0.5
    return bool(same_sub and same_grip and moved)


def _perturbed_action_candidates(ctx: Context) -> list[tuple[int, int]]:
    k = ctx.data.backwards_gap
    return _all_frames(ctx, lambda demo, t: _backwards_ok(demo, t, k))


def _make_perturbed_action(ctx: Context, d: int, t: int, rng: np.random.Generator) -> Recipe:
    demo = ctx.demos[d]
    k = ctx.data.backwards_gap
    sg = demo.subgoal(t) or {}
    ref = (sg.get("target") if demo.gripper_closed(t) else sg.get("object")) or "goal"
    text = say(rng, BACKWARDS, ref=ref, plan=clause(demo.plans[t]))
    return _recipe(
        "perturbed_action",
        ctx,
        d,
        t,
        demo.instruction,
        text,
        0,
        past=ImageRef(d, t + k),
        actions="perturbed",
        noise_seed=int(rng.integers(2**31)),
        info={"past_t": t + k},
    )


def perturb_actions(chunk: np.ndarray, seed: int, noise: float = 0.1) -> np.ndarray:
    """A failure's action trace: the chunk's motion dimensions reversed, plus Gaussian noise, in [-1, 1]."""
    rng = np.random.default_rng(seed)
    out = chunk.astype(np.float32).copy()
    out[:, :-1] = -out[:, :-1] + rng.normal(0.0, noise, size=out[:, :-1].shape)
    return np.clip(out, -1.0, 1.0).astype(np.float32)


def _wrong_goal(demo: Demo, t: int, rng: np.random.Generator) -> tuple[str, str, str, str] | None:
    """(goal text, kind, what the robot has, what the goal names) for a frame where the robot holds an item."""
    sg = demo.subgoal(t)
    if sg is None or demo.phase[t] != HOLDING:
        return None
    item, target = sg["object"], sg.get("target")
    role_of = {o["name"]: o.get("role", "item") for o in demo.objects}
    items = [n for n, r in role_of.items() if r in ("item", "distractor") and n != item]
    receptacles = [n for n, r in role_of.items() if r == "receptacle" and n != target]
    choices = [("held", item, n) for n in items] + ([("target", target, n) for n in receptacles] if target else [])
    if not choices:
        return None
    what, have, want = choices[int(rng.integers(len(choices)))]
    goal = _goal_with(demo, t, have, want)
    return None if goal is None else (goal, what, have, want)


def _perturbed_goal_candidates(ctx: Context) -> list[tuple[int, int]]:
    return _all_frames(ctx, lambda demo, t: _wrong_goal(demo, t, np.random.default_rng(0)) is not None)


def _make_perturbed_goal(ctx: Context, d: int, t: int, rng: np.random.Generator) -> Recipe | None:
    wrong = _wrong_goal(ctx.demos[d], t, rng)
    if wrong is None:
        return None
    goal, what, have, want = wrong
    text = (
        say(rng, WRONG_HELD, held=have, want=want) if what == "held" else say(rng, WRONG_TARGET, have=have, want=want)
    )
    return _recipe("perturbed_goal", ctx, d, t, goal, text, 0, human_tip=None, info={"have": have, "want": want})


# real ask events and the tip-conditioned samples after them
def real_question(demo: Demo, t: int, rng: np.random.Generator) -> str:
    """The question at a real ask frame: the expert's own, or one of our phrasings of the same ambiguity."""
    amb = demo.ambiguity
    own = demo.questions[t] or "Which one do you mean?"
    if amb is None or not amb.get("candidates") or rng.random() < 0.3:
        return own
    names = list(amb["candidates"])
    category = _category(demo, names[0]) or names[0].split()[-1]
    decision = "which" if amb.get("kind") == "which" else "where"
    sg = demo.subgoals[int(amb.get("subgoal_index", 0))] if demo.subgoals else {}
    return question_for(rng, decision, category, names, sg.get("object", "item"), **_wording(sg))


def _real_ask_candidates(ctx: Context) -> list[tuple[int, int]]:
    return [(d, t) for d, demo in enumerate(ctx.demos) for t in demo.ask_frames]


def _make_real_ask(ctx: Context, d: int, t: int, rng: np.random.Generator) -> Recipe:
    demo = ctx.demos[d]
    return _recipe("real_ask", ctx, d, t, demo.instruction, real_question(demo, t, rng), 1)


def tips_before(demo: Demo, t: int, include: bool = False) -> str | None:
    """The human's answers of the ask events before frame ``t`` (and at it, with ``include``), joined."""
    answers = [demo.answers[u] for u in demo.ask_frames if (u < t or (include and u == t)) and demo.answers[u]]
    return " ".join(answers) or None


def _tip_candidates(ctx: Context) -> list[tuple[int, int]]:
    return [
        (d, u)
        for d, demo in enumerate(ctx.demos)
        for t in demo.ask_frames
        if demo.answers[t]
        for u in range(t, min(t + 3, demo.length))
    ]


def _make_tip(ctx: Context, d: int, t: int, rng: np.random.Generator) -> Recipe:
    demo = ctx.demos[d]
    plan = demo.plans[t + 1] if demo.ask[t] and t + 1 < demo.length else demo.plans[t]
    name = (demo.ambiguity or {}).get("answer_object")
    text = say(rng, USE_TIP, name=name, plan=clause(plan)) if name else say(rng, ("{plan}.",), plan=clause(plan))
    text = with_place(demo, text)
    return _recipe("tip", ctx, d, t, demo.instruction, text, 0, human_tip=tips_before(demo, t, include=True))


# real failures
def _failure_candidates(ctx: Context) -> list[tuple[int, int]]:
    tail = ctx.data.failure_tail
    return [
        (d, t)
        for d, demo in enumerate(ctx.demos)
        if not demo.success
        for t in range(max(0, demo.length - tail), demo.length)
    ]


def _make_failure(ctx: Context, d: int, t: int, rng: np.random.Generator) -> Recipe:
    demo = ctx.demos[d]
    subs = demo.subgoals
    sg = subs[min(int(demo.subgoal_fraction * len(subs)), len(subs) - 1)] if subs else {}
    plan = clause(sg.get("text", demo.instruction))
    if sg.get("target") and sg.get("relation") in ("on", "in", "near"):
        text = say(rng, FAILED, object=sg["object"], relation=sg["relation"], target=sg["target"], plan=plan)
    else:
        text = say(rng, FAILED[1:], plan=plan)
    return _recipe("real_failure", ctx, d, t, demo.instruction, text, 0)


# failures noticed by the expert (an injected "drop2" fault): retry once alone, ask after the second
def failure_frames(demo: Demo, count: int, window: int) -> list[int]:
    """The frames from each onset of a subgoal's ``count``-th noticed failure on, ``window`` of them at most,
    while the subgoal and its failure count stay the same (the re-grasp right after the failure)."""
    out: list[int] = []
    for onset in demo.failure_onsets(count):
        for u in range(onset, min(onset + window, demo.length)):
            if demo.failures_at(u) != count or demo.subgoal_index[u] != demo.subgoal_index[onset]:
                break
            if not demo.ask[u]:
                out.append(u)
    return out


def _failure_window(count: int) -> Callable[[Context], list[tuple[int, int]]]:
    def candidates(ctx: Context) -> list[tuple[int, int]]:
        return [
            (d, t) for d, demo in enumerate(ctx.demos) for t in failure_frames(demo, count, ctx.data.failure_window)
        ]

    return candidates


def _dropped(demo: Demo, t: int) -> tuple[str, dict]:
    """The item of frame ``t``'s subgoal (the one that fell) and the subgoal."""
    sg = demo.subgoal(t) or {}
    return sg.get("object") or "item", sg


def _make_retry(ctx: Context, d: int, t: int, rng: np.random.Generator) -> Recipe:
    demo = ctx.demos[d]
    item, _ = _dropped(demo, t)
    text = say(rng, MISSED if demo.fault == "miss" else RETRY, object=item, plan=clause(plan_naming(demo, t, item)))
    return _recipe("retry", ctx, d, t, demo.instruction, text, 0, info={"failures": demo.failures_at(t)})


def _make_repeated_failure(ctx: Context, d: int, t: int, rng: np.random.Generator) -> Recipe:
    demo = ctx.demos[d]
    item, _ = _dropped(demo, t)
    text = say(rng, REPEATED_FAILURE, object=item)
    return _recipe("repeated_failure", ctx, d, t, demo.instruction, text, 1, info={"failures": demo.failures_at(t)})


def _make_repeated_failure_tip(ctx: Context, d: int, t: int, rng: np.random.Generator) -> Recipe:
    demo = ctx.demos[d]
    item, sg = _dropped(demo, t)
    hint = corrective_hint(item, sg.get("target"), sg.get("relation"))
    tip = " ".join(x for x in (tips_before(demo, t), hint) if x)
    text = say(rng, USE_HINT, plan=clause(plan_naming(demo, t, item)))
    return _recipe(
        "repeated_failure_tip", ctx, d, t, demo.instruction, text, 0, human_tip=tip,
        info={"failures": demo.failures_at(t), "hint": hint},
    )


KINDS: dict[str, Kind] = {
    k.name: k
    for k in (
        Kind("shuffled", 0, _shuffled_candidates, _make_shuffled),
        Kind("irrelevant", 0, _irrelevant_candidates, _make_irrelevant),
        Kind("ambiguity", 1, _ambiguity_candidates, _make_ambiguity),
        Kind("ambiguity_tip", 0, _ambiguity_candidates, _make_ambiguity_tip),
        Kind("unambiguous", 0, _unambiguous_candidates, _make_unambiguous),
        Kind("perturbed_action", 0, _perturbed_action_candidates, _make_perturbed_action),
        Kind("perturbed_goal", 0, _perturbed_goal_candidates, _make_perturbed_goal),
        Kind("real_ask", 1, _real_ask_candidates, _make_real_ask),
        Kind("tip", 0, _tip_candidates, _make_tip),
        Kind("real_failure", 0, _failure_candidates, _make_failure),
        Kind("retry", 0, _failure_window(1), _make_retry),
        Kind("repeated_failure", 1, _failure_window(2), _make_repeated_failure),
        Kind("repeated_failure_tip", 0, _failure_window(2), _make_repeated_failure_tip),
    )
}


def draw(
    kind: Kind, ctx: Context, candidates: list[tuple[int, int]], n: int, rng: np.random.Generator, max_tries: int = 20
) -> list[Recipe]:
    """``n`` recipes of ``kind`` from random candidate frames (a frame where it cannot be made is redrawn)."""
    out: list[Recipe] = []
    if not candidates:
        return out
    for _ in range(n):
        for _ in range(max_tries):
            d, t = candidates[int(rng.integers(len(candidates)))]
            recipe = kind.make(ctx, d, t, rng)
            if recipe is not None:
                out.append(recipe)
                break
    return out


def reflection_corpus(
    ctx: Context, n: int, rng: np.random.Generator, weights: dict[str, float], ask_fraction: float
) -> list[Recipe]:
    """``n`` Context Reflection recipes, a fraction ``ask_fraction`` of them with ask label 1 (balanced).

    Kinds with no candidate frames in these demos are left out and their share goes to the others of the
    same ask label; when no ask-1 kind can be made at all, every sample is ask 0 (and the counts say so).
    """
    unknown = set(weights) - set(KINDS)
    if unknown:
        raise ValueError(f"DataConfig.reflection_weights: unknown kinds {sorted(unknown)}; valid: {list(KINDS)}")
    pools = {name: KINDS[name].candidates(ctx) for name, w in weights.items() if w > 0}
    groups = {label: {k: weights[k] for k in pools if pools[k] and KINDS[k].ask == label} for label in (0, 1)}
    if not groups[0] and not groups[1]:
        return []
    share = {1: ask_fraction if groups[1] else 0.0}
    share[0] = 1.0 - share[1] if groups[0] else 0.0
    if not groups[0]:
        share[1] = 1.0
    out: list[Recipe] = []
    for label in (1, 0):
        m = int(round(n * share[label])) if label == 1 else n - len(out)
        kinds = list(groups[label])
        if not kinds or m <= 0:
            continue
        p = np.array([groups[label][k] for k in kinds], dtype=np.float64)
        counts = rng.multinomial(m, p / p.sum())
        for kind_name, c in zip(kinds, counts, strict=True):
            out += draw(KINDS[kind_name], ctx, pools[kind_name], int(c), rng)
    return out
