"""`collabvla data inspect DIR`: counts per source, a PNG contact sheet, one-line errors with exit code 2."""

from __future__ import annotations

import numpy as np
from PIL import Image

from collabvla.cli import main
from tests.data.scenes import shared_scene_dataset


def test_inspect_prints_counts_and_writes_a_contact_sheet(tmp_path_factory, tmp_path, capsys):
    root = shared_scene_dataset(tmp_path_factory)
    sheet = tmp_path / "sheet.png"
    assert main(["data", "inspect", str(root), "--preset", "tiny", "--samples", "6", "--out", str(sheet)]) == 0
    out = capsys.readouterr().out
    for source in (
        "text_goal",
        "goal_image",
        "interleaved",
        "manipulation",
        "scene_qa",
        "context_reflection/real_ask",
        "context_reflection/shuffled",
    ):
        assert source in out
    assert "stage 1 (train)" in out and "stage 2 (train)" in out and "held-out ContextReflection" in out
    image = np.asarray(Image.open(sheet))
    assert image.shape[0] == 6 * 96 and image.shape[2] == 3 and image.std() > 10


def test_inspect_one_stage_with_an_ablation(tmp_path_factory, tmp_path, capsys):
    root = shared_scene_dataset(tmp_path_factory)
    code = main(["data", "inspect", str(root), "--stage", "1", "--ablation", "no_mg", "--out", str(tmp_path / "s.png")])
    assert code == 0
    out = capsys.readouterr().out
    assert "text_goal" in out and "goal_image" not in out and "stage 2" not in out


def test_bad_dataset_is_one_line_and_exit_2(tmp_path, capsys):
    assert main(["data", "inspect", str(tmp_path / "nowhere"), "--out", str(tmp_path / "s.png")]) == 2
    err = capsys.readouterr().err.strip()
    assert "nowhere" in err and "does not exist" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "s.png").exists()


def test_usage_errors_exit_2(tmp_path, capsys):
    for argv in (
        ["data"],
        ["data", "inspect"],
        ["data", "inspect", str(tmp_path), "--samples", "0"],
        ["data", "inspect", str(tmp_path), "--ablation", "no_such"],
    ):
        try:
            code = main(argv)
        except SystemExit as exc:
            code = exc.code
        assert code == 2, argv
        assert len(capsys.readouterr().err.strip().splitlines()) == 1
