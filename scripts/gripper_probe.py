"""What times a trained model's grasp? Which input its gripper follows on the way to the item (a diagnosis)

    .venv/bin/python scripts/gripper_probe.py --checkpoint runs/s1/model --data runs/data/a runs/data/b \
        [--frames 24 --shift 3 --threads 2]

The closed-loop diagnosis (``scripts/grasp_diagnosis.py``) finds the policy's first close at the same policy step
in most episodes, wherever the arm is. This asks which input decides *when* the chunk closes. On the held-out
episodes of the datasets (``collabvla.data.splits``), per pick-and-place family, on text-goal frames ``t`` of the
approach (before the demo's first close ``c``, with ``c`` inside the chunk starting at ``t``):

* **close index**: the first action of the teacher-forced chunk (``CollabVLA.teacher_forced_actions``) whose
  gripper command, in robot units, is < 0 (closed); the chunk's length when none is. The demo's own is ``c - t``.
* **tracks**: the mean absolute gap between the model's and the demo's close index, and their correlation
  across frames (a model that times its close by the scene follows ``c - t``).
* **swaps**: the close index again with one input taken from frame ``t - shift`` (earlier) or ``t + shift``
  (later, clipped to the demo) of the same demo, everything else from ``t``: the policy camera's frame (and its
  [PAST] frame, moved alike), the wrist camera's frame, the proprio. An input that times the close moves the index
  by about ``+shift`` when earlier and ``-shift`` when later; one the gripper ignores moves it by ~0. ``|dg|``:
  the mean absolute change of the chunk's gripper commands (robot units, open +1 / closed -1), which also sees a
  change too small to move the first close.

The sampling noise is the same (one seed) for every variant of a frame. Needs a checkpoint whose action path is
the DiT (not the token head); the wrist row needs a model that reads a wrist camera.
"""

from __future__ import annotations

import dataclasses
from collections import defaultdict

import numpy as np
import torch
from condition_probe import load_probe, probe_parser  # scripts/condition_probe.py (run as a script)

from collabvla.data.norm_stats import NormStats
from collabvla.model.collabvla import CollabVLA
from collabvla.sim.names import MISS_TASKS

GRIPPER = -1  # the gripper command is the action's last dimension


def first_close(gripper: np.ndarray) -> int:
    """Index of the first closed (< 0) command of a chunk's gripper commands; their length when none is."""
    closed = np.flatnonzero(gripper < 0)
    return int(closed[0]) if closed.size else len(gripper)


def pick_frames(ds, per_family: int, chunk: int, seed: int) -> dict[str, list]:
    """Up to ``per_family`` (recipe index, demo, t, c) per pick-and-place family: text-goal frames of the approach,
    the demo's first close ``c`` within the chunk from ``t``, at most one recipe per frame."""
    out: dict[str, list] = defaultdict(list)
    seen = set()
    for i in np.random.default_rng(seed).permutation(len(ds)):
        r = ds.recipes[int(i)]
        if r.source != "text_goal":  # a demo frame under its text goal (never a LLaVA or dialogue row)
            continue
        demo = ds.demos[r.demo]
        if demo.family not in MISS_TASKS or len(out[demo.family]) >= per_family or (r.demo, r.t) in seen:
            continue
        c = first_close(demo.raw_gripper)
        if 0 < c - r.t < chunk and r.t >= 1:
            seen.add((r.demo, r.t))
            out[demo.family].append((int(i), demo, r.t, c))
    return dict(out)


def moved(s, demo, t: int, to: int, what: str):
    """Sample ``s`` (of frame ``t``) with input ``what`` taken from frame ``to`` of ``demo``."""
    if what == "policy camera":
        past = None if s.past_image is None else demo.frames[max(0, to - 1)]
        return dataclasses.replace(s, image=demo.frames[to], past_image=past)
    if what == "wrist camera":
        return dataclasses.replace(s, wrist_image=demo.wrist_frames[to])
    if what == "proprio":
        return dataclasses.replace(s, proprio=demo.proprio[to].copy())
    raise ValueError(what)


@torch.no_grad()
def grippers(model: CollabVLA, samples: list, stats: NormStats | None, seed: int) -> np.ndarray:
    """Each sample's gripper commands (N, k) in robot units, in its teacher-forced chunk (the same noise for every
    call)."""
    batch = model.processor.collate(samples)
    pred = model.teacher_forced_actions(batch, generator=torch.Generator().manual_seed(seed)).float().cpu().numpy()
    return (stats.unnormalize(pred) if stats else pred)[..., GRIPPER]


def close_indices(gripper: np.ndarray) -> np.ndarray:
    return np.array([first_close(g) for g in gripper])


def probe_family(model: CollabVLA, ds, items: list, shift: int, stats: NormStats | None, seed: int) -> str:
    samples = [ds[i] for i, *_ in items]
    demo_idx = np.array([c - t for _, _, t, c in items])
    real_g = grippers(model, samples, stats, seed)
    real = close_indices(real_g)
    gap = float(np.abs(real - demo_idx).mean())
    corr = float(np.corrcoef(real, demo_idx)[0, 1]) if real.std() > 0 and demo_idx.std() > 0 else float("nan")
    cells = [f"demo {demo_idx.mean():.1f}", f"model {real.mean():.1f}", f"|gap| {gap:.1f}", f"corr {corr:+.2f}"]
    inputs = ["policy camera", "proprio"] + (["wrist camera"] if model.config.action_expert.wrist_camera else [])
    for what in inputs:
        moves = []
        for sign, name in ((-1, "earlier"), (1, "later")):
            swapped = [moved(s, demo, t, int(np.clip(t + sign * shift, 0, demo.length - 1)), what)
                       for s, (_, demo, t, _) in zip(samples, items, strict=True)]
            g = grippers(model, swapped, stats, seed)
            moves.append(f"{name} {(close_indices(g) - real).mean():+.1f} (|dg| {np.abs(g - real_g).mean():.2f})")
        cells.append(f"{what}: " + " / ".join(moves))
    return ", ".join(cells)


def main() -> None:
    parser = probe_parser(__doc__)
    parser.add_argument("--frames", type=int, default=24, help="approach frames per family (default 24)")
    parser.add_argument("--shift", type=int, default=3, help="control steps an input is moved by (default 3)")
    args = parser.parse_args()
    model, heldout = load_probe(args)
    if model.emits_action_tokens:
        parser.error("--checkpoint: the token head has no DiT chunk to probe")
    stats = NormStats.from_dict(model.norm_stats["action"]) if (model.norm_stats or {}).get("action") else None
    print(f"close index: the first closed action of the chunk (0-{model.config.chunk_size}); input moves by "
          f"{args.shift} control steps: the close index's mean change", flush=True)
    for family, items in sorted(pick_frames(heldout, args.frames, model.config.chunk_size, args.seed).items()):
        line = probe_family(model, heldout, items, args.shift, stats, args.seed)
        print(f"{family} ({len(items)} frames): {line}", flush=True)


if __name__ == "__main__":
    main()
