"""Real processes: DDP under torchrun (gloo, CPU) equals one process with the doubled batch; a SIGKILLed run
resumes and its loss curve continues as if it had never been interrupted."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from collabvla.train.stages import fresh_model, prepare_model
from collabvla.train.trainer import train
from tests.train.helpers import make_dataset, small_config, small_train_config

SCRIPT = Path(__file__).with_name("run_small.py")
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rows(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def _assert_same_weights(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor], rtol: float, atol: float) -> None:
    assert a.keys() == b.keys()
    for name in a:
        # The key part of an attention's in_proj_bias has an analytically zero gradient (softmax ignores a
        # constant added to every key), so Adam turns float-rounding noise of ~1e-12 into steps of ~lr: those
        # biases match to 1e-4 only. Every other tensor is held to the tolerance given.
        tol = max(atol, 1e-4) if name.endswith("in_proj_bias") else atol
        torch.testing.assert_close(a[name], b[name], rtol=rtol, atol=tol, msg=name)


@pytest.mark.parametrize("stage", [1, 2])
def test_two_process_ddp_equals_one_process_with_the_doubled_batch(tmp_path, stage):
    """2 x batch 4 (DDP, gloo) equals 1 x batch 8 up to float error, in both stages (stage 1's diffusion noise
    is drawn per sample slot, so both runs draw the same noise)."""
    config = small_config()
    dataset = make_dataset(config, 16, same_length=True)  # equal token counts: the mean of means is the mean
    init = tmp_path / "stage1"
    fresh_model(config, 1, norm_stats=dataset.norm_stats).save_pretrained(init)
    keys = ("loss", "lang", "diff", "samples", "lr") if stage == 1 else ("loss", "ref", "ask", "keep", "samples", "lr")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port", str(_free_port())]
    cmd += [str(SCRIPT), str(tmp_path / "ddp"), "--stage", str(stage), "--steps", "4", "--batch-size", "4"]
    cmd += ["--same-length", "--init", str(init)]
    proc = subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]

    model = prepare_model(config, stage, init=init, norm_stats=dataset.norm_stats)
    train(model, dataset, small_train_config(stage, steps=4, batch_size=8), tmp_path / "single")

    state = json.loads((tmp_path / "ddp" / "checkpoints" / "step-000004" / "trainer_state.json").read_text())
    assert state["world_size"] == 2 and state["samples"] == 32
    assert (tmp_path / "ddp" / "checkpoints" / "step-000004" / "rng" / "rank-1.pt").is_file()
    ddp, single = _rows(tmp_path / "ddp"), _rows(tmp_path / "single")
    for a, b in zip(ddp, single, strict=True):
        for key in keys:
            assert abs(a[key] - b[key]) <= 1e-5 * max(1.0, abs(b[key])), (a["step"], key, a[key], b[key])
    _assert_same_weights(
        load_file(str(tmp_path / "ddp" / "model" / "model.safetensors")),
        load_file(str(tmp_path / "single" / "model" / "model.safetensors")),
        rtol=1e-4,
        atol=1e-6,
    )


def test_a_killed_run_resumes_as_if_uninterrupted(tmp_path):
    run = tmp_path / "killed"
    args = [sys.executable, str(SCRIPT), str(run), "--stage", "1", "--steps", "10", "--save-every", "2"]
    proc = subprocess.Popen([*args, "--step-delay", "0.3"], env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 240
        while not (run / "checkpoints" / "step-000004").is_dir():
            assert proc.poll() is None, proc.stderr.read().decode()[-3000:]
            assert time.monotonic() < deadline, "the run wrote no checkpoint in time"
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)  # mid-run: the model is between steps 4 and 10
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL
    killed_at = max(r["step"] for r in _rows(run))
    assert 4 <= killed_at < 10

    resumed = subprocess.run([*args, "--resume"], env=ENV, capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "resumed from" in resumed.stdout

    config = small_config()
    dataset = make_dataset(config, 16)
    model = fresh_model(config, 1, norm_stats=dataset.norm_stats)
    train(model, dataset, small_train_config(1, steps=10, save_every=2), tmp_path / "reference")
    rows, reference = _rows(run), _rows(tmp_path / "reference")
    assert [r["step"] for r in rows] == list(range(1, 11))
    for a, b in zip(rows, reference, strict=True):
        for key in ("loss", "lang", "diff", "lr", "samples", "epoch"):
            assert abs(a[key] - b[key]) <= 1e-6 * max(1.0, abs(b[key])), (a["step"], key, a[key], b[key])
    _assert_same_weights(
        load_file(str(run / "model" / "model.safetensors")),
        load_file(str(tmp_path / "reference" / "model" / "model.safetensors")),
        rtol=1e-6,
        atol=1e-7,
    )
