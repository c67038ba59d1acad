"""Questionnaires: the protocol's table, what is due when, answers checked and stored once,
asked during a session (and first on resume), and the station's row for the dashboard."""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from study.config.protocol import load_protocol, parse_protocol_text
from study.config.questionnaires import BUILTIN_INSTRUMENTS
from study.errors import ProtocolError, QuestionnaireError
from study.record import answers, database
from study.runtime import questionnaires as q
from study.runtime.scripted import ScriptedRunner
from study.runtime.session import _Board, init_study, run_participant
from tests.study.conftest import mutate

ASK = """
[[questionnaires.ask]]
instrument = "trial_items"
after = "trial"

[[questionnaires.ask]]
instrument = "nasa_tlx"
after = "block"
sets = [2]

[[questionnaires.ask]]
instrument = "mode_ranking"
after = "session"
"""


def small(paper_text: str, extra: str = ASK) -> str:
    """Two methods, two environments, two sets, no practice: 8 trials a participant."""
    text = mutate(paper_text, 'methods = ["DC", "NG", "LB", "OA"]', 'methods = ["DC", "NG"]')
    text = mutate(text, 'LB = "Mode C"\nOA = "Mode D"\n', "")
    text = mutate(text, "participants = 16", "participants = 2")
    text = mutate(text, 'environments = ["E1", "E2", "E3", "E4"]', 'environments = ["E1", "E2"]')
    text = mutate(text, "sets = 3", "sets = 2")
    text = mutate(text, "trials_per_method = 1", "trials_per_method = 0")
    start, end = text.index("[questionnaires]"), text.index("# The practice environment")
    return text[:start] + text[end:] + extra


@pytest.fixture
def study(tmp_path: Path, paper_text: str):
    protocol = tmp_path / "small.toml"
    protocol.write_text(small(paper_text), encoding="utf-8")
    pf = load_protocol(protocol)
    db = tmp_path / "study.db"
    init_study(db, pf)
    return db, pf


class Scripted:
    """An asker that answers from a function, and counts what it was asked."""

    source = "terminal"

    def __init__(self, answer=None) -> None:
        self.asked: list[q.Due] = []
        self.answer = answer or default_answer

    def ask(self, item: q.Due) -> Any:
        self.asked.append(item)
        return self.answer(item)


def default_answer(item: q.Due) -> Any:
    if item.instrument.kind == "ranking":
        return list(reversed(item.labels))
    return {i.id: i.max for i in item.instrument.items}


def rows(db: Path, sql: str) -> list[tuple]:
    with sqlite3.connect(db) as conn:
        return conn.execute(sql).fetchall()


# --------------------------------------------------------------------------- the protocol


def test_a_protocol_without_questionnaires_asks_nothing(paper_text) -> None:
    pf = parse_protocol_text(small(paper_text, ""), "small.toml")
    assert pf.protocol.questionnaires is None
    assert "questionnaires" not in json.loads(pf.canonical_json)


def test_the_paper_s_default_set(paper) -> None:
    asks = paper.protocol.questionnaires.ask
    assert [(a.instrument, a.after, a.sets) for a in asks] == [
        ("trial_items", "trial", None),
        ("nasa_tlx", "block", "last"),
        ("mode_ranking", "session", None),
    ]


def test_the_table_is_validated_and_hashed(paper_text) -> None:
    pf = parse_protocol_text(small(paper_text), "small.toml")
    asks = pf.protocol.questionnaires.ask
    assert [(a.instrument, a.after, a.sets) for a in asks] == [
        ("trial_items", "trial", None),
        ("nasa_tlx", "block", [2]),
        ("mode_ranking", "session", None),
    ]
    other = parse_protocol_text(small(paper_text, ASK.replace("sets = [2]", "sets = [1]")), "s")
    assert other.hash != pf.hash
    assert json.loads(pf.canonical_json)["questionnaires"]["ask"][1]["sets"] == [2]


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (ASK.replace('"nasa_tlx"', '"tlx"'), r"ask: unknown instrument 'tlx'; known: mode_ranking"),
        (ASK.replace("sets = [2]", "sets = [5]"), r"questionnaires.ask\[1\].sets: set 5 is beyond"),
        (
            ASK.replace('after = "block"', 'after = "week"'),
            r"questionnaires.ask\[1\].after: input should be 'trial', 'block', 'set' or 'session'",
        ),
        (ASK + ASK, r"trial_items after trial is listed twice"),
        (
            '[[questionnaires.instruments]]\nid = "sus"\ntitle = "Mine"\n'
            "[[questionnaires.instruments.items]]\n"
            'id = "a"\ntext = "A?"\nmin = 1\nmax = 5\nanchors = ["no", "yes"]\n',
            r"'sus' is a built-in instrument",
        ),
        (
            '[[questionnaires.instruments]]\nid = "mine"\ntitle = "Mine"\n'
            "[[questionnaires.instruments.items]]\n"
            'id = "a"\ntext = "A?"\nmin = 1\nmax = 5\nstep = 3\nanchors = ["no", "yes"]\n',
            r"\(max - min\) / step must be a whole number",
        ),
    ],
)
def test_a_bad_table_is_one_line(paper_text, extra, message) -> None:
    with pytest.raises(ProtocolError, match=message) as e:
        parse_protocol_text(small(paper_text, extra), "small.toml")
    assert "\n" not in str(e.value)


