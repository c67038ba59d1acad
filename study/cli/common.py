"""What every ``study`` command shares: the --db and --protocol options, output, errors.

Every error is one line on stderr, ``error: <what went wrong and what to do>``,
with no traceback unless the global ``--debug`` is given (``study --debug
status ...``). `StudyGroup` (the root app's class) turns whatever a command
lets through into that line: study errors, usage errors, database errors
(SQLAlchemy, sqlite3, the PostgreSQL driver), file-system errors and, last,
any unexpected exception (``error: unexpected ...``, exit 1).

Exit codes:

- 0 done;
- 1 refused or failed at run time: the database's state (missing, not
  initialised, of another schema version, damaged or truncated, locked by
  another writer for over 10 s, read-only for a command that writes, its
  server unreachable, its driver not installed, the disk full), a protocol
  that changed, a runner missing, an aborted trial, an output that cannot be
  written (no permission, read-only, a non-empty folder for ``export``
  without ``--force``);
- 2 bad input: usage (an unknown option, a bad value, a choice that is not
  listed), an invalid protocol file, a participant count that cannot
  balance, a participant ID, simulated input for a person's code without
  --allow-scripted, a ``--db`` that cannot be a database (a folder, a file
  that is not SQLite, a missing folder for ``init``, an unknown URL scheme),
  an output path that cannot be right (a folder where a file goes, a missing
  parent folder). A study error that is also a `ValueError` is bad input;
- 130 interrupted with Ctrl-C (the command says what was kept and how to
  resume).

`open_db_or_fail` checks ``--db`` before anything opens it and gives each
command the URL to use: a read-only command (``status``, ``export``,
``analyze``, ``verify``) reads a database whose file or folder is not
writable through SQLite's read-only URI (``mode=ro``, or ``immutable=1``
where a WAL database's shared-memory file cannot be made), and a PostgreSQL
URL gets a short connect timeout (`CONNECT_TIMEOUT_S`).
"""

from __future__ import annotations

import errno
import os
import shlex
import sqlite3
import sys
import tomllib
import traceback
import urllib.parse
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any, Literal, NoReturn

import typer
from rich.console import Console
from typer.core import TyperGroup

try:  # typer >= 0.22 carries its own click
    from typer._click.exceptions import ClickException, NoArgsIsHelpError, UsageError
except ImportError:  # pragma: no cover - an older typer on click
    from click.exceptions import (  # type: ignore[no-redef,import-not-found,assignment,unused-ignore]
        ClickException,
        NoArgsIsHelpError,
        UsageError,
    )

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

EXIT_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130

#: Seconds a PostgreSQL connection may take before the command gives up (``connect_timeout``).
CONNECT_TIMEOUT_S = 5

#: The first 16 bytes of every SQLite 3 database file.
SQLITE_HEADER = b"SQLite format 3\x00"

Access = Literal["read", "write", "create"]


class _State:
    """What the running command has told the error handler (reset by `StudyGroup.main`)."""

    debug: bool = False
    #: the ``--db`` as the user wrote it, and the URLs it was turned into
    db_shown: str | None = None
    db_urls: tuple[str, ...] = ()


STATE = _State()


def make_console(stderr: bool = False) -> Console:
    return Console(stderr=stderr, highlight=False, soft_wrap=True)


def one_line(text: str) -> str:
    """``text`` on one line: lines joined, control characters shown as escapes."""
    parts = [part.strip() for part in str(text).splitlines() if part.strip()]
    joined = " ".join(parts)
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in joined)


def print_error(message: str) -> None:
    """Print ``error: <message>`` as one line on stderr."""
    text = one_line(message)
    for url in STATE.db_urls:  # the database as the user named it, not the URL made of it
        if STATE.db_shown is not None and url and url != STATE.db_shown:
            text = text.replace(url, STATE.db_shown)
    print(f"error: {text or 'failed (no message)'}", file=sys.stderr, flush=True)


def exit_code(error: BaseException) -> int:
    """The exit code of ``error`` (module docstring): 2 for bad input, 1 otherwise."""
    from analysis import errors as analysis_errors

    if isinstance(error, errors.Error | analysis_errors.InvalidOptionError):
        return EXIT_BAD_INPUT if isinstance(error, ValueError) else EXIT_FAILED
    return EXIT_FAILED


