"""How precisely can a plain regressor predict the action chunk from a dataset, given what? (a diagnosis)

    .venv/bin/python scripts/action_probe.py --data runs/data/a runs/data/b --reader oracle --steps 6000 \
        [--episodes 10 --task put_carrot_on_plate --execute-steps 4]

Trains a small MLP by MSE to predict the chunk of the next 8 normalised actions from the frame's proprioception
and one of three readers (``--reader``):
- ``proprio``: nothing else (what proprioception alone can tell);
- ``oracle``: the true image-plane centres of the current subgoal's object and target, from the boxes the
  collection recorded from simulator state (what perfect localisation would give);
- ``conv``: the frame itself, through a 3-layer CoordConv trunk and a spatial soft-argmax
  (``collabvla.model.observation_encoder``), trained with the MLP;
- ``dit``: the frame and proprioception through ``tiny``'s own diffusion ``ActionExpert`` (conv observation
  memory, z and the reflection zeros, as ``DataConfig.action_frames`` trains it), trained by L_diff and sampled
  by DDIM: what the action path itself can learn from the frames, without the VLM.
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
from collabvla.config import ActionExpertConfig
from collabvla.data.demos import load_demos
from collabvla.data.lerobot_reader import LeRobotEpisodes
from collabvla.data.splits import split_indices
from collabvla.model.action_expert import ActionExpert
from collabvla.model.observation_encoder import coordinate_channels, keypoint_loss, spatial_soft_argmax

K, BATCH, SHIFT = 8, 64, 2


def to_pixels(image: torch.Tensor) -> torch.Tensor:
    """uint8 frames (B, 3, S, S) as the readers take them, in [-1, 1]."""
    return image.float() / 127.5 - 1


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
        return self.predict(image, proprio, oracle)[0]

    def predict(self, image, proprio, oracle) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The chunk, and the conv reader's keypoints (B, C, 2) (None for the other readers)."""
        parts, points = [proprio], None
        if self.reader == "oracle":
            parts.append(oracle)
        if self.reader == "conv":
            points = spatial_soft_argmax(self.trunk(coordinate_channels(to_pixels(image))))
            parts.append(points.flatten(1))
        return self.mlp(torch.cat(parts, -1)).view(-1, K, self.action_dim), points


def localisation_loss(points: torch.Tensor, oracle: torch.Tensor, shift: tuple[float, float]) -> torch.Tensor:
    """The model's L_kp (``keypoint_loss``) of keypoints 0 and 1 to the subgoal's object and target centres (the
    oracle's rows [x, y, visible]), after the shift."""
    rows = oracle.view(-1, 2, 3).clone()
    rows[..., :2] += points.new_tensor(shift)
    return keypoint_loss(points, rows)


