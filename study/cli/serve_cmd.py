"""``study serve``: the participants' questionnaire pages and the experimenter's live dashboard.

A local web server (`study.web.app.create_app`, run by uvicorn) on the study
database: each station's browser shows ``/station/NAME`` (NAME as given to
``study run --station``; the questionnaire due for the participant there,
or "Please wait"), the experimenter's shows ``/dashboard``. Sessions started
with ``study run --answers browser`` wait for the answers given there.

It listens on 127.0.0.1 unless told otherwise; any other address needs a
token (``--token`` or env ``STUDY_SERVE_TOKEN``, 16 characters or more),
which every browser then gives once in the address the command prints
(`study.web.security`).

Exit codes: 0 stopped with Ctrl-C; 2 bad input (a public --host without a
token, a short token, a bad --port, a --db that cannot be a database); 1
the database cannot be used, or the address is taken.

Example::

    study serve --db study.db
    STUDY_SERVE_TOKEN=$(python -c "import secrets; print(secrets.token_urlsafe(24))") \\
        study serve --db postgresql+psycopg://lab@dbhost/study --host 0.0.0.0
"""

from __future__ import annotations

import socket
from typing import Annotated

import typer

from study import errors
from study.cli.common import EXIT_FAILED, DbOption, fail, open_db_or_fail
from study.record.database import DEFAULT_DB

app = typer.Typer()


def _listen(host: str, port: int) -> socket.socket:
    """A socket listening on ``host``:``port``, or `ServeError`/`OSError` saying why not."""
    try:
        family, kind, proto, _, address = socket.getaddrinfo(
            host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE
        )[0]
    except socket.gaierror as e:
        raise errors.ServeError(
            f"--host {host}: not an address of this machine ({e.strerror})"
        ) from None
    sock = socket.socket(family, kind, proto)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(address)
        sock.listen(128)
    except OSError:
        sock.close()
        raise
    return sock


@app.command("serve")
def serve(
    db: DbOption = DEFAULT_DB,
    host: Annotated[
        str,
        typer.Option(
            "--host",
            help="Address to listen on; anything but a loopback address needs --token.",
        ),
    ] = "127.0.0.1",
    port: Annotated[int, typer.Option("--port", help="Port to listen on.")] = 8765,
    token: Annotated[
        str | None,
        typer.Option(
            "--token",
            envvar="STUDY_SERVE_TOKEN",
            help="Access token every browser must give once (?token=...); 16+ characters"
            " (env STUDY_SERVE_TOKEN).",
            show_default=False,
        ),
    ] = None,
) -> None:
    """Serve the participants' questionnaire pages and the live dashboard.

    Each station's browser opens /station/NAME (NAME as in study run --station)
    and shows the questionnaire due for the participant there, by the mode's
    label only; the experimenter's browser opens /dashboard: every
    participant's progress, every station's state and loop rate, aborted
    attempts, warnings. Listens on 127.0.0.1 by default; another address needs
    a token. Stop with Ctrl-C.

    Example: study serve --db study.db --port 8765
    """
    token = token or None  # an empty STUDY_SERVE_TOKEN is no token
    try:  # the web extra's packages, imported here: the other commands run without them
        import uvicorn

        from study.web.app import create_app, freeze_setup_objects
        from study.web.security import check_bind
    except ImportError as e:
        fail(
            f"study serve needs {e.name or 'the web packages'}, which is not installed:"
            ' pip install "ngsc-study[web]"'
        )
    try:
        check_bind(host, port, token)
    except errors.ServeError as e:
        fail(e)
    url = open_db_or_fail(db, "write")  # the pages store the answers
    try:
        web = create_app(url, token=token)
    except errors.Error as e:
        fail(e)
    try:
        sock = _listen(host, port)
    except errors.ServeError as e:
        fail(e)
    except OSError as e:
        fail(f"cannot listen on {host}:{port}: {e.strerror or e}", code=EXIT_FAILED)
    shown = f"[{host}]" if ":" in host else host
    base = f"http://{shown}:{sock.getsockname()[1]}"
    suffix = f"?token={token}" if token else ""
    typer.echo(f"dashboard:         {base}/dashboard{suffix}")
    typer.echo(f"participant pages: {base}/station/NAME{suffix} (NAME as in study run --station)")
    typer.echo("stop with Ctrl-C")
    server = uvicorn.Server(
        uvicorn.Config(web, log_level="warning", access_log=False, lifespan="on")
    )
    freeze_setup_objects()
    try:
        server.run(sockets=[sock])
    except KeyboardInterrupt:
        # uvicorn shuts down on Ctrl-C, then raises it again: the server's normal end here
        pass
    finally:
        sock.close()
    typer.echo("stopped")