def test_a_protocol_s_own_instrument(paper_text) -> None:
    extra = (
        '[[questionnaires.instruments]]\nid = "trust"\ntitle = "Trust"\nscale = "interval"\n'
        'score = "mean"\n[[questionnaires.instruments.items]]\nid = "trust"\n'
        'text = "I trusted the robot."\nmin = 0\nmax = 10\nanchors = ["not at all", "fully"]\n'
        '\n[[questionnaires.ask]]\ninstrument = "trust"\nafter = "set"\n'
    )
    pf = parse_protocol_text(small(paper_text, extra), "small.toml")
    trust = pf.protocol.questionnaires.instrument("trust")
    assert trust.score_of({"trust": 7.0}) == 7.0
    assert trust.problems({"trust": 11}, []) == ["trust: must be in [0, 10], got 11"]


def test_built_in_scores() -> None:
    tlx, sus = BUILTIN_INSTRUMENTS["nasa_tlx"], BUILTIN_INSTRUMENTS["sus"]
    values = dict(zip([i.id for i in tlx.items], [10, 20, 30, 40, 50, 60], strict=True))
    assert tlx.score_of(values) == 35.0
    # SUS: all 3s score 50; best answers (5 on odd, 1 on even items) score 100
    assert sus.score_of({f"q{k}": 3 for k in range(1, 11)}) == 50.0
    assert sus.score_of({f"q{k}": 5 if k % 2 else 1 for k in range(1, 11)}) == 100.0
    assert tlx.problems({**values, "mental": 12}, []) == [
        "mental: must be 0 plus a multiple of 5, got 12"
    ]
    assert tlx.problems({**values, "mental": True}, []) == ["mental: must be a number, got True"]


# --------------------------------------------------------------------------- due and stored


def test_what_is_due_follows_the_schedule(study) -> None:
    db, pf = study
    engine = database.open_engine(db)
    assert q.due(engine, pf, "P01") == []
    run_participant(db, "P01", ScriptedRunner(), pf, allow_simulated_input=True, max_trials=4)
    due = q.due(engine, pf, "P01")
    # set 1: a trial questionnaire after each of the four trials, no TLX (sets = [2])
    assert [(d.instrument.id, d.occasion.key) for d in due] == [
        ("trial_items", f"trial:{k}") for k in range(1, 5)
    ]
    assert {d.occasion.method for d in due} == {"DC", "NG"}
    run_participant(db, "P01", ScriptedRunner(), pf, allow_simulated_input=True)
    due = q.due(engine, pf, "P01")
    keys = [(d.instrument.id, d.occasion.key) for d in due]
    assert keys.count(("nasa_tlx", "block:2:1")) == 1 and keys.count(("nasa_tlx", "block:2:2")) == 1
    assert keys[-1] == ("mode_ranking", "session") and len(keys) == 8 + 2 + 1
    tlx = [d for d in due if d.instrument.id == "nasa_tlx"]
    assert [d.occasion.schedule_index for d in tlx] == [6, 8]  # each block's last trial
    assert tlx[0].title() == f"Workload (NASA-TLX): {tlx[0].occasion.method_label}"
    engine.dispose()


def test_an_answer_is_checked_and_stored_once(study) -> None:
    db, pf = study
    engine = database.open_engine(db)
    run_participant(db, "P01", ScriptedRunner(), pf, allow_simulated_input=True, max_trials=1)
    item = q.due(engine, pf, "P01")[0]
    with pytest.raises(
        QuestionnaireError,
        match=r"in_control: must be in \[1, 7\], got 9; robot_helped: not answered",
    ):
        q.submit(engine, pf, item, {"in_control": 9}, "browser")
    with pytest.raises(QuestionnaireError, match="must be a table"):
        q.submit(engine, pf, item, ["x"], "browser")
    assert rows(db, "SELECT count(*) FROM responses") == [(0,)]
    first = q.submit(engine, pf, item, {"in_control": 6, "robot_helped": 2}, "browser")
    again = q.submit(engine, pf, item, {"in_control": 1, "robot_helped": 1}, "browser")
    assert first.created and not again.created and again.response_id == first.response_id
    assert rows(db, "SELECT item, value FROM response_items ORDER BY item") == [
        ("in_control", 6.0), ("robot_helped", 2.0)
    ]  # fmt: skip
    assert rows(db, "SELECT occasion, method, source, kind, scale FROM responses") == [
        ("trial:1", item.occasion.method, "browser", "scale", "ordinal")
    ]
    # stored answers are read-only
    with sqlite3.connect(db) as conn, pytest.raises(sqlite3.IntegrityError, match="read-only"):
        conn.execute("UPDATE response_items SET value = 7")
    with sqlite3.connect(db) as conn, pytest.raises(sqlite3.IntegrityError, match="kept"):
        conn.execute("DELETE FROM responses")
    assert q.due(engine, pf, "P01") == []
    engine.dispose()


