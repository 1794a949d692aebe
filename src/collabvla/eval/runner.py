"""Closed-loop evaluation in Collab-Sim with a simulated human (paper Sec. 4, Table 2).

Each (task, episode index) gets a fixed seed, ``base_seed + index``, so two checkpoints evaluated with the same
settings see exactly the same episodes. An episode runs ``CollabPolicy.step`` on the env's observation, executes
``execute_steps`` actions of each chunk open-loop (by default the checkpoint's ``config.execute_steps``, the
``[PAST]`` gap it was trained on), and stops on success or when the script's step budget runs
out. Success and the subgoal fraction come from simulator state, never from the policy's words. An episode
that crashes is recorded as a failure with its error, never dropped.

Workers are separate processes (spawned), each loading the checkpoint once and keeping one env per task, or Ray
actors on a cluster (``EvalConfig.ray``, ``ray_workers.py``) that do the same.

The public API, also what ``collabvla run`` drives: ``EpisodeJob`` (task, index, seed), ``load_worker`` (a loaded
checkpoint with its env cache, an ``EvalWorker``), ``run_episode(worker, job)`` and ``close_worker``; ``jobs``
lists a config's jobs and ``evaluate`` runs them all.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import sys
import time
import traceback
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from collabvla.config import CollabVLAConfig
from collabvla.eval.metrics import EpisodeLog, boundary_jerk, results_from_episodes
from collabvla.io import atomic_write_json
from collabvla.policy.config import resolve_execute_steps
from collabvla.policy.human import HUMANS, make_human
from collabvla.sim.faults import DropInjector, check_fault, extra_steps

FAULT_SEED = 0xFA17  # mixed with the episode's seed: when the injected drops start


@dataclass(frozen=True)
class EvalConfig:
    """What ``collabvla eval`` runs."""

    tasks: tuple[str, ...]
    episodes: int = 10
    variant: str = "mix"
    human: str = "scripted"
    base_seed: int = 100_000  # far from the seeds demos are collected with (0, 1, ...)
    workers: int = 1
    execute_steps: int | None = None  # actions per chunk; None: the checkpoint's config.execute_steps
    reflect_every: int = 1
    noise_scale: float = 1.0  # the DiT sampler's initial noise (PolicyConfig.noise_scale; 0: deterministic)
    ensemble: bool = True  # the similarity-weighted chunk ensemble (eq. 9; PolicyConfig.ensemble); False: raw chunks
    video: bool = False
    threads: int = 1
    llm_url: str | None = None
    llm_model: str | None = None
    name: str | None = None
    max_steps: int | None = None  # cap on control steps per episode (smoke tests); None: the script's budget
    human_timeout_s: float = 60.0  # seconds a terminal human has to reply
    ask_threshold: float | None = None  # PolicyConfig.ask_threshold (None: the calibrated one, else the config's)
    # an injected fault in the policy's executed actions (collabvla.sim.faults: "drop", "drop2"); None: none
    fault: str | None = None
    dtype: str | None = None  # the model's dtype (CollabVLAConfig.dtype); None: the checkpoint's
    # A simulated inference delay (control steps per chunk) and how chunks run under it (policy/rtc.py): "off", the
    # robot holds still while each chunk is computed; "naive" / "rtc", the next chunk is computed while the current
    # one runs. None / None: the classic loop, each chunk computed in place (no delay). Episodes then run through
    # ``select_action``, and their logs carry the boundary jerk (``metrics.boundary_jerk``).
    async_chunks: str | None = None
    delay: int | None = None
    # a Ray cluster's address (``eval.ray_workers``: auto, HOST:PORT, ray://HOST:10001, local): the ``workers``
    # run there as Ray actors instead of local processes; None: local processes
    ray: str | None = None

    def __post_init__(self) -> None:
        from collabvla.sim.names import TASKS
        from collabvla.sim.variants import check_variant

        bad = [t for t in self.tasks if t not in TASKS]
        if bad or not self.tasks:
            raise ValueError(f"tasks: unknown {bad or 'none given'}; valid: {', '.join(TASKS)}")
        check_variant(self.variant)
        if self.human not in HUMANS:
            raise ValueError(f"human: expected one of {HUMANS}, got {self.human!r}")
        if self.human == "llm" and not (self.llm_url and self.llm_model):
            raise ValueError("human=llm needs llm_url and llm_model (an OpenAI-compatible chat endpoint)")
        if self.human == "web":
            raise ValueError("human=web: the operator console answers one episode: use collabvla run --human web")
        if self.human == "terminal" and (self.workers != 1 or self.ray is not None):
            raise ValueError("human=terminal: one person answers one episode at a time (workers must be 1, no ray)")
        if self.ray is not None and not self.ray.strip():
            raise ValueError("ray: expected a cluster address (auto, HOST:PORT, ray://HOST:10001 or local)")
        for name in ("episodes", "workers", "execute_steps", "reflect_every", "threads"):
            if getattr(self, name) is not None and getattr(self, name) < 1:
                raise ValueError(f"{name}: expected >= 1, got {getattr(self, name)}")
        if not self.noise_scale >= 0:
            raise ValueError(f"noise_scale: expected >= 0, got {self.noise_scale}")
        if not self.human_timeout_s > 0:
            raise ValueError(f"human_timeout_s: expected > 0, got {self.human_timeout_s}")
        if self.ask_threshold is not None and not 0.0 <= self.ask_threshold <= 1.0:
            raise ValueError(f"ask_threshold: expected a number in [0, 1] or None, got {self.ask_threshold}")
        check_fault(self.fault)
        from collabvla.policy.rtc import ASYNC_MODES

        if self.async_chunks is not None and self.async_chunks not in ASYNC_MODES:
            raise ValueError(f"async_chunks: expected one of {ASYNC_MODES}, got {self.async_chunks!r}")
        if self.delay is not None and self.delay < 0:
            raise ValueError(f"delay: expected >= 0, got {self.delay}")
        if self.async_chunks not in (None, "off") and self.delay is None:
            raise ValueError("async_chunks: needs a delay (--delay D, in control steps; 0 for none)")

    @property
    def per_step(self) -> bool:
        """Whether episodes run one action per control step (``select_action``), under a simulated delay."""
        return self.delay is not None or self.async_chunks not in (None, "off")


@dataclass(frozen=True)
class EpisodeJob:
    """One episode to play: ``task``'s episode number ``index``, with its fixed ``seed``; ``ask_threshold``
    overrides the config's for this episode (``evaluate_ask_thresholds``)."""

    task: str
    index: int
    seed: int
    ask_threshold: float | None = None


