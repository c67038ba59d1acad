"""What the tests of ``study serve`` share: a small study with questionnaires, and leak checks.

The protocol is the paper's with one environment, one set, no practice and
four participants (four trials each: one method block of one trial per
mode), and a ``[questionnaires]`` table: the NASA-TLX after every block
(here every trial, so each is about one mode) and the ranking of the modes
at the end of the session.
"""

from __future__ import annotations

import re
import sqlite3
from pathlib import Path

from study.config.protocol import ProtocolFile, load_protocol
from study.record.recorder import LoopTiming, TrialOutcome, TrialRecorder
from study.runtime.runner import TrialSpec
from study.runtime.scripted import ScriptedRunner
from study.runtime.session import init_study, run_participant
from tests.study.conftest import mutate

QUESTIONNAIRES = """
[[questionnaires.ask]]
instrument = "nasa_tlx"
after = "block"

[[questionnaires.ask]]
instrument = "mode_ranking"
after = "session"
"""

#: the methods of the study, as codes (a word of the page) and in words (any case)
METHOD_CODES = ("DC", "NG", "LB", "OA")
METHOD_WORDS = (
    "direct control",
    "natural gradient",
    "natural-gradient",
    "blending",
    "obstacle avoidance",
    "shared control",
)
PARTICIPANT_CODE = re.compile(r"\b[PS]\d{2,3}\b")
TLX_ITEMS = ("mental", "physical", "temporal", "performance", "effort", "frustration")


def without_questionnaires(text: str) -> str:
    """``text`` without its ``[questionnaires]`` tables (the paper's protocol has some)."""
    out: list[str] = []
    inside = False
    for line in text.splitlines(keepends=True):
        stripped = line.strip()
        if stripped.startswith("["):
            inside = stripped.lstrip("[").startswith("questionnaires")
        if not inside:
            out.append(line)
    return "".join(out)


def web_protocol_text(paper_text: str) -> str:
    """The small protocol with its questionnaires (module docstring)."""
    text = without_questionnaires(paper_text)
    text = mutate(text, 'environments = ["E1", "E2", "E3", "E4"]', 'environments = ["E1"]')
    text = mutate(text, "participants = 16", "participants = 4")
    text = mutate(text, "sets = 3", "sets = 1")
    text = mutate(text, "trials_per_method = 1", "trials_per_method = 0")
    return text + QUESTIONNAIRES


def make_study(folder: Path, paper_text: str) -> tuple[Path, ProtocolFile]:
    """A fresh study database of the small protocol in ``folder``: (db, protocol)."""
    protocol = folder / "web.toml"
    protocol.write_text(web_protocol_text(paper_text), encoding="utf-8")
    pf = load_protocol(protocol)
    db = folder / "study.db"
    init_study(db, pf)
    return db, pf


def run_trials(
    db: Path, code: str, pf: ProtocolFile, n: int | None, runner: ScriptedRunner | None = None
) -> None:
    """``code``'s next ``n`` trials (None: all) with the scripted runner."""
    run_participant(
        db, code, runner or ScriptedRunner(), pf, max_trials=n, allow_simulated_input=True
    )


class SlowRunner(ScriptedRunner):
    """The scripted runner, its trials reporting a loop that fell to 20 Hz over some second."""

    def run(self, spec: TrialSpec, recorder: TrialRecorder) -> TrialOutcome:
        outcome = super().run(spec, recorder)
        return TrialOutcome(outcome.outcome, outcome.duration_s, LoopTiming(29.0, 20.0, 4))


def trial_row(db: Path, code: str, schedule_index: int) -> sqlite3.Row:
    """The live attempt of ``code`` at ``schedule_index`` (id, method, method_label, ...)."""
    with sqlite3.connect(db) as conn:
        conn.row_factory = sqlite3.Row
        row = conn.execute(
            "SELECT t.* FROM trials t JOIN participants p ON p.id = t.participant_id"
            " WHERE p.code = ? AND t.schedule_index = ? AND t.status != 'aborted'",
            (code, schedule_index),
        ).fetchone()
    assert row is not None, f"no live trial {schedule_index} of {code}"
    return row


def responses(db: Path, code: str | None = None) -> list[tuple[str, str, str, str]]:
    """(participant, instrument, occasion, source) of every stored response."""
    with sqlite3.connect(db) as conn:
        return conn.execute(
            "SELECT p.code, r.instrument, r.occasion, r.source FROM responses r"
            " JOIN participants p ON p.id = r.participant_id"
            + (" WHERE p.code = ?" if code else "")
            + " ORDER BY r.id",
            (code,) if code else (),
        ).fetchall()


def leaks(html: str, allowed_codes: tuple[str, ...] = ()) -> list[str]:
    """What of the study a participant's page must not show, found in ``html``."""
    found = [code for code in METHOD_CODES if re.search(rf"\b{code}\b", html)]
    found += [word for word in METHOD_WORDS if word in html.lower()]
    found += [c for c in PARTICIPANT_CODE.findall(html) if c not in allowed_codes]
    return found
