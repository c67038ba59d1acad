"""The ``study`` command: one Typer app per group of commands, composed here.

- `plan`: ``schedule``, ``init``;
- `session`: ``run``, ``status``;
- `data`: ``export``, ``analyze``;
- `simulate`: ``dry-run``;
- `sweep_cmd`: ``sweep``, ``sweep-report`` (simulated cohorts over a grid, on Dask);
- `power_cmd`: ``power`` (power curves and the preregistration's sample size);
- `calibrate_cmd`: ``calibrate`` (simulated participants fitted to a pilot or a Table I);
- `replay_cmd`: ``replay`` (a stored trial as a video from the participant's camera);
- `methods_cmd`: ``methods`` (the control methods installed, built-in and plugins);
- `serve_cmd`: ``serve`` (the questionnaire pages and the live dashboard, `study.web`);
- `devices_cmd`: ``devices``;
- `station`: ``check-station``;
- `policy`: ``train-policy``, ``policy-figures`` (`train_policy`, `policy_figures`);
- `common`: the shared options, output and exit codes.

Each command parses its options, reads and validates the protocol once,
calls one library function, and exits with a clear code. May import
everything of `ngsc`, `study` and `analysis`; nothing imports it.

Every error is one line on stderr, ``error: ...`` (``study --debug COMMAND``
adds the traceback); ``study --version`` prints the version. Exit codes
(`study.cli.common`): 0 done; 1 refused or failed (database state, protocol
changed, runner missing, trial aborted, an output that cannot be written);
2 bad input (usage, an invalid protocol file, a participant count that
cannot balance, participant ID, a --db that cannot be a database); 130
interrupted with Ctrl-C (nothing is left running; the command says how to
resume).

Example::

    study schedule --protocol protocols/ngsc_2020.toml --csv schedule.csv
    study init --protocol protocols/ngsc_2020.toml --db study.db
    study run --participant P01 --db study.db
    study status --db study.db
    study export --db study.db --out export/
"""

from typing import Annotated

import typer

from study.cli import data, devices_cmd, plan, policy, session, simulate, station
from study.cli.common import STATE, StudyGroup

app = typer.Typer(
    name="study",
    cls=StudyGroup,
    help=(
        "Run, store and export the Natural Gradient Shared Control user study.\n\n"
        "Example: study init --protocol protocols/ngsc_2020.toml && study run --participant P01"
    ),
    no_args_is_help=True,
    add_completion=False,
    rich_markup_mode=None,
    pretty_exceptions_enable=False,
)


def _print_version(value: bool) -> None:
    if value:
        from study import __version__

        typer.echo(f"study (ngsc-study) {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: Annotated[
        bool,
        typer.Option(
            "--version", is_eager=True, callback=_print_version, help="Print the version and exit."
        ),
    ] = False,
    debug: Annotated[
        bool,
        typer.Option(
            "--debug",
            help="Print the traceback of an error after its one line (env STUDY_DEBUG=1).",
        ),
    ] = False,
) -> None:
    """Run, store and export the Natural Gradient Shared Control user study."""
    STATE.debug = STATE.debug or debug


for group in (plan.app, session.app, data.app, simulate.app, devices_cmd.app, policy.app):
    app.add_typer(group)
app.add_typer(station.app)
app.add_typer(__import__("study.cli.storage_cmd", fromlist=["app"]).app)  # verify, recover-unsaved
app.add_typer(__import__("study.cli.sweep_cmd", fromlist=["app"]).app)  # sweep, sweep-report
app.add_typer(__import__("study.cli.power_cmd", fromlist=["app"]).app)  # power
app.add_typer(__import__("study.cli.calibrate_cmd", fromlist=["app"]).app)  # calibrate
app.add_typer(__import__("study.cli.replay_cmd", fromlist=["app"]).app)  # replay
app.add_typer(__import__("study.cli.methods_cmd", fromlist=["app"]).app)  # methods
app.add_typer(__import__("study.cli.serve_cmd", fromlist=["app"]).app)  # serve