@dataclass
class EvalWorker:
    """A checkpoint loaded once, with one env per (task, variant) kept open; from ``load_worker``."""

    checkpoint: str
    config: EvalConfig
    out_dir: Path
    model: Any = None
    envs: dict[str, Any] = field(default_factory=dict)


_WORKER: EvalWorker | None = None


def load_worker(checkpoint: str | os.PathLike, config: EvalConfig, out_dir: str | os.PathLike) -> EvalWorker:
    """Load the checkpoint once for this process (the pool initializer; also used in-process)."""
    global _WORKER
    import torch

    torch.set_num_threads(config.threads)
    from collabvla.model.collabvla import CollabVLA

    model = CollabVLA.from_pretrained(str(checkpoint), dtype=config.dtype).eval()
    _WORKER = EvalWorker(str(checkpoint), config, Path(out_dir), model)
    return _WORKER


def close_worker(worker: EvalWorker) -> None:
    """Close the worker's envs (the model stays loaded)."""
    for env in worker.envs.values():
        env.close()
    worker.envs.clear()


def _make_human(worker: EvalWorker, script: Any):
    cfg = worker.config
    return make_human(
        cfg.human,
        script,
        llm_url=cfg.llm_url,
        llm_model=cfg.llm_model,
        timeout_s=cfg.human_timeout_s,
        frame_dir=worker.out_dir / "questions",
    )


