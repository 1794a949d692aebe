"""Collab-Sim throughput per family: env creation, reset time, env steps/s with the policy camera alone and with
the wrist camera too (``sim.make(..., wrist_camera=True)``; their ratio, measured in the same run), and expert
demos per minute with 1 and 2 worker processes. Prints a table.

    .venv/bin/python benchmarks/sim.py [--task all|T [T ...]] [--steps 50] [--demos 6] [--workers 1,2]
        [--image-size 64]

Families whose module does not exist yet are listed as missing. Each worker runs with one torch thread.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
import time


def _demo_worker(args: tuple[str, str, list[int], int]) -> int:
    import torch

    torch.set_num_threads(1)
    from collabvla.sim.experts import close_cached_envs, run_expert

    task, variant, seeds, image_size = args
    ok = 0
    for seed in seeds:
        ok += int(run_expert(task, variant, seed, image_size=image_size).success)
    close_cached_envs()
    return ok


def bench_env(task: str, steps: int, image_size: int = 64, wrist_camera: bool = False) -> dict[str, float]:
    import numpy as np

    import collabvla.sim as sim

    t0 = time.perf_counter()
    env = sim.make(task, variant="basic", seed=0, image_size=image_size, wrist_camera=wrist_camera)
    t_make = time.perf_counter() - t0
    t0 = time.perf_counter()
    for seed in range(3):
        env.reset(seed=seed)
    t_reset = (time.perf_counter() - t0) / 3
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    for _ in range(steps):
        env.step(rng.uniform(-0.3, 0.3, size=env.action_space.shape).astype(np.float32))
    sps = steps / (time.perf_counter() - t0)
    env.close()
    return {"make_s": t_make, "reset_s": t_reset, "steps_per_s": sps}


def bench_demos(task: str, demos: int, workers: int) -> tuple[float, int]:
    """Demos per minute (including each worker's env creation) and how many succeeded."""
    seeds = list(range(demos))
    chunks = [(task, "mix", seeds[i::workers], 64) for i in range(workers)]
    t0 = time.perf_counter()
    if workers == 1:
        ok = _demo_worker(chunks[0])
    else:
        with mp.get_context("spawn").Pool(workers) as pool:
            ok = sum(pool.map(_demo_worker, chunks))
    return demos / (time.perf_counter() - t0) * 60, ok


def main(argv: list[str] | None = None) -> int:
    from collabvla.cli_args import add_task
    from collabvla.sim.names import TASKS

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_task(p, default=TASKS)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--demos", type=int, default=6)
    p.add_argument("--workers", default="1,2")
    p.add_argument("--image-size", type=int, default=64, help="camera side in pixels (default 64, as collect)")
    a = p.parse_args(argv)
    tasks = list(a.task)
    workers = [int(w) for w in a.workers.split(",")]
    import torch

    torch.set_num_threads(1)
    head = f"{'task':<24} {'make s':>7} {'reset s':>8} {'steps/s':>8} {'+wrist':>8} {'ratio':>6}" + "".join(
        f" {f'demos/min w={w}':>16}" for w in workers)
    print(f"{a.image_size}x{a.image_size} cameras; steps/s: the policy camera alone, +wrist: with the wrist camera")
    print(head)
    print("-" * len(head))
    for task in tasks:
        e = bench_env(task, a.steps, a.image_size)
        wrist = bench_env(task, a.steps, a.image_size, wrist_camera=True)["steps_per_s"]
        row = (f"{task:<24} {e['make_s']:>7.1f} {e['reset_s']:>8.2f} {e['steps_per_s']:>8.1f} {wrist:>8.1f} "
               f"{e['steps_per_s'] / wrist:>6.2f}")
        for w in workers:
            rate, ok = bench_demos(task, a.demos, w)
            row += f" {f'{rate:.1f} ({ok}/{a.demos} ok)':>16}"
        print(row, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
