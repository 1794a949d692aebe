"""FSDP2 on CPU (gloo, ``collabvla train --fsdp``): 2 sharded processes train what 1 process with the doubled
batch trains, in both stages; their checkpoints are ordinary one-process folders; a sharded run resumes exactly;
one process is refused."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from collabvla.errors import ConfigError
from collabvla.model.collabvla import CollabVLA
from collabvla.train.stages import fresh_model, prepare_model
from collabvla.train.trainer import train
from tests.train.helpers import make_dataset, small_config, small_train_config
from tests.train.test_multiprocess import ENV, SCRIPT, _assert_same_weights, _free_port, _rows


def _torchrun(out: Path, *args: str) -> None:
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port", str(_free_port())]
    cmd += [str(SCRIPT), str(out), "--fsdp", "--same-length", *args]
    proc = subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]


def _weights(run: Path, sub: str = "model") -> dict[str, torch.Tensor]:
    return load_file(str(run / sub / "model.safetensors"))


@pytest.mark.parametrize("stage", [1, 2])
def test_two_sharded_processes_equal_one_process_with_the_doubled_batch(tmp_path, stage):
    config = small_config()
    dataset = make_dataset(config, 16, same_length=True)
    init = tmp_path / "stage1"
    fresh_model(config, 1, norm_stats=dataset.norm_stats).save_pretrained(init)
    _torchrun(tmp_path / "fsdp", "--stage", str(stage), "--steps", "4", "--batch-size", "4", "--init", str(init))

    model = prepare_model(config, stage, init=init, norm_stats=dataset.norm_stats)
    frozen = {n: p.detach().clone() for n, p in model.named_parameters() if not p.requires_grad}
    train(model, dataset, small_train_config(stage, steps=4, batch_size=8), tmp_path / "single")

    ckpt = tmp_path / "fsdp" / "checkpoints" / "step-000004"
    state = json.loads((ckpt / "trainer_state.json").read_text())
    assert state["world_size"] == 2 and state["sharded"] is True and state["samples"] == 32
    keys = ("loss", "lang", "diff") if stage == 1 else ("loss", "ref", "ask", "keep")
    for a, b in zip(_rows(tmp_path / "fsdp"), _rows(tmp_path / "single"), strict=True):
        for key in (*keys, "samples", "lr"):
            assert abs(a[key] - b[key]) <= 1e-5 * max(1.0, abs(b[key])), (a["step"], key, a[key], b[key])
    sharded, single = _weights(tmp_path / "fsdp"), _weights(tmp_path / "single")
    _assert_same_weights(sharded, single, rtol=1e-4, atol=1e-6)  # the full tensors, gathered from both shards
    for name, before in frozen.items():  # what the stage freezes stayed frozen under FSDP too
        if name in sharded:
            torch.testing.assert_close(sharded[name], before, rtol=0, atol=0, msg=name)
    # the sharded run's folders are ordinary one-process checkpoints
    loaded = CollabVLA.from_pretrained(tmp_path / "fsdp" / "model")
    assert loaded.stage == stage
    torch.testing.assert_close(_weights(ckpt), sharded, rtol=0, atol=0)


def test_a_sharded_run_resumes_exactly(tmp_path):
    run = ("--stage", "1", "--batch-size", "4", "--save-every", "2")
    _torchrun(tmp_path / "whole", *run, "--steps", "4")
    _torchrun(tmp_path / "parts", *run, "--steps", "2")
    optimizer = torch.load(tmp_path / "parts" / "checkpoints" / "step-000002" / "optimizer.pt", weights_only=True)
    assert optimizer["state"] and all(isinstance(k, str) for k in optimizer["state"])  # keyed by parameter name
    _torchrun(tmp_path / "parts", *run, "--steps", "4", "--resume")
    whole, parts = _rows(tmp_path / "whole"), _rows(tmp_path / "parts")
    assert [r["step"] for r in parts] == [1, 2, 3, 4]
    for a, b in zip(whole, parts, strict=True):
        assert a["loss"] == pytest.approx(b["loss"], rel=1e-6, abs=1e-7), a["step"]
    _assert_same_weights(_weights(tmp_path / "whole"), _weights(tmp_path / "parts"), rtol=1e-5, atol=1e-7)


def test_fsdp_in_one_process_is_refused_with_the_launch_to_use(tmp_path):
    config = small_config()
    dataset = make_dataset(config, 4)
    model = fresh_model(config, 1, norm_stats=dataset.norm_stats)
    with pytest.raises(ConfigError, match="torchrun --nproc-per-node"):
        train(model, dataset, small_train_config(1, steps=1, fsdp=True), tmp_path / "run")