def run_episode(
    worker: EvalWorker, job: EpisodeJob, human: Any = None, on_step: Any = None, on_frame: Any = None
) -> EpisodeLog:
    """One closed-loop episode; never raises (a crash is a failed episode with its error).

    With ``config.fault`` the episode's executed actions pass through a ``sim.faults.DropInjector`` (seeded by
    the episode): the first times the robot carries an item (simulator state: grasped and lifted, gripper
    commanded closed), its gripper is forced open; the log counts the drops injected and the asks after the last
    one (``faults_injected``, ``asks_after_faults``), and the step budget grows as for the experts.

    ``human`` overrides the config's human (any object with ``answer(question, image)``); ``on_step(step_index,
    result)`` is called after every policy step (``collabvla run`` prints with it); ``on_frame(instruction,
    image)``, before every policy step, may return a ``HumanReply`` (a tip volunteered unasked), which the step
    gets as its ``human_tip`` and, for a cue, the marked frame as a goal image (the operator console).
    """
    from collabvla.policy.config import PolicyConfig
    from collabvla.policy.policy import CollabPolicy

    cfg = worker.config
    variant = cfg.variant
    t0 = time.perf_counter()  # restarted at reset; kept from here only when the env cannot be built
    log = dict(reflections=[], questions=[], replies=[])
    success, frac, asks, max_ask = False, 0.0, 0, 0.0
    inject, asks_after = None, 0
    execution: dict[str, Any] = {}
    if cfg.per_step:  # recorded even when the episode crashes
        execution = {"async_chunks": cfg.async_chunks or "off", "delay": cfg.delay or 0}
    video_path, candidates = None, None
    try:
        import collabvla.sim as sim
        from collabvla.sim.variants import resolve_variant

        variant = resolve_variant(cfg.variant, job.seed)
        key = f"{job.task}/{variant}"
        if key not in worker.envs:
            worker.envs[key] = sim.make(
                job.task,
                variant=variant,
                image_size=worker.model.config.image_size,
                render_mode="rgb_array" if cfg.video else None,
                wrist_camera=worker.model.config.action_expert.wrist_camera,
            )
        env = worker.envs[key]
        t0 = time.perf_counter()  # Time covers the episode alone, from reset on: never the env's creation
        inject = _injector(cfg.fault, job.seed)
        extra = extra_steps(cfg.fault)  # the re-grasps' steps (sim.faults); options only when there are some
        obs, info = env.reset(seed=job.seed, **({"options": {"extra_steps": extra}} if extra else {}))
        script = env.unwrapped.hidden_script
        candidates = len(script.ambiguity.candidates) if script.ambiguity is not None else None
        per_step = cfg.per_step
        policy = CollabPolicy(
            worker.model,
            human=human if human is not None else _make_human(worker, script),
            seed=job.seed,
            config=PolicyConfig(
                execute_steps=cfg.execute_steps,
                reflect_every=cfg.reflect_every,
                noise_scale=cfg.noise_scale,
                ensemble=cfg.ensemble,
                ask_threshold=cfg.ask_threshold if job.ask_threshold is None else job.ask_threshold,
                async_chunks=cfg.async_chunks or "off",
                simulated_delay=cfg.delay if per_step and (cfg.async_chunks or "off") != "off" else None,
            ),
        )
        instruction = obs["instruction"]
        policy.reset(instruction)
        frames: list[np.ndarray] = []
        executed: list[np.ndarray] = []  # every action sent to the env (per-step runs: the boundary jerk)
        boundaries: list[int] = []  # indices into ``executed`` where a new chunk's first action ran
        done, ran = False, None

        def record(res) -> None:
            nonlocal max_ask, asks_after, asks
            max_ask = max(max_ask, float(res.ask_probability))
            if on_step is not None:
                on_step(policy.stats["steps"], res)
            if res.reflection and (not log["reflections"] or log["reflections"][-1] != res.reflection):
                log["reflections"].append(res.reflection)
            if res.asked:
                asks += 1  # also what a crashed episode's log counts
                log["questions"].append(res.question or "")
                log["replies"].append(res.human_reply)
                if inject is not None and inject.done:
                    asks_after += 1

        def execute(action: np.ndarray, res) -> bool:
            """Send one action to the env; whether the episode is over."""
            nonlocal obs, info
            action = np.clip(action, -1.0, 1.0)
            if inject is not None:
                action = inject(action, bool(action[-1] < 0) and env.unwrapped.carried_object() is not None)
            obs, _, terminated, truncated, info = env.step(action)
            executed.append(np.asarray(action, np.float32))
            if cfg.video:
                frames.append(_caption(env.render(), res.reflection, res.question, res.human_reply))
            capped = cfg.max_steps is not None and info["elapsed_steps"] >= cfg.max_steps
            return bool(terminated or truncated or capped)

        while not done and not per_step:
            tip = on_frame(instruction, obs["image"]) if on_frame is not None else None
            res = policy.step(_observation(obs, tip, ran))  # ``ran``: the policy's clock, from what really ran
            record(res)
            ran = 0
            for action in res.actions[: policy.execute_steps]:
                ran += 1
                if execute(action, res):
                    done = True
                    break
        last = None
        while not done and per_step:  # one action per control step, under a simulated inference delay
            tip = on_frame(instruction, obs["image"]) if on_frame is not None else None
            action = policy.select_action(_observation(obs, tip))
            res = policy.last_result
            if res is not last:  # a new chunk: its first action runs now
                record(res)
                if policy.config.async_chunks == "off" and last is not None:  # the robot waits for the chunk
                    for _ in range(cfg.delay or 0):
                        if execute(_hold(executed[-1]), res):
                            done = True
                            break
                boundaries.append(len(executed))
                last = res
            if not done and execute(action, res):
                done = True
        if per_step:
            policy.close()  # no chunk left computing in the background
            execution.update(control_steps=len(executed), boundary_jerk=boundary_jerk(executed, boundaries),
                             stalls=policy.stats["stalls"])
        success, frac = bool(info["success"]), float(info["subgoal_fraction"])
        asks = policy.stats["asks"]
        if cfg.video and frames:
            video_path = str(_write_video(worker.out_dir / "videos" / f"{job.task}_{job.seed}.mp4", frames))
        error = None
    except Exception as exc:  # a crashed episode is recorded as a failure, never dropped
        error = f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=3)}"
    return EpisodeLog(
        task=job.task,
        variant=variant,
        seed=job.seed,
        success=success,
        subgoal_fraction=frac,
        wall_time_s=time.perf_counter() - t0,
        num_asks=asks,
        # a CollabVLA row that does not ask has a blank Dream (Table 2's note: No-Tuning, No-MoE, No-Ref, No-Ask);
        # its reflections per episode stay in the log (``reflections``)
        num_reasoning_generations=None,
        reflections=log["reflections"],
        questions=log["questions"],
        replies=log["replies"],
        error=error,
        video=video_path,
        num_candidates=candidates,
        max_ask_probability=max_ask,
        fault=cfg.fault,
        faults_injected=0 if inject is None else inject.injected,
        asks_after_faults=asks_after if inject is not None and inject.done else None,
        **execution,
    )


