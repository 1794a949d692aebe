"""Model benchmark: parameter counts, forward and action-sampling latency of ``tiny`` on this CPU.

Run: ``.venv/bin/python benchmarks/model.py [--runs 20] [--threads 1]``. Prints a Markdown table; medians over
``--runs`` timed runs after a warm-up. Peak memory is the process's max RSS (``resource``), read after each phase.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import time

import numpy as np
import torch

from collabvla import CollabVLA, CollabVLAConfig
from collabvla.model.processor import Sample


def _sample(rng: np.random.Generator, cfg: CollabVLAConfig) -> Sample:
    s = cfg.image_size
    return Sample(
        image=rng.integers(0, 256, (s, s, 3), dtype=np.uint8),
        past_image=rng.integers(0, 256, (s, s, 3), dtype=np.uint8),
        proprio=rng.normal(size=cfg.proprio_dim).astype(np.float32),
        goal_text="put the red cube on the blue plate",
        reflection="I see the red cube on the left, next I will grasp it",
        actions=rng.uniform(-1, 1, (cfg.chunk_size, cfg.action_dim)).astype(np.float32),
        ask=0.0,
    )


def _median_ms(fn, runs: int) -> float:
    fn()
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1000 * statistics.median(times)


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = CollabVLAConfig.preset(args.preset)
    model = CollabVLA(cfg)
    rng = np.random.default_rng(0)
    rows = [("parameters, total", f"{model.num_parameters() / 1e6:.2f} M")]
    for stage in (1, 2):
        model.set_stage(stage)
        rows.append((f"parameters, trainable in stage {stage}", f"{model.num_parameters(True) / 1e6:.2f} M"))
    model.set_stage(1)
    for batch_size in (1, 8):
        batch = model.processor.collate([_sample(rng, cfg) for _ in range(batch_size)])
        with torch.no_grad():
            fwd = _median_ms(lambda b=batch: model(b), args.runs)
        rows.append((f"training forward (losses), batch {batch_size}", f"{fwd:.1f} ms"))

        def train_step(b=batch):
            model(b)["loss"].backward()
            model.zero_grad(set_to_none=True)

        rows.append((f"training forward+backward, batch {batch_size}", f"{_median_ms(train_step, args.runs):.1f} ms"))
        latent = torch.randn(batch_size, cfg.num_act_queries, model.hidden_size)
        refl = torch.randn(batch_size, model.hidden_size)
        pixels = torch.zeros(batch_size, 3, cfg.image_size, cfg.image_size)
        obs = model.observation_input(pixels, model.encode_images(pixels, with_patches=True)[1])
        g = torch.Generator().manual_seed(0)
        state = torch.zeros(batch_size, cfg.proprio_dim)
        sample_ms = _median_ms(
            lambda lt=latent, r=refl, o=obs, gen=g, st=state: (
                model.action_expert.sample(lt, r, generator=gen, observation=o, proprio=st)
            ),
            args.runs,
        )
        rows.append(
            (
                f"action sampling (DDIM {cfg.action_expert.inference_steps} steps), batch {batch_size}",
                f"{sample_ms:.1f} ms",
            )
        )
    model.eval()
    one = _sample(rng, cfg)
    step = _median_ms(lambda: model.predict_step(one, generator=torch.Generator().manual_seed(0)), args.runs)
    rows.append(("one predict_step (prefill + reflection + [ACT] + DiT), batch 1", f"{step:.1f} ms"))
    rows.append(("peak memory (max RSS)", f"{_rss_mb():.0f} MB"))
    print(f"| {args.preset} on {torch.get_num_threads()} thread(s), medians over {args.runs} runs | value |")
    print("|---|---|")
    for k, v in rows:
        print(f"| {k} | {v} |")


if __name__ == "__main__":
    main()
