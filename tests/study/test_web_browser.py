"""``study serve`` in a real browser: a participant answers in the page, the dashboard follows.

Headless Chromium (Debian's ``chromium`` and ``chromium-driver``) through
Selenium, against the application served by uvicorn on a free loopback
port, with a token (so the cookie it sets carries every later request and
poll). A session thread runs P01's trials with the scripted runner as
``study run --station A --answers browser`` does (`run_participant` with
``station="A"`` and a `BrowserAsker`): the session writes station A's row
(trial, questionnaire, stopped, finished) and waits after each trial until
the page has stored the answer. Its trials wait for the test's go, so the
dashboard can be watched while one runs.

Screenshots of the participant's pages and of the dashboard go to
``$STUDY_TEST_ARTEFACTS`` (or the test's tmp folder); their paths are
printed. Without Chromium the test skips, except in CI (``CI=true``),
where it fails.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import shutil
import socket
import sqlite3
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import uvicorn

from study.config.protocol import ProtocolFile
from study.record.database import open_engine
from study.record.recorder import TrialOutcome, TrialRecorder
from study.runtime.questionnaires import BrowserAsker
from study.runtime.runner import TrialSpec
from study.runtime.scripted import ScriptedRunner
from study.runtime.session import run_participant
from study.web.app import create_app
from tests.study.web_support import TLX_ITEMS, leaks, make_study, responses, trial_row

pytestmark = pytest.mark.slow

TOKEN = "browser-test-token-0123456789"
CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-dev-shm-usage",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--window-size=1280,1300",
)
WAIT_S = 60.0
#: the station's answer and thanks routes (the tests use station A)
ANSWER, THANKS = "/station/A/answer", "/station/A/thanks"


def _missing(what: str) -> None:
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"{what} is missing in CI: apt-get install -y chromium chromium-driver")
    pytest.skip(f"{what} is not installed (apt-get install -y chromium chromium-driver)")


@pytest.fixture(scope="module")
def browser(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        _missing("selenium")
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    driver_path = shutil.which("chromedriver")
    if chromium is None:
        _missing("chromium")
    if driver_path is None:
        _missing("chromedriver")
    options = webdriver.ChromeOptions()
    options.binary_location = chromium
    for flag in CHROMIUM_FLAGS:
        options.add_argument(flag)
    options.add_argument(f"--user-data-dir={tmp_path_factory.mktemp('chromium-profile')}")
    # the paths given: Selenium Manager (which would download a driver) is not asked
    driver = webdriver.Chrome(service=Service(executable_path=driver_path), options=options)
    try:
        yield driver
    finally:
        driver.quit()


@pytest.fixture
def artefacts(tmp_path: Path) -> Callable[[Any, str], Path]:
    folder = Path(os.environ.get("STUDY_TEST_ARTEFACTS") or tmp_path / "artefacts")
    folder.mkdir(parents=True, exist_ok=True)

    def shoot(driver: Any, name: str) -> Path:
        path = folder / f"{name}.png"
        height = driver.execute_script("return document.documentElement.scrollHeight")
        driver.set_window_size(1280, max(900, min(int(height) + 200, 4000)))
        driver.save_screenshot(str(path))
        print(f"screenshot: {path}")
        return path

    return shoot


@contextlib.contextmanager
def serving(app: Any) -> Iterator[str]:
    """``app`` served by uvicorn on a free 127.0.0.1 port in a thread: its base URL."""
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen(64)
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="on"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + WAIT_S
    while not server.started:
        assert thread.is_alive() and time.monotonic() < deadline, "uvicorn did not start"
        time.sleep(0.02)
    try:
        yield f"http://127.0.0.1:{sock.getsockname()[1]}"
    finally:
        server.should_exit = True
        thread.join(timeout=WAIT_S)
        sock.close()


class Served:
    """``app`` (ASGI) keeping every HTTP response it sent as (method, path, status), in order.

    The browser's own view of a page that moves on by itself can be missed: on a
    loaded machine a WebDriver round trip can outlast the page. The server's
    log cannot: it shows that a page was sent, and what the browser asked next.
    """

    def __init__(self, app: Any, delays: dict[tuple[str, str], float] | None = None) -> None:
        self.app = app
        self.log: list[tuple[str, str, int]] = []  # appended from the server's thread
        #: (method, path) -> seconds the response waits once the application made it
        self.delays = dict(delays or {})

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        delay = self.delays.get((scope["method"], scope["path"]), 0.0)

        async def sending(message: Any) -> None:
            if message["type"] == "http.response.start":
                self.log.append((scope["method"], scope["path"], message["status"]))
                await asyncio.sleep(delay)  # what a slow network or a loaded server does
            await send(message)

        await self.app(scope, receive, sending)


class GatedRunner(ScriptedRunner):
    """The scripted runner whose every trial waits for `go` (the test watches it run first)."""

    def __init__(self, gated: bool = True, **kw: Any) -> None:
        super().__init__(**kw)
        self.started = threading.Semaphore(0)
        self.go = threading.Semaphore(0)
        self.gated = gated

    def run(self, spec: TrialSpec, recorder: TrialRecorder) -> TrialOutcome:
        if self.gated:
            self.started.release()
            if not self.go.acquire(timeout=WAIT_S * 2):
                raise RuntimeError("the test never let the trial go")
        return super().run(spec, recorder)


class StationSession(threading.Thread):
    """P01's session at station A, as ``study run --station A --answers browser`` runs it."""

    def __init__(self, db: Path, pf: ProtocolFile, runner: GatedRunner) -> None:
        super().__init__(daemon=True, name="station-A-session")
        self.db, self.pf, self.runner = db, pf, runner
        self.error: BaseException | None = None
        self.stop = threading.Event()
        self.stopped: str | None = None

    def _sleep(self, seconds: float) -> None:
        if self.stop.is_set():
            raise RuntimeError("the test ended while a questionnaire was open")
        time.sleep(seconds)

    def run(self) -> None:
        engine = open_engine(self.db)
        try:
            summary = run_participant(
                self.db, "P01", self.runner, self.pf, allow_simulated_input=True,
                asker=BrowserAsker(engine, "A", poll_s=0.1, sleep=self._sleep), station="A",
            )  # fmt: skip
            self.stopped = summary.stopped
        except BaseException as e:
            self.error = e
        finally:
            engine.dispose()

    def finish(self) -> None:
        self.stop.set()
        self.join(timeout=WAIT_S)
        assert not self.is_alive(), "the session thread did not end"
        if self.error is not None:
            raise self.error


