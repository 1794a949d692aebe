"""The paper-size model on this machine: parameter counts, one policy step, one optimiser step per stage.

Run: ``.venv/bin/python benchmarks/full_size.py [--dtype bfloat16] [--device cpu|cuda] [--text-layers N]
[--vision-layers N] [--batch-size 1] [--train-steps 1] [--skip-train] [--out FILE]``. Prints a Markdown table and
writes it as JSON with ``--out`` (``scripts/gpu_check.sh`` runs it on a GPU).

* Parameter counts (total, trainable in stage 1 and 2) of ``internvl2_5_4b`` are read off the model built on the
  ``meta`` device: exact, and free of memory.
* The timings build the preset for real, random weights, in ``--dtype``: one ``CollabPolicy.step`` on a 448 px
  frame (DDIM 10 steps; the reflection as long as ``max_reflection_tokens`` allows, since random weights never
  stop) and one that reuses it (``reflect_every=4``: one forward over prompt, cached reflection and ``[ACT]``, then
  the DiT), then
  stage-1 and stage-2 AdamW steps on ``--batch-size`` samples (``--train-steps`` timed after one warm-up when more
  than one), with the peak memory after each (max RSS; on CUDA also the peak allocated GPU memory).
  ``--text-layers`` / ``--vision-layers`` keep every width and cut only the depth, so a machine
  without the memory or the time for 3.9 B parameters still measures per-layer costs (the table says so).
* ``matmul`` rows: one (256 x 2048) @ (2048 x 2048) product in float32 and in bfloat16 on this CPU, and their
  ratio. A CPU without native bfloat16 arithmetic (no AVX-512 BF16 or AMX) emulates it, many times slower than
  float32: use float32 there (``--dtype float32``) and bfloat16 on GPUs.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import time
from pathlib import Path

import numpy as np
import torch

from collabvla import CollabPolicy, CollabVLA, CollabVLAConfig, Observation
from collabvla.policy.config import PolicyConfig
from model import _sample as benchmark_sample  # benchmarks/model.py: the same training sample


def _rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2


def _matmul_gflops(dtype: torch.dtype, repeats: int = 3) -> float:
    a, w = torch.randn(256, 2048, dtype=dtype), torch.randn(2048, 2048, dtype=dtype)
    a @ w
    t = time.perf_counter()
    for _ in range(repeats):
        a @ w
    return 2 * 256 * 2048 * 2048 * repeats / (time.perf_counter() - t) / 1e9


def _config(dtype: str, text_layers: int | None, vision_layers: int | None) -> CollabVLAConfig:
    cfg = CollabVLAConfig.preset("internvl2_5_4b", dtype=dtype)
    b = cfg.backbone
    text = b.text if text_layers is None else dataclasses.replace(b.text, num_layers=text_layers)
    vision = b.vision if vision_layers is None else dataclasses.replace(b.vision, num_layers=vision_layers)
    return dataclasses.replace(cfg, backbone=dataclasses.replace(b, text=text, vision=vision))


def parameter_counts(cfg: CollabVLAConfig) -> dict[str, int]:
    with torch.device("meta"):
        model = CollabVLA(cfg)
    counts = {"total": model.num_parameters()}
    for stage in (1, 2):
        model.set_stage(stage)
        counts[f"trainable_stage{stage}"] = model.num_parameters(trainable_only=True)
    return counts


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _optimiser_steps(model: CollabVLA, stage: int, batch: dict, steps: int) -> float:
    """Seconds per AdamW step of ``stage`` (the mean of ``steps`` after one warm-up when ``steps`` > 1)."""
    model.set_stage(stage)
    model.train()
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=1e-4)

    def one() -> None:
        loss = model(batch)["loss"]
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
        if not torch.isfinite(loss):
            raise RuntimeError(f"stage {stage}: the loss is not finite ({loss.item()})")

    if steps > 1:
        one()
    _sync(model.device)
    t = time.perf_counter()
    for _ in range(steps):
        one()
    _sync(model.device)
    return (time.perf_counter() - t) / steps


def _gpu_gb(device: torch.device) -> float | None:
    return torch.cuda.max_memory_allocated(device) / 1024**3 if device.type == "cuda" else None


def measure(dtype: str, text_layers: int | None, vision_layers: int | None, train: bool, device: str = "cpu",
            batch_size: int = 1, train_steps: int = 1) -> dict:
    cfg = _config(dtype, text_layers, vision_layers)
    out: dict = {"dtype": dtype, "text_layers": cfg.backbone.text.num_layers,
                 "vision_layers": cfg.backbone.vision.num_layers, "threads": torch.get_num_threads()}
    out["parameters_full_size"] = parameter_counts(_config(dtype, None, None))
    out["matmul_gflops"] = {"float32": _matmul_gflops(torch.float32), "bfloat16": _matmul_gflops(torch.bfloat16, 1)}
    t = time.perf_counter()
    torch.manual_seed(0)
    dev = torch.device(device)
    model = CollabVLA(cfg).to(dev).eval()
    _sync(dev)
    out["device"] = str(dev)
    out["build_s"], out["rss_after_build_gb"] = time.perf_counter() - t, _rss_gb()
    out["parameters_built"] = model.num_parameters()
    rng = np.random.default_rng(0)
    policy = CollabPolicy(model, human=None, config=PolicyConfig(reflect_every=4))
    policy.reset("put the red cube on the blue plate")
    for name in ("policy_step_s", "policy_step_cached_reflection_s"):  # a reflecting step, then one reusing it
        frame = Observation(image=rng.integers(0, 256, (cfg.image_size, cfg.image_size, 3), dtype=np.uint8),
                            proprio=rng.normal(size=cfg.proprio_dim).astype(np.float32))
        t = time.perf_counter()
        result = policy.step(frame)
        _sync(dev)
        out[name] = time.perf_counter() - t
        out[name.replace("_s", "_phases_s")] = {k: round(v, 3) for k, v in result.timing.items()}
        out[name.replace("_s", "_actions_finite")] = bool(np.isfinite(result.actions).all())
    out["rss_after_step_gb"], out["gpu_after_step_gb"] = _rss_gb(), _gpu_gb(dev)
    if train:
        out["batch_size"] = batch_size
        batch = model.processor.collate([benchmark_sample(rng, cfg) for _ in range(batch_size)])
        for stage in (1, 2):
            out[f"stage{stage}_step_s"] = _optimiser_steps(model, stage, batch, train_steps)
            out[f"rss_after_stage{stage}_gb"], out[f"gpu_after_stage{stage}_gb"] = _rss_gb(), _gpu_gb(dev)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dtype", default="bfloat16", choices=("float32", "bfloat16"))
    ap.add_argument("--text-layers", type=int, default=None, help="LM depth (default: the preset's 36)")
    ap.add_argument("--vision-layers", type=int, default=None, help="vision tower depth (default: the preset's 24)")
    ap.add_argument("--skip-train", action="store_true", help="no optimiser steps")
    ap.add_argument("--counts-only", action="store_true",
                    help="only the parameter counts and the matmul rows (builds nothing; seconds)")
    ap.add_argument("--device", default="cpu", help="cpu, cuda, cuda:1, ... (default cpu)")
    ap.add_argument("--batch-size", type=int, default=1, help="samples per optimiser step (default 1)")
    ap.add_argument("--train-steps", type=int, default=1, help="optimiser steps timed per stage (default 1)")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--out", type=Path, default=None, help="also write the numbers as JSON")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.counts_only:
        p = parameter_counts(_config(args.dtype, None, None))
        mm = {"float32": _matmul_gflops(torch.float32), "bfloat16": _matmul_gflops(torch.bfloat16, 1)}
        print(f"| internvl2_5_4b, {torch.get_num_threads()} thread(s) | value |\n|---|---|")
        print(f"| parameters, total / trainable in stage 1 / in stage 2 | {p['total'] / 1e9:.3f} B / "
              f"{p['trainable_stage1'] / 1e6:.1f} M / {p['trainable_stage2'] / 1e6:.1f} M |")
        print(f"| matmul 256x2048x2048 on this CPU, float32 / bfloat16 | {mm['float32']:.1f} / {mm['bfloat16']:.2f} "
              f"GFLOP/s ({mm['float32'] / mm['bfloat16']:.0f}x) |")
        if args.out:
            args.out.write_text(json.dumps({"parameters_full_size": p, "matmul_gflops": mm}, indent=2))
        return
    r = measure(args.dtype, args.text_layers, args.vision_layers, not args.skip_train, args.device, args.batch_size,
                args.train_steps)
    full = r["text_layers"] == 36 and r["vision_layers"] == 24
    p = r["parameters_full_size"]
    rows = [
        ("parameters, total (full size, meta device)", f"{p['total'] / 1e9:.3f} B"),
        ("parameters, trainable in stage 1", f"{p['trainable_stage1'] / 1e6:.1f} M"),
        ("parameters, trainable in stage 2", f"{p['trainable_stage2'] / 1e6:.1f} M"),
        ("matmul 256x2048x2048, float32 / bfloat16", f"{r['matmul_gflops']['float32']:.1f} / "
         f"{r['matmul_gflops']['bfloat16']:.2f} GFLOP/s "
         f"({r['matmul_gflops']['float32'] / r['matmul_gflops']['bfloat16']:.0f}x)"),
        (f"model measured below ({r['dtype']})", ("full size" if full else
         f"full widths, {r['text_layers']} of 36 LM layers, {r['vision_layers']} of 24 vision layers") +
         f", {r['parameters_built'] / 1e9:.3f} B parameters"),
        ("build", f"{r['build_s']:.1f} s, peak RSS {r['rss_after_build_gb']:.1f} GB"),
        ("one CollabPolicy.step (reflecting), 448 px, DDIM 10", f"{r['policy_step_s']:.2f} s; phases "
         f"{r['policy_step_phases_s']}"),
        ("one CollabPolicy.step (cached reflection)", f"{r['policy_step_cached_reflection_s']:.2f} s; phases "
         f"{r['policy_step_cached_reflection_phases_s']}"),
        ("peak memory after the steps", f"RSS {r['rss_after_step_gb']:.1f} GB"
         + (f", GPU {r['gpu_after_step_gb']:.1f} GB" if r["gpu_after_step_gb"] is not None else "")),
    ]
    for stage in (1, 2):
        if f"stage{stage}_step_s" in r:
            gpu = r[f"gpu_after_stage{stage}_gb"]
            rows.append((f"stage-{stage} AdamW step, batch {r['batch_size']}",
                         f"{r[f'stage{stage}_step_s']:.2f} s ({1 / r[f'stage{stage}_step_s']:.2f} steps/s), peak RSS "
                         f"{r[f'rss_after_stage{stage}_gb']:.1f} GB" + (f", GPU {gpu:.1f} GB" if gpu else "")))
    print(f"| internvl2_5_4b on {r['device']}, {r['threads']} thread(s) | value |")
    print("|---|---|")
    for k, v in rows:
        print(f"| {k} | {v} |")
    if args.out:
        args.out.write_text(json.dumps(r, indent=2))


if __name__ == "__main__":
    main()