def _hold(action: np.ndarray) -> np.ndarray:
    """The action that keeps the robot still: no end-effector motion, the gripper as it was (``[dx, dy, dz, g]``)."""
    out = np.zeros_like(action)
    out[-1] = action[-1]
    return out


def _injector(fault: str | None, seed: int) -> DropInjector | None:
    """The episode's ``DropInjector`` for ``fault`` (its delays drawn from the episode seed), or None."""
    if fault is None:
        return None
    return DropInjector.for_fault(fault, np.random.default_rng([int(seed), FAULT_SEED]))


def _observation(obs: dict, tip: Any, executed: int | None = None):
    """The policy's observation of an env observation, with a volunteered ``HumanReply`` tip if any and the
    number of actions that ran since the last one (``Observation.executed_actions``)."""
    from collabvla.policy.human import CUE_ONLY_TIP
    from collabvla.policy.types import Observation

    wrist = obs.get("wrist_image")  # sim.make(..., wrist_camera=True) only
    if tip is None:
        return Observation(image=obs["image"], proprio=obs["proprio"], executed_actions=executed, wrist_image=wrist)
    marked = tip.draw(obs["image"])
    return Observation(
        image=obs["image"],
        proprio=obs["proprio"],
        goal_images=() if marked is None else (marked,),
        human_tip=tip.text or CUE_ONLY_TIP,
        executed_actions=executed,
        wrist_image=wrist,
    )


def _run_job(job: EpisodeJob) -> tuple[EpisodeJob, EpisodeLog]:
    assert _WORKER is not None, "worker not initialised"
    return job, run_episode(_WORKER, job)


