"""``collabvla collect``: the collection loop with stand-in experts (fast), and one real episode (slow)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from collabvla.cli import main as cli_main
from collabvla.data.lerobot_io import LeRobotEpisodes
from collabvla.data.synthetic import make_record
from collabvla.sim.collect import CollectConfig, collect

PANDA_TASKS = ("put_carrot_on_plate", "stack_block")


def flaky_expert(task: str, variant: str, seed: int, image_size: int = 64):
    """Fails on every seed that is 1 mod 3 (module level: picklable for the worker processes)."""
    return make_record(
        seed=seed,
        length=6,
        image_size=image_size,
        task=task,
        variant=variant,
        success=seed % 3 != 1,
        instruction=f"{task} #{seed}",
    )


def slow_first_expert(task: str, variant: str, seed: int, image_size: int = 64):
    """Seed 0 takes longest, so with two workers the later seeds finish before it."""
    time.sleep(1.0 if seed == 0 else 0.05)
    return flaky_expert(task, variant, seed, image_size)


def failing_expert(task: str, variant: str, seed: int, image_size: int = 64):
    return make_record(seed=seed, length=4, image_size=image_size, task=task, success=False)


class _InterruptAfter:
    """Raises KeyboardInterrupt (what Ctrl-C raises in the main process) at the n-th call."""

    def __init__(self, n: int) -> None:
        self.n, self.calls = n, 0

    def __call__(self, task, variant, seed, image_size=64):
        self.calls += 1
        if self.calls == self.n:
            raise KeyboardInterrupt
        return flaky_expert(task, variant, seed, image_size)


def _config(tmp_path, **kw) -> CollectConfig:
    base = dict(tasks=PANDA_TASKS, variant="basic", episodes=3, out=tmp_path / "demos", image_size=32)
    base.update(kw)
    return CollectConfig(**base)


def _seeds(root) -> list[tuple[str, int]]:
    ds = LeRobotEpisodes(root)
    return sorted(
        (ds.episode_meta(i)["collabvla/family"], ds.episode_meta(i)["collabvla/seed"]) for i in range(len(ds))
    )


def test_failed_episodes_are_dropped_and_reported(tmp_path):
    report = collect(_config(tmp_path), expert_fn=flaky_expert, progress=False)
    assert report.ok and report.written == {t: 3 for t in PANDA_TASKS}
    assert report.failed_seeds == {t: [1] for t in PANDA_TASKS}  # seeds 0, 2, 3 succeed
    assert _seeds(tmp_path / "demos") == sorted((t, s) for t in PANDA_TASKS for s in (0, 2, 3))
    ds = LeRobotEpisodes(tmp_path / "demos")
    assert all(ds.episode_meta(i)["collabvla/success"] for i in range(len(ds)))
    assert "dropped 2 failed expert episodes" in report.summary()


def test_interrupt_keeps_finished_episodes_and_resume_completes(tmp_path):
    report = collect(_config(tmp_path), expert_fn=_InterruptAfter(4), progress=False)
    assert report.interrupted and not report.ok
    # calls 1-3 were seeds 0 (ok), 0 (ok), 1 (failed) of the two tasks, round robin
    assert len(LeRobotEpisodes(tmp_path / "demos")) == 2
    report = collect(_config(tmp_path, resume=True), expert_fn=flaky_expert, progress=False)
    assert report.ok and report.written == {t: 3 for t in PANDA_TASKS}
    assert _seeds(tmp_path / "demos") == sorted((t, s) for t in PANDA_TASKS for s in (0, 2, 3))


def test_failure_budget_and_expert_errors(tmp_path):
    report = collect(_config(tmp_path, max_failures=2), expert_fn=failing_expert, progress=False)
    assert report.incomplete == list(PANDA_TASKS) and report.num_failed == 4 and not report.ok

    def broken(task, variant, seed, image_size=64):
        if seed == 1:
            raise RuntimeError("planner exploded")
        return flaky_expert(task, variant, seed, image_size)

    report = collect(_config(tmp_path / "b"), expert_fn=broken, progress=False)
    assert report.error and "seed 1: RuntimeError: planner exploded" in report.error
    assert len(LeRobotEpisodes(tmp_path / "b" / "demos")) >= 1


def test_two_robots_two_datasets_with_worker_processes(tmp_path):
    report = collect(
        _config(tmp_path, tasks=("pick_item", "stack_block"), episodes=2, workers=2),
        expert_fn=flaky_expert,
        progress=False,
    )
    assert report.ok, report.summary()
    assert set(report.datasets) == {"fetch", "panda"}
    assert _seeds(tmp_path / "demos" / "fetch") == [("pick_item", 0), ("pick_item", 2)]
    assert _seeds(tmp_path / "demos" / "panda") == [("stack_block", 0), ("stack_block", 2)]


def test_worker_processes_write_episodes_in_the_order_the_jobs_were_handed_out(tmp_path):
    report = collect(
        _config(tmp_path, tasks=("stack_block",), episodes=4, workers=2), expert_fn=slow_first_expert, progress=False
    )
    assert report.ok, report.summary()
    ds = LeRobotEpisodes(tmp_path / "demos")
    # seeds 0, 2, 3, 5 succeed (1 and 4 fail); seed 0 finished last but is written first, as one worker writes
    assert [ds.episode_meta(i)["collabvla/seed"] for i in range(len(ds))] == [0, 2, 3, 5]


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--task", "fly"], "unknown task 'fly'"),
        (["--task", "all", "stack_block"], "'all' cannot be combined"),
        (["--task", "stack_block", "--episodes", "0"], "--episodes: expected a positive integer"),
        (["--task", "stack_block", "--variant", "hard"], "invalid choice"),
    ],
)
def test_cli_usage_errors(tmp_path, capsys, argv, message):
    base = ["collect", "--episodes", "1", "--out", str(tmp_path / "o")]
    with pytest.raises(SystemExit) as exit_:
        cli_main(base + argv)
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1


def test_cli_refuses_non_empty_out(tmp_path, capsys):
    (tmp_path / "o").mkdir()
    (tmp_path / "o" / "x").write_text("")
    code = cli_main(["collect", "--task", "stack_block", "--episodes", "1", "--out", str(tmp_path / "o")])
    assert code == 2 and "--resume" in capsys.readouterr().err


def collect_one_real_episode(task: str, out, *flags: str) -> int:
    """``collabvla collect`` of one real ``basic`` episode of ``task`` at 32 px into ``out``; its exit code."""
    return cli_main(["collect", "--task", task, "--variant", "basic", "--episodes", "1", "--out", str(out),
                     "--image-size", "32", "--quiet", "--max-failures", "2", *flags])


@pytest.mark.slow
def test_collect_real_expert_episode_reads_back(tmp_path):
    """One real Collab-Sim episode through the CLI (about a minute here: env creation and rendering)."""
    assert collect_one_real_episode("pick_item", tmp_path / "real") == 0
    ds = LeRobotEpisodes(tmp_path / "real")
    ep = ds[0]
    assert len(ds) == 1 and ep.frames["observation.images.front"].shape[1:] == (32, 32, 3)
    assert ep.script is not None and ep.meta["collabvla/family"] == "pick_item"
    assert np.isfinite(ep.columns["action"]).all() and ep.columns["plan"][0]


def wrist_expert(task: str, variant: str, seed: int, image_size: int = 64, wrist_camera: bool = False):
    """A stand-in that records the wrist camera when asked (as ``run_expert(wrist_camera=True)``)."""
    return make_record(
        seed=seed,
        length=5,
        image_size=image_size,
        task=task,
        variant=variant,
        instruction=f"{task} #{seed}",
        wrist_camera=wrist_camera,
    )


def test_wrist_camera_is_passed_only_when_set_and_written(tmp_path):
    calls = []

    def expert(task, variant, seed, **kwargs):
        calls.append(kwargs)
        return wrist_expert(task, variant, seed, **kwargs)

    report = collect(_config(tmp_path, tasks=("stack_block",), episodes=2, wrist_camera=True), expert, progress=False)
    assert report.ok and calls == [{"image_size": 32, "wrist_camera": True}] * 2
    ds = LeRobotEpisodes(tmp_path / "demos")
    assert ds.camera_keys == ["observation.images.front", "observation.images.wrist"]
    assert ds[1].frames["observation.images.wrist"].shape == (5, 32, 32, 3)
    calls.clear()
    collect(_config(tmp_path / "b", tasks=("stack_block",), episodes=1), expert, progress=False)
    assert calls == [{"image_size": 32}]  # off: an expert function without the keyword keeps working
    assert LeRobotEpisodes(tmp_path / "b" / "demos").camera_keys == ["observation.images.front"]


@pytest.mark.parametrize("wrist_first", [True, False])
def test_resume_with_another_camera_set_fails_before_playing(tmp_path, capsys, wrist_first):
    out = tmp_path / "demos"
    collect(
        _config(tmp_path, tasks=("stack_block",), episodes=1, wrist_camera=wrist_first), wrist_expert, progress=False
    )
    calls = []

    def expert(task, variant, seed, **kwargs):
        calls.append(seed)
        return wrist_expert(task, variant, seed, **kwargs)

    config = _config(tmp_path, tasks=("stack_block",), episodes=2, resume=True, wrist_camera=not wrist_first)
    with pytest.raises(ValueError, match="wrist camera .*--wrist-camera") as err:
        collect(config, expert, progress=False)
    assert str(out) in str(err.value) and not calls
    # the CLI says so in one line (before any expert runs: none is made here)
    argv = [
        "collect",
        "--task",
        "stack_block",
        "--variant",
        "basic",
        "--episodes",
        "2",
        "--out",
        str(out),
        "--resume",
        "--quiet",
        *(["--wrist-camera"] if not wrist_first else []),
    ]
    assert cli_main(argv) == 2
    err_text = capsys.readouterr().err
    assert "observation.images.wrist" in err_text and len(err_text.strip().splitlines()) == 1
    assert len(LeRobotEpisodes(out)) == 1


@pytest.mark.slow
def test_collect_real_expert_episode_with_wrist_camera(tmp_path):
    """One real Panda episode with the wrist camera through the CLI: both cameras read back, and differ."""
    assert collect_one_real_episode("put_carrot_on_plate", tmp_path / "real", "--wrist-camera") == 0
    ep = LeRobotEpisodes(tmp_path / "real")[0]
    front, wrist = ep.frames["observation.images.front"], ep.frames["observation.images.wrist"]
    assert front.shape == wrist.shape == (ep.length, 32, 32, 3)
    assert np.abs(front.astype(int) - wrist.astype(int)).mean() > 5  # another view, not a copy
    assert wrist.std() > 5  # not a blank frame
    item = ep.script["subgoals"][0]["object"]
    close = int(np.argmax(ep.columns["action"][:, -1] < 0))  # the first closed-gripper step: the grasp
    x0, y0, x1, y1 = ep.wrist_object_boxes[close][item]  # from the wrist the item sits between the fingers
    assert abs((x0 + x1) / 2 - 16) < 8 and (x1 - x0) > 8
    from collabvla.data.demos import load_demos

    proprio_dim = int(ep.columns["observation.state"].shape[1])
    demo = load_demos([tmp_path / "real"], 32, proprio_dim, 4, wrist_camera=True)[0][0]
    np.testing.assert_array_equal(demo.wrist_frames, wrist)
    np.testing.assert_array_equal(demo.frames, front)


def slow_expert(task: str, variant: str, seed: int, image_size: int = 64):
    import time

    time.sleep(0.3)
    return flaky_expert(task, variant, seed, image_size)


def test_ctrl_c_keeps_finished_episodes(tmp_path):
    """A real SIGINT to a running collection: it stops, reports, and every finished demo reads back."""
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    code = (
        f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); "
        "from pathlib import Path; from collabvla.sim.collect import CollectConfig, collect; "
        "from test_collect import slow_expert; "
        f"r = collect(CollectConfig(tasks=('stack_block',), variant='basic', episodes=50, "
        f"out=Path({str(tmp_path / 'demos')!r}), image_size=32), expert_fn=slow_expert, progress=False); "
        "print('INTERRUPTED' if r.interrupted else 'DONE', r.written['stack_block'], flush=True)"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not (tmp_path / "demos/meta/episodes").exists():
        time.sleep(0.1)
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=60)
    status, written = out.split()[-2:]
    assert status == "INTERRUPTED" and int(written) >= 1
    assert len(LeRobotEpisodes(tmp_path / "demos")) == int(written)
