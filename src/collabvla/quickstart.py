"""``collabvla quickstart``: the whole pipeline on the embedded default (not yet built)."""

from __future__ import annotations

import argparse
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--minutes", type=float, default=30.0, help="overall time budget")
    parser.add_argument("--out", default="runs/quickstart", help="output folder")


def run(args: argparse.Namespace) -> int:
    sys.stderr.write(
        "collabvla quickstart: not yet built (needs the Collab-Sim, data, training and evaluation issues)\n"
    )
    return 0