def _caption(frame: np.ndarray, reflection: str, question: str | None, reply: str | None) -> np.ndarray:
    from PIL import Image, ImageDraw

    array = frame.cpu().numpy() if hasattr(frame, "cpu") else np.asarray(frame)  # ManiSkill renders (1, H, W, 3)
    img = Image.fromarray(array.reshape(array.shape[-3:]).astype(np.uint8)[..., :3])
    w, h = img.size
    canvas = Image.new("RGB", (w, h + 36), (0, 0, 0))
    canvas.paste(img, (0, 0))
    draw = ImageDraw.Draw(canvas)
    draw.text((3, h + 2), reflection[:90], fill=(255, 255, 255))
    if question:
        draw.text((3, h + 18), f"asked; human: {reply or '(no answer)'}"[:90], fill=(255, 200, 0))
    return np.asarray(canvas)


def _write_video(path: Path, frames: list[np.ndarray]) -> Path:
    from collabvla.data.video import encode_video

    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames[0].shape[:2]
    stack = np.stack([f[: h - h % 2, : w - w % 2] for f in frames])
    encode_video(path, stack, fps=10)
    return path


def jobs(config: EvalConfig) -> list[EpisodeJob]:
    """The (task, episode) jobs with their fixed seeds."""
    return [EpisodeJob(task, i, config.base_seed + i) for task in config.tasks for i in range(config.episodes)]


def evaluate(
    checkpoint: str | os.PathLike, config: EvalConfig, out_dir: str | os.PathLike, progress: bool = True
) -> dict[str, Any]:
    """Evaluate a checkpoint; writes ``results.json`` (schema in docs/metrics.md) and ``episodes.jsonl``."""
    checkpoint, out = str(checkpoint), Path(out_dir)
    asking = _asking(checkpoint)
    if asking.model_config.use_ask and not asking.asks(config.ask_threshold):
        print(f"{checkpoint}: its ask head is untrained (a stage-1 checkpoint): asking is off; give --ask-threshold "
              "to ask anyway", file=sys.stderr)
    return _run(checkpoint, asking, config, out, {out: config.ask_threshold}, progress)[out][0]


def evaluate_ask_thresholds(
    checkpoint: str | os.PathLike,
    config: EvalConfig,
    thresholds: list[float],
    out_dir: str | os.PathLike,
    progress: bool = True,
) -> dict[str, Any]:
    """Play the same episodes once per ask threshold (``collabvla eval --ask-thresholds``), in one worker pool.

    The checkpoint's default threshold (calibrated, else its config's) is always among them. Each threshold's
    ``results.json`` and ``episodes.jsonl`` go to ``out_dir/threshold_<t>/``; ``out_dir/ask_sweep.json`` holds
    the trade-off (``eval.ask_sweep``), which is returned.
    """
    from collabvla.eval import ask_sweep

    if config.video:
        raise ValueError("video: a sweep plays every episode once per threshold; record one threshold's episodes "
                         "with --ask-threshold T --video instead")
    checkpoint, out = str(checkpoint), Path(out_dir)
    asking = _asking(checkpoint)
    default = _ask_threshold(asking, None)
    values = ask_sweep.sweep_thresholds(thresholds, default["value"])
    folders = {out / ask_sweep.threshold_folder(t): t for t in values}
    played = _run(checkpoint, asking, config, out, folders, progress)
    points = {t: played[folder][1] for folder, t in folders.items()}
    sweep = ask_sweep.build_sweep(config.name or Path(checkpoint).name, points, default, asdict(config))
    atomic_write_json(out / ask_sweep.SWEEP_FILE, sweep, indent=2)
    return sweep


@dataclass(frozen=True)
class _Asking:
    """What decides where a checkpoint's episodes ask: its config and its calibration (read once per run)."""

    model_config: CollabVLAConfig
    calibration: Any  # collabvla.calibration.AskCalibration | None
    ask_head_trained: bool | None = None  # meta.json's (``CollabVLA.ask_head_trained``)

    def asks(self, override: float | None) -> bool:
        """Whether its episodes ask at all (``collabvla.calibration.may_ask``, as ``CollabPolicy.asks``)."""
        from collabvla.calibration import may_ask

        return may_ask(self.model_config.use_ask, self.ask_head_trained, override is not None)


