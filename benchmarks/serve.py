"""Load test of the policy server: N concurrent clients on loopback, a bounded number of requests each.

The server runs in its own process (so the clients' Python does not share its GIL) on 127.0.0.1 and a free
port; each client thread opens one connection, sends ``--requests`` observations with its own prompt and
checks every reply for its own dialogue (step counter, request id and, with the stand-in, the echoed
prompt), so state mixed between clients is counted as an error. Reports round-trip p50/p99 (client side),
the server's own overhead beyond model time (``server_timing``: ``total_ms - infer_ms - queue_ms``, where
``queue_ms`` is the wait for a worker busy with other clients' model time, reported on its own), errors.

    python benchmarks/serve.py                                  # fast stand-in policy, 8 x 200, 128x128
    python benchmarks/serve.py --policy tiny --requests 20      # the real tiny CollabVLA (random weights)

Targets: overhead <= 5 ms p50 with a 128x128 image; 8 x 200 with zero errors and no mixed state.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field

import numpy as np


class StandInPolicy:
    """A fast policy with CollabPolicy's interface: zero actions, a reflection that echoes its own state."""

    def __init__(self, chunk_size: int = 8, action_dim: int = 4) -> None:
        self.shape = (chunk_size, action_dim)
        self.instruction, self.steps = "", 0

    def reset(self, instruction: str, goal_images: tuple = ()) -> None:
        self.instruction, self.steps = instruction, 0

    def step(self, obs):
        from collabvla.policy.types import StepResult

        self.steps += 1
        return StepResult(np.zeros(self.shape, np.float32), f"{self.instruction} step {self.steps}", False)


def _serve(policy: str, checkpoint: str | None, workers: int, ports: mp.Queue) -> None:
    """The server process: serve the stand-in or a tiny CollabVLA until SIGTERM."""
    import asyncio

    from collabvla.serving.protocol import ObservationSpec
    from collabvla.serving.server import PolicyServer, ServerConfig

    config = ServerConfig(host="127.0.0.1", port=0, workers=workers)
    if policy == "stand-in":
        spec = ObservationSpec(image_size=128, proprio_dim=8, action_dim=4, chunk_size=8)
        server = PolicyServer(StandInPolicy, spec, model_config=None, config=config)
    else:
        import torch

        from collabvla import CollabVLA, CollabVLAConfig

        torch.set_num_threads(1)
        if checkpoint is None:
            checkpoint = tempfile.mkdtemp(prefix="serve-bench-") + "/tiny"
            CollabVLA(CollabVLAConfig.preset("tiny")).save_pretrained(checkpoint)
        server = PolicyServer.for_model(CollabVLA.from_pretrained(checkpoint), config)

    async def main() -> None:
        task = asyncio.create_task(server.serve())
        await server.ready.wait()
        ports.put(server.port)
        await task

    asyncio.run(main())


@dataclass
class ClientStats:
    round_trip_ms: list[float] = field(default_factory=list)
    overhead_ms: list[float] = field(default_factory=list)
    infer_ms: list[float] = field(default_factory=list)
    queue_ms: list[float] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)


