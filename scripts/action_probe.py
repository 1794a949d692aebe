"""How precisely can a plain regressor predict the action chunk from a dataset, given what? (a diagnosis)

    .venv/bin/python scripts/action_probe.py --data runs/data/a runs/data/b --reader oracle --steps 6000 \
        [--episodes 10 --task put_carrot_on_plate --execute-steps 4]

Trains a small MLP by MSE to predict the chunk of the next 8 normalised actions from the frame's proprioception
and one of three readers (``--reader``):
- ``proprio``: nothing else (what proprioception alone can tell);
- ``oracle``: the true image-plane centres of the current subgoal's object and target, from the boxes the
  collection recorded from simulator state (what perfect localisation would give);
- ``conv``: the frame itself, through a 3-layer CoordConv trunk and a spatial soft-argmax
  (``collabvla.model.observation_encoder``), trained with the MLP.
It prints the held-out chunk L1 per dimension (the held-out episodes of ``collabvla.data.splits``, as
``collabvla eval --open-loop``), and with ``--episodes N`` plays N closed-loop episodes of the first subgoal's
family from seed 100000 (``--execute-steps`` actions of each chunk) and prints the success rate. This separates
the two ways a policy can miss a grasp: not knowing where the object is (oracle against proprio) and not
reading it from the image (conv against oracle); docs/benchmark.md, "Where the precision is lost".
No language, no asking: ``--episodes`` is meaningful on ``basic`` episodes only.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from collabvla.cli_args import non_negative_int, positive_int
from collabvla.data.demos import load_demos
from collabvla.data.lerobot_reader import LeRobotEpisodes
from collabvla.data.splits import split_indices
from collabvla.model.observation_encoder import coordinate_channels, spatial_soft_argmax

K, BATCH, SHIFT = 8, 64, 2


def targets(boxes: dict, object_name, target_name, size: int) -> list[float]:
    """The oracle's input: the centres of the subgoal's object and target (``centre``)."""
    return centre(boxes.get(object_name), size) + centre(boxes.get(target_name), size)


def centre(box, size: int) -> list[float]:
    """A pixel box's centre in [-1, 1] and 1, or zeros and 0 when the object is out of view."""
    if box is None:
        return [0.0, 0.0, 0.0]
    return [(box[0] + box[2]) / size - 1, (box[1] + box[3]) / size - 1, 1.0]


class Probe(nn.Module):
    def __init__(self, reader: str, proprio_dim: int, action_dim: int):
        super().__init__()
        self.reader, self.action_dim = reader, action_dim
        width = proprio_dim + {"proprio": 0, "oracle": 6, "conv": 128}[reader]
        if reader == "conv":
            self.trunk = nn.Sequential(
                nn.Conv2d(5, 32, 3, stride=2, padding=1), nn.GroupNorm(8, 32), nn.ReLU(),
                nn.Conv2d(32, 32, 3, padding=1), nn.GroupNorm(8, 32), nn.ReLU(),
                nn.Conv2d(32, 64, 3, padding=1),
            )
        self.mlp = nn.Sequential(
            nn.Linear(width, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, K * action_dim)
        )

    def forward(self, image: torch.Tensor, proprio: torch.Tensor, oracle: torch.Tensor) -> torch.Tensor:
        parts = [proprio]
        if self.reader == "oracle":
            parts.append(oracle)
        if self.reader == "conv":
            pixels = coordinate_channels(image.float() / 127.5 - 1)
            parts.append(spatial_soft_argmax(self.trunk(pixels)).flatten(1))
        return self.mlp(torch.cat(parts, -1)).view(-1, K, self.action_dim)


def samples(demos, indices) -> tuple[torch.Tensor, ...]:
    image, proprio, oracle, actions = [], [], [], []
    for i in indices:
        d = demos[i]
        size = d.frames.shape[1]
        for t in range(d.length):
            if d.ask[t]:
                continue
            subgoal, boxes = d.subgoal(t) or {}, (d.boxes[t] if d.boxes else {})
            oracle.append(targets(boxes, subgoal.get("object"), subgoal.get("target"), size))
            image.append(d.frames[t])
            proprio.append(d.proprio[t])
            actions.append(d.action_chunk(t, K))
    f = lambda x: torch.tensor(np.asarray(x), dtype=torch.float32)  # noqa: E731
    return torch.tensor(np.stack(image)).permute(0, 3, 1, 2).contiguous(), f(proprio), f(oracle), f(actions)


