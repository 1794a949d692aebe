"""Atomic writes: a file or a folder appears under its final name complete, or not at all.

Every writer in the package goes through these helpers, so a crash (or a full disk, or an exception while
rendering) leaves either the previous file/folder or the new one, never half of one:

* ``atomic_write(path, write)`` - call ``write(tmp)`` on a temporary file beside ``path``, then
  ``os.replace`` it over ``path``; ``atomic_write_bytes`` / ``atomic_write_text`` / ``atomic_write_json``
  are the common cases.
* ``atomic_folder(target)`` - a context manager yielding a fresh temporary folder beside ``target``; on
  success it is swapped into place (an old ``target`` is removed), on failure it is deleted.
  ``swap_folder_into_place(tmp_dir, target)`` is the swap alone, for a temp folder made some other way
  (e.g. one that several processes must find by name).

Temporary files and folders live in the target's own folder (so the final rename stays on one filesystem)
under hidden unique names starting with ``TEMP_PREFIX``; a file keeps the target's extension, so writers
that pick a format from the name (matplotlib, PIL, pyarrow) still work. They are removed on any failure;
only a killed process can leave one behind, and ``remove_temp_files`` sweeps those up. Unlike
``tempfile.mkstemp``, which makes owner-only (0600) files, the temporary file is created with the ordinary
permissions (0666 less the umask), so the finished file reads like any other the user writes.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

TEMP_PREFIX = ".tmp-"
_OLD_PREFIX = ".old-"
_TRIES = 100


def _fresh_name(parent: Path, prefix: str, stem: str, suffix: str, make: Callable[[Path], None]) -> Path:
    """Create (exclusively, with ``make``) and return ``parent/<prefix><stem>-<random><suffix>``."""
    for _ in range(_TRIES):
        candidate = parent / f"{prefix}{stem}-{secrets.token_hex(4)}{suffix}"
        try:
            make(candidate)
        except FileExistsError:
            continue
        return candidate
    raise FileExistsError(f"no free temporary name beside {str(parent / stem)!r}")


def _make_file(path: Path) -> None:
    os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))


def temp_file_beside(path: str | os.PathLike[str]) -> Path:
    """A new empty hidden file in ``path``'s folder (made if missing), named after ``path``, extension kept."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return _fresh_name(path.parent, TEMP_PREFIX, path.stem, path.suffix, _make_file)


def temp_folder_beside(target: str | os.PathLike[str]) -> Path:
    """A new empty hidden folder in ``target``'s parent folder (made if missing), named after ``target``."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    return _fresh_name(target.parent, TEMP_PREFIX, target.name, "", os.mkdir)


def _absent(path: Path) -> None:
    """Reserve nothing, only check: ``path`` is free to be renamed to."""
    if os.path.lexists(path):
        raise FileExistsError(path)


def _fsync(path: Path) -> None:
    with open(path, "rb+") as f:
        os.fsync(f.fileno())


def atomic_write(path: str | os.PathLike[str], write: Callable[[Path], None], *, fsync: bool = False) -> Path:
    """Call ``write(tmp)`` on a temporary file beside ``path``, then rename it over ``path``; returns ``path``.

    ``write`` may overwrite ``tmp`` however it likes (open it, or hand its name to a library). With
    ``fsync`` the data is flushed to disk before the rename. On any failure the temporary file is removed
    and ``path`` is left as it was.
    """
    path = Path(path)
    tmp = temp_file_beside(path)
    try:
        write(tmp)
        if fsync:
            _fsync(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes, *, fsync: bool = False) -> Path:
    """Write ``data`` to ``path`` atomically."""
    return atomic_write(path, lambda tmp: tmp.write_bytes(data), fsync=fsync)


def atomic_write_text(
    path: str | os.PathLike[str], text: str, *, encoding: str | None = None, fsync: bool = False
) -> Path:
    """Write ``text`` to ``path`` atomically (``encoding`` as in ``Path.write_text``: None is the locale's)."""
    return atomic_write(path, lambda tmp: tmp.write_text(text, encoding=encoding), fsync=fsync)


def atomic_write_json(
    path: str | os.PathLike[str], obj: Any, *, end: str = "", fsync: bool = False, **json_kwargs: Any
) -> Path:
    """Write ``json.dumps(obj, **json_kwargs) + end`` to ``path`` atomically.

    The object is serialised before anything is written, so one that ``json`` cannot encode leaves no file.
    """
    return atomic_write_text(path, json.dumps(obj, **json_kwargs) + end, fsync=fsync)


def swap_folder_into_place(tmp_dir: str | os.PathLike[str], target: str | os.PathLike[str]) -> Path:
    """Rename the finished folder ``tmp_dir`` to ``target``; an existing ``target`` is replaced and removed.

    ``tmp_dir`` must be on the same filesystem as ``target`` (beside it). An existing ``target`` is first
    renamed aside, then ``tmp_dir`` renamed into place, then the old folder deleted; if the second rename
    fails the old folder is put back, so ``target`` is never lost.
    """
    tmp_dir, target = Path(tmp_dir), Path(target)
    if not target.exists():
        tmp_dir.rename(target)
        return target
    old = _fresh_name(target.parent, _OLD_PREFIX, target.name, "", _absent)
    target.rename(old)
    try:
        tmp_dir.rename(target)
    except BaseException:
        old.rename(target)
        raise
    shutil.rmtree(old, ignore_errors=True)
    return target


@contextmanager
def atomic_folder(target: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a fresh temporary folder beside ``target``; fill it, and on success it becomes ``target``.

    An existing ``target`` is replaced (and removed) only once the block has finished without an exception;
    if the block raises, the temporary folder is deleted and ``target`` is left as it was::

        with atomic_folder(out / "model") as tmp:
            (tmp / "config.json").write_text(...)
    """
    target = Path(target)
    tmp = temp_folder_beside(target)
    try:
        yield tmp
        swap_folder_into_place(tmp, target)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def remove_temp_files(root: str | os.PathLike[str]) -> int:
    """Delete temporary files left under ``root`` by interrupted atomic writes; returns how many."""
    n = 0
    for tmp in Path(root).rglob(f"{TEMP_PREFIX}*"):
        if tmp.is_file():
            tmp.unlink()
            n += 1
    return n


__all__ = [
    "TEMP_PREFIX",
    "atomic_folder",
    "atomic_write",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "remove_temp_files",
    "swap_folder_into_place",
    "temp_file_beside",
    "temp_folder_beside",
]
