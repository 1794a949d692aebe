"""Scale-out evaluation on a Ray cluster: ``collabvla eval --ray ADDRESS`` (``EvalConfig.ray``).

The episodes are the same jobs as a local run (``runner.jobs``: a task, an index and its fixed seed), played by
``--workers`` Ray actors instead of local processes. Each actor is what a local worker is: the checkpoint loaded
once (``runner.load_worker``) and one env per task kept open, each actor using ``--threads`` CPUs. The driver
streams every finished episode into the same ``episodes.jsonl`` and ``results.json`` as a local run, so the
results of a run on 1 machine and on 20 are the same file, episode for episode.

``ADDRESS`` is what ``ray.init`` takes: ``auto`` (the cluster this machine belongs to), ``HOST:PORT`` (a head
started with ``ray start --head --port PORT``), ``ray://HOST:10001`` (Ray Client), or ``local`` (start a
private one-machine cluster for this run). Every node needs collabvla installed in the same version and the
checkpoint and the output folder on paths it can read and write (a shared filesystem), as for ``torchrun``.
Ray is an optional dependency (``pip install 'collabvla[ray]'``; ``make setup`` installs it).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from collabvla.errors import ConfigError


def _ray() -> Any:
    try:
        import ray
    except ImportError:
        raise ConfigError(
            "--ray: Ray is not installed in this environment (pip install 'collabvla[ray]', or `make setup`)"
        ) from None
    return ray


class EpisodeActor:
    """One Ray actor: a checkpoint loaded once and its envs, playing one episode per call."""

    def __init__(self, checkpoint: str, config: Any, out_dir: str) -> None:
        from collabvla.eval.runner import load_worker

        self.worker = load_worker(checkpoint, config, out_dir)

    def play(self, job: Any) -> tuple[Any, Any]:
        from collabvla.eval.runner import run_episode

        return job, run_episode(self.worker, job)

    def close(self) -> None:
        from collabvla.eval.runner import close_worker

        close_worker(self.worker)


def _check_reachable(address: str, flag: str, timeout_s: float = 5.0) -> None:
    """A ``HOST:PORT`` address must accept a TCP connection: ``ray.init`` waits forever on one that does not.
    ``flag``: the ``--ray`` value the address came from, for the message."""
    import socket

    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit():
        raise ConfigError(f"--ray {flag}: expected auto, local, HOST:PORT or ray://HOST:PORT")
    try:
        with socket.create_connection((host or "127.0.0.1", int(port)), timeout=timeout_s):
            pass
    except OSError as exc:
        where = "there" if flag == address else f"at {address}"
        raise ConfigError(f"--ray {flag}: cannot connect to a Ray cluster {where} ({exc})") from None


def _last_local_cluster() -> str | None:
    """The address ``ray start`` recorded on this machine (Ray's default temp folder), if any."""
    record = Path(tempfile.gettempdir()) / "ray" / "ray_current_cluster"
    return record.read_text().strip() or None if record.is_file() else None


def connect(address: str) -> Any:
    """``ray.init`` on ``address`` (``local``: a private cluster on this machine); the ``ray`` module."""
    ray = _ray()
    if address == "auto":  # what ray.init("auto") would join: $RAY_ADDRESS, else the last cluster started here
        found = os.environ.get("RAY_ADDRESS") or _last_local_cluster()
        if found and not found.startswith("ray://"):
            _check_reachable(found, address)  # a stale record of a cluster now gone: ray.init would wait forever
    elif address != "local" and not address.startswith("ray://"):
        _check_reachable(address, address)
    if not ray.is_initialized():
        kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": True}
        if address != "local":
            kwargs["address"] = address
        try:
            ray.init(**kwargs)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise ConfigError(f"--ray {address}: cannot connect to a Ray cluster there ({exc})") from None
    return ray


def iterate(checkpoint: str, config: Any, out: Path, todo: list[Any]) -> Iterator[tuple[Any, Any]]:
    """Play ``todo`` (``EpisodeJob``s) on ``config.workers`` actors of the cluster at ``config.ray``; yields
    ``(job, EpisodeLog)`` as episodes finish (any order, like the local pool)."""
    ray = connect(config.ray)  # first: a missing Ray is a one-line ConfigError, not an ImportError
    from ray.util import ActorPool

    available, needed = ray.cluster_resources().get("CPU", 0), config.workers * config.threads
    if available < needed:  # an actor that cannot be placed would wait forever
        raise ConfigError(
            f"--ray {config.ray}: the cluster has {available:g} CPUs; --workers {config.workers} x --threads "
            f"{config.threads} needs {needed}"
        )
    actor = ray.remote(num_cpus=config.threads)(EpisodeActor)
    actors = [actor.remote(str(checkpoint), config, str(out)) for _ in range(config.workers)]
    try:
        pool = ActorPool(actors)
        yield from pool.map_unordered(lambda a, job: a.play.remote(job), todo)
        ray.get([a.close.remote() for a in actors])
    finally:
        for a in actors:
            ray.kill(a)


__all__ = ["EpisodeActor", "connect", "iterate"]
