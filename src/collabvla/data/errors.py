"""The error a bad dataset raises: it names the file and the field that are wrong."""

from __future__ import annotations

from pathlib import Path

from collabvla.errors import CollabVLAError


class DatasetError(CollabVLAError):
    """A LeRobot dataset on disk that cannot be read as declared.

    ``path`` is the offending file (or folder), ``field`` the feature / column / key inside it (``None`` when
    the whole file is the problem, e.g. it is missing). The message reads ``<path>: field '<field>': <what>``.
    """

    def __init__(self, path: str | Path, field: str | None, problem: str) -> None:
        self.path = Path(path)
        self.field = field
        self.problem = problem
        where = f"{self.path}: field {field!r}: " if field is not None else f"{self.path}: "
        super().__init__(where + problem)
