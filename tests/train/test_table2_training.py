"""What ``collabvla table2`` trains, on small data: No-MG, No-FiLM and No-MoE train both stages with the
benchmark's stage-1 recipe; No-Ref's stage 2 starts from CollabVLA's stage-1 weights copied with ``no_ref`` on
(``quickstart.ablation_copy``); No-Tuning's copy is final (no stage 2); an ablation that changes parameters
cannot be copied."""

from __future__ import annotations

import pytest

from collabvla import CollabVLA
from collabvla.benchmark import STAGE1_SETTINGS
from collabvla.cli import main
from collabvla.quickstart import ablation_copy


def test_no_ref_trains_stage_2_from_a_copy_of_the_stage_1_weights(capsys, tmp_path, scene_data, config_file):
    common = ["--data", str(scene_data), "--batch-size", "4", "--quiet", "--warmup-steps", "1"]
    s1 = tmp_path / "s1"
    assert main(["train", "--stage", "1", "--out", str(s1), "--config", str(config_file), "--steps", "1", *common]) == 0
    copy = ablation_copy(s1 / "model", tmp_path / "no_ref_stage1", "no_ref")
    model = CollabVLA.from_pretrained(copy)
    assert (model.stage, model.config.ablation, model.config.reflection_data, model.config.use_ask) == (
        1, "no_ref", False, False)
    original = CollabVLA.from_pretrained(s1 / "model")
    assert all((a == b).all() for a, b in zip(model.state_dict().values(), original.state_dict().values(),
                                              strict=True))  # the same weights
    s2 = tmp_path / "s2"
    assert main(["train", "--stage", "2", "--out", str(s2), "--init", str(copy), "--steps", "1", *common]) == 0
    assert CollabVLA.from_pretrained(s2 / "model").config.ablation == "no_ref"

    final = ablation_copy(s1 / "model", tmp_path / "no_tuning", "no_tuning")
    assert CollabVLA.from_pretrained(final).config.ablation == "no_tuning"
    assert main(["train", "--stage", "2", "--out", str(tmp_path / "s2b"), "--init", str(final), "--steps", "1",
                 *common]) == 2
    assert "has no stage 2" in capsys.readouterr().err
    with pytest.raises(ValueError, match="no_film"):
        ablation_copy(s1 / "model", tmp_path / "no_film", "no_film")


@pytest.mark.parametrize("ablation", ["no_mg", "no_film", "no_moe"])
def test_the_stage_1_recipe_takes_each_trained_ablation(tmp_path, scene_data, ablation):
    recipe = [a for s in (*STAGE1_SETTINGS, "train.action_warmup_steps=1") for a in ("--set", s)]
    common = ["--data", str(scene_data), "--batch-size", "2", "--quiet"]
    assert main(["train", "--stage", "1", "--preset", "tiny", *recipe, "--ablation", ablation, *common,
                 "--out", str(tmp_path / "s1"), "--steps", "2"]) == 0
    assert main(["train", "--stage", "2", "--init", str(tmp_path / "s1" / "model"), *common,
                 "--out", str(tmp_path / "s2"), "--steps", "1"]) == 0
    model = CollabVLA.from_pretrained(tmp_path / "s2" / "model")
    assert model.config.ablation == ablation and model.config.action_expert.goal_reader