def _client(index: int, port: int, requests: int, image_size: int, check_echo: bool, out: ClientStats) -> None:
    from collabvla.serving.client import CollabClient

    rng = np.random.default_rng(index)
    image = rng.integers(0, 256, (image_size, image_size, 3), dtype=np.uint8)
    prompt = f"client {index}: pick the red cube"
    try:
        client = CollabClient(port=port, timeout_s=120.0)
    except Exception as exc:  # counted and reported, never hidden
        out.errors.append(f"connect: {exc}")
        return
    with client:
        for n in range(1, requests + 1):
            obs = {
                "observation/image": image,
                "observation/state": np.full(8, index, np.float32),
                "prompt": prompt,
                "request_id": f"{index}-{n}",
            }
            start = time.perf_counter()
            try:
                reply = client.infer(obs)
            except Exception as exc:
                out.errors.append(f"request {n}: {type(exc).__name__}: {exc}")
                continue
            out.round_trip_ms.append((time.perf_counter() - start) * 1000.0)
            timing = reply["server_timing"]
            out.overhead_ms.append(timing["total_ms"] - timing["infer_ms"] - timing["queue_ms"])
            out.infer_ms.append(timing["infer_ms"])
            out.queue_ms.append(timing["queue_ms"])
            mixed = reply["step"] != n or reply["episode"] != 1 or reply["request_id"] != f"{index}-{n}"
            if check_echo and reply["reflection"] != f"{prompt} step {n}":
                mixed = True
            if mixed:
                out.errors.append(f"request {n}: state mixed: step {reply['step']}, {reply['reflection']!r}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clients", type=int, default=8)
    parser.add_argument("--requests", type=int, default=200, help="per client")
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--policy", choices=["stand-in", "tiny"], default="stand-in")
    parser.add_argument("--checkpoint", default=None, help="with --policy tiny (default: a fresh random one)")
    parser.add_argument("--workers", type=int, default=1, help="server inference threads")
    args = parser.parse_args(argv)
    if min(args.clients, args.requests, args.workers) < 1 or not 8 <= args.image_size <= 2048:
        parser.error("--clients, --requests, --workers must be >= 1 and --image-size in 8..2048")

    from tqdm import tqdm

    ctx = mp.get_context("spawn")
    ports: mp.Queue = ctx.Queue()
    server = ctx.Process(target=_serve, args=(args.policy, args.checkpoint, args.workers, ports), daemon=True)
    server.start()
    try:
        port = ports.get(timeout=180)
        stats = [ClientStats() for _ in range(args.clients)]
        threads = [
            threading.Thread(
                target=_client,
                args=(i, port, args.requests, args.image_size, args.policy == "stand-in", stats[i]),
            )
            for i in range(args.clients)
        ]
        start = time.perf_counter()
        for t in threads:
            t.start()
        total = args.clients * args.requests
        with tqdm(total=total, desc="requests", file=sys.stderr) as bar:
            while any(t.is_alive() for t in threads):
                time.sleep(0.2)
                bar.update(sum(len(s.round_trip_ms) + len(s.errors) for s in stats) - bar.n)
        wall = time.perf_counter() - start
    finally:
        server.terminate()  # SIGTERM: the server drains and exits
        server.join(60)
    _report(args, stats, wall)
    return 0 if not any(s.errors for s in stats) else 1


def _report(args: argparse.Namespace, stats: list[ClientStats], wall: float) -> None:
    def cat(name: str) -> np.ndarray:
        return np.array([v for s in stats for v in getattr(s, name)])

    rt, over, infer, queue = cat("round_trip_ms"), cat("overhead_ms"), cat("infer_ms"), cat("queue_ms")
    errors = [e for s in stats for e in s.errors]
    pct = lambda a, q: f"{np.percentile(a, q):.2f}" if a.size else "n/a"  # noqa: E731
    policy = "fast stand-in (no model)" if args.policy == "stand-in" else "real tiny CollabVLA (random weights)"
    rows = [
        ("policy", policy),
        (
            "clients x requests",
            f"{args.clients} x {args.requests} ({args.image_size}x{args.image_size} image)",
        ),
        ("server workers", str(args.workers)),
        ("replies", str(rt.size)),
        ("round trip p50 / p99 ms", f"{pct(rt, 50)} / {pct(rt, 99)}"),
        ("server overhead p50 / p99 ms", f"{pct(over, 50)} / {pct(over, 99)}  (total - infer - queue)"),
        ("queue wait p50 / p99 ms", f"{pct(queue, 50)} / {pct(queue, 99)}  (for other clients' model time)"),
        ("model time p50 / p99 ms", f"{pct(infer, 50)} / {pct(infer, 99)}  (infer_ms)"),
        ("throughput req/s", f"{rt.size / wall:.1f}"),
        ("errors (incl. mixed state)", str(len(errors))),
    ]
    width = max(len(k) for k, _ in rows)
    print("\n".join(f"{k:<{width}}  {v}" for k, v in rows))
    for e in errors[:10]:
        print(f"  error: {e}")


if __name__ == "__main__":
    raise SystemExit(main())