def fail(error: Exception | str, code: int | None = None) -> NoReturn:
    """Print one line for ``error`` and exit with its code (module docstring)."""
    if isinstance(error, str):
        print_error(error)
        raise typer.Exit(code=EXIT_FAILED if code is None else code)
    if STATE.debug:
        traceback.print_exception(error)
    message, default = describe(error)
    print_error(message)
    raise typer.Exit(code=default if code is None else code)


def protocol_or_fail(path: Path) -> ProtocolFile:
    """The protocol in ``path``, read and validated once; a bad file exits with code 2."""
    try:
        return load_protocol(path)
    except errors.Error as e:
        fail(e)


# ------------------------------------------------------------------ describing any error


def _shown_db() -> str:
    return STATE.db_shown if STATE.db_shown is not None else "the database"


def _sqlite_error_name(error: BaseException) -> str:
    return str(getattr(error, "sqlite_errorname", "") or "")


def _database_message(error: BaseException) -> tuple[str, int]:
    """One line and an exit code for an error of SQLAlchemy or a database driver."""
    from sqlalchemy import exc

    if isinstance(error, exc.NoSuchModuleError):
        return f"unknown database scheme in --db {_shown_db()}: {error}", EXIT_BAD_INPUT
    if isinstance(error, exc.ArgumentError):
        return f"--db {_shown_db()} is not a database URL: {error}", EXIT_BAD_INPUT
    orig = getattr(error, "orig", None) or error
    text = one_line(str(orig))
    name = _sqlite_error_name(orig)
    db = _shown_db()
    lowered = text.lower()
    if name.startswith("SQLITE_BUSY") or "database is locked" in lowered:
        return (
            f"database {db} is locked by another process (waited for it, then gave up):"
            " another command is writing to it; run this again when it has finished",
            EXIT_FAILED,
        )
    if name.startswith("SQLITE_READONLY") or "readonly database" in lowered:
        return (
            f"database {db} is read-only (or its folder is): this command writes to it; make"
            " both writable, or copy the database to a writable folder",
            EXIT_FAILED,
        )
    if name == "SQLITE_FULL" or "disk is full" in lowered or "no space left" in lowered:
        return f"the disk is full writing {db}: free some space and run this again", EXIT_FAILED
    if name == "SQLITE_NOTADB" or "file is not a database" in lowered:
        return f"{db} is not a SQLite database: {text}", EXIT_BAD_INPUT
    if name.startswith("SQLITE_CORRUPT") or "malformed" in lowered:
        return (
            f"database {db} is damaged ({text}); restore it from a backup (`study verify`"
            " tells what a copy holds)",
            EXIT_FAILED,
        )
    if name.startswith("SQLITE_CANTOPEN") or "unable to open database" in lowered:
        return (
            f"cannot open database {db} ({text}): does its folder exist, and may this user"
            " read and write there?",
            EXIT_FAILED,
        )
    if name.startswith("SQLITE_IOERR") or "disk i/o error" in lowered:
        return f"database {db}: input/output error ({text}); is the disk full or gone?", 1
    if isinstance(error, exc.OperationalError) and _looks_like_connection(lowered):
        return (
            f"cannot connect to the database server of {db} (connect timeout"
            f" {CONNECT_TIMEOUT_S} s): {text}",
            EXIT_FAILED,
        )
    if isinstance(error, exc.InterfaceError | exc.OperationalError) and not name:
        return f"database {db} cannot be used: {text}", EXIT_FAILED
    return f"database {db}: {type(orig).__name__}: {text}", EXIT_FAILED


def _looks_like_connection(text: str) -> bool:
    return any(
        word in text
        for word in (
            "connection",
            "could not connect",
            "timeout expired",
            "could not translate host",
            "name or service not known",
            "server closed",
            "password authentication",
            "does not exist",
        )
    )


def _os_message(error: OSError) -> tuple[str, int]:
    what = error.filename if error.filename is not None else ""
    reason = error.strerror or str(error)
    if error.errno == errno.ENOSPC:
        return f"the disk is full writing {what}: free some space and run this again", 1
    if error.errno in (errno.EACCES, errno.EPERM):
        return f"permission denied: {what} ({reason})", EXIT_FAILED
    if error.errno == errno.EROFS:
        return f"{what} is on a read-only file system", EXIT_FAILED
    if error.errno == errno.ENOENT:
        return f"{what}: no such file or folder", EXIT_FAILED
    return f"{what}: {reason}" if what else reason, EXIT_FAILED


