"""One CLI convention: the same spelling for the same thing in every ``collabvla`` command (docs/architecture.md).

Every command's parser is built in-process (``collabvla.cli.build_parser``) and its options are checked against
the convention: ``--task`` (never ``--tasks``), ``--quiet`` (never ``--no-progress``), ``--video`` (never
``--no-video``), and ``--task``/``--variant``/``--human``/``--ablation`` choices read from the modules that
define the names.
"""

from __future__ import annotations

import argparse
import ast
from pathlib import Path

import pytest

from collabvla import cli_args
from collabvla.cli import COMMANDS, build_parser, main
from collabvla.config import ABLATIONS
from collabvla.policy.human import HUMANS
from collabvla.sim.names import EXPERT_FAULTS, FAULTS, TASKS
from collabvla.sim.variants import VARIANT_CHOICES

RETIRED = {"--tasks": "--task", "--no-progress": "--quiet", "--no-video": "--video"}
# Commands that draw progress bars: each has --quiet.
WITH_PROGRESS = ("collect", "eval", "train", "scene-frames")


def _parsers(parser: argparse.ArgumentParser):
    """``parser`` and its sub-commands' parsers (``collabvla data inspect``)."""
    yield parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                yield from _parsers(sub)


def _options(name: str) -> dict[str, argparse.Action]:
    return {s: a for p in _parsers(build_parser(name)) for a in p._actions for s in a.option_strings}


@pytest.fixture(scope="module")
def options() -> dict[str, dict[str, argparse.Action]]:
    return {name: _options(name) for name in COMMANDS}


def test_no_command_uses_a_retired_spelling(options):
    for name, opts in options.items():
        retired = set(opts) & set(RETIRED)
        assert not retired, f"collabvla {name}: {sorted(retired)} (use {[RETIRED[r] for r in sorted(retired)]})"


def test_commands_with_progress_bars_have_quiet(options):
    for name in WITH_PROGRESS:
        assert options[name]["--quiet"].default is False and options[name]["--quiet"].nargs == 0


def test_shared_options_take_their_choices_from_the_name_modules(options):
    for name, opts in options.items():
        if "--task" in opts:
            assert isinstance(opts["--task"], cli_args.TaskAction), name
        if "--variant" in opts:
            assert tuple(opts["--variant"].choices) == VARIANT_CHOICES, name
        if "--human" in opts:
            assert opts["--human"].choices is HUMANS, name
        if "--ablation" in opts:
            assert tuple(opts["--ablation"].choices) == ABLATIONS, name
        if "--video" in opts:
            assert opts["--video"].nargs == 0 and not opts["--video"].default, name
        if "--fault" in opts:
            assert opts["--fault"].choices is (EXPERT_FAULTS if name == "collect" else FAULTS), name
    assert "--fault" in options["collect"] and "--fault" in options["eval"]


def test_eval_and_run_offer_the_same_humans(options):
    assert options["eval"]["--human"].choices == options["run"]["--human"].choices == HUMANS
    assert {"scripted", "paraphrase", "name", "misleading", "llm", "terminal", "web", "none"} == set(HUMANS)


def test_every_human_choice_can_be_built(tmp_path):
    from collabvla.policy.human import TerminalHuman, make_human

    terminal = make_human("terminal", None, timeout_s=5.0, frame_dir=tmp_path)
    assert isinstance(terminal, TerminalHuman) and terminal.timeout_s == 5.0 and terminal.frame_dir == tmp_path
    assert make_human("none", None) is None
    with pytest.raises(ValueError, match="operator console"):
        make_human("web", None)
    with pytest.raises(ValueError, match="llm_url"):
        make_human("llm", {})
    with pytest.raises(ValueError, match="expected one of"):
        make_human("robot", None)


def test_every_command_has_help(capsys):
    for name in COMMANDS:
        with pytest.raises(SystemExit) as exit_:
            build_parser(name).parse_args(["--help"])
        assert exit_.value.code == 0
        assert f"usage: collabvla {name}" in capsys.readouterr().out


