"""Where a trained policy closes its gripper, relative to the item it must grasp, and how each episode fails.

    .venv/bin/python scripts/grasp_diagnosis.py --checkpoint runs/s1/model --task put_carrot_on_plate stack_block \
        --episodes 10 [--variant basic] [--seed 100000] [--execute-steps 4] [--trace 0]

Plays episodes through ``collabvla.eval.runner`` (the same loop as ``collabvla eval``, scripted human) and, after
every policy step, reads the tool centre point and the first subgoal's object from simulator state. Per episode
it prints success, the closest horizontal approach to the item, and at the first step whose chunk closes the
gripper (first action's gripper < 0) the horizontal and vertical offset from the item and how far the item was
pushed. ``--trace N`` also prints episode N step by step. The grasp needs about 1.5 cm (docs/quickstart.md);
this tells a policy that never reaches the item from one that reaches it and closes off-centre.

Each episode also gets a failure mode (``failure_mode``), from the same trace, and each family a count of them:
``success``; ``carried, not placed`` (the item was lifted and is still in the hand at the end); ``lifted, then
lost`` (lifted, not in the hand at the end, the subgoal not done); ``closed over the target`` (the gripper first
closed nearer the subgoal's target than its item, and the item was never lifted: the roles mixed up); ``closed,
missed`` (it first closed nearer the item, and never lifted it); ``over the target`` (never closed, ends nearer
the target than the item); ``hovered over the item`` (never closed, came within ``NEAR_CM`` of the item);
``elsewhere``. It also counts the episode's *re-grasps*: how often the gripper opened again after closing, before
the item was first lifted (a policy trained on ``collect --fault miss`` demos should re-open after a missed close;
one that never does scores 0). With ``--keypoints`` (a model with the conv reader and goal reader) it also reads,
on every policy step's frame, where the reader's keypoint 0 (the item's, ``ActionExpert.locate`` under the goal)
lands against the item's projected box centre, in pixels: a reader that has lost the item there (e.g. hidden by the
arm) differs from a DiT that knows where it is and goes elsewhere; for a model trained with
``loss.wrist_keypoints``, also the wrist reader's keypoint 0 against the item's box in the wrist frame. The
"target" modes need a first subgoal with a target object (not pick_item's); the drawer families' knob is not an
object, so they are not diagnosed here.
"""

from __future__ import annotations

import argparse
from collections import Counter

import numpy as np
import torch

from collabvla.cli_args import non_negative_int, positive_int
from collabvla.eval.runner import EpisodeJob, EvalConfig, close_worker, load_worker, run_episode
from collabvla.sim.variants import resolve_variant


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--task", nargs="+", required=True)
    parser.add_argument("--variant", default="basic")
    parser.add_argument("--episodes", type=positive_int, default=10)
    parser.add_argument("--seed", type=int, default=100000)
    parser.add_argument("--execute-steps", type=positive_int, default=4)
    parser.add_argument("--trace", type=non_negative_int, default=None, help="print this episode step by step")
    parser.add_argument("--keypoints", action="store_true", help="also where the reader puts the item, per step")
    args = parser.parse_args()
    for task in args.task:
        config = EvalConfig(tasks=(task,), variant=args.variant, episodes=args.episodes,
                            execute_steps=args.execute_steps)
        worker = load_worker(args.checkpoint, config, "/tmp/collabvla-grasp-diagnosis")
        rows = [_episode(worker, args, task, i) for i in range(args.episodes)]
        close_worker(worker)
        closed = [r for r in rows if r["close_xy_cm"] is not None]
        modes = Counter(r["mode"] for r in rows)
        print(
            f"{task}/{args.variant}: SR {sum(r['success'] for r in rows)}/{len(rows)}; closest approach "
            f"{np.mean([r['min_xy_cm'] for r in rows]):.1f} cm (mean); at the first close (in {len(closed)} "
            f"episodes): xy {np.mean([r['close_xy_cm'] for r in closed]) if closed else float('nan'):.1f} cm, "
            f"z {np.mean([r['close_z_cm'] for r in closed]) if closed else float('nan'):+.1f} cm (mean), "
            f"at policy step {_counts(r['close'] for r in closed)} (step: episodes); "
            f"modes: {', '.join(f'{m} {n}' for m, n in modes.most_common())}; re-grasped in "
            f"{sum(r['regrasps'] > 0 for r in rows)} episodes ({sum(r['regrasps'] > 0 and r['success'] for r in rows)} "
            f"of them succeeded)",
            flush=True,
        )
        if args.keypoints:
            seen = [e for r in rows for e in r["kp_px"] if e is not None]
            at_close = [r["kp_px"][r["close"]] for r in rows if r["close"] is not None]
            at_close = [e for e in at_close if e is not None]
            print(f"{task}/{args.variant}: reader keypoint 0 to the item: {np.mean(seen):.1f} px over all steps, "
                  f"{np.mean(at_close) if at_close else float('nan'):.1f} px at the first close (mean)", flush=True)
            wrist = [e for r in rows for e in r["wrist_px"] if e is not None]
            if wrist:
                near = [r["wrist_px"][r["close"]] for r in rows if r["close"] is not None and r["wrist_px"]]
                near = [e for e in near if e is not None]
                print(f"{task}/{args.variant}: wrist reader keypoint 0 to the item (in the wrist frame, where in "
                      f"view: {len(wrist)} steps): {np.mean(wrist):.1f} px over all steps, "
                      f"{np.mean(near) if near else float('nan'):.1f} px at the first close (mean)", flush=True)
    return 0


