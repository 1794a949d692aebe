"""``RunConfig``: dotted ``--set`` overrides, the JSON round trip, ``--from-run`` reproducing a run, ablation labels."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from collabvla.cli import main
from collabvla.config import ABLATIONS, CollabVLAConfig
from collabvla.data.data_config import DataConfig
from collabvla.errors import ConfigError
from collabvla.train.run_config import RUN_CONFIG_FILE, RunConfig, read_run_config
from collabvla.train.trainer import TrainConfig
from tests.train.helpers import small_config


def _run_config(**train) -> RunConfig:
    return RunConfig(model=small_config(), train=TrainConfig(**{"stage": 1, "steps": 3, **train}))


def _error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


# ---------------------------------------------------------------------------------------------- --set
def test_dotted_overrides_set_nested_fields_with_their_types():
    run = _run_config().with_overrides(
        [
            "model.backbone.pretrained_path=/x",
            "model.lora.rank=8",
            "model.loss.keep_act=0.5",
            "model.backbone.image_mean=0.5,0.5,0.5",
            "train.lr=1e-3",
            "train.max_grad_norm=none",
            "train.progress=false",
            "data.goal_ratios=text_goal:1,goal_image:0",
            "data.llava_files=a.jsonl,b.jsonl",
            "data.dialogue_logs=runs/console",
            'data_dirs=["/d1", "/d2"]',
            "split=heldout",
            "init=null",
        ]
    )
    assert run.model.backbone.pretrained_path == "/x"
    assert run.model.lora.rank == 8 and isinstance(run.model.lora.rank, int)
    assert run.model.loss.keep_act == 0.5 and run.model.backbone.image_mean == (0.5, 0.5, 0.5)
    assert run.train.lr == 1e-3 and run.train.max_grad_norm is None and run.train.progress is False
    assert run.data.goal_ratios == (("text_goal", 1.0), ("goal_image", 0.0))
    assert run.data.llava_files == ("a.jsonl", "b.jsonl")
    assert run.data.dialogue_logs == ("runs/console",)
    assert run.data_dirs == ("/d1", "/d2") and run.split == "heldout" and run.init is None
    # overrides that are only valid together are applied together
    joint = _run_config().with_overrides(["train.steps=none", "train.minutes=2", "train.scheduler=constant"])
    assert (joint.train.steps, joint.train.minutes) == (None, 2.0)


@pytest.mark.parametrize(
    ("item", "message"),
    [
        ("train.lrr=1", "--set train.lrr: unknown key 'lrr'"),
        ("backbone.pretrained_path=/x", "model settings are under model.: model.backbone.pretrained_path"),
        ("model.backbone=/x", "--set model.backbone: a group of settings"),
        ("train.lr.x=1", "--set train.lr.x: 'lr' is a single value"),
        ("train.lr=abc", "--set train.lr: expected a finite number, got 'abc'"),
        ("train.steps=1.5", "--set train.steps: expected an integer or none, got '1.5'"),
        ("train.progress=maybe", "--set train.progress: expected true or false"),
        ("model.lora.experts=triple", "--set model.lora.experts: expected one of ['dual', 'shared']"),
        ("data.goal_ratios=text_goal", "--set data.goal_ratios: expected 2 items"),
        ("train.lr=-1", "--set train.lr: lr: expected a positive number"),
        ("data.ask_fraction=2", "--set data.ask_fraction: data: DataConfig.ask_fraction"),
        ("model.image_size=60", "--set model.image_size: config.image_size=60"),
        ("split=val", "--set split: split: expected one of"),
        ("train.lr", "expected PATH=VALUE"),
    ],
)
def test_unknown_paths_and_bad_values_name_the_path(item, message):
    with pytest.raises(ConfigError) as exc:
        _run_config().with_overrides([item])
    assert message in str(exc.value)


def test_the_cli_refuses_a_bad_set_in_one_line_with_exit_2(capsys, tmp_path, scene_data):
    base = ["train", "--stage", "1", "--data", str(scene_data), "--out", str(tmp_path / "o"), "--steps", "1"]
    assert main([*base, "--set", "train.lrr=1"]) == 2
    assert "--set train.lrr: unknown key 'lrr'" in _error_line(capsys)
    assert main([*base, "--set", "data.ask_fraction=x"]) == 2
    assert "--set data.ask_fraction: expected a finite number" in _error_line(capsys)
    assert main([*base, "--set", "model.use_ask=false"]) == 2  # a switch without its ablation label
    assert "--set model.use_ask: config.ablation='none' does not match" in _error_line(capsys)
    assert not (tmp_path / "o").exists()


def test_flags_fill_the_train_config_with_the_same_defaults():
    from collabvla.cli import ArgumentParser
    from collabvla.train import cli

    parser = ArgumentParser(prog="collabvla train")
    cli.add_arguments(parser)
    args = parser.parse_args(["--stage", "1", "--data", "d", "--out", "o", "--steps", "5"])
    assert cli._train_config(args) == TrainConfig(stage=1, steps=5)
    args = parser.parse_args(["--stage", "1", "--data", "d", "--out", "o", "--minutes", "2", "--quiet"])
    assert cli._train_config(args) == TrainConfig(stage=1, minutes=2.0, scheduler="constant_with_warmup",
                                                  progress=False)


def test_from_run_flags_change_only_what_they_give_and_are_checked_with_the_set_overrides():
    from collabvla.cli import ArgumentParser
    from collabvla.train import cli

    parser = ArgumentParser(prog="collabvla train")
    cli.add_arguments(parser)
    saved = TrainConfig(stage=1, steps=7800, lr=1e-3, seed=3, action_warmup_steps=3120)  # --from-run's
    base = RunConfig(model=small_config(), train=saved, data=DataConfig(action_frames=8), data_dirs=("/d",))

    def train_of(*argv: str) -> TrainConfig:
        return cli._run_fields(parser.parse_args(["--out", "o", *argv]), base).train

    assert train_of("--lr", "2e-3") == dataclasses.replace(saved, lr=2e-3)
    # a shorter run continued without the warm-up: valid only together (3120 warm-up steps of 1500 is not)
    assert train_of("--steps", "1500", "--set", "train.action_warmup_steps=0") == dataclasses.replace(
        saved, steps=1500, action_warmup_steps=0)
    assert train_of("--lr", "2e-3", "--set", "train.lr=3e-3").lr == 3e-3  # --set wins over a flag
    with pytest.raises(ConfigError, match="action_warmup_steps"):
        train_of("--steps", "1500")


# ---------------------------------------------------------------------------------------------- JSON
def test_the_run_config_round_trips_through_json_exactly():
    run = RunConfig(
        model=CollabVLAConfig.preset("internvl2_5_4b").with_ablation("no_moe"),
        train=TrainConfig(stage=2, minutes=1.5, scheduler="constant", max_grad_norm=None, threads=None, lr=1.1e-4),
        data=DataConfig(goal_ratios=(("text_goal", 1.0),), llava_files=("/a.jsonl",), camera="front"),
        data_dirs=("/data/a", "/data/b"),
        init="/runs/s1/model",
    )
    again = RunConfig.from_json(run.to_json())
    assert again == run and again.to_json() == run.to_json()
    data = run.to_dict()
    data["train"]["bogus"] = 1
    with pytest.raises(ConfigError, match="train"):
        RunConfig.from_dict(data)


def test_an_old_run_folder_with_train_config_json_still_reads(tmp_path, capsys):
    legacy = {"train": TrainConfig(stage=1, steps=2).to_dict(), "world_size": 1, "model": small_config().to_dict()}
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "train_config.json").write_text(json.dumps(legacy))
    run = read_run_config(tmp_path / "old")
    assert run == RunConfig(model=small_config(), train=TrainConfig(stage=1, steps=2))
    assert main(["train", "--from-run", str(tmp_path / "old"), "--out", str(tmp_path / "o")]) == 2
    assert "--data: give the dataset folder(s)" in _error_line(capsys)
    assert main(["train", "--from-run", str(tmp_path / "nothing"), "--out", str(tmp_path / "o")]) == 2
    assert "no such run folder" in _error_line(capsys)


# ---------------------------------------------------------------------------------------------- --from-run
def _losses(run_dir) -> list[dict[str, float]]:
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return [{k: r[k] for k in ("loss", "lang", "diff")} for r in rows]


def test_a_run_recreated_from_its_folder_reproduces_its_losses(tmp_path, scene_data, config_file):
    first = tmp_path / "first"
    argv = ["train", "--stage", "1", "--data", str(scene_data), "--out", str(first), "--config", str(config_file)]
    argv += ["--steps", "3", "--batch-size", "4", "--warmup-steps", "1", "--save-every", "2", "--quiet"]
    argv += ["--set", "train.lr=2e-3", "--set", "data.goal_ratios=text_goal:1,goal_image:1"]
    assert main(argv) == 0
    saved = read_run_config(first)
    assert saved.train.lr == 2e-3 and saved.data.goal_ratios == (("text_goal", 1.0), ("goal_image", 1.0))
    assert saved.data_dirs == (str(scene_data.resolve()),) and saved.model.action_dim == 4
    for step in ("step-000002", "step-000003"):  # every checkpoint carries it, covered by its manifest
        ckpt = first / "checkpoints" / step
        assert read_run_config(ckpt) == saved
        assert RUN_CONFIG_FILE in json.loads((ckpt / "manifest.json").read_text())["files"]

    again = tmp_path / "again"
    assert main(["train", "--from-run", str(first), "--out", str(again)]) == 0
    assert read_run_config(again) == saved
    a, b = _losses(first), _losses(again)
    assert len(a) == len(b) == 3
    for row_a, row_b in zip(a, b, strict=True):
        assert np.allclose(list(row_a.values()), list(row_b.values()), rtol=0, atol=1e-6), (row_a, row_b)

    # from a checkpoint folder, with a further override on top
    short = tmp_path / "short"
    ckpt = first / "checkpoints" / "step-000003"
    assert main(["train", "--from-run", str(ckpt), "--out", str(short), "--set", "train.steps=1"]) == 0
    assert read_run_config(short) == dataclasses.replace(saved, train=dataclasses.replace(saved.train, steps=1))
    assert np.allclose(list(_losses(short)[0].values()), list(a[0].values()), rtol=0, atol=1e-6)


# ---------------------------------------------------------------------------------------------- ablation labels
def test_an_ablation_label_that_does_not_match_its_switches_is_refused():
    base = CollabVLAConfig.preset("tiny")
    with pytest.raises(ConfigError, match="with_ablation"):
        CollabVLAConfig(ablation="no_ask")  # the label alone: use_ask stays True
    with pytest.raises(ConfigError, match="off: use_ask\\)"):
        dataclasses.replace(base, use_ask=False)  # the switch alone, labelled "none"
    with pytest.raises(ConfigError, match="does not match"):
        dataclasses.replace(base.with_ablation("no_film"), use_ask=False)  # two switches off
    data = base.to_dict()
    data["ablation"] = "no_mg"
    with pytest.raises(ConfigError, match="does not match"):
        CollabVLAConfig.from_dict(data)


def test_chained_different_ablations_are_refused():
    base = CollabVLAConfig.preset("tiny")
    with pytest.raises(ConfigError, match="already carries the 'no_ask' ablation"):
        base.with_ablation("no_ask").with_ablation("no_film")


@pytest.mark.parametrize("ablation", ABLATIONS)
def test_consistent_ablations_pass_and_load(ablation):
    base = CollabVLAConfig.preset("tiny")
    config = base.with_ablation(ablation)
    assert config.with_ablation(ablation) == config  # re-applying the same one
    assert config.with_ablation("none") == base  # "none" turns every switch back on
    assert CollabVLAConfig.from_json(config.to_json()) == config  # what save_pretrained writes still loads
    assert config.ablation_from_switches() == ablation


def test_which_ablations_ask_follows_table_2():
    """Table 2's note: No-Tuning, No-MoE and No-Ref have asking disabled (Dream blank), No-Ask never asks; the
    paper's model, No-FiLM and No-MG ask. Each ablation flips its own switch and, where it stops asking, use_ask."""
    base = CollabVLAConfig.preset("tiny")
    asks = {a: base.with_ablation(a).use_ask for a in ABLATIONS}
    assert asks == {"none": True, "no_film": True, "no_mg": True,
                    "no_tuning": False, "no_moe": False, "no_ref": False, "no_ask": False}
    assert set(base.with_ablation("no_ref").switches_off()) == {"reflection_data", "use_ask"}
    assert base.with_ablation("no_ask").switches_off() == ("use_ask",)
    half = base.to_dict() | {"reflection_data": False}  # No-Ref's data switch alone, still asking: no ablation
    for label in ("none", "no_ref"):
        with pytest.raises(ConfigError, match="off: reflection_data\\)"):
            CollabVLAConfig.from_dict(half | {"ablation": label})