def describe(error: BaseException) -> tuple[str, int]:
    """One line and an exit code for any exception a command may let through."""
    import ngsc
    from analysis import errors as analysis_errors

    if isinstance(error, errors.Error):
        return str(error), exit_code(error)
    if isinstance(error, analysis_errors.Error):
        return str(error), exit_code(error)
    if isinstance(error, ngsc.Error):
        return str(error), EXIT_FAILED
    if isinstance(error, sqlite3.Error) or _is_sqlalchemy_error(error):
        return _database_message(error)
    if isinstance(error, ImportError) and error.name:
        return (
            f"a module this command needs is not installed: {error.name}"
            " (reinstall ngsc-study with its dependencies)",
            EXIT_FAILED,
        )
    if isinstance(error, OSError):
        return _os_message(error)
    if isinstance(error, MemoryError):
        return "out of memory", EXIT_FAILED
    text = one_line(str(error))
    return (
        f"unexpected {type(error).__name__}{': ' + text if text else ''}"
        " (a bug: run it again with `study --debug ...` for the traceback and report it)",
        EXIT_FAILED,
    )


def _is_sqlalchemy_error(error: BaseException) -> bool:
    module = type(error).__module__ or ""
    if module.startswith(("sqlalchemy", "psycopg", "psycopg2", "pg8000")):
        return True
    from sqlalchemy import exc

    return isinstance(error, exc.SQLAlchemyError)


# ------------------------------------------------------------------ the root command


class StudyGroup(TyperGroup):
    """The ``study`` group: one line on stderr and an exit code for every error.

    Usage errors (an unknown option, a bad value) become ``error: ...``
    (exit 2); an exception a command lets through becomes one line with
    `describe` (the traceback too with ``--debug``); Ctrl-C outside a
    command's own handler says ``interrupted`` (exit 130).
    """

    def main(  # type: ignore[override]
        self,
        args: Sequence[str] | None = None,
        prog_name: str | None = None,
        complete_var: str | None = None,
        standalone_mode: bool = True,
        **extra: Any,
    ) -> Any:
        argv = list(sys.argv[1:] if args is None else args)
        STATE.debug = _global_debug(argv) or os.environ.get("STUDY_DEBUG", "") not in ("", "0")
        STATE.db_shown, STATE.db_urls = None, ()
        try:
            rv = super().main(
                args=argv,
                prog_name=prog_name,
                complete_var=complete_var,
                standalone_mode=False,
                **extra,
            )
            code = rv if isinstance(rv, int) else 0
        except NoArgsIsHelpError as e:  # `study` alone: the help, as click prints it
            print(e.format_message())
            code = EXIT_BAD_INPUT
        except UsageError as e:
            where = e.ctx.command_path if e.ctx is not None else (prog_name or "study")
            print_error(f"{e.format_message()} (see `{where} --help`)")
            code = EXIT_BAD_INPUT
        except typer.Abort:
            print_error("aborted")
            code = EXIT_FAILED
        except ClickException as e:
            print_error(e.format_message())
            code = e.exit_code
        except KeyboardInterrupt:
            print("interrupted (Ctrl-C)", file=sys.stderr, flush=True)
            code = EXIT_INTERRUPTED
        except Exception as e:
            if STATE.debug:
                traceback.print_exc()
            message, code = describe(e)
            print_error(message)
        if standalone_mode:
            sys.exit(code)
        return code

    def invoke(self, ctx: Any) -> Any:
        try:
            return super().invoke(ctx)
        except KeyboardInterrupt:
            # a command without its own handler: nothing it does is left half-done in the
            # database (each write is one transaction)
            print("interrupted (Ctrl-C)", file=sys.stderr, flush=True)
            raise typer.Exit(code=EXIT_INTERRUPTED) from None


