"""``collabvla table2``: the plan of steps and what the rows share, the dry run, resuming with a fake command runner
(which writes hand-made results), the orderings it writes, bad flags; end to end at the smallest budget (slow)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from collabvla import table2
from collabvla.benchmark import DIT_ONLY_SETTINGS, EVAL_SEED, STAGE1_SETTINGS
from collabvla.cli import main
from collabvla.eval.metrics import EpisodeLog, results_from_episodes
from collabvla.steps import AblationCopy, Step

TASKS = ["pick_item", "move_near"]


def _flag(cmd, flag: str) -> str:
    return cmd[list(cmd).index(flag) + 1]


def _plan(out: Path, source: Path | None = None) -> dict[str, Step]:
    sizes = table2.plan_sizes(0.1, demos=2, episodes=1)
    return {s.name: s for s in table2.plan(out, TASKS, sizes, 2, 0, "1", source)}


def test_the_plan_trains_what_each_row_needs_and_shares_the_rest(tmp_path):
    steps = _plan(tmp_path)
    stage1 = [n for n in steps if n.startswith("stage1_")]
    stage2 = [n for n in steps if n.startswith("stage2_")]
    assert stage1 == ["stage1_collabvla", "stage1_no_mg", "stage1_no_film", "stage1_no_moe", "stage1_pi0",
                      "stage1_pi0_collab", "stage1_openvla", "stage1_openvla_collab"]
    assert set(stage2) == {f"stage2_{arm}" for arm in ("collabvla", "no_mg", "no_film", "no_moe", "no_ref",
                                                       "pi0_collab", "openvla_collab")}  # plain ones do not reflect
    assert [n for n in steps if n.startswith(("collect", "stage0"))] == ["collect_mix", "collect_ambiguous", "stage0"]
    for name in stage1:  # the benchmark's stage-1 recipe, the ablation's switch on top
        cmd = steps[name].cmd
        tokens = name.startswith("stage1_openvla")  # the token head: without the DiT's frames and warm-up
        assert all(s in cmd for s in STAGE1_SETTINGS if not tokens or not s.startswith(DIT_ONLY_SETTINGS))
        assert _flag(cmd, "--backbone").endswith("stage0/backbone")
        assert ("data.action_frames=8" in cmd) != tokens and ("train.action_warmup_steps=0" in cmd) == tokens
        switch = "--baseline" if name.startswith(("stage1_pi0", "stage1_openvla")) else "--ablation"
        assert (switch in cmd) == (name != "stage1_collabvla")
        if name != "stage1_collabvla":
            assert _flag(cmd, switch) == name.removeprefix("stage1_")
    collab1 = tmp_path / "train" / "collabvla" / "stage1" / "model"
    collab2 = tmp_path / "train" / "collabvla" / "stage2" / "model"
    assert steps["no_tuning"].copy == AblationCopy(collab1, tmp_path / "models" / "no_tuning", "no_tuning",
                                                   steps["no_tuning"].copy.note)
    assert steps["no_ref_stage1"].copy.source == collab1 and steps["no_ref_stage1"].copy.ablation == "no_ref"
    assert _flag(steps["stage2_no_ref"].cmd, "--init") == str(steps["no_ref_stage1"].copy.target)
    assert steps["no_ask"].copy.source == collab2 and steps["no_ask"].copy.ablation == "no_ask"
    evals = {n.removeprefix("eval_"): s.cmd for n, s in steps.items() if n.startswith("eval_")}
    assert list(evals) == [r.name for r in table2.ROWS]
    for row, cmd in evals.items():  # every row on the same seeds, variant, families and episodes
        assert (_flag(cmd, "--seed"), _flag(cmd, "--variant"), _flag(cmd, "--episodes")) == (str(EVAL_SEED), "mix", "1")
        assert list(cmd[cmd.index("--task") + 1:cmd.index("--variant")]) == TASKS
        assert _flag(cmd, "--out") == str(tmp_path / row) and _flag(cmd, "--name") == row
    assert _flag(evals["misleading"], "--human") == "misleading" and _flag(evals["collabvla"], "--human") == "scripted"
    assert _flag(evals["misleading"], "--checkpoint") == _flag(evals["collabvla"], "--checkpoint") == str(collab2)
    assert _flag(evals["no_ask"], "--checkpoint") == str(tmp_path / "models" / "no_ask")
    assert _flag(evals["pi0"], "--checkpoint") == str(tmp_path / "train" / "pi0" / "stage1" / "model")
    report = steps["report"].cmd
    assert _flag(report, "--labels").split(",") == [r.label for r in table2.ROWS]
    assert list(steps)[-1] == "report"


def _benchmark_dir(root: Path, tasks: list[str]) -> Path:
    for name in ("collect_mix", "collect_ambiguous", "stage0"):
        (root / "steps").mkdir(parents=True, exist_ok=True)
        cmd = ["python", "-m", "collabvla.cli", "collect", "--task", *tasks, "--variant", "mix"]
        (root / "steps" / f"{name}.json").write_text(json.dumps({"cmd": cmd, "seconds": 1.0}))
    for variant in ("mix", "ambiguous"):
        (root / "data" / variant / "meta").mkdir(parents=True)
        (root / "data" / variant / "meta" / "info.json").write_text("{}")
    (root / "stage0" / "backbone").mkdir(parents=True)
    return root


def test_from_benchmark_reuses_its_demos_and_stage_0(tmp_path):
    source = _benchmark_dir(tmp_path / "bench", TASKS)
    steps = _plan(tmp_path / "t2", source)
    assert not [n for n in steps if n.startswith(("collect", "stage0"))]
    cmd = steps["stage1_no_mg"].cmd
    assert _flag(cmd, "--backbone") == str(source / "stage0" / "backbone")
    assert _flag(cmd, "--data") == str(source / "data" / "mix")


def test_dry_run_prints_every_step_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "t2"
    argv = ["table2", "--dry-run", "--minutes", "0.1", "--task", *TASKS, "--out", str(out), "--max-steps", "7"]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    for name in _plan(out):
        assert f"[{name}] " in printed, name
    evals = [ln for ln in printed.splitlines() if ln.startswith("[eval_")]
    assert len(evals) == 12 and all(ln.endswith("--max-steps 7") for ln in evals)
    assert "12 rows on 2 families" in printed and not out.exists()


def _fake_results(cmd) -> None:
    """What ``collabvla eval`` would write: hand-made episodes whose orderings are known (docstring of the test)."""
    name, out = _flag(cmd, "--name"), Path(_flag(cmd, "--out"))
    rate = {"collabvla": 95, "no_mg": 80, "no_ask": 65, "no_film": 50, "no_ref": 20, "no_moe": 35, "no_tuning": 5,
            "pi0": 30, "pi0_collab": 40, "openvla": 25, "openvla_collab": 35, "misleading": 30}[name]
    asks = {"collabvla": 1, "no_mg": 2, "no_film": 3, "pi0_collab": 4, "openvla_collab": 6, "misleading": 1}
    seconds = 1.0 if name == "no_ask" else 4.0
    logs = [EpisodeLog(task, "mix", EVAL_SEED + i, i < rate, 1.0 if i < rate else 0.0, seconds,
                       num_asks=asks.get(name, 0)) for task in TASKS for i in range(100)]
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results_from_episodes(name, logs, name in asks)))


@pytest.fixture
def fake_commands(monkeypatch):
    """Commands recorded instead of run (eval writes hand-made results, report runs for real); copies recorded."""
    ran, copied = [], []

    def runner(cmd):
        ran.append(list(cmd))
        if cmd[3] == "eval":
            _fake_results(cmd)
        return main(list(cmd[3:])) if cmd[3] == "report" else 0

    monkeypatch.setattr("collabvla.steps.run_command", runner)
    monkeypatch.setattr("collabvla.steps.copy_with_ablation", lambda s, t, a: copied.append((s.name, t.name, a)))
    monkeypatch.setattr("collabvla.quickstart.idle_cpus", lambda interval=1.0: 1.0)
    return ran, copied


def test_a_rerun_skips_finished_steps_and_an_interrupted_training_resumes(tmp_path, fake_commands, capsys):
    """The fake rows: SR falls along the paper's chain except No-Ref (20%) below No-MoE (35%), 200 episodes each;
    pi0 30%, pi0-Collab 40%, OpenVLA 25%, OpenVLA-Collab 35%; No-Ask takes 1 s per episode, the others 4 s;
    CollabVLA asks once per episode, No-MG twice, No-FiLM 3 times, pi0-Collab 4 times, OpenVLA-Collab 6 times."""
    ran, copied = fake_commands
    out = tmp_path / "t2"
    argv = ["table2", "--minutes", "0.1", "--task", *TASKS, "--out", str(out), "--bootstrap", "50"]
    assert main(argv) == 0
    names = [p.stem for p in (out / "steps").glob("*.json")]
    assert len(names) == 2 + 1 + 15 + 12 and "report" not in names  # collections, stage 0, trainings, evaluations
    assert len(ran) == len(names) + 1 and ran[-1][3] == "report"  # the report runs every time, unrecorded
    assert sorted(a for _, _, a in copied) == ["no_ask", "no_ref", "no_tuning"]
    found = json.loads((out / "orderings.json").read_text())
    holds = {c["claim"]: c["holds"] for c in found["claims"]}
    assert holds["SR: No-Ref > No-MoE"] is False and holds["SR: CollabVLA > No-MG"] is True
    assert sum(v is True for k, v in holds.items() if k.startswith("SR: ")) == 5
    assert holds["SR chain: CollabVLA > No-MG > No-Ask > No-FiLM > No-Ref > No-MoE > No-Tuning"] is False
    assert holds["No-Ask is the fastest (lowest Time) of CollabVLA and its ablations"] is True
    assert holds["CollabVLA has a higher SR than the baselines"] is True
    dream = next(c for c in found["claims"] if c["metric"] == "dream")
    assert dream["holds"] is True and dream["than"] == ["no_mg", "no_film", "pi0_collab", "openvla_collab"]
    assert found["rows"]["no_ask"]["dream"] is None and found["rows"]["no_ask"]["time"]["value"] == 5
    assert found["rows"]["collabvla"]["sr"]["low"] < 95 < found["rows"]["collabvla"]["sr"]["high"]
    table = (out / "report" / "table2.md").read_text()
    assert all(f"| {r.label} |" in table for r in table2.ROWS)
    capsys.readouterr()

    record = out / "steps" / "stage1_no_film.json"  # as if stage 1 of No-FiLM had been interrupted
    record.unlink()
    (out / "train" / "no_film" / "stage1" / "checkpoints" / "step-5").mkdir(parents=True)
    ran.clear()
    assert main(argv) == 0
    assert [c[3] for c in ran] == ["train", "report"] and ran[0][4:6] == ["--stage", "1"] and "--resume" in ran[0]
    again = capsys.readouterr().out
    assert all(f"[{n}] done already, skipped" in again for n in names if n != "stage1_no_film")


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--minutes", "0"], "--minutes"),
        (["--task", "fly_away"], "fly_away"),
        (["--bootstrap", "-3"], "--bootstrap"),
        (["--from-benchmark", "{tmp}/nowhere"], "not a benchmark"),
        (["--from-benchmark", "{tmp}/bench", "--task", "stack_block"], "no stack_block"),
        (["--out", "{tmp}/bench", "--from-benchmark", "{tmp}/bench"], "another --out"),
        (["--out", "{tmp}/ran"], "holds a benchmark run"),
    ],
)
def test_bad_flags_are_one_line_and_exit_2(tmp_path, capsys, argv, message):
    _benchmark_dir(tmp_path / "bench", TASKS)
    (tmp_path / "ran" / "steps").mkdir(parents=True)
    (tmp_path / "ran" / "steps" / "stage1.json").write_text("{}")
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    if "--out" not in argv:
        argv += ["--out", str(tmp_path / "t2")]
    try:
        code = main(["table2", "--dry-run", "--task", *TASKS, *argv])
    except SystemExit as exc:
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2 and message in err and err.count("\n") == 1, err


@pytest.mark.slow
def test_table2_smallest_budget_runs_end_to_end_and_resumes(tmp_path):
    out = tmp_path / "t2"
    cmd = [sys.executable, "-m", "collabvla.cli", "table2", "--minutes", "0.1", "--task", "open_close_drawer",
           "--demos", "3", "--episodes", "1", "--max-steps", "40", "--bootstrap", "100", "--out", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=3600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    for row in table2.ROWS:
        results = json.loads((out / row.name / "results.json").read_text())
        assert set(results["tasks"]) == {"open_close_drawer"} and results["model"] == row.name
    found = json.loads((out / "orderings.json").read_text())
    assert set(found["rows"]) == {r.name for r in table2.ROWS}
    assert all(c["holds"] in (True, False, "undecided") for c in found["claims"])
    assert (out / "report" / "table2.tex").is_file() and (out / "report" / "sr_vs_dream.png").is_file()
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=3600)
    assert again.returncode == 0, again.stderr[-3000:]
    names = [p.stem for p in (out / "steps").glob("*.json")]
    assert len(names) == 30 and all(f"[{n}] done already, skipped" in again.stdout for n in names)