def _wait(driver: Any, condition: Callable[[Any], Any], what: str) -> Any:
    """``condition(driver)`` once it is truthy; a timeout says where the browser was."""
    from selenium.common.exceptions import (
        JavascriptException,
        NoSuchElementException,
        StaleElementReferenceException,
        TimeoutException,
    )
    from selenium.webdriver.support.ui import WebDriverWait

    try:
        return WebDriverWait(
            driver,
            WAIT_S,
            poll_frequency=0.2,
            ignored_exceptions=(
                NoSuchElementException,
                StaleElementReferenceException,
                JavascriptException,
            ),
        ).until(condition)
    except TimeoutException:
        try:
            at = f"{driver.current_url}, heading {_read(driver, 'h1')!r}"
        except Exception as e:  # the page itself may be what is wrong
            at = f"no page to read ({type(e).__name__})"
        raise TimeoutException(f"waited {WAIT_S:g} s for {what}; the browser is at {at}") from None


def _read(driver: Any, css: str, what: str = "innerText") -> str:
    """The first ``css`` element's text (or another property), read in one script call.

    Found first and read after, an element of a page that moves on by itself
    (the thanks page, a poll) can be gone in between, which Chromium reports
    as an inspector error rather than a stale element.
    """
    from selenium.common.exceptions import NoSuchElementException

    value = driver.execute_script(
        "const e = document.querySelector(arguments[0]);"
        " return e === null ? null : String(e[arguments[1]]).trim();",
        css,
        what,
    )
    if value is None:
        raise NoSuchElementException(f"no {css} on the page")
    return str(value)


