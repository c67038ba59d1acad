"""``study verify``: does the database still hold what was recorded?

`verify_database` opens a study database (its schema version checked) and
runs `study.record.schema.integrity_check`: every completed trial's
content hash recomputed against the one stored at completion, and the
rows that are gone or left over. Problems, one line each:

- ``missing``: a completed trial with fewer samples than it recorded, a
  scheduled trial or an attempt without its row (a gap in a participant's
  schedule or a trial's attempts), a trial left without a live attempt;
- ``changed``: a completed trial whose fields, samples or events differ
  from what was stored (hash mismatch), or whose hash was cleared;
- ``orphaned``: samples or events whose trial is missing or was never run;
- ``unprotected``: a trigger of `study.record.schema.create_triggers` is gone.

The triggers refuse such edits in the first place; these checks find them
once the triggers were dropped (or the file was edited by other means).
The analysis runs the same check (`study.record.schema.integrity_check`).

Example::

    from study.record.verify import verify_database
    report = verify_database("study.db")
    print(*report.lines(), sep="\\n")
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass

from study.record import database
from study.record.schema import IntegrityProblem, integrity_check


@dataclass(frozen=True)
class VerifyReport:
    """What `verify_database` found in ``database`` (its ``--db`` form)."""

    database: str
    trials_checked: int
    problems: tuple[IntegrityProblem, ...]

    @property
    def ok(self) -> bool:
        return not self.problems

    def lines(self) -> list[str]:
        """One line per problem, or one line saying all is well."""
        if self.ok:
            return [
                f"{self.database}: ok, {self.trials_checked} completed trials match their"
                " content hashes; nothing missing or orphaned"
            ]
        return [str(p) for p in self.problems]

    def summary(self) -> str:
        """One line: how many trials were checked and problems found."""
        if self.ok:
            return self.lines()[0]
        kinds: dict[str, int] = {}
        for p in self.problems:
            kinds[p.kind] = kinds.get(p.kind, 0) + 1
        found = ", ".join(f"{n} {kind}" for kind, n in sorted(kinds.items()))
        return (
            f"{self.database}: {len(self.problems)} problem(s) ({found}) in"
            f" {self.trials_checked} completed trials checked"
        )


def verify_database(url: str | os.PathLike[str]) -> VerifyReport:
    """Check the study database at ``url`` (module docstring); reads only.

    Raises `study.errors.StorageError` (`SchemaVersionError`) for a missing
    database, one that is not a study database, or one of another version.
    """
    engine = database.open_engine(url)
    try:
        check = integrity_check(engine)
        return VerifyReport(database.db_argument(engine), check.trials_checked, check.problems)
    finally:
        engine.dispose()


def sample_digest_query(*, completed_only: bool = True) -> str:
    """The SQL of `sample_digest`'s rows (plain SQL: any driver, any schema version with
    these sample columns, can run it)."""
    from study.record.schema import SAMPLE_COLUMN_NAMES

    columns = [c for c in SAMPLE_COLUMN_NAMES if c not in ("trial_id", "loop_period_s")]
    return (
        f"SELECT p.code, t.schedule_index, t.attempt, {', '.join('s.' + c for c in columns)}"
        " FROM samples s JOIN trials t ON t.id = s.trial_id"
        " JOIN participants p ON p.id = t.participant_id"
        + (" WHERE t.status = 'completed'" if completed_only else "")
        + " ORDER BY p.code, t.schedule_index, t.attempt, s.step"
    )


def sample_digest(db: str | os.PathLike[str], *, completed_only: bool = True) -> tuple[str, int]:
    """(SHA-256, rows) of a database's samples: do two databases hold the same trials?

    Every sample column but ``trial_id`` (a row id) and ``loop_period_s`` (the
    measured wall-clock period), in (participant code, schedule index,
    attempt, step) order, of the completed attempts (``completed_only``) or
    of all. Two dry-runs of one protocol, or a sweep's cohort and the
    dry-run of its protocol file, give the same digest.
    """
    from sqlalchemy import text

    query = sample_digest_query(completed_only=completed_only)
    engine = database.open_engine(db)
    h = hashlib.sha256()
    n = 0
    try:
        with engine.connect() as conn:
            for row in conn.execute(text(query)):
                h.update(repr(tuple(row)).encode())
                n += 1
    finally:
        engine.dispose()
    return h.hexdigest(), n
