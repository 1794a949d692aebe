"""The ``collabvla`` dispatcher: help, unknown commands and bad arguments exit 2 with one line."""

from __future__ import annotations

import subprocess
import sys

from collabvla.cli import COMMANDS, main


def test_top_level_help_lists_every_contract_command(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for name in ("collect", "train", "eval", "report", "serve", "run", "quickstart", "benchmark"):
        assert name in COMMANDS and name in out


def test_unknown_command_is_one_line_and_exit_2(capsys):
    assert main(["frobnicate"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "frobnicate" in err


def test_bad_arguments_exit_2_with_one_line():
    proc = subprocess.run(
        [sys.executable, "-m", "collabvla.cli", "quickstart", "--minutes", "soon"], capture_output=True, text=True
    )
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "--minutes" in proc.stderr