def _text(driver: Any, element_id: str) -> str:
    return _read(driver, f"#{element_id}")


def _fill_tlx(driver: Any, values: dict[str, int]) -> list[list[str]]:
    """Click each item's value like a person; the form's fields as they will be sent."""
    from selenium.webdriver.common.by import By

    for item, value in values.items():
        driver.find_element(By.CSS_SELECTOR, f'input[name="item_{item}"][value="{value}"]').click()
    fields: list[list[str]] = driver.execute_script(
        "return Array.from(new FormData(document.getElementById('answers')).entries());"
    )
    return fields


def _pages(served: Served, start: int) -> list[tuple[str, str, int]]:
    """What the browser asked for since ``served.log[start]``, its polls left out."""
    return [r for r in served.log[start:] if not r[1].endswith("/poll")]


def _submit(driver: Any, served: Served) -> None:
    """Send the form; return once its answer was taken and the thank-you page reached the browser.

    The thank-you page moves on by itself once its poll sees another page due
    (after `study.web.app.THANKS_MS`), so it is seen either in the browser
    ("Thank you") or, if it already moved on, in the server's log: the answer
    redirected (303), the thanks page sent, then the next page its poll asked for.
    """
    from selenium.webdriver.common.by import By

    start = len(served.log)
    driver.find_element(By.ID, "submit").click()

    def thanked(d: Any) -> bool:
        pages = _pages(served, start)
        if pages[:2] != [("POST", ANSWER, 303), ("GET", THANKS, 200)]:
            return False
        return len(pages) > 2 or _read(d, "h1") == "Thank you"

    _wait(driver, thanked, "the thank-you page")


def _tlx_for(driver: Any, occasion: str) -> None:
    _wait(
        driver,
        lambda d: _read(d, '[name="occasion"]', "value") == occasion,
        f"the NASA-TLX of {occasion} on the station page",
    )


