"""Where a stage-1 step of the benchmark's recipe spends its time, and what reader options cost, in one run.

Run: ``.venv/bin/python benchmarks/stage1_step.py [--steps 8] [--threads 2] [--batch-size 8]``. Builds ``tiny``
with ``collabvla benchmark``'s stage-1 settings (``collabvla.benchmark.STAGE1_SETTINGS``: the conv reader,
8 extra action frames per sample, the keypoint label, the goal reader) on random samples of the shapes
``collabvla collect`` writes, and times forward + backward + AdamW step of a DiT-only warm-up step
(``train.action_warmup_steps``) and of a joint step, median over ``--steps`` after 2 untimed ones. Rows: the recipe,
then the recipe with each reader option on (``action_expert.detach_labelled_keypoints``, ``first_frame``,
``goal_reader_reflection``, ``conv_blocks=3``, ``wrist_camera``, the latter with ``loss.wrist_keypoints`` or
``wrist_pool=2``), as ratios to the recipe's step in the same run; then the recipe and its wrist-camera row with the
DiT's cross-attention computed as before 2026-12-22 (keys and values broadcast to every noisy copy,
``action_expert.broadcast_keys``), against the fused attention of today's ``CrossAttention``.
Then a profile of the recipe's joint step by operator kind (``torch.profiler``, self CPU time): the reader's
convolutions and group norms against the transformers' matrix products and attention, the optimiser and the rest.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections import defaultdict

import numpy as np
import torch

from action_expert import broadcast_keys  # benchmarks/action_expert.py (run from the repo root as a script)
from collabvla.benchmark import STAGE1_SETTINGS
from collabvla.config import CollabVLAConfig
from collabvla.model.collabvla import CollabVLA
from collabvla.model.processor import ActionFrames, Sample
from collabvla.train.run_config import apply_overrides, parse_overrides

OPTIONS = {
    "recipe (benchmark's stage 1)": [],
    "+ detach_labelled_keypoints": ["model.action_expert.detach_labelled_keypoints=true"],
    "+ first_frame": ["model.action_expert.first_frame=true"],
    "+ goal_reader_reflection": ["model.action_expert.goal_reader_reflection=true"],
    "+ conv_blocks=3": ["model.action_expert.conv_blocks=3"],
    "+ wrist_camera": ["model.action_expert.wrist_camera=true"],
    "+ wrist_camera, wrist_keypoints=5": ["model.action_expert.wrist_camera=true", "model.loss.wrist_keypoints=5"],
    "+ wrist_camera, wrist_pool=2": ["model.action_expert.wrist_camera=true", "model.action_expert.wrist_pool=2"],
}
# operator kinds of the profile, by substrings of the aten op names (the first that matches)
KINDS = (
    ("reader: convolutions", ("convolution", "conv2d", "mkldnn_conv")),
    ("reader: group norms", ("group_norm",)),
    ("matrix products", ("addmm", "::mm", "bmm", "matmul", "linear")),
    ("attention", ("attention", "softmax")),
    ("optimiser", ("_foreach", "adam")),
)


def config_of(settings: list[str]) -> CollabVLAConfig:
    """``tiny`` under the recipe's ``model.*`` settings plus ``settings``."""
    overrides = [o for o in parse_overrides([*STAGE1_SETTINGS, *settings]) if o.under("model")]
    return apply_overrides(CollabVLAConfig.preset("tiny"), overrides, prefix="model")


def frames_per_sample() -> int:
    """``data.action_frames`` of the recipe."""
    return next(int(s.split("=")[1]) for s in STAGE1_SETTINGS if s.startswith("data.action_frames="))


def samples(config: CollabVLAConfig, n: int, m: int, seed: int = 0) -> list[Sample]:
    """``n`` random stage-1 samples, each with ``m`` extra action frames (keypoint targets, goal texts and, where
    the config reads them, first frames and wrist frames)."""
    rng = np.random.default_rng(seed)
    size, first, wrist = config.image_size, config.action_expert.first_frame, config.action_expert.wrist_camera

    def image(*lead: int) -> np.ndarray:
        return rng.integers(0, 256, (*lead, size, size, 3), dtype=np.uint8)

    out = []
    for _ in range(n):
        targets = np.concatenate([rng.uniform(-1, 1, (m, 2, 2)), np.ones((m, 2, 1))], -1).astype(np.float32)
        frames = ActionFrames(
            image(m), rng.normal(size=(m, config.proprio_dim)).astype(np.float32),
            rng.uniform(-1, 1, (m, config.chunk_size, config.action_dim)).astype(np.float32), targets,
            np.array(["Now pick up the red carrot. put the red carrot on the blue plate"] * m, object),
            firsts=image(m) if first else None, wrists=image(m) if wrist else None,
            wrist_keypoints=targets if wrist else None)
        out.append(Sample(
            image=image(), past_image=image(), first_image=image() if first else None,
            wrist_image=image() if wrist else None,
            proprio=rng.normal(size=config.proprio_dim).astype(np.float32),
            goal_text="put the red carrot on the blue plate", reflection="Now pick up the red carrot.",
            actions=rng.uniform(-1, 1, (config.chunk_size, config.action_dim)).astype(np.float32), ask=0.0,
            imitate=True, action_frames=frames,
        ))
    return out


