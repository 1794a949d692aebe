"""`collabvla report` renders Table 2 (Markdown, LaTeX, PNGs) from saved results.json files."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from PIL import Image

from collabvla.cli import main
from collabvla.eval.metrics import EpisodeLog, results_from_episodes
from collabvla.eval.report import build_sim_table, load_results, render_sim_latex, render_sim_markdown


def _episodes(asked: bool) -> list[EpisodeLog]:
    """Ambiguous pick_item: the asking model succeeds 3/4, the other 1/4; stack_block is shared."""
    logs = []
    for seed in range(4):
        success = seed < (3 if asked else 1)
        logs.append(
            EpisodeLog(
                "pick_item",
                "ambiguous",
                seed,
                success,
                1.0 if success else 0.5,
                12.0 + seed,
                num_asks=1 if asked else 0,
            )
        )
    logs.append(
        EpisodeLog(
            "stack_block", "long_horizon", 9, True, 1.0, 30.0 if asked else 40.0, num_asks=2 if asked else 0
        )
    )
    return logs


def _save(run_dir: Path, results: dict) -> Path:
    run_dir.mkdir(parents=True)
    (run_dir / "results.json").write_text(json.dumps(results))
    return run_dir


@pytest.fixture()
def runs(tmp_path) -> list[Path]:
    collab = _save(tmp_path / "runs" / "collabvla", results_from_episodes("collabvla", _episodes(True), True))
    # a row that does not ask is not collaborative: its Dream is blank (Table 2's note), as collabvla eval writes it
    no_ask = _save(tmp_path / "runs" / "no_ask", results_from_episodes("no_ask", _episodes(False), False))
    return [collab, no_ask]


def test_table_values_and_renderings(runs):
    table = build_sim_table([load_results(r) for r in runs])
    assert table.models == ["collabvla", "no_ask"] and table.tasks == ["pick_item", "stack_block"]
    assert table.sr["collabvla"]["pick_item"] == 75.0 and table.sr["no_ask"]["pick_item"] == 25.0
    # Time: pick_item raw 13.0 vs 12.0 and stack_block 30 vs 40 -> collabvla 95 and 5, no_ask 5 and 95
    assert table.time_per_task["collabvla"] == {"pick_item": 95, "stack_block": 5}
    assert table.time == {"collabvla": 50.0, "no_ask": 50.0}
    assert table.dream == {"collabvla": 1.5, "no_ask": None}

    md = render_sim_markdown(table)
    assert "**Fetch Robot**: Pick Item" in md and "**WidowX Robot**: Stack Block" in md
    assert "| collabvla | **75.0** | **0.88** | 100.0 | 1.00 | 50/1.5 |" in md
    assert "| no_ask | 25.0 | 0.62 | 100.0 | 1.00 | 50/– |" in md
    tex = render_sim_latex(table)
    assert r"\toprule" in tex and r"\midrule" in tex and r"\bottomrule" in tex
    assert r"\multicolumn{2}{c}{\textbf{Fetch Robot}}" in tex and r"\cmidrule(lr){2-3}" in tex
    assert r"collabvla & \textbf{75.0} & \textbf{0.88} & 100.0 & 1.00 & 50/1.5 \\" in tex
    assert r"no\_ask & 25.0 & 0.62 & 100.0 & 1.00 & 50/$-$ \\" in tex


def test_cli_writes_markdown_latex_and_valid_pngs(runs, tmp_path, capsys):
    out = tmp_path / "report"
    assert main(["report", *map(str, runs), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| collabvla | **75.0**" in printed and "ambiguous sr" in printed and str(out) in printed
    assert "| collabvla | 75.0 (4) |" in printed  # SR by variant
    assert "75.0" in (out / "table2.md").read_text() and "75.0" in (out / "table2.tex").read_text()
    for name in ("sr_per_task.png", "sr_vs_dream.png"):
        with Image.open(out / name) as img:
            img.verify()
            assert img.format == "PNG"
        with Image.open(out / name) as img:
            assert img.size[0] > 300 and img.size[1] > 300
    assert not list(out.glob(".tmp-*"))  # no temp file of the atomic writes is left


def test_cli_reports_the_injected_faults_of_the_runs_that_have_them(runs, tmp_path, capsys):
    def faulted(asks_after: int) -> list[EpisodeLog]:
        return [
            EpisodeLog("put_carrot_on_plate", "basic", seed, seed == 0, 1.0 if seed == 0 else 0.5, 20.0,
                       num_asks=asks_after + 1, fault="drop2", faults_injected=2, asks_after_faults=asks_after)
            for seed in range(2)
        ]  # fmt: skip

    human = _save(tmp_path / "f" / "scripted", results_from_episodes("scripted", faulted(1), True))
    nobody = _save(tmp_path / "f" / "none", results_from_episodes("none", faulted(0), True))
    out = tmp_path / "report"
    assert main(["report", str(human), str(nobody), runs[0].as_posix(), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    faults = (out / "faults.md").read_text()
    assert "Injected faults" in printed and faults.strip() in printed
    assert "| scripted | drop2 | 2 | 50.0 | 2 | 50.0 | 2.0 | 1.0 | 100.0 |" in faults
    assert "| none | drop2 | 2 | 50.0 | 2 | 50.0 | 1.0 | 0.0 | 0.0 |" in faults
    assert "collabvla" not in faults  # a run without faults has no row
    assert main(["report", *map(str, runs), "--out", str(tmp_path / "plain")]) == 0
    assert not (tmp_path / "plain" / "faults.md").exists() and "Injected faults" not in capsys.readouterr().out


def test_cli_default_out_is_beside_the_runs(runs):
    assert main(["report", str(runs[0] / "results.json"), str(runs[1])]) == 0
    assert (runs[0].parent / "report" / "table2.tex").is_file()


def test_single_model_report_notes_time(runs, tmp_path, capsys):
    assert main(["report", str(runs[0]), "--out", str(tmp_path / "one")]) == 0
    assert "Only one model" in capsys.readouterr().out


def test_cli_real_world_sheet(tmp_path, capsys):
    rows = ["model,family,tier,completed"] + [
        f"collabvla,pick_place,{t},1" for t in ("basic", "distractors", "clarification", "long_horizon")
    ]
    (tmp_path / "sheet.csv").write_text("\n".join(rows) + "\n")
    assert main(["report", "--real-world", str(tmp_path / "sheet.csv"), "--out", str(tmp_path / "o")]) == 0
    assert "| pick_place | 4.0 | 100.0 |" in capsys.readouterr().out
    assert json.loads((tmp_path / "o" / "real_world.json").read_text())["collabvla"]["avg"]["score"] == 100.0


@pytest.mark.parametrize(
    ("setup", "message"),
    [
        ("missing", "no such file or folder"),
        ("empty_dir", "no results.json in"),
        ("bad_json", "not valid JSON"),
        ("bad_schema", "tasks.pick_item.sr: expected a percentage"),
    ],
)
def test_cli_bad_inputs_exit_2_with_one_line(tmp_path, capsys, setup, message):
    target = tmp_path / "run"
    if setup != "missing":
        target.mkdir()
    if setup == "bad_json":
        (target / "results.json").write_text("{not json")
    if setup == "bad_schema":
        bad = {
            "model": "m",
            "tasks": {"pick_item": {"sr": 0.7, "len": 0.5, "time_s": 1, "dream": None, "episodes": 2}},
        }
        bad["tasks"]["pick_item"]["sr"] = 170.0
        (target / "results.json").write_text(json.dumps(bad))
    assert main(["report", str(target), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1


def test_cli_needs_something_to_report(capsys):
    assert main(["report"]) == 2
    assert "RUN_DIR, --real-world SHEET.csv or --ask-sweep DIR" in capsys.readouterr().err


def test_metrics_and_report_stay_light():
    """The metrics and the report never pull in the simulator or torch (they run anywhere)."""
    code = (
        "import sys, collabvla.eval.metrics, collabvla.eval.report, collabvla.eval.judge;"
        "import collabvla.eval.report_cli, collabvla.eval.intervals, collabvla.eval.orderings;"
        "heavy = [m for m in ('torch', 'mani_skill', 'sapien', 'transformers') if m in sys.modules];"
        "print(','.join(heavy))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == ""
