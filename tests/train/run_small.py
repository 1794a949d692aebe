"""A real training run of the small test config on an in-memory dataset, for subprocess tests.

python tests/train/run_small.py OUT --stage 1 --steps 8 --batch-size 4 [--resume] [--init CKPT]
torchrun --nproc-per-node 2 tests/train/run_small.py OUT --stage 2 ... [--fsdp]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repo root, for ``tests.*``

import torch  # noqa: E402

from collabvla.train.stages import fresh_model, prepare_model  # noqa: E402
from collabvla.train.trainer import train  # noqa: E402
from tests.train.helpers import make_dataset, small_config, small_train_config  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("out")
    parser.add_argument("--stage", type=int, default=1)
    parser.add_argument("--steps", type=int, default=8)
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--grad-accum", type=int, default=1)
    parser.add_argument("--save-every", type=int, default=4)
    parser.add_argument("--samples", type=int, default=16)
    parser.add_argument("--same-length", action="store_true")
    parser.add_argument("--init", default=None)
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--fsdp", action="store_true")
    parser.add_argument("--step-delay", type=float, default=0.0, help="sleep per step (lets a test kill mid-run)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    config = small_config()
    dataset = make_dataset(config, args.samples, same_length=args.same_length)
    if args.resume:
        model = fresh_model(config, args.stage, norm_stats=dataset.norm_stats)
    else:
        model = prepare_model(config, args.stage, init=args.init, norm_stats=dataset.norm_stats)
    if args.step_delay:
        import time

        model.register_forward_hook(lambda *_: time.sleep(args.step_delay))
    cfg = small_train_config(
        args.stage,
        steps=args.steps,
        batch_size=args.batch_size,
        grad_accum=args.grad_accum,
        save_every=args.save_every,
        lr=args.lr,
        fsdp=args.fsdp,
    )
    train(model, dataset, cfg, args.out, resume=args.resume)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
