"""``stage_dataset``: the samples each training stage consumes, from LeRobot v3 datasets (paper Sec. 3.2, 3.4).

Stage 1, action grounding: one sample per frame of every training episode, its goal drawn as a text goal,
a goal image or an interleaved prompt (``goals``; No-MG: text only), its reflection a rationale of the plan
(``rationales``), its actions the next ``chunk_size`` actions. Stage 2, reflection tuning: a seeded mixture of

* ``context_reflection/*`` - the Context Reflection corpus (``reflection``), ask 0/1 balanced (No-Ref: none);
* ``manipulation`` - frames as in stage 1;
* general multimodal data: ``scene_qa`` and ``caption`` (``scene_qa``) and ``llava`` (``llava``, JSONL files).

Stage 0, visual pre-training (ours, for random backbones): one scene question per frame of every episode —
grounding boxes, colours, counts, captions — with the frame's object boxes for the localisation head
(``scene_labels``).

In ambiguous episodes the expert's ask event is the ask-1 sample (the reflection is its question); every
later frame carries the human's answer as ``<HumanTip>`` (the policy keeps a tip for the rest of the episode),
unless the sample's goal already resolves the ambiguity (a goal image or crop of the intended object).

Everything is decided when the dataset is built (one ``Recipe`` per sample, from ``seed``); frames are decoded
once per process and dataset and kept in memory, so ``__getitem__`` only slices arrays and the dataset pickles
for DataLoader workers.
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from collabvla.config import CollabVLAConfig
from collabvla.data import goals as G
from collabvla.data import reflection as R
from collabvla.data.augment import random_shift, random_shift_moved
from collabvla.data.data_config import DataConfig
from collabvla.data.demos import Context, Demo, Recipe, load_demos
from collabvla.data.dialogue import dialogue_samples, read_turns
from collabvla.data.keypoint_targets import subgoal_keypoints
from collabvla.data.llava import LlavaItem, load_llava_jsonl
from collabvla.data.norm_stats import NormStats
from collabvla.data.rationales import frame_rationale, hides_answer
from collabvla.data.scene_frames import SceneFrames, load_scene_frames
from collabvla.data.scene_labels import frame_objects, stage0_recipes
from collabvla.data.scene_qa import caption_recipes, scene_qa_recipes
from collabvla.data.splits import split_indices
from collabvla.model.processor import ActionFrames, Sample
from collabvla.prompts import reader_goal


class StageDataset(torch.utils.data.Dataset):
    """Map-style dataset of ``Sample``s for one stage; see the module docstring.

    ``recipes[i]`` says how sample ``i`` is made (source, frames, goal, reflection, ask); ``demos`` are the
    episodes of the split; ``norm_stats`` the statistics the actions and proprio were normalised with
    (``{"action": ..., "proprio": ...}`` as ``NormStats.to_dict()``, for the checkpoint).
    """

    def __init__(
        self,
        *,
        stage: int,
        split: str,
        demos: list[Demo],
        recipes: list[Recipe],
        llava_items: list[LlavaItem],
        norm_stats: dict,
        config: CollabVLAConfig,
        image_shift: int = 0,
        action_frames: int = 0,
        dialogue_samples: list[Sample] | None = None,
        balance_families: bool = False,
        scene_frames: SceneFrames | None = None,
        scene_frame_count: int = 0,
    ) -> None:
        self.stage, self.split = stage, split
        self.image_shift = image_shift if split == "train" else 0
        self.action_frames = action_frames if split == "train" and stage == 1 else 0
        # the frames the extra action frames are drawn from: every non-ask frame of a demo to imitate (outside a
        # missed grasp's attempt, ``Demo.imitable_frame``)
        k = config.chunk_size
        self.frame_pool = [
            (d, t) for d, demo in enumerate(demos) if demo.imitable for t in range(demo.length)
            if not demo.ask[t] and demo.imitable_frame(t, k)
        ] if self.action_frames else []
        # balanced: each family's frames are drawn as often in all as any other family's (``family_weights``)
        self.frame_weights = (
            torch.as_tensor(family_weights([demos[d].family for d, _ in self.frame_pool]))
            if balance_families and self.frame_pool else None
        )
        # DataConfig.keypoint_scene_frames: frames of new scenes for L_kp alone, drawn with the extra action frames
        self.scene_frames, self.scene_frame_count = scene_frames, scene_frame_count
        self.demos, self.recipes, self.llava_items = demos, recipes, llava_items
        self.dialogue_samples = dialogue_samples or []
        self.norm_stats = norm_stats
        self.source_counts: dict[str, int] = dict(sorted(Counter(r.source for r in recipes).items()))
        self.chunk_size, self.image_size = config.chunk_size, config.image_size
        self.first_frame = config.action_expert.first_frame  # samples carry their episode's first frame
        self.wrist = config.action_expert.wrist_camera  # samples carry their step's wrist frame
        self.reader_reflection = config.action_expert.goal_reader_reflection  # extra frames' goals: + a rationale
        self.proprio_dim, self.action_dim = config.proprio_dim, config.action_dim

    def __len__(self) -> int:
        return len(self.recipes)

    def __getitem__(self, i: int) -> Sample:
        if not -len(self) <= i < len(self):
            raise IndexError(f"sample {i} out of range ({len(self)} samples)")
        return self.build(self.recipes[i])

    def frame(self, ref) -> np.ndarray:
        return self.demos[ref.demo].frames[ref.t]

    def build(self, r: Recipe) -> Sample:
        """The ``Sample`` a recipe describes."""
        if r.dialogue is not None:
            return self.dialogue_samples[r.dialogue]
        if r.llava is not None:
            item = self.llava_items[r.llava]
            return Sample(
                image=item.image,
                proprio=np.zeros(self.proprio_dim, np.float32),
                goal_text=r.goal_text,
                reflection=r.reflection,
                actions=np.zeros((self.chunk_size, self.action_dim), np.float32),
                ask=float(r.ask),
                imitate=False,
            )
        demo = self.demos[r.demo]
        image = demo.frames[r.t]
        if self.stage == 0:  # seeing only: [PAST] is the frame itself, no proprioception, the frame's objects
            return Sample(
                image=image,
                proprio=np.zeros(self.proprio_dim, np.float32),
                goal_text=r.goal_text,
                reflection=r.reflection,
                actions=demo.action_chunk(r.t, self.chunk_size),
                ask=0.0,
                imitate=False,
                objects=frame_objects(demo, r.t),
            )
        past = None if r.past is None else self.frame(r.past)
        if r.paste is not None:
            image = R.apply_paste(image, r.paste)
            if past is not None and r.past.demo == r.demo:
                past = R.apply_paste(past, r.paste)
        goal_images = tuple(
            G.object_crop(self.frame(g), g.crop, self.image_size) if g.crop is not None else self.frame(g)
            for g in r.goal_images
        )
        # stage 2 imitates only its manipulation rows; reflection rows' inputs are edited (pasted copies,
        # shuffled or foreign [PAST] frames, perturbed goals) and their chunks may be perturbed
        imitate = self.stage == 1 or r.source == "manipulation"
        first = demo.frames[0] if self.first_frame else None
        wrist = self.wrist_frame(demo, r.t)
        if imitate and self.image_shift:  # one shift for the sample's frames of one camera, another for the wrist's
            image, past, first = random_shift([image, past, first], self.image_shift)
            if wrist is not None:
                (wrist,) = random_shift([wrist], self.image_shift)
        chunk = demo.action_chunk(r.t, self.chunk_size)
        if r.actions == "perturbed":
            chunk = R.perturb_actions(chunk, r.noise_seed)
        frames = self.extra_frames() if self.action_frames and self.frame_pool else None
        scenes = (self.scene_frames.draw(self.scene_frame_count, self.image_shift)
                  if frames is not None and self.scene_frames is not None else None)
        return Sample(
            image=image,
            proprio=demo.proprio[r.t],
            goal_text=r.goal_text,
            past_image=past,
            first_image=first,
            wrist_image=wrist,
            goal_images=goal_images,
            human_tip=r.human_tip,
            reflection=r.reflection,
            actions=chunk,
            ask=float(r.ask),
            imitate=imitate,
            action_frames=frames,
            keypoint_frames=scenes,
        )

    def wrist_frame(self, demo: Demo, t: int) -> np.ndarray | None:
        """The wrist camera's frame ``t`` of ``demo`` when the config reads one (``action_expert.wrist_camera``;
        ``load_demos(wrist_camera=True)`` loaded them), else None."""
        if not self.wrist:
            return None
        if demo.wrist_frames is None:
            raise ValueError(f"demo {demo.key}: action_expert.wrist_camera needs its wrist frames (collect with "
                             "--wrist-camera)")
        return demo.wrist_frames[t]

    def extra_frames(self) -> ActionFrames:
        """``action_frames`` random demo frames (drawn from torch's global generator, like ``random_shift``):
        images (M, S, S, 3) uint8, proprio (M, P), action chunks (M, k, A), the keypoint targets (M, 2, 3) of
        ``subgoal_keypoints``, each image randomly shifted (and its targets with it), and what the goal reader
        reads at each frame (M,) (``prompts.reader_goal``: the instruction and the answers given before it); with
        ``action_expert.first_frame`` also each frame's episode's first frame (M, S, S, 3), shifted as the frame,
        and with ``action_expert.wrist_camera`` each frame's wrist frame, shifted on its own, with its keypoint
        targets in the wrist frame (``subgoal_keypoints(wrist=True)``; not visible where no wrist boxes were
        recorded)."""
        if self.frame_weights is None:
            picks = torch.randint(0, len(self.frame_pool), (self.action_frames,)).tolist()
        else:
            picks = torch.multinomial(self.frame_weights, self.action_frames, replacement=True).tolist()
        images, proprio, chunks, keypoints, goals, firsts, wrists, wrist_keypoints = ([] for _ in range(8))
        for i in picks:
            d, t = self.frame_pool[i]
            demo = self.demos[d]
            (image, first), moved = random_shift_moved([demo.frames[t], demo.frames[0] if self.first_frame else None],
                                                       self.image_shift)
            images.append(image)
            firsts.append(first)
            if self.wrist:
                (wrist,), wrist_moved = random_shift_moved([self.wrist_frame(demo, t)], self.image_shift)
                wrists.append(wrist)
                wrist_keypoints.append(subgoal_keypoints(demo, t, wrist_moved, wrist=True))
            proprio.append(demo.proprio[t])
            chunks.append(demo.action_chunk(t, self.chunk_size))
            keypoints.append(subgoal_keypoints(demo, t, moved))
            goals.append(reader_goal(demo.instruction, R.tips_before(demo, t), self._frame_reflection(demo, t)))
        return ActionFrames(
            np.stack(images), np.stack(proprio).astype(np.float32), np.stack(chunks).astype(np.float32),
            np.stack(keypoints), np.array(goals, dtype=object),
            firsts=np.stack(firsts) if self.first_frame else None,
            wrists=np.stack(wrists) if self.wrist else None,
            wrist_keypoints=np.stack(wrist_keypoints) if self.wrist else None,
        )

    def _frame_reflection(self, demo: Demo, t: int) -> str | None:
        """The reflection an extra frame's goal reader reads (``action_expert.goal_reader_reflection``; else None):
        the frame's rationale as a manipulation sample's, hiding an ambiguity's answer before it is given, in a
        phrasing drawn from torch's global generator like the frames themselves."""
        if not self.reader_reflection:
            return None
        rng = np.random.default_rng(int(torch.randint(0, 2**31 - 1, ())))
        return frame_rationale(demo, t, rng, reveal=not hides_answer(demo, t))


# ---------------------------------------------------------------------------------------------- recipes
def family_weights(families: Sequence[str]) -> np.ndarray:
    """Sampling weights (summing to 1) of items labelled by ``families`` under which every family is drawn
    equally often: 1 / (number of families x that family's item count). Our choice (``DataConfig.
    balance_families``; the paper does not say how its mixture weighs tasks): a family whose demos are short
    (Fetch's pick_item, ~18 frames) is otherwise drawn a third as often as a long one (a Panda place, ~45)."""
    counts = Counter(families)
    return np.array([1.0 / (len(counts) * counts[f]) for f in families], dtype=np.float64)


def balanced(recipes: list[Recipe], demos: Sequence[Demo], rng: np.random.Generator) -> list[Recipe]:
    """``recipes`` with each family's upsampled to the largest family's count: all of a family's recipes, then
    random repeats of them (without replacement first), so an epoch holds every family equally often."""
    groups: dict[str, list[Recipe]] = {}
    for r in recipes:
        groups.setdefault(demos[r.demo].family, []).append(r)
    if len(groups) < 2:
        return recipes
    size = max(len(g) for g in groups.values())
    out: list[Recipe] = []
    for group in groups.values():
        whole, rest = divmod(size, len(group))
        out += group * whole + [group[int(j)] for j in rng.choice(len(group), size=rest, replace=False)]
    return out


def manipulation_recipe(
    ctx: Context, d: int, t: int, goal: G.GoalChoice, rng: np.random.Generator, source: str
) -> Recipe:
    """A demo frame with ``goal``: a rationale of the plan, or at an ask event the question (ask 1)."""
    demo = ctx.demos[d]
    tip = None
    if goal.resolves:  # the goal shows what the instruction leaves open: no question, no tip
        plan = demo.plans[t + 1] if demo.ask[t] and t + 1 < demo.length else demo.plans[t]
        reflection, ask = frame_rationale(demo, t, rng, plan=plan), 0
    else:
        tip = R.tips_before(demo, t)
        if demo.ask[t]:
            reflection, ask = R.real_question(demo, t, rng), 1
        else:
            reflection, ask = frame_rationale(demo, t, rng, reveal=not hides_answer(demo, t)), 0
    info = {"goal": goal.kind, "mentioned": goal.mentioned}
    return Recipe(
        source, d, t, goal.text, reflection, ask, past=ctx.past(d, t), goal_images=goal.images, human_tip=tip, info=info
    )


def _goal_ratios(config: CollabVLAConfig, data: DataConfig) -> dict[str, float]:
    return G.goal_ratios(dict(data.goal_ratios), config.multimodal_goals)


def stage1_recipes(ctx: Context, config: CollabVLAConfig, rng: np.random.Generator) -> list[Recipe]:
    ratios = _goal_ratios(config, ctx.data)
    out = []
    for d, demo in enumerate(ctx.demos):
        if not demo.imitable:  # failed or faulted episodes feed Context Reflection, never imitation
            continue
        for t in range(demo.length):
            if not demo.imitable_frame(t, config.chunk_size):  # a missed grasp's attempt ("miss" demos)
                continue
            goal = G.choose_goal(
                d, demo, t, rng, ratios, ctx.data.interleave_mention_prob, ctx.data.goal_image_final_prob
            )
            out.append(manipulation_recipe(ctx, d, t, goal, rng, goal.kind))
    return balanced(out, ctx.demos, rng) if ctx.data.balance_families else out


def manipulation_recipes(ctx: Context, config: CollabVLAConfig, n: int, rng: np.random.Generator) -> list[Recipe]:
    ratios = _goal_ratios(config, ctx.data)
    frames = [(d, t) for d, demo in enumerate(ctx.demos) if demo.imitable for t in range(demo.length)
              if demo.imitable_frame(t, config.chunk_size)]
    if not frames or n <= 0:
        return []
    if ctx.data.balance_families:
        p = family_weights([ctx.demos[d].family for d, _ in frames])
        picks = rng.choice(len(frames), size=n, replace=True, p=p)
    else:
        picks = rng.choice(len(frames), size=n, replace=n > len(frames))
    out = []
    for j in picks:
        d, t = frames[int(j)]
        goal = G.choose_goal(
            d, ctx.demos[d], t, rng, ratios, ctx.data.interleave_mention_prob, ctx.data.goal_image_final_prob
        )
        out.append(manipulation_recipe(ctx, d, t, goal, rng, "manipulation"))
    return out


def llava_recipes(items: list[LlavaItem], n: int, rng: np.random.Generator) -> list[Recipe]:
    if not items or n <= 0:
        return []
    picks = rng.choice(len(items), size=n, replace=n > len(items))
    return [
        Recipe(
            "llava",
            -1,
            0,
            items[int(j)].question,
            items[int(j)].answer,
            0,
            llava=int(j),
            info={"where": items[int(j)].where},
        )
        for j in picks
    ]


def _shares(weights: dict[str, float], available: set[str], n: int) -> dict[str, int]:
    """``n`` split over the available sources by weight (largest remainders), the others getting 0."""
    w = {k: v for k, v in weights.items() if k in available and v > 0}
    total = sum(w.values())
    if total <= 0 or n <= 0:
        return dict.fromkeys(w, 0)
    exact = {k: n * v / total for k, v in w.items()}
    counts = {k: int(np.floor(x)) for k, x in exact.items()}
    for k in sorted(exact, key=lambda k: exact[k] - counts[k], reverse=True)[: n - sum(counts.values())]:
        counts[k] += 1
    return counts


def stage2_recipes(
    ctx: Context,
    config: CollabVLAConfig,
    items: list[LlavaItem],
    rng: np.random.Generator,
    n: int,
    only_reflection: bool = False,
) -> list[Recipe]:
    data = ctx.data
    has_scenes = any(d.objects for d in ctx.demos)
    weights = dict(data.stage2_mix)
    if only_reflection:
        weights = {"context_reflection": 1.0}
    elif not config.reflection_data:  # No-Ref: stage 2 without the Context Reflection corpus
        weights.pop("context_reflection", None)
    general_available = ({"scene_qa", "caption"} if has_scenes else set()) | ({"llava"} if items else set())
    general_available &= {k for k, v in data.general_mix if v > 0}
    available = {"context_reflection", "manipulation"} | ({"general"} if general_available else set())
    counts = _shares(weights, available, n)
    out: list[Recipe] = []
    if counts.get("context_reflection"):
        out += R.reflection_corpus(
            ctx, counts["context_reflection"], rng, dict(data.reflection_weights), data.ask_fraction
        )
    out += manipulation_recipes(ctx, config, counts.get("manipulation", 0), rng)
    general_counts = _shares(dict(data.general_mix), general_available, counts.get("general", 0))
    out += scene_qa_recipes(ctx, general_counts.get("scene_qa", 0), rng)
    out += caption_recipes(ctx, general_counts.get("caption", 0), rng)
    out += llava_recipes(items, general_counts.get("llava", 0), rng)
    order = rng.permutation(len(out))
    return [out[int(j)] for j in order]


# ---------------------------------------------------------------------------------------------- entry points
def build_dataset(
    config: CollabVLAConfig,
    roots: Sequence[str | Path],
    stage: int,
    *,
    split: str = "train",
    data: DataConfig = DataConfig(),
    seed: int = 0,
    only_reflection: bool = False,
    norm_stats: dict | None = None,
) -> StageDataset:
    """``stage_dataset``; ``only_reflection`` keeps only the Context Reflection corpus (the held-out set)."""
    if stage not in (0, 1, 2):
        raise ValueError(f"stage: expected 0, 1 or 2, got {stage!r}")
    if isinstance(roots, str | Path):
        roots = [roots]
    if not roots:
        raise ValueError("roots: expected at least one dataset folder")
    given = None if norm_stats is None else {k: NormStats.from_dict(norm_stats[k]) for k in ("action", "proprio")}
    all_demos, stats = load_demos(
        [Path(r) for r in roots], config.image_size, config.proprio_dim, config.action_dim, data.camera, given,
        data.proprio_normalization, wrist_camera=config.action_expert.wrist_camera, proprio_keep=data.proprio_keep,
    )
    keep = split_indices(all_demos, split, data.heldout_fraction, data.heldout_min_episodes)
    demos = [all_demos[i] for i in keep]
    if not demos:
        raise ValueError(
            f"split {split!r}: no episodes in {[str(r) for r in roots]} "
            f"({len(all_demos)} episodes in all; the held-out split needs at least two)"
        )
    ctx = Context(demos, config.chunk_size, config.image_size, data, config.execute_steps, seed)
    rng = np.random.default_rng([int(seed), stage, 0 if split == "train" else 1])
    items: list[LlavaItem] = []
    if stage == 2 and not only_reflection:
        for path in data.llava_files:
            items += load_llava_jsonl(path, config.image_size)
    if stage == 0:
        recipes = stage0_recipes(ctx, rng)
        if not recipes:
            raise ValueError(
                f"stage 0: no frame of {[str(r) for r in roots]} shows an object of its scene (stage 0 needs "
                "Collab-Sim datasets, whose episodes record the objects' boxes)"
            )
    elif stage == 1:
        recipes = stage1_recipes(ctx, config, rng)
        if not config.reflect:  # a plain baseline (pi0): actions from the prompt, no reflection to learn
            recipes = [dataclasses.replace(r, reflection="") for r in recipes]
    else:
        frames = sum(d.length for d in demos)
        n = data.heldout_samples if only_reflection else max(1, int(round(data.stage2_scale * frames)))
        recipes = stage2_recipes(ctx, config, items, rng, n, only_reflection)
    dialogue: list[Sample] = []
    if stage == 2 and not only_reflection and data.dialogue_logs:
        pairs = [
            pair
            for root in data.dialogue_logs
            for pair in dialogue_samples(
                read_turns(root), config.proprio_dim, config.chunk_size, config.action_dim, config.image_size
            )
        ]
        dialogue = [s for _, s in pairs]
        recipes = recipes + [
            Recipe(src, -1, 0, s.goal_text, s.reflection, int(s.ask), human_tip=s.human_tip, actions="zeros",
                   dialogue=j)
            for j, (src, s) in enumerate(pairs)
        ]
        recipes = [recipes[int(j)] for j in rng.permutation(len(recipes))]
    norm = {"action": stats["action"].to_dict(), "proprio": stats["proprio"].to_dict()}
    if config.action_head == "tokens":  # the token head's bins: the quantiles of this split's (normalised) actions
        from collabvla.model.action_tokens import quantile_edges

        edges = quantile_edges(np.concatenate([d.actions for d in demos]), config.action_bins)
        norm["action_bins"] = edges.tolist()
    return StageDataset(
        stage=stage,
        split=split,
        demos=demos,
        recipes=recipes,
        llava_items=items,
        norm_stats=norm,
        config=config,
        image_shift=data.image_shift,
        action_frames=data.action_frames,
        dialogue_samples=dialogue,
        balance_families=data.balance_families,
        scene_frames=(load_scene_frames(data.keypoint_scenes, config.image_size)
                      if stage == 1 and split == "train" and data.action_frames and data.keypoint_scene_frames
                      else None),
        scene_frame_count=data.keypoint_scene_frames,
    )


def stage_dataset(
    config: CollabVLAConfig,
    roots: Sequence[str | Path],
    stage: int,
    *,
    split: str = "train",
    data: DataConfig = DataConfig(),
    seed: int = 0,
    norm_stats: dict | None = None,
) -> StageDataset:
    """The samples of training ``stage`` (0, 1 or 2) from the LeRobot datasets at ``roots``; see the module doc.

    ``split="train"`` excludes the held-out episodes (``heldout``); ``split="heldout"`` has only them. The same
    arguments give the same samples in the same order. Actions and proprio are normalised with the statistics
    pooled over ``roots``, or with ``norm_stats`` (a trained model's ``CollabVLA.norm_stats``) when given.
    """
    return build_dataset(config, roots, stage, split=split, data=data, seed=seed, norm_stats=norm_stats)
