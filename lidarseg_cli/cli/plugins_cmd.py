"""``lidarseg plugins``: what is installed in each extension point, and whether it loads."""

from __future__ import annotations

from typing import Annotated

import typer
from rich.table import Table

from lidarseg_cli.cli.commands import builtin_commands
from lidarseg_cli.cli.output import emit_json, stdout
from lidarseg_cli.errors import PluginError
from lidarseg_cli.plugins import GROUPS, PluginRegistry, iter_groups, strict_mode

app = typer.Typer(
    help="List the installed plugins (models, backends, augmentations, datasets, presets, commands).",
    no_args_is_help=True,
)

STATUS_STYLE = {"ok": "green", "installed": "cyan", "failed": "red", "incompatible": "red", "shadowed": "yellow"}


@app.command("list")
def list_plugins(
    ctx: typer.Context,
    group: Annotated[
        str | None,
        typer.Option("--group", "-g", help=f"Only this group: {', '.join(GROUPS)} (or the full group name)."),
    ] = None,
    check: Annotated[
        bool,
        typer.Option("--check", help="Import every plugin to verify it loads (slower; imports torch)."),
    ] = False,
    as_json: Annotated[
        bool, typer.Option("--json", help="Print one JSON document (schema lidarseg.plugins/1).")
    ] = False,
) -> None:
    """List plugins with name, group, distribution, version and status.

    Without --check only entry-point metadata is read (status 'installed'); with --check each plugin
    is imported and reported 'ok', 'failed' or 'incompatible' with its error. A name claimed by two
    distributions shows the loser as 'shadowed', and so does a plugin command named like a built-in one.
    """
    registry = PluginRegistry(strict=False, warn=False, builtin_commands=builtin_commands(ctx))
    records = []
    for name in iter_groups(group):
        records.extend(registry.check(name) if check else registry.records(name))
    problems = [r for r in records if r.status in ("failed", "incompatible", "shadowed")]
    if as_json:
        emit_json("lidarseg.plugins/1", {"checked": check, "plugins": [r.as_dict() for r in records]})
    else:
        table = Table(title="lidarseg plugins")
        for col in ("group", "name", "distribution", "version", "status", "error"):
            table.add_column(col, overflow="fold")
        for r in records:
            style = STATUS_STYLE.get(r.status, "")
            table.add_row(r.group, r.name, r.distribution, r.version, f"[{style}]{r.status}[/]", r.error or "")
        stdout().print(table)
    if problems and strict_mode():
        first = problems[0]
        raise PluginError(
            f"{len(problems)} plugin problem(s), first: {first.name!r} ({first.group}, {first.distribution}) "
            f"is {first.status}: {first.error}",
            hint="unset LIDARSEG_STRICT_PLUGINS to continue without it",
        )
