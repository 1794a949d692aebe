"""The operator console without a browser: its JSON API, its safety rules, and the policy server behind it.

A fake robot (our websocket client) drives an ``EchoPolicy`` session; the operator is played by HTTP requests
to the console's API, as the page sends them (test_console_browser.py drives the real page).
"""

from __future__ import annotations

import json
import threading
import urllib.error
import urllib.request
import zipfile
from io import BytesIO

import numpy as np
import pytest

from collabvla.data.dialogue import dialogue_samples, read_turns
from collabvla.policy.human import CUE_ONLY_TIP, HumanReply
from collabvla.serving.client import CollabClient
from collabvla.serving.console import Console, WebHuman, validate_reply
from collabvla.serving.console_http import ConsoleServer, check_binding
from tests.serving.serving_fakes import frame


@pytest.fixture
def console(tmp_path):
    console = Console(tmp_path / "logs", timeout_s=10.0)
    with ConsoleServer(console, "127.0.0.1", 0) as page:
        console.page = page
        yield console
    console.shutdown()


def _http(page, path, body=None, headers=None, method=None):
    data = None if body is None else json.dumps(body).encode()
    hdrs = {"Content-Type": "application/json"} if body is not None else {}
    req = urllib.request.Request(
        page.url.rstrip("/") + path, data=data, headers={**hdrs, **(headers or {})}, method=method
    )
    try:
        with urllib.request.urlopen(req, timeout=10) as res:
            return res.status, res.headers, res.read()
    except urllib.error.HTTPError as err:
        return err.code, err.headers, err.read()


def _state(page) -> dict:
    return json.loads(_http(page, "/api/state")[2])


def _answer_when_asked(console, page, **reply) -> threading.Thread:
    """The operator: waits for the question on the page, then posts ``reply`` to it."""

    def operator() -> None:
        assert console.wait_for(lambda s: any(x["question"] for x in s["sessions"]), 10)
        session = next(x for x in _state(page)["sessions"] if x["question"])
        status, _, body = _http(
            page, f"/api/sessions/{session['id']}/answer", {**reply, "question": session["question"]["id"]}
        )
        assert status == 200 and json.loads(body) == {"delivered": "answer"}, body

    thread = threading.Thread(target=operator, daemon=True)
    thread.start()
    return thread


def test_the_operator_answers_a_served_robot_with_text_and_a_point(serve, console) -> None:
    server = serve(console=console)
    page = console.page
    operator = _answer_when_asked(console, page, text="the red one", point=[5, 7])
    with CollabClient(port=server.port) as robot:
        reply = robot.step(frame(), np.zeros(8), prompt="pick which cube")
        operator.join(10)
        # the reply of the second pass, as a human_tip + tip_point answer request gets it over the wire
        assert reply["asked"] and reply["question"] == "Which cube do you mean?"
        assert reply["human_reply"] == "the red one" and reply["visual_cue"] == {"kind": "point", "xy": [5.0, 7.0]}
        assert "tip the red one" in reply["reflection"] and "goals 1" in reply["reflection"]
        assert reply["server_timing"]["human_ms"] > 0
        reply = robot.step(frame(1), np.zeros(8))  # the next step: the answer is logged with its frame
    assert console.wait_for(lambda s: not s["sessions"][0]["connected"], 5)
    state = _state(page)["sessions"][0]
    assert state["step"] == 3 and not state["connected"] and state["frame_size"] == [32, 32]
    (turn,) = state["dialogue"]
    assert (turn["kind"], turn["question"], turn["answer"], turn["point"]) == (
        "question",
        "Which cube do you mean?",
        "the red one",
        [5.0, 7.0],
    )
    assert turn["latency_s"] > 0 and not turn["timed_out"] and "tip the red one" in turn["after_reflection"]

    # the log, downloaded from the page, reads back as training samples
    status, headers, data = _http(page, f"/api/sessions/{state['id']}/dialogue.zip")
    assert status == 200 and headers["Content-Type"] == "application/zip"
    names = zipfile.ZipFile(BytesIO(data)).namelist()
    assert any(n.endswith("episode_0001/dialogue.jsonl") for n in names)
    assert any(n.endswith("frames/0001.png") for n in names) and any(n.endswith("0001_after.png") for n in names)
    ask, tip = dialogue_samples(read_turns(console.log_dir), proprio_dim=8, chunk_size=8, action_dim=4)
    assert ask[0] == "dialogue/ask" and ask[1].ask == 1.0 and ask[1].reflection == "Which cube do you mean?"
    np.testing.assert_array_equal(ask[1].image, frame())
    assert tip[0] == "dialogue/tip" and tip[1].ask == 0.0 and tip[1].human_tip == "the red one"
    assert len(tip[1].goal_images) == 1 and tuple(tip[1].goal_images[0][7, 5]) == (255, 0, 255)
    assert not tip[1].imitate and tip[1].actions.shape == (8, 4) and tip[1].proprio.shape == (8,)


def test_an_unanswered_question_times_out_and_the_policy_goes_on(serve, tmp_path) -> None:
    console = Console(tmp_path / "logs", timeout_s=0.3)
    server = serve(console=console)
    with CollabClient(port=server.port) as robot:
        reply = robot.step(frame(), np.zeros(8), prompt="pick which cube")
    assert reply["asked"] and reply["human_reply"] is None and "tip None" in reply["reflection"]
    assert reply["step"] == 1 and reply["server_timing"]["human_ms"] >= 250
    (turn,) = read_turns(console.log_dir)
    assert turn.timed_out and turn.answer is None and turn.after_frame is None
    (sample,) = dialogue_samples([turn], 8, 8, 4)  # still an ask-1 sample: the question at its frame
    assert sample[0] == "dialogue/ask"


