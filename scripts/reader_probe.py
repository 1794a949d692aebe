"""How well the action expert's conv reader finds the subgoal's item, and on which frames it fails.

    .venv/bin/python scripts/reader_probe.py --checkpoint runs/benchmark/stage1/model \
        --data runs/benchmark/data/mix/fetch runs/benchmark/data/mix/panda \
        [--visited takeover/fetch takeover/panda [--train-visited]] [--steps 0 | --blocks 3 --steps 3000] \
        [--constant-lr] [--save-worst worst.png]

Measures keypoint 0 (the item of the frame's subgoal, ``data.keypoint_targets``) on the first subgoal's frames of
the successful demos without an ambiguity (the goal the reader reads is then the instruction), in three sets:

* ``train``: nine demos in ten of ``--data``;
* ``held-out``: every tenth demo of ``--data`` (new scenes for a reader trained here);
* ``visited``: the first three frames of the takeover demos of ``--visited`` (``collabvla collect --takeover``):
  the states a trained policy left the arm in, e.g. low beside the item or in front of it, which the scripted
  demos never show. With ``--train-visited`` the even-numbered takeover demos are trained on, the odd measured.

``--extra`` adds more datasets to train on (never measured), every first-subgoal frame of theirs with the item
in view, a missed attempt's frames included: e.g. the missed-grasp demos of ``collabvla collect --fault miss``,
whose arm closes 3-5 cm beside the item before it grasps again, the state the policy's misses leave it in.
``--scenes`` adds the frames of ``collabvla scene-frames`` (new scenes, the arm reaching around the item) to
train on, and ``--scenes-eval`` measures another such file as a fourth set (``scenes``).

``--steps 0`` measures the checkpoint's own reader (trained with the DiT in stage 1; ``train`` and ``held-out``
are then both its training data when ``--data`` is) and prints the means per episode variant. Otherwise a fresh
``KeypointEncoder`` with its ``GoalEncoder`` (``collabvla.model.observation_encoder``: the checkpoint's width
and keypoint count, ``--blocks`` residual blocks) is trained on keypoint 0's label alone (``keypoint_loss``), on
``train`` shifted by up to 2 pixels as stage 1 shifts its frames, with AdamW and a one-cycle schedule
(``--constant-lr``: the benchmark's constant rate); the checkpoint lends only its frozen token embeddings (what
the goal reader reads), its processor and its normalisation statistics. Errors are in pixels: mean / median /
90th percentile over at most 2000 frames per set, and how often the point lands nearer another object of the
scene than the item. ``--save-worst`` draws the last set's 12 worst frames (green: the label, red: the reader).

The closed-loop counterpart, on every frame an evaluation episode visits, is ``scripts/grasp_diagnosis.py
--keypoints``; docs/benchmark.md ("The reader on the states the policy visits") has what this measured.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from collabvla.cli_args import non_negative_int, positive_float, positive_int
from collabvla.data.augment import draw_shift
from collabvla.data.demos import load_demos
from collabvla.data.keypoint_targets import subgoal_keypoints
from collabvla.data.norm_stats import NormStats
from collabvla.data.rationales import frame_rationale
from collabvla.data.scene_frames import load_scene_frames
from collabvla.model.collabvla import CollabVLA
from collabvla.model.observation_encoder import GoalEncoder, KeypointEncoder, keypoint_loss

SHIFT = 2  # pixels, as the benchmark's stage 1 (data.image_shift=2)
VISITED_FRAMES = 3  # a takeover demo's first frames are the policy's own state
MAX_EVAL = 2000  # frames measured per set


@dataclass
class Frames:
    """Frames (N, 3, S, S) as the reader reads them, keypoint-0 targets (N, 2) in [-1, 1], and each frame's goal
    (an index into ``texts``)."""

    pixels: torch.Tensor
    targets: torch.Tensor
    goal: torch.Tensor
    texts: list[str]
    images: np.ndarray  # (N, S, S, 3) uint8, as recorded (for --save-worst)
    others: list[np.ndarray]  # per frame, (M, 2) centres of the scene's other objects in view
    labels: list[str]  # per frame, "family seed t"

    def __len__(self) -> int:
        return len(self.targets)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True, help="a CollabVLA model folder with the goal reader")
    parser.add_argument("--data", nargs="+", required=True, help="LeRobot dataset folders to train on")
    parser.add_argument("--visited", nargs="*", default=[], help="takeover demos (collect --takeover)")
    parser.add_argument("--train-visited", action="store_true", help="train on the even takeover demos")
    parser.add_argument("--extra", nargs="*", default=[], help="more datasets to train on (e.g. collect --fault miss)")
    parser.add_argument("--scenes", nargs="*", default=[], help="`collabvla scene-frames` files to train on")
    parser.add_argument("--scenes-eval", help="a `collabvla scene-frames` file to measure (other seeds)")
    parser.add_argument("--blocks", type=int, default=0, help="action_expert.conv_blocks (default 0)")
    parser.add_argument("--channels", type=positive_int, default=None, help="default: the checkpoint's")
    parser.add_argument("--steps", type=non_negative_int, default=3000,
                        help="training steps; 0: measure the checkpoint's own reader instead (default 3000)")
    parser.add_argument("--batch-size", type=positive_int, default=64)
    parser.add_argument("--lr", type=positive_float, default=1e-3)
    parser.add_argument("--constant-lr", action="store_true",
                        help="keep the learning rate at --lr (as the benchmark's stage 1) instead of a one-cycle decay")
    parser.add_argument("--save-worst", metavar="PNG", help="draw the last set's 12 worst frames into PNG")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.train_visited and not args.visited:
        parser.error("--train-visited needs --visited")
    if args.blocks < 0:
        parser.error("--blocks must be >= 0")
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)

    model = CollabVLA.from_pretrained(args.checkpoint).eval()
    if not model.action_expert.reads_goal:
        raise SystemExit(f"{args.checkpoint}: needs a model with the goal reader (action_expert.goal_reader)")
    cfg = model.config
    stats = {k: NormStats.from_dict(model.norm_stats[k]) for k in ("action", "proprio")}

    reads_reflection = cfg.action_expert.goal_reader_reflection
    rng = np.random.default_rng(args.seed)

    def frames(roots: list[str], keep, max_t: int | None = None) -> Frames:
        demos, _ = load_demos([Path(r) for r in roots], cfg.image_size, cfg.proprio_dim, cfg.action_dim,
                              stats=stats)
        pixels, targets, goals, texts, others, labels = [], [], [], {}, [], []
        for j, demo in enumerate(demos):
            if demo.ambiguity or not demo.success or not keep(j):
                continue
            for t in range(demo.length if max_t is None else min(demo.length, max_t)):
                row = subgoal_keypoints(demo, t)[0]
                if demo.subgoal_index[t] == 0 and row[2] > 0:
                    # the frame's rationale too when the model's reader reads one (goal_reader_reflection)
                    reflection = frame_rationale(demo, t, rng) if reads_reflection else None
                    goal = texts.setdefault(model.processor.reader_text(demo.instruction, None, reflection),
                                            len(texts))
                    pixels.append(demo.frames[t])
                    targets.append(row[:2])
                    goals.append(goal)
                    item = (demo.subgoal(t) or {}).get("object")
                    size = float(demo.frames.shape[1])
                    others.append(np.array([[(b[0] + b[2]) / size - 1, (b[1] + b[3]) / size - 1]
                                            for name, b in demo.boxes[t].items() if name != item]).reshape(-1, 2))
                    labels.append(f"{demo.family} {demo.variant} seed {demo.seed} t {t}")
        if not targets:
            raise SystemExit(f"{' '.join(roots)}: no frame with a visible item in a demo without an ambiguity")
        return Frames(model.processor.pixels(pixels).float(), torch.from_numpy(np.stack(targets)),
                      torch.tensor(goals), list(texts), np.stack(pixels), others, labels)

    def scene_frames(paths: list[str]) -> Frames:
        scenes = load_scene_frames(paths, cfg.image_size)  # checked as stage 1 reads them
        columns = [np.load(p) for p in paths]  # what the measure reads beyond what stage 1 does
        others = np.concatenate([c["others"] for c in columns])
        families = np.concatenate([c["family"] for c in columns])
        keep = scenes.targets[:, 0, 2] > 0
        texts: dict[str, int] = {}
        goals = [texts.setdefault(model.processor.reader_text(str(i), None, None), len(texts))
                 for i in scenes.instructions[keep]]
        return Frames(model.processor.pixels(list(scenes.images[keep])).float(),
                      torch.from_numpy(scenes.targets[keep, 0, :2]), torch.tensor(goals), list(texts),
                      scenes.images[keep], [o[o[:, 2] > 0, :2] for o in others[keep]],
                      [f"{f} scene" for f in families[keep]])

    sets = {"train": frames(args.data, lambda j: j % 10 != 0), "held-out": frames(args.data, lambda j: j % 10 == 0)}
    if args.scenes_eval:
        sets["scenes"] = scene_frames([args.scenes_eval])
    if args.visited:
        sets["visited"] = frames(args.visited, (lambda j: j % 2 == 1) if args.train_visited else (lambda j: True),
                                 VISITED_FRAMES)
    train = [sets["train"]] + ([frames(args.visited, lambda j: j % 2 == 0)] if args.train_visited else [])
    extra = ([frames(args.extra, lambda j: True)] if args.extra else []) + (
        [scene_frames(args.scenes)] if args.scenes else [])
    print(", ".join(f"{name} {len(s)} frames" for name, s in sets.items())
          + (f", visited trained on {len(train[1])}" if args.train_visited else "")
          + "".join(f", extra trained on {len(e)}" for e in extra), flush=True)
    train += extra

    ae = cfg.action_expert
    if args.steps:
        reader = KeypointEncoder(ae.hidden_size, args.channels or ae.conv_channels, ae.conv_keypoints,
                                 ae.goal_reader_dim, args.blocks)
        goal_encoder = GoalEncoder(model.language_model.embed_tokens.weight.shape[1], ae.goal_reader_dim)
        print(f"reader: {args.blocks} blocks, {sum(p.numel() for p in reader.parameters())} parameters", flush=True)
    else:  # the checkpoint's own reader, as trained with the DiT
        reader, goal_encoder = model.action_expert.keypoints, model.action_expert.goal_encoder
        print(f"the checkpoint's reader: {len(reader.blocks)} blocks", flush=True)
    embeds = {id(s): _embeds(model, s.texts) for s in [*sets.values(), *train]}
    if args.steps:
        _train(args, reader, goal_encoder, train, embeds,
               lambda: " | ".join(f"{name} {_errors(reader, goal_encoder, s, embeds[id(s)], cfg.image_size)[0]}"
                                  for name, s in sets.items()))
    else:
        for name, s in sets.items():
            line, errors, _, pick = _errors(reader, goal_encoder, s, embeds[id(s)], cfg.image_size)
            variants = np.array([s.labels[i].split()[1] for i in pick])
            by_variant = ", ".join(f"{v} {errors[torch.from_numpy(variants == v)].mean():.2f}"
                                   for v in sorted(set(variants)))
            print(f"{name}: {line}; mean by variant: {by_variant}", flush=True)
    if args.save_worst:
        name, worst = list(sets.items())[-1]
        _save_worst(args.save_worst, worst, *_errors(reader, goal_encoder, worst, embeds[id(worst)],
                                                    cfg.image_size)[1:])
        print(f"{args.save_worst}: the 12 {name} frames with the largest error (green: label, red: reader)")
    return 0


def _train(args: argparse.Namespace, reader: KeypointEncoder, goal_encoder: GoalEncoder, train: list[Frames],
           embeds: dict, report) -> None:
    params = [*reader.parameters(), *goal_encoder.parameters()]
    optimizer = torch.optim.AdamW(params, lr=args.lr, weight_decay=1e-4)
    schedule = (torch.optim.lr_scheduler.ConstantLR(optimizer, factor=1.0) if args.constant_lr else
                torch.optim.lr_scheduler.OneCycleLR(optimizer, args.lr, total_steps=args.steps, pct_start=0.05))
    weights = torch.tensor([len(s) for s in train], dtype=torch.float)
    start = time.time()
    for step in range(1, args.steps + 1):
        part = train[int(torch.multinomial(weights, 1))] if len(train) > 1 else train[0]
        idx = torch.randint(0, len(part), (args.batch_size,))
        pixels, targets = _shift(part.pixels[idx], part.targets[idx])
        ids, mask = embeds[id(part)]
        points = reader.locate(pixels, goal_encoder(ids[part.goal[idx]], mask[part.goal[idx]]))
        loss = keypoint_loss(points, torch.cat([targets[:, None], torch.ones(len(idx), 1, 1)], -1))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        schedule.step()
        if step % 500 == 0 or step == args.steps:
            with torch.no_grad():
                line = report()
            print(f"step {step} loss {loss.item():.5f} ({time.time() - start:.0f} s) | {line}", flush=True)


@torch.no_grad()
def _embeds(model: CollabVLA, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
    """The frozen token embeddings (G, L, d) and mask (G, L) of the goal texts, as the goal reader reads them."""
    ids, mask = model.processor.reader_goal_ids(texts)
    return model.tokens.embed(ids, model.language_model.embed_tokens).float(), mask


def _shift(pixels: torch.Tensor, targets: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """One random shift of up to ``SHIFT`` pixels for the batch (edge padding, as ``data.augment``)."""
    dy, dx = draw_shift(SHIFT)
    size = pixels.shape[-1]
    padded = nn.functional.pad(pixels, (SHIFT,) * 4, mode="replicate")[..., dy:dy + size, dx:dx + size]
    return padded, targets + torch.tensor([(SHIFT - dx) * 2 / size, (SHIFT - dy) * 2 / size])


@torch.no_grad()
def _errors(reader: KeypointEncoder, goal_encoder: GoalEncoder, frames: Frames, embeds,
            size: int) -> tuple[str, torch.Tensor, torch.Tensor, np.ndarray]:
    """Keypoint 0's error in pixels on ``MAX_EVAL`` frames drawn once (seed 0) from ``frames`` (all when fewer):
    a summary line (mean / median / 90th percentile, and the share of frames where it lands nearer another object
    than the item), the errors, the points and the frames' indices."""
    ids, mask = embeds
    code = goal_encoder(ids, mask)
    pick = torch.randperm(len(frames), generator=torch.Generator().manual_seed(0))[:MAX_EVAL].sort().values
    points = torch.cat([reader.locate(frames.pixels[i], code[frames.goal[i]])[:, 0] for i in pick.split(256)])
    errors = ((points - frames.targets[pick]) * size / 2).norm(dim=-1)
    wrong = [bool(len(frames.others[i])) and float(np.linalg.norm(frames.others[i] - p, axis=1).min())
             < float(np.linalg.norm(frames.targets[i].numpy() - p)) for i, p in zip(pick.tolist(), points.numpy(),
                                                                                     strict=True)]
    line = (f"{errors.mean():.2f} / {errors.median():.2f} / {errors.quantile(0.9):.2f} px, "
            f"nearer another object {100 * np.mean(wrong):.0f}%")
    return line, errors, points, pick.numpy()


def _save_worst(path: str, frames: Frames, errors: torch.Tensor, points: torch.Tensor, pick: np.ndarray,
                count: int = 12) -> None:
    from PIL import Image, ImageDraw

    tile, cols = 192, 4
    grid = Image.new("RGB", (tile * cols, tile * -(-count // cols)))
    for k, j in enumerate(errors.argsort(descending=True)[:count].tolist()):
        i = int(pick[j])
        im = Image.fromarray(frames.images[i]).resize((tile, tile), Image.NEAREST)
        draw = ImageDraw.Draw(im)
        for (x, y), colour in ((frames.targets[i].tolist(), (0, 255, 0)), (points[j].tolist(), (255, 0, 0))):
            cx, cy = (x + 1) * tile / 2, (y + 1) * tile / 2
            draw.ellipse([cx - 5, cy - 5, cx + 5, cy + 5], outline=colour, width=2)
        draw.text((4, 4), f"{frames.labels[i]}: {errors[j]:.1f} px", fill=(255, 255, 0))
        grid.paste(im, ((k % cols) * tile, (k // cols) * tile))
    grid.save(path)


if __name__ == "__main__":
    raise SystemExit(main())
