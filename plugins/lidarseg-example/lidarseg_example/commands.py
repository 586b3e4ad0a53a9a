"""``lidarseg example-info``: a subcommand plugin that describes what this example plugin provides.

Registered in the ``lidarseg.commands`` entry-point group; lidarseg lists it in ``lidarseg --help``
from metadata alone and imports this module only when the command is run (so importing torch here,
through the model, costs nothing at lidarseg's start-up).
"""

from __future__ import annotations

import json
from dataclasses import fields
from importlib import resources
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from lidarseg_cli.cli.commands import CommandApp

app = CommandApp(
    api_version=1,  # the lidarseg command API this app is written for
    help="Describe the lidarseg-example plugin: its model variants, augmentation and presets.",
    add_completion=False,
)


def describe(num_classes: int) -> dict[str, Any]:
    """The example's components: parameter count of each model variant, augmentation defaults, presets."""
    from lidarseg_example.augmentations import Jitter
    from lidarseg_example.models import family

    variants = {}
    for name in family.variant_names():
        model = family.create(name, num_classes=num_classes)
        variants[name] = sum(p.numel() for p in model.parameters())
    jitter = Jitter()
    jitter_defaults = {f.name: getattr(jitter, f.name) for f in fields(jitter) if f.name != "api_version"}
    presets = sorted(
        entry.name.removesuffix(".toml")
        for entry in resources.files("lidarseg_example.presets").iterdir()
        if entry.name.endswith(".toml")
    )
    return {
        "model": {"name": family.name, "default_variant": family.default_variant, "parameters": variants},
        "augmentation": {"name": "jitter", "defaults": jitter_defaults},
        "presets": presets,
    }


@app.command()
def info(
    classes: Annotated[int, typer.Option("--classes", min=1, help="Number of classes the models are built for.")] = 19,
    as_json: Annotated[
        bool, typer.Option("--json", help="Print one JSON document (schema lidarseg-example.info/1).")
    ] = False,
) -> None:
    """Describe the lidarseg-example plugin: parameters of each pointmlp variant, jitter defaults, presets."""
    found = describe(classes)
    if as_json:
        typer.echo(json.dumps({"schema": "lidarseg-example.info/1", "classes": classes, **found}, indent=2))
        return
    table = Table(title=f"lidarseg-example ({classes} classes)")
    for column in ("group", "name", "details"):
        table.add_column(column)
    model = found["model"]
    for variant, count in model["parameters"].items():
        default = " (default)" if variant == model["default_variant"] else ""
        table.add_row("lidarseg.models", f"{model['name']}-{variant}", f"{count:,} parameters{default}")
    defaults = ", ".join(f"{k}={v}" for k, v in found["augmentation"]["defaults"].items())
    table.add_row("lidarseg.augmentations", found["augmentation"]["name"], defaults)
    for preset in found["presets"]:
        table.add_row("lidarseg.presets", preset, "usable as --preset " + preset)
    Console().print(table)
