"""The training loop: learning, exact resume, gradient accumulation, logs, and clear errors."""

from __future__ import annotations

import json
import shutil

import pytest
import torch
from safetensors.torch import load_file

from collabvla import CollabVLA
from collabvla.errors import CheckpointError, ConfigError
from collabvla.train.checkpoint import latest_checkpoint, list_checkpoints, step_dir, verify_checkpoint
from collabvla.train.stages import fresh_model, prepare_model
from collabvla.train.trainer import TrainConfig, resolve_mixed_precision, train
from tests.train.helpers import make_dataset, small_config


def _cfg(stage=1, **kw) -> TrainConfig:
    base = dict(stage=stage, steps=6, batch_size=4, lr=1e-3, warmup_steps=2, progress=False, plot=False)
    return TrainConfig(**{**base, **kw})


def _rows(run_dir) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def _weights(model) -> dict[str, torch.Tensor]:
    return {n: p.detach().clone() for n, p in model.named_parameters()}


def test_stage1_loss_decreases_over_30_steps(tmp_path):
    config = small_config()
    dataset = make_dataset(config, 8)
    model = fresh_model(config, 1, norm_stats=dataset.norm_stats)
    result = train(model, dataset, _cfg(steps=30, lr=5e-3, warmup_steps=3, plot=True), tmp_path)
    rows = _rows(tmp_path)
    assert [r["step"] for r in rows] == list(range(1, 31))
    # Measured here (means of the first and last 5 steps): loss 6.09 -> 5.20, lang 5.65 -> 4.95 (only the Control
    # LoRA learns it), diff 0.44 -> 0.25 (4 noise draws per chunk; 8 random-action samples to memorise).
    for key, factor in (("loss", 0.9), ("lang", 0.92), ("diff", 0.7)):
        first = sum(r[key] for r in rows[:5]) / 5
        last = sum(r[key] for r in rows[-5:]) / 5
        assert last < factor * first, (key, first, last)
    assert all(r["frames"] == 0.0 and r["keypoints"] == 0.0 for r in rows)  # no extra action frames in this dataset
    header = (tmp_path / "metrics.csv").read_text().splitlines()[0]
    assert header.startswith("step,epoch,samples,loss,lang,diff,frames,keypoints,wrist_keypoints,lr")
    assert (tmp_path / "loss_curve.png").read_bytes()[:4] == b"\x89PNG"
    loaded = CollabVLA.from_pretrained(result.model_dir, expect_config=config)
    assert loaded.norm_stats == dataset.norm_stats and loaded.stage == 1
    for name, tensor in loaded.state_dict().items():
        assert torch.equal(tensor, model.state_dict()[name]), name


@pytest.mark.parametrize("stage", [1, 2])
def test_resume_equals_uninterrupted(tmp_path, stage):
    config = small_config()
    dataset = make_dataset(config, 12)  # 3 batches an epoch: the resume point is mid-epoch
    init = None
    if stage == 2:
        init = tmp_path / "s1"
        fresh_model(config, 1, norm_stats=dataset.norm_stats).save_pretrained(init)
    run = tmp_path / "full"
    model = prepare_model(config, stage, init=init, norm_stats=dataset.norm_stats)
    train(model, dataset, _cfg(stage, steps=8, save_every=4, keep_checkpoints=0), run)
    full_rows, full_weights = _rows(run), _weights(model)

    # The same run, interrupted after step 5: checkpoint 4 survives, rows 5.. were written after it.
    cut = tmp_path / "cut"
    shutil.copytree(run, cut)
    shutil.rmtree(cut / "checkpoints" / "step-000008")
    shutil.rmtree(cut / "model")
    (cut / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in full_rows[:5]) + '{"step": 6, "lo')
    resumed = fresh_model(config, stage, norm_stats=dataset.norm_stats, seed=123)  # weights come from the ckpt
    result = train(resumed, dataset, _cfg(stage, steps=8, save_every=4, keep_checkpoints=0), cut, resume=True)
    assert result.state.step == 8 and result.state.micro_batches == 8
    rows = _rows(cut)
    keys = ("loss", *(("lang", "diff") if stage == 1 else ("ref", "ask", "keep")), "lr", "samples", "epoch")
    assert [r["step"] for r in rows] == list(range(1, 9))
    for a, b in zip(rows, full_rows, strict=True):
        for k in keys:
            assert a[k] == pytest.approx(b[k], rel=1e-6, abs=1e-7), (a["step"], k)
    for name, tensor in _weights(resumed).items():
        torch.testing.assert_close(tensor, full_weights[name], rtol=1e-6, atol=1e-7, msg=name)


