"""``study serve`` without a browser: where it listens, the token, the pages, answers, dashboard.

Requests go through FastAPI's TestClient (no server, no network); one test
starts the real command in a subprocess. The study (`web_support`) has
P01 at station A with a NASA-TLX due, P02 at B with one TLX answered and
the next due, P03 at C with its ranking due (its last trial ran slow), and
P04 at D in a trial, after an aborted attempt.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from typing import NamedTuple

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import text
from typer.testing import CliRunner

from study import errors
from study.cli import app as cli_app
from study.config.protocol import ProtocolFile, load_protocol
from study.record.answers import set_station
from study.record.database import open_engine
from study.record.schema import utcnow
from study.runtime.questionnaires import due, submit
from study.runtime.scripted import ScriptedRunner
from study.runtime.session import init_study, run_participant
from study.web.app import create_app
from study.web.security import TOKEN_COOKIE, check_bind
from tests.study.test_postgres import postgres  # noqa: F401  (its throwaway server)
from tests.study.web_support import (
    TLX_ITEMS,
    SlowRunner,
    leaks,
    make_study,
    responses,
    run_trials,
    trial_row,
    web_protocol_text,
)

cli = CliRunner()
TOKEN = "a-long-enough-test-token-0123"


class Study(NamedTuple):
    db: Path
    pf: ProtocolFile


@pytest.fixture(scope="session")
def template_study(tmp_path_factory: pytest.TempPathFactory, paper_text: str) -> Study:
    folder = tmp_path_factory.mktemp("web")
    db, pf = make_study(folder, paper_text)
    run_trials(db, "P01", pf, 1)
    run_trials(db, "P02", pf, 2)
    run_trials(db, "P03", pf, 3)
    run_trials(db, "P03", pf, 1, SlowRunner())
    run_trials(db, "P04", pf, None, ScriptedRunner(faults={1: ("disconnect", 3)}))
    engine = open_engine(db)
    try:
        submit(engine, pf, due(engine, pf, "P02")[0], dict.fromkeys(TLX_ITEMS, 35), "terminal")
        for item in due(engine, pf, "P03"):
            if item.instrument.kind == "scale":
                submit(engine, pf, item, dict.fromkeys(TLX_ITEMS, 60), "terminal")
        for station, code in (("A", "P01"), ("B", "P02"), ("C", "P03")):
            set_station(engine, station, "questionnaire", participant=code)
        running = trial_row(db, "P04", 1)
        set_station(
            engine, "D", "trial", participant="P04", trial_id=running["id"], schedule_index=1,
            schedule_length=4, method_label=running["method_label"], environment="E1",
            rate_hz=20.0, started_at=utcnow(),
        )  # fmt: skip
    finally:
        engine.dispose()
    return Study(db, pf)


@pytest.fixture
def study(template_study: Study, tmp_path: Path) -> Study:
    db = tmp_path / "study.db"
    shutil.copy2(template_study.db, db)
    return Study(db, template_study.pf)


@pytest.fixture
def client(study: Study) -> TestClient:
    return TestClient(create_app(str(study.db)), base_url="http://127.0.0.1")


def hidden(html: str, name: str) -> str:
    found = re.search(rf'name="{name}" value="([^"]*)"', html)
    assert found is not None, f"no hidden field {name} in the page"
    return found.group(1)


def form_of(html: str) -> dict[str, str]:
    return {name: hidden(html, name) for name in ("instrument", "occasion", "csrf")}


def tlx(value: float | str = 50) -> dict[str, str]:
    return {f"item_{i}": str(value) for i in TLX_ITEMS}


# ------------------------------------------------------------------ where it listens


@pytest.mark.parametrize("host", ["0.0.0.0", "192.168.1.20", "::", "station-3.lab"])
def test_a_public_address_needs_a_token(host: str) -> None:
    with pytest.raises(errors.ServeError, match="is not a loopback address"):
        check_bind(host, 8765, None)
    check_bind(host, 8765, TOKEN)  # with a token it may


@pytest.mark.parametrize("host", ["127.0.0.1", "127.0.0.2", "::1", "[::1]", "localhost"])
def test_a_loopback_address_needs_no_token(host: str) -> None:
    check_bind(host, 8765, None)


def test_serve_refuses_before_starting(study: Study, monkeypatch: pytest.MonkeyPatch) -> None:
    import uvicorn

    started: list[object] = []
    monkeypatch.setattr(uvicorn.Server, "run", lambda self, **kw: started.append(self))
    env = {"STUDY_SERVE_TOKEN": None, "STUDY_DB": None}
    cases = {
        ("--host", "0.0.0.0"): "error: --host 0.0.0.0 is not a loopback address: serving",
        ("--token", "short"): "error: the token must be at least 16 printable characters",
        ("--port", "0"): "error: --port must be from 1 to 65535, got 0",
    }
    for args, line in cases.items():
        result = cli.invoke(cli_app, ["serve", "--db", str(study.db), *args], env=env)
        assert result.exit_code == 2, result.output
        assert len(result.stderr.strip().splitlines()) == 1
        assert result.stderr.startswith(line), result.stderr
    # the token from the environment lets a public address through to the start
    result = cli.invoke(
        cli_app,
        ["serve", "--db", str(study.db), "--host", "0.0.0.0", "--port", str(_free_port())],
        env={"STUDY_SERVE_TOKEN": TOKEN, "STUDY_DB": None},
    )
    assert result.exit_code == 0, result.output
    assert f"/dashboard?token={TOKEN}" in result.stdout
    assert len(started) == 1


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_study_serve_answers_and_stops_on_ctrl_c(study: Study) -> None:
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if k not in ("STUDY_SERVE_TOKEN", "STUDY_DB")}
    proc = subprocess.Popen(
        [sys.executable, "-m", "study.cli", "serve", "--db", str(study.db), "--port", str(port)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 60.0
        while True:
            assert proc.poll() is None, proc.communicate()
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/dashboard", timeout=5) as r:
                    status, page = r.status, r.read().decode("utf-8")
                break
            except OSError:  # not listening yet
                assert time.monotonic() < deadline, "study serve did not answer within 60 s"
                time.sleep(0.1)
        assert status == 200
        assert 'id="participant-P04"' in page
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert f"dashboard:         http://127.0.0.1:{port}/dashboard" in out
    assert out.strip().endswith("stopped")


# ------------------------------------------------------------------ the token


def test_a_token_guards_every_page(study: Study) -> None:
    web = create_app(str(study.db), token=TOKEN)
    anyone = TestClient(web, base_url="http://station-pc.lab")
    for path in ("/dashboard", "/api/status", "/dashboard/live", "/station/A", "/station/A/poll"):
        assert anyone.get(path).status_code == 401, path
        assert anyone.get(path, headers={"Authorization": "Bearer wrong"}).status_code == 403
        assert anyone.get(path, params={"token": "wrong"}).status_code == 403
    posted = anyone.post("/station/A/answer", data=tlx())
    assert posted.status_code == 401
    forger = TestClient(web, base_url="http://station-pc.lab", cookies={TOKEN_COOKIE: "x" * 20})
    assert forger.get("/api/status").status_code == 403

    # once in the address: a cookie, and the same address without the token
    browser = TestClient(web, base_url="http://station-pc.lab")
    first = browser.get("/station/A", params={"token": TOKEN}, follow_redirects=False)
    assert first.status_code == 303 and first.headers["location"] == "/station/A"
    cookie = first.headers["set-cookie"].lower()
    assert "httponly" in cookie and "samesite=strict" in cookie
    page = browser.get("/station/A")
    assert page.status_code == 200 and "Workload (NASA-TLX)" in page.text
    assert browser.get("/api/status").json()["study_name"] == "ngsc_2020"
    script = TestClient(web, base_url="http://station-pc.lab")
    ok = script.get("/api/status", headers={"Authorization": f"Bearer {TOKEN}"})
    assert ok.status_code == 200
    assert responses(study.db, "P01") == []  # the refused post stored nothing


def test_without_a_token_only_loopback_names_are_answered(study: Study) -> None:
    web = create_app(str(study.db))
    for base, status in (
        ("http://127.0.0.1:8765", 200),
        ("http://localhost:8765", 200),
        ("http://[::1]:8765", 200),
        ("http://rebound.example.com", 400),
        ("http://192.168.1.20:8765", 400),
    ):
        assert TestClient(web, base_url=base).get("/dashboard").status_code == status, base


def test_every_response_carries_the_security_headers(client: TestClient) -> None:
    page = client.get("/station/A")
    policy = page.headers["content-security-policy"]
    nonce = re.search(r"'nonce-([^']+)'", policy)
    assert nonce is not None and f'<script nonce="{nonce.group(1)}">' in page.text
    assert "frame-ancestors 'none'" in policy and "form-action 'self'" in policy
    assert page.headers["cache-control"] == "no-store"
    assert page.headers["x-frame-options"] == "DENY"


# ------------------------------------------------------------------ participant pages


def test_the_station_page_asks_what_is_due_there_by_the_modes_label(
    client: TestClient, study: Study
) -> None:
    first = trial_row(study.db, "P01", 1)
    page = client.get("/station/A")
    assert page.status_code == 200
    assert f'<h1 id="title">Workload (NASA-TLX): {first["method_label"]}</h1>' in page.text
    assert "Please rate the mode you just used on each scale." in page.text
    assert form_of(page.text)["instrument"] == "nasa_tlx"
    assert form_of(page.text)["occasion"] == "block:1:1"
    for item in TLX_ITEMS:  # 21 radio buttons 0..100 each, between the anchors
        values = re.findall(rf'name="item_{item}" value="([^"]+)"', page.text)
        assert values == [str(v) for v in range(0, 101, 5)]
    assert page.text.count("Very low") == 5 and page.text.count("Perfect") == 1
    assert not leaks(page.text)
    # B asks P02's next one, about its second trial's mode
    second = trial_row(study.db, "P02", 2)
    other = client.get("/station/B")
    assert f"Workload (NASA-TLX): {second['method_label']}</h1>" in other.text
    assert form_of(other.text)["occasion"] == "block:1:2"


def _normalised(html: str) -> str:
    """The page without what changes from one request to the next (nonce, form token, page id)."""
    html = re.sub(r'nonce="[^"]+"', 'nonce=""', html)
    html = re.sub(r'name="csrf" value="[^"]+"', 'name="csrf" value=""', html)
    return re.sub(r'var page = "[0-9a-f]+"', 'var page = ""', html)


def test_a_station_page_shows_nothing_of_another_participant(
    client: TestClient, study: Study
) -> None:
    # no route takes a participant: a parameter naming one is refused, and shows nothing
    for query in ("participant=P02", "code=P02", "station=B", "participant_id=2"):
        refused = client.get(f"/station/A?{query}")
        assert refused.status_code == 400, query
        assert "P02" not in refused.text and "Workload" not in refused.text
        assert client.get(f"/station/A/poll?{query}").status_code == 400
    assert client.get("/participant/P02").status_code == 404
    assert client.get("/station/..%2FP02").status_code == 404

    # A's page is the same whatever P02 does: it reads P01's data only
    before = _normalised(client.get("/station/A").text)
    b_page = client.get("/station/B").text
    done = client.post("/station/B/answer", data={**form_of(b_page), **tlx(85)})
    assert done.status_code == 200 and "Thank you" in done.text  # followed the 303
    engine = open_engine(study.db)
    try:
        set_station(engine, "B", "trial", participant="P02", method_label="Mode D")
    finally:
        engine.dispose()
    after = client.get("/station/A").text
    assert _normalised(after) == before
    assert [r[2] for r in responses(study.db, "P02")] == ["block:1:1", "block:1:2"]


def test_out_of_range_and_malformed_answers_are_refused_and_nothing_is_stored(
    client: TestClient, study: Study
) -> None:
    form = form_of(client.get("/station/A").text)
    bad = {
        **form,
        "item_mental": "150",
        "item_physical": "abc",
        "item_temporal": "7",
        "item_performance": "nan",
        "item_effort": "",
        "item_frustration": "1e309",
        "item_extra": "5",
        "participant": "P02",
    }
    page = client.post("/station/A/answer", data=bad)
    assert page.status_code == 422
    text = page.text.replace("&#34;", '"').replace("&#39;", "'")
    for message in (
        "\u201cMental demand: how mentally demanding was the task?\u201d must be in [0, 100],"
        " got 150.0",
        "\u201cPhysical demand: how physically demanding was the task?\u201d must be a number,"
        " got 'abc'",
        "must be 0 plus a multiple of 5, got 7.0",
        "\u201cEffort: how hard did you have to work to accomplish your level of"
        " performance?\u201d not answered",
        "extra: no such item",
        "unexpected field 'participant'",
    ):
        assert message in text, message
    assert text.count("must be in [0, 100], got") == 3  # 150, nan and inf
    assert 'id="answers"' in page.text  # the form again, what was valid kept
    assert 'class="problem"' in page.text
    assert not leaks(page.text)
    assert [r for r in responses(study.db) if r[0] == "P01"] == []

    # a number that is too long to be one, and fields given twice
    long = client.post("/station/A/answer", data={**form, **tlx(), "item_mental": "1" * 40})
    assert long.status_code == 422 and "must be a number" in long.text
    twice = client.post(
        "/station/A/answer",
        content=("&".join(f"{k}={v}" for k, v in {**form, **tlx()}.items()) + "&item_mental=10"),
        headers={"content-type": "application/x-www-form-urlencoded"},
    )
    assert twice.status_code == 422 and "item_mental: given more than once" in twice.text
    assert responses(study.db, "P01") == []


def test_a_ranking_is_an_order_of_every_mode(client: TestClient, study: Study) -> None:
    page = client.get("/station/C")
    assert "Your preference" in page.text
    labels = sorted(set(re.findall(r'<option value="(Mode [A-D])"', page.text)))
    assert labels == ["Mode A", "Mode B", "Mode C", "Mode D"]
    assert page.text.count("<select ") == 4
    form = form_of(page.text)
    duplicate = client.post(
        "/station/C/answer",
        data={
            **form,
            "rank_1": "Mode A",
            "rank_2": "Mode A",
            "rank_3": "Mode B",
            "rank_4": "Mode C",
        },
    )
    assert duplicate.status_code == 422
    assert "the ranking must hold each of Mode A, Mode B, Mode C, Mode D once" in duplicate.text
    missing = client.post("/station/C/answer", data={**form, "rank_1": "Mode B"})
    assert missing.status_code == 422 and "rank 2: choose a mode" in missing.text
    unknown = client.post(
        "/station/C/answer",
        data={**form, "rank_1": "Mode A", "rank_2": "Mode B", "rank_3": "Mode C", "rank_4": "DC"},
    )
    assert unknown.status_code == 422
    assert responses(study.db, "P03")[-1][1] == "nasa_tlx"  # nothing stored yet

    order = ["Mode C", "Mode A", "Mode D", "Mode B"]
    done = client.post(
        "/station/C/answer",
        data={**form, **{f"rank_{k + 1}": label for k, label in enumerate(order)}},
        follow_redirects=False,
    )
    assert done.status_code == 303 and done.headers["location"] == "/station/C/thanks"
    with sqlite3.connect(study.db) as conn:
        items = conn.execute(
            "SELECT i.item, i.value, i.method FROM response_items i JOIN responses r"
            " ON r.id = i.response_id WHERE r.instrument = 'mode_ranking' ORDER BY i.value"
        ).fetchall()
        source = conn.execute(
            "SELECT source FROM responses WHERE instrument = 'mode_ranking'"
        ).fetchall()
    labels_of = study.pf.protocol.labels
    method_of = {label: method for method, label in labels_of.items()}
    assert items == [(label, float(k + 1), method_of[label]) for k, label in enumerate(order)]
    assert source == [("browser",)]
    assert "Please wait" in client.get("/station/C").text  # nothing more is due


def test_a_double_submit_stores_one_answer(client: TestClient, study: Study) -> None:
    form = form_of(client.get("/station/A").text)
    answer = {**form, **tlx(40), "item_performance": "10"}
    first = client.post("/station/A/answer", data=answer, follow_redirects=False)
    again = client.post("/station/A/answer", data=answer, follow_redirects=False)
    changed = client.post("/station/A/answer", data={**answer, "item_mental": "95"})
    assert first.status_code == again.status_code == 303
    assert again.headers["location"] == "/station/A/thanks"
    assert changed.status_code == 200 and "Thank you" in changed.text
    assert responses(study.db, "P01") == [("P01", "nasa_tlx", "block:1:1", "browser")]
    with sqlite3.connect(study.db) as conn:
        stored = conn.execute(
            "SELECT r.score, i.item, i.value FROM responses r JOIN response_items i"
            " ON i.response_id = r.id JOIN participants p ON p.id = r.participant_id"
            " WHERE p.code = 'P01'"
        ).fetchall()
    assert {score for score, _, _ in stored} == {(5 * 40 + 10) / 6}
    assert {(item, value) for _, item, value in stored} == {
        *((i, 40.0) for i in TLX_ITEMS if i != "performance"),
        ("performance", 10.0),
    }
    assert "Please wait" in client.get("/station/A").text


def test_a_form_of_another_page_or_a_closed_questionnaire_is_refused(
    client: TestClient, study: Study
) -> None:
    form_a = form_of(client.get("/station/A").text)
    form_b = form_of(client.get("/station/B").text)
    wrong = client.post("/station/A/answer", data={**form_a, **tlx(), "csrf": "0" * 64})
    assert wrong.status_code == 403 and "This form has expired" in wrong.text
    assert client.post("/station/A/answer", data={**form_b, **tlx()}).status_code == 403
    forged = {**form_a, **tlx(), "occasion": "block:1:2"}  # the token is of block:1:1
    assert client.post("/station/A/answer", data=forged).status_code == 403
    assert client.post("/station/Z/answer", data={**form_a, **tlx()}).status_code == 409

    engine = open_engine(study.db)
    try:  # the next trial started before the form was sent: the questionnaire is closed
        set_station(engine, "A", "trial", participant="P01")
        closed = client.post("/station/A/answer", data={**form_a, **tlx()})
        assert closed.status_code == 409 and "not the one asked now" in closed.text
        # another participant at the station: the old page's form is not theirs
        set_station(engine, "A", "questionnaire", participant="P02")
        assert client.post("/station/A/answer", data={**form_a, **tlx()}).status_code == 403
    finally:
        engine.dispose()
    assert [r[0] for r in responses(study.db)].count("P01") == 0
    assert len(responses(study.db, "P02")) == 1


def test_no_participant_page_shows_a_method_or_a_participant_code(
    client: TestClient, study: Study
) -> None:
    form_a = form_of(client.get("/station/A").text)
    pages = {
        "TLX form": client.get("/station/A"),
        "ranking form": client.get("/station/C"),
        "in a trial": client.get("/station/D"),
        "no such station": client.get("/station/nobody-here"),
        "bad name": client.get("/station/%20x"),
        "refused parameter": client.get("/station/A?participant=P02"),
        "poll": client.get("/station/A/poll"),
        "refused answer": client.post("/station/A/answer", data={**form_a, "item_mental": "x"}),
        "expired form": client.post("/station/A/answer", data={**form_a, "csrf": "1"}),
        "thanks": client.post("/station/A/answer", data={**form_a, **tlx()}),
        "waiting": client.get("/station/A"),
    }
    assert pages["in a trial"].status_code == 200 and "Please wait" in pages["in a trial"].text
    assert "Please wait" in pages["no such station"].text
    assert pages["thanks"].status_code == 200 and "Thank you" in pages["thanks"].text
    assert re.fullmatch(r'\{"page":"[0-9a-f]{16}"\}', pages["poll"].text)
    for what, page in pages.items():
        assert not leaks(page.text), f"{what}: {leaks(page.text)}"
    # the experimenter's dashboard is where the methods are
    dashboard = client.get("/dashboard").text
    assert leaks(dashboard)


def test_a_waiting_page_changes_when_a_questionnaire_becomes_due(
    client: TestClient, study: Study
) -> None:
    engine = open_engine(study.db)
    try:
        set_station(engine, "A", "trial", participant="P01")
        waiting = client.get("/station/A/poll").json()["page"]
        assert client.get("/station/A/poll").json()["page"] == waiting
        set_station(engine, "A", "questionnaire", participant="P01")
        asking = client.get("/station/A/poll").json()["page"]
    finally:
        engine.dispose()
    assert asking != waiting
    assert f'var page = "{asking}"' in client.get("/station/A").text


def test_the_thanks_page_moves_on_even_when_the_session_ended_before_it_was_shown(
    client: TestClient, study: Study
) -> None:
    """The last answer ends the session; a browser slow to follow the redirect sees it ended.

    The thanks page's fingerprint is its own, so its poll always moves on to the
    page due now: here the last page. (It once took the finished station's
    fingerprint when fetched late, and stayed on "the next part will appear".)
    """
    engine = open_engine(study.db)
    try:
        for item in due(engine, study.pf, "P01"):  # its last answer given
            submit(engine, study.pf, item, dict.fromkeys(TLX_ITEMS, 35), "browser")
        assert due(engine, study.pf, "P01") == []
        set_station(engine, "A", "finished", participant="P01")
    finally:
        engine.dispose()
    thanks = client.get("/station/A/thanks").text
    assert "Your answers are saved." in thanks
    shown = re.search(r'var page = "([0-9a-f]{16})"', thanks)
    assert shown is not None
    assert client.get("/station/A/poll").json()["page"] != shown.group(1)
    assert "That was the last part." in client.get("/station/A").text


# ------------------------------------------------------------------ the dashboard


def test_the_dashboard_shows_progress_stations_aborted_attempts_and_warnings(
    client: TestClient, study: Study
) -> None:
    with sqlite3.connect(study.db) as conn:  # station D's session stopped writing 9 s ago
        conn.execute(
            "UPDATE stations SET updated_at = datetime(updated_at, '-9 seconds') WHERE name = 'D'"
        )
    status = client.get("/api/status").json()
    people = {p["code"]: p for p in status["participants"]}
    assert {c: (p["completed"], p["scheduled"]) for c, p in people.items()} == {
        "P01": (1, 4), "P02": (2, 4), "P03": (4, 4), "P04": (0, 4),
    }  # fmt: skip
    assert {c: p["next_index"] for c, p in people.items()} == {
        "P01": 2, "P02": 3, "P03": None, "P04": 1,
    }  # fmt: skip
    assert {c: (p["answered"], p["due"]) for c, p in people.items()} == {
        "P01": (0, 1), "P02": (1, 1), "P03": (4, 1), "P04": (0, 0),
    }  # fmt: skip
    assert people["P03"]["next_due"] == "Your preference"
    assert people["P04"]["aborted_attempts"] == 1
    assert status["aborted_total"] == 1
    [aborted] = status["aborted"]
    p04 = trial_row(study.db, "P04", 1)
    assert (aborted["code"], aborted["schedule_index"], aborted["attempt"]) == ("P04", 1, 1)
    assert aborted["reason"] == "joystick disconnected (scripted)"
    assert aborted["method"] == p04["method"]

    stations = {s["name"]: s for s in status["stations"]}
    d = stations["D"]
    assert (d["state"], d["participant"], d["method_label"], d["method"]) == (
        "trial", "P04", p04["method_label"], p04["method"],
    )  # fmt: skip
    assert d["stale"] and d["slow"] and d["age_s"] >= 9
    assert (d["rate_hz"], d["control_rate_hz"]) == (20.0, 30.0)
    assert not stations["A"]["stale"] and stations["A"]["method"] is None
    warnings = status["warnings"]
    assert any(w.startswith("station D: in a trial, but its last update was") for w in warnings)
    assert "station D: the loop runs at 20.0 Hz, under 90% of 30 Hz" in warnings
    assert status["slow_total"] == 1
    assert (status["slow"][0]["code"], status["slow"][0]["min_rate_hz"]) == ("P03", 20.0)

    page = client.get("/dashboard")
    assert page.status_code == 200
    for shown in (
        "joystick disconnected (scripted)",
        f"<td>{p04['method']}</td>",
        '<span class="flag">stale</span>',
        '<span class="flag">slow</span>',
        "4 / 4",
        "1: Your preference",
    ):
        assert shown in page.text, shown
    live = client.get("/dashboard/live")
    assert 'id="station-D" class="warn"' in live.text and "<html" not in live.text


@pytest.mark.slow
def test_the_dashboard_and_an_answer_on_postgresql(
    postgres,  # noqa: F811
    paper_text: str,
    tmp_path: Path,
) -> None:
    url = postgres("web")
    protocol = tmp_path / "web.toml"
    protocol.write_text(web_protocol_text(paper_text), encoding="utf-8")
    pf = load_protocol(protocol)
    init_study(url, pf)
    run_participant(url, "P01", ScriptedRunner(), pf, max_trials=1, allow_simulated_input=True)
    run_participant(
        url, "P02", ScriptedRunner(faults={1: ("abort", 2)}), pf, allow_simulated_input=True
    )
    engine = open_engine(url)
    try:
        set_station(engine, "A", "questionnaire", participant="P01")
        set_station(engine, "B", "trial", participant="P02", method_label="Mode B", rate_hz=29.5)
    finally:
        engine.dispose()
    client = TestClient(create_app(url), base_url="http://127.0.0.1")
    form = form_of(client.get("/station/A").text)
    assert client.post("/station/A/answer", data={**form, **tlx(25)}).status_code == 200
    assert client.post("/station/A/answer", data={**form, **tlx(25)}).status_code == 200
    status = client.get("/api/status").json()
    people = {p["code"]: p for p in status["participants"]}
    assert (people["P01"]["completed"], people["P01"]["answered"], people["P01"]["due"]) == (
        1,
        1,
        0,
    )
    assert status["aborted"][0]["reason"] == "experimenter aborted the trial (scripted)"
    stations = {s["name"]: s for s in status["stations"]}
    assert stations["B"]["state"] == "trial" and not stations["B"]["slow"]
    engine = open_engine(url)
    try:
        with engine.connect() as conn:
            rows = conn.execute(text("SELECT instrument, occasion, score FROM responses")).all()
    finally:
        engine.dispose()
    assert [tuple(r) for r in rows] == [("nasa_tlx", "block:1:1", 25.0)]
    assert "Please wait" in client.get("/station/A").text


def test_the_dashboard_reads_a_study_whose_protocol_it_cannot_parse(tmp_path: Path) -> None:
    from analysis.synthetic import SyntheticConfig, write_synthetic_study

    db = tmp_path / "synthetic.db"
    write_synthetic_study(
        f"sqlite:///{db}", SyntheticConfig(n_participants=4, n_sets=1, environments=("E1",))
    )
    client = TestClient(create_app(str(db)), base_url="http://127.0.0.1")
    status = client.get("/api/status").json()
    assert [p["due"] for p in status["participants"]] == [None] * 4
    assert [p["completed"] for p in status["participants"]] == [4] * 4
    [warning] = status["warnings"]
    assert warning.startswith("protocol synthetic: the stored protocol cannot be read here")
    page = client.get("/dashboard")
    assert page.status_code == 200 and "<td>?</td>" in page.text
    # a participant's page of such a study is neutral, its reason in the server's log
    engine = open_engine(db)
    try:
        code = client.get("/api/status").json()["participants"][0]["code"]
        set_station(engine, "A", "questionnaire", participant=code)
    finally:
        engine.dispose()
    neutral = client.get("/station/A")
    assert neutral.status_code == 503 and "Please tell the experimenter" in neutral.text
    assert not leaks(neutral.text)