def test_a_participant_answers_in_the_browser_and_the_dashboard_follows_the_session(
    browser: Any, artefacts: Callable[[Any, str], Path], tmp_path: Path, paper_text: str
) -> None:
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import Select

    db, pf = make_study(tmp_path, paper_text)
    served = Served(create_app(str(db), token=TOKEN))
    with serving(served) as base:
        # the experimenter opens the dashboard once with the token; the cookie does the rest
        browser.get(f"{base}/dashboard?token={TOKEN}")
        assert browser.current_url == f"{base}/dashboard"
        assert "live dashboard" in browser.find_element(By.TAG_NAME, "h1").text
        browser.execute_script("window.watching = 42;")  # gone if the page reloads

        runner = GatedRunner(faults={2: ("disconnect", 3)})
        session = StationSession(db, pf, runner)
        resumed = StationSession(db, pf, GatedRunner(gated=False))
        session.start()
        try:
            # trial 1 starts: the dashboard shows it running, with its label and its method
            assert runner.started.acquire(timeout=WAIT_S)
            first = trial_row(db, "P01", 1)
            _wait(
                browser,
                lambda d: all(
                    s in _text(d, "station-A")
                    for s in ("trial", "P01", "1 / 4", first["method_label"], first["method"])
                ),
                "trial 1 running on the dashboard",
            )
            artefacts(browser, "dashboard-trial-running")
            runner.go.release()
            # ... and ends: the station waits for its questionnaire
            _wait(
                browser,
                lambda d: (
                    "questionnaire" in _text(d, "station-A")
                    and first["method"] not in _text(d, "station-A")
                ),
                "trial 1 ended on the dashboard",
            )
            _wait(
                browser,
                lambda d: "1: Workload (NASA-TLX)" in _text(d, "participant-P01"),
                "the NASA-TLX due for P01",
            )
            assert browser.execute_script("return window.watching;") == 42  # polled, not reloaded

            # the participant's page: the TLX about trial 1's mode, by its label only
            browser.get(f"{base}/station/A")
            _tlx_for(browser, "block:1:1")
            title = _read(browser, "#title")
            assert title == f"Workload (NASA-TLX): {first['method_label']}"
            assert not leaks(browser.page_source)
            values = dict(zip(TLX_ITEMS, (35, 20, 55, 15, 40, 10), strict=True))
            fields = _fill_tlx(browser, values)
            artefacts(browser, "participant-tlx")
            _submit(browser, served)

            # back: the answered form does not stay; sent again anyway, it stores nothing
            browser.back()
            _wait(
                browser,
                lambda d: d.current_url == f"{base}/station/A" and _read(d, "h1") == "Please wait",
                "the station page after back, with nothing due",
            )
            status = browser.execute_async_script(
                """
                const done = arguments[arguments.length - 1];
                const body = new URLSearchParams(arguments[0]);
                fetch("/station/A/answer", {method: "POST", body: body})
                  .then(r => done([r.status, r.url])).catch(e => done([0, String(e)]));
                """,
                fields,
            )
            assert status == [200, f"{base}/station/A/thanks"]
            assert responses(db, "P01") == [("P01", "nasa_tlx", "block:1:1", "browser")]
            with sqlite3.connect(db) as conn:
                stored = dict(
                    conn.execute(
                        "SELECT i.item, i.value FROM response_items i JOIN responses r"
                        " ON r.id = i.response_id WHERE r.occasion = 'block:1:1'"
                    ).fetchall()
                )
            assert stored == {k: float(v) for k, v in values.items()}

            # trial 2 starts and is aborted: the dashboard shows the attempt and its reason
            browser.get(f"{base}/dashboard")
            assert runner.started.acquire(timeout=WAIT_S)
            second = trial_row(db, "P01", 2)
            _wait(
                browser,
                lambda d: (
                    "trial" in _text(d, "station-A") and second["method"] in _text(d, "station-A")
                ),
                "trial 2 running on the dashboard",
            )
            runner.go.release()
            _wait(
                browser,
                lambda d: "joystick disconnected (scripted)" in _text(d, "aborted"),
                "the aborted attempt on the dashboard",
            )
            row = _text(browser, "aborted")
            assert "P01" in row and second["method_label"] in row and second["method"] in row
            assert "stopped" in _text(browser, "station-A")
            artefacts(browser, "dashboard-aborted")
            session.finish()
            assert session.stopped == "trial 2 aborted: joystick disconnected (scripted)"

            # the session resumes: the page asks each TLX in turn, then the ranking
            resumed.start()
            browser.get(f"{base}/station/A")
            for index in (2, 3, 4):
                _tlx_for(browser, f"block:1:{index}")
                label = trial_row(db, "P01", index)["method_label"]
                assert _read(browser, "#title").endswith(label)
                _fill_tlx(browser, dict.fromkeys(TLX_ITEMS, 10 * index))
                _submit(browser, served)  # the next page comes by itself (the poll)
            _wait(
                browser,
                lambda d: _read(d, "#title") == "Your preference",
                "the ranking",
            )
            order = ["Mode D", "Mode B", "Mode A", "Mode C"]
            for rank, label in enumerate(order, start=1):
                Select(browser.find_element(By.NAME, f"rank_{rank}")).select_by_visible_text(label)
            assert not leaks(browser.page_source)
            artefacts(browser, "participant-ranking")
            _submit(browser, served)
            resumed.join(timeout=WAIT_S)
            resumed.finish()
            # the session finished: the thank-you page turns into the last page by itself
            _wait(
                browser,
                lambda d: "That was the last part." in _read(d, "main"),
                "the last page once the session finished",
            )
            artefacts(browser, "participant-finished")
            # a browser that follows the last answer's redirect only after the session ended
            # (a loaded machine) is moved on from the thanks page all the same
            browser.get(f"{base}/station/A/thanks")
            _wait(
                browser,
                lambda d: "That was the last part." in _read(d, "main"),
                "the last page from a thanks page shown after the session finished",
            )

            browser.get(f"{base}/dashboard")
            _wait(browser, lambda d: "finished" in _text(d, "station-A"), "the finished station")
            assert "4 / 4" in _text(browser, "participant-P01")
            artefacts(browser, "dashboard-finished")
        finally:  # a failed test leaves no thread waiting for an answer
            for thread in (session, resumed):
                thread.stop.set()
                if thread.is_alive():
                    thread.join(timeout=WAIT_S)

    assert responses(db, "P01") == [
        ("P01", "nasa_tlx", f"block:1:{k}", "browser") for k in (1, 2, 3, 4)
    ] + [("P01", "mode_ranking", "session", "browser")]
    with sqlite3.connect(db) as conn:
        ranking = conn.execute(
            "SELECT i.item, i.value, i.method FROM response_items i JOIN responses r"
            " ON r.id = i.response_id WHERE r.instrument = 'mode_ranking' ORDER BY i.value"
        ).fetchall()
        scores = conn.execute(
            "SELECT occasion, score FROM responses WHERE instrument = 'nasa_tlx' ORDER BY occasion"
        ).fetchall()
    method_of = {label: method for method, label in pf.protocol.labels.items()}
    assert ranking == [(label, float(k), method_of[label]) for k, label in enumerate(order, 1)]
    assert scores == [("block:1:1", 175 / 6), ("block:1:2", 20.0), ("block:1:3", 30.0),
                      ("block:1:4", 40.0)]  # fmt: skip

    # and in the report: the TLX scores per method and the ranking's distribution
    from analysis.report import analyze

    analyze(f"sqlite:///{db}", db.parent / "report", figures=False)
    report = (db.parent / "report" / "report.md").read_text(encoding="utf-8")
    section = report[report.index("## Questionnaires") :]
    assert "5 answers from 1 participant(s)" in section
    assert "`nasa_tlx`" in section and "`mode_ranking`" in section

    def cells(measure: str) -> dict[str, str]:
        rows = [r.split("|") for r in section.splitlines() if r.startswith(f"| {measure} ")]
        return {r[2].strip(): r[5].strip() for r in rows}  # method -> "mean ± SD"

    with sqlite3.connect(db) as conn:
        tlx_by_method = conn.execute(
            "SELECT method, score FROM responses WHERE instrument = 'nasa_tlx'"
        ).fetchall()
    assert cells("score") == {m: f"{v:.2f} ± n/a" for m, v in tlx_by_method}
    assert cells("rank") == {method_of[label]: f"{k}.00 ± n/a" for k, label in enumerate(order, 1)}


