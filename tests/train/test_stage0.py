"""Stage 0, the visual pre-stage for random backbones: its labels, what it trains, and the backbone it hands on."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from safetensors import safe_open
from transformers import InternVLForConditionalGeneration

from collabvla import CollabVLA
from collabvla.data.demos import Context
from collabvla.data.mixture import DataConfig, stage_dataset
from collabvla.data.scene_labels import COLOUR_CLASSES, box_text, stage0_recipes, visible_boxes
from collabvla.model.heads import LOCALISATION_CLASSES, LocalisationHead
from tests.data.scenes import scene_config, shared_scene_dataset


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return shared_scene_dataset(tmp_path_factory)


@pytest.fixture(scope="module")
def stage0(root):
    return stage_dataset(scene_config(), [root], 0, seed=0)


def test_labels_come_from_simulator_state_never_from_the_script_answers(stage0):
    assert len(stage0) == sum(d.length for d in stage0.demos if d.objects)
    assert set(stage0.source_counts) <= {"grounding", "scene_qa", "caption"}
    assert stage0.source_counts.get("grounding", 0) > 0
    assert any(a for d in stage0.demos for a in d.answers), "the drawn ambiguous episodes carry answers"
    # the same recipes when the human's questions, answers and the script's ambiguity are wiped out
    blind = [
        dataclasses.replace(d, questions=[""] * d.length, answers=[""] * d.length,
                            script={**d.script, "ambiguity": None, "facts": {}})
        for d in stage0.demos
    ]
    ctx = Context(blind, stage0.chunk_size, stage0.image_size, DataConfig(), scene_config().execute_steps, seed=0)
    again = stage0_recipes(ctx, np.random.default_rng([0, 0, 0]))
    assert [(r.goal_text, r.reflection) for r in again] == [(r.goal_text, r.reflection) for r in stage0.recipes]
    for r in stage0.recipes:
        demo = stage0.demos[r.demo]
        assert r.ask == 0 and r.human_tip is None and not r.goal_images
        if r.info["kind"] == "where":
            name = next(o["name"] for o in demo.objects if o["name"] in r.goal_text)
            assert r.reflection == box_text(visible_boxes(demo, r.t)[name], demo.frames.shape[1])
    sample = stage0[0]
    demo = stage0.demos[stage0.recipes[0].demo]
    objects = np.asarray(sample.objects)
    assert objects.shape == (len(visible_boxes(demo, stage0.recipes[0].t)), 5)
    colours = sorted(COLOUR_CLASSES.index(o["colour"]) for o in demo.objects)
    assert sorted(objects[:, 4].astype(int).tolist()) == colours
    assert np.all(sample.proprio == 0) and sample.past_image is None and not sample.imitate


def test_the_dense_targets_put_each_centre_in_its_patch():
    # one object centred at (0.30, 0.70) of the image on a 4x4 grid: cell (row 2, col 1), offset (0.2, 0.8)
    objects = torch.tensor([[[0.30, 0.70, 0.1, 0.2, 3.0], [0.0, 0.0, 0.0, 0.0, 0.0]]])
    mask = torch.tensor([[True, False]])
    t = LocalisationHead.targets(objects, mask, grid=4)
    assert t["centre"].sum() == 1 and bool(t["centre"][0, 2 * 4 + 1])
    assert torch.allclose(t["offset"][0, 9], torch.tensor([0.2, 0.8]), atol=1e-5)
    assert torch.allclose(t["size"][0, 9], torch.tensor([0.1, 0.2])) and int(t["classes"][0, 9]) == 3


def test_stage0_trains_the_whole_backbone_and_the_head_and_nothing_of_the_policy():
    torch.manual_seed(0)
    model = CollabVLA(scene_config())
    model.set_stage(0)
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    assert model.base_parameter_names() <= trainable
    assert any(n.startswith("localisation_head.") for n in trainable)
    for frozen in ("action_expert.", "ask_head.", "proprio_encoder.", "act_queries."):
        assert not any(n.startswith(frozen) for n in trainable), frozen
    assert not any(".experts." in n or ".expert_gate." in n for n in trainable)
    model.set_stage(1)
    assert not any(p.requires_grad for p in model.localisation_head.parameters())
    assert model.localisation_head.num_classes == LOCALISATION_CLASSES


def test_stage0_loss_falls_on_a_fixed_batch(stage0):
    torch.manual_seed(0)
    model = CollabVLA(scene_config())
    model.set_stage(0)
    batch = model.processor.collate([stage0[i] for i in range(0, 64, 8)])
    assert batch["objects"].shape[-1] == 5 and batch["objects_mask"].any()
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=2e-3)
    first = None
    for _ in range(25):
        out = model(batch)
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
        first = first if first is not None else {k: float(v.detach()) for k, v in out.items()}
    assert set(out) == {"loss", "lang", "loc"}
    assert float(out["loc"]) < 0.7 * first["loc"] and float(out["lang"]) < 0.7 * first["lang"]


def test_stage0_writes_a_native_backbone_that_stage1_loads_and_keeps_frozen(root, tmp_path):
    cli = [sys.executable, "-m", "collabvla.cli", "train"]
    small = ["--batch-size", "4", "--quiet", "--preset", "tiny"]
    out0 = tmp_path / "s0"
    proc = subprocess.run(cli + ["--stage", "0", "--data", str(root), "--out", str(out0), "--steps", "3", *small],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    folder = out0 / "backbone"
    native = InternVLForConditionalGeneration.from_pretrained(folder, local_files_only=True)
    with safe_open(str(folder / "model.safetensors"), "pt") as f:  # W0 alone, in InternVL's own names
        saved = set(f.keys())
    assert not any(".experts." in k or ".expert_gate." in k for k in saved)
    assert len(saved) == len(native.state_dict())
    report = json.loads((out0 / "localisation.json").read_text())
    assert report["objects"] > 0 and 0.0 <= report["recall"] <= 1.0
    out1 = tmp_path / "s1"
    proc = subprocess.run(cli + ["--stage", "1", "--data", str(root), "--out", str(out1), "--steps", "2",
                                 "--backbone", str(folder), *small],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    # an interrupted stage-1 run resumes on the same flags, --backbone included (its config names the backbone)
    proc = subprocess.run(cli + ["--stage", "1", "--data", str(root), "--out", str(out1), "--steps", "3",
                                 "--backbone", str(folder), "--resume", *small],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "resumed from" in proc.stdout
    assert [json.loads(r)["step"] for r in (out1 / "metrics.jsonl").read_text().splitlines()] == [1, 2, 3]
    model = CollabVLA.from_pretrained(out1 / "model")
    assert model.config.backbone.pretrained_path == str(folder.resolve())
    assert not model.config.backbone.train_vision and not model.config.backbone.train_embeddings
    ours = model.backbone.state_dict()
    for name, tensor in native.state_dict().items():  # W0 stayed exactly what stage 0 exported
        assert torch.equal(ours[name], tensor), name
    base = model.base_parameter_names()
    assert not any(p.requires_grad for n, p in model.named_parameters() if n in base)


def test_backbone_flag_is_refused_where_it_does_not_apply(root, tmp_path, capsys):
    from collabvla.cli import main

    cli = ["train", "--data", str(root), "--out", str(tmp_path / "x"), "--steps", "1", "--quiet"]
    assert main(cli + ["--stage", "0", "--backbone", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "--backbone" in err and err.count("\n") == 1
    assert main(cli + ["--stage", "1", "--backbone", str(tmp_path / "none")]) == 2
    assert "no config.json" in capsys.readouterr().err
