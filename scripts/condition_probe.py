"""Which input tells a trained model's action path which object is which? (a diagnosis)

    .venv/bin/python scripts/condition_probe.py --checkpoint runs/s1/model --data runs/data/a runs/data/b \
        [--samples 24 --threads 2]

On the held-out episodes of the datasets (``collabvla.data.splits``, as ``collabvla eval --open-loop``), per
family, on frames whose subgoal names both an object and a target:

* **reader**: where the conv reader's keypoints 0 and 1 land (``ActionExpert.locate``) against the subgoal's
  object and target centres (the boxes recorded from simulator state), in pixels, under the real goal text and
  under the goal text with the two names swapped. With the goal reader bound to the roles, keypoint 0 sits on
  the object under the real goal and moves to the target under the swapped one.
* **chunk**: the teacher-forced chunk's L1 to the demo's (``CollabVLA.teacher_forced_actions``) with the real
  sample, with the two names swapped in the reflection only (what reaches the DiT through z and FiLM), in the goal
  text only (the VLM's prompt and the goal reader), and in both. An input the DiT follows raises L1 when swapped.

Needs a checkpoint with the conv observation memory (``action_expert.observation_encoder=conv``); the reader
rows also need its goal reader. Text goals only (frames whose goal text names both objects).
"""

from __future__ import annotations

import argparse
import dataclasses
from collections import defaultdict

import numpy as np
import torch

from collabvla.data.keypoint_targets import subgoal_keypoints
from collabvla.data.mixture import StageDataset, stage_dataset
from collabvla.model.collabvla import CollabVLA


def swap(text: str, a: str, b: str) -> str:
    """``text`` with every ``a`` and ``b`` exchanged."""
    return text.replace(a, "\0").replace(b, a).replace("\0", b)


def pick_samples(ds, per_family: int, seed: int) -> dict[str, list]:
    """Up to ``per_family`` (sample, demo, t, object, target) per family: text-goal frames naming both."""
    out: dict[str, list] = defaultdict(list)
    for i in np.random.default_rng(seed).permutation(len(ds)):
        r = ds.recipes[int(i)]
        demo = ds.demos[r.demo]
        sg = demo.subgoal(r.t) or {}
        obj, tgt = sg.get("object"), sg.get("target")
        if r.source != "text_goal" or not obj or not tgt or len(out[demo.family]) >= per_family:
            continue
        s = ds[int(i)]
        if obj in s.reflection and obj in s.goal_text and tgt in s.goal_text:
            out[demo.family].append((s, demo, r.t, obj, tgt))
    return dict(out)


@torch.no_grad()
def reader_errors(model: CollabVLA, items: list) -> dict[str, float]:
    """Mean pixel distances of keypoints 0/1 to the object/target under the real and the swapped goal."""
    half = model.config.image_size / 2  # the soft-argmax's [-1, 1] to pixels
    rows: dict[str, list[float]] = defaultdict(list)
    for s, demo, t, obj, tgt in items:
        label = subgoal_keypoints(demo, t)
        if not (label[0, 2] and label[1, 2]):
            continue
        # the policy camera's reader alone: the one L_kp labels (a first frame's or wrist reader places none)
        pixels = model.processor.pixels([demo.frames[t]]).to(model.device, model.action_expert.dtype)
        for name, goal in (("real", s.goal_text), ("swapped", swap(s.goal_text, obj, tgt))):
            code = model.reader_goal_code(model.processor.reader_text(goal, s.human_tip, s.reflection))[None]
            kp = model.action_expert.keypoints.locate(pixels, code)[0, :2].float().cpu().numpy()
            rows[f"{name} kp0-object"].append(float(np.linalg.norm(kp[0] - label[0, :2])) * half)
            rows[f"{name} kp0-target"].append(float(np.linalg.norm(kp[0] - label[1, :2])) * half)
    return {k: float(np.mean(v)) for k, v in rows.items()}


@torch.no_grad()
def chunk_errors(model: CollabVLA, items: list, seed: int) -> dict[str, float]:
    """Teacher-forced chunk L1 with the names swapped nowhere, in the reflection, in the goal, in both."""
    def edit(s, obj, tgt, reflection: bool, goal: bool):
        return dataclasses.replace(
            s,
            reflection=swap(s.reflection, obj, tgt) if reflection else s.reflection,
            goal_text=swap(s.goal_text, obj, tgt) if goal else s.goal_text,
        )

    out = {}
    for name, (refl, goal) in {"real": (False, False), "reflection swapped": (True, False),
                               "goal swapped": (False, True), "both swapped": (True, True)}.items():
        batch = model.processor.collate([edit(s, o, t, refl, goal) for s, _, _, o, t in items])
        pred = model.teacher_forced_actions(batch, generator=torch.Generator().manual_seed(seed))
        out[name] = float(np.abs(pred.float().cpu().numpy() - batch["actions"].numpy()).mean())
    return out


def probe_parser(doc: str) -> argparse.ArgumentParser:
    """A probe's parser (described by the first paragraph of ``doc``) with what every probe of a trained model on
    its held-out episodes reads: ``--checkpoint``, ``--data``, ``--threads``, ``--seed``."""
    parser = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True, help="a folder written by `collabvla train`")
    parser.add_argument("--data", nargs="+", required=True, help="the LeRobot datasets it was trained on")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    return parser


def load_probe(args: argparse.Namespace) -> tuple[CollabVLA, StageDataset]:
    """The checkpoint's model (eval mode) and the stage-1 samples of the datasets' held-out episodes, read in the
    checkpoint's normalisation units."""
    torch.set_num_threads(args.threads)
    model = CollabVLA.from_pretrained(args.checkpoint).eval()
    heldout = stage_dataset(model.config, args.data, 1, split="heldout", seed=args.seed, norm_stats=model.norm_stats)
    return model, heldout


def main() -> None:
    parser = probe_parser(__doc__)
    parser.add_argument("--samples", type=int, default=24, help="frames per family (default 24)")
    args = parser.parse_args()
    model, heldout = load_probe(args)
    if not model.action_expert.reads_pixels:
        parser.error("--checkpoint: needs action_expert.observation_encoder=conv")
    for family, items in sorted(pick_samples(heldout, args.samples, args.seed).items()):
        reader = reader_errors(model, items) if model.action_expert.reads_goal else {}
        chunk = chunk_errors(model, items, args.seed)
        cells = [f"{k} {v:.1f} px" for k, v in reader.items()] + [f"L1 {k} {v:.3f}" for k, v in chunk.items()]
        print(f"{family} ({len(items)} frames): " + ", ".join(cells), flush=True)


if __name__ == "__main__":
    main()