def test_a_volunteered_tip_joins_the_next_observation(serve, console) -> None:
    server = serve(console=console)
    page = console.page
    with CollabClient(port=server.port) as robot:
        robot.step(frame(), np.zeros(8), prompt="pick the cube")
        sid = _state(page)["sessions"][0]["id"]
        status, _, body = _http(page, f"/api/sessions/{sid}/answer", {"text": "", "box": [1, 2, 20, 30]})
        assert status == 200 and json.loads(body) == {"delivered": "tip"}
        reply = robot.step(frame(1), np.zeros(8))
        assert reply["human_reply"] == CUE_ONLY_TIP and reply["visual_cue"]["kind"] == "box"
        assert "goals 1" in reply["reflection"] and not reply["asked"]
        robot.step(frame(2), np.zeros(8))
    assert console.wait_for(lambda s: not s["sessions"][0]["connected"], 5)
    (turn,) = read_turns(console.log_dir)
    assert turn.kind == "tip" and turn.box == (1.0, 2.0, 20.0, 30.0) and turn.latency_s is None


def test_replies_are_checked() -> None:
    assert validate_reply(" left ", None, None, None) == HumanReply("left")
    for args, message in [
        (("", None, None, (32, 32)), "type a tip"),
        (("x", [1, 2], [0, 0, 3, 3], (32, 32)), "not both"),
        (("x", [40, 2], None, (32, 32)), "outside the 32x32 frame"),
        (("x", None, [5, 5, 2, 9], (32, 32)), "x0 < x1"),
        (("x", [True, 2], None, (32, 32)), "pixel coordinates"),
        (("x", [1, 2], None, None), "no frame"),
        (("x" * 5000, None, None, None), "limit"),
        ((3, None, None, None), "expected a string"),
    ]:
        with pytest.raises(ValueError, match=message):
            validate_reply(*args)


def test_safe_by_default(tmp_path) -> None:
    with pytest.raises(ValueError, match="needs an API key"):
        check_binding("0.0.0.0", None)
    check_binding("0.0.0.0", "k")
    console = Console(tmp_path, timeout_s=1.0)
    with ConsoleServer(console, "127.0.0.1", 0, api_key="s3cret") as page:
        assert _http(page, "/")[0] == 401 and _http(page, "/api/state")[0] == 401
        assert _http(page, "/api/state", headers={"Authorization": "Api-Key wrong"})[0] == 401
        assert _http(page, "/api/state", headers={"Authorization": "Api-Key s3cret"})[0] == 200
        status, headers, body = _http(page, "/?token=s3cret")
        assert status == 200 and b"console.js" in body
        assert (
            "script-src 'self'" in headers["Content-Security-Policy"]
            and "inline" not in headers["Content-Security-Policy"]
        )
        assert headers["X-Content-Type-Options"] == "nosniff"
    with ConsoleServer(console, "127.0.0.1", 0) as page:
        assert _http(page, "/", headers={"Host": "evil.example:80"})[0] == 403  # DNS rebinding
        sid = console.open("robot")
        console.observe(sid, instruction="x", episode=1, step=1, image=frame(), reflection="r", ask_probability=0.2)
        plain = urllib.request.Request(
            page.url + f"api/sessions/{sid}/answer", data=b'{"text": "hi"}', headers={"Content-Type": "text/plain"}
        )
        with pytest.raises(urllib.error.HTTPError) as err:  # a cross-site form cannot post JSON
            urllib.request.urlopen(plain, timeout=5)
        assert err.value.code == 415
        assert _http(page, f"/api/sessions/{sid}/answer", {"text": ""})[0] == 400
        assert _http(page, "/api/sessions/nope/answer", {"text": "x"})[0] == 404
        status, headers, png = _http(page, f"/api/sessions/{sid}/frame.png")
        assert status == 200 and png.startswith(b"\x89PNG") and headers["Content-Type"] == "image/png"


def test_the_web_human_in_a_local_episode(tmp_path) -> None:
    """``collabvla run --human web``: the human the policy calls, and the steps run_episode reports."""
    console = Console(tmp_path, timeout_s=5.0)
    human = WebHuman(console, label="stack_block seed 1")
    assert human.before_step("stack the blocks", frame()) is None

    def operator() -> None:
        assert console.wait_for(lambda s: s["sessions"][0]["question"] is not None, 5)
        assert console.answer(human.session, "the blue one", None, [0, 0, 8, 8]) == "answer"

    thread = threading.Thread(target=operator, daemon=True)
    thread.start()
    reply = human.answer("Which block?", frame())
    thread.join(5)
    assert reply == HumanReply("the blue one", box=(0.0, 0.0, 8.0, 8.0))

    class Result:
        reflection, ask_probability, asked, question = "OK, the blue one", 0.8, True, "Which block?"

    human.after_step(1, Result())
    assert console.answer(human.session, "faster", None, None) == "tip"
    assert human.before_step("stack the blocks", frame(1)) == HumanReply("faster")
    human.close()
    turns = read_turns(tmp_path)
    assert [t.kind for t in turns] == ["question", "tip"]
    assert turns[0].after_reflection == "OK, the blue one" and turns[1].after_frame is None


def test_serve_refuses_a_console_off_loopback_without_an_api_key(tmp_path, capsys, monkeypatch) -> None:
    from collabvla.cli import main

    monkeypatch.delenv("COLLABVLA_API_KEY", raising=False)
    argv = ["serve", "--checkpoint", str(tmp_path), "--host", "0.0.0.0", "--console-port", "0"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "needs --api-key" in err and len(err.splitlines()) == 1
