"""Task families of Collab-Sim: one module per family, found by name (``collabvla.sim.tasks.<family>``).

A family module defines two module-level names (see docs/sim.md, "Adding a task family"):

* ``ENV``: a subclass of ``collabvla.sim.env.CollabSimEnv`` (sets ``task_name``, ``robot_uid``, implements
  ``sample_script``);
* ``EXPERT``: a subclass of ``collabvla.sim.experts.ScriptedExpert`` that solves its episodes.

Modules are imported lazily, only when a family is made, so importing this package stays light.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from collabvla.sim.names import TASKS


def check_task(task: str) -> str:
    """Return ``task`` if it is a Collab-Sim task family, else raise a ValueError listing the valid ones."""
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; valid tasks: {', '.join(TASKS)}")
    return task


def family_module(task: str) -> ModuleType:
    """The module of family ``task``, checked to define ``ENV`` and ``EXPERT``."""
    check_task(task)
    module = importlib.import_module(f"collabvla.sim.tasks.{task}")
    for attr in ("ENV", "EXPERT"):
        if not hasattr(module, attr):
            raise TypeError(f"collabvla.sim.tasks.{task} must define {attr} (see docs/sim.md)")
    return module

