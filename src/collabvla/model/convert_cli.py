"""``collabvla convert-backbone SRC DST``: an InternVL2.5 release folder -> transformers' native layout.

    collabvla convert-backbone ~/models/InternVL2_5-4B ~/models/InternVL2_5-4B-native
    collabvla train --stage 1 --preset internvl2_5_4b --backbone ~/models/InternVL2_5-4B-native ...

The conversion itself is ``collabvla.model.convert`` (docs/model.md, "The real checkpoint").
"""

from __future__ import annotations

import argparse
import sys

PROG = "collabvla convert-backbone"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("src", help="the release folder (config.json with model_type internvl_chat, *.safetensors)")
    parser.add_argument("dst", help="the native folder to write (replaced atomically if it exists)")


def run(args: argparse.Namespace) -> int:
    from collabvla.errors import CheckpointError
    from collabvla.model.convert import convert_backbone

    try:
        out = convert_backbone(args.src, args.dst)
    except CheckpointError as exc:
        sys.stderr.write(f"{PROG}: error: {exc}\n")
        return 2
    print(f"converted {args.src} -> {out} (load it with --backbone {out} or backbone.pretrained_path)")
    return 0