def command_line(ctx: typer.Context, *, always: Sequence[str] = ()) -> str:
    """The command that was run, quoted for the shell: what resume hints repeat.

    Its positional arguments (a sweep's file), then every option given, typed or
    from the environment (``STUDY_DB``, ``STUDY_DEVICE``), are spelled out, and
    the options named in ``always`` (``participant``, ``db``) even at their
    defaults, so the line works pasted into another shell.
    """
    from enum import Enum

    args = ["study", ctx.info_name or ""]
    for param in ctx.command.params:  # positional arguments first, as given
        value = ctx.params.get(param.name) if param.name is not None else None
        if param.param_type_name == "argument" and value is not None:
            args += [str(v) for v in (value if isinstance(value, list | tuple) else [value])]
    for param in ctx.command.params:
        name = param.name
        if name is None or param.param_type_name != "option" or not param.opts:
            continue
        value = ctx.params.get(name)
        source = ctx.get_parameter_source(name)
        given = source is not None and source.name not in ("DEFAULT", "DEFAULT_MAP")
        if (not given and name not in always) or value is None:
            continue
        if getattr(param, "is_flag", False):
            if value:
                args.append(param.opts[0])
            elif getattr(param, "secondary_opts", None):
                args.append(param.secondary_opts[0])  # --no-analysis
            continue
        for item in value if isinstance(value, list | tuple) else [value]:
            args += [param.opts[0], str(item.value if isinstance(item, Enum) else item)]
    return shlex.join(args)


def _global_debug(argv: Sequence[str]) -> bool:
    """Whether ``--debug`` comes before the command name (it is the root's option)."""
    for arg in argv:
        if arg == "--debug":
            return True
        if not arg.startswith("-"):
            return False
    return False


def forward(command: typer.Typer, args: Sequence[str], prog_name: str) -> None:
    """Run a separately imported typer app (``train-policy``) under the root's error handling."""
    code = command(args=list(args), prog_name=prog_name, standalone_mode=False)
    if isinstance(code, int) and code != 0:
        raise typer.Exit(code=code)


# ------------------------------------------------------------------ the database


def database_url(db: str, access: Access) -> str:
    """The URL a command opens for ``--db``, after checking what it names (`open_db_or_fail`).

    ``access`` is ``read`` (a command that only reads: a file or folder that
    is not writable is read through SQLite's read-only URI), ``write`` (the
    database must exist and be writable) or ``create`` (``init``: the folder
    must exist and be writable). Raises `errors.DatabaseLocationError` (bad
    input), `errors.DatabaseUnavailableError` or `errors.StorageError`.
    """
    text = db.strip()
    if not text:
        raise errors.DatabaseLocationError("--db is empty: give a SQLite file or a database URL")
    if "://" not in text:
        return _sqlite_file_url(Path(text).expanduser(), access, text)
    from sqlalchemy import exc
    from sqlalchemy.engine import make_url

    try:
        url = make_url(text)
    except exc.ArgumentError as e:
        raise errors.DatabaseLocationError(f"--db {text!r} is not a database URL ({e})") from e
    try:
        dialect = url.get_dialect()
    except exc.NoSuchModuleError:
        raise errors.DatabaseLocationError(
            f"unknown database scheme {url.drivername!r} in --db {url.render_as_string()}:"
            " give a SQLite file path, sqlite:///FILE or postgresql+psycopg://USER@HOST/NAME"
        ) from None
    try:
        dialect.import_dbapi()
    except ImportError as e:
        raise errors.DatabaseUnavailableError(
            f"the database driver for {url.drivername!r} is not installed"
            f" ({e.name or e}); for PostgreSQL use postgresql+psycopg://"
            " (psycopg is a dependency of ngsc-study)"
        ) from None
    backend = url.get_backend_name()
    if backend == "sqlite":
        database = url.database or ""
        if database in ("", ":memory:") or database.startswith("file:") or "uri" in url.query:
            return text  # in memory, or a URI the user wrote: as given
        # the file's plain URL (`study.record.database.open_engine` reads its path from it)
        return _sqlite_file_url(Path(database).expanduser(), access, text)
    if backend == "postgresql" and url.get_driver_name() in ("psycopg", "psycopg2"):
        if "connect_timeout" not in url.query:
            url = url.update_query_dict({"connect_timeout": str(CONNECT_TIMEOUT_S)})
        return url.render_as_string(hide_password=False)
    return text