def _counts(values) -> str:
    """``"3: 24, 4: 6"``: how often each value occurs, in value order."""
    return ", ".join(f"{v}: {n}" for v, n in sorted(Counter(values).items())) or "-"


NEAR_CM = 3.0  # "hovered over the item": the tool centre point came this close to it, horizontally
LIFT_CM = 3.0  # the item counts as lifted once it rose this far above where it started


def failure_mode(success: bool, lifted: bool, in_hand_at_end: bool, min_xy_cm: float,
                 close: tuple[float, float | None] | None, end_to_item_cm: float,
                 end_to_target_cm: float | None) -> str:
    """How an episode ended (see the module docstring), from its trace's summary; ``close``: the tool centre
    point's horizontal distance to the item and to the target (None: no target) at the first close, or None."""
    if success:
        return "success"
    if lifted:
        return "carried, not placed" if in_hand_at_end else "lifted, then lost"
    if close is not None:
        to_item, to_target = close
        return "closed over the target" if to_target is not None and to_target < to_item else "closed, missed"
    if end_to_target_cm is not None and end_to_target_cm < end_to_item_cm:
        return "over the target"
    return "hovered over the item" if min_xy_cm < NEAR_CM else "elsewhere"


def regrasps(closing: list[bool], lifted_at: int | None) -> int:
    """How often the gripper opened again after closing (``closing``: per policy step, whether its first action
    closes) before step ``lifted_at``, where the item was first lifted (None: never)."""
    end = len(closing) if lifted_at is None else lifted_at
    return sum(1 for j in range(1, end) if closing[j - 1] and not closing[j])


