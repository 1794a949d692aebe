"""``collabvla data inspect DIR [DIR ...]``: what the training stages would see.

Prints the number of samples per source of stage 1 and stage 2 (and of the held-out ContextReflection split)
and writes a PNG contact sheet: per sample its [PAST] and [NOW] frames, goal images and its text (source,
goal, tip, reflection, ask). The config's sizes are read off the dataset (action / proprio dims); the image
size and chunk length come from the preset.

``collabvla data dialogue DIR [DIR ...]``: the operator console's dialogue logs (``collabvla.data.dialogue``)
read back as Context Reflection samples: the turns, the answer latencies, the samples per source and their
contact sheet.
"""

from __future__ import annotations

import argparse
import sys
import textwrap
from pathlib import Path

import numpy as np

from collabvla.cli_args import add_ablation, positive_int

SHEET_CELL = 96  # pixels per image on the contact sheet
TEXT_WIDTH = 420


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    p = sub.add_parser(
        "inspect",
        help="print samples per source and write a PNG contact sheet",
        description="Print samples per source and write a PNG contact sheet of a few samples.",
    )
    p.add_argument("dirs", nargs="+", type=Path, metavar="DIR", help="LeRobot v3 dataset folders")
    p.add_argument("--stage", type=int, choices=(1, 2), default=None, help="only this stage (default: both)")
    p.add_argument("--split", choices=("train", "heldout"), default="train", help="episode split (default train)")
    add_ablation(p, "none")
    p.add_argument("--seed", type=int, default=0, help="mixture seed (default 0)")
    _add_sheet_arguments(p, "collabvla_inspect.png")

    d = sub.add_parser(
        "dialogue",
        help="read the operator console's dialogue logs back as training samples",
        description="Read dialogue logs (collabvla serve --console-port, collabvla run --human web) back as "
        "Context Reflection samples: print the turns and samples per source, write a PNG contact sheet.",
    )
    d.add_argument("dirs", nargs="+", type=Path, metavar="DIR", help="dialogue log folders (or dialogue.jsonl files)")
    _add_sheet_arguments(d, "collabvla_dialogue.png")


def _add_sheet_arguments(p: argparse.ArgumentParser, default_png: str) -> None:
    """--preset (the sizes), --samples and --out of a contact sheet."""
    p.add_argument("--preset", default="tiny", choices=_presets(), help="model preset for the sizes (default tiny)")
    p.add_argument("--samples", type=positive_int, default=12, metavar="N", help="samples on the sheet (default 12)")
    p.add_argument("--out", type=Path, default=Path(default_png), metavar="PNG",
                   help=f"contact sheet path (default ./{default_png})")


def _presets() -> tuple[str, ...]:
    from collabvla.config import CollabVLAConfig

    return CollabVLAConfig.presets()


def _config(args: argparse.Namespace):
    from collabvla.config import CollabVLAConfig
    from collabvla.data.lerobot_io import LeRobotEpisodes

    ds = LeRobotEpisodes(args.dirs[0])
    shape = {k: int(np.prod(ds.features[k]["shape"])) for k in (ds.action_key, ds.state_key)}
    config = CollabVLAConfig.preset(args.preset, action_dim=shape[ds.action_key], proprio_dim=shape[ds.state_key])
    return config.with_ablation(args.ablation) if args.ablation != "none" else config


def pick_samples(dataset, n: int) -> list[int]:
    """Up to ``n`` sample indices, round-robin over the sources so that every source shows."""
    by_source: dict[str, list[int]] = {}
    for i, r in enumerate(dataset.recipes):
        by_source.setdefault(r.source, []).append(i)
    out: list[int] = []
    while len(out) < n and any(by_source.values()):
        for source in sorted(by_source):
            if by_source[source] and len(out) < n:
                out.append(by_source[source].pop(0))
    return out


def contact_sheet(dataset, indices: list[int], path: Path) -> Path:
    """Write the PNG contact sheet of ``indices`` (atomic: temp file, then rename)."""
    return sample_sheet([(dataset.recipes[i].source, dataset[i]) for i in indices], path)