def _sqlite_file_url(path: Path, access: Access, shown: str) -> str:
    if path.is_dir():
        raise errors.DatabaseLocationError(
            f"--db {shown} is a folder, not a database file (e.g. --db {path / 'study.db'})"
        )
    folder = path.parent if str(path.parent) else Path(".")
    if not path.exists():
        if access != "create":
            raise errors.StorageError(
                f"no study database at {path}; create it with `study init --protocol FILE`"
            )
        if not folder.is_dir():
            what = "is a file" if folder.exists() else "does not exist"
            raise errors.DatabaseLocationError(
                f"cannot create {path}: the folder {folder} {what} (create the folder first)"
            )
        if not os.access(folder, os.W_OK | os.X_OK):
            raise errors.DatabaseUnavailableError(
                f"cannot create {path}: the folder {folder} is not writable (or is on a"
                " read-only file system)"
            )
        return f"sqlite:///{path}"
    if not path.is_file():
        raise errors.DatabaseLocationError(
            f"--db {shown} is not a regular file (a device, a FIFO or a socket)"
        )
    header = _read_header(path)
    size = path.stat().st_size
    if size:
        if not header.startswith(SQLITE_HEADER[: len(header)]) or len(header) < 16:
            if header.startswith(SQLITE_HEADER[: len(header)]):
                raise errors.DatabaseUnavailableError(
                    f"database {shown} is truncated ({size} bytes, not even a SQLite header);"
                    " restore it from a backup"
                )
            raise errors.DatabaseLocationError(
                f"{shown} is not a SQLite database (it does not begin with the SQLite header);"
                " give the study's .db file or a database URL"
            )
        expected = _expected_size(header)
        if expected is not None and size < expected:
            raise errors.DatabaseUnavailableError(
                f"database {shown} is truncated: {size} bytes of the {expected} its header"
                " records; restore it from a backup"
            )
    file_ok = os.access(path, os.W_OK)
    folder_ok = os.access(folder, os.W_OK | os.X_OK)
    if access == "read":
        if file_ok and folder_ok:
            return f"sqlite:///{path}"
        return _read_only_url(path, header, folder_ok, shown)
    if not file_ok or not folder_ok:
        what = f"{shown} is" if not file_ok else f"the folder {folder} of {shown} is"
        raise errors.DatabaseUnavailableError(
            f"{what} read-only, and this command writes to the database: make it writable,"
            " or copy the database to a writable folder (read-only commands such as"
            " `study status` and `study export` work as it is)"
        )
    return f"sqlite:///{path}"


def _read_header(path: Path) -> bytes:
    try:
        with path.open("rb") as f:
            return f.read(100)
    except OSError as e:
        raise errors.DatabaseUnavailableError(
            f"cannot read database {path}: {e.strerror or e}"
        ) from None


def _expected_size(header: bytes) -> int | None:
    """The database's size in bytes as its header records it (None when the header does not)."""
    if len(header) < 100:
        return None
    page_size = int.from_bytes(header[16:18], "big")
    page_size = 65536 if page_size == 1 else page_size
    pages = int.from_bytes(header[28:32], "big")
    # the in-header size is valid only when the version-valid-for number matches the change counter
    if header[24:28] != header[92:96] or pages == 0 or page_size < 512:
        return None
    return page_size * pages


def _read_only_url(path: Path, header: bytes, folder_ok: bool, shown: str) -> str:
    """A read-only SQLite URI for ``path`` (its file or folder is not writable)."""
    wal_mode = len(header) >= 20 and header[18] == 2 and header[19] == 2
    params = {"mode": "ro"}
    if wal_mode and not folder_ok:
        wal = path.with_name(path.name + "-wal")
        shm = path.with_name(path.name + "-shm")
        wal_data = wal.exists() and wal.stat().st_size > 0
        if not shm.exists():
            if wal_data:
                raise errors.DatabaseUnavailableError(
                    f"database {shown} has unsaved changes in {wal.name}, which a read-only"
                    f" folder cannot open: copy {path.name} with {wal.name} to a writable folder"
                )
            # a WAL database needs its -shm file, which a read-only folder cannot hold
            params = {"immutable": "1"}
    quoted = urllib.parse.quote(urllib.parse.quote(str(path.resolve())))
    query = "&".join(f"{k}={v}" for k, v in params.items())
    return f"sqlite+pysqlite:///file:{quoted}?{query}&uri=true"


