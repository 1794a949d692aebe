"""JSON Lines input: every non-blank line one JSON object, errors named by file and line.

Read by the LLaVA-format loader (``data.llava``) and the operator console's dialogue logs (``data.dialogue``).
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any


def jsonl_objects(path: str | Path) -> Iterator[tuple[str, dict[str, Any]]]:
    """(``"path:line"``, object) for every non-blank line of ``path`` (UTF-8); a line that is not valid JSON or
    not a JSON object raises ``ValueError`` naming it."""
    path = Path(path)
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        if not line.strip():
            continue
        where = f"{path}:{n}"
        try:
            record = json.loads(line)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{where}: not valid JSON: {exc}") from exc
        if not isinstance(record, dict):
            raise ValueError(f"{where}: expected a JSON object, got {type(record).__name__}")
        yield where, record
