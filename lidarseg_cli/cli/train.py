"""``lidarseg train``: train a model from a preset."""

from __future__ import annotations

import json
import shlex
from pathlib import Path
from typing import Annotated

import typer

from lidarseg_cli.cli.options import BackendOption, DeviceOption, JsonOption, PresetOption, SetOption
from lidarseg_cli.cli.output import emit_json, stderr
from lidarseg_cli.config.presets import resolve
from lidarseg_cli.errors import DataError, ExitCode

SCHEMA = "lidarseg.train/1"


def resume_command(
    preset: str,
    overrides: list[str],
    work_dir: Path,
    *,
    amp: bool | None,
    backend: str | None,
    device: str,
    seed: int | None,
) -> str:
    """The command line that continues this run."""
    args = ["lidarseg", "train", "--preset", preset]
    for text in overrides:
        args += ["--set", text]
    if amp is not None:
        args.append("--amp" if amp else "--no-amp")
    if backend:
        args += ["--backend", backend]
    if device != "auto":
        args += ["--device", device]
    if seed is not None:
        args += ["--seed", str(seed)]
    args += ["--work-dir", str(work_dir), "--resume"]
    return shlex.join(args)


def train(
    preset: PresetOption,
    overrides: SetOption = None,
    amp: Annotated[
        bool | None, typer.Option("--amp/--no-amp", help="Mixed precision (bfloat16 on CPU, float16 on CUDA).")
    ] = None,
    backend: BackendOption = None,
    device: DeviceOption = "auto",
    work_dir: Annotated[
        Path | None, typer.Option("--work-dir", "-w", help="Where checkpoints and logs go (default: work_dirs/PRESET).")
    ] = None,
    seed: Annotated[int | None, typer.Option("--seed", help="Random seed (default: the preset's train.seed).")] = None,
    resume: Annotated[
        bool, typer.Option("--resume", help="Continue the run in --work-dir from its last checkpoint.")
    ] = False,
    as_json: JsonOption = False,
) -> None:
    """Train the model of a preset on its data set, validating periodically and keeping last/best checkpoints.

    Writes WORK_DIR/config.json, metrics.jsonl, last.pt and best.pt (by validation mIoU).

    Ctrl-C (or SIGTERM) finishes the step, saves last.pt, prints the command that resumes the run, exits 130.
    """
    overrides = list(overrides or [])
    extra = list(overrides)
    if amp is not None:
        extra.append(f"train.amp={'true' if amp else 'false'}")
    if seed is not None:
        extra.append(f"train.seed={seed}")
    if backend is not None:
        extra.append(f"backend.name={json.dumps(backend)}")
    resolved = resolve(preset, extra)
    config = resolved.config
    work = work_dir if work_dir is not None else Path("work_dirs") / resolved.preset
    if resume and not (work / "last.pt").is_file():
        raise DataError(
            f"--resume: no checkpoint {work / 'last.pt'} to continue from",
            hint="pass the --work-dir of the run to resume, or drop --resume to start afresh",
        )

    from lidarseg_cli.engine.build import build_parts
    from lidarseg_cli.engine.device import load_backend, resolve_device
    from lidarseg_cli.engine.trainer import Trainer, TrainingInterrupted

    dev = resolve_device(device)
    sparse = load_backend(config.backend.name, dev, amp=config.train.amp)
    parts = build_parts(config, sparse)
    console = stderr()
    trainer = Trainer(
        config,
        parts,
        work,
        device=dev,
        backend_name=config.backend.name,
        preset=preset,
        resume=resume,
        console=console,
    )
    console.print(
        f"training {config.model.family}/{config.model.variant} on {config.dataset.name} "
        f"({len(parts.train_set)} scans, {trainer.total_steps} steps) on {dev}, backend {config.backend.name}"  # type: ignore[arg-type]
        + (", resuming" if resume else ""),
        highlight=False,
    )
    try:
        summary = trainer.run()
    except TrainingInterrupted as exc:
        command = resume_command(preset, overrides, work, amp=amp, backend=backend, device=device, seed=seed)
        console.print(f"interrupted at step {exc.step}; checkpoint saved to {exc.checkpoint}", highlight=False)
        console.print(f"resume with: {command}", highlight=False, soft_wrap=True)
        raise typer.Exit(int(ExitCode.INTERRUPTED)) from None
    if as_json:
        emit_json(SCHEMA, summary)
    else:
        best = summary["best_miou"]
        console.print(
            f"done: {summary['steps']} steps in {summary['seconds']:.1f}s, final loss {summary['final_loss']:.4f}"
            + (f", best mIoU {best * 100:.2f} at step {summary['best_step']}" if best is not None else "")
            + f"; checkpoints in {work}",
            highlight=False,
        )