def _display(db: str) -> str:
    """``db`` as messages show it: a URL without its password."""
    if "://" not in db:
        return db
    try:
        from sqlalchemy.engine import make_url

        return make_url(db).render_as_string(hide_password=True)
    except Exception:  # not a URL SQLAlchemy can parse: database_url says so
        return db


def open_db_or_fail(db: str, access: Access = "read") -> str:
    """The URL to open for ``--db`` (`database_url`), or one line and the exit code.

    Also tells the error handler which database the command uses, so a later
    database error names it as the user wrote it.
    """
    STATE.db_shown = _display(db)
    try:
        url = database_url(db, access)
    except errors.Error as e:
        fail(e)
    shown = {url}
    try:
        from sqlalchemy.engine import make_url

        shown.add(make_url(url).render_as_string(hide_password=True))
    except Exception:  # only for display
        pass
    STATE.db_urls = tuple(sorted(shown, key=len, reverse=True))
    return url


# ------------------------------------------------------------------ output files and folders


def output_file_or_fail(path: Path, option: str) -> Path:
    """Check that ``path`` (a file an option names) can be written, or exit with one line."""
    try:
        check_output_file(path, option)
    except errors.Error as e:
        fail(e)
    return path


def check_output_file(path: Path, option: str) -> None:
    if path.is_dir():
        raise errors.OutputPathError(f"{option} {path} is a folder; give a file name")
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        what = "is a file" if folder.exists() else "does not exist"
        raise errors.OutputPathError(f"{option} {path}: the folder {folder} {what}")
    if path.exists() and not os.access(path, os.W_OK):
        raise errors.OutputWriteError(f"{option} {path} is not writable")
    if not path.exists() and not os.access(folder, os.W_OK | os.X_OK):
        raise errors.OutputWriteError(
            f"{option} {path}: the folder {folder} is not writable (or is on a read-only"
            " file system)"
        )


def output_dir_or_fail(path: Path, option: str) -> Path:
    """Create the folder ``path`` (and its parents) if needed and check it is writable."""
    try:
        check_output_dir(path, option)
    except errors.Error as e:
        fail(e)
    return path


def check_output_dir(path: Path, option: str) -> None:
    if path.exists() and not path.is_dir():
        raise errors.OutputPathError(f"{option} {path} is a file; give a folder")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise errors.OutputPathError(f"{option} {path}: {parent} is a file")
            break
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise errors.OutputWriteError(
            f"{option} {path}: cannot create the folder ({e.strerror or e})"
        ) from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise errors.OutputWriteError(
            f"{option} {path} is not writable (or is on a read-only file system)"
        )


@contextmanager
def writing(path: Path, option: str) -> Iterator[None]:
    """Turn an OSError while writing ``path`` into `errors.OutputWriteError` (one line)."""
    try:
        yield
    except OSError as e:
        if e.errno == errno.ENOSPC:
            raise errors.OutputWriteError(
                f"the disk is full writing {option} {path}: free some space and run this again"
            ) from None
        raise errors.OutputWriteError(f"cannot write {option} {path}: {e.strerror or e}") from None


def population_or_fail(path: Path) -> dict[str, Any]:
    """The trait tables of a population file (``--population``), or one line and exit 2.

    The file holds ``[simulation.population]`` and nothing else; its values
    are validated with the rest of the protocol they go into.
    """
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8").removeprefix("\ufeff"))
    except FileNotFoundError:
        fail(errors.ProtocolError(f"{path}: no such population file"))
    except (OSError, UnicodeDecodeError) as e:
        fail(errors.ProtocolError(f"{path}: cannot be read: {e}"))
    except tomllib.TOMLDecodeError as e:
        fail(errors.ProtocolError(" ".join(f"{path}: TOML syntax: {e}".split())))
    simulation = data.get("simulation")
    table = simulation.get("population") if isinstance(simulation, dict) else None
    others = sorted(set(data) - {"simulation"}) + sorted(
        f"simulation.{k}" for k in (simulation or {}) if k != "population"
    )
    if not isinstance(table, dict) or not table or others:
        fail(
            errors.ProtocolError(
                f"{path}: a population file holds one table, [simulation.population], with a"
                " table per trait" + (f"; it also holds {', '.join(others)}" if others else "")
            )
        )
    return table
