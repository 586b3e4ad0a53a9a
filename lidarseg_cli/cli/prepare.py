"""``lidarseg prepare``: read a data set once and cache it in HDF5 (or generate the synthetic one)."""

from __future__ import annotations

import typer

from lidarseg_cli.errors import NotBuiltError

app = typer.Typer(help="Prepare a data set: generate (synthetic) or read and cache it in HDF5.", no_args_is_help=True)


@app.command("synthetic")
def synthetic() -> None:
    """Generate the synthetic street-scene data set and cache it."""
    raise NotBuiltError("`lidarseg prepare synthetic` is not built yet")
