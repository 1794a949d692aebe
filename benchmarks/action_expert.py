"""Action-expert benchmark: one L_diff training step of ``tiny``'s DiT with the conv observation memory.

Run: ``.venv/bin/python benchmarks/action_expert.py [--batch 64] [--runs 10] [--threads 2]``. Prints a Markdown
table of median milliseconds per forward + backward, for the memory shared by each chunk's R noisy copies
(``CrossAttention``, what ``ActionExpert.loss`` does: the copies' queries in one fused attention) against the
same shared memory with its keys and values broadcast to every copy (``broadcast_attention``, what
``CrossAttention`` did before 2026-12-22) and against the memory repeated R times (what a stock
``nn.MultiheadAttention`` needs, and what this DiT did before that), with their ratios, measured in one run.
This is the step ``DataConfig.action_frames`` adds to stage 1, and the whole step of ``scripts/action_probe.py
--reader dit``.
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import time

import torch

from collabvla.config import ActionExpertConfig
from collabvla.model.action_expert import ActionExpert, CrossAttention

PROPRIO, ACTIONS, CHUNK, SIZE = 12, 4, 8, 64


def _step(expert: ActionExpert, batch: dict[str, torch.Tensor], shared: bool) -> None:
    """Forward and backward of L_diff (the ``sample`` target), the memory shared or repeated per copy."""
    r = expert.config.noise_samples
    memory = expert.memory(batch["latent"], batch["pixels"], batch["proprio"])
    if not shared:
        memory = memory.repeat_interleave(r, dim=0)
    actions = batch["actions"].repeat_interleave(r, dim=0)
    t = torch.randint(0, expert.config.train_timesteps, (len(actions),))
    noisy = expert.training_scheduler().add_noise(actions, torch.randn_like(actions), t)
    pred = expert.denoise(noisy, t, memory, batch["reflection"].repeat_interleave(r, dim=0))
    expert.zero_grad(set_to_none=True)
    torch.nn.functional.mse_loss(pred, actions).backward()


def broadcast_attention(self: CrossAttention, x: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
    """``CrossAttention.forward`` as it was: queries (b, r, h, k, dh) against keys and values (b, 1, h, m, dh),
    broadcast over the r copies by the matrix products (the same attention)."""
    n, k, d = x.shape
    b, m, _ = memory.shape
    r, h = n // b, self.heads
    q = self.q_proj(x).view(b, r, k, h, d // h).transpose(2, 3)
    key, value = (proj(memory).view(b, 1, m, h, d // h).transpose(2, 3) for proj in (self.k_proj, self.v_proj))
    weights = torch.softmax(q @ key.transpose(-1, -2) * (d // h) ** -0.5, dim=-1)
    return self.out_proj((weights @ value).transpose(2, 3).reshape(n, k, d))


@contextlib.contextmanager
def broadcast_keys():
    """Every ``CrossAttention`` computes as :func:`broadcast_attention` inside."""
    fused = CrossAttention.forward
    CrossAttention.forward = broadcast_attention
    try:
        yield
    finally:
        CrossAttention.forward = fused


def _median_ms(expert: ActionExpert, batch: dict[str, torch.Tensor], shared: bool, runs: int) -> float:
    _step(expert, batch, shared)
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        _step(expert, batch, shared)
        times.append(time.perf_counter() - start)
    return 1000 * statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--runs", type=int, default=10)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    rows = []
    for r in (1, 4):
        config = ActionExpertConfig(observation_memory=True, observation_encoder="conv", noise_samples=r)
        expert = ActionExpert(config, ACTIONS, CHUNK, 4, cond_dim=128, proprio_dim=PROPRIO)
        b = args.batch
        batch = {
            "latent": torch.randn(b, 4, 128),
            "reflection": torch.randn(b, 128),
            "pixels": torch.rand(b, 3, SIZE, SIZE) * 2 - 1,
            "proprio": torch.randn(b, PROPRIO),
            "actions": torch.rand(b, CHUNK, ACTIONS) * 2 - 1,
        }
        shared = _median_ms(expert, batch, True, args.runs)
        with broadcast_keys():
            broadcast = _median_ms(expert, batch, True, args.runs)
        repeated = _median_ms(expert, batch, False, args.runs)
        rows.append((r, expert.num_observation_tokens + 4, shared, broadcast, repeated))
    print(f"L_diff step of tiny's DiT, conv memory, batch {args.batch}, {args.threads} threads, "
          f"median of {args.runs} runs\n")
    print("| noisy copies R | memory tokens | shared, fused (ms) | shared, keys broadcast (ms) | repeated memory (ms) "
          "| broadcast / fused | repeated / fused |")
    print("|---|---|---|---|---|---|---|")
    for r, m, shared, broadcast, repeated in rows:
        print(f"| {r} | {m} | {shared:.0f} | {broadcast:.0f} | {repeated:.0f} | {broadcast / shared:.2f}x | "
              f"{repeated / shared:.2f}x |")


if __name__ == "__main__":
    main()
