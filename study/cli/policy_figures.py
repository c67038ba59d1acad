"""``study policy-figures``: the policy's vector field beside the LWR field, and F^-1 ellipses.

The paper's Figs. 4 and 6 for one environment of the protocol (by name) and
one phase, as one PNG per (environment, phase). The analysis report reuses
`ngsc.figures.write_policy_figure`. Register it in the main CLI with
``app.command("policy-figures")(policy_figures.policy_figures)``.

Example::

    study policy-figures --env E1 --env E2 --phase pick --phase place --out figures/
"""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer

import ngsc
from ngsc import figures, network
from study.cli.common import EXIT_BAD_INPUT, fail

app = typer.Typer(add_completion=False, rich_markup_mode=None, pretty_exceptions_enable=False)


class Phase(StrEnum):
    """``--phase``: the task's two phases."""

    pick = "pick"
    place = "place"


@app.command()
def policy_figures(
    out: Annotated[Path, typer.Option("--out", help="Folder for the PNG files.", file_okay=False)],
    env: Annotated[
        list[str] | None,
        typer.Option(
            "--env",
            help="Study environment (repeat): "
            + ", ".join(sorted(ngsc.STUDY_ENVIRONMENTS))
            + " (default: all).",
        ),
    ] = None,
    phase: Annotated[
        list[Phase] | None, typer.Option("--phase", help="pick or place (repeat).")
    ] = None,
    weights: Annotated[
        Path | None,
        typer.Option(
            "--weights", help="Policy weights file (default: the shipped weights).", dir_okay=False
        ),
    ] = None,
    grid_points: Annotated[int, typer.Option("--grid", min=2, help="Arrows per side.")] = 15,
) -> None:
    """Write <out>/policy_<env>_<phase>.png for each environment and phase.

    The network's field beside the LWR field, and the F^-1 ellipses (Figs. 4, 6).

    Example: study policy-figures --env E1 --phase pick --out figures/
    """
    names = env or sorted(ngsc.STUDY_ENVIRONMENTS)
    phases = [p.value for p in phase] if phase else ["pick", "place"]
    unknown = [n for n in names if n not in ngsc.STUDY_ENVIRONMENTS]
    if unknown:
        fail(
            f"unknown environment {', '.join(unknown)}; choose from"
            f" {', '.join(sorted(ngsc.STUDY_ENVIRONMENTS))}",
            EXIT_BAD_INPUT,
        )
    try:
        policy = network.load_policy(weights) if weights else network.load_default_policy()
        out.mkdir(parents=True, exist_ok=True)
        for name in names:
            for ph in phases:
                fields = figures.policy_fields(
                    ngsc.STUDY_ENVIRONMENTS[name], ph, policy, grid_points=grid_points
                )
                path = figures.write_policy_figure(out / f"policy_{name}_{ph}.png", fields)
                typer.echo(str(path))
    except (ngsc.Error, OSError) as e:
        fail(f"policy-figures failed: {e}")
