"""The collection loop behind ``collabvla collect``: scripted experts -> LeRobot v3 datasets.

For each task it plays expert episodes with seeds ``seed, seed + 1, ...`` until ``episodes`` successful demos
are written; a failed expert episode (``success=False``) is counted and dropped, never written, and the
next seed is tried, up to ``max_failures`` failures per task. Episodes run in ``workers`` processes (spawned,
one torch thread each, each keeping its envs for reuse) and are written by this process as they finish
(so episode indices follow completion order; each episode's task, variant and seed are in meta/episodes).

Tasks of one embodiment share a dataset: when the tasks span both robots (Fetch families and the Panda
families), ``out/fetch`` and ``out/panda`` are written, because a LeRobot dataset has one action and
proprioception shape. Otherwise ``out`` itself is the dataset. ``wrist_camera=True`` also records the camera on
the gripper, as the feature ``observation.images.wrist``; a resumed dataset must record the same cameras.

Nothing finished is lost: every written episode is committed on disk before the next (see
``collabvla.data.lerobot_writer``); Ctrl-C stops the workers, lets a write in progress complete, and returns
a report marked ``interrupted``; ``resume=True`` continues a dataset, skipping the seeds it already holds.
An expert that raises (rather than failing) is a bug: collection stops with that error, keeping what was
written.
"""

from __future__ import annotations

import collections
import contextlib
import multiprocessing as mp
import os
import queue
import signal
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from tqdm import tqdm

from collabvla.data.lerobot_layout import WRIST_KEY
from collabvla.data.lerobot_writer import LeRobotWriter, WriterConfig
from collabvla.sim.episode import EpisodeRecord
from collabvla.sim.names import EXPERT_FAULTS, FETCH_TASKS, MISS_TASKS, REPLANNING_TASKS, TASKS
from collabvla.sim.variants import check_variant

# run_expert(task, variant, seed, image_size=..., [fault=...], [wrist_camera=True]) -> EpisodeRecord; the optional
# keywords are passed only when set, so an expert function without them serves collections that do not use them
ExpertFn = Callable[..., EpisodeRecord]


@dataclass(frozen=True)
class CollectConfig:
    """What to collect; ``episodes`` counts successful demos per task."""

    tasks: tuple[str, ...]
    variant: str
    episodes: int
    out: Path
    workers: int = 1
    image_size: int = 64
    seed: int = 0
    image_format: str = "mp4"
    max_failures: int | None = None  # per task; None: max(10, episodes)
    resume: bool = False
    fault_fraction: float = 0.0  # share of episodes played with an injected fault and kept (sim.faults)
    # the fault those episodes get: "drop" (a failure), "drop2" (a repeated failure) or "miss" (a missed grasp and
    # its recovery, a demo to imitate; sim.names.EXPERT_FAULTS)
    fault: str = "drop"
    # also record the camera on the gripper (``StepRecord.wrist_image``) as ``observation.images.wrist``
    wrist_camera: bool = False

    def __post_init__(self) -> None:
        if not self.tasks:
            raise ValueError("tasks: expected at least one task")
        unknown = [t for t in self.tasks if t not in TASKS]
        if unknown:
            raise ValueError(f"tasks: unknown task {unknown[0]!r}; valid tasks: {', '.join(TASKS)}")
        if len(set(self.tasks)) != len(self.tasks):
            raise ValueError(f"tasks: duplicates in {list(self.tasks)}")
        check_variant(self.variant)
        for name in ("episodes", "workers", "image_size"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}: expected a positive integer, got {getattr(self, name)}")
        if not 0.0 <= self.fault_fraction <= 1.0:  # 1: every episode (a collection of recovery demos, say)
            raise ValueError(f"fault_fraction: expected a number in [0, 1], got {self.fault_fraction}")
        if self.fault not in EXPERT_FAULTS:
            raise ValueError(f"fault: expected one of {EXPERT_FAULTS}, got {self.fault!r}")
        able = MISS_TASKS if self.fault == "miss" else REPLANNING_TASKS
        unable = [t for t in self.tasks if t not in able]
        if self.fault in ("drop2", "miss") and self.fault_fraction > 0 and unable:
            raise ValueError(
                f"fault: {self.fault!r} needs an expert that re-grasps "
                f"{'after a missed grasp' if self.fault == 'miss' else 'a dropped item'}; {unable[0]!r} has none "
                f"(families that can: {', '.join(able)})"
            )
        if self.max_failures is not None and self.max_failures < 0:
            raise ValueError(f"max_failures: expected >= 0, got {self.max_failures}")
        WriterConfig(image_format=self.image_format)  # validates image_format
        object.__setattr__(self, "out", Path(self.out))

    @property
    def failure_budget(self) -> int:
        return self.max_failures if self.max_failures is not None else max(10, self.episodes)


