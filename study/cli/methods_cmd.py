"""``study methods``: the control methods this environment has, and the plugins that failed.

Each method is an entry point of the group ``ngsc.controllers``
(`ngsc.registry`): the built-in DC, NG, LB and OA, and any installed
plugin's. A plugin that failed to load is listed with its one-line reason
(and makes the command exit 1, so a script can check a station's set-up).
"""

from __future__ import annotations

import typer

import ngsc

app = typer.Typer()


@app.command("methods")
def methods() -> None:
    """List the control methods a protocol may name, their parameter tables and origins.

    A method comes from an installed distribution's entry point in the group
    ngsc.controllers (the built-in four from ngsc-study itself). A protocol
    lists methods in design.methods and sets a plugin's parameters under
    [controllers.<table>]. Exits 1 if a plugin failed to load.

    Example: study methods
    """
    registry = ngsc.method_registry()
    for name in registry.names:
        loaded = registry.plugins[name]
        plugin = loaded.plugin
        tables = ([loaded.table] if loaded.table else []) + list(plugin.tables)
        where = ", ".join(f"[controllers.{t}]" for t in tables) if tables else "none"
        typer.echo(f"{name:<8} {plugin.description}")
        typer.echo(f"{'':<8} parameters: {where}; from {loaded.origin}")
    for broken in registry.broken.values():
        typer.echo(f"error: {broken.message()}", err=True)
    if registry.broken:
        raise typer.Exit(1)