def test_a_page_sending_its_answer_does_not_poll_away_from_it(
    browser: Any, tmp_path: Path, paper_text: str
) -> None:
    """A slow answer: the form's own poll must not replace the page while its answer is sent.

    The server stores the answer at once but sends its redirect only after
    2.5 s, longer than the form's poll period (1 s). The poll then already
    sees the questionnaire answered; a page that still polled would move to
    the station page, cancel the answer's redirect and never show "Thank
    you". The participant's next page must be the thanks page.
    """
    from selenium.webdriver.common.by import By

    db, pf = make_study(tmp_path, paper_text)
    served = Served(create_app(str(db), token=TOKEN), delays={("POST", ANSWER): 2.5})
    with serving(served) as base:
        browser.get(f"{base}/dashboard?token={TOKEN}")  # the cookie for the station's pages
        session = StationSession(db, pf, GatedRunner(gated=False))
        session.start()
        try:
            browser.get(f"{base}/station/A")
            _tlx_for(browser, "block:1:1")
            _fill_tlx(browser, dict.fromkeys(TLX_ITEMS, 50))
            start = len(served.log)
            browser.find_element(By.ID, "submit").click()
            _wait(browser, lambda d: len(_pages(served, start)) >= 2, "the page after the answer")
            assert _pages(served, start)[:2] == [("POST", ANSWER, 303), ("GET", THANKS, 200)]
            assert responses(db, "P01") == [("P01", "nasa_tlx", "block:1:1", "browser")]
        finally:
            session.stop.set()
            session.join(timeout=WAIT_S)
