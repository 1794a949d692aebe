"""collabvla.io: atomic file and folder writes leave the old version or the new one, and no temp files."""

from __future__ import annotations

import json
import os
import stat

import pytest

from collabvla.io import (
    TEMP_PREFIX,
    atomic_folder,
    atomic_write,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    remove_temp_files,
    swap_folder_into_place,
)


def _names(folder):
    return sorted(p.name for p in folder.iterdir())


def test_text_bytes_and_json_are_written_and_replace_the_old_file(tmp_path):
    path = tmp_path / "a.txt"
    assert atomic_write_text(path, "one") == path and path.read_text() == "one"
    atomic_write_text(path, "two", fsync=True)
    assert path.read_text() == "two"
    atomic_write_bytes(tmp_path / "b.bin", b"\x00\x01")
    assert (tmp_path / "b.bin").read_bytes() == b"\x00\x01"
    atomic_write_json(tmp_path / "c.json", {"x": [1, 2]}, indent=2, end="\n")
    assert (tmp_path / "c.json").read_text() == json.dumps({"x": [1, 2]}, indent=2) + "\n"
    assert _names(tmp_path) == ["a.txt", "b.bin", "c.json"]


def test_missing_parent_folders_are_made(tmp_path):
    path = tmp_path / "x" / "y" / "z.json"
    atomic_write_json(path, [1])
    assert json.loads(path.read_text()) == [1]


def test_the_writer_gets_a_hidden_temp_file_beside_the_target_with_its_extension(tmp_path):
    seen = []

    def write(tmp):
        seen.append(tmp)
        tmp.write_text("png bytes")

    atomic_write(tmp_path / "plot.png", write)
    tmp = seen[0]
    assert tmp.parent == tmp_path and tmp.name.startswith(TEMP_PREFIX + "plot-") and tmp.suffix == ".png"
    assert not tmp.exists() and (tmp_path / "plot.png").read_text() == "png bytes"


def test_files_get_the_ordinary_permissions_not_owner_only(tmp_path):
    umask = os.umask(0o022)
    try:
        path = atomic_write_text(tmp_path / "a.txt", "x")
    finally:
        os.umask(umask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o644


def test_a_failing_writer_leaves_the_old_file_and_no_temp(tmp_path):
    path = tmp_path / "a.txt"
    path.write_text("old")

    def write(tmp):
        tmp.write_text("half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        atomic_write(path, write, fsync=True)
    assert path.read_text() == "old"
    assert _names(tmp_path) == ["a.txt"]


def test_an_unencodable_json_object_leaves_the_old_file_and_no_temp(tmp_path):
    path = tmp_path / "a.json"
    path.write_text("{}")
    with pytest.raises(TypeError):
        atomic_write_json(path, {"bad": object()})
    assert path.read_text() == "{}" and _names(tmp_path) == ["a.json"]


def test_atomic_folder_makes_a_new_folder(tmp_path):
    target = tmp_path / "ckpt"
    with atomic_folder(target) as tmp:
        assert tmp.is_dir() and tmp.parent == tmp_path and tmp.name.startswith(TEMP_PREFIX)
        assert not target.exists()
        (tmp / "w.txt").write_text("new")
    assert (target / "w.txt").read_text() == "new"
    assert _names(tmp_path) == ["ckpt"]


def test_atomic_folder_replaces_an_old_folder_whole(tmp_path):
    target = tmp_path / "ckpt"
    target.mkdir()
    (target / "stale.txt").write_text("old")
    with atomic_folder(target) as tmp:
        (tmp / "w.txt").write_text("new")
        assert (target / "stale.txt").read_text() == "old"  # untouched until the block succeeds
    assert _names(target) == ["w.txt"]
    assert _names(tmp_path) == ["ckpt"]


def test_a_failing_block_leaves_the_old_folder_and_no_temp(tmp_path):
    target = tmp_path / "ckpt"
    target.mkdir()
    (target / "w.txt").write_text("old")
    with pytest.raises(RuntimeError, match="boom"), atomic_folder(target) as tmp:
        (tmp / "w.txt").write_text("half")
        raise RuntimeError("boom")
    assert (target / "w.txt").read_text() == "old"
    assert _names(tmp_path) == ["ckpt"]


def test_a_failing_block_without_an_old_folder_leaves_nothing(tmp_path):
    with pytest.raises(RuntimeError), atomic_folder(tmp_path / "ckpt"):
        raise RuntimeError
    assert _names(tmp_path) == []


def test_swap_puts_the_old_folder_back_when_the_new_one_cannot_be_moved(tmp_path):
    target = tmp_path / "ckpt"
    target.mkdir()
    (target / "w.txt").write_text("old")
    with pytest.raises(FileNotFoundError):
        swap_folder_into_place(tmp_path / "missing", target)
    assert (target / "w.txt").read_text() == "old"
    assert _names(tmp_path) == ["ckpt"]


def test_swap_moves_a_named_temp_folder_into_place(tmp_path):
    tmp = tmp_path / ".tmp-step-1"
    tmp.mkdir()
    (tmp / "a").write_text("1")
    target = tmp_path / "step-1"
    target.mkdir()
    assert swap_folder_into_place(tmp, target) == target
    assert _names(target) == ["a"] and _names(tmp_path) == ["step-1"]


def test_remove_temp_files_sweeps_leftovers_only(tmp_path):
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / f"{TEMP_PREFIX}x-1234.parquet").write_text("")
    (tmp_path / f"{TEMP_PREFIX}y-5678.json").write_text("")
    (tmp_path / "keep.json").write_text("")
    assert remove_temp_files(tmp_path) == 2
    assert _names(tmp_path) == ["keep.json", "sub"] and _names(tmp_path / "sub") == []