def sample_sheet(samples: list, path: Path) -> Path:
    """Write the PNG contact sheet of ``(source, Sample)`` pairs (atomic: temp file, then rename)."""
    from PIL import Image, ImageDraw

    from collabvla.io import atomic_write

    columns = 2 + max((len(s.goal_images) for _, s in samples), default=0)
    width = columns * SHEET_CELL + TEXT_WIDTH
    sheet = Image.new("RGB", (width, max(1, len(samples)) * SHEET_CELL), "white")
    draw = ImageDraw.Draw(sheet)
    for row, (source, s) in enumerate(samples):
        y = row * SHEET_CELL
        past = s.past_image if s.past_image is not None else s.image
        for col, image in enumerate([past, s.image, *s.goal_images]):
            tile = Image.fromarray(image).resize((SHEET_CELL - 4, SHEET_CELL - 4), Image.NEAREST)
            sheet.paste(tile, (col * SHEET_CELL + 2, y + 2))
        lines = [f"{source}  (ask {int(s.ask or 0)})", f"goal: {s.goal_text}"]
        if s.human_tip:
            lines.append(f"tip: {s.human_tip}")
        lines.append(f"reflect: {s.reflection}")
        wrapped = [w for line in lines for w in textwrap.wrap(line, 68)][:8]
        draw.multiline_text((columns * SHEET_CELL + 6, y + 4), "\n".join(wrapped), fill="black", spacing=2)
        draw.line([(0, y + SHEET_CELL - 1), (width, y + SHEET_CELL - 1)], fill=(200, 200, 200))
    atomic_write(path, lambda tmp: sheet.save(tmp, format="PNG"), fsync=True)
    return path


def _inspect(args: argparse.Namespace) -> int:
    from collabvla.data.heldout import heldout_split
    from collabvla.data.mixture import stage_dataset

    config = _config(args)
    stages = (args.stage,) if args.stage else (1, 2)
    shown = None
    for stage in stages:
        ds = stage_dataset(config, args.dirs, stage, split=args.split, seed=args.seed)
        asks = sum(r.ask for r in ds.recipes)
        print(f"stage {stage} ({args.split}): {len(ds)} samples from {len(ds.demos)} episodes, ask=1: {asks}")
        for source, count in ds.source_counts.items():
            print(f"  {source:<34} {count:>7}")
        shown = ds
    try:
        held = heldout_split(config, args.dirs, seed=args.seed)
        asks = sum(r.ask for r in held.recipes)
        print(f"held-out ContextReflection: {len(held)} samples from {len(held.demos)} episodes, ask=1: {asks}")
    except ValueError as exc:
        print(f"held-out ContextReflection: none ({exc})")
    path = contact_sheet(shown, pick_samples(shown, args.samples), args.out)
    print(f"contact sheet: {path}")
    return 0


def _dialogue(args: argparse.Namespace) -> int:
    from collections import Counter

    from collabvla.config import CollabVLAConfig
    from collabvla.data.dialogue import dialogue_samples, read_turns

    config = CollabVLAConfig.preset(args.preset)
    turns = [t for root in args.dirs for t in read_turns(root)]
    questions = [t for t in turns if t.kind == "question"]
    answered = [t for t in questions if t.answered]
    latencies = sorted(t.latency_s for t in answered if t.latency_s is not None)
    line = (
        f"dialogue logs: {len({t.log for t in turns})} episode(s), {len(turns)} turn(s): {len(questions)} "
        f"question(s) ({len(answered)} answered, {sum(t.timed_out for t in questions)} timed out), "
        f"{len(turns) - len(questions)} tip(s) volunteered"
    )
    if latencies:
        line += f"; answer latency median {latencies[len(latencies) // 2]:.1f} s, max {latencies[-1]:.1f} s"
    print(line)
    samples = dialogue_samples(turns, config.proprio_dim, config.chunk_size, config.action_dim)
    asks = sum(int(s.ask or 0) for _, s in samples)
    print(f"Context Reflection samples: {len(samples)}, ask=1: {asks}")
    for source, count in sorted(Counter(source for source, _ in samples).items()):
        print(f"  {source:<34} {count:>7}")
    if samples:
        by_source: dict[str, list] = {}
        for pair in samples:
            by_source.setdefault(pair[0], []).append(pair)
        shown = []
        while len(shown) < args.samples and any(by_source.values()):  # round-robin: every source shows
            for source in sorted(by_source):
                if by_source[source] and len(shown) < args.samples:
                    shown.append(by_source[source].pop(0))
        print(f"contact sheet: {sample_sheet(shown, args.out)}")
    return 0


def run(args: argparse.Namespace) -> int:  # argparse allows only the ACTIONs above and checks their flags
    try:
        return _dialogue(args) if args.action == "dialogue" else _inspect(args)
    except (ValueError, FileNotFoundError) as exc:  # ValueError: ConfigError and every collabvla error
        sys.stderr.write(f"collabvla data {args.action}: {exc}\n")
        return 2
