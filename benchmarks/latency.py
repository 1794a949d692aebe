"""Latency of the reflect-ask/act runtime (paper Sec. 3.3 "Inference"), as ratios measured in one run.

Run: ``.venv/bin/python benchmarks/latency.py [--checkpoint DIR] [--steps 50] [--threads 1] [--profile]``.
Without ``--checkpoint`` an untrained ``tiny`` is used; its reflections run to ``max_reflection_tokens``
(the worst case), a trained checkpoint decodes shorter ones. Every row is the median over ``--steps`` policy
steps (non-asking: no human) after warm-up, with the per-phase split. Compared against

* the floor: one prefill of the prompt + DiT sampling (what any VLA with a diffusion head pays);
* OpenVLA-style token-by-token decoding of the K [ACT] positions;
* recomputing the [PAST] frame's features instead of reusing the previous [NOW];
* no KV cache while decoding the reflection.

A last table times the action heads alone at equal chunk size (``config.action_head``): the DiT sampled by DDIM
and the flow head integrated by Euler steps, each with the model's step count, on the same memory, and OpenVLA's
token head (a model of the same size with ``action_head="tokens"``): after the prompt, its chunk_size x action_dim
action tokens decoded one at a time through the LM with the KV cache, the prefill left out.

``--profile`` also prints the torch profiler's op table (self CPU time) of reflecting steps: by default, with the
decode not fused (``PolicyConfig.fused_decode``) and with the experts not merged (``PolicyConfig.merge_experts``):
where a step's time goes, op by op.

Targets: a non-asking step within 1.5x the floor when re-reflecting every 4 steps (the mean over
the steps, so the re-reflecting step counts); parallel [ACT]
at least 0.6*K x faster than token-by-token; the ensemble under 1% of the step.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from collabvla import CollabPolicy, CollabVLA, CollabVLAConfig, Observation
from collabvla.policy.config import PolicyConfig
from collabvla.prompts import reader_goal

PHASES = ("encode", "prefill", "reflect", "act", "dit", "ensemble")


def _observations(cfg: CollabVLAConfig, n: int) -> list[Observation]:
    rng = np.random.default_rng(0)
    s = cfg.image_size
    return [
        Observation(
            image=rng.integers(0, 256, (s, s, 3), dtype=np.uint8),
            proprio=rng.normal(size=cfg.proprio_dim).astype(np.float32),
        )
        for _ in range(n)
    ]


def measure(model: CollabVLA, config: PolicyConfig, steps: int, instruction: str) -> dict[str, float]:
    """Median total and per-phase milliseconds per step."""
    obs = _observations(model.config, steps + 3)
    policy = CollabPolicy(model, human=None, config=config)
    policy.reset(instruction)
    for o in obs[:3]:
        policy.step(o)  # warm-up
    policy.reset(instruction)
    rows = [policy.step(o).timing for o in obs[3:]]
    out = {
        "total": 1000 * statistics.median(r["total"] for r in rows),
        "mean": 1000 * statistics.fmean(r["total"] for r in rows),
    }
    for phase in PHASES:
        out[phase] = 1000 * statistics.median(r.get(phase, 0.0) for r in rows)
    out["reflections"] = policy.stats["reflections"]
    return out


def profile_table(model: CollabVLA, config: PolicyConfig, steps: int, instruction: str, rows: int = 15) -> str:
    """The torch profiler's table of ``steps`` policy steps (after warm-up), by self CPU time, with op counts."""
    from torch.profiler import ProfilerActivity, profile

    obs = _observations(model.config, steps + 3)
    policy = CollabPolicy(model, human=None, config=config)
    policy.reset(instruction)
    for o in obs[:3]:
        policy.step(o)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for o in obs[3:]:
            policy.step(o)
    events = prof.key_averages()
    calls = sum(e.count for e in events if e.key.startswith("aten::"))
    table = events.table(sort_by="self_cpu_time_total", row_limit=rows, max_name_column_width=40)
    return f"{calls / steps:.0f} aten ops per step\n{table}"


