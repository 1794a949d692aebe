"""Where a trained policy closes its gripper, relative to the item it must grasp (closed loop, Collab-Sim).

    .venv/bin/python scripts/grasp_diagnosis.py --checkpoint runs/s1/model --task put_carrot_on_plate \
        --episodes 10 [--variant basic] [--seed 100000] [--execute-steps 4] [--trace 0]

Plays episodes through ``collabvla.eval.runner`` (the same loop as ``collabvla eval``, scripted human) and, after
every policy step, reads the tool centre point and the first subgoal's object from simulator state. Per episode
it prints success, the closest horizontal approach to the item, and at the first step whose chunk closes the
gripper (first action's gripper < 0) the horizontal and vertical offset from the item and how far the item was
pushed. ``--trace N`` also prints episode N step by step. The grasp needs about 1.5 cm (docs/quickstart.md);
this tells a policy that never reaches the item from one that reaches it and closes off-centre.
"""

from __future__ import annotations

import argparse

import numpy as np

from collabvla.cli_args import non_negative_int, positive_int
from collabvla.eval.runner import EpisodeJob, EvalConfig, close_worker, load_worker, run_episode
from collabvla.sim.variants import resolve_variant


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--task", required=True)
    parser.add_argument("--variant", default="basic")
    parser.add_argument("--episodes", type=positive_int, default=10)
    parser.add_argument("--seed", type=int, default=100000)
    parser.add_argument("--execute-steps", type=positive_int, default=4)
    parser.add_argument("--trace", type=non_negative_int, default=None, help="print this episode step by step")
    args = parser.parse_args()
    config = EvalConfig(
        tasks=(args.task,), variant=args.variant, episodes=args.episodes, execute_steps=args.execute_steps
    )
    worker = load_worker(args.checkpoint, config, "/tmp/collabvla-grasp-diagnosis")
    rows = []
    for i in range(args.episodes):
        rows.append(_episode(worker, args, i))
    close_worker(worker)
    closed = [r for r in rows if r["close_xy_cm"] is not None]
    print(
        f"{args.task}/{args.variant}: SR {sum(r['success'] for r in rows)}/{len(rows)}; closest approach "
        f"{np.mean([r['min_xy_cm'] for r in rows]):.1f} cm (mean); at the first close (in {len(closed)} episodes): "
        f"xy {np.mean([r['close_xy_cm'] for r in closed]) if closed else float('nan'):.1f} cm, "
        f"z {np.mean([r['close_z_cm'] for r in closed]) if closed else float('nan'):+.1f} cm (mean)"
    )
    return 0


def _episode(worker, args: argparse.Namespace, i: int) -> dict:
    trace: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def on_step(_step: int, res) -> None:
        env = worker.envs[f"{args.task}/{resolve_variant(args.variant, args.seed + i)}"].unwrapped
        item = env.hidden_script.subgoals[0].object
        trace.append((env.tcp_position().copy(), env.object_position(item).copy(), np.asarray(res.actions[0])))

    log = run_episode(worker, EpisodeJob(args.task, i, args.seed + i), on_step=on_step)
    if log.error:
        raise RuntimeError(f"episode {i}: {log.error}")
    xy = [float(np.linalg.norm(t[0][:2] - t[1][:2])) * 100 for t in trace]
    z = [float(t[0][2] - t[1][2]) * 100 for t in trace]
    close = next((j for j, t in enumerate(trace) if t[2][-1] < 0), None)
    row = {
        "success": bool(log.success),
        "min_xy_cm": min(xy),
        "close_xy_cm": xy[close] if close is not None else None,
        "close_z_cm": z[close] if close is not None else None,
        "pushed_cm": float(np.linalg.norm(trace[-1][1][:2] - trace[0][1][:2])) * 100,
    }
    at = "never"
    if close is not None:
        at = f"step {close}: xy {row['close_xy_cm']:.1f} cm, z {row['close_z_cm']:+.1f} cm"
    print(
        f"seed {args.seed + i}: success {row['success']}, closest {row['min_xy_cm']:.1f} cm, first close {at}, "
        f"item pushed {row['pushed_cm']:.1f} cm",
        flush=True,
    )
    if args.trace == i:
        for j, (_, _, a) in enumerate(trace):
            print(f"  step {j:3d}: xy {xy[j]:5.1f} cm  z {z[j]:+5.1f} cm  first action {np.round(a, 2)}")
    return row


if __name__ == "__main__":
    raise SystemExit(main())