def test_gradient_accumulation_equals_the_larger_batch(tmp_path):
    """Stage 2 (no diffusion noise): batch 4 x 2 accumulated micro-batches == batch 8."""
    config = small_config()
    dataset = make_dataset(config, 16, same_length=True)
    init = tmp_path / "s1"
    fresh_model(config, 1, norm_stats=dataset.norm_stats).save_pretrained(init)
    a = prepare_model(config, 2, init=init, norm_stats=dataset.norm_stats)
    train(a, dataset, _cfg(2, steps=3, batch_size=8), tmp_path / "a")
    b = prepare_model(config, 2, init=init, norm_stats=dataset.norm_stats)
    result = train(b, dataset, _cfg(2, steps=3, batch_size=4, grad_accum=2), tmp_path / "b")
    assert result.state.micro_batches == 6 and result.state.samples == 24
    wa, wb = _weights(a), _weights(b)
    for name in wa:
        torch.testing.assert_close(wb[name], wa[name], rtol=1e-4, atol=1e-6, msg=name)


def test_checkpoints_are_verified_and_a_truncated_one_is_refused(tmp_path):
    config = small_config()
    dataset = make_dataset(config, 8)
    model = fresh_model(config, 1, norm_stats=dataset.norm_stats)
    train(model, dataset, _cfg(steps=2, save_every=1, keep_checkpoints=2), tmp_path)
    assert [p.name for p in list_checkpoints(tmp_path)] == ["step-000001", "step-000002"]
    ckpt = latest_checkpoint(tmp_path)
    verify_checkpoint(ckpt)
    with pytest.raises(CheckpointError, match="already holds a training run"):
        train(fresh_model(config, 1), dataset, _cfg(steps=3), tmp_path)

    weights = ckpt / "model" / "model.safetensors"
    data = weights.read_bytes()
    weights.write_bytes(data[: len(data) // 2])
    untouched = fresh_model(config, 1, norm_stats=dataset.norm_stats, seed=5)
    before = _weights(untouched)
    with pytest.raises(CheckpointError, match="model.safetensors is truncated"):
        train(untouched, dataset, _cfg(steps=3), tmp_path, resume=True)
    assert all(torch.equal(p, before[n]) for n, p in _weights(untouched).items())  # never half-loaded
    with pytest.raises(CheckpointError, match="model.safetensors is truncated"):
        CollabVLA.from_pretrained(ckpt / "model")

    (ckpt / "manifest.json").unlink()
    with pytest.raises(CheckpointError, match="incomplete"):
        verify_checkpoint(ckpt)


def test_resume_refuses_another_run_shape_or_config(tmp_path):
    config = small_config()
    dataset = make_dataset(config, 8)
    train(fresh_model(config, 1, norm_stats=dataset.norm_stats), dataset, _cfg(steps=1), tmp_path)
    with pytest.raises(CheckpointError, match="batch_size=4, this run has batch_size=2"):
        train(fresh_model(config, 1), dataset, _cfg(steps=2, batch_size=2), tmp_path, resume=True)
    other = config.with_ablation("no_film")
    with pytest.raises(CheckpointError, match="another model config: .*use_film"):
        train(fresh_model(other, 1), dataset, _cfg(steps=2), tmp_path, resume=True)
    with pytest.raises(CheckpointError, match="no checkpoint under"):
        train(fresh_model(config, 1), dataset, _cfg(steps=2), tmp_path / "empty", resume=True)
    with pytest.raises(ConfigError, match="model is set to stage 1, the run trains stage 2"):
        train(fresh_model(config, 1), dataset, _cfg(2, steps=2), tmp_path / "x")
    with pytest.raises(ConfigError, match="fewer than one global batch"):
        train(fresh_model(config, 1), make_dataset(config, 3), _cfg(steps=2), tmp_path / "y")


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"steps": None}, "give at least one bound"),
        ({"steps": 0}, "steps: expected a positive int"),
        ({"batch_size": 0}, "batch_size: expected a positive int"),
        ({"lr": -1.0}, "lr: expected a positive number"),
        ({"mixed_precision": "fp8"}, "mixed_precision: expected one of"),
        ({"scheduler": "cosine", "steps": None, "minutes": 1.0}, "decays over --steps"),
        ({"stage": 3}, "stage: expected 0, 1 or 2"),
        ({"stage": 2, "action_warmup_steps": 2}, "a stage-1 option"),
        ({"action_warmup_steps": 6}, "leaves none of the 6 steps"),
    ],
)
def test_train_config_names_the_bad_field(changes, message):
    with pytest.raises(ConfigError, match=message):
        _cfg(**changes)