def floor_ms(model: CollabVLA, steps: int, instruction: str) -> float:
    """One prefill of the prompt (with the cached past frame) + DiT sampling."""
    p = model.processor
    times = []
    for i, o in enumerate(_observations(model.config, steps + 3)):
        t = time.perf_counter()
        with torch.no_grad():
            pixels = p.pixels([o.image])
            now, patches = model.encode_images(pixels, with_patches=True)
            observation = model.observation_input(pixels, patches)
            state = model.prefill(p.context_ids(instruction, 0), torch.cat([now, now]), torch.as_tensor(o.proprio))
            model.sample_actions(
                state.last_hidden[None].expand(model.config.num_act_queries, -1),
                state.last_hidden,
                observation=None if observation is None else observation[0],
                proprio=torch.as_tensor(o.proprio),
                goal_text=reader_goal(instruction, None),  # what the policy's goal reader reads (when it has one)
            )
        if i >= 3:
            times.append(time.perf_counter() - t)
    return 1000 * statistics.median(times)


def head_ms(model: CollabVLA, head: str, runs: int) -> float:
    """Median milliseconds of one chunk from the model's action expert rebuilt with ``head`` (same weights)."""
    from collabvla.model.action_expert import ActionExpert

    e = model.action_expert
    expert = ActionExpert(e.config, e.action_dim, e.chunk_size, model.config.num_act_queries,
                          cond_dim=model.hidden_size, num_observation_tokens=e.num_observation_tokens,
                          observation_dim=model.backbone.config.vision_config.hidden_size,
                          proprio_dim=model.config.proprio_dim, head=head).eval()
    expert.load_state_dict(e.state_dict())
    s = model.config.image_size
    latent, refl = torch.randn(1, model.config.num_act_queries, model.hidden_size), torch.randn(1, model.hidden_size)
    pixels = model.observation_input(torch.zeros(1, 3, s, s), model.encode_images(torch.zeros(1, 3, s, s), True)[1])
    proprio = torch.zeros(1, model.config.proprio_dim)
    goal = torch.zeros(1, e.config.goal_reader_dim) if e.reads_goal else None
    times = []
    for i in range(runs + 3):
        t = time.perf_counter()
        expert.sample(latent, refl, torch.Generator().manual_seed(i), observation=pixels, proprio=proprio, goal=goal)
        if i >= 3:
            times.append(time.perf_counter() - t)
    return 1000 * statistics.median(times)


