"""``study train-policy`` and ``study policy-figures``: the learned policy, trained and drawn.

Both need torch and matplotlib, which take a few seconds to import; every
other command would pay for them if their options were declared here.
These entries hand their arguments (--help included) to the commands' own
typer apps (`study.cli.train_policy`, `study.cli.policy_figures`),
imported only when called.
"""

from __future__ import annotations

import typer

from study.cli.common import forward

app = typer.Typer()

_FORWARD = {"allow_extra_args": True, "ignore_unknown_options": True}


@app.command("train-policy", context_settings=_FORWARD, add_help_option=False)
def train_policy(ctx: typer.Context) -> None:
    """Generate demonstrations, learn V(s) by MaxEnt IOC, train the policy network.

    Example: study train-policy --seed 0 --workers 2 --out ngsc/weights/policy.pt
    """
    from study.cli.train_policy import app as command

    forward(command, ctx.args, "study train-policy")


@app.command("policy-figures", context_settings=_FORWARD, add_help_option=False)
def policy_figures(ctx: typer.Context) -> None:
    """The policy's vector field beside the LWR field, and F^-1 ellipses, as PNG.

    Example: study policy-figures --env E1 --phase pick --out figures/
    """
    from study.cli.policy_figures import app as command

    forward(command, ctx.args, "study policy-figures")
