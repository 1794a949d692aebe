"""The ``collabvla`` command line.

Each sub-command lives in its own module with two functions, ``add_arguments(parser)`` and
``run(args) -> int``. Only the module of the command being run is imported, so ``collabvla --help`` and
``collabvla <cmd> --help`` stay fast. Bad arguments print one clear line and exit with code 2. The arguments the
commands share (``--task``, ``--variant``, ``--human``, ``--quiet``, ``--video``, the number validators) are
defined once, in ``collabvla.cli_args``.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Sequence

from collabvla.cli_args import ArgumentParser

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "collect": ("collabvla.sim.collect_cli", "run the scripted experts and write a LeRobot v3 dataset"),
    "scene-frames": (
        "collabvla.sim.scene_frames_cli",
        "render new scenes with the arm around the item, labelled for the reader's keypoint loss (.npz)",
    ),
    "data": ("collabvla.data.cli", "inspect training data (counts per source, contact sheet)"),
    "train": ("collabvla.train.cli", "train stage 0 (visual pre-training), 1 (action grounding) or 2 (reflection)"),
    "eval": ("collabvla.eval.cli", "closed-loop evaluation in Collab-Sim with a simulated human"),
    "calibrate": (
        "collabvla.eval.calibrate_cli",
        "calibrate the ask threshold (split conformal): ask in >= 1 - ε of the cases that need it",
    ),
    "convert-backbone": (
        "collabvla.model.convert_cli",
        "convert an InternVL2.5 release folder (InternVLChatModel) into transformers' native layout",
    ),
    "report": ("collabvla.eval.report_cli", "render Table 2-style reports from results.json files"),
    "serve": ("collabvla.serving.cli", "serve a checkpoint over the openpi websocket protocol"),
    "run": ("collabvla.policy.run_cli", "run one episode in Collab-Sim, printing reflections and questions"),
    "quickstart": ("collabvla.quickstart", "demos -> stage 1 -> stage 2 -> evaluation -> results table"),
    "benchmark": ("collabvla.benchmark", "one multi-task model on all eight families: demos -> stages 0-2 -> eval"),
    "table2": ("collabvla.table2", "Table 2: every row trained and evaluated on the same seeds, orderings checked"),
}


def _top_help() -> str:
    width = max(len(n) for n in COMMANDS)
    lines = ["usage: collabvla <command> [options]", "", "commands:"]
    lines += [f"  {name:<{width}}  {help_}" for name, (_, help_) in COMMANDS.items()]
    lines += ["", "Run `collabvla <command> --help` for a command's options."]
    return "\n".join(lines)


def build_parser(name: str) -> ArgumentParser:
    """The parser of command ``name`` (imports that command's module only)."""
    module_name, help_ = COMMANDS[name]
    parser = ArgumentParser(prog=f"collabvla {name}", description=help_)
    importlib.import_module(module_name).add_arguments(parser)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_top_help())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        sys.stderr.write(f"collabvla: error: unknown command {name!r}; choose from {', '.join(COMMANDS)}\n")
        return 2
    module_name = COMMANDS[name][0]
    try:
        parser = build_parser(name)
    except ModuleNotFoundError as exc:
        if exc.name and module_name.startswith(exc.name):
            sys.stderr.write(f"collabvla {name}: not yet built in this version\n")
            return 1
        raise
    args = parser.parse_args(rest)
    return int(importlib.import_module(module_name).run(args) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
