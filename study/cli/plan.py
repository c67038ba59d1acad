"""``study schedule`` and ``study init``: the counterbalanced schedule, and a study from it."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from study import errors
from study.cli.common import (
    DbOption,
    ProtocolOption,
    describe,
    fail,
    make_console,
    open_db_or_fail,
    output_file_or_fail,
    protocol_or_fail,
    writing,
)
from study.config.protocol import DEFAULT_PROTOCOL
from study.record.database import DEFAULT_DB

app = typer.Typer()


@app.command()
def schedule(
    protocol: ProtocolOption = DEFAULT_PROTOCOL,
    csv_path: Annotated[
        Path, typer.Option("--csv", help="Write the schedule here as CSV.", dir_okay=False)
    ] = Path("schedule.csv"),
    participants: Annotated[
        int | None,
        typer.Option(help="Override the protocol's participant count (to try counts).", min=1),
    ] = None,
    participant: Annotated[
        str | None, typer.Option(help="Print this participant's trials one per line.")
    ] = None,
    allow_unbalanced: Annotated[
        bool, typer.Option(help="Build a schedule even if the count cannot be balanced.")
    ] = False,
) -> None:
    """Print the counterbalanced schedule as a table, write it as CSV, and show its balance.

    Example: study schedule --protocol protocols/ngsc_2020.toml --csv schedule.csv
    """
    from study.design.schedule import build_schedule

    output_file_or_fail(csv_path, "--csv")
    pf = protocol_or_fail(protocol)
    try:
        sched = build_schedule(
            pf.protocol, participants=participants, allow_unbalanced=allow_unbalanced
        )
        plan = sched.plan(participant) if participant else None
    except errors.Error as e:
        fail(e)
    console = make_console()
    p = pf.protocol
    console.print(
        f"{p.name} {p.version} (hash {pf.short_hash}): {len(sched.plans)} participants,"
        f" {p.design.sets} sets of {p.design.episodes_per_set} episodes,"
        f" {p.practice.trials_per_method * len(p.design.methods)} practice trials each"
    )
    if plan is not None:
        table = Table("trial", "set", "block", "episode", "method", "label", "environment")
        for t in plan.trials:
            set_name = "practice" if t.practice else str(t.set_index)
            table.add_row(
                str(t.schedule_index),
                set_name,
                str(t.block_index),
                str(t.episode_index),
                t.method,
                t.method_label,
                t.environment,
            )
    else:
        sets = range(1, p.design.sets + 1)
        table = Table("participant", *(f"set {s} methods" for s in sets), "set 1, block 1 envs")
        for pl in sched.plans:
            cells = []
            for s in sets:
                order: list[str] = []
                for t in pl.trials:
                    if t.set_index == s and (not order or order[-1] != t.method):
                        order.append(t.method)
                cells.append(" ".join(order))
            first = [t.environment for t in pl.trials if t.set_index == 1 and t.block_index == 1]
            table.add_row(pl.code, *cells, " ".join(first))
    console.print(table)
    for note in sched.notes:
        console.print(f"warning: {note}", markup=False)
    lines = sched.balance.summary()
    ok = sum(1 for c in sched.balance.checks if c.ok)
    console.print(f"balance: {ok} of {len(sched.balance.checks)} checks hold")
    for line in lines if not sched.balance.balanced else lines[:2]:
        console.print(f"  {line}", markup=False)
    try:
        with writing(csv_path, "--csv"):
            csv_path.write_text(sched.to_csv(), encoding="utf-8")
    except errors.Error as e:
        fail(e)
    console.print(f"wrote {csv_path} ({len(sched.trials)} trials)")


@app.command()
def init(
    protocol: ProtocolOption = DEFAULT_PROTOCOL,
    db: DbOption = DEFAULT_DB,
    allow_unbalanced: Annotated[
        bool, typer.Option(help="Create the study even if the count cannot be balanced.")
    ] = False,
    simulated: Annotated[
        bool, typer.Option(help="Simulated participants (codes S01, S02, ...) for a dry-run.")
    ] = False,
) -> None:
    """Create a study database from a protocol: participants and every scheduled trial.

    Example: study init --protocol protocols/ngsc_2020.toml --db study.db
    """
    from study.runtime.session import init_study

    pf = protocol_or_fail(protocol)
    url = open_db_or_fail(db, "create")
    created = _sqlite_path(url)
    existed = created is not None and created.exists()
    try:
        result = init_study(url, pf, allow_unbalanced=allow_unbalanced, simulated=simulated)
    except errors.StorageError as e:
        state = _study_state(url) if "not empty" in str(e) else None
        if state == "concurrent":
            fail(errors.StorageError(_CONCURRENT.format(db=db)))
        if state == "unfinished":
            fail(
                errors.StorageError(
                    f"database {db} holds an unfinished `study init` (its tables, but no study:"
                    " the init was interrupted or failed); delete it and run init again"
                )
            )
        fail(e)
    except errors.Error as e:
        fail(e)
    except Exception as e:
        message, code = describe(e)
        if created is not None and not existed and "disk is full" in message:
            # nothing of the study was committed: leave no half-made database behind
            for path in (created, *(created.with_name(created.name + s) for s in _SIDE_FILES)):
                path.unlink(missing_ok=True)
            message += f" ({created} was not created)"
        elif "already exists" in message or "UNIQUE constraint failed: meta" in message:
            message = _CONCURRENT.format(db=db)
        fail(message, code)
    console = make_console()
    console.print(
        f"created {db}: study {result.study_name} (protocol hash {result.protocol_hash[:12]}),"
        f" {result.participants} participants, {result.trials} planned trials",
        markup=False,
    )
    for note in result.schedule.notes:
        console.print(f"warning: {note}", markup=False)
    first = result.schedule.plans[0].code
    console.print(f"next: study run --participant {first} --db {db}", markup=False)


#: SQLite's files beside a database: rollback journal, write-ahead log, shared memory
_SIDE_FILES = ("-journal", "-wal", "-shm")


def _sqlite_path(url: str) -> Path | None:
    """The file of a plain SQLite URL (``sqlite:///PATH``), else None."""
    prefix = "sqlite:///"
    if url.startswith(prefix) and url != "sqlite:///:memory:" and "?" not in url:
        return Path(url.removeprefix(prefix))
    return None


_CONCURRENT = (
    "database {db} was created by another `study init` at the same time; use that study"
    " (`study status --db {db}`), or delete it and run init once"
)


def _study_state(url: str, wait_s: float = 5.0) -> str | None:
    """Why a database is "not empty" for ``init``: None (a study is in it, as said), or

    ``concurrent`` (its tables had no study, and one appeared within ``wait_s``: another
    init was writing it) or ``unfinished`` (still no study: an init that did not finish).
    """
    import time

    from sqlalchemy import create_engine, inspect, text

    engine = create_engine(url)
    try:
        if "studies" not in inspect(engine).get_table_names():
            return None
        deadline = time.monotonic() + wait_s
        first = True
        while True:
            with engine.connect() as conn:
                n = int(conn.execute(text("SELECT COUNT(*) FROM studies")).scalar_one())
            if n:
                return None if first else "concurrent"
            if time.monotonic() > deadline:
                return "unfinished"
            first = False
            time.sleep(0.25)
    except Exception:  # a database that cannot even be read: not this case
        return None
    finally:
        engine.dispose()