def heldout_l1(net: Probe, held: tuple[torch.Tensor, ...]) -> torch.Tensor:
    net.eval()
    with torch.no_grad():
        pred = torch.cat([net(*(x[i : i + 256] for x in held[:3])) for i in range(0, len(held[0]), 256)])
    net.train()
    return (pred - held[3]).abs().mean((0, 1))


def train(net: Probe, data: tuple[torch.Tensor, ...], held: tuple[torch.Tensor, ...], steps: int) -> None:
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=1e-4)
    gen = torch.Generator().manual_seed(0)
    t0 = time.time()
    for step in range(1, steps + 1):
        i = torch.randint(0, len(data[0]), (BATCH,), generator=gen)
        image = data[0][i]
        if net.reader == "conv":  # a random shift of up to SHIFT px
            size = image.shape[-1]
            image = F.pad(image.float(), (SHIFT,) * 4, mode="replicate")
            dx, dy = torch.randint(0, 2 * SHIFT + 1, (2,), generator=gen).tolist()
            image = image[:, :, dy : dy + size, dx : dx + size]
        loss = F.mse_loss(net(image, data[1][i], data[2][i]), data[3][i])
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 1000 == 0 or step == steps:
            per = heldout_l1(net, held)
            print(f"{net.reader} step {step}: train MSE {loss.item():.4f}, held-out chunk L1 {per.mean():.3f} "
                  f"(per dim {np.round(per.tolist(), 3).tolist()}) [{time.time() - t0:.0f}s]", flush=True)


def closed_loop(net: Probe, stats, task: str, episodes: int, execute: int, seed: int) -> float:
    from collabvla.sim import make

    env = make(task, variant="basic", image_size=64)
    wins = []
    net.eval()
    try:
        for ep in range(episodes):
            obs, info = env.reset(seed=seed + ep)
            base = env.unwrapped
            subgoal = base.hidden_script.subgoals[0]
            done = False
            while not done:
                boxes = base.object_boxes([subgoal.object, subgoal.target])
                size = obs["image"].shape[0]
                oracle = torch.tensor([targets(boxes, subgoal.object, subgoal.target, size)])
                image = torch.tensor(obs["image"]).permute(2, 0, 1)[None]
                proprio = torch.tensor(stats["proprio"].normalize(obs["proprio"][None]), dtype=torch.float32)
                with torch.no_grad():
                    chunk = net(image, proprio, oracle)[0].numpy()
                for a in chunk[:execute]:
                    action = np.clip(stats["action"].unnormalize(a[None])[0], -1.0, 1.0)
                    obs, _, terminated, truncated, info = env.step(action)
                    if terminated or truncated:
                        done = True
                        break
            wins.append(bool(info["success"]))
            print(f"  episode {ep} (seed {seed + ep}): {'success' if wins[-1] else 'failure'}", flush=True)
    finally:
        env.close()
    return float(np.mean(wins))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", nargs="+", required=True, type=Path)
    parser.add_argument("--reader", choices=("proprio", "oracle", "conv"), required=True)
    parser.add_argument("--steps", type=positive_int, default=3000)
    parser.add_argument("--episodes", type=non_negative_int, default=0)
    parser.add_argument("--task", default=None, help="closed-loop family (default: the data's first family)")
    parser.add_argument("--execute-steps", type=positive_int, default=4)
    parser.add_argument("--seed", type=int, default=100000)
    parser.add_argument("--threads", type=positive_int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    first = LeRobotEpisodes(args.data[0])
    proprio_dim = first.norm_stats[first.state_key].dim
    action_dim = first.norm_stats[first.action_key].dim
    demos, stats = load_demos(args.data, 64, proprio_dim, action_dim)
    data = samples(demos, split_indices(demos, "train", 0.1, 1))
    held = samples(demos, split_indices(demos, "heldout", 0.1, 1))
    zero = held[3].abs().mean((0, 1))
    print(f"{len(data[0])} training frames, {len(held[0])} held out; predicting zero: chunk L1 {zero.mean():.3f} "
          f"(per dim {np.round(zero.tolist(), 3).tolist()})", flush=True)
    net = Probe(args.reader, proprio_dim, action_dim)
    train(net, data, held, args.steps)
    if args.episodes:
        task = args.task or demos[0].family
        sr = closed_loop(net, stats, task, args.episodes, args.execute_steps, args.seed)
        where = f"{task}/basic, {args.episodes} episodes from seed {args.seed}"
        print(f"{args.reader}: closed-loop SR on {where}: {sr:.0%}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