@dataclass
class CollectReport:
    """What a collection did."""

    datasets: dict[str, Path]  # robot -> dataset folder
    written: dict[str, int] = field(default_factory=dict)  # task -> demos in the dataset (incl. resumed ones)
    failed_seeds: dict[str, list[int]] = field(default_factory=dict)  # task -> seeds whose expert failed
    incomplete: list[str] = field(default_factory=list)  # tasks that ran out of failure budget
    interrupted: bool = False
    error: str | None = None  # an expert that raised: "task/variant/seed: message"
    seconds: float = 0.0

    @property
    def num_failed(self) -> int:
        return sum(len(v) for v in self.failed_seeds.values())

    @property
    def ok(self) -> bool:
        return not (self.interrupted or self.error or self.incomplete)

    def summary(self) -> str:
        total = sum(self.written.values())
        lines = [
            f"{total} demos in {', '.join(str(p) for p in self.datasets.values())} ({self.seconds:.0f} s): "
            + ", ".join(f"{t} {n}" for t, n in self.written.items())
        ]
        if self.num_failed:
            lines.append(
                f"dropped {self.num_failed} failed expert episodes: "
                + "; ".join(f"{t} seeds {', '.join(map(str, s))}" for t, s in self.failed_seeds.items() if s)
            )
        if self.incomplete:
            lines.append(f"gave up (too many failures) on: {', '.join(self.incomplete)}")
        if self.interrupted:
            lines.append("interrupted: the episodes above are kept; run again with --resume to continue")
        if self.error:
            lines.append(f"stopped: an expert raised: {self.error}")
        return "\n".join(lines)


def robot_of(task: str) -> str:
    """The embodiment a family runs on (Table 2): Fetch for the first four, Panda for the last four."""
    return "fetch" if task in FETCH_TASKS else "panda"


def dataset_dirs(tasks: tuple[str, ...], out: Path) -> dict[str, Path]:
    robots = sorted({robot_of(t) for t in tasks})
    return {robots[0]: out} if len(robots) == 1 else {r: out / r for r in robots}


@dataclass(frozen=True)
class _Job:
    task: str
    seed: int
    fault: str | None = None


def faulted(seed: int, fraction: float) -> bool:
    """Whether episode ``seed`` gets an injected fault: a stable hash of the seed below ``fraction``."""
    return fraction > 0 and (seed * 2654435761 % 2**32) / 2**32 < fraction


class _Scheduler:
    """Hands out (task, seed) jobs until each task has its demos or exhausted its failure budget."""

    def __init__(self, config: CollectConfig, done_seeds: dict[str, set[int]]) -> None:
        self.config = config
        self.done_seeds = done_seeds
        self.written = {t: len(done_seeds.get(t, ())) for t in config.tasks}
        self.failed: dict[str, list[int]] = {t: [] for t in config.tasks}
        self.in_flight = dict.fromkeys(config.tasks, 0)
        self._next_seed = dict.fromkeys(config.tasks, config.seed)
        self._turn = 0

    def _wants_more(self, task: str) -> bool:
        return (
            self.written[task] + self.in_flight[task] < self.config.episodes
            and len(self.failed[task]) < self.config.failure_budget
        )

    def next_job(self) -> _Job | None:
        tasks = self.config.tasks
        for k in range(len(tasks)):
            task = tasks[(self._turn + k) % len(tasks)]
            if self._wants_more(task):
                self._turn = (self._turn + k + 1) % len(tasks)
                seed = self._next_seed[task]
                while seed in self.done_seeds.get(task, ()):
                    seed += 1
                self._next_seed[task] = seed + 1
                self.in_flight[task] += 1
                return _Job(task, seed, self.config.fault if faulted(seed, self.config.fault_fraction) else None)
        return None

    def finished(self, job: _Job, success: bool) -> None:
        self.in_flight[job.task] -= 1
        if success:
            self.written[job.task] += 1
        else:
            self.failed[job.task].append(job.seed)

    def incomplete(self) -> list[str]:
        return [t for t in self.config.tasks if self.written[t] < self.config.episodes]


class _SigintGuard:
    """Ctrl-C raises KeyboardInterrupt, except inside a write, where it is deferred to the write's end."""

    def __init__(self) -> None:
        self.requested = False
        self._writing = False
        self._previous = None

    def __enter__(self) -> _SigintGuard:
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)

    def _handle(self, signum: int, frame: object) -> None:
        self.requested = True
        if not self._writing:
            raise KeyboardInterrupt

    @contextlib.contextmanager
    def writing(self) -> Iterator[None]:
        self._writing = True
        try:
            yield
        finally:
            self._writing = False
        if self.requested:
            raise KeyboardInterrupt