# ---------------------------------------------------------------------------------------------- --init's units
def test_outside_range_names_the_dimensions_new_data_takes_out_of_the_models_range():
    from collabvla.data.demos import outside_range
    from collabvla.data.norm_stats import NormStats

    def stats(lo, hi):
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        return NormStats(min=lo, max=hi, mean=(lo + hi) / 2, std=hi - lo, count=10)

    model = {"action": stats([-1, -1], [1, 1]), "proprio": stats([0, 0], [1, 1])}
    assert outside_range(model, {"action": stats([-1, -1], [1, 1]), "proprio": stats([-0.2, 0.1], [1.2, 0.9])}) == []
    problems = outside_range(model, {"action": stats([-1, -1.6], [1, 1]), "proprio": stats([0, 0], [1.3, 1])})
    assert [p.split(":")[0] for p in problems] == ["action[1]", "proprio[0]"]


def test_a_run_continued_from_init_reads_new_data_in_the_checkpoints_units(tmp_path, scene_data, config_file):
    first = tmp_path / "first"
    argv = ["train", "--stage", "1", "--data", str(scene_data), "--config", str(config_file), "--steps", "1",
            "--batch-size", "2", "--quiet"]
    assert main([*argv, "--out", str(first)]) == 0
    meta_file = first / "model" / "meta.json"
    meta = json.loads(meta_file.read_text())
    widened = json.loads(json.dumps(meta["norm_stats"]))
    proprio = widened["proprio"]
    proprio["max"] = [hi + 0.1 * (hi - lo) for lo, hi in zip(proprio["min"], proprio["max"], strict=True)]
    meta_file.write_text(json.dumps({**meta, "norm_stats": widened}))  # a checkpoint trained on a wider range
    cont = ["train", "--from-run", str(first), "--init", str(first / "model"), "--steps", "1"]
    assert main([*cont, "--out", str(tmp_path / "cont")]) == 0  # this data lies inside it: its units are kept
    saved = json.loads((tmp_path / "cont" / "model" / "meta.json").read_text())["norm_stats"]
    assert saved["proprio"]["max"] == widened["proprio"]["max"]

    narrowed = json.loads(json.dumps(meta["norm_stats"]))
    proprio = narrowed["proprio"]
    proprio["max"] = [lo + 0.5 * (hi - lo) for lo, hi in zip(proprio["min"], proprio["max"], strict=True)]
    meta_file.write_text(json.dumps({**meta, "norm_stats": narrowed}))  # this data leaves its range
    assert main([*cont, "--out", str(tmp_path / "refused")]) == 2
