"""``lidarseg profile``: parameters, compute and where the time goes for one preset."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from lidarseg_cli.cli.options import BackendOption, DeviceOption, JsonOption, PresetOption, SetOption
from lidarseg_cli.cli.output import emit_json, stdout
from lidarseg_cli.config.presets import resolve
from lidarseg_cli.errors import UsageError

SCHEMA = "lidarseg.profile/1"


def profile(
    preset: PresetOption,
    overrides: SetOption = None,
    scan: Annotated[
        Path | None, typer.Option("--scan", help="Scan to profile on (.bin); default: a synthetic scan.")
    ] = None,
    backend: BackendOption = None,
    device: DeviceOption = "auto",
    as_json: JsonOption = False,
) -> None:
    """Report the trainable parameters of a preset's model (per-layer time and memory land later)."""
    resolved = resolve(preset, overrides or [])
    if scan is not None:
        raise UsageError("--scan (per-layer timing) is not built yet", hint="drop --scan to get the parameter count")
    config = resolved.config

    from lidarseg_cli.engine.build import build_model, label_space
    from lidarseg_cli.models import count_parameters

    labels = label_space(config.dataset)
    model = build_model(config, labels.num_classes, None)
    parameters = count_parameters(model)
    payload = {
        "preset": resolved.preset,
        "family": config.model.family,
        "variant": config.model.variant,
        "num_classes": labels.num_classes,
        "dataset": config.dataset.name,
        "parameters": parameters,
    }
    if as_json:
        emit_json(SCHEMA, payload)
        return
    stdout().print(
        f"{config.model.family}/{config.model.variant} ({labels.num_classes} classes, {config.dataset.name}): "
        f"{parameters:,} trainable parameters ({parameters / 1e6:.2f} M)",
        highlight=False,
    )
