"""The quickstart at its smallest budget, end to end (slow: `pytest -m slow`)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest


@pytest.mark.slow
def test_quickstart_smallest_budget_runs_end_to_end(tmp_path):
    out = tmp_path / "qs"
    cmd = [sys.executable, "-m", "collabvla.cli", "quickstart", "--minutes", "2", "--episodes", "2", "--demos", "4",
           "--out", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=3600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    for model in ("collabvla", "no_ask", "misleading"):
        results = json.loads((out / model / "results.json").read_text())
        assert results["variants"]["ambiguous"]["episodes"] == 2
    assert "Collaboration effect" in proc.stdout and "choosing a candidate at random" in proc.stdout
    assert "misleading human" in proc.stdout
    humans = {c[c.index("--out") + 1].rsplit("/", 1)[-1]: c[c.index("--human") + 1] for c in steps_of(out)
              if "--human" in c}
    assert humans == {"collabvla": "scripted", "no_ask": "scripted", "misleading": "misleading"}
    assert (out / "report" / "table2.md").is_file()
    no_ask = json.loads((out / "models" / "no_ask" / "config.json").read_text())
    assert no_ask["use_ask"] is False and no_ask["ablation"] == "no_ask"
    steps = steps_of(out)
    stage1 = next(c for c in steps if "train" in c and c[c.index("--stage") + 1] == "1")
    # the budget fixes the work: both stages run a number of steps, never a wall-clock bound
    from collabvla.quickstart import stage1_recipe, stage_steps

    assert stage1[stage1.index("--lr") + 1] == "1e-3"
    recipe = stage1_recipe("reader", stage_steps(2.0)[1])  # the default recipe's flags, in order
    assert any(stage1[i : i + len(recipe)] == recipe for i in range(len(stage1))), stage1

    trains = [c for c in steps if "train" in c]
    assert [int(c[c.index("--steps") + 1]) for c in trains] == [stage_steps(2.0)[1], stage_steps(2.0)[2]]
    assert not any("--minutes" in c for c in trains)
    assert any("--open-loop" in c for c in steps)


def steps_of(out):
    return [json.loads(line)["cmd"] for line in (out / "steps.jsonl").read_text().splitlines()]