def _asking(checkpoint: str) -> _Asking:
    from collabvla.calibration import load_ask_calibration
    from collabvla.model.collabvla import META_FILE, WEIGHTS_FILE

    folder = Path(checkpoint)
    model_config = CollabVLAConfig.from_json((folder / "config.json").read_text())
    meta = folder / META_FILE
    trained = json.loads(meta.read_text()).get("ask_head_trained") if meta.is_file() else None
    return _Asking(model_config, load_ask_calibration(folder, folder / WEIGHTS_FILE), trained)


def _run(
    checkpoint: str,
    asking: _Asking,
    config: EvalConfig,
    work_dir: Path,
    groups: dict[Path, float | None],
    progress: bool,
) -> dict[Path, tuple[dict[str, Any], list[EpisodeLog]]]:
    """Play ``jobs(config)`` once per group (an output folder and the ask threshold its episodes use), all in
    one pool whose workers write videos and question frames under ``work_dir``; each folder gets its
    ``episodes.jsonl`` (streamed) and ``results.json``. Returns each folder's results and its episodes."""
    from tqdm import tqdm

    # the number the checkpoint was trained for unless asked otherwise; results.json records the one played
    config = replace(config, execute_steps=resolve_execute_steps(asking.model_config, config.execute_steps))
    folder_of = {threshold: folder for folder, threshold in groups.items()}
    todo = [replace(job, ask_threshold=t) for t in folder_of for job in jobs(config)]
    logs: dict[Path, list[EpisodeLog]] = {folder: [] for folder in groups}
    streams = {}
    for folder in groups:
        folder.mkdir(parents=True, exist_ok=True)
        streams[folder] = (folder / "episodes.jsonl").open("w")
    bar = tqdm(total=len(todo), desc=f"eval {config.name or Path(checkpoint).name}", disable=not progress)
    try:
        for job, log in _iterate(checkpoint, config, work_dir, todo):
            folder = folder_of[job.ask_threshold]
            logs[folder].append(log)
            streams[folder].write(json.dumps(asdict(log)) + "\n")
            streams[folder].flush()
            bar.update(1)
            done = [lg.success for group in logs.values() for lg in group]
            bar.set_postfix(sr=f"{100 * np.mean(done):.0f}%")
    finally:
        bar.close()
        for stream in streams.values():
            stream.close()
    out: dict[Path, tuple[dict[str, Any], list[EpisodeLog]]] = {}
    name = config.name or Path(checkpoint).name
    for folder, threshold in groups.items():
        group = sorted(logs[folder], key=lambda lg: (config.tasks.index(lg.task), lg.seed))
        results = results_from_episodes(name, group, collaborative=asking.asks(threshold))
        results["checkpoint"] = checkpoint
        results["eval_config"] = asdict(replace(config, ask_threshold=threshold))
        results["ask_threshold"] = _ask_threshold(asking, threshold)
        atomic_write_json(folder / "results.json", results, indent=2)
        out[folder] = (results, group)
    return out


def _ask_threshold(asking: _Asking, override: float | None) -> dict[str, Any]:
    """The threshold the episodes asked at and where it came from (``collabvla.calibration``)."""
    from collabvla.calibration import resolve_ask_threshold

    value, source = resolve_ask_threshold(asking.model_config.ask_threshold, asking.calibration, override)
    out: dict[str, Any] = {"value": value, "source": source}
    if asking.model_config.use_ask and not asking.asks(override):
        out["asking"] = "off: the checkpoint says its ask head is untrained (stage 1); --ask-threshold asks anyway"
    if asking.calibration is not None:
        out["calibration"] = asking.calibration.to_dict()
    return out


def _iterate(
    checkpoint: str, config: EvalConfig, out: Path, todo: list[EpisodeJob]
) -> Iterator[tuple[EpisodeJob, EpisodeLog]]:
    if config.ray is not None:
        from collabvla.eval import ray_workers

        yield from ray_workers.iterate(checkpoint, config, out, todo)
        return
    if config.workers == 1:
        worker = load_worker(checkpoint, config, str(out))
        try:
            for job in todo:
                yield job, run_episode(worker, job)
        finally:
            close_worker(worker)
        return
    ctx = mp.get_context("spawn")
    with ctx.Pool(config.workers, initializer=load_worker, initargs=(checkpoint, config, str(out))) as pool:
        yield from pool.imap_unordered(_run_job, todo)
