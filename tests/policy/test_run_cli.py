"""``collabvla run``: one Collab-Sim episode, printing reflections and questions, saving a captioned mp4."""

from __future__ import annotations

import subprocess
import sys

import av
import torch

from collabvla import CollabVLA, CollabVLAConfig


def test_run_one_episode_with_the_scripted_human_and_a_video(tmp_path):
    torch.manual_seed(0)
    model = CollabVLA(CollabVLAConfig.preset("tiny", proprio_dim=12))
    with torch.no_grad():
        model.ask_head.net[-1].bias.fill_(20.0)  # always ask, so a question and a reply are printed
    ckpt = model.save_pretrained(tmp_path / "ckpt")
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "collabvla.cli", "run", "--checkpoint", str(ckpt), "--task", "put_carrot_on_plate",
           "--variant", "ambiguous", "--human", "scripted", "--max-steps", "8", "--video", "--out", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "reflection:" in proc.stdout and "asked:" in proc.stdout and "human:" in proc.stdout
    videos = list((out / "videos").glob("*.mp4"))
    assert len(videos) == 1
    with av.open(str(videos[0])) as container:
        assert sum(1 for _ in container.decode(video=0)) == 8


def test_run_refuses_a_missing_checkpoint(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "collabvla.cli", "run", "--checkpoint", str(tmp_path / "x"),
                           "--task", "stack_block"], capture_output=True, text=True)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1


def test_run_with_the_web_human_answered_on_the_console(tmp_path):
    """``collabvla run --human web``: the page's API answers every question; the dialogue is logged."""
    import json
    import threading
    import urllib.request

    from collabvla.data.dialogue import dialogue_samples, read_turns

    torch.manual_seed(0)
    model = CollabVLA(CollabVLAConfig.preset("tiny", proprio_dim=12))
    with torch.no_grad():
        model.ask_head.net[-1].bias.fill_(20.0)  # always ask
    ckpt = model.save_pretrained(tmp_path / "ckpt")
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "collabvla.cli", "run", "--checkpoint", str(ckpt), "--task", "put_carrot_on_plate",
           "--variant", "ambiguous", "--human", "web", "--console-port", "0", "--timeout", "30", "--max-steps", "8",
           "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    first = proc.stdout.readline()
    assert first.startswith("operator console: http://127.0.0.1:"), first + proc.stderr.read()[-2000:]
    url = first.split(": ", 1)[1].strip()
    answered: list[int] = []
    errors: list[str] = []

    def operator() -> None:
        try:
            answer_all()
        except Exception as exc:  # surfaced by the assertion below
            errors.append(repr(exc))

    def answer_all() -> None:
        while proc.poll() is None:
            try:
                with urllib.request.urlopen(url + "api/state", timeout=5) as res:
                    sessions = json.loads(res.read())["sessions"]
            except OSError:  # the page may be slow while the simulator holds the interpreter: poll again
                continue
            for s in sessions:
                q = s["question"]
                if q and q["id"] not in answered:
                    body = json.dumps({"text": "the left one", "point": [3, 4], "question": q["id"]}).encode()
                    req = urllib.request.Request(url + f"api/sessions/{s['id']}/answer", data=body,
                                                 headers={"Content-Type": "application/json"})
                    urllib.request.urlopen(req, timeout=5).close()
                    answered.append(q["id"])
            threading.Event().wait(0.1)

    thread = threading.Thread(target=operator, daemon=True)
    thread.start()
    stdout, stderr = proc.communicate(timeout=600)
    thread.join(10)
    assert proc.returncode == 0, stderr[-2000:]
    assert answered and not errors and "human: the left one" in stdout and "dialogue log:" in stdout, (errors, stdout)
    turns = read_turns(out / "dialogue")
    assert turns and all(t.kind == "question" and t.answer == "the left one" and t.point == (3.0, 4.0) for t in turns)
    assert turns[0].after_reflection is not None and turns[0].latency_s > 0
    sources = {src for src, _ in dialogue_samples(turns, 12, 8, 4)}
    assert sources == {"dialogue/ask", "dialogue/tip"}


def test_run_injects_the_fault_it_is_given_and_reports_the_drops(tmp_path, monkeypatch, capsys):
    from types import SimpleNamespace

    import collabvla.eval.runner as runner
    from collabvla.cli import main
    from collabvla.cli_args import MODEL_FILES
    from collabvla.eval.metrics import EpisodeLog

    (tmp_path / "ckpt").mkdir()
    for name in MODEL_FILES:  # a model folder to the CLI's check; never loaded (load_worker is faked)
        (tmp_path / "ckpt" / name).write_text("{}")
    seen = {}

    def fake_episode(worker, job, **_):
        seen["fault"] = worker.config.fault
        return EpisodeLog(job.task, "basic", job.seed, True, 1.0, 3.0, num_asks=2, fault=worker.config.fault,
                          faults_injected=2, asks_after_faults=1)  # fmt: skip

    monkeypatch.setattr(runner, "load_worker", lambda ckpt, config, out: SimpleNamespace(config=config))
    monkeypatch.setattr(runner, "close_worker", lambda worker: None)
    monkeypatch.setattr(runner, "run_episode", fake_episode)
    argv = ["run", "--checkpoint", str(tmp_path / "ckpt"), "--task", "put_carrot_on_plate", "--human", "scripted",
            "--fault", "drop2", "--out", str(tmp_path / "run")]  # fmt: skip
    assert main(argv) == 0
    assert seen == {"fault": "drop2"}
    assert "fault: drop2, drops injected: 2, asks after the last: 1" in capsys.readouterr().out