def _exit_code(argv: list[str]) -> int:
    try:
        return main(argv)
    except SystemExit as exc:
        return int(exc.code)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--open-loop", "D", "--human", "llm"], "--open-loop plays no episodes and would ignore --human"),
        (["--open-loop", "D", "--video", "--execute-steps", "2"], "ignore --execute-steps, --video"),
        (["--open-loop", "D", "--human", "scripted"], "ignore --human"),  # the default, given: still refused
        (["--context-reflection", "D", "--task", "stack_block"], "ignore --task"),
        (["--open-loop", "D", "--llm-url", "http://x"], "ignore --llm-url"),
        (["--open-loop", "D", "--ask-threshold", "0.3"], "ignore --ask-threshold"),
        (["--open-loop", "D", "--no-ensemble"], "ignore --no-ensemble"),
        (["--ask-threshold", "1.5"], "--ask-threshold: expected a number in [0, 1]"),
        (["--open-loop", "D", "--context-reflection", "D"], "give one of them"),
        (["--task", "fly"], "unknown task 'fly'"),
        (["--task", "all", "stack_block"], "'all' cannot be combined"),
        (["--episodes", "0"], "--episodes: expected a positive integer"),
        (["--human", "robot"], "invalid choice: 'robot'"),
        (["--human", "terminal", "--workers", "2"], "workers must be 1"),
        (["--open-loop", "D", "--fault", "drop2"], "ignore --fault"),
        (["--fault", "explode"], "invalid choice: 'explode'"),
    ],
)
def test_eval_refuses_flags_it_would_ignore_with_one_line_and_exit_2(tmp_path, capsys, argv, message):
    (tmp_path / "ckpt").mkdir()
    for name in cli_args.MODEL_FILES:  # never read: the flags are refused first
        (tmp_path / "ckpt" / name).write_text("{}")
    base = ["eval", "--checkpoint", str(tmp_path / "ckpt"), "--out", str(tmp_path / "o")]
    assert _exit_code(base + argv) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--task", "stack_block", "pick_item"], "unrecognized arguments: pick_item"),
        (["--task", "all"], "takes one task"),
        (["--task", "stack_block", "--human", "robot"], "invalid choice: 'robot'"),
        (["--task", "stack_block", "--no-video"], "unrecognized arguments: --no-video"),
    ],
)
def test_run_takes_one_task_and_refuses_bad_flags(tmp_path, capsys, argv, message):
    assert _exit_code(["run", "--checkpoint", str(tmp_path)] + argv) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--fault", "drop2"], "--fault: no episode gets a fault without --fault-fraction"),
        (["--fault", "explode", "--fault-fraction", "0.5"], "invalid choice: 'explode'"),
        (["--task", "pick_item", "--fault", "drop2", "--fault-fraction", "0.5"], "'pick_item' has none"),
    ],
)
def test_collect_refuses_bad_fault_flags(tmp_path, capsys, argv, message):
    base = ["collect", "--episodes", "1", "--out", str(tmp_path / "d")]
    task = [] if "--task" in argv else ["--task", "stack_block"]
    assert _exit_code(base + task + argv) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "d").exists()


@pytest.mark.parametrize(
    "argv, flag",
    [
        (["eval", "--checkpoint", "{m}", "--task", "stack_block", "--out", "{d}"], "--checkpoint"),
        (["run", "--checkpoint", "{m}", "--task", "stack_block"], "--checkpoint"),
        (["calibrate", "--checkpoint", "{m}", "--rollouts", "stack_block", "--epsilon", "0.1"], "--checkpoint"),
        (["collect", "--task", "stack_block", "--episodes", "1", "--out", "{d}", "--takeover", "{m}"], "--takeover"),
    ],
)
@pytest.mark.parametrize("present", [(), ("config.json",)])
def test_commands_refuse_a_folder_that_holds_no_model(tmp_path, capsys, argv, flag, present):
    """eval, run, calibrate and collect --takeover share one check (cli_args.model_folder_problem)."""
    folder = tmp_path / "m"
    folder.mkdir()
    for name in present:
        (folder / name).write_text("{}")
    argv = [a.format(m=folder, d=tmp_path / "d") for a in argv]
    assert _exit_code(argv) == 2
    err = capsys.readouterr().err
    missing = next(name for name in cli_args.MODEL_FILES if name not in present)
    assert f"{flag} {str(folder)!r}: not a model folder (missing {missing})" in err, err
    assert len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "d").exists()


def test_model_files_are_what_save_pretrained_writes():
    from collabvla.model.collabvla import CONFIG_FILE, WEIGHTS_FILE

    assert cli_args.MODEL_FILES == (CONFIG_FILE, WEIGHTS_FILE)


def test_task_lists_expand_all_and_keep_order():
    parser = cli_args.ArgumentParser(prog="t")
    cli_args.add_task(parser, default=TASKS)
    assert parser.parse_args([]).task == TASKS
    assert parser.parse_args(["--task", "all"]).task == TASKS
    assert parser.parse_args(["--task", "stack_block", "pick_item"]).task == ("stack_block", "pick_item")
    single = cli_args.ArgumentParser(prog="t")
    cli_args.add_task(single, many=False, required=True)
    assert single.parse_args(["--task", "stack_block"]).task == "stack_block"


def test_shared_validators():
    for check, good, bad in [
        (cli_args.positive_int, ("1", 1), ("0", "-1", "x", "1.5")),
        (cli_args.non_negative_int, ("0", 0), ("-1", "x")),
        (cli_args.positive_float, ("0.5", 0.5), ("0", "-1", "inf", "nan", "x")),
        (cli_args.non_negative_float, ("0", 0.0), ("-0.1", "inf", "x")),
        (cli_args.fraction, ("0.25", 0.25), ("1", "-0.1", "x")),
        (cli_args.port, ("0", 0), ("65536", "-1", "x")),
        (cli_args.probability, ("1", 1.0), ("1.01", "-0.1", "nan", "x")),
        (cli_args.miss_level, ("0.05", 0.05), ("0", "1", "nan", "x")),
        (cli_args.int_range(32, 512), ("64", 64), ("16", "1024", "x")),
    ]:
        assert check(good[0]) == good[1]
        for text in bad:
            with pytest.raises(argparse.ArgumentTypeError):
                check(text)


def test_cli_modules_import_no_private_names():
    """A command drives other modules through their public API (``collabvla run`` plays ``eval.runner``'s)."""
    src = Path(__file__).resolve().parents[1] / "src" / "collabvla"
    for name, (module, _) in COMMANDS.items():
        path = src.joinpath(*module.split(".")[1:]).with_suffix(".py")
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("collabvla"):
                private = [a.name for a in node.names if a.name.startswith("_")]
                assert not private, f"collabvla {name} imports {private} from {node.module}"
