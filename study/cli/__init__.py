"""The ``study`` command: one Typer app per group of commands, composed here.

- `plan`: ``schedule``, ``init``;
- `session`: ``run``, ``status``;
- `data`: ``export``, ``analyze``;
- `simulate`: ``dry-run``;
- `devices_cmd`: ``devices``;
- `station`: ``check-station``;
- `policy`: ``train-policy``, ``policy-figures`` (`train_policy`, `policy_figures`);
- `common`: the shared options, output and exit codes.

Each command parses its options, reads and validates the protocol once,
calls one library function, and exits with a clear code. May import
everything of `ngsc`, `study` and `analysis`; nothing imports it.

Exit codes: 0 done; 1 refused or failed (database state, protocol changed,
runner missing, trial aborted); 2 bad input (invalid protocol file, a
participant count that cannot balance, participant ID, usage); 130
interrupted with Ctrl-C (the trial is stored as aborted and runs again on
resume).

Example::

    study schedule --protocol protocols/ngsc_2020.toml --csv schedule.csv
    study init --protocol protocols/ngsc_2020.toml --db study.db
    study run --participant P01 --db study.db
    study status --db study.db
    study export --db study.db --out export/
"""

import typer

from study.cli import data, devices_cmd, plan, policy, session, simulate, station

app = typer.Typer(
    name="study",
    help=(
        "Run, store and export the Natural Gradient Shared Control user study.\n\n"
        "Example: study init --protocol protocols/ngsc_2020.toml && study run --participant P01"
    ),
    no_args_is_help=True,
    add_completion=False,
    rich_markup_mode=None,
)

for group in (plan.app, session.app, data.app, simulate.app, devices_cmd.app, policy.app):
    app.add_typer(group)
app.add_typer(station.app)
