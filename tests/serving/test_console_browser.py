"""The operator console's page in a real headless browser (Debian's Chromium, driven by Selenium).

A fake robot session (our websocket client on an ``EchoPolicy`` whose question holds markup) asks; the test
reads the question on the page, types an answer, clicks on the frame and sends: the policy gets the tip and
the point cue; then a drag on the frame volunteers a box cue for the next step. The question's ``<script>``
must show as text and never run.

The browser is found on PATH (``chromium``, ``chromedriver``) or at ``$COLLABVLA_CHROMIUM`` /
``$COLLABVLA_CHROMEDRIVER``; ``make setup`` installs it (scripts/setup_browser.sh). Without it the test fails
and says so. ``COLLABVLA_CONSOLE_SCREENSHOT=PATH`` saves a screenshot of the page (docs/serving.md's).
"""

from __future__ import annotations

import os
import shutil
import threading
import time

import numpy as np
import pytest

from collabvla.serving.client import CollabClient
from collabvla.serving.console import Console
from collabvla.serving.console_http import ConsoleServer
from tests.serving.serving_fakes import SPEC, EchoPolicy, frame

QUESTION = 'Which <script>window.pwned = 1</script><b>cube</b> do you mean? <img src=x onerror="window.pwned=2">'
SCALE = 384 / SPEC.image_size  # the page shows the 32 px frame at 384 px


class MarkupQuestionPolicy(EchoPolicy):
    def step(self, obs):
        result = super().step(obs)
        if result.asked:
            result.question = result.reflection = QUESTION
        return result


def _browser_paths() -> tuple[str, str]:
    browser = os.environ.get("COLLABVLA_CHROMIUM") or next(
        (p for p in map(shutil.which, ("chromium", "chromium-browser", "google-chrome")) if p), None
    )
    driver = os.environ.get("COLLABVLA_CHROMEDRIVER") or shutil.which("chromedriver")
    if not (browser and driver):
        pytest.fail(
            "the console's browser test needs Chromium and its chromedriver (Debian: apt-get install chromium "
            "chromium-driver; `make setup` runs scripts/setup_browser.sh), or $COLLABVLA_CHROMIUM and "
            f"$COLLABVLA_CHROMEDRIVER; found browser={browser}, driver={driver}"
        )
    return browser, driver


@pytest.fixture
def browser():
    try:
        from selenium import webdriver
    except ImportError:
        pytest.fail("the console's browser test needs selenium (pinned in requirements.lock: run `make setup`)")
    binary, driver_path = _browser_paths()
    options = webdriver.ChromeOptions()
    options.binary_location = binary
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--window-size=1280,900"):
        options.add_argument(arg)
    driver = webdriver.Chrome(options=options, service=webdriver.ChromeService(executable_path=driver_path))
    driver.implicitly_wait(0)
    yield driver
    driver.quit()


def _wait(predicate, timeout_s: float = 15.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError("timed out waiting for the page")


def _text(browser, selector: str) -> str:
    """The shown text of the first element ``selector`` matches ("" while there is none).

    Read in one script call: the page re-renders its lists on every poll, so an element found by one WebDriver
    call may be gone (stale) by the next.
    """
    return browser.execute_script(
        "const e = document.querySelector(arguments[0]); return e ? e.innerText : '';", selector
    )


def _offset(x: float, y: float) -> tuple[int, int]:
    """Selenium's offset from the frame's centre that lands on frame pixel (x, y)."""
    return round(x * SCALE - 192), round(y * SCALE - 192)


def test_the_page_shows_a_question_and_delivers_text_a_click_and_a_drag(serve, browser, tmp_path) -> None:
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By

    console = Console(tmp_path / "logs", timeout_s=30.0)
    server = serve(MarkupQuestionPolicy, console=console)
    replies: list[dict] = []
    with ConsoleServer(console, "127.0.0.1", 0) as page, CollabClient(port=server.port) as robot:
        asking = threading.Thread(
            target=lambda: replies.append(robot.step(frame(), np.zeros(8), prompt="pick which cube")), daemon=True
        )
        asking.start()
        browser.get(page.url)
        text = _wait(lambda: _text(browser, ".question:not(.hidden) .question-text"))
        question = browser.find_element(By.CSS_SELECTOR, ".question-text")
        assert text == QUESTION  # the markup shows as text ...
        assert not question.find_elements(By.CSS_SELECTOR, "*")  # ... and made no element
        assert browser.execute_script("return window.pwned === undefined")
        _wait(lambda: "asked: " + QUESTION in _text(browser, ".reflections li.asked"))
        _wait(lambda: browser.execute_script("return document.querySelector('.frame').naturalWidth") == 32)

        browser.find_element(By.CSS_SELECTOR, ".tip").send_keys("the red one, left")
        image = browser.find_element(By.CSS_SELECTOR, ".frame")
        ActionChains(browser).move_to_element_with_offset(image, *_offset(6.5, 20.5)).click().perform()
        assert "Point at (6." in _text(browser, ".cue")
        if os.environ.get("COLLABVLA_CONSOLE_SCREENSHOT"):
            browser.save_screenshot(os.environ["COLLABVLA_CONSOLE_SCREENSHOT"])
        browser.find_element(By.CSS_SELECTOR, ".send").click()
        asking.join(15)
        (reply,) = replies
        assert reply["asked"] and reply["question"] == QUESTION
        assert reply["human_reply"] == "the red one, left"
        assert reply["visual_cue"]["kind"] == "point"
        np.testing.assert_allclose(reply["visual_cue"]["xy"], [6.5, 20.5], atol=0.2)
        assert "goals 1" in reply["reflection"]  # the policy got the marked frame

        _wait(lambda: "Answer delivered" in _text(browser, ".feedback"))
        _wait(lambda: "the red one, left" in _text(browser, ".dialogue tbody"))
        # no question open: a drag on the frame is a box tip for the next step
        ActionChains(browser).move_to_element_with_offset(image, *_offset(2, 3)).click_and_hold().move_by_offset(
            120, 96
        ).release().perform()
        assert "Box (" in _text(browser, ".cue")
        browser.find_element(By.CSS_SELECTOR, ".send").click()
        _wait(lambda: "Tip queued" in _text(browser, ".feedback"))
        reply = robot.step(frame(1), np.zeros(8))
        assert reply["visual_cue"]["kind"] == "box" and "goals 2" in reply["reflection"]
        np.testing.assert_allclose(reply["visual_cue"]["xy"], [2, 3, 12, 11], atol=0.2)
        href = browser.find_element(By.CSS_SELECTOR, ".download").get_attribute("href")
        assert href.endswith("/dialogue.zip")
