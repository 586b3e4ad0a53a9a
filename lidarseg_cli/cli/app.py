"""The ``lidarseg`` executable: the root command, error handling and exit codes."""

from __future__ import annotations

import sys
import traceback
from dataclasses import dataclass, field
from typing import Annotated

import typer

from lidarseg_cli import __version__
from lidarseg_cli.cli import augment, bench, evaluate, export, infer, plugins_cmd, prepare, presets_cmd, profile, train
from lidarseg_cli.cli.commands import RootGroup
from lidarseg_cli.engine import allocator
from lidarseg_cli.errors import ExitCode, LidarsegError

EXIT_CODES_HELP = (
    "Exit codes: 0 ok · 2 usage error or capability not built yet · 3 invalid preset/config · "
    "4 data missing or malformed · 5 backend/device unavailable · 6 plugin failure (a broken plugin that was "
    "asked for, or any plugin failure with LIDARSEG_STRICT_PLUGINS=1) · 7 another rank of a distributed run "
    "failed or timed out · 130 interrupted."
)


@dataclass
class State:
    """Per-invocation settings of the root command."""

    debug: bool = False
    argv: list[str] = field(default_factory=list)
    """The command line (``train --nproc`` starts its ranks with it)."""


app = typer.Typer(
    cls=RootGroup,  # the built-ins below, then the `lidarseg.commands` plugins (lazily)
    name="lidarseg",
    help="Train, evaluate, benchmark and run LiDAR semantic-segmentation models.",
    epilog=EXIT_CODES_HELP,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"lidarseg {__version__}")
        raise typer.Exit()


@app.callback()
def root(
    ctx: typer.Context,
    debug: Annotated[bool, typer.Option("--debug", help="Show full tracebacks for errors.")] = False,
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version and exit.")
    ] = False,
) -> None:
    """Train, evaluate, benchmark and run LiDAR semantic-segmentation models."""
    if isinstance(ctx.obj, State):
        ctx.obj.debug = debug


app.add_typer(prepare.app, name="prepare")
app.command("train", epilog=EXIT_CODES_HELP)(train.train)
app.command("eval", epilog=EXIT_CODES_HELP)(evaluate.evaluate)
app.command("bench-backend", epilog=EXIT_CODES_HELP)(bench.bench_backend)
app.command("profile", epilog=EXIT_CODES_HELP)(profile.profile)
app.command("infer", epilog=EXIT_CODES_HELP)(infer.infer)
app.command("export", epilog=EXIT_CODES_HELP)(export.export)
app.add_typer(augment.app, name="augment")
app.add_typer(plugins_cmd.app, name="plugins")
app.add_typer(presets_cmd.app, name="presets")


def _fail(message: str) -> None:
    sys.stderr.write(f"lidarseg: error: {message}\n")
    sys.stderr.flush()


def main(argv: list[str] | None = None) -> int:
    """Run the CLI and turn every failure into its documented exit code (never a stray traceback)."""
    args = sys.argv[1:] if argv is None else argv
    state = State(debug="--debug" in args, argv=list(args))
    try:
        result = app(args=args, prog_name="lidarseg", standalone_mode=False, obj=state)
    except LidarsegError as exc:
        if state.debug:
            traceback.print_exc()
        _fail(exc.one_line())
        return int(exc.exit_code)
    except typer.Exit as exc:
        return int(exc.exit_code)
    except (KeyboardInterrupt, typer.Abort):
        _fail("interrupted")
        return ExitCode.INTERRUPTED
    except typer.TyperException as exc:  # usage errors: unknown option, missing argument, ...
        if state.debug:
            traceback.print_exc()
        show = getattr(exc, "show", None)
        if callable(show):
            show()
        else:
            _fail(str(exc))
        return int(getattr(exc, "exit_code", ExitCode.USAGE))
    except BrokenPipeError:
        return ExitCode.OK
    code = result if isinstance(result, int) else ExitCode.OK
    if code == ExitCode.INTERRUPTED:  # typer turns Ctrl-C into exit code 130 without a word
        _fail("interrupted")
    return code


def run() -> None:
    """Console-script entry point (also ``python -m lidarseg_cli``, which every training rank runs).

    Freed memory stays in the process (:mod:`lidarseg_cli.engine.allocator`) before anything else
    allocates: a model step then does not page-fault its large tensors in again.
    """
    allocator.keep_freed_memory()
    sys.exit(main())