def _episode(worker, args: argparse.Namespace, task: str, i: int) -> dict:
    trace: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None, bool]] = []
    kp_px: list[float | None] = []
    wrist_px: list[float | None] = []

    wrapper_key = f"{task}/{resolve_variant(args.variant, args.seed + i)}"
    goal_code: list = []  # the reader's goal code of the instruction, computed on the first step

    def on_step(_step: int, res) -> None:
        wrapper = worker.envs[wrapper_key]
        env = wrapper.unwrapped
        sg = env.hidden_script.subgoals[0]
        target = env.object_position(sg.target).copy() if sg.target in env.actors else None
        trace.append((env.tcp_position().copy(), env.object_position(sg.object).copy(), np.asarray(res.actions[0]),
                      target, bool(env.object_in_hand(sg.object))))
        if args.keypoints:
            if not goal_code or worker.model.config.action_expert.goal_reader_reflection:  # the step's own
                goal_code[:] = [worker.model.reader_goal_code(
                    worker.model.processor.reader_text(env.instruction, None, res.reflection))[None]]
            obs = wrapper._obs(env.get_obs())  # the frames as the policy sees them, rendered once for both readers
            kp_px.append(_keypoint_error(worker.model, env, obs, sg.object, goal_code[0]))
            if worker.model.config.loss.wrist_keypoints:  # a wrist reader whose keypoint 0 is labelled too
                wrist_px.append(_keypoint_error(worker.model, env, obs, sg.object, goal_code[0], wrist=True))

    log = run_episode(worker, EpisodeJob(task, i, args.seed + i), on_step=on_step)
    if log.error:
        raise RuntimeError(f"episode {i}: {log.error}")
    xy = [float(np.linalg.norm(t[0][:2] - t[1][:2])) * 100 for t in trace]
    z = [float(t[0][2] - t[1][2]) * 100 for t in trace]
    close = next((j for j, t in enumerate(trace) if t[2][-1] < 0), None)
    in_hand = trace[-1][4]
    rise = [float(t[1][2] - trace[0][1][2]) * 100 for t in trace]
    lifted_at = next((j for j, h in enumerate(rise) if h > LIFT_CM), None)
    lifted = lifted_at is not None
    row = {
        "success": bool(log.success),
        "min_xy_cm": min(xy),
        "close_xy_cm": xy[close] if close is not None else None,
        "close_z_cm": z[close] if close is not None else None,
        "pushed_cm": float(np.linalg.norm(trace[-1][1][:2] - trace[0][1][:2])) * 100,
        "close": close,
        "regrasps": regrasps([bool(t[2][-1] < 0) for t in trace], lifted_at),
        "kp_px": kp_px if args.keypoints else [None] * len(trace),
        "wrist_px": wrist_px,
    }

    def to_target(j: int) -> float | None:
        target = trace[j][3]
        return None if target is None else float(np.linalg.norm(trace[j][0][:2] - target[:2])) * 100

    row["mode"] = failure_mode(row["success"], lifted, in_hand, row["min_xy_cm"],
                               None if close is None else (xy[close], to_target(close)), xy[-1], to_target(-1))
    at = "never"
    if close is not None:
        at = f"step {close}: xy {row['close_xy_cm']:.1f} cm, z {row['close_z_cm']:+.1f} cm"
    print(
        f"{task} seed {args.seed + i}: {row['mode']}; closest {row['min_xy_cm']:.1f} cm, first close {at}, "
        f"item pushed {row['pushed_cm']:.1f} cm, re-grasps {row['regrasps']}",
        flush=True,
    )
    if args.trace == i:
        for j, (_, _, a, _, _) in enumerate(trace):
            kp = "" if row["kp_px"][j] is None else f"  keypoint 0 {row['kp_px'][j]:4.1f} px off the item"
            print(f"  step {j:3d}: xy {xy[j]:5.1f} cm  z {z[j]:+5.1f} cm  first action {np.round(a, 2)}{kp}")
    return row


@torch.no_grad()
def _keypoint_error(model, env, obs: dict, item: str, goal_code: torch.Tensor, wrist: bool = False) -> float | None:
    """Pixels from the [NOW] reader's keypoint 0 on the current frame of ``obs`` (the policy's observation of the
    base env ``env``; under ``goal_code``) to ``item``'s box centre; None when the item is out of view. ``wrist``:
    the wrist reader's keypoint 0 on the wrist frame against the item's box in it (a model trained with
    ``loss.wrist_keypoints``). A first frame's reader, where the model has one, reads another frame and places no
    labelled keypoint."""
    from collabvla.sim.env import POLICY_CAMERA, WRIST_CAMERA

    box = env.object_boxes([item], WRIST_CAMERA if wrist else POLICY_CAMERA).get(item)
    if box is None:
        return None
    pixels = model.processor.pixels([obs["wrist_image" if wrist else "image"]]).to(model.device,
                                                                                  model.action_expert.dtype)
    reader = model.action_expert.locate_wrist if wrist else model.action_expert.keypoints.locate
    kp = reader(pixels, goal_code)[0, 0].float().cpu().numpy()
    half = model.config.image_size / 2
    centre = np.array([(box[0] + box[2]) / 2, (box[1] + box[3]) / 2])
    return float(np.linalg.norm((kp + 1) * half - centre))


if __name__ == "__main__":
    raise SystemExit(main())