def tokens_ms(model: CollabVLA, runs: int, instruction: str) -> float:
    """Median milliseconds of the token head's chunk: [ACT] and k * action_dim action tokens decoded one by one."""
    import dataclasses

    torch.manual_seed(0)
    tok = CollabVLA(dataclasses.replace(model.config, action_head="tokens")).eval()
    o = _observations(tok.config, 1)[0]
    feats = tok.encode_images(tok.processor.pixels([o.image]))
    ids = tok.processor.context_ids(instruction, 0)
    times = []
    for i in range(runs + 3):
        state = tok.prefill(ids, torch.cat([feats, feats]), torch.as_tensor(o.proprio))
        t = time.perf_counter()
        tok.decode_action_tokens(state)
        if i >= 3:
            times.append(time.perf_counter() - t)
    return 1000 * statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--instruction", default="put the carrot on the plate")
    ap.add_argument("--profile", action="store_true", help="also print the torch profiler's op table")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    model = (
        CollabVLA.from_pretrained(args.checkpoint) if args.checkpoint else CollabVLA(CollabVLAConfig.preset("tiny"))
    ).eval()
    k = model.config.num_act_queries
    variants = {
        "reflect every step (default)": PolicyConfig(),
        "reflect every 4 steps": PolicyConfig(reflect_every=4),
        "token-by-token [ACT]": PolicyConfig(parallel_act=False),
        "recompute [PAST] frame": PolicyConfig(cache_past_frame=False),
        "no KV cache": PolicyConfig(use_kv_cache=False),
        "decode not fused": PolicyConfig(fused_decode=False),
        "reflect every 4, decode not fused": PolicyConfig(reflect_every=4, fused_decode=False),
        "experts not merged": PolicyConfig(merge_experts=False),
        "reflect every 4, experts not merged": PolicyConfig(reflect_every=4, merge_experts=False),
    }
    floor = floor_ms(model, args.steps, args.instruction)
    results = {name: measure(model, cfg, args.steps, args.instruction) for name, cfg in variants.items()}
    print(f"\n{model.config.name}, {torch.get_num_threads()} thread(s), K={k}, medians over {args.steps} steps (ms)\n")
    print("| configuration | step (median) | step (mean) | " + " | ".join(PHASES) + " | mean x floor |")
    print("|---|---|---|" + "---|" * len(PHASES) + "---|")
    print(f"| floor: prefill + DiT | {floor:.1f} | | " + " | ".join("" for _ in PHASES) + " | 1.00 |")
    for name, r in results.items():
        cells = " | ".join(f"{r[p]:.1f}" for p in PHASES)
        print(f"| {name} | {r['total']:.1f} | {r['mean']:.1f} | {cells} | {r['mean'] / floor:.2f} |")
    every4 = results["reflect every 4 steps"]["mean"] / floor
    act_speedup = results["token-by-token [ACT]"]["act"] / max(results["reflect every step (default)"]["act"], 1e-9)
    ens = results["reflect every step (default)"]["ensemble"] / results["reflect every step (default)"]["total"]
    past = results["recompute [PAST] frame"]["total"] / results["reflect every step (default)"]["total"]
    kv = results["no KV cache"]["reflect"] / max(results["reflect every step (default)"]["reflect"], 1e-9)
    print("\n| target | measured | met |")
    print("|---|---|---|")
    print(f"| non-asking step, re-reflecting every 4 steps, <= 1.5x floor | {every4:.2f}x | {every4 <= 1.5} |")
    print(
        f"| parallel [ACT] >= {0.6 * k:.1f}x faster than token-by-token | {act_speedup:.1f}x | "
        f"{act_speedup >= 0.6 * k} |"
    )
    print(f"| ensemble < 1% of the step | {100 * ens:.2f}% | {ens < 0.01} |")
    print(f"| (info) recomputing [PAST] costs | {past:.2f}x the step | |")
    print(f"| (info) no KV cache makes reflection decoding | {kv:.1f}x slower | |")
    unfused = results["reflect every 4, decode not fused"]["mean"] / floor
    print(f"| (info) re-reflecting every 4 steps, decoding on transformers' forward | {unfused:.2f}x floor | |")
    fused_ms, unfused_ms = results["reflect every step (default)"]["reflect"], results["decode not fused"]["reflect"]
    print(f"| (info) reflection decoding, fused / not fused | {fused_ms:.1f} / {unfused_ms:.1f} ms | |")
    unmerged = results["reflect every 4, experts not merged"]["mean"] / floor
    print(f"| (info) re-reflecting every 4 steps with the experts not merged | {unmerged:.2f}x floor | |")
    cfg = model.config.action_expert
    heads = {"dit": head_ms(model, "dit", args.steps), "flow": head_ms(model, "flow", args.steps),
             "tokens": tokens_ms(model, args.steps, args.instruction)}
    print(f"\n| action head, chunk {model.config.chunk_size} x {model.config.action_dim} | steps | ms per chunk "
          "(median) | x DiT |")
    print("|---|---|---|---|")
    print(f"| dit (DDIM) | {cfg.inference_steps} | {heads['dit']:.1f} | 1.00 |")
    print(f"| flow (Euler) | {cfg.flow_steps} | {heads['flow']:.1f} | {heads['flow'] / heads['dit']:.2f} |")
    n = model.config.chunk_size * model.config.action_dim
    print(f"| tokens (OpenVLA, one at a time) | {n + 1} tokens | {heads['tokens']:.1f} | "
          f"{heads['tokens'] / heads['dit']:.2f} |")
    if args.profile:
        profiled = {
            "experts merged, decode fused (default)": PolicyConfig(),
            "experts merged, decode not fused": PolicyConfig(fused_decode=False),
            "experts not merged": PolicyConfig(merge_experts=False),
        }
        for name, config in profiled.items():
            print(f"\ntorch profiler, 5 reflecting steps, {name}:\n")
            print(profile_table(model, config, 5, args.instruction))


if __name__ == "__main__":
    main()
