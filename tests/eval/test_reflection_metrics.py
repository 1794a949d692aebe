"""ContextReflection metrics (ask decisions, reflection text) and multimodal-retention accuracy."""

from __future__ import annotations

import pytest

from collabvla.eval.metrics import (
    ask_metrics,
    reflection_text_metrics,
    rouge_l_f,
    scene_qa_accuracy,
    token_f1,
    tokenize,
)


def test_ask_metrics_by_hand():
    # tp: items 0, 4; fp: item 3; fn: item 1; tn: item 2
    m = ask_metrics([1, 1, 0, 0, 1], [True, False, False, True, True])
    assert (m["tp"], m["fp"], m["fn"], m["tn"], m["n"]) == (2, 1, 1, 1, 5)
    assert m["accuracy"] == pytest.approx(0.6)
    assert m["precision"] == pytest.approx(2 / 3)
    assert m["recall"] == pytest.approx(2 / 3)
    assert m["f1"] == pytest.approx(2 / 3)


def test_ask_metrics_zero_division_is_zero():
    m = ask_metrics([True, False], [False, False])  # never asks
    assert m["precision"] == 0.0 and m["recall"] == 0.0 and m["f1"] == 0.0 and m["accuracy"] == 0.5


def test_ask_metrics_rejects_bad_input():
    with pytest.raises(ValueError, match="differ in length"):
        ask_metrics([1, 0], [1])
    with pytest.raises(ValueError, match="predictions"):
        ask_metrics([1], ["yes"])


def test_tokenize_strips_case_and_punctuation():
    assert tokenize("The RED cup, left-side!") == ["the", "red", "cup", "left", "side"]


def test_rouge_l_and_token_f1_by_hand():
    # LCS("the red cup is left", "the cup on the left") = the cup left = 3 -> P = R = 3/5
    assert rouge_l_f("the red cup is left", "the cup on the left") == pytest.approx(0.6)
    # order matters to ROUGE-L (LCS = 1 of 3) but not to token F1 (3 of 3 shared)
    assert rouge_l_f("left cup the", "the cup left") == pytest.approx(1 / 3)
    assert token_f1("left cup the", "the cup left") == pytest.approx(1.0)
    # token F1 clips repeats: pred has "cup" twice, reference once -> common = 2, P = 2/3, R = 1
    assert token_f1("cup cup red", "red cup") == pytest.approx(0.8)
    assert rouge_l_f("", "") == 1.0 and rouge_l_f("", "cup") == 0.0 and token_f1("cup", "") == 0.0


def test_reflection_text_metrics_means_pairs():
    m = reflection_text_metrics(
        ["the drawer is open", "ask which cup"], ["the drawer is open", "grasp the mug"]
    )
    assert m["n"] == 2
    assert m["rouge_l_f"] == pytest.approx(0.5) and m["token_f1"] == pytest.approx(0.5)
    with pytest.raises(ValueError, match="differ in length"):
        reflection_text_metrics(["a"], [])


def test_scene_qa_accuracy_normalises_answers():
    assert scene_qa_accuracy(["Red.", "two", "blue  cube"], ["red", "2", "Blue cube"]) == pytest.approx(2 / 3)
    with pytest.raises(ValueError, match="at least one"):
        scene_qa_accuracy([], [])