def test_mixed_precision_is_fp32_on_cpu_and_bf16_on_gpu():
    assert resolve_mixed_precision("auto", cuda=False) == "no"
    assert resolve_mixed_precision("bf16", cuda=False) == "bf16"
    with pytest.raises(ConfigError, match="fp16 needs a GPU"):
        resolve_mixed_precision("fp16", cuda=False)


def test_minutes_bound_stops_the_run(tmp_path):
    config = small_config()
    dataset = make_dataset(config, 8)
    model = fresh_model(config, 1, norm_stats=dataset.norm_stats)
    result = train(model, dataset, _cfg(steps=None, minutes=0.02, scheduler="constant"), tmp_path)
    assert result.state.step >= 1 and result.state.elapsed_s >= 1.2
    assert load_file(str(result.model_dir / "model.safetensors"))


def test_dataloader_workers_do_not_change_the_run(tmp_path):
    config = small_config()
    dataset = make_dataset(config, 8)
    a = fresh_model(config, 1, norm_stats=dataset.norm_stats)
    train(a, dataset, _cfg(steps=2), tmp_path / "a")
    b = fresh_model(config, 1, norm_stats=dataset.norm_stats)
    train(b, dataset, _cfg(steps=2, workers=2), tmp_path / "b")
    assert [r["loss"] for r in _rows(tmp_path / "a")] == [r["loss"] for r in _rows(tmp_path / "b")]


def test_action_warmup_trains_the_dit_alone_then_the_whole_model(tmp_path):
    """TrainConfig.action_warmup_steps: the first steps log only the frames loss and leave every weight outside
    the DiT as it was; the steps after it train the whole stage-1 recipe."""
    import numpy as np

    from tests.conftest import conv_config, random_action_frames

    config = conv_config(small_config())
    dataset = make_dataset(config, 8)
    rng = np.random.default_rng(0)
    for sample in dataset.samples:
        sample.action_frames = random_action_frames(rng, config, 2)
    model = fresh_model(config, 1, norm_stats=dataset.norm_stats)
    before = _weights(model)
    train(model, dataset, _cfg(steps=3, action_warmup_steps=2, save_every=1, keep_checkpoints=3), tmp_path)
    rows = _rows(tmp_path)
    assert [(r["lang"], r["diff"]) for r in rows[:2]] == [(0.0, 0.0)] * 2 and all(r["frames"] > 0 for r in rows)
    assert rows[2]["lang"] > 0 and rows[2]["diff"] > 0
    for step, whole in ((2, False), (3, True)):
        saved = load_file(str(step_dir(tmp_path, step) / "model" / "model.safetensors"))
        moved = {n for n, t in saved.items() if n in before and not torch.equal(t, before[n])}
        assert any(n.startswith("action_expert.") for n in moved)
        assert any(not n.startswith("action_expert.") for n in moved) == whole, (step, sorted(moved)[:5])
