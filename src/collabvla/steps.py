"""Recipe steps: what ``collabvla benchmark`` and ``collabvla table2`` share to run a recipe of CLI commands.

A recipe is a list of :class:`Step`: an ordinary ``collabvla`` command line, or an *ablation copy* (a trained
checkpoint saved again with one of the paper's ablations switched on, e.g. No-Ask: the same weights, asking off).
:class:`Steps` runs them in order, printing each before it runs (so a recipe is also a recipe to copy), and
records every finished command in ``OUT/steps/<name>.json``. A rerun skips a step whose record holds the same
command (:func:`stable_command`: how to continue, how fast and whether to draw bars are not part of it); an
``always`` step (the report) runs every time. An interrupted collection or training resumes, because
:func:`train_command` and the collection steps add ``--resume`` when their folder already holds work.
``dry_run`` prints the plan and runs nothing.
"""

from __future__ import annotations

import json
import shlex
import subprocess
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from collabvla.io import atomic_write_json

RENAMED = {"--tasks": "--task"}  # retired spellings (docs/architecture.md, the CLI convention) -> today's
# flags that say how to continue or how to show progress, not what the step does
_NOT_THE_WORK = ("--resume", "--quiet", "--no-progress")


def run_command(cmd: Sequence[str]) -> int:
    """Run ``cmd`` in a subprocess, its output going to ours; its exit status."""
    return subprocess.run(list(cmd)).returncode


def copy_with_ablation(source: Path, target: Path, ablation: str) -> Path:
    """The checkpoint at ``source``, saved at ``target`` with ``ablation`` switched on (its weights unchanged)."""
    from collabvla.quickstart import ablation_copy

    return ablation_copy(source, target, ablation)


@dataclass(frozen=True)
class AblationCopy:
    """The weights of ``source`` saved at ``target`` with the config's ``ablation`` on (``with_ablation``)."""

    source: Path
    target: Path
    ablation: str
    note: str = ""


@dataclass(frozen=True)
class Step:
    """One step of a recipe: a CLI command ``cmd``, or (``cmd`` empty) an ablation ``copy``. ``always``: a cheap
    command that reads what the steps before it wrote (the report), run every time and never recorded, so that
    it never shows results older than a step that ran again."""

    name: str
    cmd: tuple[str, ...] = ()
    copy: AblationCopy | None = None
    always: bool = False

    def __post_init__(self) -> None:
        if bool(self.cmd) == (self.copy is not None):
            raise ValueError(f"step {self.name!r}: give a command or an ablation copy, exactly one")


