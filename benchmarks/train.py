"""Training throughput of the ``tiny`` preset: samples/s per stage, 1 vs 2 processes (DDP, gloo), peak memory.

Each measurement is a real ``collabvla.train.trainer.train`` run in fresh processes (``torchrun`` for 2) on an
in-memory dataset of random 64x64 samples with the shapes ``collabvla collect`` writes (proprio 8, action 4),
1 torch thread per process. samples/s counts all processes together and leaves out the first ``--warmup``
optimizer steps; peak memory is the largest resident set (max RSS) of one process.

    python benchmarks/train.py                       # both stages, 1 and 2 processes, batch 8 per process
    python benchmarks/train.py --stages 1 --steps 30 --batch-size 4

On a shared 2-core CPU the 2-process numbers measure contention as much as scaling: read them with the
machine's load (printed) in mind.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
from pathlib import Path


def _samples(config, n: int, seed: int = 0):
    import numpy as np

    from collabvla.model.processor import Sample

    rng = np.random.default_rng(seed)
    size = config.image_size
    phrases = ("grasp the red cube now", "move left to the blue cup", "which cup do you mean?")
    return [
        Sample(
            image=rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
            past_image=rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
            proprio=rng.uniform(-1, 1, config.proprio_dim).astype(np.float32),
            goal_text="put the red cube on the blue plate",
            reflection=phrases[i % len(phrases)],
            actions=rng.uniform(-1, 1, (config.chunk_size, config.action_dim)).astype(np.float32),
            ask=float(i % 3 == 2),
        )
        for i in range(n)
    ]


class _Samples:
    def __init__(self, samples):
        self.samples = samples

    def __len__(self):
        return len(self.samples)

    def __getitem__(self, i):
        return self.samples[i]


def worker(args: argparse.Namespace) -> int:
    """One process of one measurement (run under torchrun for 2 processes)."""
    import torch

    torch.set_num_threads(1)
    from collabvla.config import CollabVLAConfig
    from collabvla.train.stages import fresh_model, prepare_model
    from collabvla.train.trainer import TrainConfig, train

    config = CollabVLAConfig.preset("tiny")
    dataset = _Samples(_samples(config, 64))
    if args.stage == 1:
        model = fresh_model(config, 1)
    else:
        model = prepare_model(config, 2, init=args.init)
    cfg = TrainConfig(
        stage=args.stage,
        steps=args.steps,
        batch_size=args.batch_size,
        save_every=10**9,
        warmup_steps=0,
        progress=False,
        plot=False,
        report_to="none",
    )
    result = train(model, dataset, cfg, args.out, save_model=False)
    rank = int(os.environ.get("RANK", "0"))
    Path(args.out, f"bench-rank{rank}.json").write_text(json.dumps({"peak_mb": result.peak_memory_mb}))
    return 0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def measure(stage: int, procs: int, args: argparse.Namespace, work: Path, init: Path) -> dict:
    out = work / f"stage{stage}-p{procs}"
    script = [str(Path(__file__).resolve()), "--worker", "--stage", str(stage), "--out", str(out)]
    script += ["--steps", str(args.steps), "--batch-size", str(args.batch_size), "--init", str(init)]
    if procs == 1:
        cmd = [sys.executable, *script]
    else:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", str(procs)]
        cmd += ["--master-port", str(_free_port()), *script]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"stage {stage}, {procs} process(es) failed:\n{proc.stderr[-3000:]}")
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    first, last = rows[args.warmup - 1], rows[-1]
    rate = (last["samples"] - first["samples"]) / (last["elapsed_s"] - first["elapsed_s"])
    peaks = [json.loads(p.read_text())["peak_mb"] for p in out.glob("bench-rank*.json")]
    return {
        "stage": stage,
        "procs": procs,
        "global_batch": args.batch_size * procs,
        "samples_per_s": rate,
        "steps_per_s": rate / (args.batch_size * procs),
        "peak_mb": max(peaks),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stages", type=int, nargs="+", default=[1, 2], choices=(1, 2))
    parser.add_argument("--procs", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--steps", type=int, default=20, help="optimizer steps per measurement")
    parser.add_argument("--warmup", type=int, default=3, help="first steps left out of samples/s")
    parser.add_argument("--batch-size", type=int, default=8, help="per process")
    parser.add_argument("--json", default=None, metavar="FILE", help="also write the results as JSON")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--stage", type=int, default=1, help=argparse.SUPPRESS)
    parser.add_argument("--out", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--init", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        return worker(args)
    if args.steps <= args.warmup:
        parser.error("--steps must be larger than --warmup")

    import torch

    from collabvla.config import CollabVLAConfig
    from collabvla.train.stages import fresh_model

    torch.set_num_threads(1)
    results = []
    with tempfile.TemporaryDirectory(prefix="collabvla-bench-train-") as tmp:
        work = Path(tmp)
        init = work / "stage1-init"
        fresh_model(CollabVLAConfig.preset("tiny"), 1).save_pretrained(init)
        for stage in args.stages:
            for procs in args.procs:
                print(f"measuring stage {stage}, {procs} process(es) ...", file=sys.stderr, flush=True)
                results.append(measure(stage, procs, args, work, init))
    load = os.getloadavg()
    print(f"\ntiny preset, {args.steps} steps ({args.warmup} warm-up), batch {args.batch_size} per process, ")
    print(f"1 torch thread per process, {os.cpu_count()} CPUs, load average {load[0]:.1f} {load[1]:.1f} {load[2]:.1f}")
    print(f"{'stage':>5} {'procs':>5} {'global batch':>12} {'samples/s':>10} {'steps/s':>8} {'peak MB/proc':>12}")
    for r in results:
        print(
            f"{r['stage']:>5} {r['procs']:>5} {r['global_batch']:>12} {r['samples_per_s']:>10.1f} "
            f"{r['steps_per_s']:>8.2f} {r['peak_mb']:>12.0f}"
        )
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
