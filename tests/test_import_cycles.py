"""No import cycles among the modules of ``collabvla`` (module-level imports only).

The graph is read from the source with ``ast``: an edge ``a -> b`` for every ``import``/``from ... import``
at module level of ``a`` that names the ``collabvla`` module ``b``. Imports inside functions (deliberately
lazy) and under ``if TYPE_CHECKING:`` (never run) are not edges. ``from pkg import name`` is an edge to
``pkg.name`` when that is a module, else to ``pkg``.
"""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"
PACKAGE = "collabvla"


def _module_names() -> dict[str, Path]:
    names = {}
    for path in sorted((SRC / PACKAGE).rglob("*.py")):
        parts = list(path.relative_to(SRC).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        names[".".join(parts)] = path
    return names


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _module_level_imports(tree: ast.Module):
    """Import nodes run when the module is imported: not in functions/classes' methods, not TYPE_CHECKING."""
    stack = list(tree.body)
    while stack:
        node = stack.pop()
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node
        elif isinstance(node, ast.If):
            if not _is_type_checking(node.test):
                stack += node.body
            stack += node.orelse
        elif isinstance(node, ast.Try):
            stack += node.body + node.orelse + node.finalbody
            for handler in node.handlers:
                stack += handler.body
        elif isinstance(node, ast.With):
            stack += node.body
        elif isinstance(node, ast.ClassDef):  # a class body runs at import time
            stack += node.body


def _resolve(name: str, modules: dict[str, Path]) -> str | None:
    """The deepest module of ``collabvla`` that ``name`` (dotted) is or lies in."""
    parts = name.split(".")
    while parts:
        candidate = ".".join(parts)
        if candidate in modules:
            return candidate
        parts.pop()
    return None


def _run_imports(tree: ast.Module):
    """Every import that can run, inside functions too; only ``if TYPE_CHECKING:`` bodies are left out."""
    stack: list[ast.AST] = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node
        elif isinstance(node, ast.If) and _is_type_checking(node.test):
            stack += node.orelse
        else:
            stack += ast.iter_child_nodes(node)


def import_graph(*, lazy_too: bool = False) -> dict[str, set[str]]:
    """Module -> the collabvla modules it imports at module level (``lazy_too``: inside functions too)."""
    modules = _module_names()
    graph: dict[str, set[str]] = {m: set() for m in modules}
    imports = _run_imports if lazy_too else _module_level_imports
    for module, path in modules.items():
        is_package = path.name == "__init__.py"
        for node in imports(ast.parse(path.read_text(), str(path))):
            targets = []
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            else:
                if node.level:  # relative: from the module's own package upwards
                    base = module.split(".")
                    base = base if is_package else base[:-1]
                    base = base[: len(base) - (node.level - 1)]
                    source = ".".join(base + ([node.module] if node.module else []))
                else:
                    source = node.module or ""
                targets = [f"{source}.{alias.name}" for alias in node.names]
            for target in targets:
                if target.split(".")[0] != PACKAGE:
                    continue
                resolved = _resolve(target, modules)
                if resolved is not None and resolved != module:
                    graph[module].add(resolved)
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle as ``[a, b, ..., a]``, or None (iterative depth-first search)."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    for start in sorted(graph):
        if state.get(start):
            continue
        path = [start]
        iters = [iter(sorted(graph[start]))]
        state[start] = 1
        while iters:
            nxt = next(iters[-1], None)
            if nxt is None:
                state[path.pop()] = 2
                iters.pop()
            elif state.get(nxt) == 1:
                return path[path.index(nxt) :] + [nxt]
            elif not state.get(nxt):
                state[nxt] = 1
                path.append(nxt)
                iters.append(iter(sorted(graph[nxt])))
    return None


def test_the_graph_sees_the_package():
    graph = import_graph()
    assert "collabvla.data.mixture" in graph and "collabvla.data.demos" in graph["collabvla.data.mixture"]


def test_find_cycle_finds_one():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_no_import_cycles():
    cycle = find_cycle(import_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_the_data_modules_do_not_import_each_other_in_a_circle_even_lazily():
    """``heldout`` builds on ``mixture`` and ``mixture`` on ``splits``: no import back, not even in a function."""
    inside = "collabvla.data."
    graph = {m: {t for t in ts if t.startswith(inside)} for m, ts in import_graph(lazy_too=True).items()}
    cycle = find_cycle({m: ts for m, ts in graph.items() if m.startswith(inside)})
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_the_data_package_front():
    import collabvla.data as data
    from collabvla.data.data_config import DataConfig
    from collabvla.data.heldout import heldout_split
    from collabvla.data.mixture import DataConfig as MixtureDataConfig
    from collabvla.data.mixture import stage_dataset

    assert data.DataConfig is DataConfig is MixtureDataConfig
    assert data.heldout_split is heldout_split and data.stage_dataset is stage_dataset
    assert sorted(data.__all__) == ["DataConfig", "heldout_split", "stage_dataset"]