class Steps:
    """Runs recipe steps in order, skipping the commands recorded as finished with the same command.

    ``runner`` runs one command and returns its exit status (default: a subprocess); ``copier`` makes an ablation
    copy (default: :func:`copy_with_ablation`). Tests pass fakes for both. ``prog`` names the recipe in errors.
    """

    def __init__(
        self,
        out: Path,
        prog: str,
        dry_run: bool = False,
        runner: Callable[[Sequence[str]], int] | None = None,
        copier: Callable[[Path, Path, str], object] | None = None,
    ):
        self.records = Path(out) / "steps"
        self.prog = prog
        self.dry_run = dry_run
        self.runner = runner or run_command
        self.copier = copier or copy_with_ablation
        if not dry_run:
            self.records.mkdir(parents=True, exist_ok=True)

    def done(self, name: str, cmd: Sequence[str]) -> bool:
        record = self.records / f"{name}.json"
        if not record.is_file():
            return False
        try:
            return stable_command(json.loads(record.read_text()).get("cmd") or []) == stable_command(cmd)
        except json.JSONDecodeError:
            return False

    def changed(self, name: str, cmd: Sequence[str]) -> bool:
        """Whether ``name`` finished once with another command (its record differs from ``cmd``)."""
        return (self.records / f"{name}.json").is_file() and not self.done(name, cmd)

    def run(self, name: str, cmd: Sequence[str], record: bool = True) -> None:
        """Run ``cmd`` unless its record says it finished; ``record=False``: run it every time, record nothing.

        A training step that finished with another command (e.g. a re-sized budget) starts afresh: its run folder,
        which ``train_command`` would resume, is moved aside to ``<out>.replaced-<n>`` first."""
        cmd = list(cmd)
        if record and self.done(name, cmd):
            print(f"\n[{name}] done already, skipped: {shlex.join(cmd)}", flush=True)
            return
        if record and "--resume" in cmd and "train" in cmd and "--out" in cmd and self.changed(name, cmd):
            cmd = self._restart(name, cmd)
        print(f"\n[{name}] $ {shlex.join(cmd)}", flush=True)
        if self.dry_run:
            return
        start = time.monotonic()
        code = self.runner(cmd)
        if code != 0:
            raise SystemExit(f"{self.prog}: step {name!r} failed (exit {code}): {shlex.join(cmd)}")
        if record:
            done = {"cmd": stable_command(cmd), "seconds": round(time.monotonic() - start, 1)}
            atomic_write_json(self.records / f"{name}.json", done, indent=2, end="\n")

    def _restart(self, name: str, cmd: list[str]) -> list[str]:
        out = Path(cmd[cmd.index("--out") + 1])
        n = 1
        while out.with_name(f"{out.name}.replaced-{n}").exists():
            n += 1
        aside = out.with_name(f"{out.name}.replaced-{n}")
        print(f"\n[{name}] its command changed since it finished: {out} moved to {aside}, trained afresh", flush=True)
        if not self.dry_run:
            out.rename(aside)
            (self.records / f"{name}.json").unlink()  # it described the old run: an interrupted new one resumes
        return [a for a in cmd if a != "--resume"]

    def copy(self, name: str, copy: AblationCopy) -> None:
        """An ablation copy: cheap, so made again on every run (it is never recorded)."""
        note = f" ({copy.note})" if copy.note else ""
        print(f"\n[{name}] {copy.source} with ablation {copy.ablation}{note} -> {copy.target}", flush=True)
        if not self.dry_run:
            self.copier(copy.source, copy.target, copy.ablation)

    def execute(self, plan: Sequence[Step]) -> None:
        for step in plan:
            if step.copy is not None:
                self.copy(step.name, step.copy)
            else:
                self.run(step.name, step.cmd, record=not step.always)


def stable_command(cmd: Sequence[str]) -> list[str]:
    """The command without the flags that only say how to continue (``--resume``), how fast to run
    (``--threads``) or whether to draw progress bars (``--quiet``, train's ``--no-progress``), with retired flag
    spellings renamed (``RENAMED``), so that a record written before a rename still matches."""
    out, skip = [], False
    for i, part in enumerate(cmd):
        if skip:
            skip = False
            continue
        if part in _NOT_THE_WORK:
            continue
        if part == "--threads":
            skip = True
            continue
        out.append(RENAMED.get(part, part) if i else "python")
    return out


def dataset_roots(folder: Path) -> list[Path]:
    """The dataset folders ``collect`` wrote: ``folder`` itself, or one per robot beneath it."""
    if (folder / "meta" / "info.json").is_file():
        return [folder]
    return sorted(p for p in folder.iterdir() if (p / "meta" / "info.json").is_file()) if folder.is_dir() else []


def expected_roots(folder: Path, tasks: Sequence[str]) -> list[Path]:
    """The dataset folders ``collect --task TASKS --out folder`` writes: one per robot when both robots play."""
    from collabvla.sim.names import FETCH_TASKS

    robots = {"fetch" if t in FETCH_TASKS else "panda" for t in tasks}
    return [folder] if len(robots) == 1 else [folder / r for r in sorted(robots)]


def train_command(
    exe: Sequence[str], stage: int, out: Path, steps: int, threads: str, seed: int, extra: Sequence[str],
    scheduler: str,
) -> list[str]:
    """``collabvla train --stage STAGE ... --out OUT``, with ``--resume`` when ``out`` already holds checkpoints."""
    from collabvla.train.checkpoint import list_checkpoints

    cmd = [*exe, "train", "--stage", str(stage), *extra, "--out", str(out), "--steps", str(steps),
           "--scheduler", scheduler, "--threads", threads, "--seed", str(seed), "--quiet"]
    return cmd + (["--resume"] if out.is_dir() and list_checkpoints(out) else [])