class DiTProbe(nn.Module):
    """``tiny``'s ActionExpert alone: conv keypoints and a proprio token as memory, z and the reflection zeros."""

    reader = "dit"

    def __init__(self, proprio_dim: int, action_dim: int, noise_samples: int = 4, width: int = 128):
        super().__init__()
        config = ActionExpertConfig(observation_memory=True, observation_encoder="conv", noise_samples=noise_samples)
        self.width = width
        self.expert = ActionExpert(config, action_dim, K, 1, cond_dim=width, proprio_dim=proprio_dim)
        self.generator = torch.Generator().manual_seed(0)  # the sampler's noise, one stream per run
        self.diffusion_steps: int | None = None  # DDIM steps (None: the config's 10)
        self.noise_scale = 1.0

    def _null(self, proprio: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return proprio.new_zeros(len(proprio), 1, self.width), proprio.new_zeros(len(proprio), self.width)

    def loss(self, image, proprio, actions, generator) -> torch.Tensor:
        return self.expert.loss(actions, *self._null(proprio), generator, observation=to_pixels(image), proprio=proprio)

    def forward(self, image: torch.Tensor, proprio: torch.Tensor, oracle: torch.Tensor) -> torch.Tensor:
        return self.expert.sample(
            *self._null(proprio), self.generator, self.diffusion_steps,
            observation=to_pixels(image), proprio=proprio, noise_scale=self.noise_scale,
        )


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


def heldout_localisation(net: Probe, held: tuple[torch.Tensor, ...]) -> float:
    """Mean distance (px of the frame) of keypoints 0 and 1 to the subgoal's object and target centres."""
    net.eval()
    with torch.no_grad():
        points = torch.cat([net.predict(*(x[i : i + 256] for x in held[:3]))[1] for i in range(0, len(held[0]), 256)])
    net.train()
    oracle, size = held[2], held[0].shape[-1]
    centres, visible = torch.stack([oracle[:, 0:2], oracle[:, 3:5]], 1), torch.stack([oracle[:, 2], oracle[:, 5]], 1)
    dist = (points[:, :2] - centres).norm(dim=-1) * size / 2
    return float((dist * visible).sum() / visible.sum().clamp(min=1))


def train(net: Probe, data: tuple[torch.Tensor, ...], held: tuple[torch.Tensor, ...], steps: int,
          aux: float = 0.0) -> None:
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=1e-4)
    gen = torch.Generator().manual_seed(0)
    t0 = time.time()
    for step in range(1, steps + 1):
        i = torch.randint(0, len(data[0]), (BATCH,), generator=gen)
        image, shift = data[0][i], (0.0, 0.0)
        if net.reader in ("conv", "dit"):  # a random shift of up to SHIFT px
            size = image.shape[-1]
            image = F.pad(image.float(), (SHIFT,) * 4, mode="replicate")
            dx, dy = torch.randint(0, 2 * SHIFT + 1, (2,), generator=gen).tolist()
            image = image[:, :, dy : dy + size, dx : dx + size]
            shift = (2 * (SHIFT - dx) / size, 2 * (SHIFT - dy) / size)  # where a pixel moved, in [-1, 1] units
        if net.reader == "dit":
            loss = net.loss(image, data[1][i], data[3][i], gen)
        else:
            chunk, points = net.predict(image, data[1][i], data[2][i])
            loss = F.mse_loss(chunk, data[3][i])
            if aux:
                loss = loss + aux * localisation_loss(points, data[2][i], shift)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 1000 == 0 or step == steps:
            per = heldout_l1(net, held)
            where = f", keypoints 0-1 {heldout_localisation(net, held):.2f} px off" if aux else ""
            print(f"{net.reader} step {step}: train loss {loss.item():.4f}, held-out chunk L1 {per.mean():.3f} "
                  f"(per dim {np.round(per.tolist(), 3).tolist()}){where} [{time.time() - t0:.0f}s]", flush=True)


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
    parser.add_argument("--reader", choices=("proprio", "oracle", "conv", "dit"), required=True)
    parser.add_argument("--steps", type=non_negative_int, default=3000,
                        help="training steps (default 3000; with --load: more steps from those weights, 0: none)")
    parser.add_argument("--episodes", type=non_negative_int, default=0)
    parser.add_argument("--aux-loc", type=float, default=0.0,
                        help="conv: weight of a localisation loss that pins keypoints 0 and 1 to the subgoal's object "
                             "and target centres (the recorded boxes; default 0: none)")
    parser.add_argument("--task", default=None, help="closed-loop family (default: the data's first family)")
    parser.add_argument("--execute-steps", type=positive_int, default=4)
    parser.add_argument("--seed", type=int, default=100000)
    parser.add_argument("--threads", type=positive_int, default=2)
    parser.add_argument("--save", type=Path, help="write the trained probe's weights here")
    parser.add_argument("--load", type=Path, help="start from these saved weights (a fresh optimiser)")
    parser.add_argument("--diffusion-steps", type=positive_int, nargs="+", default=[10],
                        help="dit: DDIM steps, one closed-loop run per value (default 10)")
    parser.add_argument("--noise-scale", type=float, nargs="+", default=[1.0],
                        help="dit: initial-noise scale, one closed-loop run per value (default 1; 0: deterministic)")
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
    net = DiTProbe(proprio_dim, action_dim) if args.reader == "dit" else Probe(args.reader, proprio_dim, action_dim)
    if args.load:
        net.load_state_dict(torch.load(args.load))
        print(f"loaded {args.load}; held-out chunk L1 {heldout_l1(net, held).mean():.3f}", flush=True)
    if args.steps:
        train(net, data, held, args.steps, args.aux_loc)
    if args.save:
        torch.save(net.state_dict(), args.save)
    if not args.episodes:
        return 0
    task = args.task or demos[0].family
    samplers = [(s, n) for s in args.diffusion_steps for n in args.noise_scale] if args.reader == "dit" else [None]
    for sampler in samplers:  # one closed-loop run per DDIM setting (dit), once for the regressors
        label = args.reader
        if sampler:
            net.diffusion_steps, net.noise_scale = sampler
            net.generator.manual_seed(0)
            label += f" ({sampler[0]} DDIM steps, initial noise x{sampler[1]:g})"
        sr = closed_loop(net, stats, task, args.episodes, args.execute_steps, args.seed)
        print(f"{label}: closed-loop SR on {task}/basic, {args.episodes} episodes from seed {args.seed}: {sr:.0%}",
              flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
