"""``collabvla eval --ray ADDRESS``: a local Ray cluster (``ray start --head``, token authentication as Ray
enables it by default) plays the same episodes as local workers, into the same results.json; a cluster with
too few CPUs for the workers and an address with no cluster are refused in one line."""

from __future__ import annotations

import json
import os
import secrets
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from collabvla import CollabVLA, CollabVLAConfig
from collabvla.eval.report import validate_results
from tests.train.test_multiprocess import _free_port

SAME = ("task", "seed", "success", "subgoal_fraction", "num_asks", "reflections", "questions", "error")


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """A one-node Ray cluster with 2 CPUs on this machine; yields (address, env for its clients)."""
    folder = tmp_path_factory.mktemp("ray")
    token = folder / "token"
    token.write_text(secrets.token_hex(32))
    env = {**os.environ, "RAY_AUTH_TOKEN_PATH": str(token), "RAY_USAGE_STATS_ENABLED": "0", "OMP_NUM_THREADS": "1"}
    port = _free_port()
    ray = Path(sys.executable).with_name("ray")
    assert ray.is_file(), f"{ray}: Ray is not installed in this environment (make setup installs it)"
    head = subprocess.Popen(
        [str(ray), "start", "--head", "--port", str(port), "--num-cpus", "2", "--include-dashboard", "false",
         "--disable-usage-stats", "--block"],
        env=env, stdout=(folder / "head.log").open("w"), stderr=subprocess.STDOUT, start_new_session=True,
    )  # fmt: skip
    address = f"127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while "Ray runtime started" not in (folder / "head.log").read_text():
        assert head.poll() is None and time.monotonic() < deadline, (folder / "head.log").read_text()[-2000:]
        time.sleep(0.5)
    yield address, env
    os.killpg(head.pid, signal.SIGTERM)  # --block: the head stops the cluster's processes when it is stopped
    head.wait(timeout=60)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    model = CollabVLA(CollabVLAConfig.preset("tiny", proprio_dim=12))
    return model.save_pretrained(tmp_path_factory.mktemp("ckpt") / "untrained")


def _eval(checkpoint: Path, out: Path, env: dict, *extra: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "collabvla.cli", "eval", "--checkpoint", str(checkpoint), "--task",
           "open_close_drawer", "--variant", "ambiguous", "--episodes", "2", "--max-steps", "3", "--out", str(out),
           "--quiet", *extra]  # fmt: skip
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)


def _episodes(out: Path) -> list[dict]:
    rows = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    return sorted(({k: r[k] for k in SAME} for r in rows), key=lambda r: r["seed"])


def test_a_ray_cluster_plays_the_episodes_local_workers_play(cluster, checkpoint, tmp_path):
    address, env = cluster
    ray_run = _eval(checkpoint, tmp_path / "ray", env, "--ray", address, "--workers", "2")
    assert ray_run.returncode == 0, ray_run.stderr[-3000:]
    local = _eval(checkpoint, tmp_path / "local", env, "--workers", "1")
    assert local.returncode == 0, local.stderr[-3000:]
    results = validate_results(json.loads((tmp_path / "ray" / "results.json").read_text()))
    assert results["tasks"]["open_close_drawer"]["episodes"] == 2
    assert results["eval_config"]["ray"] == address and results["eval_config"]["workers"] == 2
    episodes = _episodes(tmp_path / "ray")
    assert [e["seed"] for e in episodes] == [100_000, 100_001] and not any(e["error"] for e in episodes)
    assert episodes == _episodes(tmp_path / "local")  # the same episodes, step for step


def test_more_workers_than_the_cluster_has_cpus_are_refused(cluster, checkpoint, tmp_path):
    address, env = cluster
    proc = _eval(checkpoint, tmp_path / "run", env, "--ray", address, "--workers", "3")
    assert proc.returncode == 2
    assert "the cluster has 2 CPUs; --workers 3 x --threads 1 needs 3" in proc.stderr.strip().splitlines()[-1]


def test_an_address_with_no_cluster_is_refused_in_one_line(checkpoint, tmp_path):
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", "RAY_AUTH_MODE": "disabled"}
    proc = _eval(checkpoint, tmp_path / "run", env, "--ray", f"127.0.0.1:{_free_port()}")
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "cannot connect to a Ray cluster there" in proc.stderr.strip().splitlines()[-1]


def test_auto_with_a_stale_record_of_a_cluster_now_gone_is_refused(monkeypatch):
    from collabvla.errors import ConfigError
    from collabvla.eval import ray_workers

    dead = f"127.0.0.1:{_free_port()}"
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    monkeypatch.setattr(ray_workers, "_last_local_cluster", lambda: dead)
    with pytest.raises(ConfigError, match=f"--ray auto: cannot connect to a Ray cluster at {dead}"):
        ray_workers.connect("auto")