def trainer(config: CollabVLAConfig, batch_size: int):
    """A stage-1 ``tiny`` of ``config`` (seeded), and a function that runs one optimiser step of it on one batch of
    random samples (``frames_only``: a DiT-only warm-up step)."""
    torch.manual_seed(0)
    model = CollabVLA(config)
    model.set_stage(1)
    model.train()
    batch = model.processor.collate(samples(config, batch_size, frames_per_sample()))
    optimiser = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)

    def step(frames_only: bool = False) -> None:
        optimiser.zero_grad(set_to_none=True)
        model(batch, frames_only=frames_only)["loss"].backward()
        optimiser.step()

    return step


def step_times(config: CollabVLAConfig, batch_size: int, steps: int) -> dict[str, float]:
    """Median ms of a warm-up and of a joint step (forward, backward, AdamW step) of ``config``."""
    step, out = trainer(config, batch_size), {}
    for kind, frames_only in (("warm-up", True), ("joint", False)):
        times = []
        for i in range(steps + 2):
            t = time.perf_counter()
            step(frames_only)
            if i >= 2:
                times.append((time.perf_counter() - t) * 1000)
        out[kind] = statistics.median(times)
    return out


def profile(config: CollabVLAConfig, batch_size: int, steps: int) -> dict[str, float]:
    """Self CPU time per operator kind (``KINDS``, then "other") of ``steps`` joint steps, as shares."""
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile

    step = trainer(config, batch_size)
    step()
    with torch_profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(steps):
            step()
    totals: dict[str, float] = defaultdict(float)
    for event in prof.key_averages():
        name = event.key.lower()
        kind = next((k for k, keys in KINDS if any(s in name for s in keys)), "other")
        totals[kind] += event.self_cpu_time_total
    whole = sum(totals.values()) or 1.0
    return {k: totals[k] / whole for k in [*(k for k, _ in KINDS), "other"]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=8, help="timed steps per row (after 2 untimed)")
    parser.add_argument("--batch-size", type=int, default=8, help="stage-1 samples per step (the benchmark's: 8)")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    if args.steps < 1 or args.batch_size < 1 or args.threads < 1:
        parser.error("--steps, --batch-size and --threads must be >= 1")
    torch.set_num_threads(args.threads)
    m = frames_per_sample()
    print(f"stage-1 step of tiny, batch {args.batch_size} + {args.batch_size * m} extra frames, "
          f"{args.threads} threads, median of {args.steps} steps\n")
    print("| stage-1 recipe | warm-up step (ms) | ratio | joint step (ms) | ratio |")
    print("|---|---|---|---|---|")
    base = None
    for name, settings in OPTIONS.items():
        t = step_times(config_of(settings), args.batch_size, args.steps)
        base = base or t
        print(f"| {name} | {t['warm-up']:.0f} | {t['warm-up'] / base['warm-up']:.2f} | {t['joint']:.0f} | "
              f"{t['joint'] / base['joint']:.2f} |")
    for name in ("recipe (benchmark's stage 1)", "+ wrist_camera, wrist_pool=2"):
        # timed again beside its broadcast twin, not read from the table above: a ratio of two adjacent timings
        fused = step_times(config_of(OPTIONS[name]), args.batch_size, args.steps)
        with broadcast_keys():
            old = step_times(config_of(OPTIONS[name]), args.batch_size, args.steps)
        print(f"| {name}, cross-attention keys broadcast (before 2026-12-22) | {old['warm-up']:.0f} | "
              f"{old['warm-up'] / fused['warm-up']:.2f} of fused | {old['joint']:.0f} | "
              f"{old['joint'] / fused['joint']:.2f} of fused |")
    shares = profile(config_of([]), args.batch_size, max(2, args.steps // 2))
    print("\n| joint step of the recipe, self CPU time by operator kind | share |")
    print("|---|---|")
    for kind, share in shares.items():
        print(f"| {kind} | {100 * share:.0f}% |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
