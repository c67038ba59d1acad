"""``study verify`` and ``study recover-unsaved``: the database's tamper evidence and rescue files.

Example::

    study verify --db study.db
    study recover-unsaved unsaved_trials/trial-123-20260101T120000000000Z.json --db study.db
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from study import errors
from study.cli.common import (
    DbOption,
    exit_code,
    fail,
    make_console,
    open_db_or_fail,
    print_error,
)
from study.record.database import DEFAULT_DB

app = typer.Typer()


@app.command()
def verify(db: DbOption = DEFAULT_DB) -> None:
    """Check that every completed trial is as it was stored: content hashes, missing rows, orphans.

    Recomputes each completed trial's content hash (its fields, samples and
    events) against the one stored when it completed, and looks for trials,
    attempts or samples that are gone and for samples or events without their
    trial. Prints one line per problem; exit 0 if there are none, 1 if there
    are. Reads only.

    Example: study verify --db study.db
    """
    import dataclasses

    from study.record.verify import verify_database

    url = open_db_or_fail(db, "read")
    try:
        report = dataclasses.replace(verify_database(url), database=db)
    except errors.Error as e:
        fail(e)
    console = make_console()
    if report.ok:
        console.print(report.summary(), markup=False)
        return
    for line in report.lines():
        console.print(line, markup=False)
    console.print(report.summary(), markup=False)
    raise typer.Exit(code=1)


@app.command("recover-unsaved")
def recover_unsaved(
    files: Annotated[
        list[Path],
        typer.Argument(help="Rescue files (unsaved_trials/trial-*.json).", dir_okay=False),
    ],
    db: DbOption = DEFAULT_DB,
) -> None:
    """Import rescue files: attempts whose database write failed, as the completed trials they were.

    Each file is checked against the database (the same trial, participant,
    schedule index and attempt; every sample; the attempt stored as aborted
    with this file, or still running; not run again since) and imported in
    one transaction, or refused with one line. The trial's planned re-run is
    removed. Exit 0 if every file was imported, 2 if a file is not a rescue
    file, 1 if one was refused.

    Example: study recover-unsaved unsaved_trials/trial-123-*.json --db study.db
    """
    from study.record.rescue import import_rescue_file

    url = open_db_or_fail(db, "write")
    console = make_console()
    code = 0
    for path in files:
        try:
            imported = import_rescue_file(url, path)
        except (errors.RescueFileError, errors.RescueImportError) as e:  # this file: go on
            print_error(str(e))
            code = max(code, exit_code(e))
            continue
        except errors.Error as e:  # the database itself: the same for every file
            fail(e)
        console.print(str(imported), markup=False)
        if imported.removed_planned:
            console.print(
                f"  its planned re-run (trial {', '.join(map(str, imported.removed_planned))})"
                " was removed",
                markup=False,
            )
    if code:
        raise typer.Exit(code=code)
