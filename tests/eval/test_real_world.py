"""The real-world scoring of Sec. 4.3 on hand-made outcomes and a hand-made sheet."""

from __future__ import annotations

import pytest

from collabvla.eval.metrics import REAL_WORLD_TIERS, TierOutcome, score_real_world
from collabvla.eval.report import read_real_world_sheet, render_real_latex, render_real_markdown

SHEET = """model,family,arm,trial,tier,credit,completed
collabvla,pick_place,cr5,1,basic,,1
collabvla,pick_place,cr5,1,distractors,,yes
collabvla,pick_place,cr5,1,clarification,30,
collabvla,pick_place,cr5,1,Long-horizon,,true
collabvla,pick_place,ur5,1,basic,10,1
collabvla,pick_place,ur5,1,distractors,10,0
collabvla,pick_place,ur5,1,clarification,0,
collabvla,pick_place,ur5,1,long horizon,30,no
collabvla,drawer_store,cr5,1,basic,,1
collabvla,drawer_store,cr5,1,distractors,,1
collabvla,drawer_store,cr5,1,clarification,,0
collabvla,drawer_store,cr5,1,long_horizon,,0
no_ask,pick_place,cr5,1,basic,,1
no_ask,pick_place,cr5,1,distractors,5,
no_ask,pick_place,cr5,1,clarification,,0
no_ask,pick_place,cr5,1,long_horizon,20,
"""


def test_tiers_sum_to_100():
    assert REAL_WORLD_TIERS == {"basic": 10, "distractors": 20, "clarification": 30, "long_horizon": 40}


def test_score_sheet_by_hand(tmp_path):
    sheet = tmp_path / "sheet.csv"
    sheet.write_text(SHEET)
    scores = score_real_world(read_real_world_sheet(sheet))
    # collabvla / pick_place: cr5 trial all four complete -> SR 4, Score 100;
    # ur5 trial basic only complete, 10 + 10 + 0 + 30 = 50 -> SR 1, Score 50; means 2.5 / 75
    assert scores["collabvla"]["pick_place"] == {"sr": 2.5, "score": 75.0, "trials": 2}
    # drawer_store: basic + distractors complete -> SR 2, Score 30
    assert scores["collabvla"]["drawer_store"] == {"sr": 2.0, "score": 30.0, "trials": 1}
    assert scores["collabvla"]["avg"] == {"sr": 2.25, "score": 52.5, "trials": 3}
    # no_ask: 10 + 5 + 0 + 20 = 35, only basic complete
    assert scores["no_ask"]["pick_place"] == {"sr": 1.0, "score": 35.0, "trials": 1}

    md = render_real_markdown(scores)
    assert "| pick_place | 2.5 | 75.0 | 1.0 | 35.0 |" in md
    assert "| drawer_store | 2.0 | 30.0 | – | – |" in md
    assert "| **Avg.** | 2.2 | 52.5 | 1.0 | 35.0 |" in md  # 2.25 printed to one decimal (half to even)
    tex = render_real_latex(scores)
    assert r"\toprule" in tex and "pick\\_place & 2.5 & 75.0 & 1.0 & 35.0" in tex


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"tier": "expert", "completed": True}, "tier: expected one of"),
        ({"tier": "basic", "credit": 11}, r"credit: expected points in \[0, 10\]"),
        ({"tier": "basic", "credit": 10, "completed": False}, "disagrees"),
        ({"tier": "distractors", "credit": 5, "completed": True}, "disagrees"),
        ({"tier": "basic"}, "give credit or completed"),
    ],
)
def test_tier_outcome_rejects_bad_rows(kwargs, message):
    with pytest.raises(ValueError, match=message):
        TierOutcome("m", "pick_place", **kwargs)


def test_missing_or_repeated_tier_is_an_error():
    three = [TierOutcome("m", "f", t, completed=True) for t in ("basic", "distractors", "clarification")]
    with pytest.raises(ValueError, match="missing tier"):
        score_real_world(three)
    with pytest.raises(ValueError, match="given twice"):
        score_real_world(three + [TierOutcome("m", "f", "basic", completed=False)])


def test_sheet_errors_name_the_line_or_column(tmp_path):
    bad_value = tmp_path / "bad.csv"
    bad_value.write_text("model,family,tier,completed\nm,f,basic,maybe\n")
    with pytest.raises(ValueError, match="line 2: completed"):
        read_real_world_sheet(bad_value)
    no_credit = tmp_path / "cols.csv"
    no_credit.write_text("model,family,tier\nm,f,basic\n")
    with pytest.raises(ValueError, match="'credit' or a 'completed' column"):
        read_real_world_sheet(no_credit)
    with pytest.raises(FileNotFoundError):
        read_real_world_sheet(tmp_path / "absent.csv")
