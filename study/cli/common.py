"""What every ``study`` command shares: the --db and --protocol options, output, errors.

Exit codes: 0 done; 1 refused or failed (database state, protocol changed,
runner missing, trial aborted); 2 bad input (invalid protocol file, a
participant count that cannot balance, participant ID, simulated input
for a person's code without --allow-scripted, usage); 130
interrupted with Ctrl-C (the trial is stored as aborted and runs again on
resume).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, NoReturn

import typer
from rich.console import Console

from study import errors
from study.config.protocol import ProtocolFile, load_protocol

DbOption = Annotated[
    str,
    typer.Option(
        "--db",
        envvar="STUDY_DB",
        help="Study database: a SQLite file path or any SQLAlchemy URL (env STUDY_DB).",
    ),
]
ProtocolOption = Annotated[
    Path,
    typer.Option("--protocol", help="Protocol TOML file.", dir_okay=False),
]


def make_console(stderr: bool = False) -> Console:
    return Console(stderr=stderr, highlight=False, soft_wrap=True)


def fail(error: Exception) -> NoReturn:
    """Print one line for ``error`` and exit with its code (module docstring)."""
    bad_input = isinstance(
        error,
        errors.ProtocolError
        | errors.ParticipantIdError
        | errors.UnbalancedError
        | errors.SimulatedInputError,
    )
    make_console(stderr=True).print(f"error: {error}", markup=False)
    raise typer.Exit(code=2 if bad_input else 1)


def protocol_or_fail(path: Path) -> ProtocolFile:
    """The protocol in ``path``, read and validated once; a bad file exits with code 2."""
    try:
        return load_protocol(path)
    except errors.Error as e:
        fail(e)