def init_worker() -> None:
    """A render or expert worker process: Ctrl-C is the parent's, and one thread each."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides; workers are terminated
    # one thread per worker (torch reads these when the expert first imports it; importing it here costs seconds)
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")


def _default_expert() -> ExpertFn:
    from collabvla.sim.experts import run_expert

    return run_expert


def collect(config: CollectConfig, expert_fn: ExpertFn | None = None, progress: bool = True) -> CollectReport:
    """Run the experts and write the datasets; see the module docstring. ``expert_fn`` must be picklable
    (a module-level function) when ``workers > 1``."""
    expert = expert_fn or _default_expert()
    start = time.monotonic()
    dirs = dataset_dirs(config.tasks, config.out)
    writer_config = WriterConfig(image_format=config.image_format)
    writers = {robot: LeRobotWriter(path, writer_config, resume=config.resume) for robot, path in dirs.items()}
    for path, writer in zip(dirs.values(), writers.values(), strict=True):
        _check_cameras(config, path, writer)
    done_seeds: dict[str, set[int]] = {}
    for writer in writers.values():
        for row in writer.episode_rows():
            if row.get("collabvla/family") in config.tasks:
                done_seeds.setdefault(row["collabvla/family"], set()).add(int(row["collabvla/seed"]))
    sched = _Scheduler(config, done_seeds)
    report = CollectReport(datasets=dirs)
    total = config.episodes * len(config.tasks)
    bar = tqdm(total=total, initial=sum(sched.written.values()), desc="collect", unit="demo", disable=not progress)

    def handle(job: _Job, record: EpisodeRecord, guard: _SigintGuard) -> None:
        if not record.success and job.fault in (None, "miss"):  # a failed demo is dropped (a miss's is a demo too);
            # an injected failure is kept
            sched.finished(job, success=False)
        else:
            with guard.writing():
                writers[robot_of(job.task)].add_episode(record)
                sched.finished(job, success=True)
                bar.update(1)
        bar.set_postfix(failed=sum(len(v) for v in sched.failed.values()))

    with _SigintGuard() as guard:
        try:
            if config.workers == 1:
                _run_inline(config, expert, sched, handle, guard)
            else:
                _run_pool(config, expert, sched, handle, guard)
        except KeyboardInterrupt:
            report.interrupted = True
        except _ExpertRaised as exc:
            report.error = str(exc)
        finally:
            bar.close()
    report.written = dict(sched.written)
    report.failed_seeds = {t: s for t, s in sched.failed.items() if s}
    if not report.interrupted and report.error is None:
        report.incomplete = sched.incomplete()
    report.seconds = time.monotonic() - start
    return report


class _ExpertRaised(RuntimeError):
    pass


def _describe(config: CollectConfig, job: _Job, exc: BaseException) -> str:
    return f"{job.task}/{config.variant}/seed {job.seed}: {type(exc).__name__}: {exc}"


def _check_cameras(config: CollectConfig, path: Path, writer: LeRobotWriter) -> None:
    """A resumed dataset must record the cameras this collection records (before any episode is played)."""
    keys = writer.camera_keys
    if keys and (WRIST_KEY in keys) != config.wrist_camera:
        has = "records" if WRIST_KEY in keys else "has no"
        flag = "with" if WRIST_KEY in keys else "without"
        raise ValueError(
            f"{path}: the dataset {has} a wrist camera ({WRIST_KEY!r}; cameras: {', '.join(keys)}); "
            f"resume it {flag} --wrist-camera, or collect into another folder"
        )


def _expert_kwargs(config: CollectConfig, job: _Job) -> dict:
    kwargs: dict = {"image_size": config.image_size}
    if job.fault is not None:
        kwargs["fault"] = job.fault
    if config.wrist_camera:
        kwargs["wrist_camera"] = True
    return kwargs


def _run_inline(config, expert, sched, handle, guard) -> None:
    while (job := sched.next_job()) is not None:
        try:
            record = expert(job.task, config.variant, job.seed, **_expert_kwargs(config, job))
        except Exception as exc:
            raise _ExpertRaised(_describe(config, job, exc)) from exc
        handle(job, record, guard)


def _run_pool(config, expert, sched, handle, guard) -> None:
    """Run the jobs on worker processes, handling (writing) the results in the order the jobs were handed out,
    whichever worker finishes first, and handing out the next job only when one is handled. The sequence of
    jobs, and so a dataset's episode order and everything seeded from it (the training recipes), is then the
    same on every run and machine; a worker may wait for a slow job ahead of its own, which the window of
    jobs kept in flight (4 per worker) mostly hides."""
    results: queue.Queue = queue.Queue()
    pool = mp.get_context("spawn").Pool(config.workers, initializer=init_worker)
    order: collections.deque[_Job] = collections.deque()  # jobs handed out and not yet handled (each is unique)
    arrived: dict[_Job, EpisodeRecord] = {}  # finished jobs waiting for their turn
    try:

        def submit() -> None:
            job = sched.next_job()
            if job is None:
                return
            order.append(job)
            pool.apply_async(
                expert,
                (job.task, config.variant, job.seed),
                _expert_kwargs(config, job),
                callback=lambda rec, job=job: results.put((job, rec, None)),
                error_callback=lambda exc, job=job: results.put((job, None, exc)),
            )

        for _ in range(4 * config.workers):
            submit()
        while order:
            try:
                job, record, exc = results.get(timeout=0.2)
            except queue.Empty:
                continue
            if exc is not None:
                raise _ExpertRaised(_describe(config, job, exc))
            arrived[job] = record
            while order and order[0] in arrived:
                head = order.popleft()
                handle(head, arrived.pop(head), guard)
                submit()
        pool.close()
        pool.join()
    finally:
        pool.terminate()