def test_two_processes_submitting_one_occasion_store_it_once(study) -> None:
    db, pf = study
    run_participant(db, "P02", ScriptedRunner(), pf, allow_simulated_input=True, max_trials=1)
    engine = database.open_engine(db)
    item = q.due(engine, pf, "P02")[0]
    results: list[Any] = []
    barrier = threading.Barrier(4)

    def send() -> None:
        barrier.wait()
        results.append(q.submit(engine, pf, item, {"in_control": 4, "robot_helped": 4}, "browser"))

    threads = [threading.Thread(target=send) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(r.created for r in results) == [False, False, False, True]
    assert rows(db, "SELECT count(*) FROM responses") == [(1,)]
    engine.dispose()


def test_a_session_asks_after_each_trial_and_first_on_resume(study) -> None:
    db, pf = study

    class StopAtTlx(Scripted):
        def ask(self, item):
            if item.instrument.id == "nasa_tlx":
                raise KeyboardInterrupt
            return super().ask(item)

    first = StopAtTlx()
    with pytest.raises(KeyboardInterrupt):
        run_participant(db, "P01", ScriptedRunner(), pf, allow_simulated_input=True, asker=first)
    # trials 1-6 and their items answered; the TLX after trial 6 was interrupted
    assert [d.occasion.key for d in first.asked] == [f"trial:{k}" for k in range(1, 7)]
    assert rows(db, "SELECT count(*) FROM trials WHERE status = 'completed'") == [(6,)]
    second = Scripted()
    summary = run_participant(
        db, "P01", ScriptedRunner(), pf, allow_simulated_input=True, asker=second
    )
    asked = [(d.instrument.id, d.occasion.key) for d in second.asked]
    assert asked[0] == ("nasa_tlx", "block:2:1")  # before trial 7
    assert asked[1:] == [
        ("trial_items", "trial:7"), ("trial_items", "trial:8"), ("nasa_tlx", "block:2:2"),
        ("mode_ranking", "session"),
    ]  # fmt: skip
    assert summary.answered == 5 and summary.questionnaires_due == 0
    ranking = rows(
        db,
        "SELECT ri.item, ri.value, ri.method FROM response_items ri JOIN responses r"
        " ON r.id = ri.response_id WHERE r.instrument = 'mode_ranking' ORDER BY ri.value",
    )
    labels = q.mode_labels(pf)
    assert ranking == [(labels[1], 1.0, "NG"), (labels[0], 2.0, "DC")]
    tlx = rows(db, "SELECT score FROM responses WHERE instrument = 'nasa_tlx'")
    assert tlx == [(100.0,), (100.0,)]


def test_a_refused_answer_is_asked_again(study) -> None:
    db, pf = study
    replies = iter([{"in_control": 0, "robot_helped": 1}, {"in_control": 3, "robot_helped": 1}])

    class Twice(Scripted):
        def __init__(self):
            super().__init__(lambda item: next(replies))
            self.told: list[str] = []

        def refused(self, message):
            self.told.append(message)

    asker = Twice()
    run_participant(
        db, "P02", ScriptedRunner(), pf, allow_simulated_input=True, asker=asker, max_trials=1
    )
    assert asker.told == ["trial_items (trial:1): in_control: must be in [1, 7], got 0"]
    assert rows(db, "SELECT value FROM response_items WHERE item = 'in_control'") == [(3.0,)]


def test_the_terminal_asker_reads_and_checks_lines() -> None:
    lines = iter(["9", "x", "4", "5", "1 1", "2 1"])
    said: list[str] = []
    asker = q.TerminalAsker(lambda text: next(lines), said.append)
    trial = BUILTIN_INSTRUMENTS["trial_items"]
    occasion = answers.Occasion("trial", 1, 1, 1, 1, "NG", "Mode B")
    got = asker.ask(q.Due("P01", trial, occasion, ("Mode A", "Mode B")))
    assert got == {"in_control": 4.0, "robot_helped": 5.0}
    assert "in_control: must be in [1, 7], got 9.0" in said
    rank = asker.ask(
        q.Due(
            "P01",
            BUILTIN_INSTRUMENTS["mode_ranking"],
            answers.Occasion("session"),
            ("Mode A", "Mode B"),
        )
    )
    assert rank == ["Mode B", "Mode A"]
    assert "--- About this trial: Mode B ---" in said and all("NG" not in s for s in said)


def test_the_browser_asker_waits_for_the_page_s_answer(study) -> None:
    db, pf = study
    engine = database.open_engine(db)
    run_participant(db, "P01", ScriptedRunner(), pf, allow_simulated_input=True, max_trials=1)
    item = q.due(engine, pf, "P01")[0]
    waited: list[q.Due] = []
    polls: list[int] = []

    def page_answers_on_third_poll(_s: float) -> None:
        polls.append(1)
        assert answers.station_states(engine)[0]["state"] == "questionnaire"
        if len(polls) == 3:
            q.submit(engine, pf, item, {"in_control": 2, "robot_helped": 3}, "browser")

    asker = q.BrowserAsker(engine, "A", on_wait=waited.append, sleep=page_answers_on_third_poll)
    assert q.run_questionnaires(engine, pf, "P01", asker) == 1
    assert waited == [item] and len(polls) == 3
    assert rows(db, "SELECT source FROM responses") == [("browser",)]
    engine.dispose()


# --------------------------------------------------------------------------- stations


def test_a_session_keeps_its_station_row(study) -> None:
    db, pf = study
    seen: list[tuple] = []
    engine = database.open_engine(db)

    class Watching(ScriptedRunner):
        def run(self, spec, recorder):
            row = answers.station_states(engine)[0]
            seen.append(
                (row["state"], row["participant"], row["schedule_index"], row["method_label"])
            )
            return super().run(spec, recorder)

    run_participant(
        db, "P01", Watching(), pf, allow_simulated_input=True, station="lab-1", max_trials=2
    )
    assert [s[0] for s in seen] == ["trial", "trial"] and [s[2] for s in seen] == [1, 2]
    assert seen[0][1] == "P01" and seen[0][3].startswith("Mode ")
    (row,) = answers.station_states(engine)
    assert (row["name"], row["state"], row["participant"]) == ("lab-1", "idle", "P01")
    run_participant(db, "P01", ScriptedRunner(), pf, allow_simulated_input=True, station="lab-1")
    assert answers.station_states(engine)[0]["state"] == "finished"
    engine.dispose()


def test_the_heartbeat_writes_the_loop_rate(study) -> None:
    db, _ = study
    engine = database.open_engine(db)

    class Recorder:
        def __init__(self) -> None:
            self.samples: list[int] = []

    board = _Board(engine, "lab-2", "P01")
    rec = Recorder()
    stop = threading.Event()

    def fill() -> None:
        # A loop recording at 100 Hz of wall time: each wake-up catches up to the samples
        # the clock says are due, so a thread starved on a loaded machine (it woke at 6 Hz
        # once, under two test processes and their workers on two cores) still records at
        # the rate it stands for; the heartbeat's rate is what this test checks.
        start = time.monotonic()
        while not stop.wait(0.01):
            due = int((time.monotonic() - start) * 100.0)
            rec.samples.extend([1] * (due - len(rec.samples)))

    filler = threading.Thread(target=fill)
    filler.start()
    spec = type("S", (), {"schedule_index": 3, "method_label": "Mode A", "method": "DC"})()
    board.trial(7, spec, 8, "E1", rec)
    try:
        deadline = threading.Event()
        for _ in range(100):
            row = answers.station_states(engine)[0]
            if row["rate_hz"] is not None:
                break
            deadline.wait(0.1)
    finally:
        board.end_trial()
        stop.set()
        filler.join()
    assert row["state"] == "trial" and row["trial_id"] == 7 and row["environment"] == "E1"
    assert 30 < row["rate_hz"] < 130  # 100 Hz, the window's edges on a loaded machine
    engine.dispose()


@pytest.mark.parametrize("name", ["a/b", "", "-x", "x" * 65, "lab 1"])
def test_a_station_name_that_cannot_be_an_address_is_refused(tmp_path: Path, name: str) -> None:
    from typer.testing import CliRunner

    from study.cli import app

    done = CliRunner().invoke(
        app, ["run", "--participant", "P01", "--db", str(tmp_path / "x.db"), "--station", name]
    )
    assert done.exit_code == 2, done.output
    assert done.output.strip().splitlines()[-1].startswith(f"error: --station {name!r}:")
    assert not (tmp_path / "x.db").exists()
